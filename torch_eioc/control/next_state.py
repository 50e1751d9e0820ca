"""The MAP next state of eq. (3) and the control that reaches it."""

from __future__ import annotations

from typing import NamedTuple

import torch

from torch_eioc._validation import check_choice
from torch_eioc.control.solver import (
    METHODS,
    MixtureSolver,
    check_solver_options,
    least_squares_gain,
)
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = ["NextStateTarget", "next_state_target"]


class NextStateTarget(NamedTuple):
    """Result of :func:`next_state_target`.

    Attributes:
        x_next: MAP next states ``(..., D)``.
        u: Controls ``(..., Du)`` moving ``f(x)`` towards ``x_next`` (see the function).
        converged: Whether each state met the step tolerance ``(...)`` (bool).
        iterations: Iterations performed (the maximum over the batch; ``0`` in closed form).
        grad_norm: Euclidean norm of the objective's gradient at ``x_next`` ``(...)``.
    """

    x_next: torch.Tensor
    u: torch.Tensor
    converged: torch.Tensor
    iterations: int
    grad_norm: torch.Tensor


def next_state_target(
    cost: CostToGoEnsemble | QuadraticCostToGo,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    *,
    mode: int | None = None,
    covariance: torch.Tensor | None = None,
    max_iter: int = 50,
    tol: float = 1e-8,
    method: str = "newton",
    n_starts: int = 4,
) -> NextStateTarget:
    """MAP next state of eq. (3) and the control that reaches it.

    Minimises ``E(x') = ½ (x' - f(x))ᵀ W (x' - f(x)) + J(x')``, the negative log of the
    numerator of eq. (3), with ``W = Σ0⁻¹`` the passive-noise precision
    (``dynamics.noise_cov``; by default ``σ² B R⁻¹ Bᵀ + floor·I``, so for ``σ² = 1`` this is
    ``(B R⁻¹ Bᵀ + floor·I)⁻¹`` with the dynamics' documented floor) unless ``covariance`` gives
    another ``W⁻¹``. ``J`` is the ensemble cost ``J*`` of eq. (10), or with ``mode`` the per-mode
    cost ``J_s`` (weights renormalised within the mode).

    * One component: closed form, the mean of eq. (7),
      ``x' = f + Σ (Σ + S)⁻¹ (μ - f)`` with ``Σ = W⁻¹`` (covariance form, stable for a nearly
      singular ``Σ``); ``iterations = 0``.
    * A mixture: :class:`~torch_eioc.control.MixtureSolver` with ``decision="next_state"``
      (``v = x' - f(x)``). ``method="newton"`` runs damped Newton steps (mixture Hessian
      ``W + Σ_k r_k Λ_k - Cov_r[Λ_k (x' - μ_k)]``, saddle-free where it is not positive
      definite, Armijo line search with a mean-shift fallback); ``method="mean_shift"`` iterates
      the fixed point ``x' = (W + Σ_k r_k Λ_k)⁻¹ (W f + Σ_k r_k Λ_k μ_k)``, which never
      increases ``E``. Both start from the best of ``x' = f(x)`` and the single-component MAPs
      (the eq. (7) means ``y_k``) of the ``n_starts`` most promising components (see
      :func:`~torch_eioc.control.lq_control`), and stop when the step ``d`` satisfies
      ``‖d‖ <= tol (1 + ‖x' - f(x)‖)``. Conditioning: ``W`` is formed explicitly, so a tiny
      floor (``W`` up to ``1/floor``) costs digits in float32.

    The control is the minimum-``R``-norm least-squares solution of ``B u = x' - f(x)``:
    ``u = argmin{½ uᵀ R u : u minimises ‖B u - (x' - f(x))‖}``, computed with a
    pseudo-inverse, ``u = L⁻ᵀ pinv(B L⁻ᵀ) (x' - f(x))`` (``R = L Lᵀ``). It reaches ``x'`` exactly
    when ``x' - f(x)`` lies in the range of ``B`` (with ``W⁻¹ = B R⁻¹ Bᵀ + floor·I`` it does up to
    ``O(floor)``) and is unique even for a rank-deficient ``B``.

    Args:
        cost: An ensemble or a set of components over ``D`` dimensions.
        dynamics: Passive dynamics with the same ``D``.
        x: Current states ``(..., D)``.
        mode: Restrict ``J`` to this mode (``[0, S)``); the whole ensemble if ``None``.
        covariance: ``W⁻¹`` ``(D, D)`` (symmetric positive definite); ``dynamics.noise_cov``
            if ``None``.
        max_iter: Maximum number of iterations (``>= 1``).
        tol: Relative step tolerance (``> 0``).
        method: ``"newton"`` or ``"mean_shift"``.
        n_starts: Number of single-component MAPs tried as starting points (``>= 0``).

    Returns:
        A :class:`NextStateTarget` with ``x_next (..., D)``, ``u (..., Du)``,
        ``converged (...)``, ``iterations`` and ``grad_norm (...)``. ``x_next`` and ``u`` are
        differentiable (implicit gradient).

    Raises:
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the
            cost's.
        ValueError: On wrong shapes, non-finite states, a mode out of range, an unknown
            method, a covariance that is not positive definite, ``max_iter < 1``, ``tol <= 0``
            or ``n_starts < 0``.
    """
    solver = MixtureSolver(cost, dynamics, decision="next_state", covariance=covariance)
    x, out = solver.check_state(x)
    check_choice("method", method, METHODS)
    check_solver_options(max_iter, tol, n_starts, solver.components.mean.dtype)
    comps = solver.components
    if mode is not None and (
        isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < comps.n_modes
    ):
        raise ValueError(f"mode must be an integer in [0, {comps.n_modes}), got {mode!r}")
    members = (
        torch.arange(comps.n_components, device=comps.mean.device)
        if mode is None
        else (comps.mode_index == mode).nonzero().squeeze(-1)
    )
    if members.numel() > 1:
        sol = solver.solve(
            x,
            mode=mode,
            max_iter=max_iter,
            tol=tol,
            n_starts=n_starts,
            method=method,
            grad_norm=True,
        )
        assert sol.grad_norm is not None
        return NextStateTarget(
            sol.x_next.to(out), sol.u.to(out), sol.converged, sol.iterations, sol.grad_norm.to(out)
        )
    # one component, eq. (7): y = f + Σ (Σ + S)⁻¹ (μ - f)
    sigma = (
        dynamics.noise_cov
        if solver.covariance is None
        else 0.5 * (solver.covariance + solver.covariance.T)
    )
    chol = comps.scale_tril()[members[0]]
    mean = comps.mean[members[0]]
    f = dynamics.passive(x)  # (..., D)
    total = torch.linalg.cholesky(sigma + chol @ chol.T)
    diff = (mean - f).reshape(-1, comps.dim)  # (N, D)
    v = (torch.cholesky_solve(diff.T, total).T @ sigma).reshape(f.shape)  # (..., D)
    with torch.no_grad():
        grad = solver.objective(x, v.detach(), mode=mode).grad
    batch = x.shape[:-1]
    x_next = solver.check_result(f + v, x).to(out)
    return NextStateTarget(
        x_next,
        (v @ least_squares_gain(dynamics.B, dynamics.R).T).to(out),
        torch.ones(batch, dtype=torch.bool, device=x.device),
        0,
        torch.linalg.vector_norm(grad.detach(), dim=-1).to(out),
    )
