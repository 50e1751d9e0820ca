"""Iterative LQR and receding-horizon MPC for nonlinear differentiable dynamics.

:func:`ilqr` minimises the quadratic objective of :func:`~torch_eioc.lqr.solve_lqr`

.. code-block:: text

    Σ_t [½ (x_t - r_t)ᵀ Q_t (x_t - r_t) + ½ u_tᵀ R_t u_t + u_tᵀ S_t x_t + s_tᵀ u_t + q_tᵀ x_t]
        + ½ (x_T - r_T)ᵀ Q_T (x_T - r_T) + q_Tᵀ x_T,      x_{t+1} = f(x_t, u_t),

optionally with box bounds on the controls, for any differentiable, batched dynamics ``f``
(a function or an ``nn.Module`` mapping ``(N, n)``, ``(N, m)`` to ``(N, n)``). Each iteration
linearises ``f`` around the nominal trajectory (Jacobians by autograd), runs the backward
recursion of control-limited DDP (:func:`~torch_eioc.lqr.box_ddp_backward`: the Riccati step,
with a projected-Newton box QP at every step when bounded) and a forward rollout of the true
dynamics with the new affine feedback law, clamped controls and a backtracking line search on the
true objective (per batch element). It stops when the controls change by less than ``tol``.

Gradients (implicit): the converged trajectory is a fixed point of the LQR on its own
linearisation, ``x_{t+1} = A_t x_t + B_t u_t + c_t`` with ``c_t = f(x̄_t, ū_t) - A_t x̄_t - B_t ū_t``.
When a gradient is needed, that LQR is solved once more with ``A``, ``B``, ``c`` carrying the
autograd graph of ``f`` (its parameters) and the cost tensors and ``x0`` as given, by the
analytic KKT backward of :func:`~torch_eioc.lqr.solve_lqr` (active set held fixed). Its solution
equals the iterate (to the tolerance), and its derivatives are exact for affine dynamics and the
Gauss–Newton (first-order) implicit gradient otherwise: the curvature ``λᵀ ∇²f`` of the dynamics
is left out of the KKT matrix, as in mpc.pytorch.

:class:`RecedingHorizonMPC` wraps :func:`ilqr` as a controller: at every call it solves over the
horizon from the current state, warm-started with the previous solution shifted by one step, and
returns the first control.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from torch_eioc._math import matvec, sym, time_major
from torch_eioc._validation import check_int
from torch_eioc.lqr import box_ddp_backward, solve_lqr

__all__ = ["ILQRSolution", "RecedingHorizonMPC", "ilqr", "linearize"]

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class ILQRSolution(NamedTuple):
    """Result of :func:`ilqr`.

    Attributes:
        x: States ``(B..., T+1, n)``.
        u: Controls ``(B..., T, m)``.
        K: Feedback gains of the last linearisation ``(B..., T, m, n)`` (zero rows on clamped
            controls): ``u_t ≈ K_t x_t + k_t`` near the trajectory.
        k: Feedforward terms ``(B..., T, m)``.
        cost: The objective at the solution ``(B...)``.
        iterations: Iterations performed.
        converged: Whether each problem met the tolerance ``(B...)`` (bool).
    """

    x: torch.Tensor
    u: torch.Tensor
    K: torch.Tensor
    k: torch.Tensor
    cost: torch.Tensor
    iterations: int
    converged: torch.Tensor


def linearize(
    dynamics: Dynamics, x: torch.Tensor, u: torch.Tensor, *, create_graph: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Jacobians and offset of ``f`` at ``(x, u)``: ``f(x', u') ≈ A x' + B u' + c``.

    One reverse-mode pass per state dimension over the whole batch (each output row depends on
    its own input row only).

    Args:
        dynamics: Batched dynamics mapping ``(N, n)``, ``(N, m)`` to ``(N, n)``.
        x: States ``(N, n)``.
        u: Controls ``(N, m)``.
        create_graph: Keep the graph of ``A``, ``B``, ``c`` to the parameters of ``dynamics``.

    Returns:
        ``A (N, n, n)``, ``B (N, n, m)``, ``c (N, n)``.

    Raises:
        ValueError: If ``dynamics`` does not return ``(N, n)``.
    """
    xg = x.detach().requires_grad_(True)
    ug = u.detach().requires_grad_(True)
    with torch.enable_grad():
        y = dynamics(xg, ug)
        if not isinstance(y, torch.Tensor) or y.shape != x.shape:
            got = tuple(y.shape) if isinstance(y, torch.Tensor) else type(y).__name__
            raise ValueError(
                f"dynamics must map (N, n), (N, m) to (N, n) = {tuple(x.shape)}, got {got}"
            )
        rows_a, rows_b = [], []
        n = x.shape[-1]
        for i in range(n):
            ga, gb = torch.autograd.grad(
                y[:, i].sum(), (xg, ug), retain_graph=True, create_graph=create_graph,
                allow_unused=True,
            )  # fmt: skip
            rows_a.append(torch.zeros_like(xg) if ga is None else ga)
            rows_b.append(torch.zeros_like(ug) if gb is None else gb)
    A = torch.stack(rows_a, dim=1)  # (N, n, n)
    B = torch.stack(rows_b, dim=1)  # (N, n, m)
    c = y - matvec(A, xg.detach()) - matvec(B, ug.detach())
    if not create_graph:
        A, B, c = A.detach(), B.detach(), c.detach()
    return A, B, c


