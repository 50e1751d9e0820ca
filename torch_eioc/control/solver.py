"""The shared mixture solver of the one-step controllers (eqs. 3, 4, 6, 11).

:class:`MixtureSolver` is the one object behind :func:`~torch_eioc.control.lq_control`,
:func:`~torch_eioc.control.next_state_target`, :func:`~torch_eioc.control.soft_min_control`
and :class:`~torch_eioc.policy.EIOCPolicy`. It *compiles* a cost (an ensemble or a set of
components over ``D`` dimensions) and passive dynamics once into per-component quadratics in a
decision variable ``v`` of dimension ``n``:

* ``decision="control"`` (eq. 6): ``v = u``, the next state ``x' = f(x) + B v`` and the
  control weight ``P = R``;
* ``decision="next_state"`` (eq. 3): ``v = x' - f(x)`` and ``P = W = Σ0⁻¹`` (the passive-noise
  precision, or the inverse of a given covariance).

With ``E`` the map from ``v`` to ``x' - f(x)`` (``B`` or ``I``), every component's cost is the
quadratic ``J_k(f + E v) = q_k + a_kᵀ v + ½ vᵀ M_k v`` with ``M_k = Eᵀ Λ_k E`` (parameter-only,
compiled) and ``q_k = J_k(f)``, ``a_k = Eᵀ Λ_k (f - μ_k)`` (per state). The objective is

.. code-block:: text

    F(v) = ½ vᵀ P v + Σ_g β_g J_g(v),   J_g(v) = -log Σ_{k ∈ g} w_k exp(-J_k(f + E v))

for one group (a mode, or the whole ensemble with its global weights; ``β = 1``) or the ``S``
modes with belief weights ``β`` (renormalised to sum to one). Since ``Σ_g β_g = 1`` the term
``½ vᵀ P v`` is folded into every component, ``M'_k = M_k + P``, ``J'_k = J_k + ½ vᵀ P v``, so
that with ``h_k = a_k + M'_k v``, the within-group responsibilities ``r_k`` of
``z_k = log w_k - J'_k`` and ``ρ_k = β_g r_k``:

.. code-block:: text

    F = -Σ_g β_g LSE_g(z),   ∇F = Σ_k ρ_k h_k,
    ∇²F = Σ_k ρ_k M'_k - [Σ_k ρ_k h_k h_kᵀ - Σ_g β_g h̄_g h̄_gᵀ],   h̄_g = Σ_{k ∈ g} r_k h_k.

The parameter-only part (``M'_k``, ``(M'_k)⁻¹``, the within-mode weights and, for the fast
path, the expanded weights below) is re-built only when a parameter or buffer of the cost or the
dynamics changes (in place, by ``load_state_dict`` or by ``.to()``); every iteration then costs
``O(K n²)`` per state. The objective is not convex, so (as in :func:`solve`):

* the iteration starts from the best (lowest ``F``) of ``v = 0`` and the closed-form optima
  ``v_k = -(M'_k)⁻¹ a_k`` of the ``n_starts`` components with the smallest single-component
  bound ``q_k + ½ a_kᵀ v_k - log w_k - log β_g >= min F``;
* where the Hessian is indefinite the saddle-free Newton direction ``-V |Λ|⁻¹ Vᵀ ∇F`` is used;
* a Newton step is checked against the Armijo condition; elements that fail it backtrack to
  ``½, ¼, ⅛`` of the step (exact line values of the quadratics), falling back to the mean-shift
  (majorise-minimise) point ``v - (Σ_k ρ_k M'_k)⁻¹ ∇F``, which never increases ``F``; a step
  whose test fails only by rounding is re-tested with the decrease computed from the exact
  changes of the quadratics, ``-Σ_g β_g log1p(Σ_{k ∈ g} r_k expm1(-ΔJ_k))``;
* an element stops when its step ``d`` satisfies ``‖d‖ <= tol (1 + ‖v‖)`` (the step is then
  taken); only unconverged elements are iterated, so a batch gives the same result as a loop
  over its elements.

**Fast path** (no autograd needed for the iteration): every ``J_k(f)``, ``a_k``, start score and
optimum is a quadratic or affine function of ``x1 = [f - c, 1]`` (``c`` the mean of the
component means), so for all components of a group they are two matrix products with cached
weights, and the mode costs ``J_s(x)`` of the belief filter are one more. The expansion trades
the cancellation-free ``(x - μ_k)ᵀ Λ_k (x - μ_k)`` for a rounding error of about
``eps (sqrt(λ_max) ‖x1‖ + max_k ‖μ_k - c‖_{Λ_k})²``; it is used in the states' dtype where this
bound is at most ``1e-3``, otherwise in float64 (then rounded back), otherwise (far states) the
exact per-component terms are used (``expanded=False`` forces them). All paths run the same
iteration on the same quadratics and agree up to rounding.

**Control loops**: :meth:`MixtureSolver.evidence` returns the mode costs of the belief filter
with the expanded component costs, which :meth:`MixtureSolver.solve_modes` reuses when the
passive map is the identity; :meth:`MixtureSolver.belief_step` fuses evidence, filter update
and the Newton solve of the believed mode into one fixed graph (gathered mode blocks, a fixed
number of steps, no synchronisation; optionally ``torch.compile``'d), re-solving eagerly the
states where the iteration above would branch.

**Gradients**: the iteration runs without autograd, then one Newton step is taken from the
detached solution with the exact, differentiable quadratics (the implicit-function-theorem
gradient, exact at a stationary point), so the solution is differentiable in the cost
parameters, ``x`` (through ``f``), the dynamics' ``B``, ``R``, ``Σ0`` and the belief, at the
cost of one iteration.
"""

from __future__ import annotations

import contextlib
import math
import threading
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from torch.nn import functional as F

from torch_eioc._math import LOG_2PI
from torch_eioc._validation import (
    all_finite,
    check_bool,
    check_choice,
    check_finite,
    check_float,
    check_int,
    check_last_dim,
    float_data,
    segment_logsumexp,
)
from torch_eioc.belief import filter_update
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import LinearDynamics, PassiveDynamics, check_dynamics
from torch_eioc.ensemble import CostToGoEnsemble, cost_components

try:  # dynamo's own guards (private API; present in the pinned torch, 2.11)
    from torch._C._dynamo.guards import GlobalStateGuard, TensorGuards

    _HAVE_GUARDS = True
except ImportError:  # pragma: no cover - another torch: every call goes through dynamo
    _HAVE_GUARDS = False

__all__ = [
    "DECISIONS",
    "METHODS",
    "BeliefStep",
    "MixtureSolver",
    "ModeEvidence",
    "ObjectiveValue",
    "OneStepSolution",
    "check_solver_options",
    "least_squares_gain",
]

DECISIONS = ("control", "next_state")
METHODS = ("newton", "mean_shift")
_ARMIJO = 1e-4
_BACKTRACK = (0.5, 0.25, 0.125)
_FAST_ERROR = 1e-3  # the largest admitted bound on the rounding error of an expanded cost
_CHUNK = 512  # the most states of one mode solved together
_SMALL = 4096  # up to this many (state, component) pairs: the reductions with fewest ops


class OneStepSolution(NamedTuple):
    """Result of :meth:`MixtureSolver.solve`.

    Attributes:
        u: Controls ``(..., Du)``: the decision itself for ``decision="control"``; for
            ``"next_state"`` the minimum-``R``-norm least-squares solution of
            ``B u = x' - f(x)``.
        x_next: Next states ``(..., D)``, ``f(x) + B u`` resp. the MAP next state.
        v: The decision variable ``(..., n)``.
        converged: Whether each state met the step tolerance ``(...)`` (bool).
        iterations: Iterations performed (the maximum over the batch; ``0`` in closed form).
        grad_norm: ``‖∇F(v)‖`` ``(...)`` at the solution (exact quadratics), or ``None`` unless
            requested.
        expansion: The dtype in which the expanded quadratics were evaluated, or ``None`` when
            the exact per-component terms were used.
    """

    u: torch.Tensor
    x_next: torch.Tensor
    v: torch.Tensor
    converged: torch.Tensor
    iterations: int
    grad_norm: torch.Tensor | None
    expansion: torch.dtype | None


# ---------------------------------------------------------------------- compiled data
class BeliefStep(NamedTuple):
    """Result of :meth:`MixtureSolver.belief_step`.

    Attributes:
        costs: Per-mode costs ``J_s(x)`` ``(N, S)``.
        log_belief: The updated log-belief ``(N, S)``.
        u: Controls ``(N, Du)`` for the argmax mode of ``log_belief``.
    """

    costs: torch.Tensor
    log_belief: torch.Tensor
    u: torch.Tensor


class ModeEvidence(NamedTuple):
    """Result of :meth:`MixtureSolver.evidence`: the mode costs and what a fast solve reuses.

    Attributes:
        costs: Per-mode costs ``J_s(x)`` ``(..., S)`` (the belief filter's evidence, eq. 13).
        x: The states ``(N, D)``, flattened, in the cost's dtype.
        batch: The batch shape ``(...)`` of the states.
        out_dtype: The dtype of the results (the package's dtype rule).
        logits: ``log w_k - J_k(x)`` ``(N, S Kp)`` (within-mode weights, every mode's padded
            slots) in the dtype of the expansion, or ``None`` when the exact terms were used.
        x1: ``[x - c, 1]`` ``(N, D+1)`` of the expansion (or ``None``).
        phi: Its pairs ``(N, F)`` (or ``None``).
    """

    costs: torch.Tensor
    x: torch.Tensor
    batch: tuple[int, ...]
    out_dtype: torch.dtype
    logits: torch.Tensor | None
    x1: torch.Tensor | None
    phi: torch.Tensor | None


class ObjectiveValue(NamedTuple):
    """Result of :meth:`MixtureSolver.objective`.

    Attributes:
        value: ``F(v)`` ``(...)``.
        grad: ``∇F(v)`` ``(..., n)``.
        hess: ``∇²F(v)`` ``(..., n, n)``.
    """

    value: torch.Tensor
    grad: torch.Tensor
    hess: torch.Tensor


class _Params(NamedTuple):
    """Parameter-only quantities (differentiable when built under autograd)."""

    mean: torch.Tensor  # (K+1, D), a zero padding component last
    chol: torch.Tensor  # (K+1, D, D), covariance Cholesky factors (identity padding)
    precision: torch.Tensor  # (K+1, D, D)
    log_norm: torch.Tensor  # (K+1,)
    log_w: torch.Tensor  # (K,), global
    log_w_mode: torch.Tensor  # (K,), normalised within each mode
    E: torch.Tensor  # (D, n)
    E_T: torch.Tensor  # (n, D), contiguous
    P: torch.Tensor  # (n, n)
    M: torch.Tensor  # (K+1, n, n), Eᵀ Λ_k E
    gain: torch.Tensor  # (Du, n): u = v @ gainᵀ


class _Group(NamedTuple):
    """One problem layout: ``G`` groups of ``Kp`` components (``G = 1``: one mode or all).

    ``idx`` lists the components (``K`` = the padding component); ``lw`` their log-weights
    (``-inf`` for padding) normalised within the group. The expanded weights ``w_f``, ``w_av``
    and ``bias_f`` are ``None`` for a differentiable (exact) layout.
    """

    n_groups: int
    idx: torch.Tensor  # (G Kp,) long
    lw: torch.Tensor  # (G Kp,)
    mp_t: torch.Tensor  # (n, n G Kp): v @ mp_t = M'_k v laid out (n, G Kp)
    mp_flat: torch.Tensor  # (G Kp, n²)
    m_sym: torch.Tensor  # (T, G Kp): pᵀ M'_k p = (p_i p_j)_{i <= j} @ m_sym
    h_inv: torch.Tensor  # (G Kp, n, n), (M'_k)⁻¹
    mp_stack: torch.Tensor  # (n G Kp, n): mp_stack @ v = M'_k v laid out (n, G Kp)
    tri: tuple[torch.Tensor, torch.Tensor]  # (T,) each: pairs i <= j of the n decisions
    w_f: torch.Tensor | None  # (F, 2 G Kp + 1): [lw - q | lw - score | +inf] (with the bias)
    bias_f: torch.Tensor | None  # (2 G Kp + 1,)
    w_av: torch.Tensor | None  # (D+1, (2 G Kp + 1) n): [a (n, G Kp) | v_k (G Kp, n) | 0]


class _Terms(NamedTuple):
    """Per-state data of a problem: ``N`` states of one layout."""

    z0: torch.Tensor  # (N, G Kp): lw - q, the logits at v = 0
    a: torch.Tensor  # (N, n G Kp): a_k laid out (n, G Kp)
    beta: torch.Tensor | None  # (N, G); None for one group
    neg_score: torch.Tensor  # (N, G Kp + 1): -(single-component bound); +inf for v = 0 (last)
    optima: torch.Tensor  # (N, (G Kp + 1) n): v_k = -(M'_k)⁻¹ a_k, then v = 0


class _Eval(NamedTuple):
    value: torch.Tensor  # (N,)
    grad: torch.Tensor  # (N, n)
    hess: torch.Tensor  # (N, n, n)
    hess_pd: torch.Tensor  # (N, n, n), Σ ρ M' (the mean-shift matrix)
    h: torch.Tensor  # (N, n, G Kp)
    z: torch.Tensor  # (N, G Kp)
    r: torch.Tensor  # (N, G Kp), within-group responsibilities


