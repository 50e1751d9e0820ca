from __future__ import annotations

import pytest

from recipes.point_mass_controllers import CONTROLLERS, ControllersConfig, main


def test_quick_comparison_runs_and_both_controllers_reach_the_goal():
    results = main(ControllersConfig(n_per_mode=5, n_episodes=6, noise_std=0.0))
    assert set(results) == set(CONTROLLERS)
    for row in results.values():
        assert 0.0 <= row["success"] <= 1.0 and row["latency_floors"] > 0 and row["threads"] == 1
        assert row["final_distance"] < 0.1 and row["smoothness"] >= 0
    with pytest.raises(ValueError, match="ControllersConfig"):
        ControllersConfig(n_episodes=0)
