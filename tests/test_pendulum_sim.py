"""Tests of torch_eioc.sim.pendulum: dynamics, grid value iteration, demonstrations, metrics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch
from scipy.interpolate import RegularGridInterpolator

from torch_eioc.data import Demonstrations
from torch_eioc.sim.pendulum import (
    PendulumParams,
    ValueIterationConfig,
    accumulated_cost,
    affine_fit_error,
    angle_difference,
    generate_demonstrations,
    greedy_control,
    grid_interpolate,
    grid_value_iteration,
    interpolate_value,
    load_yin2016_demonstrations,
    pearson,
    pendulum_cost,
    pendulum_dynamics,
    pendulum_passive,
    pendulum_step,
    reconstruction_error,
    rollout,
    spearman,
    trajectory_error,
    value_iteration,
    wrap_angle,
)

F64 = torch.float64
FIXTURE = Path(__file__).parent / "fixtures" / "pendulum-yin2016"
BATCH_SHAPES = [(), (1,), (3, 4)]


@pytest.fixture(scope="module", autouse=True)
def _single_thread():
    """The solver's ops are tiny (one sparse mat-vec of ~10⁵ entries per backup); on a shared,
    loaded machine intra-op threads only contend (measured: 0.45 s with one thread, 6-11 s with
    two for the default grid), so this module runs single-threaded and restores the setting."""
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n_threads)


@pytest.fixture(scope="module")
def default_vi():
    """The paper's ground truth: 51 x 51 grid, 9 torques, discount 0.999 (about a second)."""
    return value_iteration(PendulumParams(), ValueIterationConfig(progress=False))


@pytest.fixture(scope="module")
def small_vi():
    cfg = ValueIterationConfig(n_theta=21, n_omega=21, discount=0.99, progress=False)
    return value_iteration(PendulumParams(), cfg), cfg


# ------------------------------------------------------------------------------- dynamics
def _euler_oracle(theta: float, omega: float, u: float, p: PendulumParams) -> tuple[float, float]:
    u = min(max(u, -p.u_max), p.u_max)
    acc = -(p.g / p.l) * math.sin(theta) - p.b * omega / (p.m * p.l**2) + u / (p.m * p.l**2)
    return theta + p.dt * omega, omega + p.dt * acc


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_step_batched_equals_looped_oracle(shape):
    gen = torch.Generator().manual_seed(0)
    p = PendulumParams()
    x = torch.randn(*shape, 2, generator=gen, dtype=F64) * 3
    u = torch.randn(*shape, 1, generator=gen, dtype=F64) * 4
    out = pendulum_step(x, u, p)
    assert out.shape == (*shape, 2)
    flat_x, flat_u = x.reshape(-1, 2), u.reshape(-1)
    expected = torch.tensor(
        [
            _euler_oracle(float(a), float(b), float(c), p)
            for (a, b), c in zip(flat_x, flat_u, strict=True)
        ],
        dtype=F64,
    ).reshape(*shape, 2)
    torch.testing.assert_close(out, expected, rtol=1e-14, atol=1e-14)
    # (...) torques are accepted as well as (..., 1)
    torch.testing.assert_close(pendulum_step(x, u[..., 0], p), out, rtol=0, atol=0)


def test_torque_saturation():
    p = PendulumParams()
    x = torch.tensor([[0.3, -1.0], [2.0, 4.0]], dtype=F64)
    big = torch.tensor([[100.0], [-100.0]], dtype=F64)
    sat = torch.tensor([[p.u_max], [-p.u_max]], dtype=F64)
    torch.testing.assert_close(pendulum_step(x, big, p), pendulum_step(x, sat, p), rtol=0, atol=0)
    inside = torch.tensor([[4.9], [-4.9]], dtype=F64)
    assert not torch.equal(pendulum_step(x, inside, p), pendulum_step(x, sat, p))
    assert torch.equal(pendulum_cost(x, big, p), pendulum_cost(x, sat, p))