class _Expansion(NamedTuple):
    """Expanded mode-cost weights and the accuracy limit, in one dtype."""

    center: torch.Tensor  # (D,)
    tri: tuple[torch.Tensor, torch.Tensor]  # (F,) each: pairs i <= j of the D+1 features
    w_ev: torch.Tensor  # (F, S Kp): lw_k - J_k (with the bias)
    bias_ev: torch.Tensor  # (S Kp,), -inf for padding
    n_modes: int
    radius2: float  # the largest admitted ‖x1‖² (negative: never accurate)
    radius2_t: torch.Tensor  # () the same, a tensor (a graph input: no recompile per value)


class _StepData(NamedTuple):
    """Parameter-only data of :meth:`MixtureSolver.belief_step`, every mode in the slot layout.

    ``S`` modes of ``Kp`` slots (mode ``s`` in the slots ``s Kp ... s Kp + Kp - 1``, padding
    with ``-inf`` log-weight and zero ``a_k``), the component index last, so that the fused
    graph's per-state loops run over contiguous components.
    """

    ga: torch.Tensor  # (S, D+1, n, Kp): a_k = Σ_d ga[s, d, :, k] x1_d (zero for padding)
    mp: torch.Tensor  # (S, n, n, Kp): M'_k = M_k + P
    h_inv: torch.Tensor  # (S, n, n, Kp): (M'_k)⁻¹
    width: int  # Kp


class _Compiled(NamedTuple):
    key: tuple[object, ...]
    refs: list[torch.Tensor]  # keeps the storages alive, so their addresses stay unique
    params: _Params  # detached
    slots: torch.Tensor  # (S, Kp) long, the padded mode layout
    members: tuple[torch.Tensor, ...]  # S index tensors (K_s,)
    groups: dict[tuple[object, ...], _Group]  # by (layout, dtype)
    expansions: dict[torch.dtype, _Expansion]
    steps: dict[torch.dtype, _StepData]
    identity: bool  # the passive map is exactly f(x) = x (LinearDynamics, A = I, c = 0)


def _sym(m: torch.Tensor) -> torch.Tensor:
    return 0.5 * (m + m.mT)


