"""Smoke test of recipes/pendulum.py on its quick configuration, plus its small building blocks."""

from __future__ import annotations

import json
import math

import pytest
import torch
from conftest import random_ensemble

from recipes.pendulum import (
    PendulumRecipeConfig,
    main,
    periodic_ensemble,
    quick_config,
)


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("pendulum")
    return main(quick_config(out_dir=str(out))), out


def test_quick_run_writes_files_and_sane_metrics(quick_report):
    report, out = quick_report
    names = {
        "fig08_cost_maps.png",
        "fig10_error_time.png",
        "fig11_trajectories.png",
        "fig12_trajectory_error.png",
        "fig13_accumulated_cost.png",
        "table.md",
        "metrics.json",
    }
    assert names <= {p.name for p in out.iterdir()}
    for name in names:
        assert (out / name).stat().st_size > 0
    cfg = quick_config()
    # One row per learner and M, plus the original-data row.
    assert len(report.methods) == 3 * len(cfg.members) + 1
    for row in report.methods:
        for value in (row.pearson, row.spearman, row.reconstruction_error, row.affine_fit_error):
            assert value is not None and math.isfinite(value)
        assert -1.0 <= row.pearson <= 1.0
        assert row.reconstruction_error >= 0
        assert row.temperature in cfg.temperatures
        assert row.trajectory_error is not None and 0 <= row.trajectory_error < 20
        assert row.accumulated_cost is not None and row.accumulated_cost > 0
    # The learned map is positively correlated with the true cost-to-go.
    assert report.find("EIOC", max(cfg.members)).pearson > 0
    assert report.find("optimal").trajectory_error == 0.0
    assert [r.damping for r in report.table1] == list(cfg.dampings)
    for r in report.table1:
        for mean, std in (r.eioc, r.svr_policy, r.svr_next_state):
            assert math.isfinite(mean) and mean >= 0 and std >= 0
    data = json.loads((out / "metrics.json").read_text())
    assert data["config"]["members"] == list(cfg.members)
    assert "| damping b |" in (out / "table.md").read_text()


def test_periodic_ensemble_sums_the_images(gen):
    ens = random_ensemble(5, 2, gen)
    per = periodic_ensemble(ens, period=2 * math.pi)
    x = torch.randn(7, 2, generator=gen, dtype=torch.float64)
    shifts = torch.tensor([-2 * math.pi, 0.0, 2 * math.pi], dtype=torch.float64)
    images = x.unsqueeze(-2) + torch.stack([shifts, torch.zeros(3, dtype=torch.float64)], -1)
    # -log of the mean of the image densities (the weights are renormalised over 3K).
    expected = -torch.logsumexp(-ens.cost(images), dim=-1) + math.log(3.0)
    torch.testing.assert_close(per.cost(x), expected, rtol=1e-10, atol=1e-10)
    # Periodic in the first coordinate, up to the truncation to one image on either side.
    assert per.n_components == 15 and per.n_members == ens.n_members


def test_bad_config():
    with pytest.raises(ValueError, match="n_train"):
        PendulumRecipeConfig(n_train=200, n_trajectories=200)
    with pytest.raises(ValueError, match="temperatures"):
        PendulumRecipeConfig(temperatures=(0.0,))
    with pytest.raises(ValueError, match="members"):
        PendulumRecipeConfig(members=())
    with pytest.raises(ValueError, match="period"):
        periodic_ensemble(random_ensemble(2, 2, torch.Generator().manual_seed(0)), period=0.0)


def test_quick_run_compares_the_controllers(quick_report):
    report, out = quick_report
    names = [c["controller"] for c in report.controllers]
    from recipes.pendulum import CONTROLLERS

    assert names == ["optimal (value iteration)", *CONTROLLERS]
    for c in report.controllers:
        assert 0 <= c["swung_up"] <= c["starts"] and math.isfinite(c["trajectory_error"])
    assert "| soft_min |" in (out / "table.md").read_text()


def test_swung_up_detects_the_upright_rest():
    from recipes.pendulum import swung_up

    t = torch.linspace(0, 1, 30, dtype=torch.float64)
    upright = torch.stack([math.pi + 2 * math.pi + 0.01 * t, 0.1 * t], -1)  # wrapped, at rest
    hanging = torch.stack([0.0 * t, 0.0 * t], -1)
    spinning = torch.stack([math.pi + 0.0 * t, 5.0 + 0.0 * t], -1)
    assert swung_up(torch.stack([upright, hanging, spinning])).tolist() == [True, False, False]
