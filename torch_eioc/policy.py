"""The EIOC policy: observation → features → mode belief (eq. 13) → control (eq. 6 or 11).

:class:`EIOCPolicy` is a plain :class:`torch.nn.Module` that owns a learned cost-to-go ensemble,
the agent's passive dynamics, a :class:`~torch_eioc.belief.ModeBeliefFilter` and a feature map,
and turns a batch of observations into a batch of actions, one environment step at a time
(Fig. 6 of the paper). It keeps the filtered mode belief between calls; :meth:`EIOCPolicy.reset`
starts a new episode.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import torch
from torch import nn

from torch_eioc._validation import (
    ValidatedModule,
    check_bool,
    check_choice,
    check_int,
    check_overflow,
    float_data,
)
from torch_eioc.belief import ModeBeliefFilter
from torch_eioc.control import (
    _check_solver_options,
    _fast_accurate,
    _fast_features,
    _fast_lq_model,
    _fast_lq_solve,
    _fast_mode_costs,
    _FastLQ,
    _lq_model,
    _lq_solve,
    _LQModel,
    _model_costs,
    _segment_lse,
    _subset_model,
    soft_min_control,
)
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = ["EIOCPolicy"]

_CONTROLLERS = ("belief", "mixture", "fixed")


class _Cache(NamedTuple):
    refs: list[torch.Tensor]  # keeps the storages alive, so their addresses stay unique
    key: tuple[object, ...]  # the scale floor and (data_ptr, version) of every tensor used
    model: _LQModel
    mode_models: tuple[_LQModel, ...]
    fast: dict[torch.dtype, _FastLQ]  # the expanded weights, built on first use per dtype


class EIOCPolicy(ValidatedModule):
    """Adaptive policy of Sec. 5: track the task mode and control towards its cost-to-go.

    Every call observes ``obs``, maps it to features ``x = feature_map(obs)`` (the space of the
    ensemble and the dynamics), updates the log-belief over the ``S`` modes with eq. (13) using
    ``J_s(x)`` as evidence (the observed state is the ``x'`` reached by the previous action; the
    first call after :meth:`reset` corrects the filter's prior, without a transition), and
    returns the control of the chosen ``controller``:

    * ``"belief"``: eq. (6) for the believed mode, :func:`~torch_eioc.control.lq_control` with
      the most probable mode, or with ``belief_weighted=True`` the belief-weighted objective
      ``½ uᵀ R u + Σ_s b_s J_s(f(x) + B u)``;
    * ``"mixture"``: the soft-min controller of eq. (11),
      :func:`~torch_eioc.control.soft_min_control` (the belief is still tracked);
    * ``"fixed"``: eq. (6) for the fixed ``mode``, ignoring the belief.

    :meth:`select_action` runs under ``torch.no_grad()`` (acting); :meth:`forward` computes the
    same action with autograd (fine-tuning by an action loss): the action is differentiable in
    the ensemble parameters and, through the belief, in the filter's transition logits. The
    ``argmax`` mode choice is piecewise constant, so with ``controller="belief"`` gradients reach
    the transition logits only when ``belief_weighted=True`` (or through the
    ``"mixture"``/``"fixed"`` controllers not at all). Across calls of :meth:`forward` the
    belief keeps its graph (back-propagation through the episode, as in a recurrent network);
    call :meth:`reset` or :meth:`detach_belief` before back-propagating a second time.

    The belief ``log_belief`` is a non-persistent buffer: it moves with ``.to()`` but is not in
    the ``state_dict``, which holds the parameters and buffers of the ensemble, the dynamics,
    the filter and the feature and action maps only (the episode state is not a model
    parameter). After
    :meth:`load_state_dict` into a freshly built policy and :meth:`reset`, the actions are
    bit-for-bit those of the original. ``load_state_dict`` validates the state dict first (see
    :func:`torch_eioc._validation.load_state_dict_safely`) and leaves the policy unchanged if it
    is invalid. Observations are converted to the dtype and device of
    the ensemble.

    Speed: :meth:`select_action` caches everything that depends only on the parameters
    (precisions, ``Bᵀ Λ_k B``, ``(R + Bᵀ Λ_k B)⁻¹``, within-mode weights, and the weights of the
    expanded quadratics below) until a parameter or buffer of the ensemble or the dynamics
    changes (in place, by ``load_state_dict`` or by ``.to()``). Without autograd every
    component cost is a quadratic in ``[x - c, 1]``, so the evidence ``J_s(x)`` (the values of
    ``ensemble.mode_costs``) and, for the ``"belief"`` and ``"fixed"`` controllers, the control
    terms at ``f(x)`` are one matrix product each, and the Newton iteration of
    :func:`~torch_eioc.control.lq_control` runs in the control space on each believed mode's
    components only (the states grouped by mode). The expansion rounds to about
    ``eps (sqrt(λ_max) ‖x - c‖ + ‖μ_k - c‖_Λ)²``; where that could exceed ``1e-3`` (states far
    from the components for the dtype) the step is computed in float64, or, if even that is
    not enough, with the exact per-component path that :meth:`forward` uses. The result is the
    same as :meth:`forward`'s up to rounding.

    Args:
        ensemble: The cost-to-go ensemble over features of dimension ``D`` with ``S`` modes.
        dynamics: Passive dynamics over the same ``D`` features, control dimension ``Du``.
        belief_filter: The mode filter (``n_modes == S``); by default a sticky transition
            (``T_ii = 0.9``, learnable logits) with a uniform prior, in the ensemble's dtype.
        controller: ``"belief"``, ``"mixture"`` or ``"fixed"``.
        mode: The mode of the ``"fixed"`` controller, in ``[0, S)`` (required for it).
        feature_map: Maps observations ``(..., D_obs)`` to features ``(..., D)``; an
            ``nn.Module`` is registered as a submodule. Identity if ``None``. E.g.
            :class:`~torch_eioc.features.ArmTaskFeatures` (joints → task space via FK + phase).
        action_map: Maps ``(obs, features, u)`` to the action the environment takes, e.g.
            :class:`~torch_eioc.features.TaskToJointAction` (task-space control → joint
            targets via DLS IK); registered as a submodule. The control ``u`` itself if
            ``None``. :meth:`reset` also calls ``reset()`` of either map if it has one.
        belief_weighted: Use the belief-weighted objective in the ``"belief"`` controller.
        max_iter: Newton iterations of :func:`~torch_eioc.control.lq_control` (``>= 1``).
        tol: Its relative step tolerance (``> 0``); ``sqrt(eps)`` of the dtype if ``None``.
        n_starts: Its number of single-component starting points (``>= 0``); ``1`` skips
            comparing them (faster, occasionally a worse local minimum).

    Raises:
        TypeError: If ``ensemble``, ``dynamics``, ``belief_filter``, ``feature_map`` or
            ``action_map`` has the wrong type.
        ValueError: If ``controller`` is unknown, ``mode`` is missing for ``"fixed"`` or out of
            range, the filter's ``n_modes`` differs from the ensemble's, the dynamics'
            state dimension differs from the ensemble's, or a solver option is out of range.
    """

    log_belief: torch.Tensor

    def __init__(
        self,
        ensemble: CostToGoEnsemble,
        dynamics: PassiveDynamics,
        *,
        belief_filter: ModeBeliefFilter | None = None,
        controller: str = "belief",
        mode: int | None = None,
        feature_map: nn.Module | Callable[[torch.Tensor], torch.Tensor] | None = None,
        action_map: nn.Module | None = None,
        belief_weighted: bool = False,
        max_iter: int = 20,
        tol: float | None = None,
        n_starts: int = 4,
    ) -> None:
        super().__init__()
        if not isinstance(ensemble, CostToGoEnsemble):
            raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
        if not isinstance(dynamics, PassiveDynamics):
            raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
        if dynamics.state_dim != ensemble.dim:
            raise ValueError(
                f"dynamics.state_dim ({dynamics.state_dim}) must equal the ensemble dimension "
                f"({ensemble.dim})"
            )
        if dynamics.dtype != ensemble.components.mean.dtype:
            raise TypeError(
                f"dynamics must have the ensemble's dtype {ensemble.components.mean.dtype}, got "
                f"{dynamics.dtype}; convert one of them with .to(dtype)"
            )
        check_choice("controller", controller, _CONTROLLERS)
        check_bool("belief_weighted", belief_weighted)
        n_modes = ensemble.n_modes
        if mode is not None and (
            isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < n_modes
        ):
            raise ValueError(f"mode must be an integer in [0, {n_modes}), got {mode!r}")
        if controller == "fixed" and mode is None:
            raise ValueError("mode must be given (an integer in [0, S)) for controller='fixed'")
        ref = ensemble.components.mean
        if belief_filter is None:
            prior = torch.full((n_modes,), 1.0 / n_modes, dtype=ref.dtype, device=ref.device)
            belief_filter = ModeBeliefFilter.sticky(n_modes, 0.9, prior=prior)
        elif not isinstance(belief_filter, ModeBeliefFilter):
            raise TypeError(
                f"belief_filter must be a ModeBeliefFilter, got {type(belief_filter).__name__}"
            )
        if belief_filter.n_modes != n_modes:
            raise ValueError(
                f"belief_filter must have n_modes={n_modes} (the ensemble's), "
                f"got {belief_filter.n_modes}"
            )
        _check_solver_options(max_iter, tol, n_starts, ref.dtype)
        if feature_map is not None and not callable(feature_map):
            raise TypeError(f"feature_map must be callable, got {type(feature_map).__name__}")
        if action_map is not None and not isinstance(action_map, nn.Module):
            raise TypeError(
                f"action_map must be an nn.Module or None, got {type(action_map).__name__}"
            )
        self.ensemble = ensemble
        self.dynamics = dynamics
        self.belief_filter = belief_filter
        self.feature_map_module: nn.Module | None = (
            feature_map if isinstance(feature_map, nn.Module) else None
        )
        self._feature_fn: Callable[[torch.Tensor], torch.Tensor] | None = (
            None if isinstance(feature_map, nn.Module) else feature_map
        )
        self.action_map = action_map
        self.controller = controller
        self.mode = mode
        self.belief_weighted = bool(belief_weighted)
        self.max_iter = max_iter
        self.tol = tol
        self.n_starts = n_starts
        self._started = False
        self._batch_shape: tuple[int, ...] | None = None
        self._cache: _Cache | None = None
        self.register_buffer("log_belief", belief_filter.initial_log_belief(), persistent=False)

    # ------------------------------------------------------------------ episode state
    @property
    def n_modes(self) -> int:
        """Number of modes ``S``."""
        return self.ensemble.n_modes

    @property
    def belief(self) -> torch.Tensor:
        """Current mode probabilities ``(B, S)`` (``(S,)`` unbatched; the prior before a call)."""
        return self.log_belief.exp()

    def reset(self, batch_size: int | None = None) -> None:
        """Start a new episode: forget the belief; the next call starts from the prior.

        Args:
            batch_size: Number of environments ``B`` of the coming observations ``(B, D_obs)``;
                ``None`` takes the batch shape of the next observation (which may be
                unbatched, ``(D_obs,)``).

        Raises:
            ValueError: If ``batch_size`` is not a positive integer or ``None``.
        """
        if batch_size is not None:
            check_int("batch_size", batch_size, 1)
        self._batch_shape = None if batch_size is None else (batch_size,)
        self._started = False
        prior = self.belief_filter.initial_log_belief(self._batch_shape or ())
        self.log_belief = prior.to(self.log_belief.device)
        for module in (self.feature_map_module, self.action_map):
            reset = getattr(module, "reset", None)
            if callable(reset):
                reset()

    def detach_belief(self) -> None:
        """Cut the autograd history of the belief (truncated back-propagation through time)."""
        self.log_belief = self.log_belief.detach()

    def episode_state(self) -> tuple[torch.Tensor, bool, tuple[int, ...] | None]:
        """The episode state (log-belief, started, batch shape), for :meth:`set_episode_state`.

        The state of a stateful ``feature_map`` or ``action_map`` (one with ``reset``) is not
        part of it.

        Returns:
            An opaque tuple; the log-belief tensor is not copied (steps replace it).
        """
        return self.log_belief, self._started, self._batch_shape

    def set_episode_state(self, state: tuple[torch.Tensor, bool, tuple[int, ...] | None]) -> None:
        """Restore an episode state saved by :meth:`episode_state` (e.g. after a look-ahead).

        Args:
            state: The tuple returned by :meth:`episode_state`.
        """
        self.log_belief, self._started, self._batch_shape = state

    # ------------------------------------------------------------------ acting
    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """Map observations to the ensemble's features.

        Args:
            obs: Observations ``(..., D_obs)``.

        Returns:
            Features ``(..., D)`` in the ensemble's dtype and on its device.

        Raises:
            TypeError: If ``obs`` is not a real tensor.
            ValueError: If ``obs`` is 0-dimensional or holds NaN or infinity, or the features
                do not have shape ``(..., D)`` with the batch shape of ``obs`` or are not finite.
        """
        ref = self.ensemble.components.mean
        obs = float_data("obs", obs, ref.dtype)[0]
        if obs.dim() < 1:
            raise ValueError(f"obs must have shape (..., D_obs), got {tuple(obs.shape)}")
        obs = obs.to(device=ref.device)
        fn = self.feature_map_module if self.feature_map_module is not None else self._feature_fn
        x = obs if fn is None else fn(obs)
        dim = self.ensemble.dim
        if not isinstance(x, torch.Tensor) or x.shape != (*obs.shape[:-1], dim):
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(
                f"obs must map to features of shape (..., {dim}) = {(*obs.shape[:-1], dim)}; "
                f"obs has shape {tuple(obs.shape)} and its features {got}"
            )
        if fn is not None:
            float_data("feature_map(obs)", x)
        return x

    def _model_tensors(self) -> list[torch.Tensor]:
        """The tensors :func:`~torch_eioc.control._lq_model` reads (the cache key)."""
        comps = self.ensemble.components
        return [
            comps.mean,
            comps.raw_scale_tril,
            comps.weight_logits,
            comps.mode_index,
            comps.tril_mask,
            self.dynamics.B,
            self.dynamics.R,
        ]

    def _model(self) -> tuple[_LQModel, tuple[_LQModel, ...] | None]:
        """Parameter-only control terms; cached between :meth:`select_action` calls.

        Under autograd they are rebuilt on every call (so gradients flow). Without it the cache
        is keyed by the storage and the in-place version counter of every parameter and buffer
        it depends on (an optimiser step, ``load_state_dict`` or ``.to()`` invalidates it) and
        keeps those storages alive, so a freed address cannot be reused by a new tensor.
        """
        if torch.is_grad_enabled():
            return _lq_model(self.ensemble, self.dynamics), None
        tensors = self._model_tensors()
        key = (
            self.ensemble.components.scale_floor,
            *((t.data_ptr(), t._version) for t in tensors),
        )
        if self._cache is None or self._cache.key != key:
            model = _lq_model(self.ensemble, self.dynamics)
            subsets = tuple(_subset_model(model, s) for s in range(self.n_modes))
            self._cache = _Cache([t.detach() for t in tensors], key, model, subsets, {})
        return self._cache.model, self._cache.mode_models

    def _fast_terms(
        self, points: torch.Tensor
    ) -> tuple[_FastLQ, torch.Tensor, torch.Tensor] | None:
        """Expanded weights and the features ``x1``, ``φ`` of ``points`` ``(M, D)``, if accurate.

        Tried in the points' dtype, then (for a lower precision, off MPS) in float64; ``None``
        if neither is accurate enough (the exact path is then used). Needs the cache.
        """
        assert self._cache is not None
        dtypes = [points.dtype]
        if points.dtype != torch.float64 and points.device.type != "mps":
            dtypes.append(torch.float64)
        for dtype in dtypes:
            fm = self._cache.fast.get(dtype)
            if fm is None:
                fm = self._cache.fast[dtype] = _fast_lq_model(self._cache.model, dtype)
            x1, phi = _fast_features(fm, points.to(dtype))
            if _fast_accurate(fm, x1):
                return fm, x1, phi
        return None

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        """One step; on any error the episode state (belief, batch shape) is left as it was."""
        episode = (self.log_belief, self._started, self._batch_shape)
        try:
            u = self._act_unchecked(obs)
            if not bool(torch.isfinite(u).all()):
                raise FloatingPointError(
                    "the controller produced a non-finite action for finite observations; the "
                    "belief was left unchanged"
                )
        except BaseException:
            self.log_belief, self._started, self._batch_shape = episode
            raise
        floating = isinstance(obs, torch.Tensor) and obs.is_floating_point()
        return u.to(obs.dtype) if floating else u

    def _act_unchecked(self, obs: torch.Tensor) -> torch.Tensor:
        x = self.features(obs)
        batch = tuple(x.shape[:-1])
        if self._started and batch != tuple(self.log_belief.shape[:-1]):
            raise ValueError(
                f"obs must have the batch shape of this episode "
                f"{tuple(self.log_belief.shape[:-1])}, got {batch}; call reset() to change it"
            )
        if not self._started and self._batch_shape is not None and batch != self._batch_shape:
            raise ValueError(
                f"obs must have batch shape {self._batch_shape} (set by reset), got {batch}"
            )
        model, mode_models = self._model()
        dim = self.ensemble.dim
        x_flat = x.reshape(-1, dim)  # (N, D)
        n_batch = x_flat.shape[0]
        f = self.dynamics._f_of(x_flat)  # (N, D); x_flat is validated by features()
        fast_control = self.controller != "mixture" and not self.belief_weighted
        # the evidence at x and (for the LQ controllers) the control terms at f(x)
        points = torch.cat([x_flat, f]) if fast_control else x_flat  # (2N or N, D)
        fast = None if torch.is_grad_enabled() else self._fast_terms(points)
        if fast is not None:  # expanded quadratics: one product for all components
            fm, x1, phi = fast
            costs = _fast_mode_costs(fm, phi[:n_batch]).to(x.dtype).reshape(*batch, self.n_modes)
            terms = None
        else:  # component costs at x (evidence) and at f(x) (control) in one product
            comp_costs, comp_y = _model_costs(model, torch.cat([x_flat, f]))  # (2N, K), (K, 2N, D)
            log_w_costs = model.log_w_mode - comp_costs[:n_batch]
            costs = -_segment_lse(log_w_costs, model.pad).reshape(*batch, self.n_modes)
            terms = (comp_costs[n_batch:], comp_y[:, n_batch:])
        check_overflow("obs", costs, self.n_modes)  # finite obs, overflowing evidence
        if self._started:
            log_belief = self.belief_filter.step(self.log_belief, costs)
        else:
            prior = self.belief_filter.initial_log_belief(batch).to(x.device)
            log_belief = self.belief_filter.correct(prior, costs)
        self.log_belief = log_belief
        self._started = True
        self._batch_shape = batch
        if self.controller == "mixture":
            return self._to_action(obs, x, soft_min_control(self.ensemble, self.dynamics, x))
        tol = torch.finfo(x.dtype).eps ** 0.5 if self.tol is None else self.tol
        choice: int | torch.Tensor | None
        beta: torch.Tensor | None = None
        if self.controller == "fixed":
            assert self.mode is not None
            choice = self.mode
        elif self.belief_weighted:
            choice, beta = None, log_belief.reshape(-1, self.n_modes).exp()  # (N, S)
        else:
            choice = log_belief.reshape(-1, self.n_modes).argmax(-1)  # (N,)
        if fast is not None and fast_control:
            if isinstance(choice, torch.Tensor):
                mode = choice
            else:
                assert choice is not None
                mode = torch.full((n_batch,), choice, dtype=torch.long, device=x.device)
            u = _fast_lq_solve(
                fm,
                x1[n_batch:],
                phi[n_batch:],
                mode,
                max_iter=self.max_iter,
                tol=tol,
                n_starts=self.n_starts,
            ).to(x.dtype)
        else:
            u = _lq_solve(
                model,
                f,
                mode=choice,
                beta=beta,
                max_iter=self.max_iter,
                tol=tol,
                n_starts=self.n_starts,
                mode_models=mode_models,
                terms=terms,
            )
        return self._to_action(obs, x, u.reshape(*batch, self.dynamics.control_dim))

    def _to_action(self, obs: torch.Tensor, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The action map's output for the control ``u`` at features ``x``, or ``u``."""
        if self.action_map is None:
            return u
        action = self.action_map(obs, x, u)
        if not isinstance(action, torch.Tensor) or action.shape[:-1] != u.shape[:-1]:
            got = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action)
            raise ValueError(
                f"action_map must return actions of shape {(*u.shape[:-1], '...')}, got {got}"
            )
        return action

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """One differentiable policy step (updates the belief).

        Args:
            obs: Finite observations ``(B, D_obs)`` of ``B`` environments, or one ``(D_obs,)``.

        Returns:
            Actions ``(B, Du)`` (``(Du,)`` unbatched; the action map's size with one) with
            autograd history, in ``obs``'s floating dtype (computed in the ensemble's; an
            integer ``obs`` gives the ensemble's dtype).

        Raises:
            TypeError: If ``obs`` is not a real tensor.
            ValueError: If ``obs`` holds NaN or infinity, the features have the wrong size or
                the batch shape differs from the episode's. The belief is then unchanged.
            FloatingPointError: If the controller fails to produce a finite action (never a
                NaN action); the belief is then unchanged.
        """
        return self._act(obs)

    def select_action(self, obs: torch.Tensor) -> torch.Tensor:
        """One policy step without autograd (updates the belief).

        NaN policy: a non-finite observation raises ``ValueError`` naming ``obs`` and leaves
        the belief (and the episode's step state) as it was, so the caller may skip the frame
        and continue the episode; an action is never NaN.

        Args:
            obs: Finite observations ``(B, D_obs)`` of ``B`` environments, or one ``(D_obs,)``.

        Returns:
            Actions ``(B, Du)`` (``(Du,)`` unbatched; the action map's size with one) in
            ``obs``'s floating dtype (see :meth:`forward`).

        Raises:
            TypeError: If ``obs`` is not a real tensor.
            ValueError: If ``obs`` holds NaN or infinity, the features have the wrong size or
                the batch shape differs from the episode's (the belief is then unchanged).
            FloatingPointError: See :meth:`forward`.
        """
        with torch.no_grad():
            return self._act(obs)

    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Check that a state dict's modes fit the filter and the fixed mode.

        Raises:
            ValueError: If the stored ``mode_index`` implies another number of modes than the
                belief filter's, or fewer than the fixed ``mode`` needs.
        """
        key = prefix + "ensemble.components.mode_index"
        index = state_dict.get(key)
        if not isinstance(index, torch.Tensor) or index.numel() == 0 or index.is_floating_point():
            return
        n_modes = int(index.max()) + 1
        if n_modes != self.belief_filter.n_modes:
            raise ValueError(
                f"state_dict[{key!r}] defines {n_modes} modes, but this policy's belief filter "
                f"has {self.belief_filter.n_modes}"
            )
        if self.mode is not None and self.mode >= n_modes:
            raise ValueError(
                f"state_dict[{key!r}] defines {n_modes} modes, fewer than the fixed mode "
                f"{self.mode} needs"
            )

    def extra_repr(self) -> str:
        """Summary shown by ``print(module)``."""
        return (
            f"controller={self.controller!r}, mode={self.mode}, "
            f"belief_weighted={self.belief_weighted}, n_modes={self.n_modes}"
        )