def test_wrap_and_passive():
    p = PendulumParams()
    x = torch.tensor([[6.28, 1.0], [-0.5, -3.0]], dtype=F64)
    nxt = pendulum_passive(x, p)
    torch.testing.assert_close(nxt, pendulum_step(x, torch.zeros(2, 1, dtype=F64), p))
    wrapped = pendulum_passive(x, p, wrap=True)
    assert bool(((wrapped[:, 0] >= 0) & (wrapped[:, 0] < 2 * math.pi)).all())
    torch.testing.assert_close(wrapped[:, 0], torch.remainder(nxt[:, 0], 2 * math.pi))
    assert float(wrap_angle(torch.tensor(-1e-18, dtype=F64))) < 2 * math.pi
    d = angle_difference(
        torch.tensor([0.1, 2 * math.pi - 0.1], dtype=F64), torch.tensor(0.0, dtype=F64)
    )
    torch.testing.assert_close(d, torch.tensor([0.1, -0.1], dtype=F64), rtol=0, atol=1e-14)


def _energy(x: torch.Tensor, p: PendulumParams) -> torch.Tensor:
    """Energy per unit inertia, e = ½ θ̇² + (g/l)(1 - cos θ) (zero at the bottom at rest)."""
    return 0.5 * x[..., 1] ** 2 + (p.g / p.l) * (1 - torch.cos(x[..., 0]))


def _energy_drift(dt: float, duration: float, x0: torch.Tensor):
    p = PendulumParams(b=0.0, dt=dt)
    steps = round(duration / dt)
    x, traj = x0, [x0]
    for _ in range(steps):
        x = pendulum_step(x, torch.zeros(*x.shape[:-1], 1, dtype=F64), p)
        traj.append(x)
    states = torch.stack(traj, dim=-2)  # (N, T+1, 2)
    e = _energy(states, p)
    drift = (e[:, -1] - e[:, 0]).abs() / e[:, 0]
    # Per-step bound derived for explicit Euler (h = dt, k = g/l, e = ½ω² + k(1 - cos θ)):
    #   Δe = k sinθ (sin hω - hω) + ½h²k² sin²θ + k cosθ (1 - cos hω), and with
    #   sin²θ <= 2(1 - cosθ), 1 - cos hω <= h²ω²/2, |sin hω - hω| <= |hω|³/6, ω² <= 2e:
    #   |Δe| <= h² k e (1 + hΩ/3),  Ω = max |ω| along the trajectory.
    k = p.g / p.l
    omega_max = states[:, :-1, 1].abs().amax(-1)
    bound = (1 + dt**2 * k * (1 + dt * omega_max / 3)) ** steps - 1
    return drift, bound


def test_energy_drift_bounded_and_shrinks_with_dt():
    x0 = torch.tensor([[0.2, 0.0], [1.5, 0.0], [2.8, 0.5], [0.0, 3.0]], dtype=F64)
    drifts = []
    for dt in (0.01, 0.005, 0.0025):
        drift, bound = _energy_drift(dt, 1.0, x0)  # 100 / 200 / 400 steps over 1 s
        assert bool((drift <= bound).all()), (dt, drift, bound)
        drifts.append(drift)
    # Over a fixed duration t_f the drift is t_f h k <...> + O(h²): halving h halves it.
    ratio1, ratio2 = drifts[1] / drifts[0], drifts[2] / drifts[1]
    assert bool(((ratio1 > 0.4) & (ratio1 < 0.6)).all()), ratio1
    assert bool(((ratio2 > 0.4) & (ratio2 < 0.6)).all()), ratio2
    # And the bound is not vacuous at dt = 0.01: about 0.22 for 100 steps.
    assert float(bound.max()) < 0.3


def test_passive_dynamics_matches_step():
    p = PendulumParams()
    dyn = pendulum_dynamics(p, sigma2=2.0, floor=1e-5)
    assert dyn.state_dim == 2 and dyn.control_dim == 1
    gain = p.dt / (p.m * p.l**2)
    torch.testing.assert_close(dyn.B, torch.tensor([[0.0], [gain]], dtype=F64))
    torch.testing.assert_close(dyn.R, torch.eye(1, dtype=F64))
    expected_cov = torch.tensor([[1e-5, 0.0], [0.0, 2.0 * gain**2 + 1e-5]], dtype=F64)
    torch.testing.assert_close(dyn.noise_cov, expected_cov, rtol=1e-12, atol=1e-15)
    gen = torch.Generator().manual_seed(3)
    for shape in BATCH_SHAPES:
        x = torch.randn(*shape, 2, generator=gen, dtype=F64) * 3
        u = (torch.rand(*shape, 1, generator=gen, dtype=F64) * 2 - 1) * p.u_max
        torch.testing.assert_close(dyn.step(x, u), pendulum_step(x, u, p), rtol=1e-14, atol=1e-14)
        torch.testing.assert_close(dyn.passive(x), pendulum_passive(x, p), rtol=0, atol=0)


