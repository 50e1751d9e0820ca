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
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from torch_eioc._validation import Spec, validate_fields
from torch_eioc.intent import _COMPATIBLE, _OWN
from torch_eioc.learn import CONFIG_SPECS, EIOCConfig

__all__ = ["LeRobotEIOCConfig"]

_CONTROLLERS = ("belief", "mixture", "fixed", "lqr")
_TRANSITIONS = ("uniform", "identity", "sticky")
_EVIDENCE = ("state", "transition")
_DYNAMICS = ("integrator", "position")
_FEATURE_MAPS = ("state", "arm_task")
_PHASES = ("clock", "progress")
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
        fit_dtype: ``"float32"`` (LeRobot's), ``"float64"`` or ``None`` (the dataset's stored
            floating dtype): dtype of the fit and of the policy.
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
            ``"integrator"``, ``(u - x) / dt`` for ``"position"``), or ``"auto"`` (the
            default): derived from the demonstrations. The fit then runs with the unit cost
            ``R = I`` and replaces ``"auto"`` by the ``c`` of
            :func:`torch_eioc.tuning.control_cost_for_gain` (gain 0.9: with ``R = c · I`` one
            control step closes 90% of the gap to the cost-to-go minimum of the typical fitted
            component, the weighted median over components of the mean eigenvalue of
            ``(c I + Bᵀ Λ_k B)⁻¹ Bᵀ Λ_k B``), and ``noise_scale`` by ``noise_scale · c``, so the
            passive noise ``Σ0`` of the fit (and of the fine-tuning likelihood) is unchanged;
            both numbers are saved in ``config.json``.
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
        belief_tempering: ``τ`` of the filter's tempered update (nats; the belief holds where
            the modes' costs coincide, see :class:`~torch_eioc.belief.ModeBeliefFilter`), or
            ``None`` for eq. (13) as written.
        belief_evidence: The filter's evidence: ``"state"`` (eq. 13, the cost-to-go
            ``J_s(x')`` of the observed state) or ``"transition"`` (the passive dynamics'
            transition likelihood ``p(x' | x, s)`` of eq. 3, which tends to ``"state"`` as the
            noise grows; ``EIOCPolicy(evidence=...)``; ``compile_step`` applies to ``"state"``
            only).
        compile_step: Run the ``"belief"`` controller's step as one ``torch.compile`` graph
            (``EIOCPolicy(compile_step=True)``: no action map, not belief-weighted, at most
            16 environments; the first step compiles, 20-70 s on 2 cores; the actions are the
            eager step's up to rounding).
        intent_gate: Gate the mode belief by a push detector and the pushing person's intended
            mode (``EIOCPolicy(intent_gate=IntentGate(...))``, see
            :class:`~torch_eioc.intent.IntentGate`): a disturbance observer on the policy's
            dynamics and the control ``u`` it applied (with ``"arm_task"`` the task-space
            ``u``: the IK action map has no ``applied_control``, so the IK's tracking error and
            an ``ik_max_step`` clip count as disturbance) detects pushes; inside a push
            window a push towards a mode that the transition forbids from the believed mode is
            not evidence (the prediction step only). Off by default (eq. 13 as written); with
            it the step is the eager one, so it needs ``compile_step=False``.
        intent_threshold: The gate's push detection level of ``‖d‖_R`` in the units of the
            ensemble's controls (the velocity of the normalised state, or the task-space tool
            velocity in m/s with ``"arm_task"``; positive). Needed with ``intent_gate``.
        intent_hold: Steps the gate's window stays open after the last pushed step (``>= 0``).
        intent_goal_phase: The phase the modes' goals are evaluated at (e.g. ``1.0``, the end
            of the task; needs ``phase_feature``), or ``None`` to use the state as it is.
        intent_min_transition: A switch ``m -> intent`` is forbidden when ``T[m, intent]`` is
            below this (in ``(0, 1)``).
        intent_compatible: ``"evidence"`` (a compatible push is evidence as usual) or
            ``"follow"`` (the belief moves to the intended mode).
        intent_own: A push towards the believed mode: ``"evidence"`` (compatible) or
            ``"predict"`` (the prediction step only).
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
        feature_map: ``"state"`` (the ensemble acts on ``observation.state``) or
            ``"arm_task"`` (an arm dataset: ``observation.state`` = joints, ``action`` = joint
            targets; the ensemble acts on the tool tip in a task frame by FK, plus the phase,
            and its task-space control is mapped to joint targets by DLS IK; see
            :mod:`.arm_eioc`). With ``"arm_task"`` the task-space model is the integrator
            ``y' = y + dt·u`` (``dynamics`` is not used), ``normalization_mapping`` must be
            ``IDENTITY`` and ``chunk_size`` 1.
        arm: ``"iiwa7"`` or ``"panda"`` (``"arm_task"``).
        tool_offset: Tool-tip position in the flange frame (m).
        task_origin: Task-frame origin ``[x, y, z]`` in the base frame (``None``: the base).
        task_rotation: Task axes as the columns of an orthonormal ``3 × 3`` (``None``: identity).
        task_dims: Task-frame coordinates the ensemble sees (increasing, within ``0, 1, 2``).
        goal_indices: Entries of ``observation.environment_state`` holding a per-episode goal
            in the base frame (e.g. ``[3, 4, 5]`` on ``eioc_arm_reach``); the features are then
            relative to it. ``None``: fixed task frame.
        phase: Phase feature at run time: ``"clock"`` (``min(t / horizon, 1)``, ``t`` the steps
            since :meth:`reset`) or ``"progress"`` (nearest point on the mean demonstration of
            every mode, monotone; follows a delayed or pushed task). The fit uses the aligned
            phase ``t / T`` of the demonstrations in both cases.
        ik_iters: DLS IK steps per action.
        ik_damping: DLS damping (m).
        ik_posture_gain: Null-space posture gain of the IK.
        ik_max_step: Largest joint change per action (rad) or ``None``.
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
    fit_dtype: str | None = "float32"
    fit_episodes: list[int] | None = None
    horizon: int | None = None

    # Passive dynamics.
    dynamics: str = "integrator"
    dt: float | None = None
    dataset_fps: float | None = None
    control_cost: float | str = "auto"
    noise_scale: float = 1.0
    noise_floor: float = 1e-6

    # Controller and mode filter.
    controller: str = "belief"
    control_bound: float | None = None
    mode: int | None = None
    belief_weighted: bool = False
    belief_transition: str = "sticky"
    stickiness: float = 0.9
    belief_tempering: float | None = 1.0
    belief_evidence: str = "state"
    compile_step: bool = False
    chunk_size: int = 1

    # Intent gate of the mode belief (torch_eioc.intent.IntentGate; off by default).
    intent_gate: bool = False
    intent_threshold: float | None = None
    intent_hold: int = 0
    intent_goal_phase: float | None = None
    intent_min_transition: float = 1e-3
    intent_compatible: str = "evidence"
    intent_own: str = "evidence"

    # Mode bookkeeping (filled by the fit, saved in config.json).
    mode_names: list[str] | None = None
    mode_representatives: list[int] | None = None
    mode_sizes: list[int] | None = None

    # Fine-tuning loss and optimiser.
    nll_weight: float = 1.0
    action_weight: float = 0.0
    optimizer_lr: float = 1e-3
    optimizer_grad_clip_norm: float = 10.0

    # Arm datasets (feature_map="arm_task"; torch_eioc.integrations.lerobot.arm_eioc).
    feature_map: str = "state"
    arm: str = "iiwa7"
    tool_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    task_origin: list[float] | None = None
    task_rotation: list[list[float]] | None = None
    task_dims: list[int] = field(default_factory=lambda: [0, 1, 2])
    goal_indices: list[int] | None = None
    phase: str = "clock"
    ik_iters: int = 1
    ik_damping: float = 0.05
    ik_posture_gain: float = 0.1
    ik_max_step: float | None = None

    def __post_init__(self) -> None:
        """Validate every field against :data:`_SPECS`; the message names the bad one.

        Raises:
            TypeError: On a field of the wrong type (``--policy.state_trees=2.5`` from Python,
                ``phase_feature="false"``, ...).
            ValueError: On a field out of range or an inconsistent combination.
        """
        super().__post_init__()
        validate_fields(self, _SPECS, every_field=False)
        if isinstance(self.control_cost, str):
            if self.control_cost != "auto":
                raise ValueError(
                    f"control_cost must be a positive float or 'auto', got {self.control_cost!r}"
                )
        else:
            Spec("float", low=0, low_open=True).check("control_cost", self.control_cost)
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps must be 1 for the eioc policy, got {self.n_obs_steps}")
        if not isinstance(self.normalization_mapping, dict):
            raise TypeError(
                "normalization_mapping must be a dict of feature type to NormalizationMode, got "
                f"{type(self.normalization_mapping).__name__}"
            )
        for kind in ("STATE", "ACTION"):
            mode = self.normalization_mapping.get(kind, NormalizationMode.IDENTITY)
            try:
                parsed = NormalizationMode(mode)
            except ValueError as err:
                raise ValueError(
                    f"normalization_mapping[{kind!r}] is not a valid NormalizationMode: {mode!r}"
                ) from err
            if parsed not in _NORMALISATIONS:
                raise ValueError(
                    f"normalization_mapping[{kind!r}] must be one of "
                    f"{[m.value for m in _NORMALISATIONS]}, got {mode}"
                )
        if self.fit_episodes is not None:
            if isinstance(self.fit_episodes, str) or not isinstance(
                self.fit_episodes, list | tuple
            ):
                raise TypeError(
                    f"fit_episodes must be a list of episode indices or None, got "
                    f"{type(self.fit_episodes).__name__}"
                )
            for i, episode in enumerate(self.fit_episodes):
                Spec("int", low=0).check(f"fit_episodes[{i}]", episode)
        self.eioc_config()  # cross-field checks of the Algorithm 2 fields
        if self.controller == "lqr" and not self.phase_feature:
            raise ValueError("controller='lqr' needs phase_feature=True (phase-conditioned costs)")
        if self.controller == "fixed" and self.mode is None:
            raise ValueError(
                f"mode must be a non-negative int for controller='fixed', got {self.mode}"
            )
        for name in ("mode_names", "mode_representatives", "mode_sizes"):
            values = getattr(self, name)
            if values is None:
                continue
            if isinstance(values, str) or not isinstance(values, list | tuple):
                raise TypeError(f"{name} must be a list or None, got {type(values).__name__}")
            row = Spec("str") if name == "mode_names" else Spec("int", low=0)
            for i, value in enumerate(values):
                row.check(f"{name}[{i}]", value)
        if self.mode_names is not None and len(set(self.mode_names)) != len(self.mode_names):
            raise ValueError(f"mode_names must not repeat a name, got {self.mode_names}")
        if self.intent_gate:
            if self.intent_threshold is None:
                raise ValueError(
                    "intent_threshold must be a positive float with intent_gate=True (the push "
                    "detection level in control units), got None"
                )
            if self.compile_step:
                raise ValueError(
                    "intent_gate=True runs the eager step: it needs compile_step=False, got "
                    "compile_step=True"
                )
            if self.intent_goal_phase is not None and not self.phase_feature:
                raise ValueError(
                    f"intent_goal_phase={self.intent_goal_phase} needs phase_feature=True (the "
                    "ensemble's last feature is then the phase), got phase_feature=False"
                )
        if self.nll_weight + self.action_weight == 0:
            raise ValueError(
                "nll_weight and action_weight must be non-negative and not both zero, got "
                f"{self.nll_weight} and {self.action_weight}"
            )
        if not self.optimizer_grad_clip_norm >= 0:
            raise ValueError(
                "optimizer_grad_clip_norm must be non-negative, got "
                f"{self.optimizer_grad_clip_norm}"
            )
        self._validate_arm_fields()

    def _validate_arm_fields(self) -> None:
        """Validate the ``feature_map="arm_task"`` fields."""
        if self.feature_map not in _FEATURE_MAPS:
            raise ValueError(
                f"feature_map must be one of {list(_FEATURE_MAPS)}, got {self.feature_map!r}"
            )
        if self.phase not in _PHASES:
            raise ValueError(f"phase must be one of {list(_PHASES)}, got {self.phase!r}")
        if len(self.tool_offset) != 3:
            raise ValueError(f"tool_offset must hold 3 floats, got {self.tool_offset}")
        if self.task_origin is not None and len(self.task_origin) != 3:
            raise ValueError(f"task_origin must hold 3 floats or be None, got {self.task_origin}")
        if self.task_rotation is not None and (
            len(self.task_rotation) != 3 or any(len(row) != 3 for row in self.task_rotation)
        ):
            raise ValueError(f"task_rotation must be 3 x 3 or None, got {self.task_rotation}")
        dims = list(self.task_dims)
        if not dims or any(d not in (0, 1, 2) for d in dims) or dims != sorted(set(dims)):
            raise ValueError(
                f"task_dims must be increasing distinct entries of [0, 1, 2], got {dims}"
            )
        if self.goal_indices is not None and (
            len(self.goal_indices) != 3 or any(i < 0 for i in self.goal_indices)
        ):
            raise ValueError(
                f"goal_indices must be 3 non-negative indices or None, got {self.goal_indices}"
            )
        if isinstance(self.ik_iters, bool) or self.ik_iters < 1:
            raise ValueError(f"ik_iters must be a positive int, got {self.ik_iters}")
        if not self.ik_damping > 0:
            raise ValueError(f"ik_damping must be positive, got {self.ik_damping}")
        if not self.ik_posture_gain >= 0:
            raise ValueError(f"ik_posture_gain must be non-negative, got {self.ik_posture_gain}")
        if self.ik_max_step is not None and not self.ik_max_step > 0:
            raise ValueError(f"ik_max_step must be positive or None, got {self.ik_max_step}")
        if self.feature_map != "arm_task":
            return
        from torch_eioc.sim.arm import ARM_ASSETS

        if self.arm not in ARM_ASSETS:
            raise ValueError(f"arm must be one of {sorted(ARM_ASSETS)}, got {self.arm!r}")
        if self.chunk_size != 1:
            raise ValueError(
                f"chunk_size must be 1 with feature_map='arm_task', got {self.chunk_size}"
            )
        for kind in ("STATE", "ACTION", "ENV"):
            mode = NormalizationMode(
                self.normalization_mapping.get(kind, NormalizationMode.IDENTITY)
            )
            if mode is not NormalizationMode.IDENTITY:
                raise ValueError(
                    f"normalization_mapping[{kind!r}] must be IDENTITY with "
                    f"feature_map='arm_task' (joints and tool positions in physical units), "
                    f"got {mode.value}"
                )

    @property
    def arm_task(self) -> bool:
        """Whether the policy acts through the arm maps (``feature_map == "arm_task"``)."""
        return self.feature_map == "arm_task"

    @property
    def env_state_dim(self) -> int:
        """Size of ``observation.environment_state`` in ``input_features`` (``0`` if absent)."""
        feature = (self.input_features or {}).get(OBS_ENV_STATE)
        return 0 if feature is None else int(feature.shape[0])

    @property
    def feature_dim(self) -> int:
        """Dimension of the ensemble's space (without the phase)."""
        return len(self.task_dims) if self.arm_task else self.state_dim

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
        if self.arm_task and self.goal_indices is not None:
            env = (self.input_features or {}).get(OBS_ENV_STATE)
            size = None if env is None else tuple(env.shape)
            if size is None or len(size) != 1 or max(self.goal_indices) >= size[0]:
                raise ValueError(
                    f"goal_indices={self.goal_indices} need the input feature {OBS_ENV_STATE!r} "
                    f"as a vector holding them, got shape {size}"
                )
        if self.arm_task:
            from torch_eioc.sim.arm import ARM_ASSETS

            n = len(ARM_ASSETS[self.arm].q_home)
            if tuple(state.shape) != (n,) or tuple(action.shape) != (n,):
                raise ValueError(
                    f"feature_map='arm_task' on arm={self.arm!r} needs {OBS_STATE!r} and "
                    f"{ACTION!r} of shape ({n},) (joints, joint targets), got "
                    f"{tuple(state.shape)} and {tuple(action.shape)}"
                )
            return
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