def ilqr(
    dynamics: Dynamics,
    x0: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    *,
    horizon: int,
    r: torch.Tensor | None = None,
    S: torch.Tensor | None = None,
    s: torch.Tensor | None = None,
    q: torch.Tensor | None = None,
    Q_T: torch.Tensor | None = None,
    r_T: torch.Tensor | None = None,
    q_T: torch.Tensor | None = None,
    u_lower: torch.Tensor | None = None,
    u_upper: torch.Tensor | None = None,
    u_init: torch.Tensor | None = None,
    max_iter: int = 50,
    tol: float | None = None,
) -> ILQRSolution:
    """Iterative LQR (control-limited DDP) for ``x_{t+1} = f(x_t, u_t)`` (see the module docs).

    The cost arguments follow :func:`~torch_eioc.lqr.solve_lqr`: matrices ``(..., T, a, b)``
    or time-invariant ``(a, b)``, vectors ``(..., T, d)`` or ``(d,)``; batch dimensions
    broadcast with ``x0``'s.

    Args:
        dynamics: Differentiable batched dynamics ``f(x (N, n), u (N, m)) -> (N, n)``.
        x0: Initial states ``(..., n)``.
        Q: State weights ``(..., T, n, n)`` or ``(n, n)``.
        R: Control weights ``(..., T, m, m)`` or ``(m, m)`` (positive definite).
        horizon: The horizon ``T`` (``>= 1``).
        r: Reference states ``(..., T, n)`` or ``(n,)``.
        S: Cross weights ``(..., T, m, n)`` or ``(m, n)``.
        s: Linear control costs ``(..., T, m)`` or ``(m,)``.
        q: Linear state costs ``(..., T, n)`` or ``(n,)``.
        Q_T: Terminal weight ``(..., n, n)``.
        r_T: Terminal reference ``(..., n)``.
        q_T: Terminal linear cost ``(..., n)``.
        u_lower: Lower control bounds ``(..., T, m)`` or ``(m,)``.
        u_upper: Upper control bounds ``(..., T, m)`` or ``(m,)``.
        u_init: Initial controls ``(..., T, m)`` (a warm start; clamped); zeros if ``None``.
        max_iter: Maximum number of iterations (``>= 1``).
        tol: Tolerance on the change of the controls (max-norm, relative to ``1 + max |u|``);
            ``sqrt(eps)`` of the dtype if ``None``.

    Returns:
        An :class:`ILQRSolution`; ``x``, ``u``, ``K``, ``k`` and ``cost`` are differentiable
        (implicitly, see the module docs) when autograd is on and something requires a
        gradient.

    Raises:
        TypeError: If ``dynamics`` is not callable or a tensor has the wrong dtype or device.
        ValueError: On wrong shapes, ``horizon < 1``, ``max_iter < 1``, ``u_lower > u_upper``
            or a non-positive-definite ``R``.
    """
    if not callable(dynamics):
        raise TypeError(f"dynamics must be callable, got {type(dynamics).__name__}")
    if not isinstance(x0, torch.Tensor) or not x0.is_floating_point() or x0.ndim < 1:
        raise TypeError("x0 must be a floating-point torch.Tensor of shape (..., n)")
    check_int("horizon", horizon, 1)
    check_int("max_iter", max_iter, 1)
    n = x0.shape[-1]
    if not isinstance(R, torch.Tensor) or R.ndim < 2 or R.shape[-1] != R.shape[-2]:
        raise ValueError("R must be a tensor of shape (..., T, m, m) or (m, m)")
    m = R.shape[-1]
    T = horizon
    dt, dev = x0.dtype, x0.device
    for name, value, event in (
        ("Q", Q, (n, n)), ("R", R, (m, m)), ("r", r, (n,)), ("S", S, (m, n)), ("s", s, (m,)),
        ("q", q, (n,)), ("u_lower", u_lower, (m,)), ("u_upper", u_upper, (m,)),
        ("u_init", u_init, (m,)),
    ):  # fmt: skip
        if value is None:
            continue
        if not isinstance(value, torch.Tensor) or value.dtype != dt or value.device != dev:
            raise TypeError(f"{name} must be a tensor with x0's dtype and device ({dt}, {dev})")
        k = len(event)
        if tuple(value.shape[-k:]) != event or (value.ndim > k and value.shape[-k - 1] != T):
            raise ValueError(
                f"{name} must have shape (..., T={T}, {', '.join(map(str, event))}) or "
                f"{event}, got {tuple(value.shape)}"
            )
    for name, value, event in (("Q_T", Q_T, (n, n)), ("r_T", r_T, (n,)), ("q_T", q_T, (n,))):
        if value is not None and (
            not isinstance(value, torch.Tensor) or tuple(value.shape[-len(event) :]) != event
        ):
            raise ValueError(f"{name} must have shape (..., {', '.join(map(str, event))})")
    if tol is None:
        tol = torch.finfo(dt).eps ** 0.5

    def lead(t: torch.Tensor | None, k: int) -> tuple[int, ...]:
        if t is None or t.ndim <= k:
            return ()
        return tuple(t.shape[: t.ndim - k - 1])

    shapes = [tuple(x0.shape[:-1]), lead(Q, 2), lead(R, 2), lead(r, 1), lead(S, 2), lead(s, 1)]
    shapes += [lead(q, 1), lead(u_lower, 1), lead(u_upper, 1), lead(u_init, 1)]
    shapes += [tuple(t.shape[:-k]) for t, k in ((Q_T, 2), (r_T, 1), (q_T, 1)) if t is not None]
    batch = tuple(torch.broadcast_shapes(*shapes))  # type: ignore[no-untyped-call]
    b = math.prod(batch)
    zeros_n, zeros_m = x0.new_zeros(n), x0.new_zeros(m)
    inf = torch.tensor(float("inf"), dtype=dt, device=dev)
    lo_arg = -inf.expand(m) if u_lower is None else u_lower
    hi_arg = inf.expand(m) if u_upper is None else u_upper
    bounded = u_lower is not None or u_upper is not None
    if bounded and bool((lo_arg > hi_arg).any()):
        raise ValueError("u_lower must not exceed u_upper")

    def tm(t: torch.Tensor | None, event: tuple[int, ...], default: torch.Tensor) -> torch.Tensor:
        return time_major((default if t is None else t).detach(), batch, T, event)

    with torch.no_grad():
        Qt, Rt = tm(sym(Q), (n, n), Q), tm(sym(R), (m, m), R)
        if bool((torch.linalg.cholesky_ex(Rt).info > 0).any()):
            raise ValueError("R must be positive definite")
        St = tm(S, (m, n), x0.new_zeros(m, n))
        st, qt = tm(s, (m,), zeros_m), tm(q, (n,), zeros_n)
        const = x0.new_zeros(b)  # ½ rᵀ Q r + ½ r_Tᵀ Q_T r_T, so that the cost is the objective
        if r is not None:
            rt = tm(r, (n,), zeros_n)
            qt = qt - matvec(Qt, rt)
            const = const + 0.5 * (rt * matvec(Qt, rt)).sum((0, 2))
        QTt = (x0.new_zeros(n, n) if Q_T is None else sym(Q_T.detach())).expand(*batch, n, n)
        QTt = QTt.reshape(b, n, n)
        qTt = (zeros_n if q_T is None else q_T.detach()).expand(*batch, n).reshape(b, n)
        if r_T is not None:
            rTt = r_T.detach().expand(*batch, n).reshape(b, n)
            qTt = qTt - matvec(QTt, rTt)
            const = const + 0.5 * (rTt * matvec(QTt, rTt)).sum(-1)
        lo, hi = tm(lo_arg, (m,), zeros_m), tm(hi_arg, (m,), zeros_m)
        x_start = x0.detach().expand(*batch, n).reshape(b, n)

        def rollout(
            u_nom: torch.Tensor,
            K: torch.Tensor | None = None,
            x_nom: torch.Tensor | None = None,
            k: torch.Tensor | None = None,
            alpha: float = 1.0,
        ) -> tuple[torch.Tensor, torch.Tensor]:
            xs, us = [x_start], []
            x = x_start
            for t in range(T):
                u = u_nom[t]
                if K is not None and x_nom is not None and k is not None:
                    u = u + alpha * k[t] + matvec(K[t], x - x_nom[t])
                u = torch.maximum(torch.minimum(u, hi[t]), lo[t])
                x = dynamics(x, u)
                if not isinstance(x, torch.Tensor) or x.shape != x_start.shape:
                    got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
                    raise ValueError(
                        f"dynamics must map (N, n), (N, m) to (N, n) = {tuple(x_start.shape)}, "
                        f"got {got}"
                    )
                xs.append(x)
                us.append(u)
            return torch.stack(xs), torch.stack(us)

        def objective(xs: torch.Tensor, us: torch.Tensor) -> torch.Tensor:
            xx = xs[:-1]
            val = 0.5 * (xx * matvec(Qt, xx)).sum(-1) + 0.5 * (us * matvec(Rt, us)).sum(-1)
            val = val + (us * matvec(St, xx)).sum(-1) + (st * us).sum(-1) + (qt * xx).sum(-1)
            xT = xs[-1]
            val = val.sum(0) + 0.5 * (xT * matvec(QTt, xT)).sum(-1) + (qTt * xT).sum(-1)
            return val + const

        u_nom = tm(u_init, (m,), zeros_m)
        u_nom = torch.maximum(torch.minimum(u_nom, hi), lo)
        x_nom, u_nom = rollout(u_nom)
        value = objective(x_nom, u_nom)
        converged = torch.zeros(b, dtype=torch.bool, device=dev)
        iterations = 0
        bw = None
        for it in range(1, max_iter + 1):
            iterations = it
            A, B, c = linearize(dynamics, x_nom[:-1].reshape(T * b, n), u_nom.reshape(T * b, m))
            A, B, c = A.view(T, b, n, n), B.view(T, b, n, m), c.view(T, b, n)
            bw = box_ddp_backward(
                A, B, c, Qt, Rt, St, qt, st, QTt, qTt, x_nom, u_nom,
                lo if bounded else None, hi if bounded else None,
            )  # fmt: skip
            accepted = converged.clone()
            new_x, new_u, new_value = x_nom, u_nom, value
            alpha = 1.0
            for _ in range(12):  # backtracking on the true objective, per problem
                xs, us = rollout(u_nom, bw.K, x_nom, bw.k, alpha)
                val = objective(xs, us)
                ok = (val <= value + 1e-12 * value.abs()) & ~accepted
                new_x = torch.where(ok[None, :, None], xs, new_x)
                new_u = torch.where(ok[None, :, None], us, new_u)
                new_value = torch.where(ok, val, new_value)
                accepted |= ok
                if bool(accepted.all()):
                    break
                alpha *= 0.5
            change = (new_u - u_nom).abs().amax(dim=(0, 2))
            scale = 1.0 + u_nom.abs().amax(dim=(0, 2))
            x_nom, u_nom, value = new_x, new_u, new_value
            converged = converged | (change <= tol * scale)
            if bool(converged.all()):
                break
        assert bw is not None
        K_abs = bw.K
        k_abs = u_nom + bw.k - matvec(bw.K, x_nom[:-1])

    def out(t: torch.Tensor, event: tuple[int, ...]) -> torch.Tensor:
        return t.transpose(0, 1).reshape(*batch, *event)

    params = [p for p in getattr(dynamics, "parameters", lambda: [])() if p.requires_grad]
    costs = [Q, R, r, S, s, q, Q_T, r_T, q_T, u_lower, u_upper]
    needs = torch.is_grad_enabled() and (
        x0.requires_grad or bool(params) or any(t is not None and t.requires_grad for t in costs)
    )
    conv = converged.reshape(batch)
    if not needs:
        return ILQRSolution(
            out(x_nom, (T + 1, n)), out(u_nom, (T, m)), out(K_abs, (T, m, n)),
            out(k_abs, (T, m)), value.reshape(batch), iterations, conv,
        )  # fmt: skip
    # the LQR on the final linearisation, with the graph of f: the implicit gradient
    A, B, c = linearize(
        dynamics, x_nom[:-1].reshape(T * b, n), u_nom.reshape(T * b, m), create_graph=True
    )
    A = A.view(T, b, n, n).transpose(0, 1).reshape(*batch, T, n, n)
    B = B.view(T, b, n, m).transpose(0, 1).reshape(*batch, T, n, m)
    c = c.view(T, b, n).transpose(0, 1).reshape(*batch, T, n)
    sol = solve_lqr(
        A, B, Q, R, r=r, c=c, Q_T=Q_T, r_T=r_T, x0=x0, S=S, s=s, q=q, q_T=q_T,
        u_lower=u_lower, u_upper=u_upper, u_init=out(u_nom, (T, m)), max_iter=max_iter,
        tol=tol,
    )  # fmt: skip
    assert sol.x is not None and sol.u is not None and sol.cost is not None
    return ILQRSolution(sol.x, sol.u, sol.K, sol.k, sol.cost, iterations, conv)


