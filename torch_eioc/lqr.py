"""Finite-horizon LQR: a batched, differentiable Riccati recursion (footnote 1, eq. 5-6).

The problem solved by :func:`solve_lqr` is the time-varying, affine LQ tracking problem of
Sec. 3.2 of the paper,

.. code-block:: text

    min_u  sum_{t=0}^{T-1} [ ½ (x_t - r_t)ᵀ Q_t (x_t - r_t) + ½ u_tᵀ R_t u_t ]
           + ½ (x_T - r_T)ᵀ Q_T (x_T - r_T)
    s.t.   x_{t+1} = A_t x_t + B_t u_t + c_t,

whose optimal cost-to-go is the quadratic ``V_t(x) = ½ xᵀ P_t x + p_tᵀ x + const`` (the quadratic
``J_ζ`` of eq. (5), with ``P_t`` the PD matrix of footnote 1) and whose optimal control is the
affine feedback ``u_t = K_t x_t + k_t`` (eq. (6), with the feedforward ``k_t`` merging the
tracking terms).

Gradients of the rollout ``(x, u)`` are computed analytically by default: the backward pass of
the KKT system (Amos et al. 2018, "Differentiable MPC for End-to-end Planning and Control")
solves one more LQR with the same gains on the incoming gradients and forms the parameter
gradients from the primal and dual (costate) trajectories, instead of back-propagating through
every step of the recursion.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Literal, NamedTuple, cast

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from torch_eioc._math import matvec, sym
from torch_eioc._validation import check_choice, check_float, check_int, float_data

__all__ = [
    "BoxDDPBackward",
    "BoxQPSolution",
    "FiniteHorizonLQR",
    "LQRSolution",
    "box_ddp_backward",
    "box_qp",
    "solve_lqr",
]

Backward = Literal["analytic", "autograd"]
_BACKWARDS = ("analytic", "autograd")


class LQRSolution(NamedTuple):
    """Result of :func:`solve_lqr`.

    ``B...`` below is the broadcast batch shape of all inputs (``x0`` included). The tensors
    may be (non-contiguous) views, e.g. expanded over batch dimensions on which the Riccati
    recursion does not depend; call ``.contiguous()`` before writing into them.

    Attributes:
        K: Feedback gains ``(B..., T, m, n)``; the optimal control is ``u_t = K_t x_t + k_t``.
        k: Feedforward terms ``(B..., T, m)``.
        P: Cost-to-go Hessians ``(B..., T+1, n, n)`` (symmetric up to rounding);
            ``P[..., T, :, :]`` is ``Q_T``.
        p: Cost-to-go linear terms ``(B..., T+1, n)``; ``V_t(x) = ½ xᵀ P_t x + p_tᵀ x + const``.
        x: Optimal state rollout ``(B..., T+1, n)`` from ``x0``, or ``None`` without ``x0``.
        u: Optimal controls ``(B..., T, m)`` along the rollout, or ``None`` without ``x0``.
        cost: The optimal value of the objective ``(B...)`` (with all constants), or ``None``
            without ``x0``.
    """

    K: torch.Tensor
    k: torch.Tensor
    P: torch.Tensor
    p: torch.Tensor
    x: torch.Tensor | None
    u: torch.Tensor | None
    cost: torch.Tensor | None = None


def _check_tensor(name: str, value: object, ref: torch.Tensor) -> torch.Tensor:
    """Check that ``value`` is a floating tensor with the dtype and device of ``ref``."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
    if value.dtype != ref.dtype or value.device != ref.device:
        raise TypeError(
            f"{name} must have the dtype and device of A ({ref.dtype}, {ref.device}), "
            f"got ({value.dtype}, {value.device})"
        )
    return value


def _common_dtype(args: dict[str, torch.Tensor | None]) -> list[torch.Tensor | None]:
    """The package's dtype rule for :func:`solve_lqr`: one floating dtype for all arguments.

    Every given argument must be a real, finite tensor on ``A``'s device; all are converted to
    the promoted floating dtype of the floating ones (integer-only inputs: the default dtype).
    """
    dtype: torch.dtype | None = None
    device: torch.device | None = None
    for name, value in args.items():
        if value is None:
            continue
        float_data(name, value, finite=False)  # type and complex checks
        if device is None:
            device = value.device
        elif value.device != device:
            raise ValueError(f"{name} must be on A's device {device}, got {value.device}")
        if value.is_floating_point():
            dtype = value.dtype if dtype is None else torch.promote_types(dtype, value.dtype)
    dtype = torch.get_default_dtype() if dtype is None else dtype
    out: list[torch.Tensor | None] = []
    for name, value in args.items():
        out.append(None if value is None else float_data(name, value, dtype)[0])
    return out


def _check_event(name: str, value: torch.Tensor, event: tuple[int, ...], expected: str) -> None:
    """Check the trailing (event) dimensions of ``value``."""
    if value.ndim < len(event) or tuple(value.shape[value.ndim - len(event) :]) != event:
        raise ValueError(f"{name} must have shape {expected}, got {tuple(value.shape)}")


def _broadcast_batch(shapes: dict[str, tuple[int, ...]]) -> tuple[int, ...]:
    """Broadcast the batch shapes of the named arguments (numpy rules)."""
    ndim = max(len(s) for s in shapes.values())
    out = [1] * ndim
    for shape in shapes.values():
        for i, size in enumerate(shape, start=ndim - len(shape)):
            if size != 1:
                if out[i] not in (1, size):
                    raise ValueError(
                        f"the batch shapes of the arguments do not broadcast: {shapes}"
                    )
                out[i] = size
    return tuple(out)


def _compact(t: torch.Tensor, event: int) -> torch.Tensor:
    """Narrow the expanded (stride-0) leading dimensions of ``t`` to size 1 (a view).

    An expanded dimension holds the same values at every index, so the result broadcasts back
    to ``t`` and computing on it gives the same values (and, through autograd, the same
    gradients for the tensor that was expanded) at a fraction of the cost. A leaf that requires
    a gradient itself is left as it is, so that its ``.grad`` has the usual per-entry values.
    """
    if t.requires_grad and t.grad_fn is None:
        return t
    lead = t.ndim - event
    index = tuple(
        slice(0, 1) if stride == 0 and size > 1 else slice(None)
        for stride, size in zip(t.stride()[:lead], t.shape[:lead], strict=True)
    )
    return t[index] if any(s != slice(None) for s in index) else t


