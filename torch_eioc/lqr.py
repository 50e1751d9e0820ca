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
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

__all__ = ["FiniteHorizonLQR", "LQRSolution", "solve_lqr"]


class LQRSolution(NamedTuple):
    """Result of :func:`solve_lqr`.

    ``B...`` below is the broadcast batch shape of all inputs (``x0`` included).

    Attributes:
        K: Feedback gains ``(B..., T, m, n)``; the optimal control is ``u_t = K_t x_t + k_t``.
        k: Feedforward terms ``(B..., T, m)``.
        P: Cost-to-go Hessians ``(B..., T+1, n, n)`` (symmetric); ``P[..., T, :, :]`` is ``Q_T``.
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
    """Symmetric part ``½ (M + Mᵀ)`` of ``(..., a, a)``."""
    return 0.5 * (M + M.transpose(-1, -2))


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
) -> LQRSolution:
    """Solve a finite-horizon, time-varying affine LQR problem by the Riccati recursion.

    Implements the Riccati recursion of footnote 1 for the LQR model of eq. (5) and the optimal
    controller of eq. (6), generalised to time-varying affine dynamics
    ``x_{t+1} = A_t x_t + B_t u_t + c_t``, stage costs
    ``½ (x_t - r_t)ᵀ Q_t (x_t - r_t) + ½ u_tᵀ R_t u_t`` for ``t = 0..T-1`` and the terminal cost
    ``½ (x_T - r_T)ᵀ Q_T (x_T - r_T)``. Going backwards from ``P_T = Q_T``, ``p_T = -Q_T r_T``,

    .. code-block:: text

        H_t = R_t + B_tᵀ P_{t+1} B_t                     (Cholesky-factorised, never inverted)
        K_t = -H_t⁻¹ B_tᵀ P_{t+1} A_t
        k_t = -H_t⁻¹ B_tᵀ (P_{t+1} c_t + p_{t+1})
        P_t = Q_t + A_tᵀ P_{t+1} A_t + (B_tᵀ P_{t+1} A_t)ᵀ K_t
        p_t = -Q_t r_t + A_tᵀ (P_{t+1} c_t + p_{t+1}) + (B_tᵀ P_{t+1} A_t)ᵀ k_t

    With ``c = r = 0`` and constant matrices, ``K_0`` tends to the infinite-horizon (discrete
    algebraic Riccati) gain as ``T`` grows. Everything is differentiable by autograd (the loop is
    over time only; batches are tensor operations).

    Time axis and broadcasting: a matrix argument (``A``, ``B``, ``Q``, ``R``) is either
    *time-varying* with shape ``(..., T, a, b)`` or *time-invariant* with exactly two
    dimensions ``(a, b)``; a vector argument (``r``, ``c``) is ``(..., T, n)`` or exactly
    ``(n,)``. A batched time-invariant argument therefore needs an explicit time axis of size
    ``T`` (e.g. ``R[..., None, :, :].expand(..., T, m, m)``, a view that copies nothing). The
    horizon ``T`` is read from the time-varying arguments (they must agree) or from
    ``horizon``. All leading batch dimensions (``Q_T``, ``r_T`` and ``x0`` included) broadcast
    against each other. Only the symmetric parts of ``Q``, ``R`` and ``Q_T`` are used.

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

    Returns:
        An :class:`LQRSolution` with gains ``K (B..., T, m, n)``, feedforward ``k (B..., T, m)``,
        cost-to-go ``P (B..., T+1, n, n)``, ``p (B..., T+1, n)`` and, when ``x0`` is given, the
        rollout ``x (B..., T+1, n)``, ``u (B..., T, m)``; ``B...`` is the broadcast batch shape.

    Raises:
        TypeError: If an argument is not a floating tensor of ``A``'s dtype and device.
        ValueError: If a shape is wrong, the horizons or batch shapes disagree, ``R`` is not
            positive definite, or ``R + Bᵀ P B`` loses positive definiteness during the
            recursion (an indefinite ``Q`` or ``Q_T``).
    """
    # ---- validation -------------------------------------------------------------------------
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
        if horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon}")
        horizons["horizon"] = horizon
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

    Rs = _sym(R)
    if bool((torch.linalg.cholesky_ex(Rs).info > 0).any()):
        raise ValueError("R must be positive definite (its Cholesky factorisation failed)")

    def timeline(t: torch.Tensor, e: int) -> torch.Tensor:
        """Give a time-invariant argument a (broadcast, copy-free) time axis of size T."""
        if t.ndim > e:
            return t
        return t.unsqueeze(-e - 1).expand(*t.shape[:-e], T, *t.shape[t.ndim - e :])

    At, Bt, Qt, Rt = timeline(A, 2), timeline(B, 2), timeline(_sym(Q), 2), timeline(Rs, 2)
    rt, ct = timeline(r_, 1), timeline(c_, 1)

    # ---- backward Riccati recursion (footnote 1) ---------------------------------------------
    P = _sym(QT).expand(*batch, n, n)  # (B..., n, n)
    p = -_mv(P, rT).expand(*batch, n)  # (B..., n)
    Ps, ps, Ks, ks, infos = [P], [p], [], [], []
    for t in reversed(range(T)):
        a, b = At[..., t, :, :], Bt[..., t, :, :]  # (..., n, n), (..., n, m)
        q, ref, off = Qt[..., t, :, :], rt[..., t, :], ct[..., t, :]
        PB = P @ b  # (B..., n, m)
        H = _sym(Rt[..., t, :, :] + b.transpose(-1, -2) @ PB)  # (B..., m, m)
        G = PB.transpose(-1, -2) @ a  # Bᵀ P A, (B..., m, n)
        h = _mv(P, off) + p  # P c + p, (B..., n)
        g = _mv(b.transpose(-1, -2), h)  # (B..., m)
        L, info = torch.linalg.cholesky_ex(H)
        infos.append(info)
        sol = torch.cholesky_solve(torch.cat([G, g.unsqueeze(-1)], dim=-1), L)  # (B..., m, n+1)
        K, k = -sol[..., :n], -sol[..., n]
        Gt = G.transpose(-1, -2)
        P = _sym(q + a.transpose(-1, -2) @ P @ a + Gt @ K)
        p = -_mv(q, ref) + _mv(a.transpose(-1, -2), h) + _mv(Gt, k)
        Ps.append(P)
        ps.append(p)
        Ks.append(K)
        ks.append(k)
    if bool((torch.stack(infos) > 0).any()):
        raise ValueError(
            "R + Bᵀ P B is not positive definite during the Riccati recursion; "
            "Q and Q_T must be positive semidefinite"
        )
    K_all = torch.stack(Ks[::-1], dim=-3)  # (B..., T, m, n)
    k_all = torch.stack(ks[::-1], dim=-2)  # (B..., T, m)
    P_all = torch.stack(Ps[::-1], dim=-3)  # (B..., T+1, n, n)
    p_all = torch.stack(ps[::-1], dim=-2)  # (B..., T+1, n)

    # ---- forward rollout ---------------------------------------------------------------------
    if x0 is None:
        return LQRSolution(K_all, k_all, P_all, p_all, None, None)
    x = x0.expand(*batch, n)
    xs, us = [x], []
    for t in range(T):
        u = _mv(K_all[..., t, :, :], x) + k_all[..., t, :]  # (B..., m)
        x = _mv(At[..., t, :, :], x) + _mv(Bt[..., t, :, :], u) + ct[..., t, :]  # (B..., n)
        xs.append(x)
        us.append(u)
    return LQRSolution(K_all, k_all, P_all, p_all, torch.stack(xs, dim=-2), torch.stack(us, dim=-2))


class FiniteHorizonLQR(nn.Module):
    """Differentiable finite-horizon LQR layer (footnote 1, eq. 5-6).

    A parameter-free :class:`torch.nn.Module` whose ``forward`` calls :func:`solve_lqr`, so the
    Riccati solve can sit inside a model and be trained through (e.g. learning ``Q`` or ``r``
    from demonstrated controls).

    Args:
        horizon: Horizon ``T`` passed to :func:`solve_lqr` on every call: needed when every
            argument is time-invariant, and checked against the time axes otherwise; ``None``
            to infer it from the arguments.
    """

    def __init__(self, *, horizon: int | None = None) -> None:
        """Create the layer.

        Raises:
            ValueError: If ``horizon`` is not a positive integer or ``None``.
        """
        super().__init__()
        if horizon is not None and horizon < 1:
            raise ValueError(f"horizon must be a positive integer or None, got {horizon}")
        self.horizon = horizon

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
        return solve_lqr(A, B, Q, R, r=r, c=c, Q_T=Q_T, r_T=r_T, x0=x0, horizon=self.horizon)
