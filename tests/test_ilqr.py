from __future__ import annotations

import pytest
import torch
from torch import nn

from torch_eioc.ilqr import RecedingHorizonMPC, ilqr, linearize
from torch_eioc.lqr import solve_lqr

DT = torch.float64


class Pendulum(nn.Module):
    """mpc.pytorch's ``PendulumDx`` (simple): state (cos θ, sin θ, θ̇), torque clamped to ±2."""

    def __init__(self, g: float = 10.0, m: float = 1.0, length: float = 1.0) -> None:
        super().__init__()
        self.params = nn.Parameter(torch.tensor([g, m, length], dtype=DT))
        self.dt = 0.05

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        g, m, length = self.params.unbind()
        u = u.clamp(-2.0, 2.0)[:, 0]
        cos_th, sin_th, dth = x.unbind(1)
        th = torch.atan2(sin_th, cos_th)
        new_dth = dth + self.dt * (3.0 * g / (2.0 * length) * sin_th + 3.0 * u / (m * length**2))
        new_th = th + new_dth * self.dt
        return torch.stack([new_th.cos(), new_th.sin(), new_dth], dim=1)


def _pendulum_problem(thetas: tuple[float, ...] = (3.0, 2.0)):
    th = torch.tensor(thetas, dtype=DT)
    x0 = torch.stack([th.cos(), th.sin(), torch.zeros_like(th)], -1)
    Q = torch.diag(torch.tensor([1.0, 1.0, 0.1], dtype=DT))
    goal = torch.tensor([1.0, 0.0, 0.0], dtype=DT)
    kw = {
        "r": goal,
        "Q_T": Q,
        "r_T": goal,
        "u_lower": torch.tensor([-2.0], dtype=DT),
        "u_upper": torch.tensor([2.0], dtype=DT),
    }
    return x0, Q, 1e-3 * torch.eye(1, dtype=DT), kw


def _linear(gen: torch.Generator, n: int = 3, m: int = 2):
    A = torch.eye(n, dtype=DT) + 0.2 * torch.randn(n, n, generator=gen, dtype=DT)
    B = torch.randn(n, m, generator=gen, dtype=DT)
    c = 0.1 * torch.randn(n, generator=gen, dtype=DT)
    return A, B, c


def test_linearize_matches_finite_differences() -> None:
    gen = torch.Generator().manual_seed(0)
    f = Pendulum()
    x = torch.randn(5, 3, generator=gen, dtype=DT)
    u = 0.5 * torch.randn(5, 1, generator=gen, dtype=DT)
    A, B, c = linearize(f, x, u)
    eps = 1e-6
    for j in range(3):
        e = torch.zeros(3, dtype=DT)
        e[j] = eps
        fd = (f(x + e, u) - f(x - e, u)) / (2 * eps)
        torch.testing.assert_close(A[:, :, j], fd.detach(), atol=1e-8, rtol=0)
    fd = (f(x, u + eps) - f(x, u - eps)) / (2 * eps)
    torch.testing.assert_close(B[:, :, 0], fd.detach(), atol=1e-8, rtol=0)
    torch.testing.assert_close(A @ x.unsqueeze(-1) + B @ u.unsqueeze(-1) + c.unsqueeze(-1),
                               f(x, u).detach().unsqueeze(-1))  # fmt: skip