def test_fixture_obeys_the_dynamics_convention():
    """The original demonstrations follow θ'' = -(g/l) sin θ - bθ̇/I + u/I with u on 9 levels."""
    states = load_yin2016_demonstrations(FIXTURE)
    assert states.shape == (200, 201, 2) and states.dtype == F64
    assert torch.equal(states, load_yin2016_demonstrations(FIXTURE / "trajectories.npz"))
    p = PendulumParams()
    x, x_next = states[:, :-1], states[:, 1:]
    torch.testing.assert_close(x_next[..., 0], x[..., 0] + p.dt * x[..., 1], rtol=0, atol=1e-12)
    torque = (x_next[..., 1] - pendulum_passive(x, p)[..., 1]) * p.m * p.l**2 / p.dt
    levels = torch.linspace(-5.0, 5.0, 9, dtype=F64)
    nearest = levels[(torque.unsqueeze(-1) - levels).abs().argmin(-1)]
    torch.testing.assert_close(torque, nearest, rtol=0, atol=1e-9)
    torch.testing.assert_close(
        pendulum_step(x, nearest.unsqueeze(-1), p), x_next, rtol=0, atol=1e-12
    )


# ------------------------------------------------------------------------------- value iteration
def _numpy_bellman(vi, p: PendulumParams, cost: str):
    """Independent one-step backup with scipy's linear interpolation on the full grid."""
    theta, omega = vi.theta_grid.numpy(), vi.omega_grid.numpy()
    value = vi.value.numpy()
    interp = RegularGridInterpolator((theta, omega), value, method="linear")
    th, om = np.meshgrid(theta, omega, indexing="ij")
    u = vi.torques.numpy()[:, None, None]
    inertia = p.m * p.l**2
    th_next = np.mod(th + p.dt * om, 2 * np.pi) + 0 * u
    om_next = om + p.dt * (-(p.g / p.l) * np.sin(th) - p.b * om / inertia + u / inertia)
    om_next = np.clip(om_next, omega[0], omega[-1])
    dth = np.mod(th, 2 * np.pi) - np.pi
    if cost == "quadratic":
        c = p.dt * (dth**2 + om**2 + u**2)
    else:
        c = p.dt * (0.5 * dth**2 + 0.5 * u**2)
    q = c + vi.discount * interp(np.stack([th_next, om_next], axis=-1))  # (A, n_theta, n_omega)
    return q.min(0), q


@pytest.mark.parametrize("cost", ["quadratic", "paper"])
def test_bellman_residual_independent(cost):
    p = PendulumParams()
    cfg = ValueIterationConfig(n_theta=21, n_omega=21, discount=0.99, cost=cost, progress=False)
    vi = value_iteration(p, cfg)
    assert vi.converged and vi.residual < cfg.tol
    assert vi.value.shape == (21, 21) and vi.policy.shape == (21, 21)
    torch.testing.assert_close(vi.value[-1], vi.value[0], rtol=0, atol=0)  # periodic seam
    backup, q = _numpy_bellman(vi, p, cost)
    assert np.abs(backup - vi.value.numpy()).max() < cfg.tol
    # the returned policy attains the minimum of the independent backup
    a = (vi.policy.numpy()[None] == vi.torques.numpy()[:, None, None]).argmax(0)
    q_pol = np.take_along_axis(q, a[None], axis=0)[0]
    assert np.abs(q_pol - backup).max() < 1e-12


