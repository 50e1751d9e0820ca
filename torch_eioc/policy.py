"""The EIOC policy: observation → features → mode belief (eq. 13) → control (eq. 6 or 11).

:class:`EIOCPolicy` is a plain :class:`torch.nn.Module` that owns a learned cost-to-go ensemble,
the agent's passive dynamics, a :class:`~torch_eioc.belief.ModeBeliefFilter` and a feature map,
and turns a batch of observations into a batch of actions, one environment step at a time
(Fig. 6 of the paper). It keeps the filtered mode belief between calls; :meth:`EIOCPolicy.reset`
starts a new episode.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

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
from torch_eioc.belief import ModeBeliefFilter, mode_log_partition
from torch_eioc.control.phase_lqr import PhaseLQRController
from torch_eioc.control.solver import MixtureSolver, check_solver_options
from torch_eioc.dynamics import PassiveDynamics, check_dynamics
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.intent import GateState, IntentGate

__all__ = ["EIOCPolicy"]

_CONTROLLERS = ("belief", "mixture", "fixed", "lqr")
_EVIDENCE = ("state", "transition")
# (log-belief, started, batch shape, log Z_s of the previous features or None, the intent
# gate's state or None)
_EpisodeState = tuple[
    torch.Tensor, bool, tuple[int, ...] | None, torch.Tensor | None, GateState | None
]
# the same without the gate's state (saved before the intent gate existed)
_OldEpisodeState = tuple[torch.Tensor, bool, tuple[int, ...] | None, torch.Tensor | None]
_COMPILE_MAX_BATCH = 16  # larger batches: the eager step is faster than inductor's CPU code


class EIOCPolicy(ValidatedModule):
    """Adaptive policy of Sec. 5: track the task mode and control towards its cost-to-go.

    Every call observes ``obs``, maps it to features ``x = feature_map(obs)`` (the space of the
    ensemble and the dynamics), updates the log-belief over the ``S`` modes with eq. (13) using
    ``J_s(x)`` as evidence (the observed state is the ``x'`` reached by the previous action; the
    first call after :meth:`reset` corrects the filter's prior, without a transition) or, with
    ``evidence="transition"``, the transition likelihood ``p(x | x_prev, s)`` of the previous and
    the observed features, and returns the control of the chosen ``controller``:

    * ``"belief"``: eq. (6) for the believed mode, :func:`~torch_eioc.control.lq_control` with
      the most probable mode, or with ``belief_weighted=True`` the belief-weighted objective
      ``½ uᵀ R u + Σ_s b_s J_s(f(x) + B u)``;
    * ``"mixture"``: the soft-min controller of eq. (11),
      :func:`~torch_eioc.control.soft_min_control` (the belief is still tracked);
    * ``"fixed"``: eq. (6) for the fixed ``mode``, ignoring the belief;
    * ``"lqr"``: the LQR layer (footnote 1) for the believed mode,
      :class:`~torch_eioc.control.PhaseLQRController`: for an ensemble over ``[x, φ]`` (phase
      last) the mode's phase-conditioned quadratics over the remaining ``lqr_horizon`` steps feed
      a receding-horizon :func:`~torch_eioc.lqr.solve_lqr` (with ``u_lower`` / ``u_upper``), and
      the first control is applied; :meth:`select_action` re-solves only when the believed mode
      or a parameter changes (in between it applies the solution's time-varying feedback law),
      :meth:`forward` re-solves at every step (differentiable).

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

    Speed: every controller goes through one :class:`~torch_eioc.control.MixtureSolver`
    (``policy.solver``), which compiles the ensemble and the dynamics into per-component
    quadratics in the control once and re-builds them only when a parameter or buffer changes
    (in place, by ``load_state_dict`` or by ``.to()``). Without autograd the evidence ``J_s(x)``
    and the control terms at ``f(x)`` come from expanded quadratics (a few matrix products)
    where they are accurate in the ensemble's dtype, else in float64, else from the exact
    per-component terms; the Newton iteration runs on each believed mode's components only.
    :meth:`forward` runs the same iteration and then one differentiable Newton step, so its
    actions equal :meth:`select_action`'s up to rounding. The evidence's expanded component
    costs are reused by the control when the passive map is the identity, and the filter
    update skips re-validating what the step has checked.

    ``compile_step=True`` (opt-in) runs :meth:`select_action` of the ``"belief"`` controller
    (not belief-weighted, no action map, at most 16 environments, after the first step of an
    episode) as one graph compiled by ``torch.compile``,
    :meth:`~torch_eioc.control.MixtureSolver.belief_step`: the first such call per batch size
    compiles (20–70 s on a 2-core machine; what else starts a compile, and dynamo's recompile
    limit, are in its docstring), later calls run the compiled graph directly (no dynamo
    guard evaluation, ``_CompiledStep`` in :mod:`torch_eioc.control.solver`). Measured for one
    environment in one process at a load average of about 6 (2 cores): the direct call 260
    dispatch floors median, the same graph through dynamo's guards 315 floors, the eager step
    1,127 floors. Without a feature map, an observation that is already a tensor of the
    ensemble's dtype and device goes to the graph unchecked: the graph checks it (and the mode
    costs and the control) itself, so a step synchronises once. A step the graph
    flags (a non-finite observation or mode cost, a state outside the expansion's accurate
    radius, a non-finite control) is computed again by the general eager path, with its
    checks and messages (the NaN policy below holds); the graph is not run a second time,
    and no flagged or non-contiguous observation makes it recompile. Its actions are the
    eager step's up to rounding (the states where the fixed graph would differ are re-solved
    eagerly); if compiling fails, the same graph runs eagerly with a warning. With autograd
    enabled (:meth:`forward`) the differentiable eager path is used.

    Args:
        ensemble: The cost-to-go ensemble over features of dimension ``D`` with ``S`` modes.
        dynamics: Passive dynamics over the same ``D`` features, control dimension ``Du``.
        belief_filter: The mode filter (``n_modes == S``); by default a sticky transition
            (``T_ii = 0.9``, learnable logits) with a uniform prior and tempered evidence
            (``tempering=1.0``: the belief holds where the modes' costs coincide, see
            :class:`~torch_eioc.belief.ModeBeliefFilter`), in the ensemble's dtype.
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
        lqr_horizon: The task's number of transitions from phase 0 to 1 (required for
            ``controller="lqr"``).
        u_lower: Lower control bounds ``(Du,)`` of the ``"lqr"`` controller.
        u_upper: Upper control bounds ``(Du,)`` of the ``"lqr"`` controller.
        compile_step: Compile the fused step of the ``"belief"`` controller (see above).
        evidence: The filter's evidence: ``"state"`` (eq. 13, ``J_s(x')`` of the observed
            state) or ``"transition"`` (the transition likelihood ``p(x'|x, s)`` of eq. 3 of
            the previous and the observed features under the known passive dynamics,
            :func:`~torch_eioc.belief.transition_mode_costs`; the first call of an episode,
            which has no previous state, corrects the prior with ``J_s(x)``). The fused
            compiled step applies to ``"state"`` only.
        intent_gate: An :class:`~torch_eioc.intent.IntentGate`: a disturbance observer
            (the previous features, the control applied there, the dynamics) detects pushes,
            estimates the pushing person's intended mode from the modes' goals, and, inside a
            push window, replaces the filter's update by the prediction step alone where
            ``T`` forbids the intent from the believed mode (or by the intent, with its
            ``compatible="follow"``). The applied control is the action map's
            ``applied_control(obs, u)`` where it has one (e.g. the speed limit of
            :class:`~torch_eioc.features.FrameToJointAction`), else ``u``. ``None``: eq. (13)
            as written. With a gate the step is the eager one (``compile_step`` is ignored);
            :attr:`gate_decision` holds the last step's decisions (``0`` outside a window,
            ``1`` compatible, ``2`` gated, ``3`` not gated: a window without intent, or a step
            after an episode state restored without the gate's state). The gate is not
            differentiable (its state is detached).

    Raises:
        TypeError: If ``ensemble``, ``dynamics``, ``belief_filter``, ``feature_map``,
            ``action_map`` or ``intent_gate`` has the wrong type.
        ValueError: If ``controller`` or ``evidence`` is unknown, ``mode`` is missing for
            ``"fixed"`` or out of range, the filter's ``n_modes`` differs from the ensemble's,
            the dynamics' state dimension differs from the ensemble's, a solver option is out
            of range, or ``lqr_horizon`` is missing for ``"lqr"`` (see also
            :class:`~torch_eioc.control.PhaseLQRController`).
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
        lqr_horizon: int | None = None,
        u_lower: torch.Tensor | None = None,
        u_upper: torch.Tensor | None = None,
        compile_step: bool = False,
        evidence: str = "state",
        intent_gate: IntentGate | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(ensemble, CostToGoEnsemble):
            raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
        dynamics = check_dynamics(ensemble.components, dynamics, "ensemble")
        check_choice("controller", controller, _CONTROLLERS)
        check_bool("belief_weighted", belief_weighted)
        check_bool("compile_step", compile_step)
        check_choice("evidence", evidence, _EVIDENCE)
        if intent_gate is not None and not isinstance(intent_gate, IntentGate):
            raise TypeError(
                f"intent_gate must be an IntentGate or None, got {type(intent_gate).__name__}"
            )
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
            belief_filter = ModeBeliefFilter.sticky(n_modes, 0.9, prior=prior, tempering=1.0)
        elif not isinstance(belief_filter, ModeBeliefFilter):
            raise TypeError(
                f"belief_filter must be a ModeBeliefFilter, got {type(belief_filter).__name__}"
            )
        if belief_filter.n_modes != n_modes:
            raise ValueError(
                f"belief_filter must have n_modes={n_modes} (the ensemble's), "
                f"got {belief_filter.n_modes}"
            )
        check_solver_options(max_iter, tol, n_starts, ref.dtype)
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
        self.compile_step = bool(compile_step)
        self.evidence = evidence
        self.intent_gate = intent_gate
        self._gate: GateState | None = None  # the intent gate's state
        #: The intent gate's decisions at the last step ``(B,)`` (``0``: no push window,
        #: ``1``: a compatible push, ``2``: an incompatible one), or ``None``.
        self.gate_decision: torch.Tensor | None = None
        self._log_partition: torch.Tensor | None = None  # log Z_s of the previous features
        self._started = False
        self._batch_shape: tuple[int, ...] | None = None
        # the policy checks its observations and actions itself
        self.solver = MixtureSolver(ensemble, dynamics, validate_args=False)
        self.lqr: PhaseLQRController | None = None
        if controller == "lqr":
            if lqr_horizon is None:
                raise ValueError("lqr_horizon must be given (a positive int) for controller='lqr'")
            self.lqr = PhaseLQRController(
                ensemble, dynamics, horizon=lqr_horizon, u_lower=u_lower, u_upper=u_upper
            )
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
        self._log_partition = None
        self._gate = None
        self.gate_decision = None
        if self.lqr is not None:
            self.lqr.reset()
        prior = self.belief_filter.initial_log_belief(self._batch_shape or ())
        self.log_belief = prior.to(self.log_belief.device)
        for module in (self.feature_map_module, self.action_map):
            reset = getattr(module, "reset", None)
            if callable(reset):
                reset()

    def detach_belief(self) -> None:
        """Cut the autograd history of the belief (truncated back-propagation through time)."""
        self.log_belief = self.log_belief.detach()

    def episode_state(self) -> _EpisodeState:
        """The episode state, for :meth:`set_episode_state`.

        The log-belief, whether the episode has started, its batch shape and, with
        ``evidence="transition"``, the previous features' ``log Z_s`` (else ``None``).

        The state of a stateful ``feature_map`` or ``action_map`` (one with ``reset``) is not
        part of it.

        Returns:
            An opaque tuple; the log-belief tensor is not copied (steps replace it).
        """
        return self.log_belief, self._started, self._batch_shape, self._log_partition, self._gate

    def set_episode_state(self, state: _EpisodeState | _OldEpisodeState) -> None:
        """Restore an episode state saved by :meth:`episode_state` (e.g. after a look-ahead).

        Args:
            state: The tuple returned by :meth:`episode_state`, or the older 4-tuple without
                the gate's state. Without a gate state (or with one of another batch shape) a
                started episode's next step is not gated (decision ``3``) and the gate
                restarts from that step's features.

        Raises:
            ValueError: If ``state`` is not a 4- or 5-tuple.
        """
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            got = len(state) if isinstance(state, tuple) else type(state).__name__
            raise ValueError(
                f"state must be the 5-tuple of episode_state() (or its older 4-tuple "
                f"without the gate's state), got {got}"
            )
        if len(state) == 4:  # saved before the intent gate: no gate state
            self.log_belief, self._started, self._batch_shape, self._log_partition = state
            self._gate = None
        else:
            (self.log_belief, self._started, self._batch_shape, self._log_partition, self._gate) = (
                state
            )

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
        if obs.device != ref.device:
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

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        """One step; on any error the episode state (belief, batch shape) is left as it was."""
        episode = self.episode_state()
        try:
            u, tried = self._compiled_act(obs)
            if u is None:
                u = self._act_unchecked(obs, fused=not tried)
                if not bool(torch.isfinite(u).all()):
                    raise FloatingPointError(
                        "the controller produced a non-finite action for finite observations; "
                        "the belief was left unchanged"
                    )
        except BaseException:
            self.set_episode_state(episode)
            raise
        floating = isinstance(obs, torch.Tensor) and obs.is_floating_point()
        return u.to(obs.dtype) if floating and u.dtype != obs.dtype else u

    def _fusable(self) -> bool:
        """Whether this step may run as the compiled graph (options and episode state)."""
        return (
            self.compile_step
            and self._started
            and not torch.is_grad_enabled()  # select_action: the belief needs no history
            and self.controller == "belief"
            and self.evidence == "state"
            and not self.belief_weighted
            and self.action_map is None
            and self.intent_gate is None
        )

    def _compiled_act(self, obs: object) -> tuple[torch.Tensor | None, bool]:
        """The compiled step without a feature map, its checks in the graph.

        Only an observation that is already a tensor ``(B, D)`` / ``(D,)`` of the ensemble's
        dtype and device with the episode's batch shape is taken; anything else, and every
        state the graph flags (non-finite, far, re-solve failed), goes to the general path,
        which computes the step again with its checks and error messages.

        Returns:
            The action (``None``: take the general path) and whether the graph ran (then the
            general path must not run it again).
        """
        if (
            self.feature_map_module is not None
            or self._feature_fn is not None
            or not isinstance(obs, torch.Tensor)
            or not self._fusable()
        ):
            return None, False
        ensemble, bf, log_belief = self.ensemble, self.belief_filter, self.log_belief
        ref = ensemble.components.mean
        dim, n_modes = ensemble.dim, ensemble.n_modes
        if (
            obs.dtype != ref.dtype
            or obs.device != ref.device
            or obs.dim() not in (1, 2)
            or obs.shape[-1] != dim
            or obs.shape[:-1] != log_belief.shape[:-1]
            or obs.numel() > _COMPILE_MAX_BATCH * dim
            or bf.prior_logits.dtype != obs.dtype
        ):
            return None, False
        obs = obs.contiguous()  # the graph is specialised to contiguous inputs
        batched = obs.dim() == 2
        step = self.solver.belief_step(
            obs if batched else obs.unsqueeze(0),
            log_belief if batched else log_belief.unsqueeze(0),
            self._graph_transition(),
            tempering=bf.tempering,
            max_iter=self.max_iter,
            tol=self.tol,
            n_starts=self.n_starts,
            compile=True,
        )
        if step is None:
            return None, True
        # the buffer replaced as Module.__setattr__ would, without its checks (the graph's
        # output has the buffer's dtype and device): a few microseconds of a step
        self._buffers["log_belief"] = step.log_belief if batched else step.log_belief.view(n_modes)
        return (step.u if batched else step.u.view(-1)), True

    def _graph_transition(self) -> torch.Tensor:
        """The transition logits as the fused graph takes them (normalised in the graph).

        Always a plain contiguous tensor (the learnable filter's are an ``nn.Parameter``), so
        that every call of the compiled graph meets the same guards and none recompiles.
        """
        return self.belief_filter.transition_logits.detach().contiguous()

    def _act_unchecked(self, obs: torch.Tensor, *, fused: bool = True) -> torch.Tensor:
        """The general step (``fused=False``: the compiled graph already ran and declined)."""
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
        solver = self.solver
        fused = (
            fused
            and self._fusable()
            and x.numel() <= _COMPILE_MAX_BATCH * x.shape[-1]
            and self.belief_filter.prior_logits.dtype == x.dtype
        )
        if fused:  # evidence, belief and control as one compiled graph
            step = solver.belief_step(
                x.reshape(-1, x.shape[-1]).contiguous(),
                self.log_belief.reshape(-1, self.n_modes),
                self._graph_transition(),
                tempering=self.belief_filter.tempering,
                max_iter=self.max_iter,
                tol=self.tol,
                n_starts=self.n_starts,
                compile=True,
            )
            if step is not None:  # the graph checked the costs (non-finite: declined)
                self.log_belief = step.log_belief.reshape(*batch, self.n_modes)
                return step.u.reshape(*batch, -1).to(x.dtype)
        evidence = solver.evidence(x)
        costs = evidence.costs  # (..., S), the evidence J_s(x)
        check_overflow("obs", costs, self.n_modes)  # finite obs, overflowing evidence
        if self.evidence == "transition":  # -log p(x|x_prev, s) + a mode-independent term
            log_z = mode_log_partition(self.ensemble, self.dynamics, x).to(costs.dtype)
            if self._started and self._log_partition is not None:
                prev = self._log_partition.to(costs)  # the module may have moved since
                costs = check_overflow("obs", costs + prev, self.n_modes)
            self._log_partition = log_z
        bf = self.belief_filter
        trusted = bf.prior_logits.dtype == costs.dtype  # costs checked, the belief is ours
        gate = self.intent_gate
        if self._started:
            log_belief = (
                bf.update(self.log_belief, costs) if trusted else bf.step(self.log_belief, costs)
            )
            if gate is not None:
                state = self._gate
                if state is None or state.x.shape != x.shape:
                    # restored without a gate state: the previous features and control are
                    # unknown, so this step is not gated and the gate restarts from x
                    self._gate = gate.initial_state(
                        x.detach(), self.dynamics.control_dim, self.n_modes
                    )
                    self.gate_decision = torch.full(batch, 3, dtype=torch.long, device=x.device)
                else:
                    log_belief, self._gate, self.gate_decision = gate.step(
                        self.ensemble,
                        self.dynamics,
                        bf.log_transition(),
                        state,
                        x,
                        self.log_belief.to(log_belief),
                        log_belief,
                    )
        else:
            prior = bf.initial_log_belief(batch).to(x.device)
            log_belief = (
                bf.update(prior, costs, predict=False) if trusted else bf.correct(prior, costs)
            )
            if gate is not None:
                self._gate = gate.initial_state(x.detach(), self.dynamics.control_dim, self.n_modes)
                self.gate_decision = torch.zeros(batch, dtype=torch.long, device=x.device)
        self.log_belief = log_belief
        self._started = True
        self._batch_shape = batch
        if self.controller == "mixture":
            return self._to_action(obs, x, solver.soft_min(x))
        if self.lqr is not None:
            flat = x.reshape(-1, x.shape[-1])
            modes = log_belief.reshape(-1, self.n_modes).argmax(-1)
            u = self.lqr(flat, modes).reshape(*batch, self.dynamics.control_dim)
            return self._to_action(obs, x, u)
        mode: int | torch.Tensor | None = self.mode
        belief = None
        if self.controller == "belief":
            if self.belief_weighted:
                mode, belief = None, log_belief.exp()
            else:  # the evidence's expanded J_k(x) are reused by the control
                modes = log_belief.argmax(-1)
                u = solver.solve_modes(
                    evidence,
                    modes,
                    max_iter=self.max_iter,
                    tol=self.tol,
                    n_starts=self.n_starts,
                )
                return self._to_action(obs, x, u)
        u = solver.solve(
            x,
            mode=mode,
            belief=belief,
            belief_weighted=belief is not None,
            max_iter=self.max_iter,
            tol=self.tol,
            n_starts=self.n_starts,
        ).u
        return self._to_action(obs, x, u)

    def _to_action(self, obs: torch.Tensor, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The action map's output for the control ``u`` at features ``x``, or ``u``."""
        if self.intent_gate is not None and self._gate is not None:
            applied = getattr(self.action_map, "applied_control", None)
            used = applied(obs, u) if callable(applied) else u
            self._gate = self._gate._replace(
                u=used.detach().to(self._gate.x).reshape(self._gate.u.shape)
            )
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
