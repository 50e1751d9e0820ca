"""Control synthesis from a learned cost-to-go ensemble (eqs. 3, 4, 6, 11; footnote 1).

One solver, four controllers, from the cheapest to the most deliberate:

* :class:`MixtureSolver` (:mod:`~torch_eioc.control.solver`) — the shared mixture solver:
  compiles an ensemble and its dynamics once into per-component quadratics in the decision
  variable and solves eq. (6) / the MAP next state of eq. (3) for a mode, a belief or the whole
  mixture, batched and differentiable, with a fast expanded path (float32, float64 fallback,
  exact terms for far states) inside it. Every controller below uses it.
* :func:`soft_min_control` (:mod:`~torch_eioc.control.soft_min`) — eq. (11): the Bellman
  control of eq. (4), ``u = -R⁻¹ Bᵀ ∇J*(x⁺)``, at the passive next state ``x⁺ = f(x)``.
* :func:`lq_control` (:mod:`~torch_eioc.control.lq`) — eq. (6) for a chosen or believed mode:
  ``min_u ½ uᵀ R u + J_s(f(x) + B u)``.
* :func:`next_state_target` (:mod:`~torch_eioc.control.next_state`) — the MAP next state of
  eq. (3), ``argmin_x' ½‖x' - f(x)‖²_{Σ0⁻¹} + J(x')``, and the control that reaches it.
* :class:`FiniteHorizonLQR` / :func:`solve_lqr` — the Riccati recursion of footnote 1 (defined in
  :mod:`torch_eioc.lqr`, re-exported here), fed by :func:`quadratic_at_phase` /
  :func:`phase_lqr_costs` (:mod:`~torch_eioc.control.phase`) for ensembles over ``[x, φ]``,
  and :class:`PhaseLQRController` (:mod:`~torch_eioc.control.phase_lqr`), the receding-horizon
  LQR on the believed mode's phase-conditioned quadratics (the policy's ``"lqr"`` controller).
"""

from __future__ import annotations

from torch_eioc.control.lq import lq_control
from torch_eioc.control.next_state import NextStateTarget, next_state_target
from torch_eioc.control.phase import (
    PhaseLQRCosts,
    PhaseQuadratic,
    phase_lqr_costs,
    quadratic_at_phase,
)
from torch_eioc.control.phase_lqr import PhaseLQRController
from torch_eioc.control.soft_min import soft_min_control
from torch_eioc.control.solver import (
    BeliefStep,
    MixtureSolver,
    ModeEvidence,
    ObjectiveValue,
    OneStepSolution,
)
from torch_eioc.lqr import FiniteHorizonLQR, LQRSolution, solve_lqr

__all__ = [
    "BeliefStep",
    "FiniteHorizonLQR",
    "LQRSolution",
    "MixtureSolver",
    "ModeEvidence",
    "NextStateTarget",
    "ObjectiveValue",
    "OneStepSolution",
    "PhaseLQRController",
    "PhaseLQRCosts",
    "PhaseQuadratic",
    "lq_control",
    "next_state_target",
    "phase_lqr_costs",
    "quadratic_at_phase",
    "soft_min_control",
    "solve_lqr",
]