def test_policy_iteration_agrees(small_vi):
    vi, cfg = small_vi
    pi = value_iteration(
        PendulumParams(), ValueIterationConfig(**{**cfg.__dict__, "method": "policy_iteration"})
    )
    assert pi.converged and pi.residual < 1e-9  # exact evaluation: fixed point to round-off
    bound = (vi.residual + pi.residual) / (1 - cfg.discount)
    assert float((vi.value - pi.value).abs().max()) <= bound
    assert pi.iterations < vi.iterations


def test_modified_policy_iteration_sweeps():
    """The sweep-based evaluation (used above max_dense_states) also meets the tolerance."""
    p = PendulumParams()
    theta = torch.linspace(0, 2 * math.pi, 15, dtype=F64)
    omega = torch.linspace(-10, 10, 15, dtype=F64)
    res = grid_value_iteration(
        lambda x, u: pendulum_step(x, u, p),
        lambda x, u: pendulum_cost(x, u, p),
        (theta, omega),
        torch.linspace(-5, 5, 5, dtype=F64).unsqueeze(-1),
        discount=0.95,
        periodic=(True, False),
        method="policy_iteration",
        max_dense_states=0,
        eval_sweeps=50,
        progress=False,
    )
    assert res.converged and res.residual < 1e-6


def test_discounted_scalar_lq_matches_riccati():
    """x' = a x + b u, c = ½(q x² + r u²): V*(x) = ½ p x² from the discounted Riccati equation.

    Bounds at the nodes (h = grid step, Δu = control step, ρ = Bellman residual of the table):
    linear interpolation of a convex V* over-estimates it by at most p h²/8, restricting u to a
    grid costs at most ½ (r + γ b² p)(Δu/2)² (Q is quadratic in u with that curvature), and with
    a <= 1 clamping next states to [-L, L] never lowers a Q-value below V*(x). Hence, by the
    γ-contraction, -ρ/(1-γ) <= V - V* <= (γ p h²/8 + ½(r + γb²p)(Δu/2)² + ρ)/(1-γ).
    """
    a, b, q, r, gamma, half_width = 1.0, 0.5, 1.0, 1.0, 0.9, 2.0
    p = q
    for _ in range(2000):
        p = q + gamma * a * a * p - (gamma * a * b * p) ** 2 / (r + gamma * b * b * p)
    gain = gamma * a * b * p / (r + gamma * b * b * p)
    grid = torch.linspace(-half_width, half_width, 81, dtype=F64)
    u_max = gain * half_width * 1.05
    controls = torch.linspace(-u_max, u_max, 201, dtype=F64).unsqueeze(-1)
    res = grid_value_iteration(
        lambda x, u: a * x + b * u,
        lambda x, u: 0.5 * (q * x.square() + r * u.square()).sum(-1),
        (grid,),
        controls,
        discount=gamma,
        tol=1e-10,
        progress=False,
    )
    assert res.converged
    h, du = float(grid[1] - grid[0]), float(controls[1, 0] - controls[0, 0])
    slack = res.residual / (1 - gamma)
    upper = (gamma * p * h**2 / 8 + 0.5 * (r + gamma * b * b * p) * (du / 2) ** 2) / (1 - gamma)
    err = res.value - 0.5 * p * grid.square()
    assert float(err.min()) >= -slack - 1e-12
    assert float(err.max()) <= upper + slack
    # The test has power: the undiscounted Riccati solution differs by far more than the bound.
    p1 = q
    for _ in range(2000):
        p1 = q + a * a * p1 - (a * b * p1) ** 2 / (r + b * b * p1)
    assert 0.5 * abs(p1 - p) * half_width**2 > 10 * upper
    # least-squares curvature of V = ½ p x² + e(x): p_fit - p = Σ e x² / (½ Σ x⁴)
    scale = float(grid.square().sum() / (0.5 * grid.pow(4).sum()))
    p_fit = float((res.value * grid.square()).sum() / (0.5 * grid.pow(4).sum()))
    assert -slack * scale - 1e-12 <= p_fit - p <= (upper + slack) * scale


