"""Smoke test of recipes/handwriting.py on its quick configuration."""

from __future__ import annotations

import json
import math

import pytest

pytest.importorskip("lerobot.datasets")
pytest.importorskip("pytorch_kinematics")

from recipes.handwriting import HandwritingRecipeConfig, main, quick_config, render_table


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("handwriting")
    return main(quick_config(out_dir=str(out))), out


def test_quick_run_writes_table_figures_and_dataset(quick):
    report, out = quick
    for name in ("table.md", "metrics.json", "fig14_adaptation.png", "belief.png", "styles.png",
                 "reproduction.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    info = json.loads(
        (out / "work" / "datasets" / "handwriting_D" / "meta" / "info.json").read_text()
    )
    cfg = quick_config()
    assert info["total_episodes"] == cfg.n_writers * cfg.demos_per_writer
    assert info["features"]["observation.state"]["shape"] == [7]
    assert info["features"]["observation.environment_state"]["shape"] == [5]
    table = (out / "table.md").read_text()
    assert table == render_table(report)
    assert "| condition | pushed: legible style B (success)" in table
    data = json.loads((out / "metrics.json").read_text())
    assert data["config"]["n_trials"] == cfg.n_trials and len(data["adaptation"]) == 3


def test_quick_run_metrics_are_sane(quick):
    report, _ = quick
    cfg = quick_config()
    assert [r.name for r in report.discovery] == ["D"]
    for r in report.discovery:
        assert -0.5 <= r.ari_eioc <= 1.0 and -0.5 <= r.ari_kmeans <= 1.0
    assert report.threshold > 0 and math.isfinite(report.threshold)
    assert [r.style for r in report.reproduction] == ["stem-first", "bowl-first"]
    for r in report.reproduction:
        assert r.correct.trials == cfg.n_repro
        assert 0 < r.dtw_mean < 0.1 and 0 < r.dtw_demos < 0.1
        assert 0 <= r.tracking_mean <= r.tracking_max < 1e-3  # commanded path tracked to < 1 mm
    names = [r.name.split(",")[0].split(" (")[0] for r in report.adaptation]
    assert names == ["EIOC", "fixed-mode tracker", "uniform T"]
    for r in report.adaptation:
        for rate in (r.adapted, r.kept, r.legible_push):
            assert rate is not None and rate.trials == cfg.n_trials
            assert 0 <= rate.low <= rate.rate <= rate.high <= 1
    # the spring-like tracker never yields to the push: never style B when pushed
    assert report.adaptation[1].adapted.successes == 0


def test_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="letters"):
        HandwritingRecipeConfig(letters=("Q",))
    with pytest.raises(ValueError, match="push_start"):
        HandwritingRecipeConfig(push_start=(50, 95))
    with pytest.raises(ValueError, match="peers"):
        HandwritingRecipeConfig(peers=("vqbet",))
    with pytest.raises(ValueError, match="episode_steps"):
        HandwritingRecipeConfig(episode_steps=10)