#: Validation table of :class:`LeRobotEIOCConfig`'s own fields: the Algorithm 2 rows come from
#: ``EIOCConfig``'s table (shared names), plus the renamed and the policy's fields. LeRobot's
#: own fields (``device``, ``push_to_hub``, ...) are validated by LeRobot.
_SPECS: dict[str, Spec] = {
    **{k: v for k, v in CONFIG_SPECS.items() if k not in ("seed", "dtype", "device", "progress")},
    "n_obs_steps": Spec("int", low=1, high=1),
    "fit_seed": CONFIG_SPECS["seed"],
    "fit_dtype": CONFIG_SPECS["dtype"],
    "horizon": Spec("int", low=1, optional=True),
    "dynamics": Spec("choice", choices=_DYNAMICS),
    "dt": Spec("float", low=0, low_open=True, optional=True),
    "dataset_fps": Spec("float", low=0, low_open=True, optional=True),
    "noise_scale": Spec("float", low=0, low_open=True),
    "noise_floor": Spec("float", low=0, low_open=True),
    "controller": Spec("choice", choices=_CONTROLLERS),
    "control_bound": Spec("float", low=0, low_open=True, optional=True),
    "mode": Spec("int", low=0, optional=True),
    "belief_weighted": Spec("bool"),
    "belief_transition": Spec("choice", choices=_TRANSITIONS),
    "stickiness": Spec("float", low=0, high=1),
    "belief_tempering": Spec("float", low=0, low_open=True, optional=True),
    "belief_evidence": Spec("choice", choices=_EVIDENCE),
    "compile_step": Spec("bool"),
    "chunk_size": Spec("int", low=1),
    "intent_gate": Spec("bool"),
    "intent_threshold": Spec("float", low=0, low_open=True, optional=True),
    "intent_hold": Spec("int", low=0),
    "intent_goal_phase": Spec("float", optional=True),
    "intent_min_transition": Spec("float", low=0, high=1, low_open=True, high_open=True),
    "intent_compatible": Spec("choice", choices=_COMPATIBLE),
    "intent_own": Spec("choice", choices=_OWN),
    "nll_weight": Spec("float", low=0),
    "action_weight": Spec("float", low=0),
    "optimizer_lr": Spec("float", low=0, low_open=True),
    "optimizer_grad_clip_norm": Spec("float", low=0),
}