def test_grid_interpolate_periodic_and_clamped():
    theta = torch.linspace(0, 2 * math.pi, 9, dtype=F64)
    omega = torch.linspace(-1, 1, 5, dtype=F64)
    th, om = torch.meshgrid(theta, omega, indexing="ij")
    table = torch.cos(th) + 2 * om  # periodic in θ, linear in ω
    pts = torch.tensor(
        [[0.0, 0.0], [2 * math.pi, 0.5], [-2 * math.pi / 8, 3.0], [theta[3], -0.25]], dtype=F64
    )
    out = grid_interpolate(table, (theta, omega), pts, periodic=(True, False))
    expected = torch.tensor(
        [1.0, 1.0 + 1.0, math.cos(-math.pi / 4) + 2.0, math.cos(theta[3]) - 0.5], dtype=F64
    )
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-14)
    # against scipy on interior points
    gen = torch.Generator().manual_seed(5)
    q = torch.rand(50, 2, generator=gen, dtype=F64) * torch.tensor(
        [2 * math.pi, 2.0], dtype=F64
    ) - torch.tensor([0.0, 1.0], dtype=F64)
    ref = RegularGridInterpolator((theta.numpy(), omega.numpy()), table.numpy())(q.numpy())
    torch.testing.assert_close(
        grid_interpolate(table, (theta, omega), q, periodic=(True, False)),
        torch.from_numpy(ref),
        rtol=0,
        atol=1e-13,
    )


def test_greedy_control_reproduces_policy_table(default_vi):
    vi = default_vi
    th, om = torch.meshgrid(vi.theta_grid, vi.omega_grid, indexing="ij")
    u = greedy_control(vi, torch.stack([th, om], dim=-1), PendulumParams())
    assert u.shape == (51, 51, 1)
    assert torch.equal(u[..., 0], vi.policy)
    v = interpolate_value(vi, torch.stack([th, om], dim=-1))
    torch.testing.assert_close(v, vi.value, rtol=0, atol=1e-12)


def test_default_grid_converges(default_vi):
    vi = default_vi
    assert vi.converged and vi.residual < 1e-6
    assert vi.value.shape == (51, 51)
    # minimum at the upright state, maximum far from it
    i, j = np.unravel_index(int(vi.value.argmin()), (51, 51))
    assert (i, j) == (25, 25)  # theta_grid[25] = π, omega_grid[25] = 0


def test_greedy_swing_up_reaches_upright(default_vi):
    p = PendulumParams()
    x0 = torch.tensor([[0.0, 0.0], [0.3, 0.0], [6.0, 0.0], [1.0, 5.0], [5.0, -8.0]], dtype=F64)
    demo = rollout(default_vi, x0, 300, p)
    final = demo.states[:, -1]
    dtheta = angle_difference(final[:, 0], torch.tensor(math.pi, dtype=F64)).abs()
    # within one grid cell of the target ([π, 0]) after 3 s
    assert float(dtheta.max()) < 2 * math.pi / 50
    assert float(final[:, 1].abs().max()) < 20 / 50
    assert float(demo.actions.abs().max()) <= p.u_max


def test_generate_demonstrations(default_vi):
    p = PendulumParams()
    kw = dict(n_trajectories=12, horizon=30, noise_std=0.02, n_train=8)
    train, test = generate_demonstrations(
        p, default_vi, generator=torch.Generator().manual_seed(0), **kw
    )
    again, _ = generate_demonstrations(
        p, default_vi, generator=torch.Generator().manual_seed(0), **kw
    )
    assert torch.equal(train.states, again.states)
    assert isinstance(train, Demonstrations) and isinstance(test, Demonstrations)
    assert train.state_names == ("theta", "theta_dot") and train.action_names == ("torque",)
    assert train.fps == pytest.approx(100.0)
    assert train.states.shape == (8, 31, 2) and train.actions.shape == (8, 30, 1)
    assert test.states.shape == (4, 31, 2) and test.actions.shape == (4, 30, 1)
    # test trajectories are clean greedy rollouts
    torch.testing.assert_close(
        pendulum_step(test.states[:, :-1], test.actions, p), test.states[:, 1:], rtol=0, atol=1e-12
    )
    torch.testing.assert_close(
        greedy_control(default_vi, test.states[:, :-1], p), test.actions, rtol=0, atol=0
    )
    # training states carry N(0, 0.02²) noise: the residual of the θ update is
    # noise_t+1 - noise_t - dt noise_ω, of standard deviation 0.02 √(2 + dt²)
    resid = train.states[:, 1:, 0] - train.states[:, :-1, 0] - p.dt * train.states[:, :-1, 1]
    std = float(resid.std())
    expected = 0.02 * math.sqrt(2 + p.dt**2)
    assert abs(std - expected) < 0.1 * expected  # 240 samples: relative s.e. of a std is ~5 %
    assert (
        float(test.states[:, 0, 0].min()) >= 0 and float(test.states[:, 0, 0].max()) < 2 * math.pi
    )
    wrapped, _ = generate_demonstrations(
        p, default_vi, wrap=True, generator=torch.Generator().manual_seed(0), **kw
    )
    assert bool(((wrapped.states[..., 0] >= 0) & (wrapped.states[..., 0] < 2 * math.pi)).all())