@pytest.mark.parametrize("bounded", [False, True])
def test_linear_dynamics_equal_the_lqr(bounded: bool) -> None:
    gen = torch.Generator().manual_seed(1)
    A, B, c = _linear(gen)
    T = 8
    Q, R = torch.eye(3, dtype=DT), 0.5 * torch.eye(2, dtype=DT)
    x0 = torch.randn(4, 3, generator=gen, dtype=DT)
    kw = {"Q_T": 2.0 * Q, "r": 0.3 * torch.ones(3, dtype=DT)}
    if bounded:
        kw |= {
            "u_lower": torch.full((2,), -0.2, dtype=DT),
            "u_upper": torch.full((2,), 0.3, dtype=DT),
        }
    sol = ilqr(lambda x, u: x @ A.T + u @ B.T + c, x0, Q, R, horizon=T, **kw)
    ref = solve_lqr(A, B, Q, R, c=c, x0=x0, horizon=T, **kw)
    assert ref.u is not None and ref.cost is not None and bool(sol.converged.all())
    torch.testing.assert_close(sol.u, ref.u, atol=1e-10, rtol=0)
    torch.testing.assert_close(sol.cost, ref.cost, atol=1e-10, rtol=0)
    torch.testing.assert_close(sol.K, ref.K, atol=1e-8, rtol=0)


def test_linear_dynamics_gradcheck() -> None:
    """The implicit gradient is exact for affine dynamics (also in the dynamics' parameters)."""
    gen = torch.Generator().manual_seed(2)
    A, B, c = _linear(gen)
    Q, R = torch.eye(3, dtype=DT), 0.5 * torch.eye(2, dtype=DT)
    x0 = torch.randn(2, 3, generator=gen, dtype=DT)
    lo, hi = torch.full((2,), -0.25, dtype=DT), torch.full((2,), 0.25, dtype=DT)
    inputs = tuple(t.clone().requires_grad_(True) for t in (A, B, x0, Q))

    def fn(A_, B_, x0_, Q_):
        sol = ilqr(lambda x, u: x @ A_.T + u @ B_.T + c, x0_, Q_, R, horizon=5, Q_T=Q_,
                   u_lower=lo, u_upper=hi, tol=1e-12)  # fmt: skip
        return sol.u, sol.x, sol.cost

    out = fn(*inputs)
    active = (out[0] <= lo + 1e-12) | (out[0] >= hi - 1e-12)
    assert bool(active.any()) and not bool(active.all())
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)


def test_pendulum_solution_is_optimal() -> None:
    x0, Q, R, kw = _pendulum_problem()
    f = Pendulum()
    sol = ilqr(f, x0, Q, R, horizon=20, max_iter=200, tol=1e-10, **kw)
    assert bool(sol.converged.all())
    # first-order optimality of the true objective (through the true rollout): the projected
    # gradient vanishes; a perturbation within the bounds does not decrease the cost
    u = sol.u.detach().clone().requires_grad_(True)
    xs, x = [x0], x0
    for t in range(20):
        x = f(x, u[:, t])
        xs.append(x)
    traj = torch.stack(xs, 1)
    goal = kw["r"]
    cost = 0.5 * (((traj - goal) @ Q) * (traj - goal)).sum((-1, -2)) + 0.5e-3 * u.square().sum(
        (-1, -2)
    )
    torch.testing.assert_close(cost.detach(), sol.cost.detach(), atol=1e-9, rtol=0)
    (grad,) = torch.autograd.grad(cost.sum(), u)
    projected = u.detach() - (u.detach() - grad).clamp(-2.0, 2.0)
    assert float(projected.abs().max()) < 1e-5
    torch.testing.assert_close(traj.detach(), sol.x.detach(), atol=1e-9, rtol=0)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_pendulum_matches_mpc_pytorch() -> None:
    pytest.importorskip("mpc")
    from mpc import mpc as mpc_mod

    x0, Q, R, kw = _pendulum_problem()
    T, nb = 20, x0.shape[0]
    f = Pendulum()
    sol = ilqr(f, x0, Q, R, horizon=T, max_iter=200, tol=1e-10, **kw)
    C = torch.zeros(T + 1, nb, 4, 4, dtype=DT)
    C[:, :, :3, :3] = Q
    C[:T, :, 3, 3] = 1e-3
    C[T, :, 3, 3] = 1e-3
    cc = torch.zeros(T + 1, nb, 4, dtype=DT)
    cc[:, :, :3] = -(Q @ kw["r"])
    x_m, u_m, obj = mpc_mod.MPC(
        3, 1, T + 1, u_lower=-2.0, u_upper=2.0, lqr_iter=200, eps=1e-10, verbose=-1,
        exit_unconverged=False, backprop=False, n_batch=nb,
        grad_method=mpc_mod.GradMethods.AUTO_DIFF, linesearch_decay=0.5, max_linesearch_iter=12,
    )(x0, mpc_mod.QuadCost(C, cc), f)  # fmt: skip
    const = 0.5 * (kw["r"] @ Q @ kw["r"]) * (T + 1)  # mpc.pytorch's objective drops ½ rᵀ Q r
    torch.testing.assert_close(sol.cost.detach() - const, obj.detach(), atol=1e-7, rtol=0)
    torch.testing.assert_close(sol.u.detach(), u_m[:T].transpose(0, 1).detach(), atol=1e-3, rtol=0)
    torch.testing.assert_close(sol.x.detach(), x_m[: T + 1].transpose(0, 1).detach(), atol=1e-4,
                               rtol=0)  # fmt: skip


