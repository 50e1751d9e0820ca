"""The ``eioc`` LeRobot policy: :class:`torch_eioc.policy.EIOCPolicy` as a ``PreTrainedPolicy``.

Life cycle under LeRobot:

* **Initialisation by EM.** LeRobot trains by gradients only, but an ensemble must not start
  from random Gaussians. When ``lerobot-train`` builds a fresh policy it passes the training
  dataset's metadata (``dataset_meta``) to ``__init__``; the policy then reads the dataset from
  ``dataset_meta.root`` with :func:`torch_eioc.data.lerobot.load_demonstrations` and runs
  Algorithm 2 (:meth:`torch_eioc.learn.EnsembleIOC.fit`) on it, before any gradient step. The
  fit also fills in ``config.dt`` (``1 / fps``), ``config.horizon`` (the aligned ``T``) and the
  mode bookkeeping (``config.mode_representatives``, ``config.mode_sizes``), and, with a
  non-``IDENTITY`` ``normalization_mapping``, measures the affine maps of LeRobot's
  normalisation processors on the dataset statistics and fits in normalised states (see
  :class:`LeRobotEIOCConfig`).
* **Fine-tuning by gradients.** :meth:`LeRobotEIOCPolicy.forward` returns the exact negative
  transition log-likelihood of eq. (7) on ``(observation.state_t, observation.state_{t+1})``
  pairs (LeRobot delivers both through ``observation_delta_indices = [0, 1]``; padded pairs at
  episode ends are masked), plus optionally an action error; Adam updates the raw ensemble
  parameters.
* **Saving and loading.** The ensemble's size comes out of the fit, so a freshly constructed
  policy has no ensemble yet; :meth:`LeRobotEIOCPolicy.load_state_dict` (used by
  ``from_pretrained``) first rebuilds the ensemble with the component count, mode and member
  indices stored in the state dict, then loads it strictly.
* **Acting.** :meth:`LeRobotEIOCPolicy.select_action` reads ``observation.state`` ``(B, D)``,
  appends the phase ``φ = min(t / horizon, 1)`` (``t`` counts the calls since :meth:`reset`)
  when ``phase_feature`` is on, and runs one step of the mode filter and controller; it is the
  closed-loop call that advances the episode (belief and phase). ``lerobot-eval`` uses it.
* **Chunks.** :meth:`LeRobotEIOCPolicy.predict_action_chunk` is a look-ahead: from the current
  episode state it takes the observation, then ``chunk_size`` steps along the model's own
  prediction of the next states (``x_n + B w``), and returns those actions, restoring the
  belief and the phase afterwards, so a second call on the same observation returns the same
  chunk. On a plant that follows the model's mean exactly the chunk equals the closed-loop
  actions.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import torch
from lerobot.configs import NormalizationMode
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from torch import nn

from torch_eioc._validation import check_index, float_data, load_state_dict_safely
from torch_eioc.belief import ModeBeliefFilter
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import LinearDynamics, PassiveDynamics, transition_log_likelihood
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.integrations.lerobot.configuration_eioc import LeRobotEIOCConfig
from torch_eioc.intent import IntentGate
from torch_eioc.learn import EnsembleIOC, FitReport
from torch_eioc.policy import EIOCPolicy
from torch_eioc.tuning import control_cost_for_gain, warn_if_small_gain

__all__ = ["LeRobotEIOCPolicy"]

_PREFIX = "model.ensemble.components."
_PATHS = "arm_phase_paths"
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_NORM_KEYS = ("state_scale", "state_offset", "action_scale", "action_offset")
#: Config fields the fit sets (broadcast from rank 0 in a distributed run).
_FITTED_FIELDS = (
    "dt",
    "dataset_fps",
    "horizon",
    "mode_representatives",
    "mode_sizes",
    "control_cost",
    "noise_scale",
)
#: Typical per-step gain of the control cost ``control_cost="auto"`` derives.
_AUTO_GAIN = 0.9
#: Relative residual above which the fit warns that the dynamics do not explain the actions.
_DYNAMICS_WARN = 0.5


class LeRobotEIOCPolicy(PreTrainedPolicy):  # type: ignore[misc]
    """LeRobot policy wrapping :class:`~torch_eioc.policy.EIOCPolicy` (see the module docs).

    Attributes:
        config: The :class:`LeRobotEIOCConfig`.
        model: The wrapped :class:`~torch_eioc.policy.EIOCPolicy` (ensemble, dynamics, mode
            filter), or ``None`` until it is fitted or loaded.
        fit_report: The :class:`~torch_eioc.learn.FitReport` of the initial fit, if it ran here.
        dynamics_residuals: After a fit here: the mean relative residual
            ``‖x_{t+1} − x̂_{t+1}‖ / ‖x_{t+1} − x_t‖`` of the recorded actions under each
            dynamics choice (``"integrator"``, ``"position"``).
        state_scale: ``a_x`` ``(D,)`` of the state normalisation ``x_n = (x − b_x) / a_x``
            (ones with ``IDENTITY``); a buffer saved in ``model.safetensors``.
        state_offset: ``b_x`` ``(D,)``.
        action_scale: ``a_u`` ``(Du,)`` of the action normalisation.
        action_offset: ``b_u`` ``(Du,)``.
    """

    state_scale: torch.Tensor
    state_offset: torch.Tensor
    action_scale: torch.Tensor
    action_offset: torch.Tensor

    config_class = LeRobotEIOCConfig
    name = "eioc"

    def __init__(
        self,
        config: LeRobotEIOCConfig,
        dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ) -> None:
        """Build the policy; fit it on the training dataset when one is given.

        Args:
            config: The policy configuration (its ``input_features`` and ``output_features``
                must hold ``observation.state`` and ``action``).
            dataset_stats: Dataset statistics of LeRobot's normalisation (used with a
                non-``IDENTITY`` ``normalization_mapping``; default: ``dataset_meta.stats``).
            dataset_meta: ``LeRobotDatasetMetadata`` of the training dataset. Given and with no
                ``config.pretrained_path``, the ensemble is fitted by Algorithm 2 on the dataset
                stored at ``dataset_meta.root``; otherwise the policy stays empty until
                :meth:`load_state_dict` (``from_pretrained``) fills it.
            **kwargs: Ignored (LeRobot passes extra keyword arguments to every policy).

        Raises:
            TypeError: If ``config`` is not a :class:`LeRobotEIOCConfig`.
            ValueError: If the features do not suit the policy (see
                :meth:`LeRobotEIOCConfig.validate_features`) or the fit fails.
        """
        if not isinstance(config, LeRobotEIOCConfig):
            raise TypeError(f"config must be a LeRobotEIOCConfig, got {type(config).__name__}")
        super().__init__(config)
        config.validate_features()
        self.config: LeRobotEIOCConfig = config
        self.model: EIOCPolicy | None = None
        self.fit_report: FitReport | None = None
        self.dynamics_residuals: dict[str, float] | None = None
        self._step = 0
        dtype = torch.get_default_dtype() if config.fit_dtype is None else _DTYPES[config.fit_dtype]
        for name, dim in zip(
            _NORM_KEYS, (config.state_dim,) * 2 + (config.action_dim,) * 2, strict=True
        ):
            init = torch.ones if name.endswith("scale") else torch.zeros
            self.register_buffer(name, init(dim, dtype=dtype))
        if config.arm_task and config.phase_feature and config.phase == "progress":
            # Mean task path of every mode (M, T+1, k), set by the fit; sized on loading.
            self.register_buffer(_PATHS, torch.zeros(0, dtype=dtype))
        if dataset_meta is not None and config.pretrained_path is None:
            self.fit(dataset_meta, dataset_stats=dataset_stats)

    # ------------------------------------------------------------------ building
    def _base_dynamics(self, dtype: torch.dtype, device: torch.device | None) -> PassiveDynamics:
        """``x_n' = x_n + dt · diag(1 / a_x) · w``, ``R = control_cost · I`` on the velocity ``w``.

        In physical units (``IDENTITY``: ``a_x = 1``) this is ``x' = x + dt·w``; ``w`` is the
        action of ``"integrator"`` and ``(u − x) / dt`` for ``"position"``.
        """
        cfg = self.config
        if cfg.dt is None:
            raise ValueError(
                "config.dt is unknown: fit the policy on a dataset (which sets dt = 1 / fps) or "
                "set --policy.dt"
            )
        # control_cost="auto" before the fit resolves it: the unit cost R = I
        cost = 1.0 if isinstance(cfg.control_cost, str) else float(cfg.control_cost)
        if cfg.arm_task:  # task-space integrator y' = y + dt·u (physical units)
            eye = torch.eye(cfg.feature_dim, dtype=dtype, device=device)
            return LinearDynamics(
                eye,
                cfg.dt * eye,
                cost * eye,
                sigma2=cfg.noise_scale,
                floor=cfg.noise_floor,
            )
        eye = torch.eye(cfg.state_dim, dtype=dtype, device=device)
        gain = torch.diag(1.0 / self.state_scale.to(dtype=dtype, device=device))
        return LinearDynamics(
            eye,
            cfg.dt * gain,
            cost * eye,
            sigma2=cfg.noise_scale,
            floor=cfg.noise_floor,
        )

    def _resolve_control_cost(self) -> None:
        """``control_cost="auto"``: replace it by the cost of gain 0.9 on the fitted ensemble.

        Sets ``control_cost = c`` (:func:`torch_eioc.tuning.control_cost_for_gain` on the model
        fitted with ``R = I``) and ``noise_scale ← noise_scale · c`` (``Σ0 = σ² B R⁻¹ Bᵀ`` stays
        that of the fit), then rebuilds the dynamics, filter and controller.
        """
        cfg = self.config
        model = self._require_model()
        if not isinstance(cfg.control_cost, str):
            return
        c = control_cost_for_gain(model.ensemble, model.dynamics, gain=_AUTO_GAIN)
        cfg.control_cost = c
        cfg.noise_scale = cfg.noise_scale * c
        self._set_ensemble(model.ensemble)

    # ------------------------------------------------------------------ normalisation
    def set_normalisation(self, dataset_stats: dict[str, dict[str, Any]] | None) -> None:
        """Measure the affine maps of LeRobot's normalisation processors on ``dataset_stats``.

        The pre-processor of :func:`~.processor_eioc.make_eioc_pre_post_processors` (the one
        ``lerobot-train`` and ``lerobot-eval`` run) is applied to the probes ``0`` and ``1``
        of every state and action dimension, in float64; its output gives ``a`` and ``b`` of
        ``x_n = (x − b) / a`` exactly as LeRobot computes it. With ``IDENTITY`` for both, the
        maps are the identity and no statistics are needed.

        Args:
            dataset_stats: LeRobot's per-feature statistics (``mean``/``std``, ``min``/``max``,
                quantiles), e.g. ``LeRobotDatasetMetadata.stats``.

        Raises:
            ValueError: If a non-``IDENTITY`` mode is configured and ``dataset_stats`` is
                ``None`` or lacks the feature, or the measured map is not increasing.
        """
        from torch_eioc.integrations.lerobot.processor_eioc import make_eioc_pre_post_processors

        cfg = self.config
        keys = {"STATE": OBS_STATE, "ACTION": ACTION}
        probes: dict[str, torch.Tensor] = {}
        for kind, key in keys.items():
            mode = NormalizationMode(
                cfg.normalization_mapping.get(kind, NormalizationMode.IDENTITY)
            )
            dim = cfg.state_dim if kind == "STATE" else cfg.action_dim
            probes[key] = torch.stack([torch.zeros(dim), torch.ones(dim)]).double()  # (2, dim)
            if mode is not NormalizationMode.IDENTITY and (
                dataset_stats is None or key not in dataset_stats
            ):
                raise ValueError(
                    f"normalization_mapping[{kind!r}] = {mode.value} needs dataset statistics "
                    f"of {key!r} (dataset_stats), got "
                    f"{'None' if dataset_stats is None else sorted(dataset_stats)}"
                )
        pre, _ = make_eioc_pre_post_processors(cfg, dataset_stats)
        out = pre({key: probe.clone() for key, probe in probes.items()})
        for key, prefix in ((OBS_STATE, "state"), (ACTION, "action")):
            normed = torch.as_tensor(out[key]).detach().cpu().double().reshape(2, -1)
            slope = normed[1] - normed[0]
            if not bool(torch.isfinite(normed).all()) or not bool((slope > 0).all()):
                raise ValueError(
                    f"the normalisation of {key!r} must be an increasing affine map; measured "
                    f"x_n(0) = {normed[0].tolist()}, x_n(1) = {normed[1].tolist()}"
                )
            scale = getattr(self, f"{prefix}_scale")
            scale.copy_(1.0 / slope)
            getattr(self, f"{prefix}_offset").copy_(-normed[0] / slope)

    def _normalise_state(self, x: torch.Tensor) -> torch.Tensor:
        """``(x − b_x) / a_x`` in the dtype and on the device of ``x``."""
        return (x - self.state_offset.to(x)) / self.state_scale.to(x)

    def _action(self, x_n: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """The normalised action for the velocity ``w`` at the normalised state ``x_n``.

        ``u = w`` (``"integrator"``) or ``u = x + dt·w`` (``"position"``, ``x = a_x x_n + b_x``),
        then ``u_n = (u − b_u) / a_u``. Differentiable.
        """
        if self.config.dynamics == "position":
            assert self.config.dt is not None
            x = x_n * self.state_scale.to(x_n) + self.state_offset.to(x_n)
            u = x + self.config.dt * w
        else:
            u = w
        return (u - self.action_offset.to(u)) / self.action_scale.to(u)

    def _next_state(self, x_n: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """The model's mean next normalised state ``x_n + dt · w / a_x``."""
        assert self.config.dt is not None
        return x_n + self.config.dt * w / self.state_scale.to(w)

    def _dynamics(self, dtype: torch.dtype, device: torch.device | None) -> PassiveDynamics:
        """The passive dynamics of the ensemble's space (phase-augmented if configured)."""
        base = self._base_dynamics(dtype, device)
        if not self.config.phase_feature:
            return base
        if self.config.horizon is None:
            raise ValueError("config.horizon is unknown: fit the policy or set --policy.horizon")
        return phase_augmented_dynamics(
            base, self.config.horizon, phase_noise=self.config.phase_noise
        )

    def _set_ensemble(self, ensemble: CostToGoEnsemble) -> None:
        """Wrap ``ensemble`` with the configured dynamics, mode filter and controller."""
        cfg = self.config
        ref = ensemble.components.mean
        expected = cfg.feature_dim + int(cfg.phase_feature)
        if ensemble.dim != expected:
            raise ValueError(
                f"the ensemble must have dimension {expected} "
                f"({'task_dims' if cfg.arm_task else 'state_dim'} "
                f"{'+ phase ' if cfg.phase_feature else ''}), got {ensemble.dim}"
            )
        n_modes = ensemble.n_modes
        if cfg.mode_names is not None and len(cfg.mode_names) != n_modes:
            raise ValueError(
                f"mode_names must name the {n_modes} fitted modes, got {cfg.mode_names}"
            )
        prior = torch.full((n_modes,), 1.0 / n_modes, dtype=ref.dtype, device=ref.device)
        belief = ModeBeliefFilter(
            n_modes,
            transition=cfg.belief_transition,
            stickiness=cfg.stickiness,
            prior=prior,
            learnable=False,
            tempering=cfg.belief_tempering,
        )
        dynamics = self._dynamics(ref.dtype, ref.device)
        bound = None
        if cfg.control_bound is not None:  # on the controls of the dynamics (task space)
            bound = torch.full(
                (dynamics.control_dim,), cfg.control_bound, dtype=ref.dtype, device=ref.device
            )
        feature_map: nn.Module | None = None
        action_map: nn.Module | None = None
        if cfg.arm_task:
            from torch_eioc.integrations.lerobot.arm_eioc import build_arm_task

            paths = getattr(self, _PATHS, None)
            feature_map, action_map = build_arm_task(
                cfg,
                env_dim=cfg.env_state_dim,
                dtype=ref.dtype,
                device=ref.device,
                phase_paths=paths,
            )
        gate = None
        if cfg.intent_gate:
            if cfg.intent_threshold is None:  # checked by the config unless edited since
                raise ValueError(
                    "intent_threshold must be a positive float with intent_gate=True, got None"
                )
            gate = IntentGate(
                threshold=cfg.intent_threshold,
                hold=cfg.intent_hold,
                goal_phase=cfg.intent_goal_phase,
                compatible=cfg.intent_compatible,
                own=cfg.intent_own,
                min_transition=cfg.intent_min_transition,
            )
        self.model = EIOCPolicy(
            ensemble,
            dynamics,
            belief_filter=belief,
            controller=cfg.controller,
            mode=cfg.mode,
            belief_weighted=cfg.belief_weighted,
            lqr_horizon=cfg.horizon if cfg.controller == "lqr" else None,
            u_lower=None if bound is None else -bound,
            u_upper=bound,
            feature_map=feature_map,
            action_map=action_map,
            evidence=cfg.belief_evidence,
            compile_step=cfg.compile_step,
            intent_gate=gate,
        )
        self._step = 0

    def fit(
        self, dataset_meta: Any, dataset_stats: dict[str, dict[str, Any]] | None = None
    ) -> FitReport | None:
        """Initialise the ensemble by Algorithm 2 on the dataset of ``dataset_meta``.

        In a distributed run (``torch.distributed`` initialised, as under ``accelerate launch``,
        which builds the policy on every rank) the fit runs on rank 0 only; its result (the
        state dict and the fitted config fields) is broadcast, so every rank starts from the
        same ensemble, and the other ranks return ``None``. A failure on rank 0 is re-raised on
        every rank.

        Reads ``observation.state`` and ``action`` of the dataset stored at
        ``dataset_meta.root`` (the episodes ``config.fit_episodes``, phase-aligned to
        ``config.horizon`` transitions or the longest episode), sets ``config.dt = 1 / fps`` if
        unset and ``config.horizon`` to the aligned ``T``, measures the normalisation
        (:meth:`set_normalisation`), and fits the ensemble on the (normalised) states with the
        exact likelihood of the configured dynamics; with ``control_cost="auto"`` it then
        derives the control cost from the fitted ensemble (see :class:`LeRobotEIOCConfig`),
        else it warns, through :func:`torch_eioc.tuning.warn_if_small_gain`, when
        ``control_cost`` makes one control step close less than half of the gap. The
        recorded actions are compared with both dynamics choices (:attr:`dynamics_residuals`;
        a ``UserWarning`` when the configured one leaves a relative residual above 0.5).
        Finally it stores, per mode, the episode index of the member closest to the mode's
        mean trajectory
        (``config.mode_representatives``) and the mode sizes (``config.mode_sizes``).

        Args:
            dataset_meta: A ``LeRobotDatasetMetadata`` (``repo_id``, ``root``, ``fps``).
            dataset_stats: Statistics for a non-``IDENTITY`` normalisation (default:
                ``dataset_meta.stats``).

        Returns:
            The fit report (also stored as :attr:`fit_report`); ``None`` on ranks other than 0.

        Raises:
            FileNotFoundError: If the dataset is not stored locally at ``dataset_meta.root``.
            ValueError: If the dataset or the fit is unsuitable (see ``load_demonstrations``
                and ``EnsembleIOC.fit``) or the statistics are missing.
            RuntimeError: On a rank other than 0 when the fit failed on rank 0.
        """
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return self._fit_here(dataset_meta, dataset_stats)
        payload: list[Any] = [None]
        report: FitReport | None = None
        error: BaseException | None = None
        if dist.get_rank() == 0:
            try:
                report = self._fit_here(dataset_meta, dataset_stats)
                payload[0] = {
                    "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
                    "config": {name: getattr(self.config, name) for name in _FITTED_FIELDS},
                    "dynamics_residuals": self.dynamics_residuals,
                }
            except Exception as exc:  # shared with the other ranks, then re-raised
                error = exc
                payload[0] = {"error": f"{type(exc).__name__}: {exc}"}
        dist.broadcast_object_list(payload, src=0)
        if error is not None:
            raise error
        received = payload[0]
        if "error" in received:
            raise RuntimeError(f"the eioc fit failed on rank 0: {received['error']}")
        if dist.get_rank() != 0:
            for name, value in received["config"].items():
                setattr(self.config, name, value)
            self.dynamics_residuals = received["dynamics_residuals"]
            self.load_state_dict(received["state_dict"])
        return report

    def _fit_here(
        self, dataset_meta: Any, dataset_stats: dict[str, dict[str, Any]] | None
    ) -> FitReport:
        """:meth:`fit` in this process."""
        from torch_eioc.data.lerobot import load_demonstrations

        cfg = self.config
        dtype = None if cfg.fit_dtype is None else _DTYPES[cfg.fit_dtype]
        demos = load_demonstrations(
            dataset_meta.repo_id,
            root=dataset_meta.root,
            state_key=OBS_STATE,
            action_key=ACTION,
            episodes=cfg.fit_episodes,
            horizon=cfg.horizon,
            dtype=dtype,
            frame_keys=(OBS_ENV_STATE,) if cfg.arm_task and cfg.env_state_dim > 0 else (),
        )
        if cfg.dt is None:
            cfg.dt = 1.0 / float(dataset_meta.fps)
        cfg.dataset_fps = float(dataset_meta.fps)
        cfg.horizon = demos.horizon
        if cfg.arm_task:
            return self._fit_arm(demos, dataset_meta)
        self.set_normalisation(
            dataset_stats if dataset_stats is not None else getattr(dataset_meta, "stats", None)
        )
        self._check_dynamics(demos.states, demos.actions)
        normalised = replace(
            demos, states=self._normalise_state(demos.states), actions=None, action_names=None
        )
        ensemble, report = EnsembleIOC(cfg.eioc_config()).fit(
            normalised, self._base_dynamics(normalised.states.dtype, None)
        )
        self._set_ensemble(ensemble)
        self._resolve_control_cost()
        assert self.model is not None
        warn_if_small_gain(self.model.ensemble, self.model.dynamics)
        self.fit_report = report
        self._store_modes(normalised.states, report.mode_membership, dataset_meta)
        return report

    def _fit_arm(self, demos: Any, dataset_meta: Any) -> FitReport:
        """Algorithm 2 in task space (``feature_map="arm_task"``): FK of the joints, + phase.

        The task features of every recorded frame (tool tip in the task frame, relative to the
        goal with ``goal_indices``) form the demonstrations; the ensemble is fitted under the
        task-space integrator. With ``phase="progress"`` the mean feature path of every mode
        becomes the reference of the phase estimator.
        """
        from torch_eioc.integrations.lerobot.arm_eioc import build_arm_task

        cfg = self.config
        joints = demos.states  # (N, T+1, n)
        extras = [demos.extras[OBS_ENV_STATE]] if cfg.env_state_dim > 0 else []
        obs = torch.cat([joints, *[e.to(joints) for e in extras]], dim=-1)
        feature_map, _ = build_arm_task(  # the FK + shift part only
            cfg, env_dim=cfg.env_state_dim, dtype=joints.dtype, device=None, phase_feature=False
        )
        with torch.no_grad():
            task = feature_map.features(obs)  # (N, T+1, k)
        task_demos = replace(
            demos,
            states=task,
            actions=None,
            action_names=None,
            state_names=None,
            extras={},
        )
        ensemble, report = EnsembleIOC(cfg.eioc_config()).fit(
            task_demos, self._base_dynamics(joints.dtype, None)
        )
        if hasattr(self, _PATHS):
            member = report.mode_membership.to(task.device, task.dtype)  # (N, S)
            counts = member.sum(0).clamp_min(1.0)  # (S,)
            paths = torch.einsum("ns,ntk->stk", member, task) / counts[:, None, None]
            setattr(self, _PATHS, paths)
        self._set_ensemble(ensemble)
        self._resolve_control_cost()
        assert self.model is not None
        warn_if_small_gain(self.model.ensemble, self.model.dynamics)
        self.fit_report = report
        self._store_modes(task, report.mode_membership, dataset_meta)
        return report

    def _check_dynamics(self, states: torch.Tensor, actions: torch.Tensor | None) -> None:
        """Relative residuals of the recorded actions under both dynamics; warn on a mismatch."""
        if actions is None:
            return
        cfg = self.config
        assert cfg.dt is not None
        x, x_next = states[:, :-1], states[:, 1:]  # (N, T, D)
        step = (x_next - x).norm(dim=-1).mean().clamp_min(torch.finfo(states.dtype).tiny)
        predicted = {"integrator": x + cfg.dt * actions, "position": actions}
        self.dynamics_residuals = {
            name: float((x_next - pred).norm(dim=-1).mean() / step)
            for name, pred in predicted.items()
        }
        mine = self.dynamics_residuals[cfg.dynamics]
        if mine > _DYNAMICS_WARN:
            other = "position" if cfg.dynamics == "integrator" else "integrator"
            warnings.warn(
                f"the recorded actions do not follow dynamics={cfg.dynamics!r}: mean relative "
                f"residual {mine:.3g} of the next state (dynamics={other!r}: "
                f"{self.dynamics_residuals[other]:.3g}); set --policy.dynamics={other} if the "
                "actions are " + ("target positions" if other == "position" else "velocities"),
                UserWarning,
                stacklevel=3,
            )

    def _store_modes(self, states: torch.Tensor, membership: torch.Tensor, meta: Any) -> None:
        """``config.mode_representatives`` / ``mode_sizes`` from the fit's mode membership."""
        cfg = self.config
        member = membership.to(states.device, torch.bool)  # (N, S)
        weights = member.to(states.dtype)
        counts = weights.sum(0)  # (S,)
        flat = states.flatten(1)  # (N, (T+1) D)
        means = (weights.T @ flat) / counts.clamp_min(1.0)[:, None]  # (S, (T+1) D)
        dist = torch.cdist(flat, means).masked_fill(~member, float("inf"))  # (N, S)
        best = dist.argmin(0)  # (S,)
        episodes = (
            list(cfg.fit_episodes)
            if cfg.fit_episodes is not None
            else list(range(int(meta.total_episodes)))
        )
        cfg.mode_representatives = [int(episodes[int(i)]) for i in best]
        cfg.mode_sizes = [int(c) for c in counts]

    def _require_model(self) -> EIOCPolicy:
        if self.model is None:
            raise RuntimeError(
                "the eioc policy has no ensemble yet: build it with a dataset (dataset_meta=..., "
                "as lerobot-train does) or load weights with from_pretrained / load_state_dict"
            )
        return self.model

    # ------------------------------------------------------------------ state dict
    def load_state_dict(self, state_dict: Any, strict: bool = True, assign: bool = False) -> Any:
        """Rebuild the ensemble with the stored structure, then load the state dict.

        The component count ``K``, the feature dimension and the mode and member indices are
        read from ``model.ensemble.components.*``; a checkpoint without the normalisation
        buffers (saved before they existed) loads with the identity normalisation. Only the
        ensemble is learned: after loading, the passive dynamics, the mode filter and the
        controller are rebuilt from the config, so command-line overrides of those fields
        (``--policy.controller=mixture``, ``--policy.belief_transition=identity``, ...) take
        effect on a loaded policy.

        The new model is built and loaded on the side (validated: finite means and factors,
        positive-definite covariances, index ranges, the configured state dimension) and
        replaces the current one only when everything succeeded, so a bad checkpoint never
        leaves a half-loaded policy.

        Args:
            state_dict: A state dict saved from a :class:`LeRobotEIOCPolicy`.
            strict: Passed to ``nn.Module.load_state_dict``.
            assign: Passed to ``nn.Module.load_state_dict``.

        Returns:
            ``nn.Module.load_state_dict``'s named tuple of missing and unexpected keys.

        Raises:
            TypeError: If ``state_dict`` is not a mapping of tensors.
            ValueError: If a key is missing or an entry is invalid (the message names the key).
        """
        if not isinstance(state_dict, Mapping):
            raise TypeError(
                f"state_dict must be a mapping of names to tensors, got {type(state_dict).__name__}"
            )
        for name in ("mean", "mode_index", "member_index"):
            if not isinstance(state_dict.get(_PREFIX + name), torch.Tensor):
                raise ValueError(
                    f"state_dict has no tensor {_PREFIX + name!r}; it is not an eioc policy "
                    f"checkpoint (keys: {sorted(state_dict)[:8]})"
                )
        mean = state_dict[_PREFIX + "mean"]  # (K, D)
        key = _PREFIX + "mean"
        missing = [name for name in _NORM_KEYS if name not in state_dict]
        if missing:  # a checkpoint saved before the normalisation: the identity
            state_dict = {
                **state_dict,
                **{
                    name: (torch.ones_like if name.endswith("scale") else torch.zeros_like)(
                        getattr(self, name)
                    )
                    for name in missing
                },
            }
        if hasattr(self, _PATHS) and _PATHS in state_dict:
            setattr(self, _PATHS, torch.zeros_like(state_dict[_PATHS]))
        if not mean.is_floating_point() or mean.dim() != 2 or mean.shape[0] < 1:
            raise ValueError(
                f"state_dict[{key!r}] must be a floating (K, D) tensor with K >= 1, got "
                f"{mean.dtype} of shape {tuple(mean.shape)}"
            )
        expected = self.config.state_dim + int(self.config.phase_feature)
        if not self.config.arm_task and mean.shape[1] != expected:
            raise ValueError(
                f"state_dict[{key!r}] has dimension {mean.shape[1]}, but the config's "
                f"{OBS_STATE!r} of shape {self.config.input_features[OBS_STATE].shape} "
                f"{'with the phase feature ' if self.config.phase_feature else ''}needs {expected}"
            )
        n_comp = mean.shape[0]
        modes = state_dict[_PREFIX + "mode_index"]
        members = state_dict[_PREFIX + "member_index"]
        check_index(f"state_dict[{_PREFIX + 'mode_index'!r}]", modes, n_comp)
        check_index(f"state_dict[{_PREFIX + 'member_index'!r}]", members, n_comp)
        previous, previous_step = self.model, self._step
        current = None if previous is None else previous.ensemble.components
        try:
            if (
                current is None
                or current.mean.shape != mean.shape
                or current.mean.dtype != mean.dtype
                or not torch.equal(current.mode_index.cpu(), modes.cpu())
                or not torch.equal(current.member_index.cpu(), members.cpu())
            ):
                floor = self.config.scale_floor
                eye = torch.eye(mean.shape[-1], dtype=mean.dtype, device=mean.device)
                components = QuadraticCostToGo(  # placeholder values, overwritten below
                    torch.zeros_like(mean),
                    ((1.0 + 2.0 * floor) * eye).expand(n_comp, -1, -1),
                    mode_index=modes.to(mean.device),
                    member_index=members.to(mean.device),
                    scale_floor=floor,
                )
                self._set_ensemble(CostToGoEnsemble(components))
            if self.config.arm_task:
                # The arm maps' buffers (kinematics, frame) are rebuilt from the config; the
                # feature and action maps share them, so safetensors keeps one name of each.
                own = self.state_dict()
                prefixes = ("model.feature_map_module.", "model.action_map.")
                state_dict = {
                    **{k: v for k, v in own.items() if k.startswith(prefixes)},
                    **state_dict,
                }
            result = load_state_dict_safely(self, state_dict, strict=strict, assign=assign)
            # Only the ensemble is learned; dynamics and filter follow the (possibly
            # overridden) config, e.g. `lerobot-eval --policy.path=...
            # --policy.belief_transition=identity`.
            assert self.model is not None
            self._set_ensemble(self.model.ensemble)
        except BaseException:
            self.model, self._step = previous, previous_step
            raise
        return result

    @classmethod
    def _load_as_safetensor(
        cls, model: LeRobotEIOCPolicy, model_file: str, map_location: str, strict: bool
    ) -> LeRobotEIOCPolicy:
        """Load ``model.safetensors`` into ``model``, strictly (a partial checkpoint is an error).

        Args:
            model: A policy built from the checkpoint's config.
            model_file: Path of ``model.safetensors``.
            map_location: Device to load the tensors to.
            strict: Ignored; loading is always strict.

        Returns:
            ``model`` with the stored ensemble.
        """
        from lerobot.utils.device_utils import resolve_safetensors_device
        from safetensors.torch import load_file

        if not os.path.isfile(model_file):
            raise FileNotFoundError(f"{model_file}: no such checkpoint file")
        try:
            state = load_file(model_file, device=resolve_safetensors_device(map_location))
        except Exception as err:  # SafetensorError, OSError: a truncated or corrupted file
            raise ValueError(
                f"{model_file}: cannot read the checkpoint ({type(err).__name__}: {err}); the "
                "file is truncated or not a safetensors file"
            ) from err
        try:
            model.load_state_dict(state, strict=True)
        except (TypeError, ValueError) as err:
            raise type(err)(f"{model_file}: {err}") from err
        return model

    # ------------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[nn.Parameter]:
        """The trainable parameters (the raw ensemble parameters).

        Returns:
            The parameters that require gradients.
        """
        self._require_model()
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Start a new episode: forget the mode belief and restart the phase counter."""
        self._step = 0
        if self.model is not None:
            self.model.reset()

    def _features(self, state: torch.Tensor, step: torch.Tensor | float) -> torch.Tensor:
        """``[x, φ]`` with ``φ = step / horizon`` when the phase feature is on, else ``x``."""
        model = self._require_model()
        ref = model.ensemble.components.mean
        x = state.to(dtype=ref.dtype, device=ref.device)
        if not self.config.phase_feature:
            return x
        assert self.config.horizon is not None
        phase = torch.as_tensor(step, dtype=ref.dtype, device=ref.device) / self.config.horizon
        phase = phase.expand(x.shape[:-1]).unsqueeze(-1)  # (B, 1)
        return torch.cat([x, phase], dim=-1)

    def _state(self, batch: dict[str, torch.Tensor], event_dims: int = 1) -> torch.Tensor:
        """``observation.state``, checked against the configured state shape (before the phase).

        Raises:
            TypeError: If ``batch`` is not a dict or the state is not a real tensor.
            ValueError: If the key is missing, the state's last dimension is not the configured
                ``D`` or it holds NaN or infinity.
        """
        if not isinstance(batch, Mapping):
            raise TypeError(f"batch must be a dict of tensors, got {type(batch).__name__}")
        if OBS_STATE not in batch:
            raise ValueError(f"batch must hold {OBS_STATE!r}, got keys {sorted(batch)}")
        state, _ = float_data(f"batch[{OBS_STATE!r}]", batch[OBS_STATE])
        dim = self.config.state_dim
        if state.dim() < event_dims or state.shape[-1] != dim:
            raise ValueError(
                f"batch[{OBS_STATE!r}] must have shape (..., {dim}) (the configured "
                f"{OBS_STATE!r}), got {tuple(state.shape)}"
            )
        return state

    def _frame_index(self, batch: dict[str, torch.Tensor], size: int) -> torch.Tensor:
        """Frame index ``(B,)`` of every sample: ``frame_index`` or ``round(timestamp · fps)``."""
        if "frame_index" in batch:
            return batch["frame_index"].reshape(-1)
        if "timestamp" in batch:
            fps = self.config.dataset_fps
            if fps is None:
                assert self.config.dt is not None
                fps = 1.0 / self.config.dt
            return torch.round(batch["timestamp"].reshape(-1).double() * fps)
        if self.config.phase_feature:
            raise ValueError(
                "the batch must hold 'frame_index' or 'timestamp' to compute the phase feature"
            )
        return torch.zeros(size)

    def _step_action(self, x_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One filter + controller step at ``x_n`` ``(B, D)``: ``(normalised action, w)``."""
        model = self._require_model()
        phase_step = min(self._step, self.config.horizon or 0)
        w = model.select_action(self._features(x_n, float(phase_step)))  # (B, Du) velocity
        self._step += 1
        return self._action(x_n.to(w), w), w

    def _arm_obs(
        self,
        batch: dict[str, torch.Tensor],
        joints: torch.Tensor,
        step: torch.Tensor | float,
        *,
        known_phase: bool = False,
    ) -> torch.Tensor:
        """``[q, env_state, (φ)]`` ``(..., n + E (+ 1))`` for the arm feature map.

        ``φ = min(step / horizon, 1)`` is appended with the clock phase, or with
        ``known_phase`` (training frames; the feature map then uses it instead of its
        progress estimator).
        """
        model = self._require_model()
        cfg = self.config
        ref = model.ensemble.components.mean
        parts = [joints.to(dtype=ref.dtype, device=ref.device)]
        if cfg.env_state_dim > 0:
            if OBS_ENV_STATE not in batch:
                raise KeyError(
                    f"batch must hold {OBS_ENV_STATE!r} with feature_map='arm_task', got keys "
                    f"{sorted(batch)}"
                )
            env = batch[OBS_ENV_STATE].to(dtype=ref.dtype, device=ref.device)
            parts.append(env.reshape(*joints.shape[:-1], env.shape[-1]))
        if cfg.phase_feature and (cfg.phase == "clock" or known_phase):
            assert cfg.horizon is not None
            phase = torch.as_tensor(step, dtype=ref.dtype, device=ref.device) / cfg.horizon
            parts.append(phase.clamp(max=1.0).expand(joints.shape[:-1]).unsqueeze(-1))
        return torch.cat(parts, dim=-1)

    def _arm_step(self, batch: dict[str, torch.Tensor], joints: torch.Tensor) -> torch.Tensor:
        """One closed-loop step on the arm: FK features, filter, control, IK; joint targets."""
        model = self._require_model()
        obs = self._arm_obs(batch, joints, float(min(self._step, self.config.horizon or 0)))
        action = model.select_action(obs)  # (B, n) joint targets
        self._step += 1
        return action

    def _train_features(
        self,
        batch: dict[str, torch.Tensor],
        state: torch.Tensor,
        index: int,
        frame: torch.Tensor,
    ) -> torch.Tensor:
        """Features of the frames ``state[:, index]`` (phase ``frame / horizon``)."""
        if not self.config.arm_task:
            return self._features(state[:, index], frame)
        model = self._require_model()
        feature_map = model.feature_map_module
        assert feature_map is not None
        env = batch.get(OBS_ENV_STATE)
        sub = {} if env is None else {OBS_ENV_STATE: env[:, index] if env.dim() == 3 else env}
        if env is not None and env.dim() == 3 and index >= env.shape[1]:
            raise ValueError(f"{OBS_ENV_STATE!r} must hold the pairs, got {tuple(env.shape)}")
        obs = self._arm_obs(sub, state[:, index], frame, known_phase=True)
        return feature_map(obs)  # type: ignore[no-any-return]

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs: Any) -> torch.Tensor:
        """One step of the mode filter (eq. 13) and the controller (eq. 6 or 11).

        Advances the episode: the belief and the phase counter.

        Args:
            batch: Holds ``observation.state`` ``(B, D)`` (or ``(D,)``) of ``B`` environments,
                normalised by the pre-processor.
            **kwargs: Ignored (LeRobot's optional ``noise``).

        Returns:
            Actions ``(B, Du)`` (normalised, for the post-processor) in the floating dtype of
            the observation (the package's dtype rule; an integer observation gives the
            policy's dtype).

        Raises:
            RuntimeError: If the policy has no ensemble yet.
            TypeError: If the observation is not a real tensor.
            ValueError: If ``observation.state`` is missing, not ``(B, D)`` / ``(D,)`` with the
                configured ``D``, or holds NaN or infinity (the message names it). The mode
                belief and the phase counter are then left unchanged.
        """
        self._require_model()
        state = self._acting_state(batch)
        single = state.dim() == 1
        obs = state.unsqueeze(0) if single else state  # (B, D)
        if self.config.arm_task:
            action = self._arm_step(batch, obs)
            action = action.to(dtype=state.dtype if state.is_floating_point() else action.dtype)
            return action[0] if single else action
        action, _ = self._step_action(obs)
        action = action.to(dtype=self._result_dtype(batch, action))
        return action[0] if single else action

    def _acting_state(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The validated state ``(B, D)`` or ``(D,)`` of :meth:`select_action`."""
        state = self._state(batch)
        if state.dim() > 2:
            raise ValueError(
                f"batch[{OBS_STATE!r}] must have shape (B, {self.config.state_dim}) or "
                f"({self.config.state_dim},), got {tuple(state.shape)}"
            )
        return state

    @staticmethod
    def _result_dtype(batch: dict[str, torch.Tensor], action: torch.Tensor) -> torch.dtype:
        """The observation's floating dtype, else the action's (the package's dtype rule)."""
        raw = batch[OBS_STATE]
        floating = isinstance(raw, torch.Tensor) and raw.is_floating_point()
        return raw.dtype if floating else action.dtype

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs: Any) -> torch.Tensor:
        """A look-ahead of ``config.chunk_size`` actions that leaves the episode state unchanged.

        The first action is the one :meth:`select_action` would return for this observation;
        the next ones continue from the model's mean prediction of the next state,
        ``x_n + dt · w / a_x``, with the belief filtered along the predicted states and the
        phase advancing. Afterwards the belief and the phase counter are restored, so a second
        call on the same observation returns the same chunk, and :meth:`select_action`
        continues the episode as if no chunk had been asked for. (``lerobot-eval`` calls
        :meth:`select_action`; a chunk suits LeRobot's asynchronous inference, which executes
        the chunk open-loop.)

        Args:
            batch: See :meth:`select_action`.
            **kwargs: Ignored.

        Returns:
            Actions ``(B, chunk_size, Du)`` (``(chunk_size, Du)`` for an unbatched state).

        Raises:
            RuntimeError: If the policy has no ensemble yet.
            TypeError: See :meth:`select_action`.
            ValueError: See :meth:`select_action`.
        """
        model = self._require_model()
        state = self._acting_state(batch)
        single = state.dim() == 1
        x_n = state.unsqueeze(0) if single else state  # (B, D)
        if self.config.arm_task:  # chunk_size is 1: the next action, episode state restored
            saved, step = model.episode_state(), self._step
            estimator = getattr(model.feature_map_module, "estimator", None)
            progress = None if estimator is None else (estimator.progress, estimator._started)
            try:
                action = self._arm_step(batch, x_n)
            finally:
                model.set_episode_state(saved)
                self._step = step
                if estimator is not None and progress is not None:
                    estimator.progress, estimator._started = progress
            chunk = action.unsqueeze(-2).to(
                dtype=state.dtype if state.is_floating_point() else action.dtype
            )
            return chunk[0] if single else chunk
        saved, step = model.episode_state(), self._step
        actions: list[torch.Tensor] = []
        try:
            for _ in range(self.config.chunk_size):
                action, w = self._step_action(x_n)
                actions.append(action)
                x_n = self._next_state(x_n.to(w), w)
        finally:
            model.set_episode_state(saved)
            self._step = step
        chunk = torch.stack(actions, dim=-2)  # (B, chunk, Du)
        chunk = chunk.to(dtype=self._result_dtype(batch, chunk))
        return chunk[0] if single else chunk

    def forward(
        self, batch: dict[str, torch.Tensor], reduction: str = "mean"
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss: ``nll_weight · NLL (eq. 7) + action_weight · action MSE``.

        The NLL is ``-log P(x_{t+1} | x_t)`` of the whole ensemble under the passive dynamics
        (eq. 7), on the pairs ``observation.state[:, 0]``, ``observation.state[:, 1]``
        (phases ``t / horizon`` and ``(t + 1) / horizon`` when the phase feature is on, ``t``
        the frame index: ``frame_index``, else ``round(timestamp · dataset_fps)``, as LeRobot's
        preprocessor drops ``frame_index``); pairs whose next state is padding
        (``observation.state_is_pad``) are masked out. The action error is the mean squared
        error of the policy's action at ``x_t`` (a fresh mode filter per sample) against
        ``action``.

        Args:
            batch: A LeRobot training batch: ``observation.state`` ``(B, 2, D)`` (``(B, D)``
                without the NLL term), ``action`` ``(B, Du)``, ``timestamp`` or ``frame_index``
                ``(B,)``, optionally ``observation.state_is_pad`` ``(B, 2)``.
            reduction: ``"mean"`` (a scalar) or ``"none"`` (per-sample losses ``(B,)``).

        Returns:
            ``(loss, info)`` with ``info`` holding the scalar terms ``"nll"`` and/or
            ``"action_mse"``.

        Raises:
            ValueError: On an unknown ``reduction`` or a batch without the pairs the NLL needs.
        """
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        model = self._require_model()
        cfg = self.config
        state = self._state(batch)
        ref = model.ensemble.components.mean
        frame_t = self._frame_index(batch, state.shape[0]).to(dtype=ref.dtype, device=ref.device)
        x_now = state[:, 0] if state.dim() == 3 else state  # (B, D)
        per_sample = torch.zeros(state.shape[0], dtype=ref.dtype, device=ref.device)
        info: dict[str, float] = {}
        if cfg.nll_weight > 0:
            if state.dim() != 3 or state.shape[1] < 2:
                raise ValueError(
                    f"{OBS_STATE!r} must have shape (B, 2, D) (observation_delta_indices = "
                    f"[0, 1]) for the NLL term, got {tuple(state.shape)}"
                )
            pad = batch.get(f"{OBS_STATE}_is_pad")
            valid = (
                torch.ones_like(per_sample)
                if pad is None
                else (~pad[:, 1].bool()).to(dtype=ref.dtype, device=ref.device)
            )  # (B,)
            x = self._train_features(batch, state, 0, frame_t)
            x_next = self._train_features(batch, state, 1, frame_t + 1)
            ll = transition_log_likelihood(model.ensemble, model.dynamics, x, x_next)  # (B,)
            nll = -torch.where(valid > 0, ll, torch.zeros_like(ll))
            mean_nll = nll.sum() / valid.sum().clamp_min(1.0)
            info["nll"] = float(mean_nll.detach())
            per_sample = per_sample + cfg.nll_weight * nll * valid.numel() / valid.sum().clamp_min(
                1.0
            )
        if cfg.action_weight > 0:
            if ACTION not in batch:
                raise ValueError(f"batch must hold {ACTION!r} for the action term")
            target = batch[ACTION].to(dtype=ref.dtype, device=ref.device)  # (B, Du)
            model.reset(batch_size=x_now.shape[0])
            x_now = x_now.to(dtype=ref.dtype, device=ref.device)
            if cfg.arm_task:  # joint targets through FK, control and IK (differentiable)
                env_now = {
                    key: value[:, 0] if value.dim() == 3 else value
                    for key, value in batch.items()
                    if key == OBS_ENV_STATE
                }
                # the frames' known phases t / horizon (also with phase="progress")
                predicted = model(self._arm_obs(env_now, x_now, frame_t, known_phase=True))
            else:
                predicted = self._action(x_now, model(self._features(x_now, frame_t)))  # (B, Du)
            model.reset()
            err = (predicted - target).pow(2).mean(-1)  # (B,)
            info["action_mse"] = float(err.detach().mean())
            per_sample = per_sample + cfg.action_weight * err
        if reduction == "none":
            return per_sample, info
        return per_sample.mean(), info