# ------------------------------------------------------------------------------- metrics
@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_correlations_vs_scipy(shape):
    gen = torch.Generator().manual_seed(7)
    a = torch.randn(*shape, 40, generator=gen, dtype=F64)
    b = a + torch.randn(*shape, 40, generator=gen, dtype=F64)
    b_ties = torch.round(2 * b) / 2  # many ties
    rp, rs = pearson(a, b), spearman(a, b_ties)
    assert rp.shape == shape and rs.shape == shape
    flat_a, flat_b, flat_t = a.reshape(-1, 40), b.reshape(-1, 40), b_ties.reshape(-1, 40)
    ref_p = [
        scipy.stats.pearsonr(x.numpy(), y.numpy())[0] for x, y in zip(flat_a, flat_b, strict=True)
    ]
    ref_s = [
        scipy.stats.spearmanr(x.numpy(), y.numpy())[0] for x, y in zip(flat_a, flat_t, strict=True)
    ]
    torch.testing.assert_close(
        rp.reshape(-1), torch.tensor(ref_p, dtype=F64), rtol=1e-12, atol=1e-12
    )
    torch.testing.assert_close(
        rs.reshape(-1), torch.tensor(ref_s, dtype=F64), rtol=1e-12, atol=1e-12
    )
    assert float(pearson(a, torch.ones_like(a)).abs().max()) == 0.0


def test_reconstruction_and_affine_errors():
    learned = torch.tensor([3.0, 1.0, 2.0], dtype=F64)
    truth = torch.tensor([10.0, 12.0, 11.0], dtype=F64)
    # learned - min = [2, 0, 1], truth - min = [0, 2, 1] -> |2| + |2| + |0| = 4
    assert float(reconstruction_error(learned, truth)) == 4.0
    batched = reconstruction_error(torch.stack([learned, truth]), torch.stack([truth, truth + 5]))
    torch.testing.assert_close(batched, torch.tensor([4.0, 0.0], dtype=F64))
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(30, generator=gen, dtype=F64)
    assert float(affine_fit_error(x, 3 * x - 2)) < 1e-12
    y = torch.randn(30, generator=gen, dtype=F64)
    slope, intercept = np.polyfit(x.numpy(), y.numpy(), 1)
    ref = np.abs(slope * x.numpy() + intercept - y.numpy()).mean()
    torch.testing.assert_close(
        affine_fit_error(x, y), torch.tensor(ref, dtype=F64), rtol=1e-10, atol=0
    )


def test_trajectory_error_and_accumulated_cost():
    traj = torch.tensor([[[2 * math.pi - 0.1, 1.0], [0.0, 0.0]]], dtype=F64)  # (1, 2, 2)
    ref = torch.tensor([[[0.1, 1.0], [0.3, 0.4]]], dtype=F64)
    torch.testing.assert_close(
        trajectory_error(traj, ref), torch.tensor([(0.2 + 0.5) / 2], dtype=F64)
    )
    p = PendulumParams()
    controls = torch.tensor([[[7.0]]], dtype=F64)  # saturated to 5
    expected = p.dt * ((2 * math.pi - 0.1 - math.pi) ** 2 + 1.0 + 25.0)
    torch.testing.assert_close(
        accumulated_cost(traj, controls, p), torch.tensor([expected], dtype=F64)
    )
    paper = p.dt * (0.5 * (math.pi - 0.1) ** 2 + 12.5)
    got = accumulated_cost(traj, controls, p, ValueIterationConfig(cost="paper"))
    torch.testing.assert_close(got, torch.tensor([paper], dtype=F64))