class _BatchMap:
    """Maps between the problem batch (flattened ``bp``) and the full batch (flattened ``bf``).

    The Riccati recursion depends on every argument except ``x0``; it runs on the broadcast
    batch shape ``pbatch`` of those arguments (after :func:`_compact`), the rollout on the full
    batch shape ``batch`` (``x0`` included), to which ``pbatch`` broadcasts. Internally tensors
    are time-major, ``(T, b, ...)``, so the flattened batch is dimension ``dim`` (1 by default).
    """

    def __init__(self, batch: tuple[int, ...], pbatch: tuple[int, ...]) -> None:
        self.batch = batch
        self.pbatch = (1,) * (len(batch) - len(pbatch)) + pbatch
        self.same = self.pbatch == batch
        self.bf = math.prod(batch)
        self.bp = math.prod(pbatch)

    def full(self, t: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """``(..., bp|1, ...)`` -> ``(..., bf, ...)`` by broadcasting; a shared ``t`` stays."""
        if self.same or t.shape[dim] == 1:
            return t
        pre, rest = t.shape[:dim], t.shape[dim + 1 :]
        t = t.reshape(*pre, *self.pbatch, *rest).expand(*pre, *self.batch, *rest)
        return t.reshape(*pre, self.bf, *rest)

    def problem(self, g: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """``(..., bf, ...)`` -> ``(..., bp, ...)`` by summing over the broadcast dimensions."""
        if self.same:
            return g
        pre, rest = g.shape[:dim], g.shape[dim + 1 :]
        g = g.reshape(*pre, *self.batch, *rest)
        pairs = zip(self.pbatch, self.batch, strict=True)
        dims = [dim + i for i, (p, f) in enumerate(pairs) if p < f]
        return g.sum(dim=dims, keepdim=True).reshape(*pre, self.bp, *rest)


def _shared(t: torch.Tensor) -> bool:
    """Whether the time-major ``t`` ``(T, b, ...)`` is shared by the whole batch (``b == 1``)."""
    return t.shape[1] == 1


def _at(M: torch.Tensor, t: int) -> torch.Tensor:
    """Step ``t`` ``(b|1, ...)`` of ``(T|1, b|1, ...)`` (time-invariant: time axis of size 1)."""
    return M[t if M.shape[0] > 1 else 0]


def _mm(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """``X @ Y`` for time-major ``(T|1, b|1, a, c)`` and ``(T|1, b|1, c, d)``.

    Tiny batched products go through a slow generic kernel on the CPU, so a factor shared by
    the batch is multiplied once per step with the batch folded into the other factor.
    """
    steps = max(X.shape[0], Y.shape[0])
    if _shared(X) and not _shared(Y):
        return torch.einsum(
            "tij,tbjk->tbik", X[:, 0].expand(steps, -1, -1), Y.expand(steps, -1, -1, -1)
        )
    if _shared(Y) and not _shared(X):
        b, a = X.shape[1], X.shape[2]
        Xf = X.expand(steps, -1, -1, -1).reshape(steps, b * a, X.shape[3])
        return torch.bmm(Xf, Y[:, 0].expand(steps, -1, -1)).view(steps, b, a, Y.shape[3])
    return torch.matmul(X, Y)


def _mmv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """:func:`_mm` of ``(T|1, b|1, a, c)`` with vectors ``(T|1, b|1, c)``, giving ``(T, b, a)``."""
    return _mm(M, v.unsqueeze(-1)).squeeze(-1)


def _sum_to(g: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Sum ``g`` over the dimensions where ``shape`` (same ndim) has size 1."""
    dims = [i for i, (a, b) in enumerate(zip(g.shape, shape, strict=True)) if b == 1 and a > 1]
    return g.sum(dim=dims, keepdim=True) if dims else g


def _riccati(
    F: torch.Tensor,
    R: torch.Tensor,
    Q: torch.Tensor,
    q: torch.Tensor | None,
    PT: torch.Tensor,
    T: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Backward Riccati recursion on the homogeneous standard form (footnote 1).

    With the control first and a homogeneous coordinate last, ``τ̃ = (u, x, 1)``, the
    dynamics are ``x' = F̃top τ̃`` with ``F̃ = [[B, A, c], [0, 0, 1]]`` and the cost-to-go is
    carried as ``P̃ = [P, p]``. One step is one product (two when the dynamics are batched),
    one LU solve and one update::

        W = [B A]ᵀ P̃ F̃ + [[R, 0, 0], [0, 0, 0]]
          = [[H, Bᵀ P A, Bᵀ h], [Aᵀ P B, Aᵀ P A, Aᵀ h]],   h = P c + p
        X = H⁻¹ W_u[:, m:] = [-K, -k],   P̃ ← [Q, q] + W_x[:, m:] - W_x[:, :m] X.

    Arguments are time-major and may be shared by the batch (batch size 1) and time-invariant
    (time axis of size 1). Stage costs shared by the batch enter through the product, batched
    ones are added in place (``R`` to ``W``, ``Q`` and ``q`` to ``P̃``), so no stacked cost
    matrix is ever materialised.

    Args:
        F: ``F̃`` ``(T|1, bp|1, n+1, m+n+1)``.
        R: Symmetric control weights ``(T|1, bp|1, m, m)``.
        Q: State weights ``(T|1, bp|1, n, n)``; only ``½ (Q + Qᵀ)`` is used.
        q: Linear state costs ``-Q r`` ``(T|1, bp|1, n)``, or ``None`` for zeros.
        PT: Terminal ``P̃_T = [Q_T, -Q_T r_T]`` ``(bp, n, n+1)``.
        T: The horizon.

    Returns:
        ``P̃ (T+1, bp, n, n+1)``, ``X = [-K, -k] (T, bp, m, n+1)`` and
        ``H = R + Bᵀ P B (T, bp, m, m)``.

    Raises:
        ValueError: If some ``H_t`` is not positive definite.
    """
    bp, n = PT.shape[0], PT.shape[-2]
    m = R.shape[-1]
    k = m + n + 1
    # the stage-cost terms shared by the batch, in one small (T|1, 1, m+n, m+n+1) matrix that
    # enters through the product; batched terms are added in place
    shared = [t for t in (R, Q, q) if t is not None and _shared(t)]
    C0 = PT.new_zeros(max([t.shape[0] for t in shared], default=1), 1, m + n, k)
    if _shared(R):
        C0[..., :m, :m] = R
    if _shared(Q):
        C0[..., m:, m : m + n] = sym(Q)
    if q is not None and _shared(q):
        C0[..., m:, -1] = q
    FxuT = F[..., :n, : m + n].transpose(-1, -2)  # [B A]ᵀ, (T|1, bp|1, m+n, n)
    G: torch.Tensor | None = None
    if _shared(F):
        # dynamics shared by the batch: W - C̃ = [B A]ᵀ P̃ F̃ is linear in P̃ with the
        # Kronecker-structured matrix G[(j, l), (i, k)] = [B A]ᵀ[i, j] F̃[l, k], one mm per step
        G = torch.einsum("tij,tlk->tjlik", FxuT[:, 0], F[:, 0])
        G = G.reshape(-1, n * (n + 1), (m + n) * k)
    Pt = PT
    Ps, Xs, Hs = [PT], [], []
    for t in reversed(range(T)):
        C0t = _at(C0, t)  # (1, m+n, m+n+1)
        if G is not None:
            Gt = G[t if G.shape[0] > 1 else 0]
            W = torch.addmm(C0t.reshape(1, -1), Pt.reshape(bp, -1), Gt).view(bp, m + n, k)
        else:
            Y = torch.bmm(Pt, _at(F, t))  # [P B, P A, P c + p], (bp, n, m+n+1)
            W = torch.baddbmm(C0t, _at(FxuT, t), Y)  # (bp, m+n, m+n+1)
        if not _shared(R):
            W[:, :m, :m] += _at(R, t)
        H = W[:, :m, :m]  # R + Bᵀ P B, (bp, m, m)
        # LU solve: for many tiny systems on the CPU it is several times faster than
        # cholesky_solve; positive definiteness is checked once for all steps below.
        X = torch.linalg.solve_ex(H, W[:, :m, m:])[0]  # [-K, -k], (bp, m, n+1)
        Pt = torch.baddbmm(W[:, m:, m:], W[:, m:, :m], X, alpha=-1)  # [P, p], (bp, n, n+1)
        if not _shared(Q):
            Qt = _at(Q, t)
            Pt[..., :n].add_(Qt, alpha=0.5).add_(Qt.transpose(-1, -2), alpha=0.5)
        if q is not None and not _shared(q):
            Pt[..., n] += _at(q, t)
        Ps.append(Pt)
        Xs.append(X)
        Hs.append(H)
    H_all = torch.stack(Hs[::-1])  # (T, bp, m, m)
    if bool((torch.linalg.cholesky_ex(H_all.detach()).info > 0).any()):
        raise ValueError(
            "R + Bᵀ P B is not positive definite during the Riccati recursion; "
            "Q and Q_T must be positive semidefinite"
        )
    return torch.stack(Ps[::-1]), torch.stack(Xs[::-1]), H_all


def _closed_loop(F: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Closed-loop matrices ``A + B K`` ``(T, bp, n, n)``.

    Args:
        F: ``F̃`` ``(T|1, bp|1, n+1, m+n+1)``.
        X: ``[-K, -k]`` ``(T, bp, m, n+1)``.
    """
    n, m = X.shape[-1] - 1, X.shape[-2]
    return F[..., :n, m : m + n] - _mm(F[..., :n, :m], X[..., :n])


def _rollout(
    F: torch.Tensor, X: torch.Tensor, x0: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll the optimal controls ``u_t = K_t x_t + k_t`` out through the dynamics from ``x0``.

    Args:
        F: ``F̃`` ``(T|1, b|1, n+1, m+n+1)``.
        X: ``[-K, -k]`` ``(T, b|1, m, n+1)``.
        x0: Initial states ``(b, n)``.

    Returns:
        States ``(b, T+1, n)`` and controls ``(b, T, m)`` (batch first).
    """
    n, m = x0.shape[-1], X.shape[-2]
    x = x0
    xs, us = [x0], []
    for t in range(X.shape[0]):
        Xt, Ft = X[t], _at(F, t)
        # u = K x + k = -(X[:, :n] x + X[:, n]), (b, m)
        if Xt.shape[0] == 1:
            u = torch.addmm(Xt[0, :, n], x, Xt[0, :, :n].T, beta=-1, alpha=-1)
        else:
            u = torch.baddbmm(Xt[..., n:], Xt[..., :n], x.unsqueeze(-1), beta=-1, alpha=-1)
            u = u.squeeze(-1)
        # x' = A x + B u + c, (b, n)
        if Ft.shape[0] == 1:
            f = Ft[0, :n]  # [B A c], (n, m+n+1)
            x = torch.addmm(torch.addmm(f[:, -1], x, f[:, m:-1].T), u, f[:, :m].T)
        else:
            x = torch.baddbmm(Ft[:, :n, -1:], Ft[:, :n, m:-1], x.unsqueeze(-1))
            x = torch.baddbmm(x, Ft[:, :n, :m], u.unsqueeze(-1)).squeeze(-1)
        xs.append(x)
        us.append(u)
    return torch.stack(xs, dim=1), torch.stack(us, dim=1)


def _linear_recursion(
    M: torch.Tensor, init: torch.Tensor, drive: torch.Tensor, *, backwards: bool
) -> torch.Tensor:
    """``z_{t+1} = M_t z_t + d_t`` forwards or ``z_t = M_tᵀ z_{t+1} + d_t`` backwards.

    Args:
        M: Matrices ``(T, b|1, n, n)``.
        init: Initial value ``(b, n)``: ``z_0`` forwards, ``z_T`` backwards.
        drive: Driving terms ``d`` ``(T, b, n)``.
        backwards: Run backwards in time with the transposed matrices.

    Returns:
        ``z`` ``(T+1, b, n)``.
    """
    z = init
    zs = [z]
    for t in reversed(range(M.shape[0])) if backwards else range(M.shape[0]):
        Mt, d = M[t], drive[t]
        if backwards:
            Mt = Mt.transpose(-1, -2)
        if Mt.shape[0] == 1:
            z = torch.addmm(d, z, Mt[0].transpose(0, 1))
        else:
            z = torch.baddbmm(d.unsqueeze(-1), Mt, z.unsqueeze(-1)).squeeze(-1)
        zs.append(z)
    if backwards:
        zs.reverse()
    return torch.stack(zs)


class _LQRFunction(torch.autograd.Function):
    """Riccati recursion and rollout with the analytic (KKT) backward of Amos et al. (2018)."""

    @staticmethod
    def forward(
        ctx: Any,
        F: torch.Tensor,
        R: torch.Tensor,
        Q: torch.Tensor,
        q: torch.Tensor | None,
        PT: torch.Tensor,
        x0: torch.Tensor,
        bmap: _BatchMap,
        T: int,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Solve; see :func:`_riccati` and :func:`_rollout` for the shapes."""
        Pt, X, H = _riccati(F, R, Q, q, PT, T)
        x, u = _rollout(bmap.full(F), bmap.full(X), x0)
        ctx.save_for_backward(F, R, Q, q, PT, Pt, X, H, x, u)
        ctx.bmap = bmap
        ctx.set_materialize_grads(False)
        return Pt, X, x, u

    @staticmethod
    @once_differentiable
    def backward(
        ctx: Any,
        gPt: torch.Tensor | None,
        gX: torch.Tensor | None,
        gx: torch.Tensor | None,
        gu: torch.Tensor | None,
    ) -> tuple[torch.Tensor | None, ...]:
        """KKT backward for ``x``, ``u``; autograd through a recomputation for ``P̃``, ``X``."""
        F, R, Q, q, PT, Pt, X, H, x, u = ctx.saved_tensors
        bmap: _BatchMap = ctx.bmap
        needs = tuple(ctx.needs_input_grad[:6])
        grads: list[torch.Tensor | None] = [None] * 6
        if gx is not None or gu is not None:
            grads = _kkt_backward(F, R, Q, q, Pt, X, H, x, u, gx, gu, bmap, needs)
        wanted = [i for i in range(5) if needs[i]]
        if (gPt is not None or gX is not None) and wanted:
            with torch.enable_grad():
                F_, R_, Q_, PT_ = (
                    t.detach().requires_grad_(i in wanted)
                    for i, t in zip((0, 1, 2, 4), (F, R, Q, PT), strict=True)
                )
                q_ = None if q is None else q.detach().requires_grad_(3 in wanted)
                Pt_r, X_r, _ = _riccati(F_, R_, Q_, q_, PT_, X.shape[0])
                outs = [(o, g) for o, g in ((Pt_r, gPt), (X_r, gX)) if g is not None]
                ins = {0: F_, 1: R_, 2: Q_, 4: PT_} | ({} if q_ is None else {3: q_})
                wanted = [i for i in wanted if i in ins]
                extra = torch.autograd.grad(
                    [o for o, _ in outs],
                    [ins[i] for i in wanted],
                    [g for _, g in outs],
                    allow_unused=True,
                )
            for i, g in zip(wanted, extra, strict=True):
                if g is not None:
                    old = grads[i]
                    grads[i] = g if old is None else old + g
        return (*(g if need else None for g, need in zip(grads, needs, strict=True)), None, None)


def _kkt_backward(
    F: torch.Tensor,
    R: torch.Tensor,
    Q: torch.Tensor,
    q: torch.Tensor | None,
    Pt: torch.Tensor,
    X: torch.Tensor,
    H: torch.Tensor,
    x: torch.Tensor,
    u: torch.Tensor,
    gx: torch.Tensor | None,
    gu: torch.Tensor | None,
    bmap: _BatchMap,
    needs: tuple[bool, ...],
) -> list[torch.Tensor | None]:
    """Gradients of ``(F̃, R, Q, q, P̃_T, x0)`` from those of the rollout (Amos et al. 2018).

    With the costates ``λ_t = P_t x_t + p_t``, the backward LQR (same ``Q, R, A, B``, gains
    ``K`` and closed loop ``A + B K``; linear costs ``gx``, ``gu``; no offsets; ``x̂_0 = 0``)::

        p̂_T = gx_T,  p̂_t = gx_t + K_tᵀ gu_t + (A_t + B_t K_t)ᵀ p̂_{t+1}
        k̂_t = -H_t⁻¹ (gu_t + B_tᵀ p̂_{t+1}),  x̂_{t+1} = (A_t + B_t K_t) x̂_t + B_t k̂_t
        û_t = K_t x̂_t + k̂_t,  λ̂_t = P_t x̂_t + p̂_t

    gives ``∂ℓ/∂R_t = û_t u_tᵀ``, ``∂ℓ/∂Q_t = sym(x̂_t x_tᵀ)``, ``∂ℓ/∂q_t = x̂_t``,
    ``∂ℓ/∂F̃top_t = λ̂_{t+1} ⊗ (u_t, x_t, 1) + λ_{t+1} ⊗ (û_t, x̂_t, 0)``,
    ``∂ℓ/∂P̃_T = x̂_T ⊗ (x_T, 1)`` and ``∂ℓ/∂x0 = λ̂_0``.

    Args:
        F: ``F̃`` ``(T|1, bp|1, n+1, m+n+1)``.
        R: ``(T|1, bp|1, m, m)`` (only the shape is used).
        Q: ``(T|1, bp|1, n, n)`` (only the shape is used).
        q: ``(T|1, bp|1, n)`` or ``None`` (only the shape is used).
        Pt: ``P̃`` ``(T+1, bp, n, n+1)``.
        X: ``[-K, -k]`` ``(T, bp, m, n+1)``.
        H: ``R + Bᵀ P B`` ``(T, bp, m, m)``.
        x: States ``(bf, T+1, n)``.
        u: Controls ``(bf, T, m)``.
        gx: Gradient of the loss with respect to ``x`` ``(bf, T+1, n)`` or ``None`` (zero).
        gu: Gradient of the loss with respect to ``u`` ``(bf, T, m)`` or ``None`` (zero).
        bmap: The batch map.
        needs: Which of ``(F̃, R, Q, q, P̃_T, x0)`` need a gradient.

    Returns:
        The gradients ``[F̃, R, Q, q, P̃_T (bp, n, n+1), x0 (bf, n)]`` (with the shapes of the
        inputs), ``None`` where not needed.
    """
    b, T, n = x.shape[0], u.shape[1], x.shape[-1]
    m = u.shape[-1]
    xs, us = x.transpose(0, 1), u.transpose(0, 1)  # time-major views
    gx_ = x.new_zeros(T + 1, b, n) if gx is None else gx.transpose(0, 1)
    gu_ = u.new_zeros(T, b, m) if gu is None else gu.transpose(0, 1)
    full = bmap.full
    Acl, Pf, Xf, Hf = full(_closed_loop(F, X)), full(Pt), full(X), full(H)
    Bf = full(F[..., :n, :m])  # (T|1, bf|1, n, m)
    K = -Xf[..., :n]  # (T, bf|1, m, n)
    drive = (gx_[:T] + _mmv(K.transpose(-1, -2), gu_)).contiguous()  # gx + Kᵀ gu, (T, bf, n)
    p_hat = _linear_recursion(Acl, gx_[T], drive, backwards=True)  # (T+1, bf, n)
    rhs = gu_ + _mmv(Bf.transpose(-1, -2), p_hat[1:])  # (T, bf, m)
    k_hat = -torch.linalg.solve_ex(Hf, rhs.unsqueeze(-1))[0].squeeze(-1)  # (T, bf, m)
    drive = _mmv(Bf, k_hat).contiguous()  # (T, bf, n)
    x_hat = _linear_recursion(Acl, x.new_zeros(b, n), drive, backwards=False)  # (T+1, bf, n)
    u_hat = _mmv(K, x_hat[:T]) + k_hat  # (T, bf, m)
    grads: list[torch.Tensor | None] = [None] * 5 + [p_hat[0]]

    def reduce(g: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Sum a full-batch gradient ``(T, bf, ...)`` to the shape of ``like``."""
        g = g.sum(1, keepdim=True) if _shared(like) else bmap.problem(g)
        return _sum_to(g, like.shape)

    if needs[0]:
        P, p = Pf[..., :n], Pf[..., n]
        tau = torch.cat([us, xs[:T], x.new_ones(T, b, 1)], dim=-1)  # (u, x, 1), (T, bf, m+n+1)
        tau_hat = torch.cat([u_hat, x_hat[:T]], dim=-1)  # (û, x̂), (T, bf, m+n)
        lam = _mmv(P[1:], xs[1:]) + p[1:]  # λ_1..λ_T, (T, bf, n)
        lam_hat = _mmv(P[1:], x_hat[1:]) + p_hat[1:]  # (T, bf, n)
        dF = x.new_zeros(T, b, n + 1, m + n + 1)
        dF[..., :n, :] = lam_hat.unsqueeze(-1) * tau.unsqueeze(-2)
        dF[..., :n, : m + n] += lam.unsqueeze(-1) * tau_hat.unsqueeze(-2)
        grads[0] = reduce(dF, F)
    if needs[1]:
        grads[1] = reduce(u_hat.unsqueeze(-1) * us.unsqueeze(-2), R)  # û uᵀ, (T, bf, m, m)
    if needs[2]:
        xh, xt = x_hat[:T], xs[:T]
        dQ = xh.unsqueeze(-1) * (0.5 * xt).unsqueeze(-2)  # sym(x̂ xᵀ), (T, bf, n, n)
        grads[2] = reduce(dQ.addcmul_(xt.unsqueeze(-1), 0.5 * xh.unsqueeze(-2)), Q)
    if needs[3] and q is not None:
        grads[3] = reduce(x_hat[:T], q)
    if needs[4]:
        x_T1 = torch.cat([xs[T], x.new_ones(b, 1)], dim=-1)  # (x_T, 1), (bf, n+1)
        dPT = x_hat[T].unsqueeze(-1) * x_T1.unsqueeze(-2)  # (bf, n, n+1)
        grads[4] = bmap.problem(dPT, dim=0)
    return grads


def _solve_affine(problem: _LQProblem, backward: Backward) -> LQRSolution:
    """The Riccati solve of :func:`solve_lqr` for a problem without cross terms (``S``, ``s``).

    ``q`` ``(..., T, n)`` / ``(n,)`` and ``q_T`` ``(..., n)`` are linear state costs added to
    ``-Q r`` and ``-Q_T r_T``; :func:`solve_lqr` has checked the types, dtypes and trailing
    shapes, the horizon, the batch shapes and ``R`` are checked here. Returns the solution
    without its cost.
    """
    A, B, Q, R, r, c, Q_T, r_T, x0, horizon, S, s, q, q_T = problem
    assert S is None and s is None, "cross terms are eliminated by _solve_unbounded"
    # ---- horizon and batch shape ------------------------------------------------------------
    n, m = A.shape[-1], B.shape[-1]
    zeros_n = A.new_zeros(n)
    r_ = zeros_n if r is None else r
    c_ = zeros_n if c is None else c
    QT = A.new_zeros(n, n) if Q_T is None else Q_T
    rT = zeros_n if r_T is None else r_T
    q_ = zeros_n if q is None else q
    qT = zeros_n if q_T is None else q_T

    timed = {"A": (A, 2), "B": (B, 2), "Q": (Q, 2), "R": (R, 2), "r": (r_, 1), "c": (c_, 1)}
    timed["q"] = (q_, 1)
    horizons = {name: t.shape[-e - 1] for name, (t, e) in timed.items() if t.ndim > e}
    if horizon is not None:
        horizons["horizon"] = check_int("horizon", horizon, 1)
    if not horizons:
        raise ValueError(
            "cannot infer the horizon T: no argument has a time axis; pass horizon=T or give "
            "A, B, Q, R, r or c with a time axis"
        )
    if len(set(horizons.values())) != 1:
        raise ValueError(f"the horizons T of the arguments disagree: {horizons}")
    T = next(iter(horizons.values()))
    if T < 1:
        raise ValueError(f"the horizon T must be positive, got T={T} from {horizons}")

    batch_of = {
        name: tuple(t.shape[: t.ndim - e - 1]) if t.ndim > e else ()
        for name, (t, e) in timed.items()
    }
    batch_of["Q_T"] = tuple(QT.shape[:-2])
    batch_of["r_T"] = tuple(rT.shape[:-1])
    batch_of["q_T"] = tuple(qT.shape[:-1])
    if x0 is not None:
        batch_of["x0"] = tuple(x0.shape[:-1])
    batch = _broadcast_batch(batch_of)

    # ---- standard form on the compact (un-expanded) arguments -------------------------------
    def timeline(t: torch.Tensor, e: int) -> torch.Tensor:
        """Give every argument a time axis (size 1 when time-invariant) and drop expansions."""
        t = _compact(t, e)
        return t if t.ndim > e else t.unsqueeze(-e - 1)

    Rs = sym(timeline(R, 2))  # (..., T|1, m, m)
    if bool((torch.linalg.cholesky_ex(Rs.detach()).info > 0).any()):
        raise ValueError("R must be positive definite (its Cholesky factorisation failed)")
    At, Bt, Qc = timeline(A, 2), timeline(B, 2), timeline(Q, 2)
    rt, ct, qt = timeline(r_, 1), timeline(c_, 1), timeline(q_, 1)
    QTs, rTc, qTc = sym(_compact(QT, 2)), _compact(rT, 1), _compact(qT, 1)
    pbatch = _broadcast_batch(
        {
            "A": At.shape[:-3],
            "B": Bt.shape[:-3],
            "Q": Qc.shape[:-3],
            "R": Rs.shape[:-3],
            "r": rt.shape[:-2],
            "c": ct.shape[:-2],
            "Q_T": QTs.shape[:-2],
            "r_T": rTc.shape[:-1],
            "q": qt.shape[:-2],
            "q_T": qTc.shape[:-1],
        }
    )
    bmap = _BatchMap(batch, pbatch)

    def lead(*ts: torch.Tensor, event: int) -> list[torch.Tensor]:
        """Broadcast the leading (batch and time) dimensions of ``ts`` (views)."""
        shape = _broadcast_batch(
            {str(i): tuple(t.shape[: t.ndim - event]) for i, t in enumerate(ts)}
        )
        return [t.expand(*shape, *t.shape[t.ndim - event :]) for t in ts]

    def flat(t: torch.Tensor, event: int) -> torch.Tensor:
        """``(..., T|1, event)`` -> time-major ``(T|1, bp|1, event)`` (a view)."""
        ev, steps = t.shape[t.ndim - event :], t.shape[t.ndim - event - 1]
        if math.prod(t.shape[: t.ndim - event - 1]) == 1:
            return t.reshape(steps, 1, *ev)  # shared by the whole batch
        return t.expand(*bmap.pbatch, steps, *ev).reshape(bmap.bp, steps, *ev).transpose(0, 1)

    Bb, Ab, cb = lead(flat(Bt, 2), flat(At, 2), flat(ct, 1).unsqueeze(-1), event=2)
    e_row = A.new_zeros(1, m + n + 1)
    e_row[0, -1] = 1.0
    F = torch.cat(  # [[B A c], [0 0 1]], time-major and contiguous, (T|1, bp|1, n+1, m+n+1)
        [torch.cat([Bb, Ab, cb], dim=-1), e_row.expand(*Bb.shape[:-2], 1, m + n + 1)], dim=-2
    )
    pT = -matvec(QTs, rTc) if q_T is None else qTc - matvec(QTs, rTc)
    PT = torch.cat(lead(QTs, pT.unsqueeze(-1), event=2), dim=-1)  # (..., n, n+1)
    PT = PT.expand(*bmap.pbatch, n, n + 1).reshape(bmap.bp, n, n + 1)
    Rf, Qf = flat(Rs, 2).contiguous(), flat(Qc, 2).contiguous()
    qf: torch.Tensor | None = None
    if r is not None:  # q = -½ (Q + Qᵀ) r, without materialising the symmetric part of a batched Q
        rf = flat(rt, 1)
        qf = (-0.5 * (_mmv(Qf, rf) + _mmv(Qf.transpose(-1, -2), rf))).contiguous()
    if q is not None:
        qq = flat(qt, 1)
        qf = qq.contiguous() if qf is None else (qf + qq).contiguous()

    # ---- solve ------------------------------------------------------------------------------
    x_all: torch.Tensor | None = None
    u_all: torch.Tensor | None = None
    if x0 is not None and backward == "analytic":
        x0f = x0.expand(*batch, n).reshape(bmap.bf, n)
        outs = _LQRFunction.apply(  # type: ignore[no-untyped-call]
            F, Rf, Qf, qf, PT, x0f, bmap, T
        )
        Pt, X, x_all, u_all = cast(tuple[torch.Tensor, ...], outs)
    else:
        Pt, X, _ = _riccati(F, Rf, Qf, qf, PT, T)
        if x0 is not None:
            x0f = x0.expand(*batch, n).reshape(bmap.bf, n)
            x_all, u_all = _rollout(bmap.full(F), bmap.full(X), x0f)

    def out(t: torch.Tensor, event: tuple[int, ...]) -> torch.Tensor:
        """Time-major ``(T', bp, ...)`` -> ``(B..., T', ...)`` (a view)."""
        return t.transpose(0, 1).reshape(*bmap.pbatch, *event).expand(*batch, *event)

    K = out(-X[..., :n], (T, m, n))
    k = out(-X[..., n], (T, m))
    P = out(Pt[..., :n], (T + 1, n, n))
    p = out(Pt[..., n], (T + 1, n))
    if x_all is None or u_all is None:
        return LQRSolution(K, k, P, p, None, None)
    return LQRSolution(K, k, P, p, x_all.reshape(*batch, T + 1, n), u_all.reshape(*batch, T, m))


class BoxQPSolution(NamedTuple):
    """Result of :func:`box_qp`.

    Attributes:
        x: Minimisers ``(..., m)``.
        free: Whether each coordinate is free (not held at a bound by the optimality
            conditions) ``(..., m)`` (bool).
        iterations: Projected-Newton iterations performed.
        converged: Whether every problem met the tolerance ``(...)`` (bool).
    """

    x: torch.Tensor
    free: torch.Tensor
    iterations: int
    converged: torch.Tensor


def _masked_hessian(H: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """``H`` on the free coordinates, identity on the clamped ones ``(..., m, m)``."""
    both = free.unsqueeze(-1) & free.unsqueeze(-2)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    return torch.where(both, H, eye)


def _clamped_set(
    x: torch.Tensor, grad: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ε-active set: within ``eps`` of a bound with the gradient pointing outwards.

    Returns the masks of the coordinates held at the lower and at the upper bound.
    """
    return (x - lower <= eps) & (grad > 0), (upper - x <= eps) & (grad < 0)


def _box_qp(
    Hd: torch.Tensor,
    gd: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    x_init: torch.Tensor | None,
    max_iter: int,
    tol: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, torch.Tensor]:
    """The projected-Newton iteration of :func:`box_qp` (validated, broadcast, no autograd).

    Returns ``x``, the masks of the coordinates at the lower and upper bounds, the iterations
    and whether each problem converged.
    """
    batch = gd.shape[:-1]
    scale = 1.0 + gd.abs().amax(-1)  # (...)
    if x_init is None:
        x = -torch.linalg.solve(Hd, gd.unsqueeze(-1)).squeeze(-1)
    else:
        x = x_init
    x = torch.maximum(torch.minimum(x, hi), lo)
    floor = tol * (
        1.0
        + torch.where(torch.isfinite(lo), lo.abs(), 0.0).maximum(
            torch.where(torch.isfinite(hi), hi.abs(), 0.0)
        )
    )
    lipschitz = Hd.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True)  # trace >= λ_max
    converged = torch.zeros(batch, dtype=torch.bool, device=x.device)
    iterations = 0
    eps = floor
    for it in range(1, max_iter + 1):
        iterations = it
        grad = matvec(Hd, x) + gd
        pg = x - torch.maximum(torch.minimum(x - grad, hi), lo)  # projected gradient step
        pg_norm = pg.abs().amax(-1, keepdim=True)
        converged = pg_norm.squeeze(-1) <= tol * scale
        # Bertsekas' ε-active set, ε = min(ε0, ‖x - P(x - ∇)‖): near a bound and pointing out
        eps = torch.maximum(floor, torch.minimum(pg_norm, 1e-3 * (hi - lo).clamp(max=1.0)))
        at_lo, at_hi = _clamped_set(x, grad, lo, hi, eps)
        if bool(converged.all()):
            break
        free = ~(at_lo | at_hi)
        step = torch.linalg.solve(_masked_hessian(Hd, free), (grad * free).unsqueeze(-1))
        d = -step.squeeze(-1)  # zero on the ε-active coordinates
        value = 0.5 * (x * matvec(Hd, x)).sum(-1) + (gd * x).sum(-1)
        alpha = torch.ones(batch, dtype=x.dtype, device=x.device)
        done = converged.clone()
        new_x = x
        for _ in range(10):  # Armijo along the projection arc
            cand = torch.maximum(torch.minimum(x + alpha.unsqueeze(-1) * d, hi), lo)
            cand_value = 0.5 * (cand * matvec(Hd, cand)).sum(-1) + (gd * cand).sum(-1)
            ok = cand_value <= value + 1e-4 * (grad * (cand - x)).sum(-1)
            new_x = torch.where((ok & ~done).unsqueeze(-1), cand, new_x)
            done = done | ok
            if bool(done.all()):
                break
            alpha = torch.where(done, alpha, 0.5 * alpha)
        if not bool(done.all()):  # fall back to a projected-gradient step (always descends)
            cand = torch.maximum(torch.minimum(x - grad / lipschitz, hi), lo)
            new_x = torch.where(done.unsqueeze(-1), new_x, cand)
        x = new_x
    grad = matvec(Hd, x) + gd
    at_lo, at_hi = _clamped_set(x, grad, lo, hi, eps)
    x = torch.where(at_lo, lo, torch.where(at_hi, hi, x))
    return x, at_lo, at_hi, iterations, converged


def box_qp(
    H: torch.Tensor,
    g: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    *,
    x_init: torch.Tensor | None = None,
    max_iter: int = 50,
    tol: float | None = None,
) -> BoxQPSolution:
    """Box-constrained QP ``min ½ xᵀ H x + gᵀ x  s.t.  lower <= x <= upper`` (projected Newton).

    Bertsekas' projected Newton method (as in mpc.pytorch's ``pnqp``), batched: at every
    iteration the coordinates held at a bound (``x = lower`` with ``∂ > 0`` or ``x = upper`` with
    ``∂ < 0``) are fixed, a Newton step is taken on the free ones, and the step is projected onto
    the box with an Armijo backtracking along the projection arc. It stops when the projected
    gradient ``x - clamp(x - ∇, lower, upper)`` is below ``tol`` (max-norm). Bounds may be
    infinite.

    Gradients (implicit, with the final active set fixed): the free coordinates are
    ``-H_ff⁻¹ (g_f + H_fc x_c)``, the clamped ones the bounds, so ``x`` is differentiable in
    ``H``, ``g`` and the bounds (exact where the active set is strictly complementary).

    Args:
        H: Symmetric positive-definite matrices ``(..., m, m)``.
        g: Linear terms ``(..., m)``.
        lower: Lower bounds ``(..., m)`` (broadcasting; ``-inf`` allowed).
        upper: Upper bounds ``(..., m)`` (``>= lower``; ``+inf`` allowed).
        x_init: Starting points ``(..., m)`` (clamped into the box); the unconstrained
            minimisers if ``None``.
        max_iter: Maximum number of iterations (``>= 1``).
        tol: Tolerance on the projected gradient; ``sqrt(eps)`` of the dtype (scaled by
            ``1 + max |g|``) if ``None``.

    Returns:
        A :class:`BoxQPSolution` with ``x (..., m)``, ``free (..., m)``, ``iterations`` and
        ``converged (...)``.

    Raises:
        TypeError: If an argument is not a floating tensor of ``H``'s dtype and device.
        ValueError: If the shapes disagree, ``lower > upper`` somewhere, ``H`` is not
            positive definite, ``max_iter < 1`` or ``tol < 0``.
    """
    if not isinstance(H, torch.Tensor) or not H.is_floating_point():
        raise TypeError(f"H must be a floating-point torch.Tensor, got {type(H).__name__}")
    if H.ndim < 2 or H.shape[-1] != H.shape[-2]:
        raise ValueError(f"H must have shape (..., m, m), got {tuple(H.shape)}")
    m = H.shape[-1]
    for name, value in (("g", g), ("lower", lower), ("upper", upper), ("x_init", x_init)):
        if value is not None:
            _check_tensor(name, value, H)
            _check_event(name, value, (m,), f"(..., {m})")
    check_int("max_iter", max_iter, 1)
    if tol is not None:
        check_float("tol", tol, low=0)
    batch = torch.broadcast_shapes(  # type: ignore[no-untyped-call]
        H.shape[:-2], g.shape[:-1], lower.shape[:-1], upper.shape[:-1]
    )
    H = sym(H).expand(*batch, m, m)
    g, lower, upper = (t.expand(*batch, m) for t in (g, lower, upper))
    if bool((lower > upper).any()):
        raise ValueError("lower must not exceed upper")
    if bool((torch.linalg.cholesky_ex(H.detach()).info > 0).any()):
        raise ValueError("H must be positive definite")
    if tol is None:
        tol = torch.finfo(H.dtype).eps ** 0.5
    with torch.no_grad():
        x, at_lo, at_hi, iterations, converged = _box_qp(
            H.detach(), g.detach(), lower.detach(), upper.detach(),
            None if x_init is None else x_init.detach().expand(*batch, m), max_iter, tol,
        )  # fmt: skip
        free = ~(at_lo | at_hi)
    if not torch.is_grad_enabled() or not any(t.requires_grad for t in (H, g, lower, upper)):
        return BoxQPSolution(x, free, iterations, converged)
    # implicit gradient with the active set fixed: x_f = -H_ff⁻¹ (g_f + H_fc x_c)
    at_bound = torch.where(at_lo, lower, upper)
    fixed = torch.where(free, torch.zeros_like(at_bound), at_bound)  # x_c, zeros elsewhere
    rhs = (g + matvec(H, fixed)) * free
    x_free = -torch.linalg.solve(_masked_hessian(H, free), rhs.unsqueeze(-1)).squeeze(-1)
    return BoxQPSolution(torch.where(free, x_free, fixed), free, iterations, converged)


class _LQProblem(NamedTuple):
    """The checked arguments of :func:`solve_lqr` that define its LQ problem (bounds aside)."""

    A: torch.Tensor
    B: torch.Tensor
    Q: torch.Tensor
    R: torch.Tensor
    r: torch.Tensor | None
    c: torch.Tensor | None
    Q_T: torch.Tensor | None
    r_T: torch.Tensor | None
    x0: torch.Tensor | None
    horizon: int | None
    S: torch.Tensor | None
    s: torch.Tensor | None
    q: torch.Tensor | None
    q_T: torch.Tensor | None

    def detached(self) -> _LQProblem:
        """The same problem with every tensor detached from the graph."""

        def det(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.detach()

        A, B, Q, R, r, c, Q_T, r_T, x0, horizon, S, s, q, q_T = self
        return _LQProblem(
            A.detach(), B.detach(), Q.detach(), R.detach(), det(r), det(c), det(Q_T), det(r_T),
            det(x0), horizon, det(S), det(s), det(q), det(q_T),
        )  # fmt: skip


def _stage_cost(x: torch.Tensor, u: torch.Tensor, p: _LQProblem) -> torch.Tensor:
    """The objective of :func:`solve_lqr` ``(B...)`` at ``x (B..., T+1, n)``, ``u (B..., T, m)``.

    The quadratic forms need no symmetrised ``Q``, ``R``, ``Q_T``: ``vᵀ M v = vᵀ sym(M) v``.
    """
    Q, R, r, S, s, q, Q_T, r_T, q_T = p.Q, p.R, p.r, p.S, p.s, p.q, p.Q_T, p.r_T, p.q_T
    xs, xT = x[..., :-1, :], x[..., -1, :]
    dx = xs if r is None else xs - r
    cost = 0.5 * (dx.unsqueeze(-2) @ Q @ dx.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    cost = cost + 0.5 * (u.unsqueeze(-2) @ R @ u.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    if S is not None:
        cost = cost + (u.unsqueeze(-2) @ S @ xs.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    if s is not None:
        cost = cost + (s * u).sum(-1)
    if q is not None:
        cost = cost + (q * xs).sum(-1)
    total = cost.sum(-1)
    if Q_T is not None:
        dT = xT if r_T is None else xT - r_T
        total = total + 0.5 * (dT.unsqueeze(-2) @ Q_T @ dT.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    if q_T is not None:
        total = total + (q_T * xT).sum(-1)
    return total


def _bound(name: str, value: object, A: torch.Tensor) -> torch.Tensor:
    """A control bound in ``A``'s dtype and on its device: real, infinite allowed, no NaN."""
    bound = float_data(name, value, A.dtype, finite=False)[0]
    if bound.device != A.device:
        raise ValueError(f"{name} must be on A's device {A.device}, got {bound.device}")
    if bool(torch.isnan(bound).any()):
        raise ValueError(f"{name} must not hold NaN (infinite bounds are allowed)")
    return bound


def _check_arg(
    name: str, value: torch.Tensor | None, A: torch.Tensor, event: tuple[int, ...], timed: bool
) -> None:
    """An optional argument with ``A``'s dtype and device and the trailing shape ``event``.

    ``timed``: ``(..., T, *event)`` or exactly ``event`` (time-invariant); otherwise
    ``(..., *event)`` (a terminal or initial argument, no time axis).
    """
    if value is None:
        return
    _check_tensor(name, value, A)
    dims = ", ".join(str(d) for d in event)
    expected = f"(..., T, {dims}) or {event}" if timed else f"(..., {dims})"
    _check_event(name, value, event, expected)


def solve_lqr(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    *,
    r: torch.Tensor | None = None,
    c: torch.Tensor | None = None,
    Q_T: torch.Tensor | None = None,
    r_T: torch.Tensor | None = None,
    x0: torch.Tensor | None = None,
    horizon: int | None = None,
    backward: Backward = "analytic",
    S: torch.Tensor | None = None,
    s: torch.Tensor | None = None,
    q: torch.Tensor | None = None,
    q_T: torch.Tensor | None = None,
    u_lower: torch.Tensor | None = None,
    u_upper: torch.Tensor | None = None,
    u_init: torch.Tensor | None = None,
    max_iter: int = 50,
    tol: float | None = None,
) -> LQRSolution:
    """Solve a finite-horizon, time-varying affine LQR problem by the Riccati recursion.

    Implements the Riccati recursion of footnote 1 for the LQR model of eq. (5) and the optimal
    controller of eq. (6), generalised to time-varying affine dynamics
    ``x_{t+1} = A_t x_t + B_t u_t + c_t``, stage costs

    .. code-block:: text

        ½ (x_t - r_t)ᵀ Q_t (x_t - r_t) + ½ u_tᵀ R_t u_t + u_tᵀ S_t x_t + s_tᵀ u_t + q_tᵀ x_t

    for ``t = 0..T-1``, the terminal cost ``½ (x_T - r_T)ᵀ Q_T (x_T - r_T) + q_Tᵀ x_T`` and,
    optionally, box bounds ``u_lower <= u_t <= u_upper``. Without bounds, going backwards from
    ``P_T = Q_T``, ``p_T = q_T - Q_T r_T``,

    .. code-block:: text

        H_t = R_t + B_tᵀ P_{t+1} B_t                     (solved, never inverted)
        K_t = -H_t⁻¹ (B_tᵀ P_{t+1} A_t + S_t)
        k_t = -H_t⁻¹ (B_tᵀ (P_{t+1} c_t + p_{t+1}) + s_t)
        P_t = Q_t + A_tᵀ P_{t+1} A_t + (B_tᵀ P_{t+1} A_t + S_t)ᵀ K_t
        p_t = q_t - Q_t r_t + A_tᵀ (P_{t+1} c_t + p_{t+1}) + (B_tᵀ P_{t+1} A_t + S_t)ᵀ k_t

    (computed with the cross terms eliminated, ``u = ũ - R⁻¹ (S x + s)``, from one stacked
    product per step), then rolling out ``u_t = K_t x_t + k_t`` from ``x0``. With ``c = r = 0``
    and constant matrices, ``K_0`` tends to the infinite-horizon (discrete algebraic Riccati)
    gain as ``T`` grows. The loop is over time only; batches are tensor operations.

    Bounds (needs ``x0``): the problem is a convex QP, solved by control-limited DDP (Tassa et
    al. 2014, as mpc.pytorch): each iteration runs the backward recursion with the box QP of
    every step solved by projected Newton (:func:`box_qp`; the gains are restricted to the free
    coordinates) and a forward rollout with clamped controls and a backtracking line search on
    the objective, starting from ``u_init`` (a warm start, clamped; zeros if ``None``), until the
    controls change by less than ``tol``. The solution is then re-solved as the equality-
    constrained LQR with the final active set held at the bounds, which gives it exactly (to
    rounding) and differentiably: gradients follow the KKT conditions with the active set fixed
    (as mpc.pytorch), the clamped controls being the bounds. ``K`` has zero rows on the clamped
    coordinates, and ``P``, ``p`` are the cost-to-go of that LQR.

    Gradients: with ``backward="analytic"`` (the default) and ``x0`` given, gradients of the
    rollout ``x``, ``u`` with respect to every input come from the KKT backward pass of Amos et
    al. (2018): one more LQR with the same gains, solved on the incoming gradients, and outer
    products of the primal and dual (costate) trajectories (cheaper than the forward pass; no
    graph of the recursion is recorded). Gradients through ``K``, ``k``, ``P`` or ``p`` are
    also supported there (by back-propagating through a recomputed recursion); higher-order
    gradients are not (use ``backward="autograd"``). With ``backward="autograd"``, or without
    ``x0``, autograd differentiates the recursion itself. The cost is differentiated by
    autograd through the rollout.

    Time axis and broadcasting: a matrix argument (``A``, ``B``, ``Q``, ``R``, ``S``) is either
    *time-varying* with shape ``(..., T, a, b)`` or *time-invariant* with exactly two
    dimensions ``(a, b)``; a vector argument (``r``, ``c``, ``q``, ``s``, ``u_lower``,
    ``u_upper``) is ``(..., T, d)`` or exactly ``(d,)``. A batched time-invariant argument
    therefore needs an explicit time axis of size ``T`` (e.g.
    ``R[..., None, :, :].expand(..., T, m, m)``, a view that copies nothing: the solver works on
    expanded arguments without materialising them). The horizon ``T`` is read from the
    time-varying arguments (they must agree) or from ``horizon``. All leading batch dimensions
    (``Q_T``, ``r_T``, ``q_T`` and ``x0`` included) broadcast against each other; the recursion
    runs on the batch shape of the arguments other than ``x0``. Only the symmetric parts of
    ``Q``, ``R`` and ``Q_T`` are used.

    Args:
        A: State transition matrices ``(..., T, n, n)`` or ``(n, n)``.
        B: Control matrices ``(..., T, n, m)`` or ``(n, m)``.
        Q: State cost weights ``(..., T, n, n)`` or ``(n, n)``.
        R: Control cost weights ``(..., T, m, m)`` or ``(m, m)``; must be positive definite.
        r: Reference states ``(..., T, n)`` or ``(n,)``; zeros when ``None``.
        c: Dynamics offsets ``(..., T, n)`` or ``(n,)``; zeros when ``None``.
        Q_T: Terminal state cost weight ``(..., n, n)``; zeros (no terminal cost) when ``None``.
        r_T: Terminal reference state ``(..., n)``; zeros when ``None``.
        x0: Initial states ``(..., n)``; when given, the optimal trajectory is rolled out.
        horizon: The horizon ``T``; needed only when no argument carries a time axis, and
            checked against the arguments when it is given.
        backward: ``"analytic"`` (KKT backward pass for the rollout, see above) or
            ``"autograd"`` (back-propagate through the recursion; supports higher-order
            gradients).
        S: Cross weights ``(..., T, m, n)`` or ``(m, n)`` of ``u_tᵀ S_t x_t``; the stage cost
            matrix ``[[Q, Sᵀ], [S, R]]`` should be positive semidefinite.
        s: Linear control costs ``(..., T, m)`` or ``(m,)``.
        q: Linear state costs ``(..., T, n)`` or ``(n,)``.
        q_T: Terminal linear state cost ``(..., n)``.
        u_lower: Lower control bounds ``(..., T, m)`` or ``(m,)`` (``-inf`` allowed).
        u_upper: Upper control bounds ``(..., T, m)`` or ``(m,)`` (``+inf`` allowed).
        u_init: Warm start of the bounded iteration ``(..., T, m)``.
        max_iter: Maximum number of DDP iterations with bounds (``>= 1``).
        tol: Tolerance of the bounded iteration on the control change (max-norm, relative to
            ``1 + max |u|``); ``sqrt(eps)`` of the dtype if ``None``.

    Returns:
        An :class:`LQRSolution` with gains ``K (B..., T, m, n)``, feedforward ``k (B..., T, m)``,
        cost-to-go ``P (B..., T+1, n, n)``, ``p (B..., T+1, n)`` and, when ``x0`` is given, the
        rollout ``x (B..., T+1, n)``, ``u (B..., T, m)`` and the optimal ``cost (B...)``;
        ``B...`` is the broadcast batch shape. ``K``, ``k``, ``P``, ``p`` may be views of
        time-major storage (expanded over batch dimensions that only ``x0`` has), so they are
        not contiguous.

    Dtypes: every argument is converted to the promoted floating dtype of the floating ones
    (``float32`` with ``float64`` gives ``float64``; integer arguments are promoted), which is
    the dtype of the solution.

    Raises:
        TypeError: If an argument is not a real tensor.
        ValueError: If an argument is not finite (bounds may be infinite, not NaN) or not on
            ``A``'s device (the message names it), a shape is wrong, the horizons or batch
            shapes disagree, ``R`` is not positive definite, ``R + Bᵀ P B`` loses positive
            definiteness during the recursion (an indefinite cost), ``backward`` is unknown,
            bounds are given without ``x0`` or with ``u_lower > u_upper``, ``max_iter < 1`` or
            ``tol < 0``.

    Warns:
        RuntimeWarning: If the bounded iteration did not converge within ``max_iter``.
    """
    check_choice("backward", backward, _BACKWARDS)
    given = _common_dtype(  # the dtype rule over every (finite) tensor argument
        {"A": A, "B": B, "Q": Q, "R": R, "r": r, "c": c, "Q_T": Q_T, "r_T": r_T, "x0": x0}
        | {"S": S, "s": s, "q": q, "q_T": q_T, "u_init": u_init}
    )
    A, B, Q, R = (cast(torch.Tensor, t) for t in given[:4])
    r, c, Q_T, r_T, x0, S, s, q, q_T, u_init = given[4:]
    if A.ndim < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"A must have shape (..., T, n, n) or (n, n), got {tuple(A.shape)}")
    n = A.shape[-1]
    _check_tensor("B", B, A)
    if B.ndim < 2 or B.shape[-2] != n:
        raise ValueError(
            f"B must have shape (..., T, n, m) or (n, m) with n={n}, got {tuple(B.shape)}"
        )
    m = B.shape[-1]
    if m < 1 or n < 1:
        raise ValueError(f"state and control dimensions must be positive, got n={n}, m={m}")
    _check_arg("Q", Q, A, (n, n), timed=True)
    _check_arg("R", R, A, (m, m), timed=True)
    _check_arg("r", r, A, (n,), timed=True)
    _check_arg("c", c, A, (n,), timed=True)
    _check_arg("Q_T", Q_T, A, (n, n), timed=False)
    _check_arg("r_T", r_T, A, (n,), timed=False)
    _check_arg("x0", x0, A, (n,), timed=False)
    _check_arg("q", q, A, (n,), timed=True)
    _check_arg("q_T", q_T, A, (n,), timed=False)
    if u_lower is not None:  # bounds may be infinite, not NaN
        u_lower = _bound("u_lower", u_lower, A)
    if u_upper is not None:
        u_upper = _bound("u_upper", u_upper, A)
    _check_arg("S", S, A, (m, n), timed=True)
    _check_arg("s", s, A, (m,), timed=True)
    _check_arg("u_lower", u_lower, A, (m,), timed=True)
    _check_arg("u_upper", u_upper, A, (m,), timed=True)
    if u_init is not None:
        _check_tensor("u_init", u_init, A)
        _check_event("u_init", u_init, (m,), f"(..., T, {m})")
    check_int("max_iter", max_iter, 1)
    if tol is not None:
        check_float("tol", tol, low=0)
    problem = _LQProblem(A, B, Q, R, r, c, Q_T, r_T, x0, horizon, S, s, q, q_T)
    if u_lower is not None or u_upper is not None:
        if x0 is None:
            raise ValueError("control bounds need x0 (the constrained problem has no closed form)")
        return _solve_bounded(problem, backward, u_lower, u_upper, u_init, max_iter, tol)
    sol = _solve_unbounded(problem, backward)
    if sol.x is None or sol.u is None:
        return sol
    return sol._replace(cost=_stage_cost(sol.x, sol.u, problem).expand(sol.x.shape[:-2]))


def _solve_unbounded(p: _LQProblem, backward: Backward) -> LQRSolution:
    """:func:`solve_lqr` without bounds, of checked arguments; the solution without its cost.

    The cross terms are eliminated, ``u = ũ - L x - l`` with ``L = R⁻¹ S``, ``l = R⁻¹ s``, and
    the problem in ``ũ`` is solved by :func:`_solve_affine`.
    """
    A, B, Q, R, r, c, S, s, q = p.A, p.B, p.Q, p.R, p.r, p.c, p.S, p.s, p.q
    if S is None and s is None:
        return _solve_affine(p, backward)
    m, n = B.shape[-1], A.shape[-1]
    Rs = sym(R)
    L = torch.linalg.solve(Rs, S) if S is not None else None  # (..., T|, m, n)
    l_ = torch.linalg.solve(Rs, s.unsqueeze(-1)).squeeze(-1) if s is not None else None
    A2, c2, Q2 = A, c, Q
    q2 = q
    if r is not None:  # the tracking term becomes linear: Q stays for the quadratic part
        qr = -matvec(sym(Q), r)
        q2 = qr if q2 is None else q2 + qr
    if L is not None:
        A2 = A - B @ L
        Q2 = Q - sym(S.transpose(-1, -2) @ L)  # type: ignore[union-attr]
    if l_ is not None:
        shift = -matvec(B, l_)
        c2 = shift if c is None else c + shift
        if S is not None:
            lin = -matvec(S.transpose(-1, -2), l_)
            q2 = lin if q2 is None else q2 + lin
    sol = _solve_affine(p._replace(A=A2, Q=Q2, r=None, c=c2, S=None, s=None, q=q2), backward)
    T = sol.k.shape[-2]
    K, k = sol.K, sol.k
    if L is not None:
        K = K - (L if L.ndim > 2 else L.expand(T, m, n))
    if l_ is not None:
        k = k - (l_ if l_.ndim > 1 else l_.expand(T, m))
    u = sol.u
    if u is not None and sol.x is not None:
        if L is not None:
            u = u - matvec(L, sol.x[..., :-1, :])
        if l_ is not None:
            u = u - l_
    return LQRSolution(K, k, sol.P, sol.p, sol.x, u)


class BoxDDPBackward(NamedTuple):
    """Result of :func:`box_ddp_backward`.

    Attributes:
        K: Feedback gains ``(T, b, m, n)`` (zero rows on the clamped coordinates).
        k: Feedforward changes ``(T, b, m)`` of the nominal controls (the box-QP solutions).
        free: Free coordinates of every step's box QP ``(T, b, m)`` (bool).
        expected: Predicted change of the objective for the full step ``(b,)``.
    """

    K: torch.Tensor
    k: torch.Tensor
    free: torch.Tensor
    expected: torch.Tensor


def box_ddp_backward(
    A: torch.Tensor,
    B: torch.Tensor,
    c: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    S: torch.Tensor,
    q: torch.Tensor,
    s: torch.Tensor,
    Q_T: torch.Tensor,
    q_T: torch.Tensor,
    x_nom: torch.Tensor,
    u_nom: torch.Tensor,
    lower: torch.Tensor | None,
    upper: torch.Tensor | None,
) -> BoxDDPBackward:
    """One backward pass of control-limited DDP on an affine-quadratic model (no autograd).

    All arguments are time-major and materialised: ``A (T, b, n, n)``, ``B (T, b, n, m)``,
    ``c (T, b, n)``, ``Q (T, b, n, n)``, ``R (T, b, m, m)``, ``S (T, b, m, n)``, ``q (T, b, n)``,
    ``s (T, b, m)``, ``Q_T (b, n, n)``, ``q_T (b, n)``, the nominal trajectory
    ``x_nom (T+1, b, n)``, ``u_nom (T, b, m)`` and the bounds ``(T, b, m)`` (or ``None``). With
    the cost-to-go ``V_{t+1}(x) = ½ xᵀ P x + pᵀ x`` the Q-function has ``H = R + Bᵀ P B``,
    ``G = S + Bᵀ P A`` and, at the nominal point, the gradient
    ``g = H ū + G x̄ + Bᵀ (P c + p) + s``; the step ``k = argmin ½ kᵀ H k + gᵀ k`` subject to
    the bounds on ``ū + k`` is a box QP (:func:`box_qp`), and ``K = -H_ff⁻¹ G_f`` on its free
    coordinates. Without bounds ``k = -H⁻¹ g``, ``K = -H⁻¹ G`` (the Riccati step).

    Returns:
        A :class:`BoxDDPBackward`.

    Raises:
        ValueError: If some ``H`` is not positive definite.
    """
    tol = torch.finfo(A.dtype).eps ** 0.5
    T = A.shape[0]
    P, p = sym(Q_T), q_T
    Ks, ks, frees = [], [], []
    expected = q_T.new_zeros(q_T.shape[0])
    for t in reversed(range(T)):
        At, Bt = A[t], B[t]
        PB = P @ Bt  # (b, n, m)
        H = sym(R[t] + Bt.mT @ PB)
        G = S[t] + PB.mT @ At
        h = matvec(P, c[t]) + p  # (b, n)
        g = matvec(H, u_nom[t]) + matvec(G, x_nom[t]) + matvec(Bt.mT, h) + s[t]
        if lower is None or upper is None:
            chol, info = torch.linalg.cholesky_ex(H)
            if bool((info > 0).any()):
                raise ValueError("R + Bᵀ P B is not positive definite in the DDP backward pass")
            rhs = torch.cat([G, g.unsqueeze(-1)], dim=-1)
            sol = -torch.cholesky_solve(rhs, chol)
            K, k = sol[..., :-1], sol[..., -1]
            free = torch.ones_like(k, dtype=torch.bool)
        else:
            k, at_lo, at_hi, _, _ = _box_qp(
                H, g, lower[t] - u_nom[t], upper[t] - u_nom[t], torch.zeros_like(g), 50, tol
            )
            free = ~(at_lo | at_hi)
            K = -torch.linalg.solve(_masked_hessian(H, free), G * free.unsqueeze(-1))
        # V_t(x) = Q(x, u(x)) with u(x) = K x + k', k' = ū + k - K x̄ (absolute coordinates)
        kk = u_nom[t] + k - matvec(K, x_nom[t])
        KtH = K.mT @ H
        P = sym(Q[t] + At.mT @ P @ At + KtH @ K + K.mT @ G + G.mT @ K)
        p = (
            q[t]
            + matvec(At.mT, h)
            + matvec(KtH, kk)
            + matvec(G.mT, kk)
            + matvec(K.mT, matvec(Bt.mT, h) + s[t])
        )
        expected = expected + (g * k).sum(-1) + 0.5 * (k * matvec(H, k)).sum(-1)
        Ks.append(K)
        ks.append(k)
        frees.append(free)
    return BoxDDPBackward(
        torch.stack(Ks[::-1]), torch.stack(ks[::-1]), torch.stack(frees[::-1]), expected
    )


def _masked_lqr(
    p: _LQProblem, active: torch.Tensor, fixed: torch.Tensor, backward: Backward
) -> LQRSolution:
    """The LQR with the controls ``active`` ``(B..., T, m)`` held at ``fixed`` (zeros elsewhere).

    ``u = F v + w`` with ``F`` the free mask and ``w = fixed`` on the active coordinates: the
    fixed controls enter as offsets (``c + B w``, ``s + R w``, ``q + Sᵀ w``), ``B``, ``S`` lose the
    active columns / rows and ``R`` becomes the identity there, so ``v`` is zero on them. Returns
    the solution in ``u`` (gains with zero rows on the active coordinates).
    """
    A, B, R, c, S, s, q = p.A, p.B, p.R, p.c, p.S, p.s, p.q
    T, m = active.shape[-2], active.shape[-1]
    freef = (~active).to(A.dtype)
    w = fixed * (1.0 - freef)
    eye = torch.eye(m, dtype=A.dtype, device=A.device)
    Rs = sym(R)
    R_b = Rs * (freef.unsqueeze(-1) * freef.unsqueeze(-2)) + eye * (1.0 - freef).unsqueeze(-1)
    B_b = B * freef.unsqueeze(-2)
    off_c = matvec(B, w)  # (B..., T, n)
    c_b = off_c if c is None else c + off_c
    s_b = (matvec(Rs, w) if s is None else s + matvec(Rs, w)) * freef
    q_b, S_b = q, None
    if S is not None:
        S_b = S * freef.unsqueeze(-1)
        lin = matvec(S.transpose(-1, -2), w)
        q_b = lin if q_b is None else q_b + lin
    masked = p._replace(B=B_b, R=R_b, c=c_b, horizon=T, S=S_b, s=s_b, q=q_b)
    sol = _solve_unbounded(masked, backward)
    assert sol.x is not None and sol.u is not None
    return LQRSolution(
        sol.K * freef.unsqueeze(-1), sol.k * freef + w, sol.P, sol.p, sol.x, sol.u * freef + w
    )


def _solve_bounded(
    p: _LQProblem,
    backward: Backward,
    u_lower: torch.Tensor | None,
    u_upper: torch.Tensor | None,
    u_init: torch.Tensor | None,
    max_iter: int,
    tol: float | None,
) -> LQRSolution:
    """:func:`solve_lqr` with box bounds: projected Newton over the control trajectory.

    The objective is a convex quadratic of the controls ``u`` (``B..., T, m``). Every iteration
    (Bertsekas' projected Newton) computes the gradient by back-propagating through the
    rollout, fixes the ε-active controls (within ``ε = min(ε0, ‖u - P(u - ∇)‖)`` of a bound,
    the gradient pointing out), takes the exact Newton step on the others — the equality-
    constrained LQR, one Riccati solve — and backtracks along the projection arc (Armijo). It
    stops when the projected gradient ``u - P(u - ∇)`` is below ``tol (1 + max |∇|)``; the
    solution is then the LQR with the final active set held at the bounds (differentiable).
    """
    with torch.no_grad():  # the unconstrained solution (the default start)
        probe = _solve_unbounded(p, "autograd")
    assert probe.x is not None and probe.u is not None
    T, m = probe.u.shape[-2], probe.u.shape[-1]
    batch = tuple(probe.u.shape[:-2])
    dt, dev = p.A.dtype, p.A.device
    inf = torch.tensor(float("inf"), dtype=dt, device=dev)
    lo_arg = -inf.expand(m) if u_lower is None else u_lower
    hi_arg = inf.expand(m) if u_upper is None else u_upper
    lo = lo_arg.detach().expand(*batch, T, m)
    hi = hi_arg.detach().expand(*batch, T, m)
    if bool((lo > hi).any()):
        raise ValueError("u_lower must not exceed u_upper")
    if tol is None:
        tol = torch.finfo(dt).eps ** 0.5

    fixed_p = p.detached()  # the iteration runs without a graph
    dA, dB, dc, dx0 = fixed_p.A, fixed_p.B, fixed_p.c, fixed_p.x0
    assert dx0 is not None

    def rollout(u: torch.Tensor) -> torch.Tensor:
        x = dx0.expand(*batch, dx0.shape[-1])
        xs = [x]
        for t in range(T):
            At = dA[..., t, :, :] if dA.ndim > 2 else dA
            Bt = dB[..., t, :, :] if dB.ndim > 2 else dB
            x = matvec(At, x) + matvec(Bt, u[..., t, :])
            if dc is not None:
                x = x + (dc[..., t, :] if dc.ndim > 1 else dc)
            xs.append(x)
        return torch.stack(xs, dim=-2)

    def objective(u: torch.Tensor) -> torch.Tensor:
        return _stage_cost(rollout(u), u, fixed_p)

    def value_and_grad(u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            ug = u.detach().requires_grad_(True)
            val = objective(ug)
            (grad,) = torch.autograd.grad(val.sum(), ug)
        return val.detach(), grad

    with torch.no_grad():
        start = probe.u if u_init is None else u_init.detach().expand(*batch, T, m)
        u = torch.maximum(torch.minimum(start, hi), lo)
        floor = tol * (1.0 + torch.where(torch.isfinite(lo), lo.abs(), 0.0).maximum(
            torch.where(torch.isfinite(hi), hi.abs(), 0.0)))  # fmt: skip
        width = (hi - lo).clamp(max=1.0)
        converged = torch.zeros(batch, dtype=torch.bool, device=dev)
        red = (-2, -1)
        for _ in range(max_iter):
            value, grad = value_and_grad(u)
            pg = u - torch.maximum(torch.minimum(u - grad, hi), lo)
            pg_norm = pg.abs().amax(red, keepdim=True)
            converged = pg_norm.squeeze(-1).squeeze(-1) <= tol * (1.0 + grad.abs().amax(red))
            if bool(converged.all()):
                break
            eps = torch.maximum(floor, torch.minimum(pg_norm, 1e-2 * width))
            at_lo, at_hi = _clamped_set(u, grad, lo, hi, eps)
            # the ε-active controls go onto their bounds, the others take the Newton step
            target = torch.where(at_lo, lo, torch.where(at_hi, hi, u))
            fixed = at_lo | at_hi
            for _ in range(2):  # fix the controls the Newton step drives past a bound, once
                newton = _masked_lqr(fixed_p, fixed, target, "autograd").u
                assert newton is not None
                past = ~fixed & ((newton < lo) | (newton > hi))
                if not bool(past.any()):
                    break
                fixed = fixed | past
                target = torch.where(past, newton.clamp(min=lo, max=hi), target)
            assert newton is not None
            d = newton - u
            alpha = torch.ones(batch, dtype=dt, device=dev)
            done = converged.clone()
            new_u = u
            for _ in range(20):  # Armijo along the projection arc
                a = alpha[(...,) + (None,) * 2]
                cand = torch.maximum(torch.minimum(u + a * d, hi), lo)
                ok = objective(cand) <= value + 1e-4 * (grad * (cand - u)).sum(red)
                new_u = torch.where((ok & ~done)[(...,) + (None,) * 2], cand, new_u)
                done = done | ok
                if bool(done.all()):
                    break
                alpha = torch.where(done, alpha, 0.5 * alpha)
            u = new_u
        value, grad = value_and_grad(u)
        pg_norm = (u - torch.maximum(torch.minimum(u - grad, hi), lo)).abs().amax(red, keepdim=True)
        eps = torch.maximum(floor, torch.minimum(pg_norm, 1e-2 * width))
        at_lo, at_hi = _clamped_set(u, grad, lo, hi, eps)
    if not bool(converged.all()):
        warnings.warn(
            f"the bounded LQR did not converge in {max_iter} iterations "
            f"({int((~converged).sum())} of {max(1, math.prod(batch))} problems)",
            RuntimeWarning,
            stacklevel=3,
        )
    # the equality-constrained LQR with the active set held at the bounds (differentiable)
    bound = torch.where(at_hi, hi_arg.expand(*batch, T, m), lo_arg.expand(*batch, T, m))
    bound = torch.where(at_lo | at_hi, bound, torch.zeros_like(u))
    sol = _masked_lqr(p, at_lo | at_hi, bound, backward)
    assert sol.x is not None and sol.u is not None
    return sol._replace(cost=_stage_cost(sol.x, sol.u, p))


class FiniteHorizonLQR(nn.Module):
    """Differentiable finite-horizon LQR layer (footnote 1, eq. 5-6).

    A parameter-free :class:`torch.nn.Module` whose ``forward`` calls :func:`solve_lqr`, so the
    Riccati solve can sit inside a model and be trained through (e.g. learning ``Q`` or ``r``
    from demonstrated controls).

    Args:
        horizon: Horizon ``T`` passed to :func:`solve_lqr` on every call: needed when every
            argument is time-invariant, and checked against the time axes otherwise; ``None``
            to infer it from the arguments.
        backward: Gradient method passed to :func:`solve_lqr` (``"analytic"`` or
            ``"autograd"``).
    """

    def __init__(self, *, horizon: int | None = None, backward: Backward = "analytic") -> None:
        """Create the layer.

        Raises:
            ValueError: If ``horizon`` is not a positive integer or ``None``, or ``backward``
                is unknown.
        """
        super().__init__()
        if horizon is not None:
            check_int("horizon", horizon, 1)
        check_choice("backward", backward, _BACKWARDS)
        self.horizon = horizon
        self.backward: Backward = backward

    def forward(
        self,
        A: torch.Tensor,
        B: torch.Tensor,
        Q: torch.Tensor,
        R: torch.Tensor,
        *,
        r: torch.Tensor | None = None,
        c: torch.Tensor | None = None,
        Q_T: torch.Tensor | None = None,
        r_T: torch.Tensor | None = None,
        x0: torch.Tensor | None = None,
        S: torch.Tensor | None = None,
        s: torch.Tensor | None = None,
        q: torch.Tensor | None = None,
        q_T: torch.Tensor | None = None,
        u_lower: torch.Tensor | None = None,
        u_upper: torch.Tensor | None = None,
        u_init: torch.Tensor | None = None,
    ) -> LQRSolution:
        """Solve the LQR problem; see :func:`solve_lqr` for the conventions.

        Args:
            A: State transition matrices ``(..., T, n, n)`` or ``(n, n)``.
            B: Control matrices ``(..., T, n, m)`` or ``(n, m)``.
            Q: State cost weights ``(..., T, n, n)`` or ``(n, n)``.
            R: Positive-definite control cost weights ``(..., T, m, m)`` or ``(m, m)``.
            r: Reference states ``(..., T, n)`` or ``(n,)``; zeros when ``None``.
            c: Dynamics offsets ``(..., T, n)`` or ``(n,)``; zeros when ``None``.
            Q_T: Terminal state cost weight ``(..., n, n)``; zeros when ``None``.
            r_T: Terminal reference state ``(..., n)``; zeros when ``None``.
            x0: Initial states ``(..., n)``; when given, the optimal trajectory is rolled out.
            S: Cross weights ``(..., T, m, n)`` or ``(m, n)``.
            s: Linear control costs ``(..., T, m)`` or ``(m,)``.
            q: Linear state costs ``(..., T, n)`` or ``(n,)``.
            q_T: Terminal linear state cost ``(..., n)``.
            u_lower: Lower control bounds ``(..., T, m)`` or ``(m,)``.
            u_upper: Upper control bounds ``(..., T, m)`` or ``(m,)``.
            u_init: Warm start of the bounded iteration ``(..., T, m)``.

        Returns:
            The :class:`LQRSolution` (gains ``(B..., T, m, n)``, feedforward ``(B..., T, m)``,
            cost-to-go ``(B..., T+1, n, n)`` and ``(B..., T+1, n)``, optional rollout).

        Raises:
            TypeError: See :func:`solve_lqr`.
            ValueError: See :func:`solve_lqr`.
        """
        return solve_lqr(
            A,
            B,
            Q,
            R,
            r=r,
            c=c,
            Q_T=Q_T,
            r_T=r_T,
            x0=x0,
            horizon=self.horizon,
            backward=self.backward,
            S=S,
            s=s,
            q=q,
            q_T=q_T,
            u_lower=u_lower,
            u_upper=u_upper,
            u_init=u_init,
        )
