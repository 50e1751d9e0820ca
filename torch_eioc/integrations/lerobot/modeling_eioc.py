"""The ``eioc`` LeRobot policy: :class:`torch_eioc.policy.EIOCPolicy` as a ``PreTrainedPolicy``.

Life cycle under LeRobot:

* **Initialisation by EM.** LeRobot trains by gradients only, but an ensemble must not start
  from random Gaussians. When ``lerobot-train`` builds a fresh policy it passes the training
  dataset's metadata (``dataset_meta``) to ``__init__``; the policy then reads the dataset from
  ``dataset_meta.root`` with :func:`torch_eioc.data.lerobot.load_demonstrations` and runs
  Algorithm 2 (:meth:`torch_eioc.learn.EnsembleIOC.fit`) on it, before any gradient step. The
  fit also fills in ``config.dt`` (``1 / fps``) and ``config.horizon`` (the aligned ``T``).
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
  when ``phase_feature`` is on, and runs one step of the mode filter and controller.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import nn

from torch_eioc.belief import ModeBeliefFilter
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import LinearDynamics, PassiveDynamics, transition_log_likelihood
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.integrations.lerobot.configuration_eioc import LeRobotEIOCConfig
from torch_eioc.learn import EnsembleIOC, FitReport
from torch_eioc.policy import EIOCPolicy

__all__ = ["LeRobotEIOCPolicy"]

_PREFIX = "model.ensemble.components."
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


class LeRobotEIOCPolicy(PreTrainedPolicy):  # type: ignore[misc]
    """LeRobot policy wrapping :class:`~torch_eioc.policy.EIOCPolicy` (see the module docs).

    Attributes:
        config: The :class:`LeRobotEIOCConfig`.
        model: The wrapped :class:`~torch_eioc.policy.EIOCPolicy` (ensemble, dynamics, mode
            filter), or ``None`` until it is fitted or loaded.
        fit_report: The :class:`~torch_eioc.learn.FitReport` of the initial fit, if it ran here.
    """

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
            dataset_stats: Dataset statistics (unused: states and actions are not normalised).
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
        self._step = 0
        if dataset_meta is not None and config.pretrained_path is None:
            self.fit(dataset_meta)

    # ------------------------------------------------------------------ building
    def _base_dynamics(self, dtype: torch.dtype, device: torch.device | None) -> PassiveDynamics:
        """``x' = x + dt·u`` with ``R = control_cost · I`` on the ``D`` state dimensions."""
        cfg = self.config
        if cfg.dt is None:
            raise ValueError(
                "config.dt is unknown: fit the policy on a dataset (which sets dt = 1 / fps) or "
                "set --policy.dt"
            )
        eye = torch.eye(cfg.state_dim, dtype=dtype, device=device)
        return LinearDynamics(
            eye,
            cfg.dt * eye,
            cfg.control_cost * eye,
            sigma2=cfg.noise_scale,
            floor=cfg.noise_floor,
        )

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
        expected = cfg.state_dim + int(cfg.phase_feature)
        if ensemble.dim != expected:
            raise ValueError(
                f"the ensemble must have dimension {expected} (state_dim "
                f"{'+ phase ' if cfg.phase_feature else ''}), got {ensemble.dim}"
            )
        n_modes = ensemble.n_modes
        prior = torch.full((n_modes,), 1.0 / n_modes, dtype=ref.dtype, device=ref.device)
        belief = ModeBeliefFilter(
            n_modes,
            transition=cfg.belief_transition,
            stickiness=cfg.stickiness,
            prior=prior,
            learnable=False,
        )
        bound = None
        if cfg.control_bound is not None:
            bound = torch.full(
                (cfg.action_dim,), cfg.control_bound, dtype=ref.dtype, device=ref.device
            )
        self.model = EIOCPolicy(
            ensemble,
            self._dynamics(ref.dtype, ref.device),
            belief_filter=belief,
            controller=cfg.controller,
            mode=cfg.mode,
            belief_weighted=cfg.belief_weighted,
            lqr_horizon=cfg.horizon if cfg.controller == "lqr" else None,
            u_lower=None if bound is None else -bound,
            u_upper=bound,
        )
        self._step = 0

    def fit(self, dataset_meta: Any) -> FitReport:
        """Initialise the ensemble by Algorithm 2 on the dataset of ``dataset_meta``.

        Reads ``observation.state`` of the dataset stored at ``dataset_meta.root`` (the
        episodes ``config.fit_episodes``, phase-aligned to ``config.horizon`` transitions or
        the longest episode), sets ``config.dt = 1 / fps`` if unset and ``config.horizon`` to
        the aligned ``T``, and fits the ensemble with the exact likelihood of the configured
        dynamics.

        Args:
            dataset_meta: A ``LeRobotDatasetMetadata`` (``repo_id``, ``root``, ``fps``).

        Returns:
            The fit report (also stored as :attr:`fit_report`).

        Raises:
            FileNotFoundError: If the dataset is not stored locally at ``dataset_meta.root``.
            ValueError: If the dataset or the fit is unsuitable (see ``load_demonstrations``
                and ``EnsembleIOC.fit``).
        """
        from torch_eioc.data.lerobot import load_demonstrations

        cfg = self.config
        dtype = _DTYPES[cfg.fit_dtype]
        demos = load_demonstrations(
            dataset_meta.repo_id,
            root=dataset_meta.root,
            state_key=OBS_STATE,
            action_key=None,
            episodes=cfg.fit_episodes,
            horizon=cfg.horizon,
            dtype=dtype,
        )
        if cfg.dt is None:
            cfg.dt = 1.0 / float(dataset_meta.fps)
        cfg.dataset_fps = float(dataset_meta.fps)
        cfg.horizon = demos.horizon
        ensemble, report = EnsembleIOC(cfg.eioc_config()).fit(
            demos, self._base_dynamics(dtype, None)
        )
        self._set_ensemble(ensemble)
        self.fit_report = report
        return report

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
        read from ``model.ensemble.components.*``. Only the ensemble is learned: after loading,
        the passive dynamics, the mode filter and the controller are rebuilt from the config,
        so command-line overrides of those fields (``--policy.controller=mixture``,
        ``--policy.belief_transition=identity``, ...) take effect on a loaded policy.

        Args:
            state_dict: A state dict saved from a :class:`LeRobotEIOCPolicy`.
            strict: Passed to ``nn.Module.load_state_dict``.
            assign: Passed to ``nn.Module.load_state_dict``.

        Returns:
            ``nn.Module.load_state_dict``'s named tuple of missing and unexpected keys.

        Raises:
            KeyError: If the state dict has no ``model.ensemble.components.mean``.
        """
        key = _PREFIX + "mean"
        if key not in state_dict:
            raise KeyError(f"state_dict has no {key!r}; it is not an eioc policy checkpoint")
        mean = state_dict[key]  # (K, D)
        modes = state_dict[_PREFIX + "mode_index"]
        members = state_dict[_PREFIX + "member_index"]
        current = None if self.model is None else self.model.ensemble.components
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
                ((1.0 + 2.0 * floor) * eye).expand(mean.shape[0], -1, -1),
                mode_index=modes.to(mean.device),
                member_index=members.to(mean.device),
                scale_floor=floor,
            )
            self._set_ensemble(CostToGoEnsemble(components))
        result = super().load_state_dict(state_dict, strict=strict, assign=assign)
        # Only the ensemble is learned; dynamics and filter follow the (possibly overridden)
        # config, e.g. `lerobot-eval --policy.path=... --policy.belief_transition=identity`.
        assert self.model is not None
        self._set_ensemble(self.model.ensemble)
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

        state = load_file(model_file, device=resolve_safetensors_device(map_location))
        model.load_state_dict(state, strict=True)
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

    @staticmethod
    def _state(batch: dict[str, torch.Tensor]) -> torch.Tensor:
        if OBS_STATE not in batch:
            raise KeyError(f"batch must hold {OBS_STATE!r}, got keys {sorted(batch)}")
        return batch[OBS_STATE]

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

    @torch.no_grad()
    def select_action(self, batch: dict[str, torch.Tensor], **kwargs: Any) -> torch.Tensor:
        """One step of the mode filter (eq. 13) and the controller (eq. 6 or 11).

        Args:
            batch: Holds ``observation.state`` ``(B, D)`` (or ``(D,)``) of ``B`` environments.
            **kwargs: Ignored (LeRobot's optional ``noise``).

        Returns:
            Actions ``(B, Du)`` in the dtype of the observation.

        Raises:
            RuntimeError: If the policy has no ensemble yet.
        """
        state = self._state(batch)
        model = self._require_model()
        single = state.dim() == 1
        obs = state.unsqueeze(0) if single else state  # (B, D)
        phase_step = min(self._step, self.config.horizon or 0)
        action = model.select_action(self._features(obs, float(phase_step)))  # (B, Du)
        self._step += 1
        action = action.to(dtype=state.dtype if state.is_floating_point() else action.dtype)
        return action[0] if single else action

    def predict_action_chunk(self, batch: dict[str, torch.Tensor], **kwargs: Any) -> torch.Tensor:
        """A chunk of one action (the policy is closed-loop; this advances the filter).

        Args:
            batch: See :meth:`select_action`.
            **kwargs: Ignored.

        Returns:
            Actions ``(B, 1, Du)``.
        """
        action = self.select_action(batch)
        return action.unsqueeze(-2)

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
            x = self._features(state[:, 0], frame_t)
            x_next = self._features(state[:, 1], frame_t + 1)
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
            predicted = model(self._features(x_now, frame_t))  # (B, Du)
            model.reset()
            err = (predicted - target).pow(2).mean(-1)  # (B,)
            info["action_mse"] = float(err.detach().mean())
            per_sample = per_sample + cfg.action_weight * err
        if reduction == "none":
            return per_sample, info
        return per_sample.mean(), info
