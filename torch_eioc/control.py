"""Control synthesis from a learned cost-to-go ensemble (eqs. 3, 4, 6, 11; footnote 1).

Four controllers, from the cheapest to the most deliberate:

* :func:`soft_min_control` — eq. (11): the Bellman control of eq. (4),
  ``u = -R⁻¹ Bᵀ ∇J*(x⁺)``, with the ensemble gradient (a responsibility-weighted sum of local
  impedance controllers) evaluated at the passive next state ``x⁺ = f(x)``.
* :func:`lq_control` — eq. (6) for a chosen or believed mode: the one-step problem
  ``min_u ½ uᵀ R u + J_s(f(x) + B u)``, closed form for one quadratic component and a few batched
  Newton steps on ``u`` for a mode mixture.
* :func:`next_state_target` — the MAP next state of eq. (3),
  ``argmin_x' ½‖x' - f(x)‖²_{Σ0⁻¹} + J(x')``, and the control that reaches it.
* :class:`FiniteHorizonLQR` / :func:`solve_lqr` — the Riccati recursion of footnote 1 (defined in
  :mod:`torch_eioc.lqr`, re-exported here), fed by :func:`quadratic_at_phase` /
  :func:`phase_lqr_costs` for ensembles over ``[x, φ]``.

The mixture problems share one solver. Every local model is a quadratic in the decision variable
``v`` (``u`` for :func:`lq_control`, ``x' - f(x)`` for :func:`next_state_target`),
``J_k(v) = q_k + a_kᵀ v + ½ vᵀ M_k v``, computed once per call in ``O(K D²)``; the objective is
``F(v) = ½ vᵀ P v + Σ_g β_g J_g(v)`` with ``J_g = -log Σ_{k∈g} w_k e^{-J_k}`` and
``P = R`` (or ``Σ0⁻¹``), so every iteration costs only ``O(K n²)`` for ``n = dim v``. Its
gradient is ``P v + Σ_k ρ_k h_k`` and its Hessian
``P + Σ_k ρ_k M_k - [Σ_k ρ_k h_k h_kᵀ - Σ_g β_g h̄_g h̄_gᵀ]`` (``ρ_k = β_g r_k`` the weighted
responsibilities, ``h_k = a_k + M_k v``, ``h̄_g`` their mean within group ``g``). The objective
is not convex, so:

* the iteration starts from the best (lowest ``F``) of ``v = 0`` and the closed-form optima of
  the few components with the smallest single-component bound
  ``min_v ½ vᵀ P v + J_k(v) - log w_k >= min_v F(v)`` (``n_starts``);
* where the Hessian is indefinite (the bracket, a covariance of gradients, dominates) the
  saddle-free Newton direction ``-V |Λ|⁻¹ Vᵀ g`` is used;
* the full step is checked against the Armijo condition at the next evaluation (which the next
  iteration needs anyway); elements that fail it backtrack to ``½, ¼, ⅛`` of the step (exact
  line values of the quadratic components), falling back to the *mean-shift* (EM / MM) point
  ``v = -(P + Σ_k ρ_k M_k)⁻¹ Σ_k ρ_k a_k``, which never increases ``F`` (Jensen's inequality
  majorises ``-log Σ`` by a quadratic), so the iteration is monotone;
* an element stops when its step ``d`` satisfies ``‖d‖ <= tol (1 + ‖v‖)`` (the step is then
  taken); only unconverged elements are iterated, so a batch gives the same result as a loop
  over its elements.

Speed without autograd (used by :class:`~torch_eioc.policy.EIOCPolicy`): every ``J_k`` at a
state is a quadratic in ``[x - c, 1]``, so the costs, the start scores and the ``a_k`` of all
components are one matrix product each with cached parameter-only weights, the states of each
mode are solved together on ``(N, Du, K_s)`` tensors, and a step whose Armijo test fails only
by rounding (a tiny decrease) is re-tested with the decrease computed from the exact cost
changes. The expansion's rounding error is bounded per call (see ``_fast_accurate``).

Gradients: the iterations run without autograd and one more Newton step is then taken from the
detached solution with autograd on (the implicit-function-theorem gradient, exact at a
stationary point), so the controls are differentiable in the ensemble parameters, the belief
and ``x`` at the cost of a single iteration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch.nn import functional as F

from torch_eioc._validation import (
    _padded_index,
    all_finite,
    check_bool,
    check_choice,
    check_finite,
    check_float,
    check_int,
    check_last_dim,
    check_tensor,
    float_data,
)
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.lqr import FiniteHorizonLQR, LQRSolution, solve_lqr

__all__ = [
    "FiniteHorizonLQR",
    "LQRSolution",
    "NextStateTarget",
    "PhaseLQRCosts",
    "PhaseQuadratic",
    "lq_control",
    "next_state_target",
    "phase_lqr_costs",
    "quadratic_at_phase",
    "soft_min_control",
    "solve_lqr",
]

_LOG_2PI = math.log(2.0 * math.pi)
_METHODS = ("newton", "mean_shift")
_ARMIJO = 1e-4
_BACKTRACK = (0.5, 0.25, 0.125)


# ---------------------------------------------------------------------- validation helpers
def _check_dynamics(
    dynamics: object, dim: int, dtype: torch.dtype | None = None
) -> PassiveDynamics:
    if not isinstance(dynamics, PassiveDynamics):
        raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
    if dynamics.state_dim != dim:
        raise ValueError(
            f"dynamics.state_dim ({dynamics.state_dim}) must equal the cost dimension ({dim})"
        )
    if dtype is not None and dynamics.dtype != dtype:
        raise TypeError(
            f"dynamics must have the ensemble's dtype {dtype}, got {dynamics.dtype}; convert "
            "one of them with .to(dtype)"
        )
    return dynamics


def _check_ensemble(ensemble: object) -> CostToGoEnsemble:
    if not isinstance(ensemble, CostToGoEnsemble):
        raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
    return ensemble


def _check_state(x: object, ref: torch.Tensor) -> tuple[torch.Tensor, torch.dtype]:
    """Finite ``(..., D)`` states on the device of ``ref``, converted to its dtype.

    Returns ``x`` in the parameters' dtype and the dtype of the result (the package's dtype
    rule: ``x``'s floating dtype, or the parameters' for an integer ``x``).
    """
    check_tensor("x", x)
    assert isinstance(x, torch.Tensor)
    if x.device != ref.device:
        raise ValueError(f"x must be on the ensemble's device {ref.device}, got {x.device}")
    value, out = float_data("x", x, ref.dtype)
    check_last_dim("x", value, ref.shape[-1])
    return value, out


def _check_mode_int(mode: object, n_modes: int) -> int:
    if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < n_modes:
        raise ValueError(f"mode must be an integer in [0, {n_modes}), got {mode!r}")
    return mode


def _components(cost: object) -> QuadraticCostToGo:
    if isinstance(cost, CostToGoEnsemble):
        return cost.components
    if isinstance(cost, QuadraticCostToGo):
        return cost
    raise TypeError(
        f"cost must be a CostToGoEnsemble or QuadraticCostToGo, got {type(cost).__name__}"
    )


class _Selected(NamedTuple):
    """A subset of components with log-weights normalised over the subset."""

    mean: torch.Tensor  # (K', D)
    chol: torch.Tensor  # (K', D, D)
    log_norm: torch.Tensor  # (K',)
    log_weight: torch.Tensor  # (K',)


def _select(comps: QuadraticCostToGo, mode: int | None) -> _Selected:
    """All components (global weights), or those of one mode with weights renormalised."""
    chol = comps.scale_tril()
    log_norm = comps.log_normalizer()
    log_w = comps.log_weights()
    if mode is None:
        return _Selected(comps.mean, chol, log_norm, log_w)
    _check_mode_int(mode, comps.n_modes)
    idx = (comps.mode_index == mode).nonzero().squeeze(-1)  # (K_s,)
    return _Selected(comps.mean[idx], chol[idx], log_norm[idx], torch.log_softmax(log_w[idx], -1))


# ---------------------------------------------------------------------- eq. (11)
def soft_min_control(
    ensemble: CostToGoEnsemble,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    *,
    iterations: int = 0,
) -> torch.Tensor:
    """Soft-min controller of eq. (11): ``u = -R⁻¹ Bᵀ ∇J*(x⁺)``.

    Implements eq. (4) with the ensemble cost-to-go of eq. (10), whose gradient is the
    responsibility-weighted sum of local impedance terms, ``∇J*(x) = Σ_k r_k(x) Λ_k (x - μ_k)``
    (eq. 11, :meth:`CostToGoEnsemble.grad`). The paper writes ``R⁻¹ B``; with ``B`` of shape
    ``(D, Du)`` the dimensionally consistent form is ``R⁻¹ Bᵀ``.

    The next state ``x⁺`` at which the gradient is taken is a choice the paper leaves open. With
    ``iterations = 0`` (default) it is the passive next state ``x⁺ = f(x)``: an explicit,
    closed-form controller. With ``iterations = n > 0`` it is refined by ``n`` Picard
    (fixed-point) steps ``x⁺ ← f(x) + B u(x⁺)``, which approach the implicit Bellman control
    ``u = -R⁻¹ Bᵀ ∇J*(f(x) + B u)`` (the stationarity condition of :func:`lq_control` with the
    whole ensemble) when the map is a contraction, e.g. for small ``B R⁻¹ Bᵀ Λ``; no damping or
    convergence check is applied.

    Args:
        ensemble: The cost-to-go ensemble over states of dimension ``D``.
        dynamics: Passive dynamics with the same ``D`` and control dimension ``Du``.
        x: Current states ``(..., D)``.
        iterations: Number of fixed-point refinements of ``x⁺`` (``>= 0``).

    Returns:
        Controls ``(..., Du)``, differentiable in ``x`` and the ensemble parameters.

    Raises:
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the
            ensemble's.
        ValueError: If ``x`` does not have shape ``(..., D)``, is not finite or not on the
            ensemble's device, or ``iterations`` is negative.
    """
    ens = _check_ensemble(ensemble)
    dyn = _check_dynamics(dynamics, ens.dim, ens.components.mean.dtype)
    x, out = _check_state(x, ens.components.mean)
    check_int("iterations", iterations, 0)
    r_chol = torch.linalg.cholesky(dyn.R)
    gain = torch.cholesky_solve(dyn.B.T, r_chol)  # (Du, D) = R⁻¹ Bᵀ
    f = dyn.passive(x)  # (..., D)
    u = -ens.grad(f) @ gain.T  # (..., Du)
    for _ in range(iterations):
        u = -ens.grad(f + u @ dyn.B.T) @ gain.T
    return _finite_result(u, x).to(out)


def _finite_result(value: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Raise ``ValueError`` naming ``x`` instead of returning a non-finite control or state."""
    if all_finite(value):
        return value
    bad = (~torch.isfinite(value)).reshape(-1, value.shape[-1]).any(-1).nonzero()
    first = int(bad[0])
    scale = float(x.reshape(-1, x.shape[-1])[first].abs().max())
    raise ValueError(
        f"x is too far from the model for {x.dtype}: the solver did not reach a finite result "
        f"(first at point {first} of the flattened batch, |x| = {scale:.3g}); pass x in float64 "
        "or rescale the states"
    )