def _spd_inverse(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of symmetric positive-definite matrices ``(..., n, n)`` via Cholesky."""
    return _sym(torch.cholesky_inverse(torch.linalg.cholesky(matrix)))


def least_squares_gain(B: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """The gain ``G (Du, D)`` of the minimum-``R``-norm least-squares control.

    ``G δ = argmin{½ uᵀ R u : u minimises ‖B u - δ‖}``, computed with a pseudo-inverse,
    ``G = L⁻ᵀ pinv(B L⁻ᵀ)`` (``R = L Lᵀ``); unique even for a rank-deficient ``B``.

    Args:
        B: Input gain ``(D, Du)``.
        R: Control weight ``(Du, Du)``, symmetric positive definite.

    Returns:
        ``G`` ``(Du, D)``, differentiable in ``B`` and ``R``.
    """
    r_chol = torch.linalg.cholesky(R)  # R = L Lᵀ
    c_mat: torch.Tensor = torch.linalg.solve_triangular(r_chol, B.T, upper=False).T
    pinv = torch.linalg.pinv(c_mat)  # (Du, D), pinv(B L⁻ᵀ)
    gain: torch.Tensor = torch.linalg.solve_triangular(r_chol.T, pinv, upper=True)
    return gain  # L⁻ᵀ pinv(B L⁻ᵀ)


def _padded_slots(mode_index: torch.Tensor, n_modes: int) -> torch.Tensor:
    """``(S, Kp)`` matrix whose row ``s`` lists the components of mode ``s`` (padded with ``K``)."""
    k = mode_index.shape[0]
    order = torch.argsort(mode_index, stable=True)  # (K,)
    counts = torch.bincount(mode_index, minlength=n_modes)  # (S,)
    starts = torch.cumsum(counts, 0) - counts
    width = max(int(counts.max()), 1)
    slot = torch.arange(k, device=mode_index.device) - starts[mode_index[order]]
    out = torch.full((n_modes, width), k, dtype=torch.long, device=mode_index.device)
    out[mode_index[order], slot] = order
    return out


def _pairs(x: torch.Tensor, tri: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``(x_i x_j)_{i <= j}`` ``(..., T)`` of ``x`` ``(..., n)``."""
    return x.index_select(-1, tri[0]) * x.index_select(-1, tri[1])


def _floor(dtype: torch.dtype) -> float:
    """``½ log(tiny)``: exponentials below it are clamped (or zeroed) to avoid subnormals."""
    return 0.5 * math.log(torch.finfo(dtype).tiny)


def _softmax_lse(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax ``(..., L)`` and the negated log-sum-exp ``(...)`` over the last axis.

    Small tensors (or under autograd): ``torch.softmax`` and ``log max r - max z`` (few
    operations). Large ones: terms more than ``-½ log(tiny)`` below the maximum are clamped there
    and probabilities below ``sqrt(tiny)`` set to zero, which keeps the arithmetic out of the
    slow subnormal range and changes the sum by less than ``L sqrt(tiny)`` relative.
    """
    if z.numel() <= _SMALL or torch.is_grad_enabled():
        r = torch.softmax(z, dim=-1)
        return r, r.amax(-1).log_().sub_(z.amax(-1))
    top = z.amax(dim=-1, keepdim=True)
    floor = _floor(z.dtype)
    e = (z - top).clamp_(min=floor).exp_()
    e = F.threshold(e, 1.5 * math.exp(floor), 0.0, inplace=True)
    total = e.sum(dim=-1, keepdim=True)
    return e.div_(total), total.log_().add_(top).squeeze(-1).neg_()


def _lse(z: torch.Tensor) -> torch.Tensor:
    """Log-sum-exp over the last axis; differentiable, stable (no subnormals)."""
    top = z.detach().amax(dim=-1, keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    terms = (z - top).clamp(min=_floor(z.dtype)).exp()
    return terms.sum(-1).log() + top.squeeze(-1)


# ---------------------------------------------------------------------- the iteration
def _evaluate(g: _Group, t: _Terms, v: torch.Tensor) -> _Eval:
    """Objective, gradient, Hessian and its positive-definite part at ``v`` ``(N, n)``.

    The per-component gradients are laid out ``h (N, n, K)``, so that the products with ``v``
    are row-vector times matrix (fast batched kernels).
    """
    n_batch, n = v.shape
    k = g.lw.shape[0]
    h = torch.addmm(t.a, v, g.mp_t).view(n_batch, n, k)  # a_k + M'_k v
    v3 = v.unsqueeze(1)  # (N, 1, n)
    # z_k = lw_k - q_k - a_kᵀ v - ½ vᵀ M'_k v = z0_k - ½ (h_k + a_k)ᵀ v
    z = torch.baddbmm(t.z0.unsqueeze(1), v3, h + t.a.view(n_batch, n, k), alpha=-0.5)
    z = z.view(n_batch, k)
    if t.beta is None:
        r, value = _softmax_lse(z)
        rho = r
        hr = h * r.unsqueeze(1)  # (N, n, K)
        grad = hr.sum(-1)  # Σ r h
        outer = None
    else:
        n_groups = t.beta.shape[-1]
        r3, neg_lse = _softmax_lse(z.view(n_batch, n_groups, -1))  # (N, G, Kp), (N, G)
        r = r3.reshape(n_batch, k)
        value = (t.beta * neg_lse).sum(-1)
        rho = (r3 * t.beta.unsqueeze(-1)).reshape(n_batch, k)
        hr = h * rho.unsqueeze(1)
        hbar = (h.view(n_batch, n, n_groups, -1) * r3.unsqueeze(1)).sum(-1)  # (N, n, G)
        grad = hr.sum(-1)
        outer = (hbar * t.beta.unsqueeze(1)) @ hbar.mT  # Σ_g β_g h̄_g h̄_gᵀ
    hess_pd = torch.mm(rho, g.mp_flat).view(n_batch, n, n)  # Σ ρ M'
    hess = torch.baddbmm(hess_pd, hr, h.mT, alpha=-1.0)
    if outer is None:
        hess = hess.baddbmm_(grad.unsqueeze(-1), grad.unsqueeze(-2))  # + h̄ h̄ᵀ
    else:
        hess = hess.add_(outer)
    return _Eval(value, grad, hess, hess_pd, h, z, r)


def _gradient(g: _Group, t: _Terms, v: torch.Tensor) -> torch.Tensor:
    """``∇F(v)`` ``(N, n)`` for one group (no Hessian; differentiable)."""
    n_batch, n = v.shape
    k = g.lw.shape[0]
    h = torch.addmm(t.a, v, g.mp_t).view(n_batch, n, k)
    z = torch.baddbmm(
        t.z0.unsqueeze(1), v.unsqueeze(1), h + t.a.view(n_batch, n, k), alpha=-0.5
    )  # (N, 1, K)
    r = torch.softmax(z, dim=-1)
    return (h * r).sum(-1)


def _line_z(g: _Group, ev: _Eval, dirs: torch.Tensor, alphas: torch.Tensor) -> torch.Tensor:
    """Logits ``z`` ``(N, C, G Kp)`` at ``v + α_c d_c`` for directions ``(N, C, n)``, ``(C,)``.

    Exact for the quadratic components: ``J'_k(v + α d) = J'_k + α h_kᵀ d + ½ α² dᵀ M'_k d``.
    """
    n_batch, n_dir, _ = dirs.shape
    s1 = torch.bmm(dirs, ev.h)  # (N, C, K), h_kᵀ d
    s2 = (_pairs(dirs, g.tri).view(n_batch * n_dir, -1) @ g.m_sym).view(s1.shape)
    al = alphas.view(1, -1, 1)
    return ev.z.unsqueeze(1) - al * s1 - 0.5 * al.square() * s2


def _values_of(z: torch.Tensor, beta: torch.Tensor | None) -> torch.Tensor:
    """Objective ``(N, C)`` from logits ``(N, C, G Kp)``."""
    if beta is None:
        return _softmax_lse(z)[1]
    n_batch, n_dir, _ = z.shape
    neg_lse = _softmax_lse(z.view(n_batch, n_dir, beta.shape[-1], -1))[1]  # (N, C, G)
    return (neg_lse * beta.unsqueeze(1)).sum(-1)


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


def _direction(ev: _Eval, method: str) -> torch.Tensor:
    """Newton direction (saddle-free where the Hessian is indefinite) or the mean-shift step."""
    if method == "mean_shift":
        return -_solve_spd(ev.hess_pd, ev.grad)[0]
    chol, info = torch.linalg.cholesky_ex(ev.hess)
    if bool(info.any()):
        d, ok = _solve_spd(ev.hess, -ev.grad)
        bad = (~ok).nonzero().squeeze(-1)
        return d.index_put((bad,), _saddle_free(ev.hess[bad], ev.grad[bad]))
    return torch.cholesky_solve(ev.grad.unsqueeze(-1), chol).squeeze(-1).neg_()


def _restrict_terms(t: _Terms, idx: torch.Tensor) -> _Terms:
    return _Terms(
        t.z0[idx],
        t.a[idx],
        None if t.beta is None else t.beta[idx],
        t.neg_score[idx],
        t.optima[idx],
    )


def _restrict_eval(ev: _Eval, idx: torch.Tensor) -> _Eval:
    return _Eval(*(x[idx] for x in ev))


def _merge_eval(ev: _Eval, idx: torch.Tensor, part: _Eval) -> _Eval:
    return _Eval(*(x.index_put((idx,), p) for x, p in zip(ev, part, strict=True)))


def _decrease(g: _Group, t: _Terms, v: torch.Tensor, ev: _Eval, d: torch.Tensor) -> torch.Tensor:
    """``F(v + d) - F(v)`` ``(N,)`` from the exact changes ``ΔJ'_k = h_kᵀ d + ½ dᵀ M'_k d``.

    Not the difference of two rounded objective values: ``LSE(z - Δ) - LSE(z)`` is
    ``log1p(Σ_k r_k expm1(-Δ_k))``, which keeps its relative accuracy for a tiny step.
    """
    n_batch = v.shape[0]
    delta = -(_line_z(g, ev, d.unsqueeze(1), d.new_ones(1)).squeeze(1) - ev.z)  # (N, K)
    n_groups = 1 if t.beta is None else t.beta.shape[-1]
    r = ev.r.view(n_batch, n_groups, -1)
    dl = delta.view(n_batch, n_groups, -1)
    z = ev.z.view(n_batch, n_groups, -1)
    small = torch.where(r > 0, r * torch.expm1(-dl), torch.zeros_like(r)).sum(-1).log1p()
    large = torch.logsumexp(z - dl, dim=-1) - torch.logsumexp(z, dim=-1)
    change = torch.where(dl.neg().amax(-1) < 1.0, small, large)  # (N, G)
    if t.beta is None:
        return -change.squeeze(-1)
    return -(change * t.beta).sum(-1)


def _backtrack(g: _Group, t: _Terms, v: torch.Tensor, ev: _Eval, d: torch.Tensor) -> torch.Tensor:
    """Points ``(N, n)`` for elements whose full Newton step failed the Armijo test.

    Tries ``v + α d`` for ``α = ½, ¼, ⅛`` (exact line values of the quadratics) and falls back
    to the mean-shift point, which never increases ``F``.
    """
    d_ms = -_solve_spd(ev.hess_pd, ev.grad)[0]
    steps = v.new_tensor((*_BACKTRACK, 1.0))  # (C,)
    n_bt = len(_BACKTRACK)
    dirs = torch.cat([d.unsqueeze(1).expand(-1, n_bt, -1), d_ms.unsqueeze(1)], dim=1)
    vals = _values_of(_line_z(g, ev, dirs, steps), t.beta)  # (N, C)
    slope = (ev.grad * d).sum(-1, keepdim=True)  # (N, 1)
    accept = vals[:, :n_bt] <= ev.value.unsqueeze(-1) + _ARMIJO * steps[:n_bt] * slope
    accept = torch.cat([accept, torch.ones_like(accept[:, :1])], dim=1)  # mean-shift always
    first = accept.to(v.dtype).argmax(1)  # the largest acceptable step
    pts = v.unsqueeze(1) + steps.view(1, -1, 1) * dirs  # (N, C, n)
    return pts[torch.arange(v.shape[0], device=v.device), first]


def _repeat_terms(t: _Terms, times: int) -> _Terms:
    """Every state's terms repeated ``times`` times (consecutive rows; views for one state)."""
    if t.z0.shape[0] == 1:
        z0, a = t.z0.expand(times, -1), t.a.expand(times, -1)
        beta = None if t.beta is None else t.beta.expand(times, -1)
    else:
        z0, a = t.z0.repeat_interleave(times, 0), t.a.repeat_interleave(times, 0)
        beta = None if t.beta is None else t.beta.repeat_interleave(times, 0)
    return _Terms(z0, a, beta, t.neg_score, t.optima)


def _start(
    g: _Group, t: _Terms, n_starts: int, v0: torch.Tensor | None
) -> tuple[torch.Tensor, _Eval]:
    """The best starting point ``(N, n)`` and its evaluation.

    Candidates: ``v = 0`` and the optima of the ``n_starts`` best-scored components (with
    ``n_starts = 1`` the best-bound optimum only, without ``v = 0``; with ``0`` only ``v = 0``),
    and the warm start ``v0`` ``(N, n)`` if given; the lowest ``F`` wins. Small problems
    evaluate every candidate in full (one evaluation of ``N C`` points, fewest operations).
    """
    n_batch, k1 = t.neg_score.shape  # K + 1: the zero candidate is last
    n = g.mp_t.shape[0]
    optima = t.optima.view(n_batch, k1, n)
    if n_starts == 0:
        cand = optima[:, -1:]
    elif n_starts == 1:
        best = t.neg_score[:, :-1].argmax(-1, keepdim=True)  # (N, 1)
        cand = optima.gather(1, best.unsqueeze(-1).expand(n_batch, 1, n))
    else:
        top = t.neg_score.topk(min(n_starts, k1 - 1) + 1, dim=-1).indices  # v = 0 included
        if n_batch == 1:
            cand = optima[0].index_select(0, top[0]).unsqueeze(0)
        else:
            cand = optima.gather(1, top.unsqueeze(-1).expand(n_batch, top.shape[1], n))
    if v0 is not None:
        cand = torch.cat([cand, v0.unsqueeze(1)], dim=1)
    n_cand = cand.shape[1]  # (N, C, n)
    if n_cand == 1:
        v = cand[:, 0]
        return v, _evaluate(g, t, v)
    k = k1 - 1
    if n_batch * n_cand * k <= _SMALL:  # every candidate in full
        ev = _evaluate(g, _repeat_terms(t, n_cand), cand.view(-1, n))
        if n_batch == 1:
            i = int(ev.value.argmin())
            return cand[0, i : i + 1], _Eval(*(x[i : i + 1] for x in ev))
        rows = ev.value.view(n_batch, n_cand).argmin(1)
        rows = rows + torch.arange(0, n_batch * n_cand, n_cand, device=rows.device)
        return cand.view(-1, n)[rows], _restrict_eval(ev, rows)
    lin = torch.bmm(cand, t.a.view(n_batch, n, k))  # (N, C, K), a_kᵀ v
    quad = (_pairs(cand, g.tri).view(n_batch * n_cand, -1) @ g.m_sym).view(lin.shape)
    z = t.z0.unsqueeze(1) - lin - 0.5 * quad
    best = _values_of(z, t.beta).argmin(1)  # (N,)
    v = cand[torch.arange(n_batch, device=best.device), best]
    return v, _evaluate(g, t, v)


def _minimise(
    g: _Group,
    t: _Terms,
    *,
    method: str,
    max_iter: int,
    tol: float,
    n_starts: int,
    v0: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Minimise ``F`` (no autograd); returns ``v (N, n)``, converged ``(N,)``, iterations.

    Newton: the full step is taken and checked (Armijo) at the next evaluation, which the next
    iteration needs anyway; only elements that fail it are backtracked. Mean-shift: full MM
    steps. A converged element takes its last step and is frozen; the others are iterated.
    """
    if t.z0.shape[0] == 1 and t.beta is None:
        return _minimise_one(
            g, t, method=method, max_iter=max_iter, tol=tol, n_starts=n_starts, v0=v0
        )
    v, ev = _start(g, t, n_starts, v0)
    n_batch = v.shape[0]
    out = v
    idx = torch.arange(n_batch, device=v.device)  # the rows of out held by v, t and ev
    frozen: torch.Tensor | None = None  # converged rows still held (their steps are zeroed)
    converged = torch.zeros(n_batch, dtype=torch.bool, device=v.device)
    iterations = 0
    vn = torch.linalg.vector_norm
    for it in range(1, max_iter + 1):
        iterations = it
        d = _direction(ev, method)
        if frozen is not None:
            d = d.masked_fill_(frozen.unsqueeze(-1), 0.0)
        small = vn(d, dim=-1) <= vn(v, dim=-1).mul_(tol).add_(tol)  # ‖d‖ <= tol (1 + ‖v‖)
        v_new = v + d
        out = v_new if idx.numel() == n_batch else out.index_put((idx,), v_new)
        n_small = int(small.sum())
        if n_small:
            converged = converged.index_put((idx,), small)
        if it == max_iter or n_small == idx.numel():
            break
        frozen = small if n_small else None
        if 2 * n_small >= idx.numel():  # drop the converged rows once they are the majority
            kept = (~small).nonzero().squeeze(-1)
            idx, v, d, v_new = idx[kept], v[kept], d[kept], v_new[kept]
            t, ev, frozen = _restrict_terms(t, kept), _restrict_eval(ev, kept), None
        ev_new = _evaluate(g, t, v_new)
        if method == "newton":
            slope = (ev.grad * d).sum(-1)
            bad = ~(ev_new.value <= ev.value + _ARMIJO * slope)  # NaN counts as a failure
            if frozen is not None:
                bad &= ~frozen
            if bool(bad.any()):
                b = bad.nonzero().squeeze(-1)
                # a tiny step's decrease is lost in the rounding of F: test the exact decrease
                t_b, ev_b = _restrict_terms(t, b), _restrict_eval(ev, b)
                fine = _decrease(g, t_b, v[b], ev_b, d[b]) <= _ARMIJO * slope[b]
                fine &= torch.isfinite(ev_new.value[b])
                if not bool(fine.all()):
                    keep = (~fine).nonzero().squeeze(-1)
                    b, t_b, ev_b = b[keep], _restrict_terms(t_b, keep), _restrict_eval(ev_b, keep)
                    v_b = _backtrack(g, t_b, v[b], ev_b, d[b])
                    v_new = v_new.index_put((b,), v_b)
                    ev_new = _merge_eval(ev_new, b, _evaluate(g, t_b, v_b))
                    out = v_new if idx.numel() == n_batch else out.index_put((idx,), v_new)
        v, ev = v_new, ev_new
    return out, converged, iterations


def _evaluate_one(
    g: _Group, z0: torch.Tensor, a: torch.Tensor, a2: torch.Tensor, v: torch.Tensor
) -> _Eval:
    """:func:`_evaluate` of one state and one group on unbatched tensors (fewest operations).

    ``z0`` ``(K,)``, ``a`` ``(n K,)`` and its view ``a2`` ``(n, K)``, ``v`` ``(n,)``; the
    result has the shapes of :class:`_Eval` without the batch dimension.
    """
    n, k = a2.shape
    h = torch.addmv(a, g.mp_stack, v).view(n, k)  # a_k + M'_k v
    z = torch.addmv(z0, (h + a2).T, v, alpha=-0.5)  # z0 - ½ (h_k + a_k)ᵀ v
    r = torch.softmax(z, 0)
    value = r.amax().log_().sub_(z.amax())  # -LSE(z) = log max r - max z (torch.logsumexp: slow)
    hr = h * r
    grad = hr.sum(-1)
    hess_pd = (r @ g.mp_flat).view(n, n)
    hess = torch.addmm(hess_pd, hr, h.T, alpha=-1.0).addr_(grad, grad)
    return _Eval(value, grad, hess, hess_pd, h, z, r)


def _batched(ev: _Eval) -> _Eval:
    """An unbatched :class:`_Eval` as a batch of one."""
    return _Eval(*(x.unsqueeze(0) for x in ev))


def _minimise_one(
    g: _Group,
    t: _Terms,
    *,
    method: str,
    max_iter: int,
    tol: float,
    n_starts: int,
    v0: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """:func:`_minimise` for one state and one group on unbatched tensors.

    The same iteration (starts, Newton / mean-shift steps, Armijo test with the exact-decrease
    re-test, backtracking) with the tests on Python floats; the rare branches (an indefinite
    Hessian, a failed Armijo test) use the batched functions on a batch of one.
    """
    k1, n = t.neg_score.shape[1], g.mp_t.shape[0]
    z0, a = t.z0[0], t.a[0]
    a2 = a.view(n, k1 - 1)
    optima = t.optima[0].view(k1, n)  # the last row is v = 0
    if n_starts == 0:
        cand = optima[-1:]
    elif n_starts == 1:
        i = int(t.neg_score[0, :-1].argmax())
        cand = optima[i : i + 1]
    else:
        cand = optima.index_select(0, t.neg_score[0].topk(min(n_starts, k1 - 1) + 1).indices)
    if v0 is not None:
        cand = torch.cat([cand, v0.view(1, n)])
    if cand.shape[0] == 1:
        v = cand[0]
    else:  # the objective at every candidate, from the exact quadratic costs
        z = torch.addmm(z0, cand, a2, alpha=-1.0)  # z0 - a_kᵀ v
        z = torch.addmm(z, _pairs(cand, g.tri), g.m_sym, alpha=-0.5)  # - ½ vᵀ M'_k v
        i = int(_neg_lse(z).argmin())  # the lowest F = -LSE
        v = cand[i]
    ev = _evaluate_one(g, z0, a, a2, v)
    t1 = _Terms(t.z0, t.a, None, t.neg_score, t.optima)
    for it in range(1, max_iter + 1):
        if method == "newton":
            chol, info = torch.linalg.cholesky_ex(ev.hess)
            if int(info):  # indefinite: the saddle-free direction
                step_ = -_direction(_batched(ev), method)[0]
            else:
                step_ = torch.cholesky_solve(ev.grad.unsqueeze(-1), chol).view(n)  # -d
        else:
            step_ = -_direction(_batched(ev), method)[0]
        step, norm = torch.linalg.vector_norm(torch.stack([step_, v]), dim=-1).tolist()
        v_new = v - step_
        if step <= tol * (1.0 + norm):  # ‖d‖ <= tol (1 + ‖v‖)
            return v_new.view(1, n), v.new_ones(1, dtype=torch.bool), it
        if it == max_iter:
            break
        ev_new = _evaluate_one(g, z0, a, a2, v_new)
        if method == "newton":
            new, old, slope = torch.stack([ev_new.value, ev.value, ev.grad @ step_]).tolist()
            slope = -slope  # ∇Fᵀ d
            if not new <= old + _ARMIJO * slope:  # NaN counts as a failure
                # a tiny step's decrease is lost in the rounding of F: test the exact decrease
                ev_b, v_b, d_b = _batched(ev), v.view(1, n), -step_.view(1, n)
                dec = float(_decrease(g, t1, v_b, ev_b, d_b)) if math.isfinite(new) else math.nan
                if not dec <= _ARMIJO * slope:
                    v_new = _backtrack(g, t1, v_b, ev_b, d_b)[0]
                    ev_new = _evaluate_one(g, z0, a, a2, v_new)
        v, ev = v_new, ev_new
    return v_new.view(1, n), v.new_zeros(1, dtype=torch.bool), max_iter


# ---------------------------------------------------------------------- the fast step
_FUSED_ITERS = 3  # Newton steps of the fused step (states still moving are re-solved)


def _neg_lse(z: torch.Tensor) -> torch.Tensor:
    """``-logsumexp`` over the last axis in three dispatches (``torch.logsumexp`` takes ~10).

    The maximum of ``log_softmax(z)`` is ``-log Σ exp(z - max z)``; every row must hold a
    finite entry (no ``+inf``).
    """
    return torch.log_softmax(z, dim=-1).amax(-1).sub_(z.amax(-1))


def _clamped_neg_lse(z: torch.Tensor) -> torch.Tensor:
    """``-logsumexp`` over the last axis: few operations when small, clamped when large.

    Large tensors go through :func:`_softmax_lse` (no subnormal exponentials).
    """
    if z.numel() <= _SMALL:
        return torch.logsumexp(z, -1).neg_()
    return _softmax_lse(z)[1]


def _eval_kept(
    z0: torch.Tensor, a: torch.Tensor, mp: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Value ``(N,)``, gradient ``(N, n)`` and Hessian ``(N, n, n)`` of ``F`` (one group).

    ``z0`` ``(N, m)`` (``lw_k - q_k``), ``a`` ``(N, n, m)`` and ``M'_k`` ``(N, n, n, m)`` hold
    each state's own ``m`` components, last; ``v`` ``(N, n)``. The formulas of
    :func:`_evaluate`, written as broadcast products and sums (``torch.compile`` fuses them into
    a few loops over the contiguous components).
    """
    h = a + (mp * v[:, None, :, None]).sum(2)  # (N, n, m), a_k + M'_k v
    z = z0 - 0.5 * ((h + a) * v[:, :, None]).sum(1)  # (N, m)
    r = torch.softmax(z, dim=-1)
    value = r.amax(-1).log() - z.amax(-1)  # -LSE(z)
    hr = h * r[:, None]
    grad = hr.sum(-1)  # (N, n)
    hess = (mp * r[:, None, None]).sum(-1) - (hr[:, :, None] * h[:, None]).sum(-1)
    return value, grad, hess + grad[:, :, None] * grad[:, None, :]


def _unrolled_newton(hess: torch.Tensor, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``-hess⁻¹ grad`` ``(N, n)`` by an unrolled Cholesky factorisation, and ``ok`` ``(N,)``.

    Elementwise operations only (``n`` is small and static), so that ``torch.compile`` fuses
    the factorisation and both triangular solves into the surrounding kernel; ``ok`` is
    ``False`` where a pivot is not positive (the Hessian is not positive definite).
    """
    n = hess.shape[-1]
    cols: list[list[torch.Tensor]] = []  # cols[j][i - j] = L[i, j], i >= j
    ok = torch.ones_like(hess[:, 0, 0], dtype=torch.bool)
    for j in range(n):
        s = hess[:, j, j]
        for k in range(j):
            s = s - cols[k][j - k].square()
        ok = ok & (s > 0)
        d = s.clamp_min(torch.finfo(hess.dtype).tiny).sqrt()
        col = [d]
        for i in range(j + 1, n):
            t = hess[:, i, j]
            for k in range(j):
                t = t - cols[k][i - k] * cols[k][j - k]
            col.append(t / d)
        cols.append(col)
    y: list[torch.Tensor] = []  # L y = grad
    for i in range(n):
        t = grad[:, i]
        for k in range(i):
            t = t - cols[k][i - k] * y[k]
        y.append(t / cols[i][0])
    x: list[torch.Tensor | None] = [None] * n  # Lᵀ x = y
    for i in reversed(range(n)):
        t = y[i]
        for k in range(i + 1, n):
            xk = x[k]
            assert xk is not None
            t = t - cols[i][k - i] * xk
        x[i] = t / cols[i][0]
    return -torch.stack([t for t in x if t is not None], dim=-1), ok


def _fast_core(
    x1: torch.Tensor,
    z0_all: torch.Tensor,
    mode: torch.Tensor,
    ga: torch.Tensor,
    mp_all: torch.Tensor,
    h_inv_all: torch.Tensor,
    *,
    width: int,
    n_starts: int,
    tol: float,
    iters: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The fused per-state Newton solve of :meth:`MixtureSolver.belief_step` (a fixed graph).

    Gathers each state's mode block (``width`` slots) of the logits ``z0_all`` ``(N, S Kp)``
    and of the per-component ``a_k`` (``ga``), ``M'_k`` and ``(M'_k)⁻¹`` (``(S, ..., Kp)``,
    components last), computes every component's optimum ``v_k = -(M'_k)⁻¹ a_k`` and bound,
    starts as :func:`_start` (the best, lowest ``F``, of ``v = 0`` and the optima of the
    ``n_starts`` best-bounded components; the best optimum alone for ``n_starts = 1``) and runs
    exactly ``iters`` Newton steps of :func:`_minimise` (the direction by an unrolled Cholesky
    factorisation when compiling). A state whose step meets the tolerance takes it and is
    frozen, as in :func:`_minimise`. No data-dependent branch and no synchronisation, so that
    ``torch.compile`` turns it into one fixed graph.

    Returns:
        ``v`` ``(N, n)`` and ``redo`` ``(N,)`` (bool): the states to solve with
        :func:`_minimise` instead, where it branches (an indefinite Hessian, a failed Armijo
        test) or that did not converge within ``iters`` steps.
    """
    n_batch = x1.shape[0]
    n = mp_all.shape[1]
    block = (mode * width).unsqueeze(-1) + torch.arange(width, device=mode.device)  # (N, Kp)
    z0 = z0_all.gather(1, block)  # (N, Kp)
    a = (ga[mode] * x1[:, :, None, None]).sum(1)  # (N, n, Kp)
    mp = mp_all[mode]  # (N, n, n, Kp)
    optima = -(h_inv_all[mode] * a[:, None]).sum(2)  # (N, n, Kp): v_k = -(M'_k)⁻¹ a_k
    score = z0 - 0.5 * (a * optima).sum(1)  # lw_k - q_k - ½ a_kᵀ v_k, -inf for padding
    top = score.topk(min(n_starts, width), dim=-1).indices  # (N, ns), best bounds first
    cand = optima.gather(2, top.unsqueeze(1).expand(n_batch, n, top.shape[1])).mT  # (N, ns, n)
    if n_starts > 1:  # and v = 0
        cand = torch.cat([cand, cand.new_zeros(n_batch, 1, n)], dim=1)
    # F at every candidate: z_k = z0_k - a_kᵀ v - ½ vᵀ M'_k v, per state
    c4 = cand[:, :, :, None]  # (N, C, n, 1)
    lin = (c4 * a[:, None]).sum(2)  # (N, C, Kp)
    quad = ((mp[:, None] * cand[:, :, None, :, None]).sum(3) * c4).sum(2)  # (N, C, Kp)
    best = _neg_lse(z0[:, None] - lin - 0.5 * quad).argmin(-1)  # (N,)
    v = cand.gather(1, best.view(n_batch, 1, 1).expand(n_batch, 1, n)).view(n_batch, n)
    value, grad, hess = _eval_kept(z0, a, mp, v)
    redo = torch.zeros(n_batch, dtype=torch.bool, device=v.device)
    done = torch.zeros_like(redo)
    vn = torch.linalg.vector_norm
    for it in range(iters):
        if torch.compiler.is_compiling():  # fused into the graph
            d, pd = _unrolled_newton(hess, grad)
        else:  # eagerly: two dispatches
            chol, info = torch.linalg.cholesky_ex(hess)
            d = torch.cholesky_solve(grad.unsqueeze(-1), chol).view(n_batch, n).neg()
            pd = info == 0
        small = vn(d, dim=-1) <= vn(v, dim=-1) * tol + tol  # ‖d‖ <= tol (1 + ‖v‖)
        redo = redo | (~pd & ~done)  # indefinite: _minimise's saddle-free step
        d = d.masked_fill((done | redo).unsqueeze(-1), 0.0)
        v = v + d
        done = done | small
        if it == iters - 1:
            break
        value_new, grad_new, hess_new = _eval_kept(z0, a, mp, v)
        armijo = value_new <= value + _ARMIJO * (grad * d).sum(-1)  # NaN counts as a failure
        redo = redo | ~(armijo | done)  # _minimise re-tests and backtracks
        value, grad, hess = value_new, grad_new, hess_new
    return v, redo | ~done


def _fused_step(
    x: torch.Tensor,
    center: torch.Tensor,
    tri0: torch.Tensor,
    tri1: torch.Tensor,
    w_ev: torch.Tensor,
    bias_ev: torch.Tensor,
    ga: torch.Tensor,
    mp: torch.Tensor,
    h_inv: torch.Tensor,
    log_belief: torch.Tensor,
    log_transition: torch.Tensor,
    radius2: torch.Tensor,
    *,
    tempering: float | None,
    n_modes: int,
    width: int,
    n_starts: int,
    tol: float,
    iters: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The graph of :meth:`MixtureSolver.belief_step` (no branch, no synchronisation).

    The checks are part of the graph, so that the caller synchronises once: ``status`` is
    ``1`` where the general path must run instead (a state or a mode cost not finite, a state
    outside the expansion's accurate radius, ``‖x1‖² > radius2`` (a 0-d tensor, so that a new
    value after a parameter change does not recompile), or a non-finite control of a
    state that is not re-solved), else ``2`` where some states are to be re-solved, else ``0``.

    Returns:
        Mode costs ``(N, S)``, the new log-belief ``(N, S)``, ``v (N, n)``, ``redo (N,)`` and
        ``status`` ``()`` (int64).
    """
    log_transition = torch.log_softmax(log_transition, dim=-1)  # logits or log T: log T
    x1 = torch.constant_pad_nd(x - center, (0, 1), 1.0)  # (N, D+1)
    phi = x1.index_select(-1, tri0) * x1.index_select(-1, tri1)  # (N, F)
    logits = torch.addmm(bias_ev, phi, w_ev)  # (N, S Kp): lw_k - J_k(x)
    costs = _neg_lse(logits.view(x.shape[0], n_modes, width))  # (N, S), eq. (13)'s evidence
    log_belief = filter_update(log_belief, costs, log_transition, tempering=tempering)
    mode = log_belief.argmax(-1)
    v, redo = _fast_core(
        x1, logits, mode, ga, mp, h_inv, width=width, n_starts=n_starts, tol=tol, iters=iters
    )
    finite = torch.isfinite(x).all(-1) & torch.isfinite(costs).all(-1)  # (N,)
    accurate = x1.square().sum(-1) <= radius2  # False for NaN
    general = ~(finite & accurate & (torch.isfinite(v).all(-1) | redo)).all()
    status = torch.where(general, 1, torch.where(redo.any(), 2, 0))
    return costs, log_belief, v, redo, status


_StepOut = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
_StepFn = Callable[..., _StepOut]
_STEP_OPTIONS: dict[str, object] = {"cpp_wrapper": True, "memory_planning": True}


def _bypass_direct() -> bool:
    """Whether a state dynamo guards on but a graph's direct call cannot see is active.

    Torch function and dispatch modes, functorch transforms and an enclosing compile change
    what the step computes: such a call goes through ``torch.compile``.
    """
    return (
        torch._C._len_torch_function_stack() > 0
        or torch._C._len_torch_dispatch_stack() > 0
        or torch._C._functorch.peek_interpreter_stack() is not None
        or torch.compiler.is_compiling()
    )


class _DirectGraph(NamedTuple):
    """A compiled graph of :class:`_CompiledStep` and what it was compiled for (no tensor)."""

    fn: Callable[..., object] | None  # None: call through torch.compile
    order: tuple[int, ...]  # the positions of the graph's inputs among the arguments
    tensors: TensorGuards  # the arguments' dtypes, devices, shapes, strides, dispatch keys
    state: GlobalStateGuard  # the global state of the compile (grad mode, autocast, ...)

    def matches(self, args: tuple[torch.Tensor, ...]) -> bool:
        """Whether the graph is specialised to ``args`` and the current global state."""
        return self.tensors.check(*args) and self.state.check()


_Captured = list[tuple[tuple[object, ...], list[torch.Tensor], Callable[..., object]]]


class _Capture(threading.local):
    """The graphs the backend compiled during this thread's recording call (per thread)."""

    def __init__(self) -> None:
        self.key: tuple[object, ...] | None = None  # the recording call's signature
        self.graphs: _Captured | None = None  # (its signature, example inputs, graph)


class _CompiledStep:
    """``torch.compile(_fused_step)`` whose compiled graphs are then called without dynamo.

    The first call per signature goes through ``torch.compile`` with a backend that compiles
    the captured FX graph with inductor (``torch._inductor.compile``, C++ wrapper, memory
    planning) and records the compiled callable. The signature is what dynamo guards on
    here: the keyword options' values, the tensor arguments' dtypes, devices, shapes,
    strides, dispatch keys and ``requires_grad`` (dynamo's own ``TensorGuards``) and the
    global state (grad mode, autocast, default dtype, deterministic algorithms, ...: dynamo's
    ``GlobalStateGuard``). Later calls with the same signature call that callable directly
    with the graph's inputs in its order, which skips dynamo's frame evaluation and guard
    checks (the policy's one-environment step, measured in one process at a load average of
    about 6: 260 dispatch floors median against 315 through dynamo). A recording keeps no
    tensor (the layouts only) and is per thread (a concurrent first call cannot record
    another call's graph). These calls go through ``torch.compile`` instead (with dynamo's
    guards): arguments that are the same tensor (dynamo merges them into one graph input),
    an active torch function or dispatch mode, a functorch transform or an enclosing
    compile, and a signature whose first call compiled nothing (dynamo reused a graph) or
    whose graph inputs are not the arguments one to one. Tensors that merely share storage
    (``tri0``, ``tri1``) are distinct graph inputs: the graph only reads them.

    Args:
        compile_graph: Compiles a captured FX graph for its example inputs; inductor
            (``torch._inductor.compile`` with :data:`_STEP_OPTIONS`) if ``None``.
    """

    def __init__(
        self,
        compile_graph: Callable[[torch.fx.GraphModule, list[torch.Tensor]], Callable[..., object]]
        | None = None,
    ) -> None:
        self._compile_graph = compile_graph
        self._capture = _Capture()
        self._lock = threading.Lock()
        self._fn: _StepFn = torch.compile(
            _fused_step, backend=self._backend, fullgraph=True, dynamic=False
        )
        # (options, number of arguments, the states' shape) -> the graphs compiled for them
        self._direct: dict[tuple[object, ...], list[_DirectGraph]] = {}
        self._direct_ok = _HAVE_GUARDS  # dynamo's guard objects are available

    def _backend(
        self, gm: torch.fx.GraphModule, example_inputs: list[torch.Tensor]
    ) -> Callable[..., object]:
        compiled: Callable[..., object]
        if self._compile_graph is None:
            compiled = torch._inductor.compile(gm, list(example_inputs), options=_STEP_OPTIONS)
        else:
            compiled = self._compile_graph(gm, example_inputs)
        capture = self._capture
        if capture.graphs is not None and capture.key is not None:
            capture.graphs.append((capture.key, list(example_inputs), compiled))
        return compiled

    def __call__(self, *args: torch.Tensor, **kwargs: object) -> _StepOut:
        if not self._direct_ok or len({id(a) for a in args}) != len(args) or _bypass_direct():
            return self._fn(*args, **kwargs)
        key = (*((k, type(v), v) for k, v in kwargs.items()), len(args), args[0].shape)
        for graph in self._direct.get(key, ()):
            if graph.matches(args):
                if graph.fn is None:
                    return self._fn(*args, **kwargs)
                out = graph.fn(*[args[i] for i in graph.order])
                assert isinstance(out, (tuple, list))
                return tuple(out)
        return self._record(key, args, kwargs)

    def _record(
        self, key: tuple[object, ...], args: tuple[torch.Tensor, ...], kwargs: dict[str, object]
    ) -> _StepOut:
        """Calls through ``torch.compile`` and records the graph compiled for ``args``."""
        # static sizes and strides per argument (the stub's element type is wrong)
        sizes: list[Any] = [list(a.shape) for a in args]
        strides: list[Any] = [list(a.stride()) for a in args]
        try:
            state = GlobalStateGuard()
            tensors = TensorGuards(*args, dynamic_dims_sizes=sizes, dynamic_dims_strides=strides)
        except (TypeError, RuntimeError):  # pragma: no cover - another torch's signatures
            self._direct_ok = False  # every call goes through dynamo from now on
            return self._fn(*args, **kwargs)
        capture = self._capture
        captured: _Captured = []
        capture.key, capture.graphs = key, captured
        try:
            result = self._fn(*args, **kwargs)
        finally:
            capture.key, capture.graphs = None, None
        fn: Callable[..., object] | None = None
        order: tuple[int, ...] = ()
        if len(captured) == 1 and captured[0][0] == key:  # the graph compiled for this call
            inputs, compiled = captured[0][1], captured[0][2]
            found = tuple(next((i for i, a in enumerate(args) if a is t), -1) for t in inputs)
            if sorted(found) == list(range(len(args))):  # each argument its own graph input
                fn, order = compiled, found
        captured.clear()  # no reference to the arguments is kept
        with self._lock:
            self._direct.setdefault(key, []).append(_DirectGraph(fn, order, tensors, state))
        return result


_COMPILED_STEP: list[_StepFn] = []  # the compiled _fused_step, built on first use
_COMPILE_FAILED: list[bool] = []  # set once compiling failed: the fused step runs eagerly


def _compiled_step() -> _StepFn:
    """The compiled :func:`_fused_step` (:class:`_CompiledStep`), built once per process.

    Inductor's memory planning (one pool for the graph's buffers instead of an allocation
    each) takes about a tenth off a one-state step.
    """
    if not _COMPILED_STEP:
        _COMPILED_STEP.append(_CompiledStep())
    return _COMPILED_STEP[0]


# ---------------------------------------------------------------------- the public object
class MixtureSolver:
    """One-step mixture problems of eq. (6) / eq. (3) for a cost and passive dynamics.

    See the module docstring for the objective, the iteration, the fast path and the
    gradients. The solver holds references to ``cost`` and ``dynamics`` (it is not an
    ``nn.Module`` and registers nothing) and compiles their parameter-only quadratics lazily;
    the compiled data are re-built when a parameter or buffer they read changes (checked by
    storage and version counter on every call) and, under autograd, the differentiable
    quadratics are built for the call.

    Args:
        cost: A :class:`~torch_eioc.ensemble.CostToGoEnsemble` or
            :class:`~torch_eioc.cost.QuadraticCostToGo` over ``D`` dimensions with ``S`` modes.
        dynamics: Passive dynamics over the same ``D`` (control dimension ``Du``).
        decision: ``"control"`` (eq. 6, ``v = u``, ``P = R``) or ``"next_state"`` (eq. 3,
            ``v = x' - f(x)``, ``P = W``).
        covariance: For ``"next_state"``: ``W⁻¹`` ``(D, D)`` (symmetric positive definite);
            ``dynamics.noise_cov`` if ``None``. Not allowed for ``"control"``.
        expanded: Use the expanded quadratics where accurate (the fast path); ``False`` always
            uses the exact per-component terms.
        validate_args: Check that the states are finite and the results too (a ``ValueError``
            naming ``x``); ``False`` skips these checks, for a caller that makes them itself
            (as :class:`~torch_eioc.policy.EIOCPolicy`).

    Raises:
        TypeError: If ``cost``, ``dynamics`` or ``covariance`` has the wrong type, or the
            dynamics' dtype is not the cost's.
        ValueError: If the dimensions disagree, ``decision`` is unknown, ``covariance`` is
            given for ``"control"``, has the wrong shape or is not positive definite.
    """

    def __init__(
        self,
        cost: CostToGoEnsemble | QuadraticCostToGo,
        dynamics: PassiveDynamics,
        *,
        decision: str = "control",
        covariance: torch.Tensor | None = None,
        expanded: bool = True,
        validate_args: bool = True,
    ) -> None:
        comps = cost_components(cost)
        dynamics = check_dynamics(comps, dynamics, "ensemble")
        check_choice("decision", decision, DECISIONS)
        check_bool("expanded", expanded)
        check_bool("validate_args", validate_args)
        if covariance is not None:
            if decision != "next_state":
                raise ValueError("covariance is only used with decision='next_state'")
            covariance = float_data("covariance", covariance, comps.mean.dtype, finite=False)[0]
            dim = comps.dim
            if covariance.shape != (dim, dim):
                raise ValueError(
                    f"covariance must have shape (D, D) = {(dim, dim)}, "
                    f"got {tuple(covariance.shape)}"
                )
            check_finite("covariance", covariance)
            if int(torch.linalg.cholesky_ex(_sym(covariance.detach())).info) > 0:
                raise ValueError("covariance must be symmetric positive definite")
        self.components = comps
        self.dynamics = dynamics
        self.decision = decision
        self.covariance = covariance
        self.expanded = bool(expanded)
        self.validate_args = bool(validate_args)
        self._compiled: _Compiled | None = None

    # ------------------------------------------------------------------ structure
    @property
    def n_modes(self) -> int:
        """Number of modes ``S``."""
        return self.components.n_modes

    @property
    def dim(self) -> int:
        """State dimension ``D``."""
        return self.components.dim

    @property
    def decision_dim(self) -> int:
        """Dimension ``n`` of the decision variable (``Du`` or ``D``)."""
        return self.dynamics.control_dim if self.decision == "control" else self.dim

    # ------------------------------------------------------------------ compilation
    def _tensors(self) -> list[torch.Tensor]:
        comps, dyn = self.components, self.dynamics
        out = [comps.mean, comps.raw_scale_tril, comps.weight_logits, comps.mode_index]
        out += [comps.tril_mask, dyn.B, dyn.R]
        if isinstance(dyn, LinearDynamics):  # the fast step reuses J_k(x) when f(x) = x
            out += [dyn.A, dyn.c]
        if self.decision == "next_state":
            out.append(dyn.noise_cov if self.covariance is None else self.covariance)
        return out

    def _params(self) -> _Params:
        """The parameter-only quantities, differentiable under autograd."""
        comps, dyn = self.components, self.dynamics
        chol = comps.scale_tril()  # (K, D, D)
        dim = comps.dim
        eye = torch.eye(dim, dtype=chol.dtype, device=chol.device)
        chol = torch.cat([chol, eye.unsqueeze(0)])  # the padding component: identity
        mean = F.pad(comps.mean, (0, 0, 0, 1))
        precision = _sym(torch.cholesky_inverse(chol))
        log_norm = chol.diagonal(dim1=-2, dim2=-1).log().sum(-1) + 0.5 * dim * LOG_2PI
        log_w = comps.log_weights()
        mode_index = comps.mode_index
        mode_norm = segment_logsumexp(log_w, mode_index, comps.n_modes)  # (S,)
        log_w_mode = log_w - mode_norm[mode_index]
        B, R = dyn.B, dyn.R
        if self.decision == "control":
            E, P = B, _sym(R)
            gain = torch.eye(B.shape[1], dtype=B.dtype, device=B.device)
        else:
            sigma = dyn.noise_cov if self.covariance is None else _sym(self.covariance)
            E = torch.eye(dim, dtype=B.dtype, device=B.device)
            P = _sym(torch.cholesky_inverse(torch.linalg.cholesky(sigma)))
            gain = least_squares_gain(B, R)
        M = _sym(E.T @ precision @ E)  # (K+1, n, n)
        E_T = E.T.contiguous()
        return _Params(mean, chol, precision, log_norm, log_w, log_w_mode, E, E_T, P, M, gain)

    def _compile(self) -> _Compiled:
        """The detached compiled data, re-built when a parameter changed."""
        tensors = self._tensors()
        key = (
            self.components.scale_floor,
            *((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors),
        )
        c = self._compiled
        if c is not None and c.key == key:
            return c
        with torch.no_grad():
            params = self._params()
            mode_index = self.components.mode_index
            slots = _padded_slots(mode_index, self.n_modes)
            members = tuple((mode_index == s).nonzero().squeeze(-1) for s in range(self.n_modes))
            dyn = self.dynamics
            identity = False
            if isinstance(dyn, LinearDynamics):
                eye = torch.eye(self.dim, dtype=dyn.A.dtype, device=dyn.A.device)
                identity = bool(torch.equal(dyn.A, eye)) and not bool(dyn.c.any())
        c = _Compiled(
            key, [t.detach() for t in tensors], params, slots, members, {}, {}, {}, identity
        )
        self._compiled = c
        return c

    def _layout(self, c: _Compiled, layout: tuple[str, int]) -> tuple[torch.Tensor, int]:
        """Component list ``(G Kp,)`` and number of groups of a layout."""
        kind, s = layout
        if kind == "mode":
            return c.members[s], 1
        if kind == "all":
            return torch.arange(self.components.n_components, device=c.slots.device), 1
        return c.slots.reshape(-1), self.n_modes

    def _group(self, p: _Params, idx: torch.Tensor, n_groups: int, kind: str) -> _Group:
        """Iteration data of the components ``idx`` (differentiable if ``p`` is)."""
        base = p.log_w if kind == "all" else p.log_w_mode
        lw = torch.cat([base, base.new_full((1,), float("-inf"))])[idx]  # (G Kp,)
        n = p.P.shape[0]
        mp = p.M[idx] + p.P  # (G Kp, n, n)
        kk = idx.shape[0]
        rows, cols = torch.triu_indices(n, n, device=idx.device)
        m_sym = mp[:, rows, cols] * torch.where(rows == cols, 1.0, 2.0).to(mp)  # (G Kp, T)
        return _Group(
            n_groups,
            idx,
            lw,
            mp.permute(2, 1, 0).reshape(n, n * kk),
            mp.reshape(kk, n * n),
            m_sym.T.contiguous(),
            _spd_inverse(mp),
            mp.permute(1, 0, 2).reshape(n * kk, n),
            (rows, cols),
            None,
            None,
            None,
        )

    def _cached_group(
        self, c: _Compiled, layout: tuple[str, int], dtype: torch.dtype, fast: bool
    ) -> _Group:
        """:meth:`_group` of the detached parameters in ``dtype`` (with expanded weights)."""
        gkey = (*layout, dtype, fast)
        g = c.groups.get(gkey)
        if g is not None:
            return g
        idx, n_groups = self._layout(c, layout)
        dev = c.params.mean.device
        work = dtype if (dev.type == "mps" or dtype == torch.float64) else torch.float64
        p = _Params(*(t.to(work) for t in c.params))
        g = self._group(p, idx, n_groups, layout[0])
        w_f = bias_f = w_av = None
        if fast:
            w_f, bias_f, w_av = self._expanded_weights(p, g)
        g = _Group(
            g.n_groups,
            g.idx,
            g.lw.to(dtype),
            g.mp_t.to(dtype).contiguous(),
            g.mp_flat.to(dtype).contiguous(),
            g.m_sym.to(dtype).contiguous(),
            g.h_inv.to(dtype).contiguous(),
            g.mp_stack.to(dtype).contiguous(),
            g.tri,
            None if w_f is None else w_f.to(dtype).contiguous(),
            None if bias_f is None else bias_f.to(dtype).contiguous(),
            None if w_av is None else w_av.to(dtype).contiguous(),
        )
        c.groups[gkey] = g
        return g

    def _expanded_weights(
        self, p: _Params, g: _Group
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``w_f``, ``bias_f`` and ``w_av`` of a layout (see :class:`_Group`), in ``p``'s dtype."""
        idx = g.idx
        k_real = p.log_w.shape[0]
        center = p.mean[:k_real].mean(0)
        dim = center.shape[0]
        lam = p.precision[idx]  # (G Kp, D, D)
        m = p.mean[idx] - center
        real = (idx < k_real).to(lam.dtype)  # padding components get zero weights
        lm = (lam @ m.unsqueeze(-1)).squeeze(-1)  # Λ_k m_k
        kk = idx.shape[0]
        q1 = lam.new_zeros(kk, dim + 1, dim + 1)  # J_k = ½ x1ᵀ Q1_k x1
        q1[:, :dim, :dim] = lam
        q1[:, :dim, dim] = -lm
        q1[:, dim, :dim] = -lm
        q1[:, dim, dim] = (m * lm).sum(-1) + 2.0 * p.log_norm[idx]
        g1 = p.E.T @ lam  # (G Kp, n, D)
        g1 = torch.cat([g1, -(g1 @ m.unsqueeze(-1))], dim=-1)  # (G Kp, n, D+1): a_k = g1_k x1
        hg = g.h_inv @ g1  # (G Kp, n, D+1)
        qs1 = q1 - g1.mT @ hg  # the bound q + ½ aᵀ v_k = ½ x1ᵀ Qs1_k x1
        rows, cols = torch.triu_indices(dim + 1, dim + 1, device=idx.device)
        half = torch.where(rows == cols, 0.5, 1.0).to(lam)
        wq = q1[:, rows, cols] * half * real.unsqueeze(-1)  # (G Kp, F)
        ws = qs1[:, rows, cols] * half * real.unsqueeze(-1)
        w_f = torch.cat([-wq.T, -ws.T, wq.new_zeros(wq.shape[1], 1)], dim=-1)  # (F, 2 G Kp + 1)
        bias_f = torch.cat([g.lw, g.lw, g.lw.new_full((1,), float("inf"))])
        n = p.P.shape[0]
        w_a = (g1 * real[:, None, None]).permute(2, 1, 0).reshape(dim + 1, n * kk)
        w_v = (-hg * real[:, None, None]).permute(2, 0, 1).reshape(dim + 1, kk * n)
        return w_f, bias_f, torch.cat([w_a, w_v, w_v.new_zeros(dim + 1, n)], dim=-1)

    def _expansion(self, c: _Compiled, dtype: torch.dtype) -> _Expansion:
        """Expanded mode-cost weights in ``dtype`` (built in float64 off MPS)."""
        e = c.expansions.get(dtype)
        if e is not None:
            return e
        dev = c.params.mean.device
        work = dtype if dev.type == "mps" else torch.float64
        k_real = c.params.log_w.shape[0]
        mean = c.params.mean.to(work)
        lam = c.params.precision.to(work)
        log_norm = c.params.log_norm.to(work)
        center = mean[:k_real].mean(0)
        dim = center.shape[0]
        m = mean - center
        lm = (lam @ m.unsqueeze(-1)).squeeze(-1)
        mlm = (m * lm).sum(-1)
        kk = m.shape[0]
        q1 = lam.new_zeros(kk, dim + 1, dim + 1)
        q1[:, :dim, :dim] = lam
        q1[:, :dim, dim] = -lm
        q1[:, dim, :dim] = -lm
        q1[:, dim, dim] = mlm + 2.0 * log_norm
        rows, cols = torch.triu_indices(dim + 1, dim + 1, device=dev)
        half = torch.where(rows == cols, 0.5, 1.0).to(work)
        wq = q1[:, rows, cols] * half  # (K+1, F)
        slots = c.slots.reshape(-1)
        real = slots < k_real
        lw = torch.cat([c.params.log_w_mode.to(work), lam.new_full((1,), float("-inf"))])
        w_ev = torch.where(real.unsqueeze(-1), -wq[slots], 0.0)  # (S Kp, F)
        bias = torch.where(real, lw[slots], float("-inf"))
        w_ev = w_ev.T  # (F, S Kp)
        eps = torch.finfo(dtype).eps
        real_lam = lam[:k_real]
        scale = float(torch.linalg.eigvalsh(real_lam)[:, -1].amax().clamp_min(0.0)) ** 0.5
        offset = float(mlm[:k_real].clamp_min(0.0).amax()) ** 0.5
        limit = (_FAST_ERROR / eps) ** 0.5 - offset
        radius2 = (limit / scale) ** 2 if limit > 0 and scale > 0 else -1.0
        if scale == 0 and limit > 0:
            radius2 = float("inf")
        e = _Expansion(
            center.to(dtype),
            (rows, cols),
            w_ev.to(dtype).contiguous(),
            bias.to(dtype),
            self.n_modes,
            radius2,
            torch.tensor(radius2, dtype=dtype, device=dev),
        )
        c.expansions[dtype] = e
        return e

    def _features(
        self, c: _Compiled, points: torch.Tensor
    ) -> tuple[_Expansion, torch.Tensor, torch.Tensor] | None:
        """``x1 = [x - c, 1]`` ``(N, D+1)`` and pairs ``(N, F)`` in the first accurate dtype."""
        if not self.expanded or points.shape[0] == 0:
            return None
        dtypes = [points.dtype]
        if points.dtype != torch.float64 and points.device.type != "mps":
            dtypes.append(torch.float64)
        for dtype in dtypes:
            e = self._expansion(c, dtype)
            if e.radius2 < 0:
                continue
            pts = points if points.dtype == dtype else points.to(dtype)
            x1 = torch.constant_pad_nd(pts - e.center, (0, 1), 1.0)
            if e.radius2 != float("inf"):
                norm = torch.linalg.vector_norm(x1, dim=-1)
                if float(norm if norm.shape[0] == 1 else norm.amax()) ** 2 > e.radius2:
                    continue
            return e, x1, _pairs(x1, e.tri)
        return None

    # ------------------------------------------------------------------ per-state terms
    def _exact_terms(
        self, p: _Params, g: _Group, f: torch.Tensor, beta: torch.Tensor | None
    ) -> _Terms:
        """:class:`_Terms` from the per-component quadratics at ``f`` ``(N, D)``."""
        idx = g.idx
        n_batch = f.shape[0]
        n = p.P.shape[0]
        chol, mean = p.chol[idx], p.mean[idx]  # (K', D, D), (K', D)
        e = f.T.unsqueeze(0) - mean.unsqueeze(-1)  # (K', D, N)
        white: torch.Tensor = torch.linalg.solve_triangular(chol, e, upper=False)
        q = 0.5 * white.square().sum(-2) + p.log_norm[idx].unsqueeze(-1)  # (K', N)
        lam_e = torch.cholesky_solve(e, chol)  # (K', D, N)
        a = (p.E.T @ lam_e).permute(2, 0, 1)  # (N, K', n)
        z0 = g.lw - q.T  # (N, K')
        optima = -(g.h_inv @ a.unsqueeze(-1)).squeeze(-1)  # (N, K', n)
        neg_score = z0 - 0.5 * (a * optima).sum(-1)
        if beta is not None:
            neg_score = neg_score + beta.log().repeat_interleave(idx.shape[0] // beta.shape[1], 1)
        kk = idx.shape[0]
        neg_score = F.pad(neg_score, (0, 1), value=float("inf"))  # v = 0 is always tried
        optima = F.pad(optima.reshape(n_batch, -1), (0, n))
        return _Terms(z0, a.transpose(1, 2).reshape(n_batch, n * kk), beta, neg_score, optima)

    def _fast_terms(
        self, g: _Group, x1: torch.Tensor, phi: torch.Tensor, beta: torch.Tensor | None
    ) -> _Terms:
        """:class:`_Terms` from the expanded weights (two matrix products)."""
        assert g.w_f is not None and g.bias_f is not None and g.w_av is not None
        kk = g.idx.shape[0]
        qs = torch.addmm(g.bias_f, phi, g.w_f)  # (N, 2 K')
        av = x1 @ g.w_av  # (N, 2 K' n)
        n = g.mp_t.shape[0]
        neg_score = qs[:, kk:]
        if beta is not None:
            log_beta = beta.log().repeat_interleave(kk // beta.shape[1], 1)
            neg_score = neg_score + F.pad(log_beta, (0, 1))
        return _Terms(qs[:, :kk], av[:, : kk * n], beta, neg_score, av[:, kk * n :])

    # ------------------------------------------------------------------ public API
    def mode_costs(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mode costs ``J_s(x)`` (the belief filter's evidence, eq. 13).

        Equal to ``ensemble.mode_costs(x)``; without autograd from the expanded quadratics
        (one matrix product) where they are accurate.

        Args:
            x: States ``(..., D)``.

        Returns:
            Costs ``(..., S)``, differentiable under autograd.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` does not have shape ``(..., D)``, is not finite or not on the
                cost's device.
        """
        return self._evidence(x, _clamped_neg_lse).costs

    def evidence(self, x: torch.Tensor) -> ModeEvidence:
        """The mode costs ``J_s(x)`` with the component costs a following solve reuses.

        :meth:`mode_costs` plus, without autograd, the expanded per-component logits
        ``log w_k - J_k(x)`` that :meth:`solve_modes` takes as its ``J_k(f(x))`` when the
        passive map is the identity (the fused belief-and-control step of the policy).

        Args:
            x: States ``(..., D)``.

        Returns:
            A :class:`ModeEvidence` with ``costs (..., S)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` does not have shape ``(..., D)``, is not finite or not on the
                cost's device.
        """
        return self._evidence(x, _neg_lse)

    def _evidence(
        self, x: torch.Tensor, neg_lse: Callable[[torch.Tensor], torch.Tensor]
    ) -> ModeEvidence:
        """:meth:`evidence`, the expanded logits ``(N, S, Kp)`` reduced by ``neg_lse``."""
        x, out_dtype = self.check_state(x)
        batch = tuple(x.shape[:-1])
        flat = x if x.dim() == 2 else x.reshape(-1, self.dim)
        feats = None
        if self.expanded and not (torch.is_grad_enabled() and self._needs_grad(flat)):
            feats = self._features(self._compile(), flat)
        if feats is None:  # the exact, differentiable mode costs
            comps = self.components
            log_w, mode_index, n_modes = comps.log_weights(), comps.mode_index, comps.n_modes
            log_w_mode = log_w - segment_logsumexp(log_w, mode_index, n_modes)[mode_index]
            out = -segment_logsumexp(log_w_mode - comps(flat), mode_index, n_modes)
            costs = out.reshape(*batch, n_modes).to(out_dtype)
            return ModeEvidence(costs, flat, batch, out_dtype, None, None, None)
        e, x1, phi = feats
        logits = torch.addmm(e.bias_ev, phi, e.w_ev)  # (N, S Kp): lw_k - J_k
        out = neg_lse(logits.view(flat.shape[0], self.n_modes, -1))  # (N, S)
        if out.dtype != out_dtype:
            out = out.to(out_dtype)
        costs = out if len(batch) == 1 else out.reshape(*batch, self.n_modes)
        return ModeEvidence(costs, flat, batch, out_dtype, logits, x1, phi)

    def solve_modes(
        self,
        evidence: ModeEvidence,
        mode: torch.Tensor,
        *,
        max_iter: int = 20,
        tol: float | None = None,
        n_starts: int = 4,
    ) -> torch.Tensor:
        """Eq. (6) for one mode per state: the controls of :meth:`solve` with ``mode``.

        The step of a control loop after :meth:`evidence`: without autograd, when the passive
        map is the identity (a :class:`~torch_eioc.dynamics.LinearDynamics` with ``A = I``,
        ``c = 0``), the expanded features of the evidence are reused, so the states are
        expanded once for the belief filter and the control. Otherwise :meth:`solve`.

        Args:
            evidence: :meth:`evidence` of the states ``x``.
            mode: Integer modes ``(...)`` in ``[0, S)`` with the batch shape of ``x`` (its
                shape is checked, not its values: the caller's, e.g. the belief's argmax).
            max_iter: See :meth:`solve`.
            tol: See :meth:`solve`.
            n_starts: See :meth:`solve`.

        Returns:
            Controls ``u`` ``(..., Du)`` in the dtype of the results.

        Raises:
            ValueError: See :meth:`solve`; also if ``mode`` does not have the batch shape.
        """
        max_iter, tol_, n_starts = check_solver_options(max_iter, tol, n_starts, evidence.x.dtype)
        x, batch = evidence.x, evidence.batch
        if tuple(mode.shape) != tuple(batch):
            raise ValueError(
                f"mode must have the states' batch shape {tuple(batch)}, got {tuple(mode.shape)}"
            )
        v: torch.Tensor | None = None
        if (
            self.decision == "control"
            and evidence.x1 is not None
            and evidence.phi is not None
            and not (torch.is_grad_enabled() and self._needs_grad(x))
        ):
            c = self._compile()
            if c.identity:
                feats = (self._expansion(c, evidence.x1.dtype), evidence.x1, evidence.phi)
                choice = self._mode_tensor(mode.reshape(-1), x)
                v = self._iterate(
                    c, x, choice, None, "newton", max_iter, tol_, n_starts, None, feats
                )[0]
        if v is None:
            xb = x.reshape(*batch, self.dim)
            v = self.solve(
                xb, mode=mode.reshape(batch), max_iter=max_iter, tol=tol_, n_starts=n_starts
            ).u
            return v.to(evidence.out_dtype)
        u = self.check_result(v, x)
        if u.dtype != evidence.out_dtype:
            u = u.to(evidence.out_dtype)
        return u if len(batch) == 1 else u.reshape(*batch, -1)

    def belief_step(
        self,
        x: torch.Tensor,
        log_belief: torch.Tensor,
        log_transition: torch.Tensor,
        *,
        tempering: float | None = None,
        max_iter: int = 20,
        tol: float | None = None,
        n_starts: int = 4,
        compile: bool = False,
    ) -> BeliefStep | None:
        """One fused control-loop step: evidence, belief update, eq. (6) for the believed mode.

        For states ``x`` (``N`` of them): the mode costs ``J_s(x)``, the new log-belief of
        the (tempered) filter update of eq. (13), :func:`~torch_eioc.belief.filter_update`,
        and the controls of :meth:`solve` with ``mode`` its argmax, as one fixed graph on the
        expanded quadratics: the component costs ``J_k(x)`` are computed once for both (the
        passive map must be the identity), every state's mode block is gathered (no loop over
        the modes), and from :meth:`solve`'s start (the lowest ``F`` of ``v = 0`` and the
        optima of the ``n_starts`` best-bounded components; for ``n_starts = 1`` the
        best-bounded optimum alone) exactly ``min(max_iter, 3)`` Newton steps of
        :meth:`solve`'s iteration run, with no data-dependent branch and no synchronisation.
        Then, eagerly, the states where :meth:`solve` would branch (an indefinite Hessian, a
        failed Armijo test) or that have not converged are re-solved by :meth:`solve`, so the
        controls are :meth:`solve`'s up to rounding.

        ``compile=True`` runs the graph through ``torch.compile`` (inductor with its C++
        wrapper, static shapes): the first call per signature compiles (tens of seconds),
        later calls with it run the compiled kernels, called directly (without dynamo's
        frame evaluation and guards, ``_CompiledStep``). A new compile is started by a new
        batch size ``N``, dtype or device, new strides of ``x``, ``log_belief`` or
        ``log_transition`` (a non-contiguous state), a new value of ``tempering``, ``tol``,
        ``n_starts`` or ``min(max_iter, 3)``, new solver parameters of another shape (the
        number of components per mode), a new global state (autocast, grad mode, default
        dtype, ...) and ``log_belief`` and ``log_transition`` given as the same tensor; a
        tempering schedule compiles once per value. After dynamo's recompile limit
        (``torch._dynamo.config.recompile_limit`` graphs of the step, 8 by default) the next
        new signature fails to compile and compiling is disabled for the process: that step
        and all later ones run eagerly (with one warning). If compiling fails otherwise the
        same holds (an error the eager graph raises too is the inputs': it propagates, and
        compiling stays enabled).

        Args:
            x: States ``(N, D)`` in the cost's dtype (a non-finite state gives ``None``).
            log_belief: The current normalised log-belief ``(N, S)``.
            log_transition: The filter's ``log T`` ``(S, S)``, or its transition logits (the
                rows are normalised by ``log_softmax`` in the graph, which leaves ``log T``
                as it is).
            tempering: The filter's ``τ`` (``None``: the plain update).
            max_iter: See :meth:`solve`.
            tol: See :meth:`solve`.
            n_starts: See :meth:`solve` (``>= 1`` here).
            compile: Compile the graph with ``torch.compile``.

        Returns:
            A :class:`BeliefStep` (``costs``, ``log_belief``, ``u``), or ``None`` where the
            fused step does not apply: under autograd, for ``decision="next_state"``, a
            non-identity passive map, ``n_starts = 0``, states where the expanded
            quadratics are not accurate in ``x``'s dtype, non-finite states, mode costs or
            controls (the caller then takes the general path, with its checks:
            :meth:`evidence`, its update, :meth:`solve_modes`). ``costs`` and ``u`` are
            finite; ``log_belief`` may hold ``-inf`` (a mode the filter rules out).

        Raises:
            ValueError: If an option is out of range, ``x`` is not ``(N, D)``, ``log_belief`` not
                ``(N, S)`` or ``log_transition`` not ``(S, S)``; with ``validate_args=True``,
                if a re-solved state's control is not finite (:meth:`solve`'s check, as the
                general path would raise; without validation ``None`` is returned).
        """
        max_iter, tol_, n_starts = check_solver_options(max_iter, tol, n_starts, x.dtype)
        check_bool("compile", compile)
        if x.dim() != 2 or x.shape[-1] != self.dim:
            raise ValueError(f"x must have shape (N, {self.dim}), got {tuple(x.shape)}")
        s = self.n_modes
        if tuple(log_belief.shape) != (x.shape[0], s):
            raise ValueError(
                f"log_belief must have shape (N, S) = {(x.shape[0], s)}, "
                f"got {tuple(log_belief.shape)}"
            )
        if tuple(log_transition.shape) != (s, s):
            raise ValueError(
                f"log_transition must have shape (S, S) = {(s, s)}, "
                f"got {tuple(log_transition.shape)}"
            )
        if (
            self.decision != "control"
            or not self.expanded
            or n_starts < 1
            or (torch.is_grad_enabled() and self._needs_grad(x))
        ):
            return None
        c = self._compile()
        if not c.identity:
            return None
        e = self._expansion(c, x.dtype)
        if e.radius2 < 0:
            return None
        sd = self._step_data(c, x.dtype)
        args: tuple[torch.Tensor, ...] = (x, e.center, *e.tri, e.w_ev, e.bias_ev, sd.ga)
        args += (sd.mp, sd.h_inv, log_belief, log_transition, e.radius2_t)
        iters = min(max_iter, _FUSED_ITERS)
        out = None
        failed: Exception | None = None
        with torch.no_grad() if torch.is_grad_enabled() else contextlib.nullcontext():
            if compile and not _COMPILE_FAILED:
                try:
                    fn = _compiled_step()
                    out = fn(
                        *args, tempering=tempering, n_modes=self.n_modes, width=sd.width,
                        n_starts=n_starts, tol=tol_, iters=iters,
                    )  # fmt: skip
                except Exception as err:  # the compiler's failure or the inputs' (see below)
                    failed = err
            if out is None:  # an error here is the inputs' (compiling stays enabled)
                out = _fused_step(
                    *args,
                    tempering=tempering, n_modes=self.n_modes, width=sd.width,
                    n_starts=n_starts, tol=tol_, iters=iters,
                )  # fmt: skip
            if failed is not None:  # the graph runs eagerly: the compiler failed
                _COMPILE_FAILED.append(True)
                warnings.warn(
                    f"torch.compile of the fused step failed ({type(failed).__name__}: "
                    f"{failed}); running it eagerly",
                    RuntimeWarning,
                    stacklevel=2,
                )
            costs, new_belief, v, redo, status = out
            code = int(status)  # the one synchronisation of the step
            if code == 1:  # non-finite or far states: the general path (its checks)
                return None
            if code == 2:  # the states where solve() branches or needs more steps
                rows = redo.nonzero().squeeze(-1)
                sub = self.solve(
                    x[rows], mode=new_belief[rows].argmax(-1), max_iter=max_iter, tol=tol_,
                    n_starts=n_starts,
                )  # fmt: skip
                if not all_finite(sub.v):
                    return None
                v = v.index_put((rows,), sub.v.to(v.dtype))
        return BeliefStep(costs, new_belief, v)  # finite: checked in the graph

    def _step_data(self, c: _Compiled, dtype: torch.dtype) -> _StepData:
        """The cached :class:`_StepData` in ``dtype`` (built in float64 off MPS)."""
        sd = c.steps.get(dtype)
        if sd is not None:
            return sd
        dev = c.params.mean.device
        work = dtype if (dev.type == "mps" or dtype == torch.float64) else torch.float64
        p = _Params(*(t.to(work) for t in c.params))
        g = self._group(p, c.slots.reshape(-1), self.n_modes, "belief")
        w_av = self._expanded_weights(p, g)[2]
        kk, n = g.idx.shape[0], p.P.shape[0]
        dim1 = w_av.shape[0]
        s, width = self.n_modes, c.slots.shape[1]
        ga = w_av[:, : n * kk].reshape(dim1, n, s, width).permute(2, 0, 1, 3)  # (S, D+1, n, Kp)
        mp = g.mp_flat.reshape(s, width, n, n).permute(0, 2, 3, 1)  # (S, n, n, Kp)
        h_inv = g.h_inv.reshape(s, width, n, n).permute(0, 2, 3, 1)
        sd = _StepData(
            ga.to(dtype).contiguous(),
            mp.to(dtype).contiguous(),
            h_inv.to(dtype).contiguous(),
            width,
        )
        c.steps[dtype] = sd
        return sd

    def solve(
        self,
        x: torch.Tensor,
        *,
        mode: int | torch.Tensor | None = None,
        belief: torch.Tensor | None = None,
        belief_weighted: bool = False,
        max_iter: int = 20,
        tol: float | None = None,
        n_starts: int = 4,
        method: str = "newton",
        grad_norm: bool = False,
        v0: torch.Tensor | None = None,
    ) -> OneStepSolution:
        """Minimise ``F`` for every state: eq. (6) or the MAP next state of eq. (3).

        Which cost ``J`` enters ``F``:

        * ``mode`` an ``int``: that mode's cost ``J_s`` for every state;
        * ``mode`` an integer tensor ``(...)``: one mode per state;
        * ``belief`` ``(..., S)``: the most probable mode, or with ``belief_weighted=True``
          ``Σ_s b_s J_s`` (``b`` renormalised; differentiable in ``b``);
        * neither: the whole ensemble ``J*`` of eq. (10) (global weights).

        Args:
            x: Current states ``(..., D)``.
            mode: A mode in ``[0, S)`` or an integer tensor of modes with ``x``'s batch shape.
            belief: Mode probabilities ``(..., S)``; exclusive with ``mode``.
            belief_weighted: Minimise the belief-weighted objective (needs ``belief``).
            max_iter: Maximum number of iterations (``>= 1``).
            tol: Relative step tolerance (``> 0``); ``sqrt(eps)`` of the dtype if ``None``.
            n_starts: Single-component optima tried as starting points (``>= 0``).
            method: ``"newton"`` or ``"mean_shift"``.
            grad_norm: Also return ``‖∇F‖`` at the solution.
            v0: A warm start ``(..., n)`` (e.g. the previous solution of a control loop), tried
                as one more starting candidate: the iteration starts from the lowest ``F`` among
                the candidates, so a good warm start saves iterations and a bad one is ignored.

        Returns:
            A :class:`OneStepSolution` with ``u (..., Du)``, ``x_next (..., D)``,
            ``v (..., n)``, ``converged (...)``, ``iterations``, ``grad_norm`` and the
            ``expansion`` dtype used.

        Raises:
            TypeError: If ``x`` is not a real tensor or an argument has the wrong type.
            ValueError: On a wrong shape, a mode outside ``[0, S)``, both ``mode`` and
                ``belief``, ``belief_weighted`` without ``belief``, a belief with negative or
                non-finite entries, an unknown method, or ``max_iter < 1``, ``tol <= 0`` or
                ``n_starts < 0``.
        """
        x, out_dtype = self.check_state(x)
        check_choice("method", method, METHODS)
        check_bool("grad_norm", grad_norm)
        max_iter, tol_, n_starts = check_solver_options(max_iter, tol, n_starts, x.dtype)
        batch = tuple(x.shape[:-1])
        n_batch = math.prod(batch)
        choice, beta = self._resolve_choice(batch, x, mode, belief, belief_weighted)
        if v0 is not None:
            v0 = float_data("v0", v0, x.dtype)[0]
            if v0.shape != (*batch, self.decision_dim):
                raise ValueError(
                    f"v0 must have shape (..., n) = {(*batch, self.decision_dim)}, "
                    f"got {tuple(v0.shape)}"
                )
            v0 = v0.detach().reshape(n_batch, self.decision_dim)
        f = self.dynamics.passive(x)
        if f.dim() != 2:
            f = f.reshape(n_batch, self.dim)  # (N, D)
        needs = torch.is_grad_enabled() and (
            self._needs_grad(f) or (beta is not None and beta.requires_grad)
        )
        c = self._compile()
        v, converged, iterations, expansion = self._iterate(
            c, f, choice, beta, method, max_iter, tol_, n_starts, v0
        )
        gnorm = None
        p = c.params
        if needs or grad_norm:
            p = self._params() if needs else p
            v, gnorm = self._implicit(p, c, f, v, choice, beta, needs, grad_norm)
        n = self.decision_dim
        if self.decision == "control":
            u = v
            x_next = torch.addmm(f, v, p.E_T)  # f + B u
        else:
            u = v @ p.gain.T  # (N, Du)
            x_next = f + v
        u = self.check_result(u, x)
        if self.decision == "next_state":
            x_next = self.check_result(x_next, x)
        if u.dtype != out_dtype:
            u, x_next, v = u.to(out_dtype), x_next.to(out_dtype), v.to(out_dtype)
            gnorm = None if gnorm is None else gnorm.to(out_dtype)
        if len(batch) != 1:  # (N, ...) is the batch shape already for one batch dimension
            u, x_next = u.reshape(*batch, -1), x_next.reshape(*batch, self.dim)
            v, converged = v.reshape(*batch, n), converged.reshape(batch)
            gnorm = None if gnorm is None else gnorm.reshape(batch)
        return OneStepSolution(u, x_next, v, converged, iterations, gnorm, expansion)

    def objective(
        self,
        x: torch.Tensor,
        v: torch.Tensor,
        *,
        mode: int | torch.Tensor | None = None,
        belief: torch.Tensor | None = None,
        belief_weighted: bool = False,
    ) -> ObjectiveValue:
        """The objective ``F(v)`` with its gradient and Hessian in the decision variable.

        Under autograd (when something requires a gradient) from the exact, differentiable
        quadratics; otherwise from the same quadratics :meth:`solve` iterates on (expanded where
        accurate).

        Args:
            x: Current states ``(..., D)``.
            v: Decision variables ``(..., n)`` with the batch shape of ``x``.
            mode: See :meth:`solve`.
            belief: See :meth:`solve`.
            belief_weighted: See :meth:`solve`.

        Returns:
            An :class:`ObjectiveValue` with ``value (...)``, ``grad (..., n)`` and
            ``hess (..., n, n)``.

        Raises:
            TypeError: If ``x`` or ``v`` is not a real tensor.
            ValueError: On wrong shapes or a bad mode / belief (see :meth:`solve`).
        """
        x, out_dtype = self.check_state(x)
        batch = tuple(x.shape[:-1])
        n = self.decision_dim
        v = float_data("v", v, x.dtype)[0]
        if v.shape != (*batch, n):
            raise ValueError(f"v must have shape (..., n) = {(*batch, n)}, got {tuple(v.shape)}")
        choice, beta = self._resolve_choice(batch, x, mode, belief, belief_weighted)
        n_batch = math.prod(batch)
        f = self.dynamics.passive(x).reshape(n_batch, self.dim)
        vf = v.reshape(n_batch, n)
        c = self._compile()
        exact = torch.is_grad_enabled() and (
            self._needs_grad(f) or vf.requires_grad or (beta is not None and beta.requires_grad)
        )
        p = self._params() if exact else c.params
        feats = None if exact else self._features(c, f)
        wd = f.dtype if feats is None else feats[1].dtype
        values, grads, hessians, all_rows = [], [], [], []
        for rows, layout, b in self._split(c, choice, beta, n_batch, f.device):
            if rows is None:
                rows = torch.arange(n_batch, device=f.device)
            if exact:
                g = self._group(p, *self._layout(c, layout), layout[0])
                t = self._exact_terms(p, g, f[rows], b)
            else:
                g, t = self._problem(c, layout, wd, feats, f, rows, b)
            ev = _evaluate(g, t, vf[rows].to(wd))
            values.append(ev.value.to(out_dtype))
            grads.append(ev.grad.to(out_dtype))
            hessians.append(ev.hess.to(out_dtype))
            all_rows.append(rows)
        order = torch.cat(all_rows).argsort()
        return ObjectiveValue(
            torch.cat(values)[order].reshape(batch),
            torch.cat(grads)[order].reshape(*batch, n),
            torch.cat(hessians)[order].reshape(*batch, n, n),
        )

    def soft_min(self, x: torch.Tensor, *, iterations: int = 0) -> torch.Tensor:
        """Soft-min control of eq. (11) with the whole ensemble: ``u = -R⁻¹ Bᵀ ∇J*(x⁺)``.

        ``x⁺ = f(x)``, refined by ``iterations`` fixed-point steps ``x⁺ ← f(x) + B u(x⁺)``;
        in the decision space of ``"control"`` each step is ``u ← u - R⁻¹ ∇F(u)``.

        Args:
            x: Current states ``(..., D)``.
            iterations: Number of fixed-point refinements (``>= 0``).

        Returns:
            Controls ``(..., Du)``, differentiable in ``x`` and the parameters.

        Raises:
            TypeError: If ``x`` is not a real tensor or an argument has the wrong type.
            ValueError: If ``x`` has the wrong shape, ``iterations`` is negative or the solver's
                decision is not ``"control"``.
        """
        if self.decision != "control":
            raise ValueError("soft_min needs decision='control'")
        x, out_dtype = self.check_state(x)
        check_int("iterations", iterations, 0)
        batch = tuple(x.shape[:-1])
        n_batch = math.prod(batch)
        f = self.dynamics.passive(x).reshape(n_batch, self.dim)
        c = self._compile()
        layout = ("all", 0)
        if torch.is_grad_enabled() and self._needs_grad(f):
            p = self._params()
            g = self._group(p, *self._layout(c, layout), "all")
            terms = self._exact_terms(p, g, f, None)
            weight = p.P
        else:
            feats = self._features(c, f)
            wd = f.dtype if feats is None else feats[1].dtype
            g = self._cached_group(c, layout, wd, feats is not None)
            if feats is None:
                p = _Params(*(t.to(wd) for t in c.params))
                terms = self._exact_terms(p, g, f.to(wd), None)
            else:
                terms = self._fast_terms(g, feats[1], feats[2], None)
            weight = c.params.P.to(wd)
        chol = torch.linalg.cholesky(weight)
        u = terms.a.new_zeros(n_batch, self.decision_dim)
        for _ in range(iterations + 1):
            grad = _gradient(g, terms, u)
            u = u - torch.cholesky_solve(grad.unsqueeze(-1), chol).squeeze(-1)
        return self.check_result(u, x).to(out_dtype).reshape(*batch, self.dynamics.control_dim)

    # ------------------------------------------------------------------ internals
    def check_state(self, x: object) -> tuple[torch.Tensor, torch.dtype]:
        """Validate states for this solver (the package's dtype rule).

        Args:
            x: States ``(..., D)`` on the cost's device: real, finite (when the solver validates
                its arguments), of any floating or integer dtype.

        Returns:
            ``x`` in the cost's dtype and the dtype of the results (``x``'s floating dtype, or
            the cost's for an integer ``x``).

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` does not have shape ``(..., D)``, is not on the cost's device
                or (validating) is not finite.
        """
        ref = self.components.mean
        if isinstance(x, torch.Tensor) and x.device != ref.device:
            raise ValueError(f"x must be on the ensemble's device {ref.device}, got {x.device}")
        value, out = float_data("x", x, ref.dtype, finite=self.validate_args)
        check_last_dim("x", value, self.dim)
        return value, out

    def check_result(self, value: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """A result computed from finite states ``x``: itself if finite (or not validating).

        Args:
            value: Results ``(..., d)``.
            x: The states ``(..., D)`` they were computed from.

        Returns:
            ``value``.

        Raises:
            ValueError: If ``value`` is not finite (``x`` too far from the model for the dtype);
                the message names ``x``.
        """
        if not self.validate_args or all_finite(value):
            return value
        bad = (~torch.isfinite(value)).reshape(-1, value.shape[-1]).any(-1).nonzero()
        first = int(bad[0])
        scale = float(x.reshape(-1, x.shape[-1])[first].abs().max())
        raise ValueError(
            f"x is too far from the model for {x.dtype}: the solver did not reach a finite "
            f"result (first at point {first} of the flattened batch, |x| = {scale:.3g}); pass "
            "x in float64 or rescale the states"
        )

    def _needs_grad(self, f: torch.Tensor) -> bool:
        return f.requires_grad or any(t.requires_grad for t in self._tensors())

    def _resolve_choice(
        self,
        batch: tuple[int, ...],
        ref: torch.Tensor,
        mode: int | torch.Tensor | None,
        belief: torch.Tensor | None,
        belief_weighted: bool,
    ) -> tuple[int | torch.Tensor | None, torch.Tensor | None]:
        """Validate the mode / belief arguments; returns the mode and the weights ``β (N, S)``."""
        n_modes = self.n_modes
        check_bool("belief_weighted", belief_weighted)
        if mode is not None and belief is not None:
            raise ValueError("pass at most one of mode and belief, got both")
        if belief_weighted and belief is None:
            raise ValueError("belief_weighted=True needs belief (..., S), got belief=None")
        n_batch = math.prod(batch)
        if belief is not None:
            belief = float_data("belief", belief, ref.dtype, finite=False)[0]
            if belief.shape != (*batch, n_modes):
                raise ValueError(
                    f"belief must have shape (..., S) = {(*batch, n_modes)}, "
                    f"got {tuple(belief.shape)}"
                )
            check_finite("belief", belief)
            if bool((belief < 0).any()) or not bool((belief.sum(-1) > 0).all()):
                raise ValueError("belief must be non-negative with a positive sum for every state")
            if not belief_weighted:
                return self._mode_tensor(belief.argmax(-1).reshape(n_batch), ref), None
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
            if mode.numel() == 1:
                single = int(mode)
                if not 0 <= single < n_modes:
                    raise ValueError(f"mode entries must lie in [0, {n_modes}), got {[single]}")
                return single, None
            if mode.numel() > 0:
                low, high = (int(t) for t in torch.aminmax(mode))
                if low < 0 or high >= n_modes:
                    raise ValueError(
                        f"mode entries must lie in [0, {n_modes}), got {mode.tolist()}"
                    )
            return self._mode_tensor(mode.reshape(n_batch), ref), None
        if mode is not None:
            if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < n_modes:
                raise ValueError(f"mode must be an integer in [0, {n_modes}), got {mode!r}")
            return mode, None
        return None, None

    @staticmethod
    def _mode_tensor(mode: torch.Tensor, ref: torch.Tensor) -> int | torch.Tensor:
        if mode.numel() == 1:
            return int(mode)
        return mode.to(device=ref.device, dtype=torch.long)

    def _split(
        self,
        c: _Compiled,
        choice: int | torch.Tensor | None,
        beta: torch.Tensor | None,
        n_batch: int,
        device: torch.device,
    ) -> list[tuple[torch.Tensor | None, tuple[str, int], torch.Tensor | None]]:
        """Rows ``(N',)`` (``None``: all), layout and ``β`` rows of every sub-problem."""
        rows = None
        if isinstance(choice, int):
            return [(rows, ("mode", choice), None)]
        if choice is None:
            if beta is None:
                return [(rows, ("all", 0), None)]
            return [(rows, ("belief", 0), beta)]
        out: list[tuple[torch.Tensor | None, tuple[str, int], torch.Tensor | None]] = []
        for s in torch.unique(choice).tolist():  # a loop over the modes present
            sel = (choice == s).nonzero().squeeze(-1)
            for lo in range(0, sel.numel(), _CHUNK):
                out.append((sel[lo : lo + _CHUNK], ("mode", int(s)), None))
        return out

    def _iterate(
        self,
        c: _Compiled,
        f: torch.Tensor,
        choice: int | torch.Tensor | None,
        beta: torch.Tensor | None,
        method: str,
        max_iter: int,
        tol: float,
        n_starts: int,
        v0: torch.Tensor | None,
        feats: tuple[_Expansion, torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, int, torch.dtype | None]:
        """The iteration without autograd: ``v (N, n)``, converged ``(N,)``, iterations.

        ``feats``: the expanded features of ``f`` if already computed (else from ``f``).
        """
        n_batch = f.shape[0]
        n = self.decision_dim
        with torch.no_grad():
            f = f.detach() if f.requires_grad else f
            beta_d = None if beta is None else beta.detach()
            if feats is None:
                feats = self._features(c, f)
            wd = f.dtype if feats is None else feats[1].dtype
            expansion = None if feats is None else wd
            parts = self._split(c, choice, beta_d, n_batch, f.device)
            if len(parts) == 1:
                _, layout, b = parts[0]
                g, t = self._problem(c, layout, wd, feats, f, None, b)
                w0 = None if v0 is None else v0.to(wd)
                v, conv, its = _minimise(
                    g, t, method=method, max_iter=max_iter, tol=tol, n_starts=n_starts, v0=w0
                )
                return (v if v.dtype == f.dtype else v.to(f.dtype)), conv, its, expansion
            v = f.new_zeros(n_batch, n)
            conv = torch.zeros(n_batch, dtype=torch.bool, device=f.device)
            iterations = 0
            for rows, layout, b in parts:
                assert rows is not None
                g, t = self._problem(c, layout, wd, feats, f, rows, b)
                w0 = None if v0 is None else v0[rows].to(wd)
                v_s, c_s, its = _minimise(
                    g, t, method=method, max_iter=max_iter, tol=tol, n_starts=n_starts, v0=w0
                )
                v.index_copy_(0, rows, v_s.to(f.dtype))
                conv.index_copy_(0, rows, c_s)
                iterations = max(iterations, its)
            return v, conv, iterations, expansion

    def _problem(
        self,
        c: _Compiled,
        layout: tuple[str, int],
        wd: torch.dtype,
        feats: tuple[_Expansion, torch.Tensor, torch.Tensor] | None,
        f: torch.Tensor,
        rows: torch.Tensor | None,
        beta: torch.Tensor | None,
    ) -> tuple[_Group, _Terms]:
        """The detached layout and per-state terms of the states ``rows`` in dtype ``wd``."""
        g = self._cached_group(c, layout, wd, feats is not None)
        if beta is not None:
            beta = beta.to(wd)
        if feats is not None:
            x1, phi = feats[1], feats[2]
            if rows is not None:
                x1, phi = x1[rows], phi[rows]
            return g, self._fast_terms(g, x1, phi, beta)
        fr = f if rows is None else f[rows]
        p = _Params(*(t.to(wd) for t in c.params))
        return g, self._exact_terms(p, g, fr.to(wd), beta)

    def _implicit(
        self,
        p: _Params,
        c: _Compiled,
        f: torch.Tensor,
        v: torch.Tensor,
        choice: int | torch.Tensor | None,
        beta: torch.Tensor | None,
        needs: bool,
        want_norm: bool,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One Newton step from the detached solution with the exact (differentiable) terms."""
        n_batch = f.shape[0]
        if isinstance(choice, torch.Tensor):  # one problem: one-hot belief weights
            beta = F.one_hot(choice, self.n_modes).to(f.dtype)
            choice = None
        parts = self._split(c, choice, beta, n_batch, f.device)
        _, layout, b = parts[0]
        g = self._group(p, *self._layout(c, layout), layout[0])
        t = self._exact_terms(p, g, f, b)
        if needs:
            ev = _evaluate(g, t, v.detach())
            step, ok = _solve_spd(ev.hess, ev.grad)
            if not bool(ok.all()):
                step_pd, _ = _solve_spd(ev.hess_pd, ev.grad)
                step = torch.where(ok.unsqueeze(-1), step, step_pd)
            v = v.detach() - step
        if not want_norm:
            return v, None
        with torch.no_grad():
            t_d = _Terms(
                t.z0.detach(),
                t.a.detach(),
                None if t.beta is None else t.beta.detach(),
                t.neg_score,
                t.optima,
            )
            grad = _evaluate(g, t_d, v).grad
        return v, torch.linalg.vector_norm(grad, dim=-1)


def check_solver_options(
    max_iter: int, tol: float | None, n_starts: int, dtype: torch.dtype
) -> tuple[int, float, int]:
    """Validate the iteration options; ``tol=None`` becomes ``sqrt(eps)`` of ``dtype``.

    Args:
        max_iter: Maximum number of iterations (``>= 1``).
        tol: Relative step tolerance (``> 0``) or ``None``.
        n_starts: Number of single-component starting points (``>= 0``).
        dtype: The floating dtype of the problem.

    Returns:
        ``(max_iter, tol, n_starts)``.

    Raises:
        TypeError: If an option has the wrong type.
        ValueError: If an option is out of range.
    """
    check_int("max_iter", max_iter, 1)
    if tol is None:
        tol = torch.finfo(dtype).eps ** 0.5
    tol = check_float("tol", tol, low=0, low_open=True)
    check_int("n_starts", n_starts, 0)
    return max_iter, float(tol), n_starts
