"""Configuration of the ``eioc`` LeRobot policy (``--policy.type=eioc``).

A LeRobot ``PreTrainedConfig`` registered under the type ``"eioc"``: it carries the
hyper-parameters of Algorithm 2 (:class:`torch_eioc.learn.EIOCConfig`), the passive dynamics,
the controller and mode filter of :class:`torch_eioc.policy.EIOCPolicy`, and the fine-tuning
loss. Every field can be set from the LeRobot command line (``--policy.n_modes=2``) and is
saved in the policy's ``config.json``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from torch_eioc.learn import EIOCConfig

__all__ = ["LeRobotEIOCConfig"]

_CONTROLLERS = ("belief", "mixture", "fixed", "lqr")
_TRANSITIONS = ("uniform", "identity", "sticky")
_DYNAMICS = ("integrator", "position")
_NORMALISATIONS = (
    NormalizationMode.IDENTITY,
    NormalizationMode.MEAN_STD,
    NormalizationMode.MIN_MAX,
    NormalizationMode.QUANTILES,
    NormalizationMode.QUANTILE10,
)


def _identity_mapping() -> dict[str, Any]:
    return {
        "STATE": NormalizationMode.IDENTITY,
        "ACTION": NormalizationMode.IDENTITY,
        "ENV": NormalizationMode.IDENTITY,
        "VISUAL": NormalizationMode.IDENTITY,
    }


@PreTrainedConfig.register_subclass("eioc")
@dataclass
class LeRobotEIOCConfig(PreTrainedConfig):  # type: ignore[misc]
    """Configuration of :class:`~torch_eioc.integrations.lerobot.LeRobotEIOCPolicy`.

    The policy reads ``observation.state`` (``D``) and writes ``action`` (``Du``); other inputs
    (cameras, environment state) are ignored.

    Normalisation. LeRobot's pre- and post-processors (:mod:`.processor_eioc`) normalise
    ``observation.state`` and ``action`` with the dataset statistics according to
    ``normalization_mapping`` (``IDENTITY`` by default: physical units). With any other mode
    (``MEAN_STD``, ``MIN_MAX``, ``QUANTILES``, ``QUANTILE10``), the ensemble is fitted on, and
    acts in, the normalised states ``x_n = (x - b_x) / a_x``; the policy keeps the per-dimension
    affine maps of states and actions (``a``, ``b``, measured on the processors themselves) in
    its state dict, and expresses the dynamics in those coordinates
    (``B = dt · diag(1 / a_x)``), so the model is the same and only the units of the cost-to-go
    change (``reg`` and the noise floor then act on normalised units).

    Dynamics. ``"integrator"``: the action is a velocity, ``x' = x + dt·u``. ``"position"``:
    the action is the next target position, ``x' = u`` (position-controlled robots); it is
    modelled as the integrator of the velocity ``w = (u - x) / dt`` (so ``control_cost`` has the
    same meaning in both) and the policy emits ``u = x + dt·w``. The initial fit compares the
    recorded actions with both models and warns when the configured one does not explain them.

    Attributes:
        n_obs_steps: Observation steps per call; must be 1 (the mode filter keeps the history).
        normalization_mapping: LeRobot normalisation per feature type; ``STATE`` and
            ``ACTION`` may be ``IDENTITY``, ``MEAN_STD``, ``MIN_MAX``, ``QUANTILES`` or
            ``QUANTILE10``.
        n_modes: Number of modes of Algorithm 2 (``None``: every trajectory-tree leaf).
        trajectory_trees: Trajectory-level trees ``M_ζ``.
        trajectory_candidates: Candidate tests per trajectory-level node.
        trajectory_min_leaf: Minimum trajectories per trajectory-level leaf.
        trajectory_max_depth: Maximum depth of the trajectory trees.
        state_trees: State-level trees per mode ``M_x`` (ensemble members).
        n_candidates: Candidate tests per state-level node.
        min_leaf: Minimum state pairs per leaf.
        max_depth: Maximum depth of the state-level trees.
        reg: Ridge added to every covariance.
        em_iters: EM iterations (eq. 12) of the initial fit.
        tol: EM tolerance on the mean log-likelihood.
        max_backtracks: Step halvings of the generalised EM step.
        phase_feature: Append the phase ``φ = t / horizon`` to the state (finite-horizon
            tasks); the policy counts the steps since :meth:`reset`.
        phase_noise: Passive noise variance of the phase.
        scale_floor: Floor of the covariance Cholesky diagonals.
        fit_seed: Seed of every random choice of the initial fit.
        fit_dtype: ``"float32"`` or ``"float64"``: dtype of the fit and of the policy.
        fit_episodes: Episodes of the training dataset used by the initial fit (all if
            ``None``).
        horizon: Number of transitions ``T`` the demonstrations are phase-aligned to (and the
            phase denominator); ``None`` before the fit, which sets it to the longest episode's.
        dynamics: Passive dynamics: ``"integrator"`` (``x' = x + dt·u``) or ``"position"``
            (``x' = u``); both need ``Du == D``.
        dt: Control period of the dynamics; ``None`` before the fit, which sets it to
            ``1 / fps`` of the dataset.
        dataset_fps: Frame rate of the training dataset, set by the fit; the fine-tuning loss
            recovers frame indices (hence phases) as ``round(timestamp · dataset_fps)``
            (``1 / dt`` if unset).
        control_cost: ``R = control_cost · I`` on the velocity (the action of
            ``"integrator"``, ``(u - x) / dt`` for ``"position"``).
        noise_scale: ``σ²`` of the passive noise ``Σ0 = σ² B R⁻¹ Bᵀ + noise_floor · I``.
        noise_floor: Ridge of ``Σ0``.
        controller: ``"belief"`` (eq. 6 for the believed mode), ``"mixture"`` (eq. 11),
            ``"fixed"`` (eq. 6 for ``mode``) or ``"lqr"`` (the receding-horizon LQR layer on the
            believed mode's phase-conditioned quadratics over the remaining ``horizon``; needs
            ``phase_feature``).
        control_bound: Bound ``b`` of the ``"lqr"`` controller's controls, ``|u_i| <= b``
            (``None``: unbounded).
        mode: Mode of the ``"fixed"`` controller.
        belief_weighted: Belief-weighted objective in the ``"belief"`` controller.
        belief_transition: Mode transition of the filter (eq. 13): ``"uniform"``,
            ``"identity"`` or ``"sticky"``.
        stickiness: Diagonal of the ``"sticky"`` transition.
        chunk_size: Actions returned by :meth:`LeRobotEIOCPolicy.predict_action_chunk` (a
            look-ahead in the model that leaves the policy's episode state unchanged).
        mode_names: Optional names of the modes, in the fitted mode order (set them after
            looking at :attr:`mode_representatives`, e.g. ``--policy.mode_names='[left,right]'``
            at evaluation); stored in ``config.json``.
        mode_representatives: Set by the fit: for every mode, the dataset episode index of its
            most typical demonstration (the member closest to the mode's mean trajectory).
        mode_sizes: Set by the fit: the number of fitted episodes of every mode.
        nll_weight: Weight of the exact negative transition log-likelihood (eq. 7) in the
            training loss; uses ``(x_t, x_{t+1})`` pairs (``observation_delta_indices = [0, 1]``).
        action_weight: Weight of the mean squared error between the policy's action at
            ``x_t`` and the recorded action.
        optimizer_lr: Adam learning rate of ``lerobot-train`` (larger rates, e.g. ``1e-2``,
            over-shoot on the point mass and hurt control).
        optimizer_grad_clip_norm: Gradient clipping norm of ``lerobot-train``.
    """

    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=_identity_mapping)

    # Algorithm 2 (torch_eioc.learn.EIOCConfig).
    n_modes: int | None = 1
    trajectory_trees: int = 50
    trajectory_candidates: int = 5
    trajectory_min_leaf: int = 3
    trajectory_max_depth: int = 4
    state_trees: int = 10
    n_candidates: int = 5
    min_leaf: int = 5
    max_depth: int = 3
    reg: float = 1e-3
    em_iters: int = 5
    tol: float = 1e-6
    max_backtracks: int = 5
    phase_feature: bool = True
    phase_noise: float = 1e-6
    scale_floor: float = 1e-6
    fit_seed: int = 0
    fit_dtype: str = "float32"
    fit_episodes: list[int] | None = None
    horizon: int | None = None

    # Passive dynamics.
    dynamics: str = "integrator"
    dt: float | None = None
    dataset_fps: float | None = None
    control_cost: float = 1.0
    noise_scale: float = 1.0
    noise_floor: float = 1e-6

    # Controller and mode filter.
    controller: str = "belief"
    control_bound: float | None = None
    mode: int | None = None
    belief_weighted: bool = False
    belief_transition: str = "sticky"
    stickiness: float = 0.9
    chunk_size: int = 1

    # Mode bookkeeping (filled by the fit, saved in config.json).
    mode_names: list[str] | None = None
    mode_representatives: list[int] | None = None
    mode_sizes: list[int] | None = None

    # Fine-tuning loss and optimiser.
    nll_weight: float = 1.0
    action_weight: float = 0.0
    optimizer_lr: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        """Validate every field; the message names the bad one."""
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps must be 1 for the eioc policy, got {self.n_obs_steps}")
        for kind in ("STATE", "ACTION"):
            mode = self.normalization_mapping.get(kind, NormalizationMode.IDENTITY)
            if NormalizationMode(mode) not in _NORMALISATIONS:
                raise ValueError(
                    f"normalization_mapping[{kind!r}] must be one of "
                    f"{[m.value for m in _NORMALISATIONS]}, got {mode}"
                )
        self.eioc_config()  # validates the Algorithm 2 fields
        if self.dynamics not in _DYNAMICS:
            raise ValueError(f"dynamics must be one of {list(_DYNAMICS)}, got {self.dynamics!r}")
        for name in ("dt", "dataset_fps"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive or None, got {value}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be a positive int or None, got {self.horizon}")
        for name in ("control_cost", "noise_scale", "noise_floor", "optimizer_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.controller not in _CONTROLLERS:
            raise ValueError(
                f"controller must be one of {list(_CONTROLLERS)}, got {self.controller!r}"
            )
        if self.controller == "lqr" and not self.phase_feature:
            raise ValueError("controller='lqr' needs phase_feature=True (phase-conditioned costs)")
        if self.control_bound is not None and not self.control_bound > 0:
            raise ValueError(f"control_bound must be positive or None, got {self.control_bound}")
        if self.controller == "fixed" and (self.mode is None or self.mode < 0):
            raise ValueError(
                f"mode must be a non-negative int for controller='fixed', got {self.mode}"
            )
        if self.belief_transition not in _TRANSITIONS:
            raise ValueError(
                f"belief_transition must be one of {list(_TRANSITIONS)}, "
                f"got {self.belief_transition!r}"
            )
        if not 0.0 <= self.stickiness <= 1.0:
            raise ValueError(f"stickiness must lie in [0, 1], got {self.stickiness}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int, got {self.chunk_size}")
        if self.mode_names is not None and len(set(self.mode_names)) != len(self.mode_names):
            raise ValueError(f"mode_names must not repeat a name, got {self.mode_names}")
        if (
            self.nll_weight < 0
            or self.action_weight < 0
            or self.nll_weight + self.action_weight == 0
        ):
            raise ValueError(
                "nll_weight and action_weight must be non-negative and not both zero, got "
                f"{self.nll_weight} and {self.action_weight}"
            )
        if not self.optimizer_grad_clip_norm >= 0:
            raise ValueError(
                "optimizer_grad_clip_norm must be non-negative, got "
                f"{self.optimizer_grad_clip_norm}"
            )

    def eioc_config(self) -> EIOCConfig:
        """The :class:`~torch_eioc.learn.EIOCConfig` of the initial fit (Algorithm 2).

        Returns:
            The learner configuration built from this config's fields.

        Raises:
            ValueError: If a field is out of range (raised by ``EIOCConfig``).
        """
        # Every EIOCConfig field this config shares by name, plus the two renamed ones (the
        # policy's own `device` is LeRobot's, not the fit's).
        shared = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(EIOCConfig)
            if f.name not in ("seed", "dtype", "device") and hasattr(self, f.name)
        }
        return EIOCConfig(**shared, seed=self.fit_seed, dtype=self.fit_dtype)

    # ------------------------------------------------------------------ LeRobot hooks
    @property
    def observation_delta_indices(self) -> list[int] | None:
        """``[0, 1]``: the training batch holds ``(x_t, x_{t+1})`` for the eq. (7) likelihood."""
        return [0, 1] if self.nll_weight > 0 else None

    @property
    def action_delta_indices(self) -> list[int] | None:
        """``None``: one action per frame."""
        return None

    @property
    def reward_delta_indices(self) -> list[int] | None:
        """``None``: rewards are not used."""
        return None

    @property
    def drop_n_last_frames(self) -> int:
        """Skip the last frame of every episode when sampling (it has no next state)."""
        return 1

    def get_optimizer_preset(self) -> Any:
        """Adam on the raw ensemble parameters (``lerobot-train``'s default optimiser).

        Returns:
            LeRobot's ``AdamConfig`` with ``optimizer_lr`` and ``optimizer_grad_clip_norm``.
        """
        return AdamConfig(lr=self.optimizer_lr, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        """No learning-rate schedule.

        Returns:
            ``None``.
        """
        return None

    def validate_features(self) -> None:
        """Check that the inputs hold ``observation.state`` and the outputs ``action``.

        Raises:
            ValueError: If a feature is missing, not a vector, or the action and state
                dimensions differ.
        """
        state = (self.input_features or {}).get(OBS_STATE)
        action = (self.output_features or {}).get(ACTION)
        if state is None or action is None:
            raise ValueError(
                f"the eioc policy needs the input feature {OBS_STATE!r} and the output feature "
                f"{ACTION!r}; got inputs {sorted(self.input_features or {})} and outputs "
                f"{sorted(self.output_features or {})}"
            )
        if len(state.shape) != 1 or len(action.shape) != 1:
            raise ValueError(
                f"{OBS_STATE!r} and {ACTION!r} must be vectors, got shapes {tuple(state.shape)} "
                f"and {tuple(action.shape)}"
            )
        if tuple(action.shape) != tuple(state.shape):
            law = "x' = x + dt·u" if self.dynamics == "integrator" else "x' = u"
            raise ValueError(
                f"dynamics={self.dynamics!r} ({law}) needs {ACTION!r} of the state's shape "
                f"{tuple(state.shape)}, got {tuple(action.shape)}"
            )

    @property
    def state_dim(self) -> int:
        """State dimension ``D`` (from ``input_features``)."""
        self.validate_features()
        return int(self.input_features[OBS_STATE].shape[0])

    @property
    def action_dim(self) -> int:
        """Action dimension ``Du`` (from ``output_features``)."""
        self.validate_features()
        return int(self.output_features[ACTION].shape[0])
