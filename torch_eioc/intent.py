"""Intent-gated mode belief: a disturbance observer, the pusher's intended mode, and a gate.

Eq. (13) reads every observed state as evidence of the task mode. When a person pushes the
agent, the pushed states are evidence of what the *person* wants, and the transition ``T`` of
the filter may forbid it (a mode the task cannot switch to from the current one): eq. (13)
then picks whichever allowed mode the pushed state resembles most, which is the wrong one.
:class:`IntentGate` makes the filter tell these cases apart with the model it already has:

1. **Disturbance observer.** The agent knows its dynamics ``x' = f(x) + B u + ε`` and the
   control ``u`` it applied, so the control-equivalent disturbance

       ``d = (Bᵀ Σ0⁻¹ B)⁻¹ Bᵀ Σ0⁻¹ (x' - f(x) - B u)``

   (the generalised least-squares input that explains the residual) is small in normal
   operation and large while someone moves the agent; a step is *pushed* when
   ``‖d‖_R = sqrt(dᵀ R d) > threshold``.
2. **Intent.** Over the pushed steps of a window, the observed controllable motion
   ``w = (Bᵀ Σ0⁻¹ B)⁻¹ Bᵀ Σ0⁻¹ (x' - f(x))`` (the person's motion: a push overrides the
   agent's command) is compared with the motion towards every mode's goal. Mode ``s``'s goal
   from ``x`` is the controllable displacement ``B v_s`` to the minimum of its best component
   at the goal phase: for component ``k`` (``J_k(x) = ½ (x - μ_k)ᵀ Λ_k (x - μ_k) + c_k``) the
   minimiser of ``J_k(x + B v)`` is ``v_k = -(Bᵀ Λ_k B)⁻¹ Bᵀ Λ_k (x - μ_k)`` with value
   ``m_k = ½ rᵀ Λ_k r - ½ (Bᵀ Λ_k r)ᵀ (Bᵀ Λ_k B)⁻¹ (Bᵀ Λ_k r) + c_k`` (``r = x - μ_k``), and
   ``v_s = v_{k*}`` for ``k* = argmin_{k ∈ s} (m_k - log w_k)``. With ``goal_phase`` set, the
   last feature (the phase of phase-conditioned ensembles) of ``x`` is replaced by it first,
   so the goal is where the mode's demonstrations end. The window's score of mode ``s`` is the
   sum of the cosines ``⟨w, v_s⟩_R / (‖w‖_R ‖v_s‖_R)``; the intent is its argmax ("which
   mode's goal does the push head for").
3. **Gate.** Inside a window (the pushed steps and ``hold`` steps after the last one) the
   intent is *compatible* when ``T[m, intent] >= min_transition`` for the currently believed
   mode ``m = argmax s`` (a switch is *forbidden* when ``T[m, intent] < min_transition``, so a
   fitted or learnable ``T`` with a small floor still forbids it). A window whose best score is
   not positive (no observed motion, e.g. a person holding the agent still, or a motion heading
   for no mode's goal) has no intent: the belief is the filter's update (decision ``3``).
   An incompatible push is not evidence of the task mode: the belief takes
   the prediction step only, ``s⁺ = sᵀ T``. A compatible one is: with
   ``compatible="evidence"`` the belief is eq. (13)'s (or whatever update the filter makes),
   with ``compatible="follow"`` it is moved to the intent, ``s⁺ = e_intent``. A push towards
   the believed mode itself (``intent = m``) is compatible; with ``own="predict"`` it is
   treated as an incompatible one (prediction only: a push that confirms the mode is no
   reason to change it). Outside a window the belief is the filter's update.

The detector compares the observed motion with the control the agent *commanded* (after its
action map's speed limit, ``applied_control``), so whatever the robot's own actuation fails
to execute (IK residuals, joint-limit saturation) counts as a disturbance too.

The gate is not differentiable: its decisions are argmaxes and its state is detached (the
belief it passes on keeps the filter update's autograd history where it is not gated).

:class:`~torch_eioc.policy.EIOCPolicy` takes it as ``intent_gate=``; the methods below are the
pure, batched steps it runs (any leading batch shape, the ensemble's dtype and device).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from torch_eioc._validation import check_float, check_int, check_last_dim, float_data
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = ["GateState", "IntentGate"]

_COMPATIBLE = ("evidence", "follow")
_OWN = ("evidence", "predict")


class GateState(NamedTuple):
    """Per-environment state of the gate between steps (batch shape ``(...)``).

    Attributes:
        x: The previous features ``(..., D)``.
        u: The control applied at them ``(..., Du)``.
        score: The window's summed intent scores ``(..., S)`` (kept after a window closes;
            reset when the next window opens).
        left: Steps left in the window ``(...)`` (long; ``0``: outside).
    """

    x: torch.Tensor
    u: torch.Tensor
    score: torch.Tensor
    left: torch.Tensor


class IntentGate:
    """Gate the mode belief by a push detector and the pusher's intended mode (module docs).

    Args:
        threshold: Push detection level of the disturbance's ``‖d‖_R`` (in control units,
            positive; e.g. above the largest disturbance of unpushed steps).
        hold: Steps the window stays open after the last pushed step (``>= 0``).
        goal_phase: The value the last feature takes for the modes' goals (e.g. ``1.0``, the
            end of a phase-conditioned task; only for ensembles whose last feature is a
            phase), or ``None`` (default) to use the state as it is.
        compatible: ``"evidence"`` (a compatible push is evidence as usual) or ``"follow"``
            (the belief moves to the intended mode).
        own: A push towards the believed mode: ``"evidence"`` (compatible) or ``"predict"``
            (the prediction step only, as an incompatible push).
        min_transition: A switch ``m -> intent`` is forbidden when ``T[m, intent]`` is below
            this (in ``(0, 1)``).

    Raises:
        TypeError: If an argument has the wrong type (``compatible``, ``own`` not ``str``).
        ValueError: If an argument is out of range or ``compatible``/``own`` is unknown.
    """

    def __init__(
        self,
        *,
        threshold: float,
        hold: int = 0,
        goal_phase: float | None = None,
        compatible: str = "evidence",
        own: str = "evidence",
        min_transition: float = 1e-3,
    ) -> None:
        self.threshold = check_float("threshold", threshold, low=0.0, low_open=True)
        self.hold = check_int("hold", hold, 0)
        self.goal_phase = None if goal_phase is None else check_float("goal_phase", goal_phase)
        for name, value, allowed in (("compatible", compatible, _COMPATIBLE), ("own", own, _OWN)):
            if not isinstance(value, str):
                raise TypeError(f"{name} must be a str, got {type(value).__name__}")
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        self.compatible = compatible
        self.own = own
        self.min_transition = check_float(
            "min_transition", min_transition, low=0.0, high=1.0, low_open=True, high_open=True
        )
        # the last projector with the B, Σ0 factor and their versions it was computed from
        self._projector_of: tuple[torch.Tensor, torch.Tensor, tuple[int, int], torch.Tensor] | None
        self._projector_of = None

    def __repr__(self) -> str:
        """Summary of the settings."""
        return (
            f"IntentGate(threshold={self.threshold:g}, hold={self.hold}, "
            f"goal_phase={self.goal_phase}, compatible={self.compatible!r}, own={self.own!r}, "
            f"min_transition={self.min_transition:g})"
        )

    # ------------------------------------------------------------------ observer
    def _projector(self, dynamics: PassiveDynamics) -> torch.Tensor:
        """``(Bᵀ Σ0⁻¹ B)⁻¹ Bᵀ Σ0⁻¹`` ``(Du, D)`` (cached for the last ``B`` and ``Σ0``)."""
        b = dynamics.B
        chol = dynamics.noise_scale_tril
        if b.requires_grad or chol.requires_grad:  # a trainable model changes: no cache
            return self._solve_projector(b, chol)
        # the cache holds the tensors it was computed from: other dynamics, a replaced or an
        # in-place edited B or Σ0 (edits bump the versions) recompute it
        version = (b._version, chol._version)
        cached = self._projector_of
        if cached is None or cached[0] is not b or cached[1] is not chol or cached[2] != version:
            cached = (b, chol, version, self._solve_projector(b, chol))
            self._projector_of = cached
        return cached[3]

    @staticmethod
    def _solve_projector(b: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
        sb = torch.cholesky_solve(b, chol)  # Σ0⁻¹ B (D, Du)
        out: torch.Tensor = torch.linalg.solve(b.T @ sb, sb.T)
        return out

    def disturbance(
        self,
        dynamics: PassiveDynamics,
        x: torch.Tensor,
        u: torch.Tensor,
        x_next: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The control-equivalent disturbance and the observed controllable motion.

        Args:
            dynamics: The agent's dynamics over ``D`` features with ``Du`` controls.
            x: Previous features ``(..., D)``.
            u: The control applied at them ``(..., Du)``.
            x_next: The observed features ``(..., D)``.

        Returns:
            ``d = G (x' - f(x) - B u)`` and ``w = G (x' - f(x))``, each ``(..., Du)``, with
            ``G = (Bᵀ Σ0⁻¹ B)⁻¹ Bᵀ Σ0⁻¹``.

        Raises:
            TypeError: If an argument is not a real tensor.
            ValueError: If a last dimension is not ``D`` (``Du`` for ``u``) or a value is not
                finite.
        """
        for name, value, size in (
            ("x", x, dynamics.state_dim),
            ("u", u, dynamics.control_dim),
            ("x_next", x_next, dynamics.state_dim),
        ):
            check_last_dim(name, float_data(name, value)[0], size)
        g = self._projector(dynamics).to(x_next)
        motion = (x_next - dynamics.passive(x)) @ g.T
        return motion - u.to(motion) @ (g @ dynamics.B.to(motion)).T, motion

    def norm(self, dynamics: PassiveDynamics, v: torch.Tensor) -> torch.Tensor:
        """``‖v‖_R = sqrt(vᵀ R v)`` ``(...)`` of controls ``(..., Du)``."""
        r = dynamics.R.to(v)
        return ((v @ r) * v).sum(-1).clamp_min(0.0).sqrt()

    # ------------------------------------------------------------------ intent
    def goal_controls(
        self, ensemble: CostToGoEnsemble, dynamics: PassiveDynamics, x: torch.Tensor
    ) -> torch.Tensor:
        """Every mode's controllable displacement ``v_s`` to its goal (module docs).

        Args:
            ensemble: The cost-to-go ensemble over ``D`` features with ``S`` modes.
            dynamics: The dynamics (its ``B``) over the same features.
            x: States ``(..., D)``.

        Returns:
            ``v_s`` ``(..., S, Du)``: ``x + B v_s`` minimises mode ``s``'s best component.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` is not ``(..., D)`` of the ensemble's ``D``, is not finite, or
                the dynamics' state dimension is not ``D``.
        """
        if dynamics.state_dim != ensemble.dim:
            raise ValueError(
                f"dynamics must have the ensemble's state dimension {ensemble.dim}, "
                f"got {dynamics.state_dim}"
            )
        check_last_dim("x", float_data("x", x)[0], ensemble.dim)
        comps = ensemble.components
        xs = x.to(comps.mean.dtype)
        if self.goal_phase is not None:
            xs = torch.cat([xs[..., :-1], torch.full_like(xs[..., -1:], self.goal_phase)], -1)
        lam = comps.precision()  # (K, D, D)
        b = dynamics.B.to(lam)
        lb = lam @ b  # (K, D, Du)
        m = b.T @ lb  # (K, Du, Du)
        r = xs.unsqueeze(-2) - comps.mean  # (..., K, D)
        g = torch.einsum("kde,...ke->...kd", lam, r)  # Λ_k r (..., K, D)
        btg = g @ b  # (..., K, Du)
        v = -torch.linalg.solve(m, btg.unsqueeze(-1)).squeeze(-1)  # (..., K, Du)
        value = 0.5 * (r * g).sum(-1) + 0.5 * (btg * v).sum(-1) + comps.log_normalizer()
        score = value - comps.log_weights()  # (..., K)
        own = comps.mode_index == torch.arange(ensemble.n_modes, device=x.device).unsqueeze(-1)
        masked = torch.where(
            own, score.unsqueeze(-2), torch.full_like(score, math.inf)[..., None, :]
        )
        best = masked.argmin(-1)  # (..., S)
        idx = best.unsqueeze(-1).expand(*best.shape, v.shape[-1])
        return torch.gather(v, -2, idx).to(x.dtype)

    def intent_scores(
        self,
        ensemble: CostToGoEnsemble,
        dynamics: PassiveDynamics,
        x: torch.Tensor,
        motion: torch.Tensor,
    ) -> torch.Tensor:
        """The cosine ``⟨w, v_s⟩_R / (‖w‖_R ‖v_s‖_R)`` of the motion with every mode's goal.

        Args:
            ensemble: The cost-to-go ensemble with ``S`` modes.
            dynamics: The dynamics.
            x: The states the motion started from ``(..., D)``.
            motion: The observed controllable motion ``w`` ``(..., Du)``.

        Returns:
            Cosines ``(..., S)`` in ``[-1, 1]`` (``0`` where a vector is zero).
        """
        v = self.goal_controls(ensemble, dynamics, x)  # (..., S, Du)
        w = motion.to(v).unsqueeze(-2)
        r = dynamics.R.to(v)
        dot = ((w @ r) * v).sum(-1)
        den = self.norm(dynamics, v) * self.norm(dynamics, w)
        tiny = torch.finfo(v.dtype).tiny
        return torch.where(den > tiny, dot / den.clamp_min(tiny), torch.zeros_like(dot))

    # ------------------------------------------------------------------ gate
    def step(
        self,
        ensemble: CostToGoEnsemble,
        dynamics: PassiveDynamics,
        log_transition: torch.Tensor,
        state: GateState,
        x_next: torch.Tensor,
        log_belief: torch.Tensor,
        log_updated: torch.Tensor,
    ) -> tuple[torch.Tensor, GateState, torch.Tensor]:
        """One gated belief step.

        Args:
            ensemble: The cost-to-go ensemble with ``S`` modes.
            dynamics: The agent's dynamics.
            log_transition: ``log T`` ``(S, S)`` of the filter (row-stochastic).
            state: The gate's state after the previous step (its ``x``, ``u`` are the previous
                features and the control applied there).
            x_next: The observed features ``(..., D)``.
            log_belief: The belief before this step ``(..., S)``.
            log_updated: The filter's update of it with this observation ``(..., S)``.

        Returns:
            The gated log-belief ``(..., S)``, the new state (its ``x`` is ``x_next``; the
            caller sets ``u`` after acting) and the gate's decision ``(...)`` (long: ``0``
            outside a window, ``1`` compatible, ``2`` incompatible, or towards the believed
            mode with ``own="predict"``, ``3`` a window without intent: not gated). Not
            differentiable: the state and the decisions are detached.
        """
        s = ensemble.n_modes
        if tuple(log_transition.shape) != (s, s):
            raise ValueError(
                f"log_transition must have shape (S, S) = {(s, s)}, got "
                f"{tuple(log_transition.shape)}"
            )
        x_next = x_next.detach()
        d, motion = self.disturbance(dynamics, state.x.detach(), state.u.detach(), x_next)
        pushed = self.norm(dynamics, d) > self.threshold
        left = state.left
        score = torch.where((pushed & (left == 0)).unsqueeze(-1), 0.0, state.score)
        with torch.no_grad():
            cos = self.intent_scores(ensemble, dynamics, state.x.detach(), motion).to(score)
        score = score.detach()
        score = score + torch.where(pushed.unsqueeze(-1), cos, 0.0)
        left = torch.where(pushed, self.hold + 1, (left - 1).clamp_min(0))
        window = left > 0
        intent = score.argmax(-1)
        current = log_belief.argmax(-1)
        log_t = log_transition.to(log_belief)
        tiny = math.log(torch.finfo(log_t.dtype).tiny)
        compat = log_t[current, intent] >= math.log(self.min_transition)
        intended = score.amax(-1) > 0.0  # else no intent (no motion, or towards no goal)
        if self.own == "predict":
            compat = compat & (intent != current)
        predicted = torch.logsumexp(log_belief.unsqueeze(-1) + log_t, dim=-2)
        if self.compatible == "follow":
            follow = torch.full_like(log_updated, tiny)
            follow = follow.scatter(-1, intent.unsqueeze(-1), 0.0)
            follow = torch.log_softmax(follow, -1)
        else:
            follow = log_updated
        gated = torch.where(compat.unsqueeze(-1), follow, predicted.to(log_updated))
        out = torch.where((window & intended).unsqueeze(-1), gated, log_updated)
        decision = torch.where(window, torch.where(intended, torch.where(compat, 1, 2), 3), 0)
        return out, GateState(x_next, state.u, score, left), decision

    def initial_state(self, x: torch.Tensor, control_dim: int, n_modes: int) -> GateState:
        """The state after the first observation of an episode (no window; ``u`` zero).

        Args:
            x: The first features ``(..., D)``.
            control_dim: ``Du``.
            n_modes: ``S``.

        Returns:
            A :class:`GateState`.
        """
        batch = x.shape[:-1]
        return GateState(
            x,
            x.new_zeros(*batch, control_dim),
            x.new_zeros(*batch, n_modes),
            torch.zeros(batch, dtype=torch.long, device=x.device),
        )
