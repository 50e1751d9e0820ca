"""Smoke test of recipes/mail_delivery.py on its quick configuration, and its helpers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("lerobot.datasets")

from recipes.mail_delivery import (
    MailRecipeConfig,
    _parse,
    add_tempered,
    load_report,
    main,
    quick_config,
    render_table,
    transition_per_step,
)


def test_quick_recipe_writes_both_tables(tmp_path):
    report = main(quick_config(out_dir=str(tmp_path)))
    names = [r.name for r in report.table2]
    assert names[0].startswith("EIOC") and names[1].startswith("baseline")
    assert [r.name for r in report.table3] == names
    for row in report.table2:
        assert len(row.cells) == 3 and all(c.trials >= 1 for c in row.cells)
    for row in report.table3:
        assert len(row.cells) == 9 and all(c.trials >= 1 for c in row.cells)
        assert row.overall.trials == sum(c.trials for c in row.cells)
    text = (tmp_path / "table.md").read_text()
    assert "### Table 2" in text and "### Table 3" in text and "R2 H1" in text
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert len(saved["table2"]) == len(report.table2) and len(saved["clustering"]) == 1
    assert -1.0 <= saved["clustering"][0]["ari_forest"] <= 1.0
    for name in ("fig18_clustering.png", "fig20_21_belief.png", "fig22_23_intervention.png",
                 "fig24_cost.png"):  # fmt: skip
        assert (tmp_path / name).stat().st_size > 1000, name
    # the datasets live under work/ (ignored by git) and metrics.json reads back to the report
    assert (tmp_path / "work" / "datasets" / "mail_12" / "meta" / "info.json").is_file()
    back = load_report(tmp_path / "metrics.json")
    assert back.config == report.config and render_table(back) == text
    # the tempered-belief row is in the run, and --tempered-only adds another tau to the report
    assert "EIOC, tempered belief (tau = 1)" in names
    again = add_tempered(quick_config(out_dir=str(tmp_path), tempered_row=2.0))
    for table in (again.table2, again.table3):
        assert [r.name for r in table] == [*names, "EIOC, tempered belief (tau = 2)"]
        assert all(c.trials >= 1 for c in table[-1].cells)
    assert again.config.tempered_row == 2.0


def test_transition_per_step_is_a_matrix_root():
    paper = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.8, 0.2], [0.0, 0.2, 0.8]], dtype=torch.float64)
    step = transition_per_step(paper, 0.1, 1.0)
    torch.testing.assert_close(torch.linalg.matrix_power(step, 10), paper)
    torch.testing.assert_close(step.sum(-1), torch.ones(3, dtype=torch.float64))
    # closed form of the 2 x 2 block: diagonal (1 + 0.6 ** 0.1) / 2
    assert abs(float(step[1, 1]) - (1 + 0.6**0.1) / 2) < 1e-12 and float(step[0, 1]) == 0.0
    torch.testing.assert_close(transition_per_step(paper, 1.0, 1.0), paper)
    with pytest.raises(ValueError, match="eigenvalues"):
        transition_per_step(torch.tensor([[0.0, 1.0], [1.0, 0.0]]), 0.1, 1.0)


def test_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="peers"):
        MailRecipeConfig(peers=("pi0",))
    with pytest.raises(ValueError, match="transition"):
        MailRecipeConfig(transition=((1.0, 0.0, 0.0), (0.0, 0.5, 0.6), (0.0, 0.2, 0.8)))
    with pytest.raises(ValueError, match="episode_steps"):
        MailRecipeConfig(episode_steps=10)


def test_cli_flags_reach_the_config():
    cfg, only = _parse(["--quick", "--reuse-peers", "--contiguous-seeds", "--peers", "act"])
    assert cfg.reuse_peers and cfg.contiguous_seeds and cfg.peers == ("act",) and only is None
    cfg, only = _parse(["--train-peer", "diffusion:large", "--diffusion-steps", "7"])
    assert only == "diffusion:large" and cfg.diffusion_steps == 7 and not cfg.reuse_peers
    assert _parse(["--clustering-only"])[1] == "clustering"
    assert _parse(["--peers-only"])[1] == "peers"
    assert _parse(["--tempered-only"])[1] == "tempered"


def test_mail_notebook_is_saved_with_outputs_and_linked_from_the_readme():
    root = Path(__file__).resolve().parents[1]
    cells = json.loads((root / "notebooks" / "03_mail_delivery.ipynb").read_text())["cells"]
    code = [c for c in cells if c["cell_type"] == "code"]
    assert code and all(c["execution_count"] is not None for c in code), "saved executed"
    outputs = [o for c in code for o in c["outputs"]]
    assert not [o for o in outputs if o["output_type"] == "error"]
    assert sum("image/png" in o.get("data", {}) for o in outputs) >= 4  # the recipe figures
    readme = (root / "README.md").read_text()
    assert "(notebooks/03_mail_delivery.ipynb)" in readme and "results/mail_delivery" in readme
