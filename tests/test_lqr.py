from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import torch

from torch_eioc.lqr import FiniteHorizonLQR, LQRSolution, box_qp, solve_lqr

DT = torch.float64


def _spd(gen: torch.Generator, *shape: int, eps: float = 0.5) -> torch.Tensor:
    d = shape[-1]
    M = torch.randn(*shape, generator=gen, dtype=DT)
    return M @ M.transpose(-1, -2) / d + eps * torch.eye(d, dtype=DT)


def _problem(
    gen: torch.Generator, batch: tuple[int, ...], T: int, n: int, m: int
) -> dict[str, torch.Tensor]:
    return {
        "A": torch.eye(n, dtype=DT) + 0.3 * torch.randn(*batch, T, n, n, generator=gen, dtype=DT),
        "B": torch.randn(*batch, T, n, m, generator=gen, dtype=DT),
        "Q": _spd(gen, *batch, T, n, n),
        "R": _spd(gen, *batch, T, m, m),
        "r": torch.randn(*batch, T, n, generator=gen, dtype=DT),
        "c": 0.5 * torch.randn(*batch, T, n, generator=gen, dtype=DT),
        "Q_T": _spd(gen, *batch, n, n),
        "r_T": torch.randn(*batch, n, generator=gen, dtype=DT),
        "x0": torch.randn(*batch, n, generator=gen, dtype=DT),
    }


