"""Per-step gain of the one-step controller and the control cost derived from it."""

from __future__ import annotations

import warnings

import pytest
import torch

from torch_eioc import (
    CostToGoEnsemble,
    EIOCConfig,
    EIOCPolicy,
    EnsembleIOC,
    LinearDynamics,
    ModeBeliefFilter,
    QuadraticCostToGo,
    lq_control,
)
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.sim.point_mass import (
    PointMassConfig,
    point_mass_demonstrations,
    point_mass_dynamics,
)
from torch_eioc.tuning import (
    control_cost_for_gain,
    step_gain,
    typical_gain,
    warn_if_small_gain,
)

F64 = torch.float64


def _spd(n: int, gen: torch.Generator) -> torch.Tensor:
    a = torch.randn(n, n, generator=gen, dtype=F64)
    return a @ a.T / n + 0.2 * torch.eye(n, dtype=F64)


def test_gain_is_the_fraction_of_the_gap_lq_control_closes():
    gen = torch.Generator().manual_seed(0)
    dim, du = 4, 2
    cov = _spd(dim, gen)
    mean = torch.randn(1, dim, generator=gen, dtype=F64)
    ensemble = CostToGoEnsemble(QuadraticCostToGo(mean, cov[None], scale_floor=1e-9))
    B = torch.randn(dim, du, generator=gen, dtype=F64)
    R = _spd(du, gen)
    dyn = LinearDynamics(torch.eye(dim, dtype=F64), B, R)
    # Oracle: the map gap -> gap after one step of eq. (6), column by column (f(x) = x).
    x = mean + torch.eye(dim, dtype=F64)  # gaps e_1 ... e_D
    u = lq_control(ensemble, dyn, x, mode=0)
    residual = (x + u @ B.T - mean).T  # (D, D): I - G
    closed = torch.linalg.eigvals(torch.eye(dim, dtype=F64) - residual).real.sort().values
    expected = closed[-du:]  # G has rank Du; its other eigenvalues are 0
    torch.testing.assert_close(closed[:-du], torch.zeros(dim - du, dtype=F64), atol=1e-10, rtol=0)
    torch.testing.assert_close(step_gain(ensemble, dyn)[0], expected, atol=1e-10, rtol=1e-10)


@pytest.fixture(scope="module")
def point_mass():
    task = PointMassConfig(n_per_mode=10, horizon=30)
    demos, _ = point_mass_demonstrations(
        task, generator=torch.Generator().manual_seed(0), dtype=torch.float32
    )
    cfg = EIOCConfig(n_modes=2, state_trees=5, phase_feature=True)
    ensemble, report = EnsembleIOC(cfg).fit(demos, point_mass_dynamics(task, dtype=torch.float32))
    return task, ensemble, report.dynamics


def _dynamics(task, scale):
    eye = torch.eye(2)
    base = LinearDynamics(eye, task.dt * eye, scale * eye)
    return phase_augmented_dynamics(base, task.horizon)


def test_derived_control_cost_reaches_the_target_gain(point_mass):
    task, ensemble, dyn = point_mass
    c = control_cost_for_gain(ensemble, dyn, gain=0.9)
    assert typical_gain(ensemble, _dynamics(task, c)) == pytest.approx(0.9, abs=1e-6)
    # The gain falls with the control cost.
    gains = [typical_gain(ensemble, _dynamics(task, s)) for s in (0.01, 0.1, 1.0, 10.0)]
    assert gains == sorted(gains, reverse=True)
    with pytest.raises(ValueError, match=r"gain must lie in \(0, 1\)"):
        control_cost_for_gain(ensemble, dyn, gain=1.0)


def test_derived_control_cost_closes_the_lag_on_the_point_mass(point_mass):
    task, ensemble, dyn = point_mass

    def end_distance(scale: float) -> float:
        policy = EIOCPolicy(
            ensemble, _dynamics(task, scale), belief_filter=ModeBeliefFilter.sticky(2, 0.9)
        )
        policy.reset(batch_size=8)
        pos = 0.02 * torch.randn(8, 2, generator=torch.Generator().manual_seed(1))
        for t in range(task.horizon + 1):
            obs = torch.cat([pos, torch.full((8, 1), t / task.horizon)], -1)
            pos = pos + task.dt * policy.select_action(obs)
        return float((pos - torch.tensor([1.0, 0.0])).norm(dim=-1).max())

    lagging, tuned = end_distance(1.0), end_distance(control_cost_for_gain(ensemble, dyn))
    assert tuned < 0.5 * lagging and tuned < 0.05  # within the env's goal tolerance


def test_small_gain_warns(point_mass):
    task, ensemble, _ = point_mass
    with pytest.warns(UserWarning, match=r"closes only 0\.\d\d of the gap"):
        gain = warn_if_small_gain(ensemble, _dynamics(task, 100.0))
    assert gain < 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_if_small_gain(ensemble, _dynamics(task, 0.01))
    with pytest.raises(ValueError, match="threshold must lie"):
        warn_if_small_gain(ensemble, _dynamics(task, 1.0), threshold=0.0)


def test_bad_inputs(point_mass):
    task, ensemble, _ = point_mass
    with pytest.raises(TypeError, match="ensemble must be a CostToGoEnsemble"):
        step_gain(object(), _dynamics(task, 1.0))
    with pytest.raises(ValueError, match=r"dynamics.state_dim \(2\) must equal"):
        step_gain(ensemble, LinearDynamics(torch.eye(2), torch.eye(2), torch.eye(2)))


def test_tempered_belief_holds_at_the_goal_where_eq13_flips(point_mass):
    """Noisy rollouts that dwell at the goal (where both modes' costs coincide): with eq. (13)
    some beliefs flip after half-way, with the tempered update (the policy's default) none."""
    task, ensemble, dyn = point_mass
    tuned = _dynamics(task, control_cost_for_gain(ensemble, dyn))

    def flips(belief_filter: ModeBeliefFilter | None) -> tuple[int, float]:
        policy = EIOCPolicy(ensemble, tuned, belief_filter=belief_filter)
        policy.reset(batch_size=64)
        g = torch.Generator().manual_seed(1)
        pos = 0.02 * torch.randn(64, 2, generator=g)
        for t in range(task.horizon + 11):
            obs = torch.cat([pos, torch.full((64, 1), min(t / task.horizon, 1.0))], -1)
            pos = pos + task.dt * policy.select_action(obs) + 0.01 * torch.randn(64, 2, generator=g)
            if t == task.horizon // 2:
                half_way = policy.belief.argmax(-1)
        belief = policy.belief
        return int((belief.argmax(-1) != half_way).sum()), float(belief.max(-1).values.min())

    plain, plain_conf = flips(ModeBeliefFilter.sticky(2, 0.9))
    default = EIOCPolicy(ensemble, tuned).belief_filter
    assert default.tempering == 1.0
    tempered, tempered_conf = flips(None)  # the default filter
    assert plain > 0 and tempered == 0, (plain, tempered)
    assert tempered_conf > plain_conf