# ------------------------------------------------------------------------------- bad input
def _tiny_vi():
    cfg = ValueIterationConfig(n_theta=5, n_omega=3, n_torques=2, discount=0.5, progress=False)
    return value_iteration(PendulumParams(), cfg)


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"PendulumParams\.m"):
        PendulumParams(m=0.0)
    with pytest.raises(ValueError, match=r"PendulumParams\.b"):
        PendulumParams(b=-1.0)
    with pytest.raises(ValueError, match=r"PendulumParams\.dt"):
        PendulumParams(dt=float("nan"))
    with pytest.raises(ValueError, match="n_theta"):
        ValueIterationConfig(n_theta=2)
    with pytest.raises(ValueError, match="discount"):
        ValueIterationConfig(discount=1.0)
    with pytest.raises(ValueError, match="cost"):
        ValueIterationConfig(cost="nope")  # type: ignore[arg-type]
    p = PendulumParams()
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\)"):
        pendulum_step(torch.zeros(3, dtype=F64), torch.zeros(1, dtype=F64), p)
    with pytest.raises(ValueError, match="u must have shape"):
        pendulum_step(torch.zeros(4, 2, dtype=F64), torch.zeros(4, 3, dtype=F64), p)
    with pytest.raises(ValueError, match="learned and truth"):
        reconstruction_error(torch.zeros(3), torch.zeros(4))
    with pytest.raises(ValueError, match="controls must have shape"):
        accumulated_cost(torch.zeros(2, 5, 2, dtype=F64), torch.zeros(2, 5, 1, dtype=F64), p)
    with pytest.raises(ValueError, match="periodic"):
        grid_value_iteration(
            lambda x, u: x,
            lambda x, u: x[..., 0],
            (torch.linspace(0, 1, 4, dtype=F64),),
            torch.zeros(1, 1, dtype=F64),
            discount=0.5,
            periodic=(True, False),
        )
    with pytest.raises(ValueError, match="n_train"):
        generate_demonstrations(p, _tiny_vi(), n_trajectories=4, n_train=4)
    with pytest.raises(FileNotFoundError, match=r"trajectories\.npz"):
        load_yin2016_demonstrations(FIXTURE / "missing")


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_greedy_control_and_rollout_batched_equal_looped(small_vi, shape):
    vi, _ = small_vi
    p = PendulumParams()
    gen = torch.Generator().manual_seed(11)
    x = torch.rand(*shape, 2, generator=gen, dtype=F64) * torch.tensor([2 * math.pi, 8.0]) - 4.0
    u = greedy_control(vi, x, p)
    assert u.shape == (*shape, 1)
    looped = torch.stack([greedy_control(vi, xi, p) for xi in x.reshape(-1, 2)])
    torch.testing.assert_close(u.reshape(-1, 1), looped, rtol=0, atol=0)
    demo = rollout(vi, x, 5, p)
    assert demo.states.shape == (*shape, 6, 2) and demo.actions.shape == (*shape, 5, 1)
    flat = rollout(vi, x.reshape(-1, 2), 5, p)
    torch.testing.assert_close(demo.states.reshape(-1, 6, 2), flat.states, rtol=0, atol=0)


def test_float32_and_progress_bar():
    cfg = ValueIterationConfig(n_theta=11, n_omega=11, discount=0.95, tol=1e-4, progress=True)
    vi32 = value_iteration(PendulumParams(), cfg, dtype=torch.float32)
    vi64 = value_iteration(PendulumParams(), cfg)
    assert vi32.converged and vi32.value.dtype == torch.float32
    bound = (vi32.residual + vi64.residual) / (1 - cfg.discount) + 1e-5 * float(vi64.value.max())
    assert float((vi32.value.double() - vi64.value).abs().max()) <= bound
