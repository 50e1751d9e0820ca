"""Smoke test of recipes/pendulum_ablation.py on its quick configuration."""

from __future__ import annotations

import json
import math

import pytest

from recipes.pendulum_ablation import AblationConfig, main, quick_config


def test_quick_ablation_writes_its_tables(tmp_path):
    cfg = quick_config(out_dir=str(tmp_path))
    rows = main(cfg)
    # 3 data sets x (MEIOC x 2 EM + passive-weighted x 2 EM + exact) + one sweep row each.
    assert len(rows) == 3 * 6
    assert all(math.isfinite(r.pearson) and -1 <= r.pearson <= 1 for r in rows)
    text = (tmp_path / "ablation.md").read_text()
    assert "passive_weighted" in text and "yin2016-sampler" in text and "σ² sweep" in text
    saved = json.loads((tmp_path / "ablation.json").read_text())
    assert len(saved["rows"]) == len(rows)
    # The passive weighting changes the fit: it is not MEIOC under another name.
    pw = next(r for r in rows if r.variant == "passive_weighted" and r.em_iters == 0)
    me = next(r for r in rows if r.variant == "MEIOC" and r.em_iters == 0)
    assert pw.pearson != me.pearson


def test_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="variants"):
        AblationConfig(variants=("svr",))
    with pytest.raises(ValueError, match="sigma2"):
        AblationConfig(sigma2=0.0)