class RecedingHorizonMPC:
    """Receding-horizon MPC with :func:`ilqr`: solve over the horizon, apply the first control.

    At every call the problem is solved from the current state, warm-started with the previous
    solution shifted by one step (its last control repeated), so that a slowly moving state needs
    few iterations. The costs are those of :func:`ilqr`, the same at every call.

    Args:
        dynamics: Differentiable batched dynamics ``f(x (N, n), u (N, m)) -> (N, n)``.
        Q: State weights ``(..., T, n, n)`` or ``(n, n)``.
        R: Control weights ``(..., T, m, m)`` or ``(m, m)``.
        horizon: The horizon ``T`` of every solve.
        max_iter: Iterations of every solve.
        tol: Tolerance of every solve (see :func:`ilqr`).
        **costs: Further keyword arguments of :func:`ilqr` (``r``, ``S``, ``s``, ``q``, ``Q_T``,
            ``r_T``, ``q_T``, ``u_lower``, ``u_upper``).

    Raises:
        TypeError: If a cost keyword is unknown.
    """

    _COSTS = ("r", "S", "s", "q", "Q_T", "r_T", "q_T", "u_lower", "u_upper")

    def __init__(
        self,
        dynamics: Dynamics,
        Q: torch.Tensor,
        R: torch.Tensor,
        *,
        horizon: int,
        max_iter: int = 50,
        tol: float | None = None,
        **costs: torch.Tensor,
    ) -> None:
        unknown = sorted(set(costs) - set(self._COSTS))
        if unknown:
            raise TypeError(f"unknown cost arguments {unknown}; expected some of {self._COSTS}")
        self.dynamics = dynamics
        self.Q, self.R = Q, R
        self.horizon = horizon
        self.max_iter = max_iter
        self.tol = tol
        self.costs = costs
        self.last: ILQRSolution | None = None

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self.last = None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The first control of the horizon solve from ``x``.

        Args:
            x: Current states ``(..., n)``.

        Returns:
            Controls ``(..., m)`` (differentiable as :func:`ilqr`'s).
        """
        u_init = None
        if self.last is not None and self.last.u.shape[:-2] == x.shape[:-1]:
            prev = self.last.u.detach()
            u_init = torch.cat([prev[..., 1:, :], prev[..., -1:, :]], dim=-2)
        sol = ilqr(
            self.dynamics, x, self.Q, self.R, horizon=self.horizon, u_init=u_init,
            max_iter=self.max_iter, tol=self.tol, **self.costs,
        )  # fmt: skip
        self.last = sol
        return sol.u[..., 0, :]