def test_receding_horizon_applies_the_first_control_of_each_solve() -> None:
    gen = torch.Generator().manual_seed(3)
    A, B, c = _linear(gen)
    Q, R = torch.eye(3, dtype=DT), 0.5 * torch.eye(2, dtype=DT)
    kw = {
        "Q_T": Q,
        "u_lower": torch.full((2,), -0.3, dtype=DT),
        "u_upper": torch.full((2,), 0.3, dtype=DT),
    }
    f = lambda x, u: x @ A.T + u @ B.T + c  # noqa: E731
    ctrl = RecedingHorizonMPC(f, Q, R, horizon=6, tol=1e-12, **kw)
    x = 2.0 * torch.randn(3, 3, generator=gen, dtype=DT)
    with torch.no_grad():
        for _ in range(4):
            u = ctrl(x)
            ref = solve_lqr(A, B, Q, R, c=c, x0=x, horizon=6, **kw)
            assert ref.u is not None
            torch.testing.assert_close(u, ref.u[:, 0], atol=1e-9, rtol=0)
            x = f(x, u)
    # the shifted warm start: a slowly moving pendulum needs fewer iterations than a cold start
    x0, Qp, Rp, pk = _pendulum_problem((2.5,))
    pend = Pendulum()
    mpc = RecedingHorizonMPC(pend, Qp, Rp, horizon=10, tol=1e-8, **pk)
    with torch.no_grad():
        x1 = pend(x0, mpc(x0))
        mpc(x1)
        assert mpc.last is not None
        cold = ilqr(pend, x1, Qp, Rp, horizon=10, tol=1e-8, **pk)
    assert mpc.last.iterations < cold.iterations
    torch.testing.assert_close(mpc.last.u, cold.u, atol=1e-5, rtol=0)
    mpc.reset()
    assert mpc.last is None
    with pytest.raises(TypeError, match="unknown cost"):
        RecedingHorizonMPC(pend, Qp, Rp, horizon=5, cost=Qp)


def test_bad_inputs() -> None:
    x0, Q, R, kw = _pendulum_problem()
    with pytest.raises(ValueError, match="horizon"):
        ilqr(Pendulum(), x0, Q, R, horizon=0)
    with pytest.raises(ValueError, match="max_iter"):
        ilqr(Pendulum(), x0, Q, R, horizon=3, max_iter=0)
    with pytest.raises(TypeError, match="dynamics"):
        ilqr(3, x0, Q, R, horizon=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="u_lower"):
        ilqr(Pendulum(), x0, Q, R, horizon=3, u_lower=kw["u_upper"], u_upper=kw["u_lower"])
    with pytest.raises(ValueError, match="dynamics must map"):
        ilqr(lambda x, u: x[:, :2], x0, Q, R, horizon=3)
    with pytest.raises(ValueError, match="r must have shape"):
        ilqr(Pendulum(), x0, Q, R, horizon=3, r=torch.zeros(2, dtype=DT))