# ---------------------------------------------------------------------- the mixture solver
class _Problem(NamedTuple):
    """``F(v) = ½ vᵀ P v + Σ_g β_g J_g(v)`` with ``J_k(v) = q_k + a_kᵀ v + ½ vᵀ M_k v``."""

    P: torch.Tensor  # (n, n)
    q: torch.Tensor  # (N, K)
    a: torch.Tensor  # (N, K, n)
    M: torch.Tensor  # (K, n, n)
    h_inv: torch.Tensor  # (K, n, n), (P + M_k)⁻¹
    log_weight: torch.Tensor  # (K,) or (N, K); -inf masks a component out
    beta: torch.Tensor | None  # (N, G); None: one group with weight 1
    group: torch.Tensor | None  # (K,) long group of every component
    pad: torch.Tensor | None  # (G, L) padded member lists of the groups (see segment_logsumexp)
    onehot: torch.Tensor | None  # (K, G) float


class _Eval(NamedTuple):
    value: torch.Tensor  # (N,)
    grad: torch.Tensor  # (N, n)
    hess: torch.Tensor  # (N, n, n)
    hess_pd: torch.Tensor  # (N, n, n)
    h: torch.Tensor  # (N, K, n)
    costs: torch.Tensor  # (N, K)


def _detached(p: _Problem) -> _Problem:
    return p._replace(
        P=p.P.detach(),
        q=p.q.detach(),
        a=p.a.detach(),
        M=p.M.detach(),
        h_inv=p.h_inv.detach(),
        log_weight=p.log_weight.detach(),
        beta=None if p.beta is None else p.beta.detach(),
    )


def _restrict(p: _Problem, idx: torch.Tensor) -> _Problem:
    """The sub-problem of the batch elements ``idx``."""
    return p._replace(
        q=p.q[idx],
        a=p.a[idx],
        log_weight=p.log_weight[idx] if p.log_weight.dim() == 2 else p.log_weight,
        beta=None if p.beta is None else p.beta[idx],
    )


