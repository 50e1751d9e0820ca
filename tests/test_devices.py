"""Every module on every available device, in float32 and float64 (CUDA runs when present)."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import random_components

from torch_eioc import (
    CostToGoEnsemble,
    EIOCConfig,
    EnsembleIOC,
    LinearDynamics,
    ModeBeliefFilter,
    solve_lqr,
    transition_log_likelihood,
)
from torch_eioc.sim.point_mass import PointMassConfig, point_mass_demonstrations

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 1e-4, torch.float64: 1e-10}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_core_follows_device_and_dtype(device, dtype, gen):
    ref = CostToGoEnsemble(random_components(6, 3, gen, n_modes=2, n_members=3))
    ens = copy.deepcopy(ref).to(device=device, dtype=dtype)
    x = torch.randn(4, 5, 3, generator=gen, dtype=torch.float64)
    xd = x.to(device=device, dtype=dtype)
    for method in ("cost", "mode_costs", "responsibilities", "grad"):
        out = getattr(ens, method)(xd)
        assert out.device.type == device and out.dtype == dtype
        expected = getattr(ref, method)(x)
        torch.testing.assert_close(out.double().cpu(), expected, rtol=TOL[dtype], atol=TOL[dtype])
    eye = torch.eye(3, dtype=torch.float64)
    dyn = LinearDynamics(eye, 0.1 * eye[:, :2], torch.eye(2, dtype=torch.float64))
    ll = transition_log_likelihood(ens, dyn.to(device=device, dtype=dtype), xd[:, :-1], xd[:, 1:])
    assert ll.device.type == device and ll.dtype == dtype and bool(torch.isfinite(ll).all())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_learner_lqr_and_filter_on_device(device, dtype):
    demos, _ = point_mass_demonstrations(
        PointMassConfig(n_per_mode=4, horizon=10), generator=torch.Generator().manual_seed(0)
    )
    name = "float32" if dtype == torch.float32 else "float64"
    ens, _ = EnsembleIOC(
        EIOCConfig(state_trees=2, min_leaf=5, em_iters=1, device=device, dtype=name)
    ).fit(demos)
    assert ens.components.mean.device.type == device and ens.components.mean.dtype == dtype
    filt = ModeBeliefFilter.sticky(2).to(device=device, dtype=dtype)
    costs = torch.rand(3, 7, 2, dtype=dtype, device=device)
    belief = filt.filter(costs)
    assert belief.device.type == device and bool(torch.isfinite(belief).all())
    n, m, horizon = 3, 2, 5
    a = torch.eye(n, dtype=dtype, device=device).expand(horizon, n, n)
    b = torch.ones(horizon, n, m, dtype=dtype, device=device)
    q = torch.eye(n, dtype=dtype, device=device).expand(horizon, n, n)
    r = torch.eye(m, dtype=dtype, device=device).expand(horizon, m, m)
    sol = solve_lqr(a, b, q, r, x0=torch.ones(n, dtype=dtype, device=device))
    assert sol.u is not None and sol.u.device.type == device and sol.u.dtype == dtype