def _kkt_solution(pr: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Dense QP oracle: stack z = [x_0..x_T, u_0..u_{T-1}] and solve the KKT system."""
    A, B, Q, R, r, c = pr["A"], pr["B"], pr["Q"], pr["R"], pr["r"], pr["c"]
    QT, rT, x0 = pr["Q_T"], pr["r_T"], pr["x0"]
    T, n, m = B.shape
    nx, nz = (T + 1) * n, (T + 1) * n + T * m
    H = np.zeros((nz, nz))
    g = np.zeros(nz)
    for t in range(T):
        H[t * n : (t + 1) * n, t * n : (t + 1) * n] = Q[t]
        g[t * n : (t + 1) * n] = -Q[t] @ r[t]
        H[nx + t * m : nx + (t + 1) * m, nx + t * m : nx + (t + 1) * m] = R[t]
    H[T * n : nx, T * n : nx] = QT
    g[T * n : nx] = -QT @ rT
    # equality constraints: x_0 = x0; x_{t+1} - A_t x_t - B_t u_t = c_t
    nc = (T + 1) * n
    C = np.zeros((nc, nz))
    d = np.zeros(nc)
    C[:n, :n] = np.eye(n)
    d[:n] = x0
    for t in range(T):
        rows = slice((t + 1) * n, (t + 2) * n)
        C[rows, (t + 1) * n : (t + 2) * n] = np.eye(n)
        C[rows, t * n : (t + 1) * n] = -A[t]
        C[rows, nx + t * m : nx + (t + 1) * m] = -B[t]
        d[rows] = c[t]
    kkt = np.block([[H, C.T], [C, np.zeros((nc, nc))]])
    sol = np.linalg.solve(kkt, np.concatenate([-g, d]))
    z = sol[:nz]
    return z[:nx].reshape(T + 1, n), z[nx:].reshape(T, m)


def test_long_horizon_gain_matches_dare() -> None:
    gen = torch.Generator().manual_seed(0)
    n, m, T = 4, 2, 400
    A = torch.eye(n, dtype=DT) + 0.2 * torch.randn(n, n, generator=gen, dtype=DT)
    B = torch.randn(n, m, generator=gen, dtype=DT)
    Q = _spd(gen, n, n)
    R = _spd(gen, m, m)
    sol = solve_lqr(A, B, Q, R, horizon=T)
    An, Bn, Qn, Rn = (t.numpy() for t in (A, B, Q, R))
    P = scipy.linalg.solve_discrete_are(An, Bn, Qn, Rn)
    K_dare = -np.linalg.solve(Rn + Bn.T @ P @ Bn, Bn.T @ P @ An)
    torch.testing.assert_close(sol.K[0], torch.from_numpy(K_dare), atol=1e-8, rtol=0)
    torch.testing.assert_close(sol.P[0], torch.from_numpy(P), atol=1e-7, rtol=1e-9)
    torch.testing.assert_close(sol.k, torch.zeros(T, m, dtype=DT), atol=1e-12, rtol=0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_short_horizon_matches_kkt(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    T, n, m = 5, 3, 2
    pr = _problem(gen, (), T, n, m)
    sol = solve_lqr(
        pr["A"],
        pr["B"],
        pr["Q"],
        pr["R"],
        r=pr["r"],
        c=pr["c"],
        Q_T=pr["Q_T"],
        r_T=pr["r_T"],
        x0=pr["x0"],
    )
    x_kkt, u_kkt = _kkt_solution({k: v.numpy() for k, v in pr.items()})
    assert sol.x is not None and sol.u is not None
    torch.testing.assert_close(sol.u, torch.from_numpy(u_kkt), atol=1e-9, rtol=0)
    torch.testing.assert_close(sol.x, torch.from_numpy(x_kkt), atol=1e-9, rtol=0)
    # the feedback law itself (not only the rollout) gives the first control
    torch.testing.assert_close(
        sol.K[0] @ pr["x0"] + sol.k[0], torch.from_numpy(u_kkt[0]), atol=1e-9, rtol=0
    )


def test_cost_to_go_matches_brute_force_objective() -> None:
    # V_0(x0) + const: the optimal objective difference between two initial states
    gen = torch.Generator().manual_seed(4)
    T, n, m = 4, 3, 2
    pr = _problem(gen, (), T, n, m)
    x0s = torch.randn(2, n, generator=gen, dtype=DT)

    def objective(x: np.ndarray, u: np.ndarray) -> float:
        val = 0.0
        for t in range(T):
            e = x[t] - pr["r"][t].numpy()
            val += 0.5 * e @ pr["Q"][t].numpy() @ e + 0.5 * u[t] @ pr["R"][t].numpy() @ u[t]
        e = x[T] - pr["r_T"].numpy()
        return float(val + 0.5 * e @ pr["Q_T"].numpy() @ e)

    objs = []
    for x0 in x0s:
        prn = {k: v.numpy() for k, v in pr.items()} | {"x0": x0.numpy()}
        objs.append(objective(*_kkt_solution(prn)))
    sol = solve_lqr(
        pr["A"], pr["B"], pr["Q"], pr["R"], r=pr["r"], c=pr["c"], Q_T=pr["Q_T"], r_T=pr["r_T"]
    )
    V = [0.5 * x @ sol.P[0] @ x + sol.p[0] @ x for x in x0s]
    torch.testing.assert_close(
        V[1] - V[0], torch.tensor(objs[1] - objs[0], dtype=DT), atol=1e-9, rtol=0
    )


def test_matches_mpc_pytorch() -> None:
    pytest.importorskip("mpc")
    from mpc import mpc as mpc_mod

    gen = torch.Generator().manual_seed(5)
    T, n, m, nb = 5, 3, 2, 2
    pr = _problem(gen, (nb,), T, n, m)
    # mpc.pytorch: T+1 steps of tau = (x, u), cost ½ τᵀCτ + cᵀτ, x_{t+1} = F τ_t + f
    C = torch.zeros(T + 1, nb, n + m, n + m, dtype=DT)
    cc = torch.zeros(T + 1, nb, n + m, dtype=DT)
    Q = pr["Q"].transpose(0, 1)
    C[:T, :, :n, :n] = Q
    C[:T, :, n:, n:] = pr["R"].transpose(0, 1)
    C[T, :, :n, :n] = pr["Q_T"]
    C[T, :, n:, n:] = pr["R"][:, -1]
    cc[:T, :, :n] = -(Q @ pr["r"].transpose(0, 1).unsqueeze(-1)).squeeze(-1)
    cc[T, :, :n] = -(pr["Q_T"] @ pr["r_T"].unsqueeze(-1)).squeeze(-1)
    F = torch.cat([pr["A"], pr["B"]], dim=-1).transpose(0, 1)
    f = pr["c"].transpose(0, 1)
    x_m, u_m, _ = mpc_mod.MPC(n, m, T + 1, lqr_iter=1, backprop=False, exit_unconverged=False)(
        pr["x0"], mpc_mod.QuadCost(C, cc), mpc_mod.LinDx(F, f)
    )
    sol = solve_lqr(**pr)
    assert sol.x is not None and sol.u is not None
    torch.testing.assert_close(sol.u, u_m[:T].transpose(0, 1), atol=1e-6, rtol=0)
    torch.testing.assert_close(sol.x, x_m.transpose(0, 1), atol=1e-6, rtol=0)


def test_gradcheck() -> None:
    gen = torch.Generator().manual_seed(6)
    T, n, m = 4, 3, 2
    pr = _problem(gen, (), T, n, m)
    names = ["Q", "R", "A", "B", "r", "x0"]
    inputs = tuple(pr[k].clone().requires_grad_(True) for k in names)

    def fn(*args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        kw = dict(zip(names, args, strict=True))
        sol = solve_lqr(
            kw["A"],
            kw["B"],
            kw["Q"],
            kw["R"],
            r=kw["r"],
            c=pr["c"],
            Q_T=pr["Q_T"],
            r_T=pr["r_T"],
            x0=kw["x0"],
        )
        assert sol.x is not None and sol.u is not None
        return sol.K, sol.k, sol.P, sol.p, sol.x, sol.u

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("batch", [(), (1,), (3, 4)])
def test_batched_equals_looped(batch: tuple[int, ...]) -> None:
    gen = torch.Generator().manual_seed(7)
    T, n, m = 6, 3, 2
    pr = _problem(gen, batch, T, n, m)
    sol = solve_lqr(**pr)
    for idx in np.ndindex(*batch):
        one = solve_lqr(**{k: v[idx] for k, v in pr.items()})
        for full, single in zip(sol, one, strict=True):
            assert full is not None and single is not None
            torch.testing.assert_close(full[idx], single, atol=1e-12, rtol=1e-12)
    assert sol.K.shape == (*batch, T, m, n)
    assert sol.k.shape == (*batch, T, m)
    assert sol.P.shape == (*batch, T + 1, n, n)
    assert sol.p.shape == (*batch, T + 1, n)
    assert sol.x is not None and sol.x.shape == (*batch, T + 1, n)
    assert sol.u is not None and sol.u.shape == (*batch, T, m)


def test_time_invariant_arguments_broadcast() -> None:
    gen = torch.Generator().manual_seed(8)
    T, n, m = 5, 3, 2
    pr = _problem(gen, (), T, n, m)
    A, B, Q, R = pr["A"][0], pr["B"][0], pr["Q"][0], pr["R"][0]
    x0 = torch.randn(2, n, generator=gen, dtype=DT)  # batch only on x0
    sol = solve_lqr(A, B, Q, R, r=pr["r"], x0=x0)
    ref = solve_lqr(
        A.expand(T, n, n),
        B.expand(T, n, m),
        Q.expand(T, n, n),
        R.expand(T, m, m),
        r=pr["r"],
        c=torch.zeros(T, n, dtype=DT),
        x0=x0,
    )
    for a, b in zip(sol, ref, strict=True):
        assert a is not None and b is not None
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert sol.K.shape == (2, T, m, n)
    layer = FiniteHorizonLQR(horizon=T)
    out = layer(A, B, Q, R, x0=x0)
    assert isinstance(out, LQRSolution) and out.K.shape == (2, T, m, n)
    assert sol.x is not None and out.x is not None


def test_float32_and_no_rollout() -> None:
    gen = torch.Generator().manual_seed(9)
    pr = {k: v.float() for k, v in _problem(gen, (2,), 4, 3, 2).items()}
    sol = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"])
    assert sol.x is None and sol.u is None
    assert sol.K.dtype == torch.float32
    ref = solve_lqr(*(pr[k].double() for k in ("A", "B", "Q", "R")))
    torch.testing.assert_close(sol.K, ref.K.float(), atol=1e-4, rtol=1e-4)


def test_bad_inputs() -> None:
    gen = torch.Generator().manual_seed(10)
    pr = _problem(gen, (), 4, 3, 2)
    A, B, Q, R = pr["A"], pr["B"], pr["Q"], pr["R"]
    R_bad = R.clone()
    R_bad[1] = -torch.eye(2, dtype=DT)
    with pytest.raises(ValueError, match="R must be positive definite"):
        solve_lqr(A, B, Q, R_bad)
    with pytest.raises(ValueError, match=r"^B must have shape"):
        solve_lqr(A, B[..., :2, :], Q, R)
    with pytest.raises(ValueError, match=r"^Q must have shape"):
        solve_lqr(A, B, Q[..., :2], R)
    with pytest.raises(ValueError, match=r"^R must have shape"):
        solve_lqr(A, B, Q, R[..., :1, :1])
    with pytest.raises(ValueError, match=r"^r must have shape"):
        solve_lqr(A, B, Q, R, r=torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ValueError, match=r"^x0 must have shape"):
        solve_lqr(A, B, Q, R, x0=torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match="horizons"):
        solve_lqr(A, B[:3], Q, R)
    with pytest.raises(ValueError, match="horizon"):
        solve_lqr(A[0], B[0], Q[0], R[0])
    with pytest.raises(ValueError, match="batch shapes"):
        solve_lqr(A.expand(2, 4, 3, 3), B, Q, R, x0=torch.zeros(3, 3, dtype=DT))
    with pytest.raises(ValueError, match="positive semidefinite"):
        solve_lqr(A, B, -10.0 * Q, R, Q_T=-10.0 * pr["Q_T"])
    # the dtype rule: the promoted floating dtype of the arguments
    mixed = solve_lqr(A, B, Q.float(), R)
    assert mixed.K.dtype == DT
    torch.testing.assert_close(mixed.K, solve_lqr(A, B, Q.float().to(DT), R).K)
    with pytest.raises(TypeError, match=r"^Q must be a real tensor"):
        solve_lqr(A, B, Q.to(torch.complex128), R)


_NAMES = ("A", "B", "Q", "R", "r", "c", "Q_T", "r_T", "x0")


def _solve(kw: dict[str, torch.Tensor], backward: str) -> LQRSolution:
    return solve_lqr(
        kw["A"],
        kw["B"],
        kw["Q"],
        kw["R"],
        r=kw["r"],
        c=kw["c"],
        Q_T=kw["Q_T"],
        r_T=kw["r_T"],
        x0=kw["x0"],
        backward=backward,  # type: ignore[arg-type]
    )


@pytest.mark.parametrize("batch", [(), (2,)])
def test_analytic_backward_gradcheck(batch: tuple[int, ...]) -> None:
    # batch () has dynamics shared by the batch (one mm per step), (2,) batched dynamics
    gen = torch.Generator().manual_seed(11)
    T, n, m = 3, 3, 2
    pr = _problem(gen, batch, T, n, m)
    inputs = tuple(pr[k].clone().requires_grad_(True) for k in _NAMES)

    def fn(*args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sol = _solve(dict(zip(_NAMES, args, strict=True)), "analytic")
        assert sol.x is not None and sol.u is not None
        return sol.x, sol.u

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_autograd_backward_gradcheck() -> None:
    gen = torch.Generator().manual_seed(12)
    T, n, m = 3, 2, 1
    pr = _problem(gen, (2,), T, n, m)
    inputs = tuple(pr[k].clone().requires_grad_(True) for k in _NAMES)

    def fn(*args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        sol = _solve(dict(zip(_NAMES, args, strict=True)), "autograd")
        assert sol.x is not None and sol.u is not None
        return sol.K, sol.k, sol.P, sol.p, sol.x, sol.u

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def _grads(
    kw: dict[str, torch.Tensor], backward: str, weights: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, ...]:
    leaves = {k: v.clone().requires_grad_(True) for k, v in kw.items()}
    sol = _solve(leaves, backward)
    loss = sum((getattr(sol, k) * w).sum() for k, w in weights.items())
    assert isinstance(loss, torch.Tensor)
    return torch.autograd.grad(loss, [leaves[k] for k in _NAMES])


def _broadcast_problem(gen: torch.Generator, T: int, n: int, m: int) -> dict[str, torch.Tensor]:
    """Mixed batch shapes, time-invariant and expanded arguments; x0 adds a batch dim."""
    pr = _problem(gen, (3, 1), T, n, m)
    return {
        "A": pr["A"],  # (3, 1, T, n, n)
        "B": pr["B"][0, 0],  # (T, n, m)
        "Q": pr["Q"][:, :, :1].expand(3, 1, T, n, n),  # expanded time axis
        "R": pr["R"][0, 0, 0],  # (m, m)
        "r": torch.randn(4, T, n, generator=gen, dtype=DT),
        "c": pr["c"][0, 0, 0],  # (n,)
        "Q_T": pr["Q_T"][0, 0],  # (n, n)
        "r_T": pr["r_T"],  # (3, 1, n)
        "x0": torch.randn(2, 3, 4, n, generator=gen, dtype=DT),
    }


def _shared_dynamics_problem(
    gen: torch.Generator, nb: int, T: int, n: int, m: int
) -> dict[str, torch.Tensor]:
    """Dynamics shared by the batch (time-varying A, time-invariant B), batched costs."""
    pr = _problem(gen, (nb,), T, n, m)
    return pr | {"A": pr["A"][0], "B": pr["B"][0, 0], "c": pr["c"][0], "r_T": pr["r_T"][0]}


@pytest.mark.parametrize("case", ["dense", "broadcast", "shared_dynamics"])
def test_analytic_equals_autograd(case: str) -> None:
    gen = torch.Generator().manual_seed(13)
    T, n, m = 6, 4, 2
    if case == "dense":
        kw = _problem(gen, (5,), T, n, m)
    elif case == "shared_dynamics":
        kw = _shared_dynamics_problem(gen, 5, T, n, m)
    else:
        kw = _broadcast_problem(gen, T, n, m)
    batch = torch.broadcast_shapes(kw["x0"].shape[:-1], kw["A"].shape[:-3], kw["r"].shape[:-2])
    weights = {
        "x": torch.randn(*batch, T + 1, n, generator=gen, dtype=DT),
        "u": torch.randn(*batch, T, m, generator=gen, dtype=DT),
    }
    for name, a, b in zip(
        _NAMES, _grads(kw, "analytic", weights), _grads(kw, "autograd", weights), strict=True
    ):
        assert a.shape == kw[name].shape, name
        torch.testing.assert_close(a, b, atol=1e-9, rtol=0, msg=name)


def test_analytic_backward_through_gains_and_cost_to_go() -> None:
    gen = torch.Generator().manual_seed(14)
    T, n, m = 5, 3, 2
    kw = _broadcast_problem(gen, T, n, m)
    sol = _solve(kw, "autograd")
    weights = {
        name: torch.randn(getattr(sol, name).shape, generator=gen, dtype=DT)
        for name in ("K", "k", "P", "p", "u")
    }
    for name, a, b in zip(
        _NAMES, _grads(kw, "analytic", weights), _grads(kw, "autograd", weights), strict=True
    ):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=0, msg=name)


def test_expanded_arguments_match_materialised() -> None:
    gen = torch.Generator().manual_seed(15)
    T, n, m, nb = 5, 3, 2, 4
    pr = _problem(gen, (), T, n, m)
    x0 = torch.randn(nb, n, generator=gen, dtype=DT)
    weights = torch.randn(nb, T, m, generator=gen, dtype=DT)
    results = []
    for materialise in (False, True):
        leaves = [pr[k][0].clone().requires_grad_(True) for k in ("A", "B", "Q", "R")]
        mats = [t.expand(nb, T, *t.shape) for t in leaves]
        if materialise:
            mats = [t.clone() for t in mats]
        sol = solve_lqr(*mats, Q_T=pr["Q_T"], r_T=pr["r_T"], x0=x0)
        assert sol.u is not None
        grads = torch.autograd.grad((sol.u * weights).sum(), leaves)
        results.append((sol, grads))
    (sol_e, g_e), (sol_m, g_m) = results
    for a, b in zip(sol_e, sol_m, strict=True):
        assert a is not None and b is not None
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    for a, b in zip(g_e, g_m, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)


def test_expanded_leaf_gets_per_entry_gradients() -> None:
    gen = torch.Generator().manual_seed(19)
    T, n, m, nb = 4, 3, 2, 3
    pr = _problem(gen, (), T, n, m)
    x0 = torch.randn(nb, n, generator=gen, dtype=DT)
    grads = []
    for materialise in (False, True):
        R = pr["R"][0].expand(nb, T, m, m)
        R = (R.clone() if materialise else R).requires_grad_(True)
        sol = solve_lqr(pr["A"], pr["B"], pr["Q"], R, Q_T=pr["Q_T"], x0=x0)
        assert sol.u is not None
        (g,) = torch.autograd.grad(sol.u.square().sum(), R)
        grads.append(g)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-12, rtol=0)


def test_cost_to_go_symmetric_and_higher_order_gradients() -> None:
    gen = torch.Generator().manual_seed(16)
    T, n, m = 50, 4, 2
    pr = _problem(gen, (2,), T, n, m)
    sol = solve_lqr(**pr)
    torch.testing.assert_close(sol.P, sol.P.transpose(-1, -2), atol=1e-10, rtol=1e-12)
    x0 = pr["x0"].clone().requires_grad_(True)
    kw = pr | {"x0": x0}
    # the analytic backward is first-order only ...
    out = _solve(kw, "analytic")
    assert out.u is not None
    (g,) = torch.autograd.grad(out.u.square().sum(), x0, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(g.sum(), x0)
    # ... autograd gives second derivatives: u is affine in x0, so differences of the
    # (analytic) gradient at unit steps are exact Hessian columns
    out = _solve(kw, "autograd")
    assert out.u is not None
    (g,) = torch.autograd.grad(out.u.square().sum(), x0, create_graph=True)
    (h,) = torch.autograd.grad(g[:, 0].sum(), x0)
    fd = []
    for j in range(n):
        x1 = (pr["x0"] + torch.eye(n, dtype=DT)[j]).requires_grad_(True)
        u1 = _solve(pr | {"x0": x1}, "analytic").u
        assert u1 is not None
        (g1,) = torch.autograd.grad(u1.square().sum(), x1)
        fd.append((g1 - g.detach())[:, 0])
    torch.testing.assert_close(h, torch.stack(fd, dim=-1), atol=1e-9, rtol=1e-9)


def test_bad_backward_option() -> None:
    gen = torch.Generator().manual_seed(17)
    pr = _problem(gen, (), 3, 2, 1)
    with pytest.raises(ValueError, match="backward must be one of"):
        _solve(pr, "adjoint")
    with pytest.raises(ValueError, match="backward must be one of"):
        FiniteHorizonLQR(backward="adjoint")  # type: ignore[arg-type]


def test_shared_dynamics_with_batched_costs_match_kkt() -> None:
    gen = torch.Generator().manual_seed(18)
    T, n, m, nb = 5, 3, 2, 3
    pr = _shared_dynamics_problem(gen, nb, T, n, m)
    sol = solve_lqr(**pr)
    assert sol.x is not None and sol.u is not None
    for i in range(nb):
        one = {k: (v[i] if k in ("Q", "R", "r", "Q_T", "x0") else v) for k, v in pr.items()}
        one["B"] = one["B"].expand(T, n, m)
        x_kkt, u_kkt = _kkt_solution({k: v.numpy() for k, v in one.items()})
        torch.testing.assert_close(sol.u[i], torch.from_numpy(u_kkt), atol=1e-9, rtol=0)
        torch.testing.assert_close(sol.x[i], torch.from_numpy(x_kkt), atol=1e-9, rtol=0)


# ---------------------------------------------------------------------- cross terms, bounds, cost
def _general(gen: torch.Generator, batch: tuple[int, ...], T: int, n: int, m: int):
    """A problem with cross terms ``uᵀ S x`` and linear terms, jointly convex stage costs."""
    pr = _problem(gen, batch, T, n, m)
    joint = _spd(gen, *batch, T, n + m, n + m)  # [[Q, Sᵀ], [S, R]] positive definite
    pr["Q"], pr["R"] = joint[..., :n, :n], joint[..., n:, n:]
    pr["S"] = joint[..., n:, :n]
    pr["s"] = torch.randn(*batch, T, m, generator=gen, dtype=DT)
    pr["q"] = torch.randn(*batch, T, n, generator=gen, dtype=DT)
    pr["q_T"] = torch.randn(*batch, n, generator=gen, dtype=DT)
    return pr


def _objective(pr: dict[str, np.ndarray], x: np.ndarray, u: np.ndarray) -> float:
    """The objective of solve_lqr evaluated directly (numpy)."""
    T = u.shape[0]
    val = 0.0
    for t in range(T):
        dx = x[t] - pr["r"][t]
        val += 0.5 * dx @ pr["Q"][t] @ dx + 0.5 * u[t] @ pr["R"][t] @ u[t]
        val += u[t] @ pr["S"][t] @ x[t] + pr["s"][t] @ u[t] + pr["q"][t] @ x[t]
    dT = x[T] - pr["r_T"]
    return float(val + 0.5 * dT @ pr["Q_T"] @ dT + pr["q_T"] @ x[T])


def _dense_qp(pr: dict[str, np.ndarray]):
    """The problem over z = [x_0..x_T, u_0..u_{T-1}]: ½ zᵀ H z + gᵀ z, C z = d (numpy)."""
    A, B, Q, R, S = pr["A"], pr["B"], pr["Q"], pr["R"], pr["S"]
    T, n, m = B.shape
    nx, nz = (T + 1) * n, (T + 1) * n + T * m
    H, g = np.zeros((nz, nz)), np.zeros(nz)
    for t in range(T):
        xs, us = slice(t * n, (t + 1) * n), slice(nx + t * m, nx + (t + 1) * m)
        H[xs, xs] = Q[t]
        H[us, us] = R[t]
        H[us, xs] = S[t]
        H[xs, us] = S[t].T
        g[xs] = -Q[t] @ pr["r"][t] + pr["q"][t]
        g[us] = pr["s"][t]
    H[T * n : nx, T * n : nx] = pr["Q_T"]
    g[T * n : nx] = -pr["Q_T"] @ pr["r_T"] + pr["q_T"]
    C, d = np.zeros(((T + 1) * n, nz)), np.zeros((T + 1) * n)
    C[:n, :n], d[:n] = np.eye(n), pr["x0"]
    for t in range(T):
        rows = slice((t + 1) * n, (t + 2) * n)
        C[rows, (t + 1) * n : (t + 2) * n] = np.eye(n)
        C[rows, t * n : (t + 1) * n] = -A[t]
        C[rows, nx + t * m : nx + (t + 1) * m] = -B[t]
        d[rows] = pr["c"][t]
    return H, g, C, d, nx


def _kwargs(pr: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v for k, v in pr.items() if k not in ("A", "B", "Q", "R")}


@pytest.mark.parametrize("seed", [11, 12])
def test_cross_and_linear_terms_match_kkt(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    T, n, m = 5, 3, 2
    pr = _general(gen, (), T, n, m)
    sol = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **_kwargs(pr))
    prn = {k: v.numpy() for k, v in pr.items()}
    H, g, C, d, nx = _dense_qp(prn)
    nc = C.shape[0]
    z = np.linalg.solve(np.block([[H, C.T], [C, np.zeros((nc, nc))]]), np.concatenate([-g, d]))
    x_kkt, u_kkt = z[:nx].reshape(T + 1, n), z[nx : H.shape[0]].reshape(T, m)
    assert sol.x is not None and sol.u is not None and sol.cost is not None
    torch.testing.assert_close(sol.u, torch.from_numpy(u_kkt), atol=1e-9, rtol=0)
    torch.testing.assert_close(sol.x, torch.from_numpy(x_kkt), atol=1e-9, rtol=0)
    torch.testing.assert_close(sol.K[0] @ pr["x0"] + sol.k[0], sol.u[0], atol=1e-10, rtol=0)
    ref_cost = torch.tensor(_objective(prn, x_kkt, u_kkt), dtype=DT)
    torch.testing.assert_close(sol.cost, ref_cost, atol=1e-9, rtol=0)


def test_cost_of_plain_tracking_problem() -> None:
    gen = torch.Generator().manual_seed(13)
    T, n, m = 4, 3, 2
    pr = _problem(gen, (2,), T, n, m)
    sol = solve_lqr(**pr)
    assert sol.x is not None and sol.u is not None and sol.cost is not None
    for i in range(2):
        prn = {k: v[i].numpy() for k, v in pr.items()}
        prn |= {"S": np.zeros((T, m, n)), "s": np.zeros((T, m)), "q": np.zeros((T, n))}
        prn["q_T"] = np.zeros(n)
        ref = _objective(prn, sol.x[i].numpy(), sol.u[i].numpy())
        assert abs(float(sol.cost[i]) - ref) < 1e-10


def test_cross_terms_gradcheck() -> None:
    gen = torch.Generator().manual_seed(14)
    T, n, m = 3, 3, 2
    pr = _general(gen, (), T, n, m)
    names = ["A", "B", "Q", "R", "S", "s", "q", "q_T", "x0"]
    inputs = tuple(pr[k].clone().requires_grad_(True) for k in names)

    def fn(*args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        kw = dict(zip(names, args, strict=True))
        rest = {k: v for k, v in pr.items() if k not in kw}
        sol = solve_lqr(kw.pop("A"), kw.pop("B"), kw.pop("Q"), kw.pop("R"), **kw, **rest)
        assert sol.x is not None and sol.u is not None and sol.cost is not None
        return sol.K, sol.k, sol.x, sol.u, sol.cost

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


def _box_problem(seed: int, batch: tuple[int, ...] = (), T: int = 5, n: int = 3, m: int = 2):
    gen = torch.Generator().manual_seed(seed)
    pr = _general(gen, batch, T, n, m)
    pr["u_lower"] = -0.3 - 0.2 * torch.rand(*batch, T, m, generator=gen, dtype=DT)
    pr["u_upper"] = 0.2 + 0.2 * torch.rand(*batch, T, m, generator=gen, dtype=DT)
    return pr


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_box_constrained_matches_scipy_qp(seed: int) -> None:
    pr = _box_problem(seed)
    sol = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **_kwargs(pr))
    prn = {k: v.numpy() for k, v in pr.items()}
    H, g, C, d, nx = _dense_qp(prn)
    T, m = prn["u_lower"].shape
    # eliminate the states: [x; u] = N u + z0 with x = Cx⁻¹ (d - Cu u), then a box QP in u
    cx, cu = C[:, :nx], C[:, nx:]
    N = np.vstack([-np.linalg.solve(cx, cu), np.eye(T * m)])
    z0 = np.concatenate([np.linalg.solve(cx, d), np.zeros(T * m)])
    hu, gu = N.T @ H @ N, N.T @ (H @ z0 + g)
    res = scipy.optimize.minimize(
        lambda v: 0.5 * v @ hu @ v + gu @ v,
        np.zeros(T * m),
        jac=lambda v: hu @ v + gu,
        bounds=list(zip(prn["u_lower"].ravel(), prn["u_upper"].ravel(), strict=True)),
        method="L-BFGS-B",
        options={"ftol": 1e-16, "gtol": 1e-13, "maxiter": 10000},
    )
    res.x = N @ res.x + z0
    assert res.success
    u_ref = torch.from_numpy(res.x[nx:].reshape(T, m))
    assert sol.u is not None and sol.cost is not None
    active = (sol.u <= pr["u_lower"] + 1e-12) | (sol.u >= pr["u_upper"] - 1e-12)
    assert bool(active.any()) and not bool(active.all())  # the bounds matter here
    torch.testing.assert_close(sol.u, u_ref, atol=1e-6, rtol=0)
    assert float(sol.cost) <= _objective(prn, res.x[:nx].reshape(-1, prn["x0"].shape[0]),
                                         res.x[nx:].reshape(T, m)) + 1e-9  # fmt: skip
    assert bool((sol.u >= pr["u_lower"] - 1e-12).all() and (sol.u <= pr["u_upper"] + 1e-12).all())


def test_box_constrained_batched_equals_looped_and_wide_bounds_are_inactive() -> None:
    pr = _box_problem(24, batch=(3,))
    sol = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **_kwargs(pr))
    assert sol.u is not None
    for i in range(3):
        one = {k: v[i] for k, v in pr.items()}
        single = solve_lqr(one["A"], one["B"], one["Q"], one["R"], **_kwargs(one))
        assert single.u is not None
        torch.testing.assert_close(sol.u[i], single.u, atol=1e-12, rtol=0)
    wide = dict(pr, u_lower=pr["u_lower"] - 100.0, u_upper=pr["u_upper"] + 100.0)
    free = {k: v for k, v in pr.items() if k not in ("u_lower", "u_upper")}
    a = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **_kwargs(wide))
    b = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **_kwargs(free))
    torch.testing.assert_close(a.u, b.u, atol=1e-12, rtol=0)
    torch.testing.assert_close(a.K, b.K, atol=1e-12, rtol=0)
    # a warm start at the solution gives the same solution
    warm = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], u_init=sol.u, **_kwargs(pr))
    torch.testing.assert_close(warm.u, sol.u, atol=1e-12, rtol=0)


def test_box_constrained_gradcheck() -> None:
    pr = _box_problem(25, T=3)
    names = ["A", "B", "R", "S", "q", "x0", "u_lower", "u_upper"]
    inputs = tuple(pr[k].clone().requires_grad_(True) for k in names)
    sol = solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **_kwargs(pr))
    assert sol.u is not None
    active = (sol.u <= pr["u_lower"] + 1e-12) | (sol.u >= pr["u_upper"] - 1e-12)
    assert bool(active.any()) and not bool(active.all())

    def fn(*args: torch.Tensor) -> tuple[torch.Tensor, ...]:
        kw = {**pr, **dict(zip(names, args, strict=True))}
        out = solve_lqr(kw.pop("A"), kw.pop("B"), kw.pop("Q"), kw.pop("R"), **kw)
        assert out.u is not None and out.cost is not None
        return out.u, out.cost

    # random directions (fast mode): each check is a full finite-difference comparison
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)


@pytest.mark.filterwarnings("ignore::UserWarning")  # mpc.pytorch uses deprecated torch.lu
def test_box_constrained_matches_mpc_pytorch() -> None:
    pytest.importorskip("mpc")
    from mpc import mpc as mpc_mod

    nb, T, n, m = 2, 6, 3, 2
    gen = torch.Generator().manual_seed(26)
    pr = _problem(gen, (nb,), T, n, m)
    lo, hi = -0.25, 0.25
    C = torch.zeros(T + 1, nb, n + m, n + m, dtype=DT)
    cc = torch.zeros(T + 1, nb, n + m, dtype=DT)
    Qtm = pr["Q"].transpose(0, 1)
    C[:T, :, :n, :n] = Qtm
    C[:T, :, n:, n:] = pr["R"].transpose(0, 1)
    C[T, :, :n, :n] = pr["Q_T"]
    C[T, :, n:, n:] = torch.eye(m, dtype=DT)  # the extra last control: free, unpenalised cost-wise
    cc[:T, :, :n] = -(Qtm @ pr["r"].transpose(0, 1).unsqueeze(-1)).squeeze(-1)
    cc[T, :, :n] = -(pr["Q_T"] @ pr["r_T"].unsqueeze(-1)).squeeze(-1)
    F = torch.cat([pr["A"], pr["B"]], dim=-1).transpose(0, 1)
    _, u_m, _ = mpc_mod.MPC(
        n, m, T + 1, u_lower=lo, u_upper=hi, lqr_iter=100, eps=1e-10, backprop=False,
        exit_unconverged=False, verbose=-1, n_batch=nb,
    )(pr["x0"], mpc_mod.QuadCost(C, cc), mpc_mod.LinDx(F, pr["c"].transpose(0, 1)))  # fmt: skip
    sol = solve_lqr(
        **pr, u_lower=torch.full((m,), lo, dtype=DT), u_upper=torch.full((m,), hi, dtype=DT)
    )
    assert sol.u is not None
    torch.testing.assert_close(sol.u, u_m[:T].transpose(0, 1), atol=1e-6, rtol=0)


@pytest.mark.parametrize("batch", [(), (4,)])
def test_box_qp_matches_scipy_and_gradcheck(batch: tuple[int, ...]) -> None:
    gen = torch.Generator().manual_seed(27)
    m = 4
    H = _spd(gen, *batch, m, m)
    g = 2.0 * torch.randn(*batch, m, generator=gen, dtype=DT)
    lower = -0.5 * torch.rand(*batch, m, generator=gen, dtype=DT)
    upper = 0.5 * torch.rand(*batch, m, generator=gen, dtype=DT)
    out = box_qp(H, g, lower, upper)
    assert bool(out.converged.all())
    for idx in np.ndindex(*batch):
        h, gg = H[idx].numpy(), g[idx].numpy()
        res = scipy.optimize.minimize(
            lambda z, h=h, gg=gg: 0.5 * z @ h @ z + gg @ z,
            np.zeros(m),
            jac=lambda z, h=h, gg=gg: h @ z + gg,
            bounds=list(zip(lower[idx].numpy(), upper[idx].numpy(), strict=True)),
            method="L-BFGS-B",
            options={"ftol": 1e-15, "gtol": 1e-12},
        )
        torch.testing.assert_close(out.x[idx], torch.from_numpy(res.x), atol=1e-7, rtol=0)
    inputs = tuple(t.clone().requires_grad_(True) for t in (H, g, lower, upper))
    assert torch.autograd.gradcheck(lambda *a: box_qp(*a).x, inputs, eps=1e-6, atol=1e-6)


def test_bounded_bad_inputs() -> None:
    gen = torch.Generator().manual_seed(28)
    pr = _box_problem(28)
    kw = _kwargs(pr)
    with pytest.raises(ValueError, match="x0"):
        solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **{k: v for k, v in kw.items() if k != "x0"})
    with pytest.raises(ValueError, match="u_lower"):
        solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **dict(kw, u_lower=pr["u_upper"] + 1.0))
    with pytest.raises(ValueError, match="S must have shape"):
        solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], **dict(kw, S=pr["S"][..., :1]))
    with pytest.raises(ValueError, match="max_iter"):
        solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], max_iter=0, **kw)
    with pytest.raises(ValueError, match="tol must be"):
        solve_lqr(pr["A"], pr["B"], pr["Q"], pr["R"], tol=-1e-3, **kw)
    with pytest.raises(ValueError, match="tol must be"):
        box_qp(_spd(gen, 2, 2), torch.zeros(2, dtype=DT), -torch.ones(2, dtype=DT),
               torch.ones(2, dtype=DT), tol=float("nan"))  # fmt: skip
    with pytest.raises(ValueError, match="lower"):
        box_qp(_spd(gen, 2, 2), torch.zeros(2, dtype=DT), torch.ones(2, dtype=DT),
               torch.zeros(2, dtype=DT))  # fmt: skip
