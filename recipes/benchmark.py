"""Speed benchmarks with peers measured in the same run; prints a Markdown table of medians.

Run with ``make benchmark`` (or ``python -m recipes.benchmark [--quick] [--threads N]
[--only SECTION ...]``, sections as in :data:`SECTIONS`).
Rows:

- learner fit on the pendulum set of section 6.1 (150 trajectories x 100 steps, σ = 0.02),
  M = 75 members, max_depth 3, min_leaf 5, float32: without EM, with 5 EM iterations (MaxEnt and
  exact passive-dynamics likelihood), beside scikit-learn's ``GaussianMixture`` with as many
  components (same data, 5 EM iterations);
- ``J*`` on the 51 x 51 grid;
- fit time against the number of state pairs (10^3 ... 10^6) and its log-log slope;
- the LQR layer against mpc.pytorch's LQR (batch 256, T = 100, n = 4, m = 2, float64),
  forward and forward + backward, with the max abs difference of the controls;
- the LQR layer against PyPose's LQR (optional: ``pip install --no-deps pypose``) on the same
  problem;
- the box-constrained LQR (batch 64, T = 50, |u| <= 0.5) against mpc.pytorch's MPC on the same
  linear problem, with the agreement of the controls;
- a receding-horizon iLQR swing-up of 8 pendulums (T = 20, |u| <= 2, 60 steps) against
  mpc.pytorch's MPC (both warm-started with the shifted previous solution), with the agreement
  of the closed-loop trajectories;
- the policy step (belief update + LQ control), S = 3, K = 240, D = 18, Du = 7: one environment
  (median and p99) and 1,024 environments, each also in dispatch floors (the best timing of a
  4-element add, measured in the same run) with the thread count, and the number of torch calls
  one step dispatches (machine-independent); for the default step, the unfused step it
  replaced and (not with ``--quick``) the compiled step (``compile_step=True``);
- the kinematic arm (iiwa7, float32): FK, FK + Jacobian and one DLS step for 1 and 1,024 arms,
  in dispatch floors (:func:`dispatch_floor`, the same definition as the policy rows, measured
  in the same run) and against pytorch-kinematics' own ``forward_kinematics`` /
  ``jacobian(..., locations=tool, ret_eef_pose=True)``; and the arm policy step (FK feature
  map + phase, belief update + LQ control, DLS IK action map), S = 2, K = 240, D = 3, one
  environment (median and p99).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import cast

import torch

from recipes._report import dispatch_floor
from torch_eioc import EIOCConfig, EnsembleIOC, solve_lqr
from torch_eioc.policy import EIOCPolicy

Row = tuple[str, str, str, str]
SECTIONS = ("fit", "scaling", "lqr", "lqr_box", "mpc_pendulum", "policy", "arm")


@dataclass(frozen=True)
class BenchmarkConfig:
    """Benchmark settings.

    Attributes:
        repeats: Timed repetitions per row (the median is reported).
        threads: ``torch.set_num_threads`` value.
        quick: Smaller problems (for a smoke run).
        scaling_max_exponent: Largest ``log10`` of the number of pairs in the scaling row.
        only: Run only these sections (names of :data:`SECTIONS`); all if empty.
    """

    repeats: int = 5
    threads: int = 2
    quick: bool = False
    scaling_max_exponent: int = 6
    only: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        """Validate the fields."""
        if self.repeats < 1 or self.threads < 1 or not 3 <= self.scaling_max_exponent <= 7:
            raise ValueError(f"invalid BenchmarkConfig: {self}")
        unknown = set(self.only) - set(SECTIONS)
        if unknown:
            raise ValueError(f"only must list sections of {SECTIONS}, got {sorted(unknown)}")


def _p99(times: list[float]) -> float:
    """The 99th percentile of ``times`` (the lower sample at that rank)."""
    return sorted(times)[int(0.99 * (len(times) - 1))]


def _median_time(
    fn: Callable[[], object], repeats: int, warmup: int = 1
) -> tuple[float, list[float]]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.0f} us"
    return f"{seconds * 1e3:.1f} ms" if seconds < 1 else f"{seconds:.2f} s"


def _pendulum_set(quick: bool):  # type: ignore[no-untyped-def]
    from torch_eioc.sim.pendulum import (
        PendulumParams,
        ValueIterationConfig,
        generate_demonstrations,
        pendulum_dynamics,
        value_iteration,
    )

    params = PendulumParams()
    grid = 21 if quick else 51
    vi = value_iteration(params, ValueIterationConfig(n_theta=grid, n_omega=grid, progress=False))
    gen = torch.Generator().manual_seed(0)
    n, t = (40, 50) if quick else (200, 100)
    train, _ = generate_demonstrations(
        params, vi, n_trajectories=n, horizon=t, n_train=int(0.75 * n), generator=gen
    )
    return train.to(dtype=torch.float32), pendulum_dynamics(params, dtype=torch.float32)


def bench_fit(cfg: BenchmarkConfig) -> list[Row]:
    """Learner rows (fit M=75 <= 0.25 s, 5 EM <= 1.2 s, grid <= 10 ms; ratios as in issue 14).

    Issue 14's targets are ratios to sklearn's 5-EM fit in the same run: the fit without EM
    <= 0.02x, with 5 EM and the dynamics <= 0.1x.

    Two data sizes: the issue's "~5k pairs" (50 trajectories x 100 steps) and the full section
    6.1 training set (150 x 100 = 15k pairs). Trees are totally random (``n_candidates=1``), as
    the original implementation's ``RandomTreesEmbedding``.
    """
    from sklearn.mixture import GaussianMixture

    full, dyn = _pendulum_set(cfg.quick)
    members = 10 if cfg.quick else 75
    base = dict(state_trees=members, n_candidates=1, min_leaf=5, max_depth=3, dtype="float32")
    rows: list[Row] = []
    sizes = (full.n_trajectories,) if cfg.quick else (50, full.n_trajectories)
    for n_traj in sizes:
        train = full.subset(slice(0, n_traj))
        n_pairs = train.n_trajectories * train.horizon
        fit0 = EnsembleIOC(EIOCConfig(**base, em_iters=0))  # type: ignore[arg-type]
        t0, _ = _median_time(partial(fit0.fit, train), cfg.repeats)
        ens, _ = fit0.fit(train)
        k = ens.n_components
        tag = f"{n_pairs} pairs, K={k}"
        t_pw0, _ = _median_time(partial(fit0.fit, train, dyn), cfg.repeats)
        exact = EnsembleIOC(EIOCConfig(**base, em_iters=0, estimator="exact", exact_steps=10))  # type: ignore[arg-type]
        t_x, _ = _median_time(partial(exact.fit, train, dyn), max(1, cfg.repeats // 2))
        fit5 = EnsembleIOC(EIOCConfig(**base, em_iters=5, tol=0.0))  # type: ignore[arg-type]
        t_me, _ = _median_time(partial(fit5.fit, train), max(1, cfg.repeats // 2))
        t_ex, _ = _median_time(partial(fit5.fit, train, dyn), max(1, cfg.repeats // 2))
        _, x_next = train.state_pairs()
        data = x_next.double().numpy()

        def sk(data: object = data, k: int = k) -> None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                GaussianMixture(k, max_iter=5, tol=0.0, reg_covar=1e-3, random_state=0).fit(data)

        t_sk, _ = _median_time(sk, max(1, cfg.repeats // 2))
        # Issue 14's measure: our time as a fraction of the peer's 5-EM fit, same run.
        rows.append(
            (
                f"fit M={members}, no EM, MaxEnt ({tag})",
                _fmt(t0),
                f"{t0 / t_sk:.3f}x sklearn's time",
                "target 0.25 s, <= 0.02x sklearn",
            )
        )
        rows.append(
            (
                f"fit M={members}, no EM, passive-weighted ({tag})",
                _fmt(t_pw0),
                f"{t_pw0 / t0:.2f}x MaxEnt",
                "target <= 1.5x MaxEnt",
            )
        )
        rows.append(
            (
                f"fit M={members}, exact M-step, 10 L-BFGS ({tag})",
                _fmt(t_x),
                f"{t_x / t_pw0:.2f}x passive-weighted",
                "",
            )
        )
        for name, value, target in (
            ("MaxEnt", t_me, "target 1.2 s"),
            ("passive-weighted, GEM on eq. (7)", t_ex, "target 1.2 s, <= 0.1x sklearn"),
        ):
            rows.append(
                (
                    f"fit + 5 EM, {name} ({tag})",
                    _fmt(value),
                    f"{value / t_sk:.3f}x sklearn's time ({t_sk / value:.2f}x faster)",
                    target,
                )
            )
        rows.append((f"sklearn GaussianMixture, 5 EM ({tag})", _fmt(t_sk), "1.00x", "peer"))
    grid = torch.stack(
        torch.meshgrid(
            torch.linspace(0, 2 * math.pi, 51), torch.linspace(-10, 10, 51), indexing="ij"
        ),
        -1,
    ).reshape(-1, 2)
    with torch.no_grad():
        t_grid, _ = _median_time(lambda: ens.cost(grid), 20)
    rows.append((f"J* on the 51x51 grid (K={ens.n_components})", _fmt(t_grid), "", "target 10 ms"))
    return rows


def bench_scaling(cfg: BenchmarkConfig) -> list[Row]:
    """Fit time (M=75, no EM) against the number of pairs, and the log-log slope."""
    from torch_eioc import Demonstrations

    members = 10 if cfg.quick else 75
    gen = torch.Generator().manual_seed(1)
    sizes, times = [], []
    for exponent in range(3, cfg.scaling_max_exponent + 1):
        pairs = 10**exponent
        n_traj = max(10, pairs // 100)
        horizon = pairs // n_traj
        states = torch.randn(n_traj, horizon + 1, 2, generator=gen).cumsum(1) * 0.1
        demos = Demonstrations(states)
        learner = EnsembleIOC(
            EIOCConfig(state_trees=members, n_candidates=5, min_leaf=5, max_depth=3, em_iters=0)
        )
        t, _ = _median_time(partial(learner.fit, demos), 1 if exponent >= 6 else 3)
        sizes.append(n_traj * horizon)
        times.append(t)
    xs = [math.log(s) for s in sizes]
    ys = [math.log(t) for t in times]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    slope = sum((a - mx) * (b - my) for a, b in zip(xs, ys, strict=True)) / sum(
        (a - mx) ** 2 for a in xs
    )
    detail = ", ".join(f"{s:.0e}: {_fmt(t)}" for s, t in zip(sizes, times, strict=True))
    return [(f"fit time vs pairs (M={members}): {detail}", f"slope {slope:.2f}", "", "target 1.0")]


def bench_lqr(cfg: BenchmarkConfig) -> list[Row]:
    """LQR layer vs mpc.pytorch (one LQR iteration) on the same problem."""
    batch, horizon, n, m = (32, 20, 4, 2) if cfg.quick else (256, 100, 4, 2)
    gen = torch.Generator().manual_seed(2)
    dt = torch.float64
    A = torch.eye(n, dtype=dt) + 0.05 * torch.randn(n, n, generator=gen, dtype=dt)
    B = 0.1 * torch.randn(n, m, generator=gen, dtype=dt)
    Q = torch.eye(n, dtype=dt)
    R = 0.1 * torch.eye(m, dtype=dt)
    x0 = torch.randn(batch, n, generator=gen, dtype=dt)
    At = A.expand(batch, horizon, n, n)
    Bt = B.expand(batch, horizon, n, m)
    Qt = Q.expand(batch, horizon, n, n)
    Rt = R.expand(batch, horizon, m, m)

    def ours(backward: bool) -> torch.Tensor:
        xi = x0.clone().requires_grad_(backward)
        qi = Qt.clone().requires_grad_(backward)
        sol = solve_lqr(At, Bt, qi, Rt, Q_T=Q.expand(batch, n, n), x0=xi)
        assert sol.u is not None
        if backward:
            sol.u.square().sum().backward()  # type: ignore[no-untyped-call]
        return sol.u.detach()

    t_f, _ = _median_time(lambda: ours(False), cfg.repeats)
    t_b, _ = _median_time(lambda: ours(True), cfg.repeats)
    rows: list[Row] = [
        (f"LQR forward (batch {batch}, T={horizon}, n={n}, m={m})", _fmt(t_f), "", ""),
        ("LQR forward+backward", _fmt(t_b), "", ""),
    ]
    rows += _pypose_rows(A, B, Q, R, x0, batch, horizon, ours, t_f, t_b, cfg)
    try:
        from mpc import mpc as mpc_mod
    except ImportError:
        rows.append(("mpc.pytorch LQR", "not installed", "", "peer"))
        return rows
    # mpc.pytorch: time-major, cost on tau = [x; u]: C = blockdiag(Q, R), terminal weight on
    # x_T comes from the last stage's C (mpc has T stages with x_0..x_{T-1}); we compare the
    # T-stage problem with terminal cost Q by giving mpc T+1 stages with a zero-weight last u.
    big = horizon + 1
    C = torch.zeros(big, batch, n + m, n + m, dtype=dt)
    C[:, :, :n, :n] = Q
    C[:-1, :, n:, n:] = R
    C[-1, :, n:, n:] = 1e-12 * torch.eye(m, dtype=dt)
    c = torch.zeros(big, batch, n + m, dtype=dt)
    F = torch.cat([A, B], 1).expand(big, batch, n, n + m)

    def peer(backward: bool) -> torch.Tensor:
        xi = x0.clone().requires_grad_(backward)
        ci = C.clone().requires_grad_(backward)
        ctrl = mpc_mod.MPC(
            n,
            m,
            big,
            u_lower=None,
            u_upper=None,
            lqr_iter=1,
            verbose=-1,
            exit_unconverged=False,
            detach_unconverged=False,
            backprop=True,
            n_batch=batch,
        )
        _, u_mpc, _ = ctrl(xi, mpc_mod.QuadCost(ci, c), mpc_mod.LinDx(F))
        if backward:
            u_mpc[:-1].square().sum().backward()
        return cast(torch.Tensor, u_mpc[:-1].detach().transpose(0, 1))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tp_f, _ = _median_time(lambda: peer(False), max(1, cfg.repeats // 2))
        tp_b, _ = _median_time(lambda: peer(True), max(1, cfg.repeats // 2))
        diff = (peer(False) - ours(False)).abs().max().item()
    rows[0] = (rows[0][0], _fmt(t_f), f"{tp_f / t_f:.1f}x vs mpc.pytorch", "target 10x")
    rows[1] = (rows[1][0], _fmt(t_b), f"{tp_b / t_b:.1f}x vs mpc.pytorch", "target 5x")
    rows.append(
        (
            "mpc.pytorch LQR forward / forward+backward",
            f"{_fmt(tp_f)} / {_fmt(tp_b)}",
            "1.0x",
            "peer",
        )
    )
    rows.append(("max |u_ours - u_mpc|", f"{diff:.1e}", "", "target 1e-6"))
    return rows


def _pypose_rows(  # type: ignore[no-untyped-def]
    A, B, Q, R, x0, batch: int, horizon: int, ours, t_f: float, t_b: float, cfg: BenchmarkConfig
) -> list[Row]:
    """PyPose's LQR (``pip install --no-deps pypose``; optional) on the problem of bench_lqr."""
    try:
        import pypose as pp
    except ImportError:
        return [("PyPose LQR", "not installed", "", "peer")]
    n, m = B.shape
    dt = A.dtype
    big = horizon + 1  # T + 1 stages on [x; u], the last control free (tiny weight)
    C = torch.zeros(batch, big, n + m, n + m, dtype=dt)
    C[..., :n, :n] = Q
    C[:, :-1, n:, n:] = R
    C[:, -1, n:, n:] = 1e-12 * torch.eye(m, dtype=dt)
    p = torch.zeros(batch, big, n + m, dtype=dt)
    eye, zeros = torch.eye(n, dtype=dt), torch.zeros(n, m, dtype=dt)

    def peer(backward: bool) -> torch.Tensor:
        xi = x0.clone().requires_grad_(backward)
        ci = C.clone().requires_grad_(backward)
        system = pp.module.LTI(
            A.expand(batch, n, n), B.expand(batch, n, m), eye.expand(batch, n, n),
            zeros.expand(batch, n, m), torch.zeros(batch, n, dtype=dt),
            torch.zeros(batch, n, dtype=dt),
        )  # fmt: skip
        _, u_pp, _ = pp.module.LQR(system, ci, p, big)(xi, 1)
        if backward:
            u_pp[:, :-1].square().sum().backward()
        return cast(torch.Tensor, u_pp[:, :-1].detach())

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tp_f, _ = _median_time(lambda: peer(False), max(1, cfg.repeats // 2))
        tp_b, _ = _median_time(lambda: peer(True), max(1, cfg.repeats // 2))
        diff = (peer(False) - ours(False)).abs().max().item()
    return [
        ("LQR forward vs PyPose", _fmt(t_f), f"{tp_f / t_f:.1f}x vs PyPose", "target 3x"),
        ("LQR forward+backward vs PyPose", _fmt(t_b), f"{tp_b / t_b:.1f}x vs PyPose", "target 3x"),
        ("PyPose LQR forward / forward+backward", f"{_fmt(tp_f)} / {_fmt(tp_b)}", "1.0x", "peer"),
        ("max |u_ours - u_pypose|", f"{diff:.1e}", "", "target 1e-6"),
    ]


def bench_lqr_box(cfg: BenchmarkConfig) -> list[Row]:
    """Box-constrained LQR (control-limited DDP) vs mpc.pytorch on the same problem, float64."""
    batch, horizon, n, m = (8, 10, 4, 2) if cfg.quick else (64, 50, 4, 2)
    gen = torch.Generator().manual_seed(4)
    dt = torch.float64
    W = torch.randn(n, n, generator=gen, dtype=dt)
    A = 0.98 * torch.linalg.matrix_exp(0.1 * (W - W.T))  # a damped rotation
    B = 0.3 * torch.randn(n, m, generator=gen, dtype=dt)
    Q, R = torch.eye(n, dtype=dt), 0.1 * torch.eye(m, dtype=dt)
    x0 = 2.0 * torch.randn(batch, n, generator=gen, dtype=dt)
    bound = 0.5
    lo, hi = torch.full((m,), -bound, dtype=dt), torch.full((m,), bound, dtype=dt)

    def ours() -> torch.Tensor:
        sol = solve_lqr(A, B, Q, R, Q_T=Q, x0=x0, horizon=horizon, u_lower=lo, u_upper=hi)
        assert sol.u is not None
        return sol.u

    t_ours, _ = _median_time(ours, max(1, cfg.repeats // 2))
    u_ours = ours()
    active = float((u_ours.abs() >= bound - 1e-9).double().mean())
    name = f"box LQR forward (batch {batch}, T={horizon}, |u| <= {bound}, {active:.0%} active)"
    rows: list[Row] = [(name, _fmt(t_ours), "", "")]
    try:
        from mpc import mpc as mpc_mod
    except ImportError:
        rows.append(("mpc.pytorch box LQR", "not installed", "", "peer"))
        return rows
    big = horizon + 1
    C = torch.zeros(big, batch, n + m, n + m, dtype=dt)
    C[:, :, :n, :n] = Q
    C[:, :, n:, n:] = R
    c = torch.zeros(big, batch, n + m, dtype=dt)
    F = torch.cat([A, B], 1).expand(horizon, batch, n, n + m)

    def peer() -> torch.Tensor:
        ctrl = mpc_mod.MPC(
            n, m, big, u_lower=-bound, u_upper=bound, lqr_iter=50, eps=1e-10, verbose=-1,
            exit_unconverged=False, detach_unconverged=False, backprop=False, n_batch=batch,
        )  # fmt: skip
        _, u_mpc, _ = ctrl(x0, mpc_mod.QuadCost(C, c), mpc_mod.LinDx(F))
        return cast(torch.Tensor, u_mpc[:-1].transpose(0, 1))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_peer, _ = _median_time(peer, max(1, cfg.repeats // 2))
        diff = (peer() - u_ours).abs().max().item()
    rows[0] = (name, _fmt(t_ours), f"{t_peer / t_ours:.1f}x vs mpc.pytorch", "")
    rows.append(("mpc.pytorch box LQR (50 LQR iterations)", _fmt(t_peer), "1.0x", "peer"))
    rows.append(("box LQR: max |u_ours - u_mpc|", f"{diff:.1e}", "", "target 1e-6"))
    return rows


class _PendulumDynamics(torch.nn.Module):
    """mpc.pytorch's ``PendulumDx`` (simple), state (cos θ, sin θ, θ̇), torque clamped to ±2."""

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        g, mass, length, step = 10.0, 1.0, 1.0, 0.05
        u = u.clamp(-2.0, 2.0)[:, 0]
        cos_th, sin_th, dth = x.unbind(1)
        th = torch.atan2(sin_th, cos_th)
        new_dth = dth + step * (3.0 * g / (2.0 * length) * sin_th + 3.0 * u / (mass * length**2))
        new_th = th + new_dth * step
        return torch.stack([new_th.cos(), new_th.sin(), new_dth], dim=1)


def bench_mpc_pendulum(cfg: BenchmarkConfig) -> list[Row]:
    """ILQR swing-up of the pendulum (receding horizon, |u| <= 2) vs mpc.pytorch's MPC."""
    from torch_eioc.ilqr import RecedingHorizonMPC

    dt = torch.float64
    batch, horizon, steps = (2, 10, 5) if cfg.quick else (8, 20, 60)
    th = torch.linspace(2.8, 3.4, batch, dtype=dt)
    x0 = torch.stack([th.cos(), th.sin(), torch.zeros_like(th)], -1)
    Q = torch.diag(torch.tensor([1.0, 1.0, 0.1], dtype=dt))
    goal = torch.tensor([1.0, 0.0, 0.0], dtype=dt)
    R = 1e-3 * torch.eye(1, dtype=dt)
    lo, hi = torch.tensor([-2.0], dtype=dt), torch.tensor([2.0], dtype=dt)
    f = _PendulumDynamics()
    iters, tol = 30, 1e-6

    def ours() -> torch.Tensor:
        ctrl = RecedingHorizonMPC(
            f, Q, R, horizon=horizon, max_iter=iters, tol=tol, r=goal, Q_T=Q, r_T=goal,
            u_lower=lo, u_upper=hi,
        )  # fmt: skip
        x, xs = x0, [x0]
        with torch.no_grad():
            for _ in range(steps):
                x = f(x, ctrl(x))
                xs.append(x)
        return torch.stack(xs)

    t_ours, _ = _median_time(ours, 1, warmup=0)
    x_ours = ours()
    up = float(x_ours[-1, :, 0].mean())
    name = f"iLQR MPC pendulum swing-up ({batch} pendulums, T={horizon}, {steps} steps)"
    rows: list[Row] = [(name, _fmt(t_ours), "", f"final mean cos θ {up:.3f}")]
    try:
        from mpc import mpc as mpc_mod
    except ImportError:
        rows.append(("mpc.pytorch MPC pendulum", "not installed", "", "peer"))
        return rows
    big = horizon + 1
    C = torch.zeros(big, batch, 4, 4, dtype=dt)
    C[:, :, :3, :3] = Q
    C[:, :, 3, 3] = 1e-3
    c = torch.zeros(big, batch, 4, dtype=dt)
    c[:, :, :3] = -(Q @ goal)

    def peer() -> torch.Tensor:
        x, xs, u_init = x0, [x0], None
        for _ in range(steps):
            ctrl = mpc_mod.MPC(
                3, 1, big, u_init=u_init, u_lower=-2.0, u_upper=2.0, lqr_iter=iters, eps=tol,
                verbose=-1, exit_unconverged=False, detach_unconverged=False, backprop=False,
                n_batch=batch, grad_method=mpc_mod.GradMethods.AUTO_DIFF,
                linesearch_decay=0.5, max_linesearch_iter=12,
            )  # fmt: skip
            _, u_mpc, _ = ctrl(x, mpc_mod.QuadCost(C, c), f)
            u_init = torch.cat([u_mpc[1:], u_mpc[-1:]])
            with torch.no_grad():
                x = f(x, u_mpc[0])
            xs.append(x)
        return torch.stack(xs)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_peer, _ = _median_time(peer, 1, warmup=0)
        x_peer = peer()
    diff = (x_peer - x_ours).abs().max().item()
    rows[0] = (name, _fmt(t_ours), f"{t_peer / t_ours:.1f}x vs mpc.pytorch", rows[0][3])
    rows.append(("mpc.pytorch MPC pendulum swing-up", _fmt(t_peer), "1.0x", "peer"))
    rows.append(("pendulum: max |x_ours - x_mpc| over the closed loop", f"{diff:.1e}", "", ""))
    return rows


def torch_calls(fn: Callable[[], object], calls: int = 5) -> float:
    """Mean number of torch functions and tensor methods one call of ``fn`` dispatches.

    Counted with a :class:`torch.overrides.TorchFunctionMode` (after one warm-up call);
    attribute reads (``.shape``, ``.dtype``, ...) are not counted. Machine-independent, unlike
    a latency.

    Args:
        fn: The call to count.
        calls: Calls averaged over.

    Returns:
        Dispatches per call.
    """
    from torch.overrides import TorchFunctionMode

    attributes = {"__get__", "shape", "dtype", "device", "requires_grad", "grad_fn", "layout"}

    class _Count(TorchFunctionMode):
        n = 0

        def __torch_function__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
            if getattr(func, "__name__", "") not in attributes:
                self.n += 1
            return func(*args, **(kwargs or {}))

    fn()
    counter = _Count()
    with counter:
        for _ in range(calls):
            fn()
    return counter.n / calls


def _mail_size_policy() -> tuple[EIOCPolicy, torch.Generator]:
    """The benchmark's mail-delivery-size policy: S=3, K=240, D=18, Du=7, float32."""
    from torch_eioc import CostToGoEnsemble, LinearDynamics, QuadraticCostToGo

    gen = torch.Generator().manual_seed(3)
    s, k, d, du = 3, 240, 18, 7
    a = torch.randn(k, d, d, generator=gen)
    cov = a @ a.transpose(-1, -2) / d + 0.1 * torch.eye(d)
    comps = QuadraticCostToGo.from_moments(
        torch.randn(k, d, generator=gen), cov, mode_index=torch.arange(k) % s
    )
    dyn = LinearDynamics(torch.eye(d), 0.01 * torch.randn(d, du, generator=gen), torch.eye(du))
    policy = EIOCPolicy(CostToGoEnsemble(comps), dyn, controller="belief")
    return policy, gen


def _unfused_step(policy: EIOCPolicy, obs: torch.Tensor) -> torch.Tensor:
    """The step before the fusion: mode costs, the checked filter step, then ``solve``."""
    solver, bf = policy.solver, policy.belief_filter
    x = policy.features(obs)
    costs = solver.mode_costs(x)
    log_belief, started, batch, log_z, gate = policy.episode_state()
    if started:
        log_belief = bf.step(log_belief, costs)
    else:
        log_belief = bf.correct(bf.initial_log_belief(tuple(x.shape[:-1])), costs)
    policy.set_episode_state((log_belief, True, batch, log_z, gate))
    mode = log_belief.argmax(-1)
    return solver.solve(
        x, mode=mode, max_iter=policy.max_iter, tol=policy.tol, n_starts=policy.n_starts
    ).u


def bench_policy(cfg: BenchmarkConfig) -> list[Row]:
    """Policy step latency (belief update + LQ control), S=3, K=240, D=18, Du=7, float32.

    Every latency is also given in dispatch floors (:func:`dispatch_floor`, measured in the
    same run), which makes numbers from busy and quiet machines comparable. Rows: one
    environment and 1,024 environments (a fixed observation per environment), for the
    default (eager) step, the unfused step it replaced (:func:`_unfused_step`, same
    iteration) and, unless ``quick``, the compiled step (``compile_step=True``, one
    environment only: it applies up to 16), with the time of its first two calls (the
    second compiles). The variants of one batch size are timed round robin, so that they see
    the same load of a shared machine.
    """
    rows: list[Row] = []
    threads = torch.get_num_threads()
    floor = dispatch_floor()
    rows.append(
        (f"dispatch floor (4-element add), {threads} thread(s)", f"{floor * 1e6:.2f} us", "", "")
    )
    variants = [("", False, False), (", unfused (before the fusion)", False, True)]
    if not cfg.quick:
        variants.append((", compile_step=True", True, False))
    with torch.no_grad():
        for name, batch in (("1 env", 1), ("1024 envs", 1024)):
            fns: list[tuple[str, bool, Callable[[], object], float]] = []
            for label, compiled, unfused in variants:
                if compiled and batch > 16:  # compile_step applies up to 16 environments
                    continue
                policy, gen = _mail_size_policy()
                policy.compile_step = compiled
                policy.reset(batch_size=batch)
                obs = torch.randn(batch, 18, generator=gen)
                fn: Callable[[], object] = (
                    partial(_unfused_step, policy, obs)
                    if unfused
                    else partial(policy.select_action, obs)
                )
                start = time.perf_counter()
                fn()
                fn()  # the first started step (compiles with compile_step=True)
                fns.append((label, compiled, fn, time.perf_counter() - start))
            # round robin: every variant sees the same load of a shared machine
            n_calls = (200 if batch == 1 else 5) if cfg.quick else (2000 if batch == 1 else 50)
            times: list[list[float]] = [[] for _ in fns]
            for it in range(n_calls + 10):
                for timing, (_, _, fn, _) in zip(times, fns, strict=True):
                    start = time.perf_counter()
                    fn()
                    if it >= 10:  # warm-up
                        timing.append(time.perf_counter() - start)
            target = "target p99 120 floors" if batch == 1 else "target median 1000 floors"
            for timing, (label, compiled, fn, first) in zip(times, fns, strict=True):
                median = statistics.median(timing)
                p99 = _p99(timing)
                # a TorchFunctionMode sees inside no compiled graph (and makes dynamo re-trace)
                calls = (
                    "one compiled graph (its checks inside) + 1 synchronisation"
                    if compiled
                    else f"{torch_calls(fn):.0f} torch calls"
                )
                extra = f", first two calls {_fmt(first)}" if compiled else ""
                rows.append(
                    (
                        f"policy step{label}, {name}",
                        f"median {_fmt(median)} ({median / floor:.0f} floors), "
                        f"p99 {_fmt(p99)} ({p99 / floor:.0f} floors){extra}",
                        f"{calls} per step",
                        target,
                    )
                )
    return rows


def bench_arm(cfg: BenchmarkConfig) -> list[Row]:
    """Arm kinematics (FK, Jacobian, DLS) and the arm policy step (issue: p99 <= 2 ms)."""
    try:
        import pytorch_kinematics as pk
    except ImportError:
        return [("arm kinematics", "pytorch-kinematics not installed", "", "")]
    from torch_eioc import (
        ArmTaskFeatures,
        CostToGoEnsemble,
        EIOCPolicy,
        LinearDynamics,
        PhaseEstimator,
        QuadraticCostToGo,
        TaskToJointAction,
        phase_augmented_dynamics,
    )
    from torch_eioc.sim.arm import KinematicArm, asset_urdf

    gen = torch.Generator().manual_seed(4)
    arm = KinematicArm.from_asset("iiwa7", tool_offset=(0.0, 0.0, 0.1))
    chain = pk.build_serial_chain_from_urdf(asset_urdf("iiwa7"), "iiwa7_flange")
    tool = torch.tensor([0.0, 0.0, 0.1])
    floor = dispatch_floor()
    threads = torch.get_num_threads()
    rows: list[Row] = [
        (f"dispatch floor (4-element add), {threads} thread(s)", f"{floor * 1e6:.2f} us", "", "")
    ]
    with torch.no_grad():
        for batch in (1, 1024):
            q = arm.q_home + 0.2 * torch.randn(batch, 7, generator=gen)
            target = arm.fk(q) + 0.01
            n_calls = (20 if batch == 1 else 5) if cfg.quick else (300 if batch == 1 else 30)
            cases = (
                ("FK", lambda q=q: arm.fk(q), lambda q=q: chain.forward_kinematics(q)),
                (
                    "FK + Jacobian",
                    lambda q=q: arm.fk_and_jacobian(q),
                    lambda q=q: chain.jacobian(q, locations=tool, ret_eef_pose=True),
                ),
                ("one DLS step", lambda q=q, t=target: arm.dls_ik_step(q, t), None),
            )
            for name, ours, peer in cases:
                t_ours, _ = _median_time(ours, n_calls, warmup=5)
                ratio = ""
                if peer is not None:
                    t_peer, _ = _median_time(peer, n_calls, warmup=5)
                    ratio = f"{t_peer / t_ours:.2f}x vs pytorch-kinematics"
                rows.append(
                    (
                        f"arm {name}, {batch} arm(s)",
                        f"{_fmt(t_ours)} ({t_ours / floor:.0f} floors)",
                        ratio,
                        "",
                    )
                )
    # the arm policy step: S=2 modes (a stroke walked both ways on a canvas), K=240 components
    # along the two paths over [u, v, phase], like a fitted handwriting model
    s, k = 2, 240
    origin = arm.fk(arm.q_home)
    phase = torch.linspace(0, 1, k // s)  # (k/s,)
    stroke = torch.stack([0.04 * torch.sin(torch.pi * phase), 0.05 * phase - 0.025], -1)
    paths = torch.stack([stroke, stroke.flip(0)])  # (S, k/s, 2)
    mean = torch.cat([paths, phase.expand(s, -1).unsqueeze(-1)], -1).reshape(k, 3)
    cov = torch.diag(torch.tensor([1e-5, 1e-5, 1e-4])).expand(k, 3, 3)
    comps = QuadraticCostToGo.from_moments(mean, cov, mode_index=torch.arange(k) // (k // s))
    feats = ArmTaskFeatures(arm, origin=origin, dims=(0, 1), phase=PhaseEstimator(paths))
    eye = torch.eye(2)
    dyn = phase_augmented_dynamics(LinearDynamics(eye, arm.dt * eye, 1e-2 * eye), 100)
    action_map = TaskToJointAction(feats, dynamics=dyn)
    policy = EIOCPolicy(CostToGoEnsemble(comps), dyn, feature_map=feats, action_map=action_map)
    obs = arm.q_home.unsqueeze(0)
    n_calls = 200 if cfg.quick else 1000
    with torch.no_grad():
        policy.reset(batch_size=1)
        x = policy.features(obs)
        u = torch.zeros(1, 2)
        maps, _ = _median_time(lambda: (feats(obs), action_map(obs, x, u)), n_calls, warmup=10)
        policy.reset(batch_size=1)
        median, times = _median_time(lambda: policy.select_action(obs), n_calls, warmup=10)
    p99 = _p99(times)
    rows.append(
        (
            "arm maps only: FK features + phase, DLS IK action, 1 env",
            f"{_fmt(maps)} ({maps / floor:.0f} floors)",
            "",
            "",
        )
    )
    rows.append(
        (
            f"arm policy step (maps + belief + LQ), S={s}, K={k}, D=3, 1 env",
            f"median {_fmt(median)}, p99 {_fmt(p99)}",
            f"{median / floor:.0f} floors",
            "target p99 2 ms",
        )
    )
    return rows


def main(cfg: BenchmarkConfig) -> list[Row]:
    """Run every benchmark row.

    Args:
        cfg: Settings.

    Returns:
        Rows of (what, median time, ratio against the peer, target).
    """
    torch.set_num_threads(cfg.threads)
    rows: list[Row] = [("threads (torch.set_num_threads)", str(torch.get_num_threads()), "", "")]
    benches = {
        "fit": bench_fit,
        "scaling": bench_scaling,
        "lqr": bench_lqr,
        "lqr_box": bench_lqr_box,
        "mpc_pendulum": bench_mpc_pendulum,
        "policy": bench_policy,
        "arm": bench_arm,
    }
    for name in SECTIONS:
        if not cfg.only or name in cfg.only:
            rows.extend(benches[name](cfg))
    return rows


def to_markdown(rows: list[Row]) -> str:
    """Format rows as a Markdown table."""
    lines = ["| benchmark | median | vs peer | target |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--max-exponent", type=int, default=6)
    parser.add_argument(
        "--only", nargs="+", default=[], choices=SECTIONS, help="run only these sections"
    )
    args = parser.parse_args()
    config = BenchmarkConfig(
        repeats=args.repeats,
        threads=args.threads,
        quick=args.quick,
        scaling_max_exponent=4 if args.quick else args.max_exponent,
        only=tuple(args.only),
    )
    print(to_markdown(main(config)))
