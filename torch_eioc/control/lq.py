"""One-step LQ control of eq. (6) for a chosen or believed mode."""

from __future__ import annotations

import torch

from torch_eioc.control.solver import MixtureSolver
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = ["lq_control"]


def lq_control(
    ensemble: CostToGoEnsemble,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    *,
    mode: int | torch.Tensor | None = None,
    belief: torch.Tensor | None = None,
    belief_weighted: bool = False,
    max_iter: int = 20,
    tol: float | None = None,
    n_starts: int = 4,
) -> torch.Tensor:
    """One-step LQ control of eq. (6) for a chosen or believed mode.

    Solves ``min_u ½ uᵀ R u + J_s(f(x) + B u)`` where ``J_s`` is the per-mode cost-to-go (the
    components of mode ``s`` with weights renormalised within the mode). For a single quadratic
    component ``J = ½‖x' - μ‖²_Λ`` this is exactly eq. (6),
    ``u = -(R + Bᵀ Λ B)⁻¹ Bᵀ Λ (f(x) - μ)``, in closed form. For a mode mixture (a non-convex
    objective) the batched Newton iteration of :class:`~torch_eioc.control.MixtureSolver` is
    started from the best of ``u = 0`` and the closed-form optima of the ``n_starts`` most
    promising single components (those with the smallest
    ``min_u ½ uᵀ R u + J_k(f + B u) - log w_k``, an upper bound of the mixture objective), which
    finds the global minimum whenever one component dominates near it; where the Hessian is
    indefinite a saddle-free Newton direction (absolute eigenvalues) is line-searched.

    Which cost is used:

    * ``mode`` an ``int``: that mode for every state;
    * ``mode`` a long tensor ``(...)``: one mode per state;
    * ``belief`` ``(..., S)`` probabilities: the most probable mode (``argmax``); with
      ``belief_weighted=True`` instead the belief-weighted objective
      ``½ uᵀ R u + Σ_s b_s J_s(f(x) + B u)`` (``b`` renormalised to sum to one), which is
      differentiable in ``b``;
    * neither: the whole ensemble ``J*`` of eq. (10) (an implicit, converged variant of
      :func:`~torch_eioc.control.soft_min_control`).

    A call compiles the ensemble afresh; to solve repeatedly with the same parameters keep a
    :class:`~torch_eioc.control.MixtureSolver` and call its ``solve``.

    Args:
        ensemble: The cost-to-go ensemble over states of dimension ``D`` with ``S`` modes.
        dynamics: Passive dynamics with the same ``D`` and control dimension ``Du``.
        x: Current states ``(..., D)``.
        mode: A mode index in ``[0, S)``, or a long tensor of indices ``(...)`` (the batch
            shape of ``x``).
        belief: Mode probabilities ``(..., S)``; exclusive with ``mode``.
        belief_weighted: Minimise the belief-weighted objective instead of using the argmax
            mode (needs ``belief``).
        max_iter: Maximum number of Newton iterations (``>= 1``).
        tol: Relative step tolerance: a state is converged when its Newton step ``d``
            satisfies ``‖d‖ <= tol (1 + ‖u‖)`` (the step is then taken). ``None`` means
            ``sqrt(eps)`` of the dtype.
        n_starts: Number of single-component optima tried as starting points (``>= 0``).

    Returns:
        Controls ``(..., Du)``, differentiable (implicit gradient) in ``x``, the ensemble
        parameters and, with ``belief_weighted``, the belief.

    Raises:
        TypeError: If an argument has the wrong type, or ``x`` lacks the ensemble's dtype
            and device.
        ValueError: On a wrong shape, a mode outside ``[0, S)``, both ``mode`` and ``belief``,
            ``belief_weighted`` without ``belief``, a belief with negative or non-finite
            entries, or ``max_iter < 1``, ``tol <= 0`` or ``n_starts < 0``.
    """
    if not isinstance(ensemble, CostToGoEnsemble):
        raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
    solver = MixtureSolver(ensemble, dynamics)
    return solver.solve(
        x,
        mode=mode,
        belief=belief,
        belief_weighted=belief_weighted,
        max_iter=max_iter,
        tol=tol,
        n_starts=n_starts,
    ).u