def _segment_lse(z: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """Log-sum-exp of ``z`` ``(..., K)`` within groups given by a padded index ``(G, L)``."""
    fill = z.new_full((*z.shape[:-1], 1), float("-inf"))
    grouped = torch.cat([z, fill], dim=-1)[..., pad]  # (..., G, L)
    top = grouped.detach().amax(dim=-1, keepdim=True).clamp_min(torch.finfo(z.dtype).min)
    return (top + (grouped - top).exp().sum(-1, keepdim=True).log()).squeeze(-1)


def _group_terms(p: _Problem, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``Σ_g β_g LSE_g (..., N)``, ``r`` and ``ρ`` from logits ``z = log w - J_k (..., N, K)``."""
    if p.beta is None or p.group is None or p.pad is None:
        top = z.detach().amax(dim=-1, keepdim=True)  # (..., N, 1)
        e = (z - top).exp()
        total = e.sum(-1, keepdim=True)
        r = e / total
        return (top + total.log()).squeeze(-1), r, r
    lse = _segment_lse(z, p.pad)  # (..., N, G)
    r = (z - lse[..., p.group]).exp()  # (..., N, K)
    return (p.beta * lse).sum(-1), r, r * p.beta[..., p.group]


def _quad_form(P: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``vᵀ P v`` for ``v`` ``(..., n)``."""
    return ((v @ P) * v).sum(-1)


def _evaluate(p: _Problem, v: torch.Tensor) -> _Eval:
    """Objective, gradient, Hessian and its positive-definite part at ``v`` ``(N, n)``."""
    n_comp, n = p.M.shape[0], p.M.shape[-1]
    Mv = (v @ p.M.reshape(n_comp * n, n).T).reshape(-1, n_comp, n)  # (N, K, n), M_k v
    h = p.a + Mv  # (N, K, n), ∇_v J_k
    costs = p.q + ((p.a + 0.5 * Mv) * v.unsqueeze(-2)).sum(-1)  # (N, K)
    total, r, rho = _group_terms(p, p.log_weight - costs)
    Pv = v @ p.P  # (N, n)
    value = 0.5 * (Pv * v).sum(-1) - total  # (N,)
    mean_h = (rho.unsqueeze(-2) @ h).squeeze(-2)  # (N, n), Σ_k ρ_k h_k
    grad = Pv + mean_h
    hess_pd = p.P + (rho @ p.M.reshape(n_comp, n * n)).reshape(-1, n, n)  # (N, n, n)
    second = (h * rho.unsqueeze(-1)).transpose(-1, -2) @ h  # (N, n, n)
    if p.beta is None or p.onehot is None:
        outer = mean_h.unsqueeze(-1) * mean_h.unsqueeze(-2)
    else:
        hbar = (r.unsqueeze(-1) * p.onehot).transpose(-1, -2) @ h  # (N, G, n)
        outer = (hbar * p.beta.unsqueeze(-1)).transpose(-1, -2) @ hbar  # (N, n, n)
    hess = hess_pd - second + outer  # symmetric by construction (up to rounding)
    return _Eval(value, grad, hess, hess_pd, h, costs)


def _values(p: _Problem, costs: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Objective ``(C, N)`` from component costs ``(C, N, K)`` at ``points`` ``(C, N, n)``."""
    total, _, _ = _group_terms(p, p.log_weight - costs)
    return 0.5 * _quad_form(p.P, points) - total


def _outer_flat(v: torch.Tensor) -> torch.Tensor:
    """``vec(v vᵀ)`` ``(..., n²)`` for ``v`` ``(..., n)``."""
    return (v.unsqueeze(-1) * v.unsqueeze(-2)).flatten(-2)


def _line_values(
    p: _Problem, v: torch.Tensor, ev: _Eval, dirs: torch.Tensor, alphas: torch.Tensor
) -> torch.Tensor:
    """Objective at ``v + α_c d_c`` for directions ``dirs`` ``(C, N, n)``, steps ``(C,)``.

    Exact for the quadratic components: ``J_k(v + α d) = J_k + α h_kᵀ d + ½ α² dᵀ M_k d``.
    """
    n_comp = p.M.shape[0]
    s1 = (ev.h.unsqueeze(0) * dirs.unsqueeze(-2)).sum(-1)  # (C, N, K)
    s2 = _outer_flat(dirs) @ p.M.reshape(n_comp, -1).T  # (C, N, K)
    al = alphas[:, None, None]
    costs = ev.costs + al * s1 + 0.5 * al.square() * s2  # (C, N, K)
    return _values(p, costs, v.unsqueeze(0) + al * dirs)


def _start(p: _Problem, n_starts: int) -> torch.Tensor:
    """Best starting point ``(N, n)`` among ``v = 0`` and the best single-component optima.

    Each component's own problem ``½ vᵀ P v + J_k(v)`` has the minimiser
    ``v_k = -(P + M_k)⁻¹ a_k`` with value ``q_k + ½ a_kᵀ v_k``; since
    ``F(v) <= ½ vᵀ P v + J_k(v) - log w_k`` for every ``k``, the components with the smallest
    ``q_k + ½ a_kᵀ v_k - log w_k`` are the natural candidates for the global minimum. With
    ``n_starts >= 2`` the objective is evaluated at ``v = 0`` and the best ``n_starts``
    candidates and the lowest is returned; ``n_starts = 1`` returns the best-bound candidate
    without evaluating ``F``; ``n_starts = 0`` returns ``v = 0``.
    """
    n_batch, n_comp, n = p.a.shape
    if n_starts == 0:
        return p.a.new_zeros(n_batch, n)
    vk = -(p.h_inv @ p.a.permute(1, 2, 0)).permute(2, 0, 1)  # (N, K, n)
    score = p.q + 0.5 * (p.a * vk).sum(-1) - p.log_weight  # (N, K)
    if p.beta is not None and p.group is not None:
        score = score - p.beta.log()[..., p.group]
    if n_starts == 1:  # the best bound only, no evaluation of F
        return vk[torch.arange(n_batch, device=vk.device), score.argmin(-1)]
    m = min(n_starts, n_comp)
    top = (-score).topk(m, dim=-1).indices  # (N, m)
    cand = vk.gather(1, top.unsqueeze(-1).expand(n_batch, m, n))  # (N, m, n)
    cand = torch.cat([cand.new_zeros(n_batch, 1, n), cand], dim=1).transpose(0, 1)  # (C, N, n)
    lin = (p.a @ cand.permute(1, 2, 0)).permute(2, 0, 1)  # (C, N, K)
    quad = _outer_flat(cand) @ p.M.reshape(n_comp, -1).T  # (C, N, K)
    best = _values(p, p.q + lin + 0.5 * quad, cand).argmin(0)  # (N,)
    return cand[best, torch.arange(n_batch, device=best.device)]


def _solve_spd(matrix: torch.Tensor, rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``matrix⁻¹ rhs`` for ``(N, n, n)``, ``(N, n)`` and whether each Cholesky succeeded."""
    chol, info = torch.linalg.cholesky_ex(matrix)
    ok = info == 0
    if not bool(ok.all()):
        eye = torch.eye(matrix.shape[-1], dtype=chol.dtype, device=chol.device)
        chol = torch.where(ok[:, None, None], chol, eye)
    return torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1), ok


def _saddle_free(hess: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """``-V |Λ|⁻¹ Vᵀ g``: Newton with absolute eigenvalues, a descent direction at a saddle."""
    eig = torch.linalg.eigh(hess)
    lam: torch.Tensor = eig.eigenvalues  # (N, n)
    vec: torch.Tensor = eig.eigenvectors  # (N, n, n)
    floor = torch.finfo(hess.dtype).eps ** 0.5 * lam.abs().amax(-1, keepdim=True)
    inv = 1.0 / lam.abs().clamp_min(floor).clamp_min(torch.finfo(hess.dtype).tiny)
    coef = (vec.mT @ grad.unsqueeze(-1)).squeeze(-1) * inv  # (N, n)
    return -(vec @ coef.unsqueeze(-1)).squeeze(-1)


def _restrict_eval(ev: _Eval, idx: torch.Tensor) -> _Eval:
    return _Eval(*(t[idx] for t in ev))


def _merge_eval(ev: _Eval, idx: torch.Tensor, part: _Eval) -> _Eval:
    return _Eval(*(t.index_put((idx,), s) for t, s in zip(ev, part, strict=True)))


def _direction(ev: _Eval, method: str) -> torch.Tensor:
    """Newton direction (saddle-free where the Hessian is indefinite) or the mean-shift step."""
    if method == "mean_shift":
        return _solve_spd(ev.hess_pd, -ev.grad)[0]
    d, ok = _solve_spd(ev.hess, -ev.grad)
    if not bool(ok.all()):
        bad = (~ok).nonzero().squeeze(-1)
        d = d.index_put((bad,), _saddle_free(ev.hess[bad], ev.grad[bad]))
    return d


def _backtrack(p: _Problem, v: torch.Tensor, ev: _Eval, d: torch.Tensor) -> torch.Tensor:
    """Points ``(N, n)`` for elements whose full Newton step failed the Armijo test.

    Tries ``v + α d`` for ``α = ½, ¼, ⅛`` (exact line values of the quadratic components) and
    falls back to the mean-shift point, which never increases ``F``.
    """
    d_ms, _ = _solve_spd(ev.hess_pd, -ev.grad)
    steps = v.new_tensor((*_BACKTRACK, 1.0))
    n_bt = len(_BACKTRACK)
    dirs = torch.cat([d.expand(n_bt, *d.shape), d_ms.unsqueeze(0)])  # (C, N, n)
    vals = _line_values(p, v, ev, dirs, steps)  # (C, N)
    slope = (ev.grad * d).sum(-1)  # (N,)
    accept = vals[:n_bt] <= ev.value + _ARMIJO * steps[:n_bt, None] * slope
    accept = torch.cat([accept, torch.ones_like(accept[:1])])  # the mean-shift point always
    first = accept.to(v.dtype).argmax(0)  # (N,), the largest acceptable step
    cand = v.unsqueeze(0) + steps[:, None, None] * dirs  # (C, N, n)
    return cand[first, torch.arange(v.shape[0], device=v.device)]


def _minimise(
    p: _Problem, *, method: str, max_iter: int, tol: float, n_starts: int
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Minimise ``F`` (no autograd); returns ``v (N, n)``, converged ``(N,)``, iterations.

    Newton: the full step is taken and checked (Armijo) at the next evaluation, which the next
    iteration needs anyway; only elements that fail it are backtracked. Mean-shift: full MM
    steps. An element whose step ``d`` satisfies ``‖d‖ <= tol (1 + ‖v‖)`` takes it and is
    frozen; only the others are iterated, so each element's result is independent of the rest
    of the batch.
    """
    n_batch = p.q.shape[0]
    v = _start(p, n_starts)  # (N, n)
    idx = torch.arange(n_batch, device=v.device)  # the active elements
    sub, va = p, v
    ev = _evaluate(sub, va)
    converged = torch.zeros(n_batch, dtype=torch.bool, device=v.device)
    iterations = 0
    for _ in range(max_iter):
        iterations += 1
        d = _direction(ev, method)
        small = d.norm(dim=-1) <= tol * (1.0 + va.norm(dim=-1))
        v_new = va + d
        full = idx.numel() == n_batch
        v = v_new if full else v.index_put((idx,), v_new)
        any_small = bool(small.any())
        if any_small:
            converged = converged.index_put((idx,), small)
        if iterations == max_iter or bool(small.all()):
            break
        if any_small:
            kept = (~small).nonzero().squeeze(-1)
            idx, va, d, v_new = idx[kept], va[kept], d[kept], v_new[kept]
            sub, ev = _restrict(p, idx), _restrict_eval(ev, kept)
        ev_new = _evaluate(sub, v_new)
        if method == "newton":
            slope = (ev.grad * d).sum(-1)
            bad = ~(ev_new.value <= ev.value + _ARMIJO * slope)  # NaN counts as a failure
            if bool(bad.any()):
                b = bad.nonzero().squeeze(-1)
                v_b = _backtrack(_restrict(sub, b), va[b], _restrict_eval(ev, b), d[b])
                v_new = v_new.index_put((b,), v_b)
                ev_new = _merge_eval(ev_new, b, _evaluate(_restrict(sub, b), v_b))
                v = v_new if idx.numel() == n_batch else v.index_put((idx,), v_new)
        va, ev = v_new, ev_new
    return v, converged, iterations


def _implicit_step(p: _Problem, v: torch.Tensor) -> torch.Tensor:
    """One Newton step from the detached solution with autograd on (implicit gradient)."""
    ev = _evaluate(p, v.detach())
    step, ok = _solve_spd(ev.hess, -ev.grad)
    if not bool(ok.all()):
        step_pd, _ = _solve_spd(ev.hess_pd, -ev.grad)
        step = torch.where(ok.unsqueeze(-1), step, step_pd)
    return v.detach() + step


def _solve(
    p: _Problem, *, method: str, max_iter: int, tol: float, n_starts: int, needs_grad: bool
) -> tuple[torch.Tensor, torch.Tensor, int]:
    with torch.no_grad():
        v, converged, iterations = _minimise(
            _detached(p) if needs_grad else p,
            method=method,
            max_iter=max_iter,
            tol=tol,
            n_starts=n_starts,
        )
    if needs_grad:
        v = _implicit_step(p, v)
    return v, converged, iterations


def _requires_grad(*tensors: torch.Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def _spd_inverse(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of symmetric positive-definite matrices ``(..., n, n)`` via Cholesky."""
    inv = torch.cholesky_inverse(torch.linalg.cholesky(matrix))
    return 0.5 * (inv + inv.mT)


def _terms(
    mean: torch.Tensor, chol: torch.Tensor, log_norm: torch.Tensor, f: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``q (N, K)``, ``a (N, K, D)``, ``M (K, D, D)`` of ``J_k(f + v)`` in the state space.

    With ``L_k`` the covariance Cholesky factor and ``e_k = f - μ_k``:
    ``q_k = ½‖L_k⁻¹ e_k‖² + log-normaliser``, ``a_k = Λ_k e_k``, ``M_k = Λ_k``.
    """
    e = f.T.unsqueeze(0) - mean.unsqueeze(-1)  # (K, D, N)
    white: torch.Tensor = torch.linalg.solve_triangular(chol, e, upper=False)  # (K, D, N)
    M = torch.cholesky_inverse(chol)  # (K, D, D)
    a = torch.cholesky_solve(e, chol)  # (K, D, N)
    q = 0.5 * white.square().sum(-2) + log_norm.unsqueeze(-1)  # (K, N)
    return q.T, a.permute(2, 0, 1), 0.5 * (M + M.mT)


# ---------------------------------------------------------------------- eq. (6)
class _LQModel(NamedTuple):
    """Parameter-only quantities of the one-step LQ problem (cacheable between calls)."""

    mean: torch.Tensor  # (K, D)
    precision: torch.Tensor  # (K, D, D)
    log_norm: torch.Tensor  # (K,)
    log_w_global: torch.Tensor  # (K,)
    log_w_mode: torch.Tensor  # (K,), normalised within each mode
    mode_index: torch.Tensor  # (K,)
    pad: torch.Tensor  # (S, L) padded component lists of the modes
    members: tuple[torch.Tensor, ...]  # S index tensors (K_s,)
    B: torch.Tensor  # (D, Du)
    R: torch.Tensor  # (Du, Du)
    M: torch.Tensor  # (K, Du, Du), Bᵀ Λ_k B
    h_inv: torch.Tensor  # (K, Du, Du), (R + Bᵀ Λ_k B)⁻¹


def _lq_model(ensemble: CostToGoEnsemble, dynamics: PassiveDynamics) -> _LQModel:
    comps = ensemble.components
    n_modes = ensemble.n_modes
    chol = comps.scale_tril()  # (K, D, D)
    precision = torch.cholesky_inverse(chol)
    precision = 0.5 * (precision + precision.mT)
    log_norm = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1) + 0.5 * comps.dim * _LOG_2PI
    log_w = comps.log_weights()
    mode_index = comps.mode_index
    pad = _padded_index(mode_index, n_modes)
    log_w_mode = log_w - _segment_lse(log_w, pad)[mode_index]
    members = tuple((mode_index == s).nonzero().squeeze(-1) for s in range(n_modes))
    B, R = dynamics.B, dynamics.R
    M = B.T @ precision @ B  # (K, Du, Du)
    M = 0.5 * (M + M.mT)
    return _LQModel(
        comps.mean,
        precision,
        log_norm,
        log_w,
        log_w_mode,
        mode_index,
        pad,
        members,
        B,
        R,
        M,
        _spd_inverse(R + M),
    )


def _subset_model(model: _LQModel, mode: int) -> _LQModel:
    """The components of one mode (weights already normalised within it)."""
    idx = model.members[mode]
    return model._replace(
        mean=model.mean[idx],
        precision=model.precision[idx],
        log_norm=model.log_norm[idx],
        log_w_global=model.log_w_mode[idx],
        log_w_mode=model.log_w_mode[idx],
        mode_index=torch.zeros_like(idx),
        M=model.M[idx],
        h_inv=model.h_inv[idx],
    )


def _model_costs(model: _LQModel, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``J_k`` ``(N, K)`` at ``points`` ``(N, D)`` and ``Λ_k (x_n - μ_k)`` ``(K, N, D)``."""
    e = points.unsqueeze(0) - model.mean.unsqueeze(1)  # (K, N, D)
    y = e @ model.precision  # (K, N, D)
    return (0.5 * (e * y).sum(-1) + model.log_norm.unsqueeze(-1)).T, y


def _model_mode_costs(model: _LQModel, x: torch.Tensor) -> torch.Tensor:
    """Per-mode costs ``J_s(x)`` ``(N, S)`` for ``x`` ``(N, D)`` (as ``ensemble.mode_costs``)."""
    costs, _ = _model_costs(model, x)
    return -_segment_lse(model.log_w_mode - costs, model.pad)


def _lq_solve(
    model: _LQModel,
    f: torch.Tensor,
    *,
    mode: int | torch.Tensor | None,
    beta: torch.Tensor | None,
    max_iter: int,
    tol: float,
    n_starts: int,
    mode_models: tuple[_LQModel, ...] | None = None,
    terms: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Controls ``(N, Du)`` for passive next states ``f`` ``(N, D)`` (validated arguments).

    ``mode``: an int (one mode), a long tensor ``(N,)`` (a mode per state), or ``None`` with
    ``beta`` ``(N, S)`` (belief-weighted) or without (the whole ensemble). ``mode_models``:
    precomputed :func:`_subset_model` of every mode (built on demand if ``None``). ``terms``:
    :func:`_model_costs` of ``model`` at ``f``, ``(N, K)`` and ``(K, N, D)``, if already known.
    """
    n_batch = f.shape[0]
    if isinstance(mode, torch.Tensor) and n_batch == 1:  # one state: restrict to its mode
        mode = int(mode.reshape(()))
    if isinstance(mode, torch.Tensor):  # solve every mode's states with its components only
        if mode_models is None:
            mode_models = tuple(_subset_model(model, s) for s in range(len(model.members)))
        u = f.new_zeros(n_batch, model.B.shape[-1])
        for s, sub in enumerate(mode_models):  # a loop over the S modes, not over states
            idx = (mode == s).nonzero().squeeze(-1)
            if idx.numel() > 0:
                members = model.members[s]
                sub_terms = (
                    None
                    if terms is None
                    else (terms[0][idx][:, members], terms[1][members][:, idx])
                )
                u_s = _lq_solve(
                    sub,
                    f[idx],
                    mode=None,
                    beta=None,
                    max_iter=max_iter,
                    tol=tol,
                    n_starts=n_starts,
                    terms=sub_terms,
                )
                u = u.index_put((idx,), u_s)
        return u
    if isinstance(mode, int):
        if terms is not None:
            members = model.members[mode]
            terms = (terms[0][:, members], terms[1][members])
        model = _subset_model(model, mode) if mode_models is None else mode_models[mode]
    costs, y = _model_costs(model, f) if terms is None else terms  # (N, K), (K, N, D)
    a = (y @ model.B).transpose(0, 1)  # (N, K, Du), Bᵀ Λ_k (f - μ_k)
    group = pad = onehot = None
    if isinstance(mode, int):
        log_weight = model.log_w_global  # the subset's weights, normalised within the mode
    elif beta is not None:
        log_weight = model.log_w_mode
        group, pad = model.mode_index, model.pad
        onehot = F.one_hot(group, beta.shape[-1]).to(beta)
    else:
        log_weight = model.log_w_global
    problem = _Problem(
        model.R, costs, a, model.M, model.h_inv, log_weight, beta, group, pad, onehot
    )
    needs = _requires_grad(costs, a, model.M, model.h_inv, log_weight, beta)
    u, _, _ = _solve(
        problem, method="newton", max_iter=max_iter, tol=tol, n_starts=n_starts, needs_grad=needs
    )
    return u


# ------------------------------------------------------- eq. (6), fast path without autograd
# Every per-component quantity of the one-step problem is a quadratic or affine function of the
# passive next state. With ``x1 = [x - c, 1]`` (``c`` the mean of the component means) and the
# features ``φ(x) = (x1_i x1_j)_{i <= j}``, the costs ``J_k``, the start scores and ``a_k`` are
# one matrix product each with parameter-only weights, and the Newton iteration for the states
# of a mode ``s`` works on ``(N, Du, K_s)`` tensors, without any ``(K, N, D)`` intermediate.
# The expansion trades the cancellation-free ``(x - μ_k)ᵀ Λ_k (x - μ_k)`` for a rounding error
# of order ``eps (sqrt(λ_max) ‖x - c‖ + ‖μ_k - c‖_{Λ_k})²``; :func:`_fast_accurate` bounds it
# for every call, and callers use float64 or the exact path when the bound exceeds
# ``_FAST_ERROR``.
_FAST_ERROR = 1e-3  # the largest admitted bound on the rounding error of an expanded cost
_FAST_CHUNK = 512  # the most states solved together
_FAST_SMALL = 4096  # up to this many (state, component) pairs: the branches with fewest ops


class _FastLQ(NamedTuple):
    """Parameter-only weights of the expanded one-step problem (no autograd), ``S`` modes.

    ``F = (D+1)(D+2)/2`` state features, ``T = Du(Du+1)/2`` control features. The evidence
    weights pad every mode to ``Kp`` components (the most of a mode; zero weights, log-weight
    ``-inf``); the per-mode weights are tuples of ``S`` tensors over the ``K_s`` components.
    """

    center: torch.Tensor  # (D,)
    tri: tuple[torch.Tensor, torch.Tensor]  # (F,) long each: pairs i <= j of D+1 features
    tri_u: tuple[torch.Tensor, torch.Tensor]  # (T,) long each: pairs i <= j of Du controls
    w_ev: torch.Tensor  # (F, S Kp): J_k(x) = φ(x) · w_ev[:, k]
    log_w: torch.Tensor  # (S, Kp): log-weights normalised within the mode
    lw: tuple[torch.Tensor, ...]  # (K_s,): the same per mode
    w_f: tuple[torch.Tensor, ...]  # (F, 2 K_s): J_k and start scores q - ½ aᵀ(R + M)⁻¹a - log w
    w_a: tuple[torch.Tensor, ...]  # (D+1, Du K_s): a = x1 @ w_a laid out (Du, K_s)
    w_v: tuple[torch.Tensor, ...]  # (D+1, K_s Du): optima -(R + M_k)⁻¹ a_k laid out (K_s, Du)
    m_t: tuple[torch.Tensor, ...]  # (Du, Du K_s): v @ m_t = M_k v laid out (Du, K_s)
    m_flat: tuple[torch.Tensor, ...]  # (K_s, Du²): M_k = Bᵀ Λ_k B
    m_sym: tuple[torch.Tensor, ...]  # (T, K_s): pᵀ M_k p = (p_i p_j)_{i <= j} · m_sym[:, k]
    h_inv: tuple[torch.Tensor, ...]  # (K_s, Du, Du): (R + M_k)⁻¹
    P: torch.Tensor  # (Du, Du): R
    p_flat: torch.Tensor  # (Du²,)
    scale: float  # sqrt of the largest eigenvalue of the Λ_k
    offset: float  # the largest ‖μ_k - c‖_{Λ_k}


class _FastSub(NamedTuple):
    """Per-state data of the fast solver for the states of one mode."""

    q: torch.Tensor  # (N, 1, K_s): J_k(f)
    a: torch.Tensor  # (N, Du K_s): Bᵀ Λ_k (f - μ_k) laid out (Du, K_s)
    mode: int
    x1: torch.Tensor  # (N, D+1): [f - c, 1]


def _fast_lq_model(model: _LQModel, dtype: torch.dtype) -> _FastLQ:
    """The weights of :class:`_FastLQ` from the parameter-only terms, in ``dtype``."""
    dev = model.mean.device
    work = dtype if dev.type == "mps" else torch.float64  # built in double, rounded once
    mean, lam = model.mean.detach().to(work), model.precision.detach().to(work)
    log_norm, log_w = model.log_norm.detach().to(work), model.log_w_mode.detach().to(work)
    M, h_inv = model.M.detach().to(work), model.h_inv.detach().to(work)
    B = model.B.detach().to(work)
    n_comp, dim = mean.shape
    du = B.shape[-1]
    n_modes = len(model.members)
    kp = max(int(idx.numel()) for idx in model.members)
    center = mean.mean(0)
    m = mean - center
    lm = (lam @ m.unsqueeze(-1)).squeeze(-1)  # (K, D), Λ_k m_k
    mlm = (m * lm).sum(-1)  # (K,)
    q1 = lam.new_zeros(n_comp, dim + 1, dim + 1)  # J_k = ½ x1ᵀ Q1_k x1
    q1[:, :dim, :dim] = lam
    q1[:, :dim, dim] = -lm
    q1[:, dim, :dim] = -lm
    q1[:, dim, dim] = mlm + 2.0 * log_norm
    g = B.T @ lam  # (K, Du, D)
    g1 = torch.cat([g, -(g @ m.unsqueeze(-1))], dim=-1)  # (K, Du, D+1), a_k = g1_k x1
    hg = h_inv @ g1  # (K, Du, D+1)
    qs1 = q1 - g1.mT @ hg  # the start score, ½ x1ᵀ Qs1_k x1
    qs1[:, dim, dim] -= 2.0 * log_w
    rows, cols = torch.triu_indices(dim + 1, dim + 1, device=dev)
    half = torch.where(rows == cols, 0.5, 1.0).to(work)
    wq, ws = q1[:, rows, cols] * half, qs1[:, rows, cols] * half  # (K, F)
    urows, ucols = torch.triu_indices(du, du, device=dev)
    m_sym = M[:, urows, ucols] * torch.where(urows == ucols, 1.0, 2.0).to(work)  # (K, T)
    slot = torch.full((n_modes, kp), n_comp, dtype=torch.long, device=dev)
    for s, idx in enumerate(model.members):  # a loop over the S modes
        slot[s, : idx.numel()] = idx
    log_w_pad = torch.cat([log_w, log_w.new_full((1,), float("-inf"))])[slot]  # (S, Kp)
    w_ev = torch.cat([wq, wq.new_zeros(1, wq.shape[1])])[slot]  # (S, Kp, F)

    def cast(t: torch.Tensor) -> torch.Tensor:
        return t.to(dtype).contiguous()

    def per_mode(fn: Callable[[torch.Tensor], torch.Tensor]) -> tuple[torch.Tensor, ...]:
        return tuple(cast(fn(idx)) for idx in model.members)

    lam_max = float(torch.linalg.eigvalsh(lam)[:, -1].amax().clamp_min(0.0)) if n_comp else 0.0
    return _FastLQ(
        center=cast(center),
        tri=(rows, cols),
        tri_u=(urows, ucols),
        w_ev=cast(w_ev.permute(2, 0, 1).reshape(-1, n_modes * kp)),
        log_w=cast(log_w_pad),
        lw=per_mode(lambda i: log_w[i]),
        w_f=per_mode(lambda i: torch.cat([wq[i], ws[i]]).T),
        w_a=per_mode(lambda i: g1[i].permute(2, 1, 0).reshape(dim + 1, -1)),
        w_v=per_mode(lambda i: -hg[i].permute(2, 0, 1).reshape(dim + 1, -1)),
        m_t=per_mode(lambda i: M[i].permute(2, 1, 0).reshape(du, -1)),
        m_flat=per_mode(lambda i: M[i].reshape(-1, du * du)),
        m_sym=per_mode(lambda i: m_sym[i].T),
        h_inv=per_mode(lambda i: h_inv[i]),
        P=cast(model.R.detach()),
        p_flat=cast(model.R.detach().reshape(-1)),
        scale=lam_max**0.5,
        offset=float(mlm.clamp_min(0.0).amax()) ** 0.5 if n_comp else 0.0,
    )


def _fast_accurate(fm: _FastLQ, x1: torch.Tensor) -> bool:
    """Whether the expanded costs at ``x1`` ``(N, D+1)`` (:func:`_fast_features`) are accurate.

    The rounding error of ``φ(x) · w_k`` in ``fm``'s dtype is a small multiple of
    ``eps Σ_ij |x1_i Q_ij x1_j| <= eps (sqrt(λ_max) ‖x1‖ + ‖μ_k - c‖_{Λ_k})²``
    (``‖x1‖² = ‖x - c‖² + 1``); this bound must not exceed ``_FAST_ERROR``.
    """
    radius = float(torch.linalg.vector_norm(x1, dim=-1).amax()) if x1.numel() else 0.0
    bound = (fm.scale * radius + fm.offset) ** 2
    return bool(torch.finfo(fm.P.dtype).eps * bound <= _FAST_ERROR)


def _pairs(x: torch.Tensor, tri: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``(x_i x_j)_{i <= j}`` ``(R, T)`` of ``x`` ``(R, n)``."""
    return x.index_select(1, tri[0]) * x.index_select(1, tri[1])


def _fast_features(fm: _FastLQ, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``x1 = [x - c, 1]`` ``(N, D+1)`` and the features ``φ`` ``(N, F)`` of ``points``."""
    x1 = F.pad(points - fm.center, (0, 1), value=1.0)
    return x1, _pairs(x1, fm.tri)


def _fast_floor(dtype: torch.dtype) -> float:
    """``½ log(tiny)``: exponentials below it are clamped (or zeroed) to avoid subnormals."""
    return 0.5 * math.log(torch.finfo(dtype).tiny)


def _fast_lse(z: torch.Tensor) -> torch.Tensor:
    """Log-sum-exp over the last axis of ``z`` (a fresh tensor, which is overwritten).

    Terms more than ``-½ log(tiny)`` (44 in float32, 354 in float64) below the maximum are
    clamped there, which keeps the exponentials out of the slow subnormal range and changes the
    sum by less than ``K sqrt(tiny)`` relative (``1e-17`` resp. ``1e-152`` for ``K = 100``).
    """
    top = z.amax(dim=-1, keepdim=True)
    return z.sub_(top).clamp_(min=_fast_floor(z.dtype)).exp_().sum(-1).log_().add_(top.squeeze(-1))


def _lse_from_softmax(z: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """``logsumexp(z)`` ``(..., 1)`` from ``r = softmax(z)``: ``max z - log max r`` (max r >= 1/K).

    Fewer operations than ``torch.logsumexp`` for small tensors; every row needs a finite entry.
    """
    return z.amax(dim=-1, keepdim=True).sub_(r.amax(dim=-1, keepdim=True).log_())


def _fast_mode_costs(fm: _FastLQ, phi: torch.Tensor) -> torch.Tensor:
    """Per-mode costs ``J_s`` ``(N, S)`` from features ``(N, F)`` (as ``ensemble.mode_costs``)."""
    costs = (phi @ fm.w_ev).reshape(phi.shape[0], fm.log_w.shape[0], -1)  # (N, S, Kp)
    z = fm.log_w - costs
    if costs.numel() <= _FAST_SMALL:
        return _lse_from_softmax(z, torch.softmax(z, dim=-1)).squeeze(-1).neg_()
    return _fast_lse(z).neg_()


def _fast_quad(fm: _FastLQ, sub: _FastSub, pts: torch.Tensor) -> torch.Tensor:
    """``pᵀ M_k p`` ``(N, C, Kp)`` at points ``p`` ``(N, C, Du)``."""
    n_batch, n_pts, du = pts.shape
    pairs = _pairs(pts.reshape(n_batch * n_pts, du), fm.tri_u)
    return (pairs @ fm.m_sym[sub.mode]).view(n_batch, n_pts, -1)


def _fast_costs(fm: _FastLQ, sub: _FastSub, pts: torch.Tensor) -> torch.Tensor:
    """``J_k(f + B p)`` ``(N, C, Kp)`` at points ``p`` ``(N, C, Du)`` (``q + aᵀp + ½ pᵀ M_k p``)."""
    n_batch, _, du = pts.shape
    costs = torch.baddbmm(sub.q, pts, sub.a.view(n_batch, du, -1))
    return costs.add_(_fast_quad(fm, sub, pts), alpha=0.5)


def _fast_values(
    fm: _FastLQ, sub: _FastSub, costs: torch.Tensor, pts: torch.Tensor
) -> torch.Tensor:
    """Objective ``(N, C)`` from component costs ``(N, C, Kp)`` at points ``(N, C, Du)``."""
    quad: torch.Tensor = torch.linalg.vecdot(pts @ fm.P, pts)  # (N, C)
    return quad.mul_(0.5).sub_(_fast_lse(fm.lw[sub.mode] - costs))


def _fast_eval(fm: _FastLQ, sub: _FastSub, v: torch.Tensor) -> _Eval:
    """:func:`_evaluate` on the fast layout (``h`` is ``(N, Du, Kp)``, ``costs`` ``(N, Kp)``)."""
    n_batch, du = v.shape
    s = sub.mode
    kp = fm.lw[s].shape[0]
    v3 = v.unsqueeze(1)
    h = torch.addmm(sub.a, v, fm.m_t[s]).view(n_batch, du, kp)  # a_k + M_k v
    if n_batch * kp <= _FAST_SMALL:  # few operations: J_k = q_k + vᵀ(a_k + ½ M_k v)
        half = torch.addmm(sub.a, v, fm.m_t[s], alpha=0.5).view(n_batch, du, kp)
        costs = torch.baddbmm(sub.q, v3, half)  # (N, 1, Kp)
        z = fm.lw[s] - costs
        r = torch.softmax(z, dim=-1)  # (N, 1, Kp)
        lse = _lse_from_softmax(z, r)  # (N, 1, 1)
    else:  # few passes over (N, Du, Kp): J_k = q_k + vᵀh_k - ½ vᵀM_k v
        vmv = (_pairs(v, fm.tri_u) @ fm.m_sym[s]).unsqueeze(1)  # (N, 1, Kp)
        costs = torch.baddbmm(sub.q, v3, h).sub_(vmv, alpha=0.5)
        z = fm.lw[s] - costs
        top = z.amax(dim=-1, keepdim=True)
        floor = _fast_floor(z.dtype)
        r = z.sub_(top).clamp_(min=floor).exp_()
        # responsibilities below sqrt(tiny) become exact zeros (they change nothing), so that
        # r_k h_k never lands in the slow subnormal range
        r = F.threshold(r, 1.5 * math.exp(floor), 0.0, inplace=True)
        total = r.sum(dim=-1, keepdim=True)
        r = r.div_(total)  # (N, 1, Kp), the responsibilities
        lse = total.log_().add_(top)
    hr = h * r  # (N, Du, Kp)
    mean_h = hr.sum(-1)  # (N, Du), Σ_k r_k h_k
    hess_pd = torch.addmm(fm.p_flat, r.view(n_batch, kp), fm.m_flat[s]).view(n_batch, du, du)
    hess = torch.baddbmm(hess_pd, hr, h.mT, alpha=-1.0)  # P + Σ r M - Σ r h hᵀ
    hess = hess.baddbmm_(mean_h.unsqueeze(-1), mean_h.unsqueeze(-2))  # + h̄ h̄ᵀ
    pv = v @ fm.P
    value = torch.baddbmm(lse, v3, pv.unsqueeze(-1), beta=-1.0, alpha=0.5).view(n_batch)
    return _Eval(value, pv.add_(mean_h), hess, hess_pd, h, costs.view(n_batch, kp))


def _fast_direction(ev: _Eval) -> torch.Tensor:
    """Newton direction; :func:`_direction` (saddle-free) where the Hessian is not PD."""
    chol, info = torch.linalg.cholesky_ex(ev.hess)
    if bool(info) if info.numel() == 1 else bool(info.any()):
        return _direction(ev, "newton")
    return torch.cholesky_solve(ev.grad.neg().unsqueeze(-1), chol).squeeze(-1)


def _fast_restrict(sub: _FastSub, idx: torch.Tensor) -> _FastSub:
    """The states ``idx``."""
    return _FastSub(sub.q[idx], sub.a[idx], sub.mode, sub.x1[idx])


def _fast_start(
    fm: _FastLQ, sub: _FastSub, score: torch.Tensor, n_starts: int
) -> tuple[torch.Tensor, _Eval]:
    """:func:`_start` on the fast layout: the best of ``v = 0`` and the best-scored optima.

    Returns the start ``(N, Du)`` and its evaluation. For small problems every candidate is
    evaluated in full (one evaluation of ``N (1 + m)`` points, fewer operations).
    """
    n_batch, kp = score.shape
    du = fm.P.shape[0]
    if n_starts <= 1:
        if n_starts == 0:
            v = score.new_zeros(n_batch, du)
        else:
            v = _fast_optima(fm, sub, score.argmin(-1, keepdim=True))[:, 0]
        return v, _fast_eval(fm, sub, v)
    cand = _fast_optima(fm, sub, score.neg().topk(min(n_starts, kp), dim=-1).indices)
    n_pts = cand.shape[1] + 1
    pts = torch.cat([cand.new_zeros(n_batch, 1, du), cand], dim=1)  # (N, 1 + m, Du), 0 first
    if n_batch * n_pts * kp <= _FAST_SMALL:
        if n_batch == 1:
            q, a = sub.q.expand(n_pts, -1, -1), sub.a.expand(n_pts, -1)
        else:
            q, a = sub.q.repeat_interleave(n_pts, 0), sub.a.repeat_interleave(n_pts, 0)
        ev = _fast_eval(fm, _FastSub(q, a, sub.mode, sub.x1), pts.view(-1, du))
        best = ev.value.view(n_batch, n_pts).argmin(1)
        if n_batch == 1:
            i = int(best)
            return pts[0, i : i + 1], _Eval(*(t[i : i + 1] for t in ev))
        best = best + torch.arange(0, n_batch * n_pts, n_pts, device=best.device)
        return pts.view(-1, du)[best], _restrict_eval(ev, best)
    values = torch.cat(  # (N, 1 + m)
        [
            _fast_lse(fm.lw[sub.mode] - sub.q).neg_(),
            _fast_values(fm, sub, _fast_costs(fm, sub, cand), cand),
        ],
        dim=1,
    )
    best = values.argmin(1).view(n_batch, 1, 1).expand(n_batch, 1, du)
    v = pts.gather(1, best).squeeze(1)
    return v, _fast_eval(fm, sub, v)


def _fast_optima(fm: _FastLQ, sub: _FastSub, top: torch.Tensor) -> torch.Tensor:
    """The single-component optima ``-(R + M_k)⁻¹ a_k`` ``(N, m, Du)`` of components ``(N, m)``."""
    n_batch, m = top.shape
    du = fm.P.shape[0]
    if n_batch == 1:  # one state: from all its optima
        return (sub.x1 @ fm.w_v[sub.mode]).view(-1, du).index_select(0, top.view(-1)).unsqueeze(0)
    a = sub.a.view(n_batch, du, -1).gather(2, top.unsqueeze(1).expand(n_batch, du, m))
    h_inv = fm.h_inv[sub.mode].index_select(0, top.view(-1))  # (N m, Du, Du)
    return torch.bmm(h_inv, a.mT.reshape(-1, du, 1)).view(n_batch, m, du).neg_()


def _fast_decrease(
    fm: _FastLQ, sub: _FastSub, v: torch.Tensor, ev: _Eval, d: torch.Tensor
) -> torch.Tensor:
    """``F(v + d) - F(v)`` ``(N,)`` from the exact cost changes ``h_kᵀ d + ½ dᵀ M_k d``.

    Not the difference of two rounded objective values: with the responsibilities ``r`` at
    ``v``, ``LSE(z - Δ) - LSE(z) = log1p(Σ_k r_k expm1(-Δ_k))`` keeps its relative accuracy
    when the step is tiny (where the difference is rounding noise).
    """
    delta = torch.bmm(d.unsqueeze(1), ev.h).squeeze(1)  # (N, Kp), h_kᵀ d
    delta = delta.add_(_fast_quad(fm, sub, d.unsqueeze(1)).squeeze(1), alpha=0.5)
    z = fm.lw[sub.mode] - ev.costs
    r = torch.softmax(z, dim=-1)
    small = (r * torch.expm1(-delta)).sum(-1).log1p()
    large = torch.logsumexp(z - delta, dim=-1) - torch.logsumexp(z, dim=-1)
    change = torch.where(delta.neg().amax(-1) < 1.0, small, large)  # log1p form without overflow
    quad: torch.Tensor = torch.linalg.vecdot(v @ fm.P + 0.5 * (d @ fm.P), d)
    return quad - change  # ½ (v+d)ᵀP(v+d) - ½ vᵀPv - (LSE change)


def _fast_backtrack(
    fm: _FastLQ, sub: _FastSub, v: torch.Tensor, ev: _Eval, d: torch.Tensor
) -> torch.Tensor:
    """:func:`_backtrack` on the fast layout."""
    d_ms, _ = _solve_spd(ev.hess_pd, -ev.grad)
    steps = v.new_tensor((*_BACKTRACK, 1.0))  # (C,)
    n_bt = len(_BACKTRACK)
    dirs = torch.cat([d.unsqueeze(1).expand(-1, n_bt, -1), d_ms.unsqueeze(1)], dim=1)  # (N, C, Du)
    al = steps[:, None]
    s1 = torch.bmm(dirs, ev.h)  # (N, C, Kp), h_kᵀ d
    costs = ev.costs.unsqueeze(1) + al * s1 + 0.5 * al.square() * _fast_quad(fm, sub, dirs)
    pts = v.unsqueeze(1) + al * dirs  # (N, C, Du)
    vals = _fast_values(fm, sub, costs, pts)  # (N, C)
    slope = (ev.grad * d).sum(-1, keepdim=True)  # (N, 1)
    accept = vals[:, :n_bt] <= ev.value.unsqueeze(-1) + _ARMIJO * steps[:n_bt] * slope
    accept = torch.cat([accept, torch.ones_like(accept[:, :1])], dim=1)  # mean-shift always
    first = accept.to(v.dtype).argmax(1)  # (N,), the largest acceptable step
    return pts[torch.arange(v.shape[0], device=v.device), first]


def _fast_minimise(
    fm: _FastLQ, sub: _FastSub, v: torch.Tensor, ev: _Eval, *, max_iter: int, tol: float
) -> torch.Tensor:
    """:func:`_minimise` (Newton) on the fast layout; returns ``v`` ``(N, Du)``.

    A converged state takes its last step and is frozen (its ``d`` is zeroed); the frozen
    states are dropped from the tensors once they are the majority, so each state's result is
    independent of the rest of the batch, as in :func:`_minimise`.
    """
    n_batch = v.shape[0]
    if n_batch == 1:
        return _fast_minimise_one(fm, sub, v, ev, max_iter=max_iter, tol=tol)
    idx = torch.arange(n_batch, device=v.device)  # rows of v held by sub
    frozen: torch.Tensor | None = None  # (R,) bool, converged rows still held
    va = v
    for it in range(1, max_iter + 1):
        d = _fast_direction(ev)
        if frozen is not None:
            d = d.masked_fill_(frozen.unsqueeze(-1), 0.0)
        vn = torch.linalg.vector_norm
        small = vn(d, dim=-1) <= vn(va, dim=-1).mul_(tol).add_(tol)  # ‖d‖ <= tol (1 + ‖v‖)
        v_new = va + d
        v = v_new if idx.numel() == n_batch else v.index_put((idx,), v_new)
        n_small = int(small.sum())
        if it == max_iter or n_small == idx.numel():
            break
        frozen = small if n_small else None
        if 2 * n_small >= idx.numel():  # drop the converged rows
            kept = (~small).nonzero().squeeze(-1)
            idx, va, d, v_new = idx[kept], va[kept], d[kept], v_new[kept]
            sub, ev, frozen = _fast_restrict(sub, kept), _restrict_eval(ev, kept), None
        ev_new = _fast_eval(fm, sub, v_new)
        bound = torch.linalg.vecdot(ev.grad, d).mul_(_ARMIJO).add_(ev.value)
        bad = ~(ev_new.value <= bound)  # NaN counts as a failure
        if frozen is not None:
            bad &= ~frozen
        if bool(bad.any()):
            b = bad.nonzero().squeeze(-1)
            # a tiny step's decrease is lost in the rounding of F: test the exact decrease
            sub_b, ev_b = _fast_restrict(sub, b), _restrict_eval(ev, b)
            slope_b = torch.linalg.vecdot(ev_b.grad, d[b])
            fine = _fast_decrease(fm, sub_b, va[b], ev_b, d[b]) <= _ARMIJO * slope_b
            fine &= torch.isfinite(ev_new.value[b])
            if not bool(fine.all()):
                keep = (~fine).nonzero().squeeze(-1)
                b, sub_b, ev_b = b[keep], _fast_restrict(sub_b, keep), _restrict_eval(ev_b, keep)
                v_b = _fast_backtrack(fm, sub_b, va[b], ev_b, d[b])
                v_new = v_new.index_put((b,), v_b)
                ev_new = _merge_eval(ev_new, b, _fast_eval(fm, sub_b, v_b))
                v = v_new if idx.numel() == n_batch else v.index_put((idx,), v_new)
        va, ev = v_new, ev_new
    return v


def _fast_minimise_one(
    fm: _FastLQ, sub: _FastSub, v: torch.Tensor, ev: _Eval, *, max_iter: int, tol: float
) -> torch.Tensor:
    """:func:`_fast_minimise` for one state ``(1, Du)``, with the tests on Python floats."""
    for it in range(1, max_iter + 1):
        d = _fast_direction(ev)
        step, norm = torch.linalg.vector_norm(torch.stack([d, v]), dim=-1).view(-1).tolist()
        v_new = v + d
        if it == max_iter or step <= tol * (1.0 + norm):  # ‖d‖ <= tol (1 + ‖v‖)
            return v_new
        ev_new = _fast_eval(fm, sub, v_new)
        checks = torch.stack([ev_new.value, ev.value, (ev.grad * d).sum(-1)])
        new, old, slope = checks.view(-1).tolist()
        if not new <= old + _ARMIJO * slope:  # NaN counts as a failure
            # a tiny step's decrease is lost in the rounding of F: test the exact decrease
            fine = math.isfinite(new) and bool(_fast_decrease(fm, sub, v, ev, d) <= _ARMIJO * slope)
            if not fine:
                v_new = _fast_backtrack(fm, sub, v, ev, d)
                ev_new = _fast_eval(fm, sub, v_new)
        v, ev = v_new, ev_new
    return v


def _fast_lq_solve(
    fm: _FastLQ,
    x1: torch.Tensor,
    phi: torch.Tensor,
    mode: torch.Tensor,
    *,
    max_iter: int,
    tol: float,
    n_starts: int,
) -> torch.Tensor:
    """Controls ``(N, Du)`` of eq. (6) for the passive next states of :func:`_fast_features`.

    ``x1`` ``(N, D+1)`` and ``phi`` ``(N, F)`` of ``f(x)``; ``mode`` ``(N,)`` long, the mode
    of every state. The iteration of :func:`_lq_solve` with ``mode`` a tensor (no autograd):
    the states of each mode are solved together, in chunks of at most ``_FAST_CHUNK`` (whose
    tensors stay in the cache).
    """
    n_batch = mode.shape[0]
    if n_batch == 1:
        return _fast_solve_mode(fm, int(mode[0]), x1, phi, max_iter, tol, n_starts)
    present = torch.unique(mode).tolist()
    if len(present) == 1 and n_batch <= _FAST_CHUNK:
        return _fast_solve_mode(fm, present[0], x1, phi, max_iter, tol, n_starts)
    u = x1.new_empty(n_batch, fm.P.shape[0])
    for s in present:  # a loop over the modes (and chunks of states)
        rows = (mode == s).nonzero().squeeze(-1)
        for lo in range(0, rows.numel(), _FAST_CHUNK):
            part = rows[lo : lo + _FAST_CHUNK]
            u_s = _fast_solve_mode(fm, s, x1[part], phi[part], max_iter, tol, n_starts)
            u.index_copy_(0, part, u_s)
    return u


def _fast_solve_mode(
    fm: _FastLQ,
    mode: int,
    x1: torch.Tensor,
    phi: torch.Tensor,
    max_iter: int,
    tol: float,
    n_starts: int,
) -> torch.Tensor:
    """:func:`_fast_lq_solve` for states ``(N, D+1)``, ``(N, F)`` that share ``mode``."""
    kp = fm.lw[mode].shape[0]  # >= 1: every mode has a component
    qs = phi @ fm.w_f[mode]  # (N, 2 K_s): J_k and start scores
    sub = _FastSub(qs[:, :kp].unsqueeze(1), x1 @ fm.w_a[mode], mode, x1)
    v, ev = _fast_start(fm, sub, qs[:, kp:], n_starts)
    return _fast_minimise(fm, sub, v, ev, max_iter=max_iter, tol=tol)


def _resolve_choice(
    n_modes: int,
    batch: tuple[int, ...],
    ref: torch.Tensor,
    mode: int | torch.Tensor | None,
    belief: torch.Tensor | None,
    belief_weighted: bool,
) -> tuple[int | torch.Tensor | None, torch.Tensor | None]:
    """Validate the mode / belief arguments; returns the mode and the weights ``β (N, S)``."""
    check_bool("belief_weighted", belief_weighted)
    if mode is not None and belief is not None:
        raise ValueError("pass at most one of mode and belief, got both")
    if belief_weighted and belief is None:
        raise ValueError("belief_weighted=True needs belief (..., S), got belief=None")
    n_batch = math.prod(batch)
    beta = None
    if belief is not None:
        belief = float_data("belief", belief, ref.dtype, finite=False)[0]
        if belief.shape != (*batch, n_modes):
            raise ValueError(
                f"belief must have shape (..., S) = {(*batch, n_modes)}, got {tuple(belief.shape)}"
            )
        check_finite("belief", belief)
        if bool((belief < 0).any()) or not bool((belief.sum(-1) > 0).all()):
            raise ValueError("belief must be non-negative with a positive sum for every state")
        if not belief_weighted:
            return belief.argmax(-1).reshape(n_batch), None
        beta = belief.reshape(n_batch, n_modes).to(ref)
        return None, beta / beta.sum(-1, keepdim=True)
    if isinstance(mode, torch.Tensor):
        if mode.is_floating_point() or mode.is_complex() or mode.dtype == torch.bool:
            raise TypeError(f"mode must be an int or an integer tensor, got dtype {mode.dtype}")
        if mode.shape != batch:
            raise ValueError(
                f"mode must be an int or an integer tensor of shape {tuple(batch)}, got "
                f"{mode.dtype} tensor of shape {tuple(mode.shape)}"
            )
        if bool(((mode < 0) | (mode >= n_modes)).any()):
            raise ValueError(f"mode entries must lie in [0, {n_modes}), got {mode.tolist()}")
        return mode.reshape(n_batch).to(device=ref.device, dtype=torch.long), None
    if mode is not None:
        return _check_mode_int(mode, n_modes), None
    return None, None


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
    objective) the batched Newton iteration of the module docstring is started from the best
    of ``u = 0`` and the closed-form optima of the ``n_starts`` most promising single components
    (those with the smallest ``min_u ½ uᵀ R u + J_k(f + B u) - log w_k``, an upper bound of the
    mixture objective), which finds the global minimum whenever one component dominates near it;
    where the Hessian is indefinite a saddle-free Newton direction (absolute eigenvalues) is
    line-searched.

    Which cost is used:

    * ``mode`` an ``int``: that mode for every state;
    * ``mode`` a long tensor ``(...)``: one mode per state;
    * ``belief`` ``(..., S)`` probabilities: the most probable mode (``argmax``); with
      ``belief_weighted=True`` instead the belief-weighted objective
      ``½ uᵀ R u + Σ_s b_s J_s(f(x) + B u)`` (``b`` renormalised to sum to one), which is
      differentiable in ``b``;
    * neither: the whole ensemble ``J*`` of eq. (10) (an implicit, converged variant of
      :func:`soft_min_control`).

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
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the
            ensemble's.
        ValueError: On a wrong shape, non-finite states, a mode outside ``[0, S)``, both
            ``mode`` and ``belief``, ``belief_weighted`` without ``belief``, a belief with
            negative or non-finite entries, or ``max_iter < 1``, ``tol <= 0`` or
            ``n_starts < 0``.
    """
    ens = _check_ensemble(ensemble)
    dyn = _check_dynamics(dynamics, ens.dim, ens.components.mean.dtype)
    x, out = _check_state(x, ens.components.mean)
    max_iter, tol, n_starts = _check_solver_options(max_iter, tol, n_starts, x.dtype)
    batch = tuple(x.shape[:-1])
    choice, beta = _resolve_choice(ens.n_modes, batch, x, mode, belief, belief_weighted)
    f = dyn.passive(x).reshape(-1, ens.dim)  # (N, D)
    u = _lq_solve(
        _lq_model(ens, dyn),
        f,
        mode=choice,
        beta=beta,
        max_iter=max_iter,
        tol=tol,
        n_starts=n_starts,
    )
    return _finite_result(u.reshape(*batch, dyn.control_dim), x).to(out)


def _check_solver_options(
    max_iter: int, tol: float | None, n_starts: int, dtype: torch.dtype
) -> tuple[int, float, int]:
    check_int("max_iter", max_iter, 1)
    if tol is None:
        tol = torch.finfo(dtype).eps ** 0.5
    tol = check_float("tol", tol, low=0, low_open=True)
    check_int("n_starts", n_starts, 0)
    return max_iter, tol, n_starts


# ---------------------------------------------------------------------- eq. (3) MAP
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


def _least_squares_control(dynamics: PassiveDynamics) -> torch.Tensor:
    """``G (Du, D)`` with ``G δ = argmin{½ uᵀ R u : u minimises ‖B u - δ‖}``."""
    r_chol = torch.linalg.cholesky(dynamics.R)  # R = L Lᵀ
    c_mat: torch.Tensor = torch.linalg.solve_triangular(r_chol, dynamics.B.T, upper=False).T
    pinv = torch.linalg.pinv(c_mat)  # (Du, D), pinv(B L⁻ᵀ)
    gain: torch.Tensor = torch.linalg.solve_triangular(r_chol.T, pinv, upper=True)
    return gain  # L⁻ᵀ pinv(B L⁻ᵀ)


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
    * A mixture: ``method="newton"`` runs damped Newton steps (mixture Hessian
      ``W + Σ_k r_k Λ_k - Cov_r[Λ_k (x' - μ_k)]``, falling back to the mean-shift step where it
      is not positive definite, Armijo line search); ``method="mean_shift"`` iterates the
      fixed point ``x' = (W + Σ_k r_k Λ_k)⁻¹ (W f + Σ_k r_k Λ_k μ_k)``, which never increases
      ``E``. Both start from the best of ``x' = f(x)`` and the single-component MAPs (the
      eq. (7) means ``y_k``) of the ``n_starts`` most promising components (see
      :func:`lq_control`), and stop when the step ``d`` satisfies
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
    comps = _components(cost)
    dyn = _check_dynamics(dynamics, comps.dim, comps.mean.dtype)
    x, out = _check_state(x, comps.mean)
    check_choice("method", method, _METHODS)
    max_iter, tol, n_starts = _check_solver_options(max_iter, tol, n_starts, x.dtype)
    dim = comps.dim
    if covariance is None:
        sigma = dyn.noise_cov
    else:
        covariance = float_data("covariance", covariance, comps.mean.dtype, finite=False)[0]
        if covariance.shape != (dim, dim):
            raise ValueError(
                f"covariance must have shape (D, D) = {(dim, dim)}, got {tuple(covariance.shape)}"
            )
        check_finite("covariance", covariance)
        sigma = 0.5 * (covariance + covariance.T)
    sigma_chol, info = torch.linalg.cholesky_ex(sigma)
    if int(info) > 0:
        raise ValueError("covariance must be symmetric positive definite")
    sel = _select(comps, mode)
    batch = x.shape[:-1]
    n_batch = math.prod(batch)
    f = dyn.passive(x).reshape(n_batch, dim)  # (N, D)
    weight = torch.cholesky_inverse(sigma_chol)  # (D, D), W = Σ⁻¹

    if sel.mean.shape[0] == 1:  # eq. (7): y = f + Σ (Σ + S)⁻¹ (μ - f)
        cov = sel.chol[0] @ sel.chol[0].T
        total = torch.linalg.cholesky(sigma + cov)
        v = torch.cholesky_solve((sel.mean[0] - f).T, total).T @ sigma  # (N, D)
        converged = torch.ones(n_batch, dtype=torch.bool, device=x.device)
        iterations = 0
    else:
        q, a, M = _terms(sel.mean, sel.chol, sel.log_norm, f)
        h_inv = _spd_inverse(weight + M)  # (K, D, D)
        problem = _Problem(weight, q, a, M, h_inv, sel.log_weight, None, None, None, None)
        needs = _requires_grad(q, a, M, sel.log_weight, weight)
        v, converged, iterations = _solve(
            problem,
            method=method,
            max_iter=max_iter,
            tol=tol,
            n_starts=n_starts,
            needs_grad=needs,
        )
    x_next = f + v  # (N, D)
    with torch.no_grad():
        diff = x_next - sel.mean.unsqueeze(-2)  # (K, N, D)
        grads = torch.cholesky_solve(diff.mT, sel.chol).mT  # (K, N, D), Λ_k (x' - μ_k)
        white: torch.Tensor = torch.linalg.solve_triangular(sel.chol, diff.mT, upper=False)
        costs = 0.5 * white.square().sum(-2) + sel.log_norm.unsqueeze(-1)  # (K, N)
        resp = torch.softmax(sel.log_weight.unsqueeze(-1) - costs, dim=0)
        grad = v @ weight + (resp.unsqueeze(-1) * grads).sum(0)  # (N, D)
    u = v @ _least_squares_control(dyn).T  # (N, Du)
    _finite_result(torch.cat([x_next, u], -1), x.reshape(n_batch, dim))
    return NextStateTarget(
        x_next.reshape(*batch, dim).to(out),
        u.reshape(*batch, dyn.control_dim).to(out),
        converged.reshape(batch),
        iterations,
        grad.norm(dim=-1).reshape(batch).to(out),
    )


# ---------------------------------------------------------------------- phase conditioning
class PhaseQuadratic(NamedTuple):
    """Components of an ensemble over ``[x, φ]`` conditioned on the phase ``φ``.

    ``J_k(x | φ) = ½ (x - mean_k)ᵀ precision_k (x - mean_k) + ½ log det(2π precision_k⁻¹)`` and
    ``log_weight_k = log w_k + log N(φ; μ_φ,k, S_φφ,k)``, so that
    ``-logsumexp_k(log_weight_k - J_k(x | φ)) = J*([x, φ])`` (the joint is reproduced exactly).

    Attributes:
        mean: Conditional means ``(..., K, D-1)``.
        precision: Conditional precisions ``(..., K, D-1, D-1)``; they equal the ``x`` block of
            the joint precision and do not depend on ``φ`` (an expanded view).
        log_weight: Phase-updated, unnormalised log-weights ``(..., K)``.
    """

    mean: torch.Tensor
    precision: torch.Tensor
    log_weight: torch.Tensor

    def cost(self, x: torch.Tensor) -> torch.Tensor:
        """Mixture cost ``-logsumexp_k(log_weight_k - J_k(x | φ))``.

        Args:
            x: States ``(..., D-1)`` (batch shape broadcasting with the phase's).

        Returns:
            Costs ``(...)``; equal to ``J*([x, φ])`` of the original ensemble.
        """
        diff = x.unsqueeze(-2) - self.mean  # (..., K, D-1)
        maha = (diff.unsqueeze(-2) @ self.precision @ diff.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        half_logdet = torch.linalg.cholesky(self.precision).diagonal(dim1=-2, dim2=-1).log().sum(-1)
        costs = 0.5 * maha - half_logdet + 0.5 * diff.shape[-1] * _LOG_2PI  # (..., K)
        return -torch.logsumexp(self.log_weight - costs, dim=-1)


def quadratic_at_phase(
    ensemble: CostToGoEnsemble | QuadraticCostToGo,
    phase: torch.Tensor,
    *,
    mode: int | None = None,
) -> PhaseQuadratic:
    """Condition every component of an ensemble over ``[x, φ]`` on the phase (last feature).

    Gaussian conditioning of each ``N([x, φ]; μ_k, S_k)``:
    ``mean = μ_x + S_xφ / S_φφ (φ - μ_φ)``, covariance ``S_xx - S_xφ S_φx / S_φφ`` (whose inverse is
    the ``x`` block ``Λ_xx`` of the joint precision, returned as ``precision``), and the
    log-weight updated by the phase marginal, ``log w_k + log N(φ; μ_φ, S_φφ)``. This turns the
    time-invariant ensemble over ``[x, φ]`` into the time-varying quadratic cost-to-go of eq. (5)
    at every phase, ready for eq. (6) or the Riccati recursion.

    Args:
        ensemble: Ensemble (or components) over ``D`` features, the phase last (``D >= 2``).
        phase: Phases ``(...)``.
        mode: Restrict to this mode's components (``K`` becomes ``K_s``), with weights
            renormalised within the mode before the phase update; all components if ``None``.

    Returns:
        A :class:`PhaseQuadratic` with ``mean (..., K, D-1)``, ``precision (..., K, D-1, D-1)``
        and ``log_weight (..., K)``.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: If ``D < 2``, ``mode`` is out of range, or a phase is outside ``[0, 1]``.
    """
    from torch_eioc.features import check_phase

    comps = _components(ensemble)
    out = phase.dtype if isinstance(phase, torch.Tensor) and phase.is_floating_point() else None
    phase = check_phase("phase", phase, comps.mean.dtype)
    out = comps.mean.dtype if out is None else out
    if comps.dim < 2:
        raise ValueError(f"the ensemble must have D >= 2 features ([x, φ]), got D={comps.dim}")
    sel = _select(comps, mode)
    cov = sel.chol @ sel.chol.mT  # (K, D, D)
    precision = torch.cholesky_inverse(sel.chol)[:, :-1, :-1]  # (K, D-1, D-1)
    s_xp = cov[:, :-1, -1]  # (K, D-1)
    s_pp = cov[:, -1, -1]  # (K,)
    mu_x, mu_p = sel.mean[:, :-1], sel.mean[:, -1]
    ph = phase.to(sel.mean).unsqueeze(-1)  # (..., 1)
    offset = ph - mu_p  # (..., K)
    mean = mu_x + (s_xp / s_pp.unsqueeze(-1)) * offset.unsqueeze(-1)  # (..., K, D-1)
    log_marg = -0.5 * (offset.square() / s_pp + s_pp.log() + _LOG_2PI)  # (..., K)
    return PhaseQuadratic(
        mean.to(out),
        precision.expand(*phase.shape, *precision.shape).to(out),
        (sel.log_weight + log_marg).to(out),
    )


class PhaseLQRCosts(NamedTuple):
    """Tracking costs for :func:`solve_lqr` from the most responsible component per phase.

    Attributes:
        Q: Stage weights ``(..., T, D-1, D-1)``.
        r: Stage references ``(..., T, D-1)``.
        Q_T: Terminal weight ``(..., D-1, D-1)``.
        r_T: Terminal reference ``(..., D-1)``.
        component: Index of the chosen component at every phase ``(..., T+1)`` (into the mode's
            components when a mode was given).
    """

    Q: torch.Tensor
    r: torch.Tensor
    Q_T: torch.Tensor
    r_T: torch.Tensor
    component: torch.Tensor


def phase_lqr_costs(
    ensemble: CostToGoEnsemble | QuadraticCostToGo,
    phases: torch.Tensor,
    *,
    mode: int | None = None,
) -> PhaseLQRCosts:
    """Turn a phase ensemble into time-varying quadratic tracking costs for :func:`solve_lqr`.

    At every phase ``φ_t`` the component with the largest phase-updated weight (see
    :func:`quadratic_at_phase`) is taken and its conditional precision and mean become
    ``(Q_t, r_t)``: the "most probable cost-to-go model" of Sec. 4.3, used as the tracking cost
    of the Riccati recursion (footnote 1). This is a heuristic: the learned quadratics are
    cost-to-go functions, used here as stage costs; the last phase gives the terminal cost.

    Args:
        ensemble: Ensemble (or components) over ``[x, φ]`` (phase last).
        phases: Phases ``(..., T+1)`` with ``T >= 1``, e.g. ``linspace(0, 1, T + 1)``.
        mode: Restrict to this mode's components; all components if ``None``.

    Returns:
        A :class:`PhaseLQRCosts` with ``Q (..., T, D-1, D-1)``, ``r (..., T, D-1)``,
        ``Q_T``, ``r_T`` and the chosen components ``(..., T+1)``.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: If ``phases`` has fewer than two entries on its last axis, or see
            :func:`quadratic_at_phase`.
    """
    from torch_eioc.features import check_phase

    check_phase("phases", phases)
    if phases.dim() < 1 or phases.shape[-1] < 2:
        raise ValueError(
            f"phases must have shape (..., T+1) with T >= 1, got {tuple(phases.shape)}"
        )
    quad = quadratic_at_phase(ensemble, phases, mode=mode)
    best = quad.log_weight.argmax(-1)  # (..., T+1)
    idx = best[..., None, None]
    mean = quad.mean.gather(-2, idx.expand(*best.shape, 1, quad.mean.shape[-1])).squeeze(-2)
    prec_idx = idx.unsqueeze(-1).expand(*best.shape, 1, *quad.precision.shape[-2:])
    prec = quad.precision.gather(-3, prec_idx).squeeze(-3)  # (..., T+1, n, n)
    return PhaseLQRCosts(
        prec[..., :-1, :, :], mean[..., :-1, :], prec[..., -1, :, :], mean[..., -1, :], best
    )
