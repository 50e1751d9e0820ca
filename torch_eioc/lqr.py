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
from typing import Any, Literal, NamedTuple, cast

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from torch_eioc._validation import check_choice, check_int, float_data

__all__ = ["FiniteHorizonLQR", "LQRSolution", "solve_lqr"]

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
    """

    K: torch.Tensor
    k: torch.Tensor
    P: torch.Tensor
    p: torch.Tensor
    x: torch.Tensor | None
    u: torch.Tensor | None


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product ``(..., a, b) x (..., b) -> (..., a)``."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _sym(M: torch.Tensor) -> torch.Tensor:
    """Symmetric part ``½ (M + Mᵀ)`` of ``(..., a, a)`` (one fused kernel)."""
    return torch.lerp(M, M.transpose(-1, -2), 0.5)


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
        C0[..., m:, m : m + n] = _sym(Q)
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
) -> LQRSolution:
    """Solve a finite-horizon, time-varying affine LQR problem by the Riccati recursion.

    Implements the Riccati recursion of footnote 1 for the LQR model of eq. (5) and the optimal
    controller of eq. (6), generalised to time-varying affine dynamics
    ``x_{t+1} = A_t x_t + B_t u_t + c_t``, stage costs
    ``½ (x_t - r_t)ᵀ Q_t (x_t - r_t) + ½ u_tᵀ R_t u_t`` for ``t = 0..T-1`` and the terminal cost
    ``½ (x_T - r_T)ᵀ Q_T (x_T - r_T)``. Going backwards from ``P_T = Q_T``, ``p_T = -Q_T r_T``,

    .. code-block:: text

        H_t = R_t + B_tᵀ P_{t+1} B_t                     (solved, never inverted)
        K_t = -H_t⁻¹ B_tᵀ P_{t+1} A_t
        k_t = -H_t⁻¹ B_tᵀ (P_{t+1} c_t + p_{t+1})
        P_t = Q_t + A_tᵀ P_{t+1} A_t + (B_tᵀ P_{t+1} A_t)ᵀ K_t
        p_t = -Q_t r_t + A_tᵀ (P_{t+1} c_t + p_{t+1}) + (B_tᵀ P_{t+1} A_t)ᵀ k_t

    (all four computed together from one stacked product per step), then rolling out
    ``u_t = K_t x_t + k_t``, ``x_{t+1} = A_t x_t + B_t u_t + c_t`` from ``x0``. With
    ``c = r = 0`` and constant matrices, ``K_0`` tends to the infinite-horizon (discrete
    algebraic Riccati) gain as ``T`` grows. The loop is over time only; batches are tensor
    operations, and dynamics shared by the batch cost one matrix product per step.

    Gradients: with ``backward="analytic"`` (the default) and ``x0`` given, gradients of the
    rollout ``x``, ``u`` with respect to every input come from the KKT backward pass of Amos et
    al. (2018): one more LQR with the same gains, solved on the incoming gradients, and outer
    products of the primal and dual trajectories (cheaper than the forward pass; no graph of
    the recursion is recorded).
    Gradients through ``K``, ``k``, ``P`` or ``p`` are also supported there (by
    back-propagating through a recomputed recursion); higher-order gradients are not (use
    ``backward="autograd"``). With ``backward="autograd"``, or without ``x0``, autograd
    differentiates the recursion itself.

    Time axis and broadcasting: a matrix argument (``A``, ``B``, ``Q``, ``R``) is either
    *time-varying* with shape ``(..., T, a, b)`` or *time-invariant* with exactly two
    dimensions ``(a, b)``; a vector argument (``r``, ``c``) is ``(..., T, n)`` or exactly
    ``(n,)``. A batched time-invariant argument therefore needs an explicit time axis of size
    ``T`` (e.g. ``R[..., None, :, :].expand(..., T, m, m)``, a view that copies nothing: the
    solver works on expanded arguments without materialising them). The horizon ``T`` is read
    from the time-varying arguments (they must agree) or from ``horizon``. All leading batch
    dimensions (``Q_T``, ``r_T`` and ``x0`` included) broadcast against each other; the
    recursion runs on the batch shape of the arguments other than ``x0``. Only the symmetric
    parts of ``Q``, ``R`` and ``Q_T`` are used.

    Args:
        A: State transition matrices ``(..., T, n, n)`` or ``(n, n)``.
        B: Control matrices ``(..., T, n, m)`` or ``(n, m)``.
        Q: State cost weights ``(..., T, n, n)`` or ``(n, n)`` (PSD in a well-posed problem).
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

    Returns:
        An :class:`LQRSolution` with gains ``K (B..., T, m, n)``, feedforward ``k (B..., T, m)``,
        cost-to-go ``P (B..., T+1, n, n)``, ``p (B..., T+1, n)`` and, when ``x0`` is given, the
        rollout ``x (B..., T+1, n)``, ``u (B..., T, m)``; ``B...`` is the broadcast batch shape.
        ``K``, ``k``, ``P``, ``p`` are views of time-major storage (expanded over batch
        dimensions that only ``x0`` has), so they are not contiguous.

    Dtypes: every argument is converted to the promoted floating dtype of the floating ones
    (``float32`` with ``float64`` gives ``float64``; integer arguments are promoted), which is
    the dtype of the solution.

    Raises:
        TypeError: If an argument is not a real tensor.
        ValueError: If an argument is not finite or not on ``A``'s device (the message names
            it), a shape is wrong, the horizons or batch shapes disagree, ``R`` is not
            positive definite, ``R + Bᵀ P B`` loses positive definiteness during the
            recursion (an indefinite ``Q`` or ``Q_T``), or ``backward`` is unknown.
    """
    # ---- validation -------------------------------------------------------------------------
    check_choice("backward", backward, _BACKWARDS)
    given = _common_dtype(
        {"A": A, "B": B, "Q": Q, "R": R, "r": r, "c": c, "Q_T": Q_T, "r_T": r_T, "x0": x0}
    )
    A, B, Q, R = (cast(torch.Tensor, t) for t in given[:4])
    r, c, Q_T, r_T, x0 = given[4:]
    if not isinstance(A, torch.Tensor):
        raise TypeError(f"A must be a torch.Tensor, got {type(A).__name__}")
    if not A.is_floating_point():
        raise TypeError(f"A must be a floating-point tensor, got dtype {A.dtype}")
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
    _check_tensor("Q", Q, A)
    _check_event("Q", Q, (n, n), f"(..., T, {n}, {n}) or ({n}, {n})")
    _check_tensor("R", R, A)
    _check_event("R", R, (m, m), f"(..., T, {m}, {m}) or ({m}, {m})")
    zeros_n = A.new_zeros(n)
    r_ = zeros_n if r is None else _check_tensor("r", r, A)
    _check_event("r", r_, (n,), f"(..., T, {n}) or ({n},)")
    c_ = zeros_n if c is None else _check_tensor("c", c, A)
    _check_event("c", c_, (n,), f"(..., T, {n}) or ({n},)")
    QT = A.new_zeros(n, n) if Q_T is None else _check_tensor("Q_T", Q_T, A)
    _check_event("Q_T", QT, (n, n), f"(..., {n}, {n})")
    rT = zeros_n if r_T is None else _check_tensor("r_T", r_T, A)
    _check_event("r_T", rT, (n,), f"(..., {n})")
    if x0 is not None:
        _check_tensor("x0", x0, A)
        _check_event("x0", x0, (n,), f"(..., {n})")

    timed = {"A": (A, 2), "B": (B, 2), "Q": (Q, 2), "R": (R, 2), "r": (r_, 1), "c": (c_, 1)}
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
    if x0 is not None:
        batch_of["x0"] = tuple(x0.shape[:-1])
    batch = _broadcast_batch(batch_of)

    # ---- standard form on the compact (un-expanded) arguments -------------------------------
    def timeline(t: torch.Tensor, e: int) -> torch.Tensor:
        """Give every argument a time axis (size 1 when time-invariant) and drop expansions."""
        t = _compact(t, e)
        return t if t.ndim > e else t.unsqueeze(-e - 1)

    Rs = _sym(timeline(R, 2))  # (..., T|1, m, m)
    if bool((torch.linalg.cholesky_ex(Rs.detach()).info > 0).any()):
        raise ValueError("R must be positive definite (its Cholesky factorisation failed)")
    At, Bt, Qc = timeline(A, 2), timeline(B, 2), timeline(Q, 2)
    rt, ct = timeline(r_, 1), timeline(c_, 1)
    QTs, rTc = _sym(_compact(QT, 2)), _compact(rT, 1)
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
    PT = torch.cat(lead(QTs, -_mv(QTs, rTc).unsqueeze(-1), event=2), dim=-1)  # (..., n, n+1)
    PT = PT.expand(*bmap.pbatch, n, n + 1).reshape(bmap.bp, n, n + 1)
    Rf, Qf = flat(Rs, 2).contiguous(), flat(Qc, 2).contiguous()
    qf: torch.Tensor | None = None
    if r is not None:  # q = -½ (Q + Qᵀ) r, without materialising the symmetric part of a batched Q
        rf = flat(rt, 1)
        qf = (-0.5 * (_mmv(Qf, rf) + _mmv(Qf.transpose(-1, -2), rf))).contiguous()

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
        )
