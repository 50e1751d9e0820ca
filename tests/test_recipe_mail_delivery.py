"""Smoke test of recipes/mail_delivery.py on its quick configuration, and its helpers."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("lerobot.datasets")

import numpy as np

import recipes.mail_delivery as recipe
from recipes.mail_delivery import (
    VARIANTS,
    EvidenceVariant,
    MailRecipeConfig,
    MailReport,
    _arm,
    _clustering,
    _Data,
    _dataset,
    _parse,
    _peer_args,
    _Rollout,
    _VariantFilter,
    add_intent,
    cluster_panel,
    diagnose_failures,
    evidence_variants,
    load_report,
    main,
    push_aim,
    quick_config,
    render_panel,
    render_table,
    render_variants,
    rerun_eioc,
    train_peer,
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
    # the tempered-belief row is in the run; --eioc-only redoes the EIOC rows in place (on the
    # same seeds: the same outcomes) and adds a tempered row of another tau after them
    assert "EIOC, tempered belief (tau = 1)" in names
    again = rerun_eioc(quick_config(out_dir=str(tmp_path), tempered_row=2.0))
    for table, before in ((again.table2, report.table2), (again.table3, report.table3)):
        assert [r.name for r in table] == [*names, "EIOC, tempered belief (tau = 2)"]
        assert all(c.trials >= 1 for c in table[-1].cells)
        assert table[0].cells == before[0].cells and table[0].name == "EIOC (proposed)"
    assert again.config.tempered_row == 2.0
    eioc3 = again.table3[0]
    failed = eioc3.overall.trials - eioc3.overall.successes
    assert sum(f["failures"] for f in eioc3.failures) == failed
    assert load_report(tmp_path / "metrics.json").table3[0].failures == eioc3.failures
    # --intent-only adds the intent-gated rows after them, the other rows unchanged
    gated = add_intent(quick_config(out_dir=str(tmp_path)))
    assert gated.config.intent_row
    name = "EIOC, intent-gated tempered belief (tau = 1)"
    for table, before in ((gated.table2, again.table2), (gated.table3, again.table3)):
        assert [r.name for r in table] == [*(r.name for r in before), name]
        assert table[:-1] == before and all(c.trials >= 1 for c in table[-1].cells)
    assert name in (tmp_path / "table.md").read_text()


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
    with pytest.raises(ValueError, match="cluster_features"):
        MailRecipeConfig(cluster_features="velocity")


def test_cli_flags_reach_the_config(capsys):
    cfg, only = _parse(["--quick", "--reuse-peers", "--contiguous-seeds", "--peers", "act"])
    assert cfg.reuse_peers and cfg.contiguous_seeds and cfg.peers == ("act",) and only is None
    cfg, only = _parse(["--train-peer", "diffusion:large", "--diffusion-steps", "7"])
    assert only == "diffusion:large" and cfg.diffusion_steps == 7 and not cfg.reuse_peers
    cfg, only = _parse(["--train-peer", "act_long:large", "--act-long-steps", "9"])
    assert only == "act_long:large" and cfg.act_long_steps == 9 and cfg.act_steps == 2000
    assert _parse(["--peers", "act,act_long"])[0].peers == ("act", "act_long")
    assert _parse(["--clustering-only"])[1] == "clustering"
    assert _parse(["--peers-only"])[1] == "peers"
    assert _parse(["--tempered-only"])[1] == "tempered"
    assert _parse(["--eioc-only"])[1] == "eioc"
    assert _parse(["--evidence-variants"])[1] == "variants:"
    assert _parse(["--evidence-variants", "--variants", "intent,eq13"])[1] == "variants:intent,eq13"
    assert _parse(["--intent-only"])[1] == "intent"
    assert _parse(["--cluster-panel", "3:2"])[1] == "panel:3:2"
    assert _parse(["--cluster-panel", "4"])[1] == "panel:4:0"
    for bad in (
        ["--cluster-panel", "abc"],
        ["--cluster-panel", "3:-1"],
        ["--eioc-only", "--peers-only"],
        ["--evidence-variants", "--eioc-only"],
        ["--intent-only", "--eioc-only"],
        ["--variants", "intent"],
        ["--evidence-variants", "--variants", "intent,eq14"],
    ):
        with pytest.raises(SystemExit):
            _parse(bad)
    for flag in (
        ["--contiguous-seeds"],
        ["--reuse-peers"],
        ["--peers", "act"],
        ["--peers", "none"],
    ):
        with pytest.raises(SystemExit):
            _parse(["--evidence-variants", *flag])
        assert flag[0] in capsys.readouterr().err
    cfg = _parse(["--cluster-trees", "7", "--cluster-features", "position", "--cluster-gain",
                  "summed", "--cluster-candidates", "9"])[0]  # fmt: skip
    assert (cfg.cluster_trees, cfg.cluster_trees_large, cfg.cluster_candidates) == (7, 7, 9)
    assert cfg.cluster_features == "position" and not cfg.cluster_subspace_gain
    assert MailRecipeConfig().cluster_subspace_gain and _parse([])[0].cluster_subspace_gain


def test_act_long_is_act_with_its_own_steps_on_the_larger_dataset_only(tmp_path, monkeypatch):
    cfg = quick_config(out_dir=str(tmp_path), large_per_mode=2, act_steps=3, act_long_steps=11)
    act, long = _peer_args(cfg, "act"), _peer_args(cfg, "act_long")
    assert act[-1] == "--steps=3" and long[-1] == "--steps=11" and act[:-1] == long[:-1]
    assert "act_long" not in MailRecipeConfig().peers
    with pytest.raises(ValueError, match="act_long:large"):
        train_peer(cfg, "act_long", large=False)
    with pytest.raises(ValueError, match="act_long_steps"):
        MailRecipeConfig(act_long_steps=0)

    # add_peers: act_long gets one row per table (the larger dataset only), named by its steps;
    # ACT keeps its names and gets Table 3 on both datasets; training and lerobot-eval are
    # replaced by records of the calls
    def data(n: int) -> _Data:
        z = torch.zeros(n, 1)
        return _Data(f"mail_{n}", tmp_path, f"r{n}", torch.zeros(n, 3, 7), z, z, z, z)

    trained: list[tuple[str, str, list[str]]] = []

    def fake_train(c, peer, d, out):
        trained.append((peer, d.name, _peer_args(c, peer)))
        return tmp_path / f"{peer}_{d.name}", 7.0

    def fake_eval(c, checkpoint, table, seeds, out, tag):
        return torch.arange(len(seeds)) == 0

    report = MailReport(replace(cfg, peers=()))
    monkeypatch.setattr(recipe, "_open_report", lambda c: (tmp_path, report))
    monkeypatch.setattr(recipe, "_arm", lambda c: None)
    monkeypatch.setattr(recipe, "_dataset", lambda c, arm, per_mode, *a: data(3 * per_mode))
    monkeypatch.setattr(recipe, "_train_peer", fake_train)
    monkeypatch.setattr(recipe, "_eval_peer", fake_eval)
    out = recipe.add_peers(replace(cfg, peers=("act", "act_long"), reuse_peers=True))
    assert [(p, n) for p, n, _ in trained] == [
        ("act", "mail_12"),
        ("act", "mail_6"),
        ("act_long", "mail_6"),
    ]
    assert trained[2][2][-1] == "--steps=11" and trained[1][2][-1] == "--steps=3"
    assert [r.name for r in out.table2] == [
        "LeRobot ACT (12 demonstrations)",
        "LeRobot ACT (6 demonstrations)",
        "LeRobot ACT, 11 steps (6 demonstrations)",
    ]
    assert out.table2[2].notes.startswith("11 training steps in 7 s")
    assert [r.name for r in out.table3] == [
        "LeRobot ACT (12 demonstrations)",
        "LeRobot ACT (6 demonstrations)",
        "LeRobot ACT, 11 steps (6 demonstrations)",
    ]
    assert out.config.act_long_steps == 11 and out.config.peers == ("act", "act_long")
    assert out.table2[2].overall.successes == 1


def test_diffusion_long_is_diffusion_with_its_own_steps_lr_and_worker(tmp_path, monkeypatch):
    cfg = quick_config(
        out_dir=str(tmp_path), large_per_mode=2, diffusion_steps=3, diffusion_long_steps=13
    )
    base, long = _peer_args(cfg, "diffusion"), _peer_args(cfg, "diffusion_long")
    assert base[-1] == "--steps=3" and long[-1] == "--steps=13"
    # the same network and normalisation; only the learning rate and warm-up differ
    changed = {"--policy.scheduler_warmup_steps=20", "--steps=3"}
    assert [a for a in base if a not in changed] == [
        a
        for a in long
        if not a.startswith(("--policy.optimizer_lr=", "--policy.scheduler_warmup_steps="))
        and a != "--steps=13"
    ]
    assert f"--policy.optimizer_lr={recipe.DIFFUSION_LONG_LR}" in long
    assert f"--policy.scheduler_warmup_steps={recipe.DIFFUSION_LONG_WARMUP}" in long
    assert not any(a.startswith("--policy.optimizer_lr=") for a in base)
    assert "diffusion_long" not in MailRecipeConfig().peers
    with pytest.raises(ValueError, match="diffusion_long:large"):
        train_peer(cfg, "diffusion_long", large=False)
    with pytest.raises(ValueError, match="diffusion_long_steps"):
        MailRecipeConfig(diffusion_long_steps=0)
    cfg_cli, only = _parse(["--train-peer", "diffusion_long:large", "--diffusion-long-steps", "5"])
    assert only == "diffusion_long:large" and cfg_cli.diffusion_long_steps == 5
    assert cfg_cli.diffusion_steps == MailRecipeConfig().diffusion_steps

    # lerobot-train gets one data-loading worker for diffusion_long only, and the worker count
    # is part of the recorded settings (so reuse only matches a run trained with it)
    calls: list[list[str]] = []
    monkeypatch.setattr(recipe, "_cli", lambda name: name)
    monkeypatch.setattr(recipe, "_run_cli", lambda args, log: calls.append(args))
    d = _Data("mail_6", tmp_path, "r6", *(torch.zeros(1),) * 5)
    _, _ = recipe._train_peer(cfg, "diffusion_long", d, tmp_path)
    _, _ = recipe._train_peer(cfg, "diffusion", d, tmp_path)
    assert "--num_workers=1" in calls[0] and "--num_workers=0" in calls[1]
    info = json.loads(
        (tmp_path / "work" / "peers" / "diffusion_long_mail_6_train.json").read_text()
    )
    assert info["settings"]["workers"] == 1 and info["steps"] == 13
    plain = json.loads((tmp_path / "work" / "peers" / "diffusion_mail_6_train.json").read_text())
    assert "workers" not in plain["settings"]

    # add_peers: diffusion_long gets one row per table (the larger dataset only), named by its
    # steps and learning rate
    def data(n: int) -> _Data:
        z = torch.zeros(n, 1)
        return _Data(f"mail_{n}", tmp_path, f"r{n}", torch.zeros(n, 3, 7), z, z, z, z)

    trained: list[tuple[str, str]] = []

    def fake_train(c, peer, dd, out):
        trained.append((peer, dd.name))
        return tmp_path / f"{peer}_{dd.name}", 9.0

    report = MailReport(replace(cfg, peers=()))
    monkeypatch.setattr(recipe, "_open_report", lambda c: (tmp_path, report))
    monkeypatch.setattr(recipe, "_arm", lambda c: None)
    monkeypatch.setattr(recipe, "_dataset", lambda c, arm, per_mode, *a: data(3 * per_mode))
    monkeypatch.setattr(recipe, "_train_peer", fake_train)
    monkeypatch.setattr(
        recipe, "_eval_peer", lambda c, ck, table, seeds, o, tag: torch.arange(len(seeds)) < 2
    )
    out = recipe.add_peers(replace(cfg, peers=("diffusion", "diffusion_long"), reuse_peers=True))
    assert trained == [("diffusion", "mail_12"), ("diffusion", "mail_6"),
                       ("diffusion_long", "mail_6")]  # fmt: skip
    long_name = f"LeRobot Diffusion, 13 steps, lr {recipe.DIFFUSION_LONG_LR:g} (6 demonstrations)"
    assert [r.name for r in out.table2] == [
        "LeRobot Diffusion (12 demonstrations)",
        "LeRobot Diffusion (6 demonstrations)",
        long_name,
    ]
    assert [r.name for r in out.table3] == ["LeRobot Diffusion (12 demonstrations)", long_name]
    assert out.table2[2].notes.startswith("13 training steps in 9 s")
    assert out.config.diffusion_long_steps == 13
    assert out.table2[2].overall.successes == 2


def test_cluster_panel_rows_and_files(tmp_path):
    cfg = quick_config(out_dir=str(tmp_path), cluster_trees=10, large_per_mode=2)
    rows = cluster_panel(cfg, [0, 5], [1])
    assert [(r.n_demos, r.seed, r.trees) for r in rows] == [(12, 0, 10), (12, 5, 10), (6, 1, 20)]
    for r in rows:
        assert -0.5 <= r.ari_forest <= 1.0 and -0.5 <= r.ari_kmeans <= 1.0
        assert r.ari_kmeans_trees is not None and -0.5 <= r.ari_kmeans_trees <= 1.0
    saved = json.loads((tmp_path / "cluster_panel.json").read_text())
    assert [row["seed"] for row in saved["rows"]] == [0, 5, 1]
    assert saved["config"]["cluster_features"] == "distance"
    assert saved["config"]["n_per_mode"] == cfg.n_per_mode and saved["config"]["seed"] == cfg.seed
    assert saved["small_seeds"] == [0, 5] and saved["large_seeds"] == [1]
    text = (tmp_path / "cluster_panel.md").read_text()
    assert text == render_panel(rows, cfg)
    mean = (rows[0].ari_forest + rows[1].ari_forest) / 2
    low = min(rows[0].ari_forest, rows[1].ari_forest)
    assert f"| 12 | 2 | {mean:.3f} ({low:.3f}) |" in text
    # the panel's seed-0 dataset is the report's (recorded the same way, not written to disk)
    data = _dataset(cfg, _arm(cfg), cfg.n_per_mode, 0, tmp_path, "mail_12")
    main_row = _clustering(cfg, data, 10, 0)[0]
    assert (main_row.ari_forest, main_row.ari_kmeans) == (rows[0].ari_forest, rows[0].ari_kmeans)
    assert main_row.ari_kmeans_trees == rows[0].ari_kmeans_trees and main_row.seed == 0


def _scripted_rollout() -> _Rollout:
    """Three failed Table 3 trials with hand-set beliefs and tool paths (push at step 2, 3 steps).

    Layout: mailboxes 0, 1, 2 at x = 0, 1, 2 (y = 0); the tool moves along y = 0.5.
    """
    layout = np.zeros((6, 3))
    layout[3:, 0] = (0.0, 1.0, 2.0)
    one_hot = np.eye(3)
    # trial 0: robot 1, human 0; believes 1 until the push, 2 from its second step; the pushed
    # tool passes x = 1.9 (nearer mailbox 2 than mailbox 1), delivered to mailbox 2
    b0 = np.stack([one_hot[1]] * 3 + [one_hot[2]] * 4)
    x0 = np.array([1.0, 1.0, 1.2, 1.5, 1.9, 1.9, 2.0, 2.0])
    # trial 1: robot 2, human 1; believes 1 already before the push; the tool stays at x = 2
    b1 = np.stack([one_hot[2]] * 2 + [one_hot[1]] * 5)
    x1 = np.full(8, 2.0)
    # trial 2: robot 2, human 1; keeps mode 2 throughout; the push goes from x = 1.8 to 1.1
    b2 = np.stack([one_hot[2]] * 7)
    x2 = np.array([1.8, 1.8, 1.8, 1.5, 1.1, 1.1, 1.6, 2.0])
    tools = [np.stack([x, np.full(8, 0.5), np.zeros(8)], -1) for x in (x0, x1, x2)]
    return _Rollout(
        success=torch.tensor([False, False, False]),
        delivered=torch.tensor([2, 1, -1]),
        robot=torch.tensor([1, 2, 2]),
        human=torch.tensor([0, 1, 1]),
        tool=tools,
        belief=[b0, b1, b2],
        costs=[np.zeros((7, 3))] * 3,
        layouts=[np.repeat(layout[None], 8, 0)] * 3,
        push_step=torch.tensor([2, 2, 2]),
        moved_step=torch.tensor([-1, -1, -1]),
    )


def test_diagnose_failures_counts_a_scripted_case():
    cells = diagnose_failures(_scripted_rollout(), push_duration=3)
    assert [(c["robot"], c["human"]) for c in cells] == [(1, 0), (2, 1)]
    r1h0, r2h1 = cells
    assert r1h0["failures"] == 1 and r1h0["switched_in_push"] == 1 and r1h0["kept_mode"] == 0
    assert r1h0["lost_before_push"] == 0 and r1h0["delivered"] == {"2": 1}
    # closest approaches (y = 0.5): mailbox 2 at x = 1.9, hypot(0.1, 0.5); mailbox 1 at 1.2
    assert r1h0["push_nearer_other"] == 1
    # push_aim (see test_push_aim_counts_a_scripted_case): aimed nearer mailbox 1, the own
    assert (r1h0["pushed"], r1h0["aimed_other"], r1h0["failed_aimed_other"]) == (1, 0, 0)
    assert "aimed_other" not in r2h1  # a follow cell
    assert r2h1["failures"] == 2 and r2h1["lost_before_push"] == 1 and r2h1["kept_mode"] == 1
    assert r2h1["switched_in_push"] == 0 and r2h1["delivered"] == {"1": 1, "none": 1}
    # trial 2: hypot(0.1, 0.5) from mailbox 1 (x = 1.1) < hypot(0.2, 0.5) from mailbox 2 (1.8);
    # trial 1 stays at mailbox 2's x
    assert r2h1["push_nearer_other"] == 1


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


def test_push_aim_counts_a_scripted_case():
    roll = _scripted_rollout()
    # trial 0 (robot 1, human 0) at the push's first step: tool (1.2, 0.5), mailboxes at
    # x = 0, 1, 2 (y = 0). Angles from the direction to mailbox 0, (-1.2, -0.5):
    # mailbox 1 (-0.2, -0.5) and mailbox 2 (0.8, -0.5)
    to = np.array([[-1.2, -0.5], [-0.2, -0.5], [0.8, -0.5]])
    unit = to / np.linalg.norm(to, axis=-1, keepdims=True)
    assert unit[2] @ unit[0] < unit[1] @ unit[0]  # mailbox 1's direction is nearer
    robot, human = roll.robot.clone(), roll.human.clone()
    human[1:] = 0  # trials 1, 2 become robot 2, human 0
    roll = _Rollout(**{**roll.__dict__, "robot": robot, "human": human})
    cells = push_aim(roll)
    assert [(c["robot"], c["human"]) for c in cells] == [(1, 0), (2, 0)]
    assert cells[0] == {"robot": 1, "human": 0, "trials": 1, "aimed_other": 0,
                        "failed_aimed_other": 0, "failed_rest": 1}  # fmt: skip
    # trial 1 (tool at x = 2 = mailbox 2's x, the robot's own): towards mailbox 0 is (-2, -0.5),
    # mailbox 1 (-1, -0.5) is nearer in angle than mailbox 2 (0, -0.5): aimed nearer the other;
    # trial 2 (tool at x = 1.8): (-1.8, -0.5) vs (-0.8, -0.5) and (0.2, -0.5): the same
    assert cells[1]["trials"] == 2 and cells[1]["aimed_other"] == 2
    assert cells[1]["failed_aimed_other"] == 2 and cells[1]["failed_rest"] == 0


def _posterior(prior: np.ndarray, t: np.ndarray, likelihood: np.ndarray) -> np.ndarray:
    post = (prior @ t) * likelihood
    return post / post.sum(-1, keepdims=True)


def test_variant_filter_evidence_matches_closed_forms():
    t = np.array([[0.9, 0.05, 0.05], [0.1, 0.8, 0.1], [0.0, 0.3, 0.7]])
    prior = np.array([[0.2, 0.5, 0.3], [0.6, 0.3, 0.1]])
    costs = np.array([[3.0, 60.0, 1.0], [70.0, 65.0, 80.0]])
    kw = {"transition": torch.tensor(t), "learnable": False}
    log_prior = torch.tensor(prior).log()
    c = torch.tensor(costs)
    for kind, param, like in (
        ("outlier", 58.0, np.exp(-costs) + np.exp(-58.0)),
        ("mixture", 0.1, 0.9 * np.exp(-costs) + 0.1 / 3 * np.exp(-costs).sum(-1, keepdims=True)),
    ):
        filt = _VariantFilter(3, EvidenceVariant(kind, param), (None, None), **kw)
        want = _posterior(prior, t, like)
        for got in (filt.update(log_prior, c), filt.step(log_prior, c)):
            np.testing.assert_allclose(got.exp().numpy(), want, rtol=1e-10, atol=1e-14)
        got = filt.correct(log_prior, c).exp().numpy()
        np.testing.assert_allclose(got, _posterior(prior, np.eye(3), like), rtol=1e-10)
    # the oracle holds the frozen rows, the others get eq. 13
    filt = _VariantFilter(3, EvidenceVariant("oracle", 0.0), (None, None), **kw)
    filt.frozen = torch.tensor([True, False])
    got = filt.update(log_prior, c).exp().numpy()
    np.testing.assert_allclose(got[0], prior[0], rtol=1e-12)
    np.testing.assert_allclose(got[1], _posterior(prior, t, np.exp(-costs))[1], rtol=1e-10)
    with pytest.raises(TypeError, match="variant"):
        _VariantFilter(3, ("oracle", 0.0), (None, None), **kw)


@pytest.mark.parametrize(
    ("kind", "param", "match"),
    [
        ("psychic", 0.0, "kind"),
        ("outlier", float("nan"), "param"),
        ("outlier", "58", "param"),
        ("outlier", True, "param"),
        ("mixture", 0.0, r"param \(the mixture's ε\)"),
        ("mixture", 1.5, r"param \(the mixture's ε\)"),
        ("transition", 0.0, r"param \(the transition's σ²\)"),
        ("transition", -0.03, r"param \(the transition's σ²\)"),
        ("oracle", -1.0, r"param \(the oracle's"),
        ("oracle", 2.5, r"param \(the oracle's"),
    ],
)
def test_evidence_variant_rejects_bad_fields(kind, param, match):
    with pytest.raises(ValueError, match=match):
        EvidenceVariant(kind, param)


def test_evidence_variant_accepts_the_range_ends():
    for kind, param in (("outlier", -3.0), ("mixture", 1.0), ("mixture", 1e-9),
                        ("transition", 1e-9), ("oracle", 0), ("oracle", 10.0)):  # fmt: skip
        assert EvidenceVariant(kind, param).param == param


def test_variant_filter_transition_evidence_is_the_library_transition_likelihood():
    from torch_eioc.belief import ModeBeliefFilter, transition_mode_costs
    from torch_eioc.cost import QuadraticCostToGo
    from torch_eioc.dynamics import LinearDynamics
    from torch_eioc.ensemble import CostToGoEnsemble

    f64 = torch.float64
    comps = QuadraticCostToGo(  # 1-D, mode 0 with two components, mode 1 with one
        torch.tensor([[-1.0], [0.5], [2.0]], dtype=f64),
        torch.tensor([0.4, 0.8, 0.6], dtype=f64).view(3, 1, 1),
        log_weights=torch.tensor([0.2, 0.5, 0.3], dtype=f64).log(),
        mode_index=torch.tensor([0, 0, 1]),
    )
    ens = CostToGoEnsemble(comps)
    eye = torch.eye(1, dtype=f64)
    dyn = LinearDynamics(0.9 * eye, 0.7 * eye, eye, sigma2=0.3, floor=1e-9)
    xs = torch.tensor([[0.3], [-0.4], [1.1], [2.5]], dtype=torch.float64)
    kw = {"transition": torch.tensor([[0.9, 0.1], [0.2, 0.8]], dtype=torch.float64),
          "learnable": False}  # fmt: skip
    filt = _VariantFilter(2, EvidenceVariant("transition", 0.3), (ens, dyn), **kw)
    plain = ModeBeliefFilter(2, **kw)
    log_b = log_ref = plain.initial_log_belief()
    for i, x in enumerate(xs):
        filt.x = x
        with torch.no_grad():
            log_b = filt.update(log_b, ens.mode_costs(x), predict=i > 0)
            ref = ens.mode_costs(x) if i == 0 else transition_mode_costs(ens, dyn, xs[i - 1], x)
            log_ref = plain.update(log_ref, ref, predict=i > 0)
        torch.testing.assert_close(log_b, log_ref, rtol=1e-12, atol=1e-12)


def _check_evidence_dynamics(cfg, fit) -> None:
    """``_evidence_dynamics`` is the fit's at ``σ² = 1`` and a hand-built one at other ``σ²``."""
    from recipes.mail_delivery import N_FRAMES, _evidence_dynamics
    from torch_eioc import EIOCConfig
    from torch_eioc.features import frame_dynamics, phase_augmented_dynamics

    def by_hand(sigma2):
        dyn = frame_dynamics(N_FRAMES, cfg.dt, control_weight=cfg.control_weight, sigma2=sigma2)
        return phase_augmented_dynamics(dyn, cfg.horizon, phase_noise=EIOCConfig().phase_noise)

    same = _evidence_dynamics(fit, 1.0)
    assert torch.equal(same.noise_cov, fit.noise_cov) and torch.equal(same.B, fit.B)
    assert torch.equal(same.R, fit.R)
    torch.testing.assert_close(fit.noise_cov, by_hand(1.0).noise_cov, rtol=1e-12, atol=1e-15)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(4, fit.state_dim, dtype=torch.float64, generator=gen)
    torch.testing.assert_close(same.passive(x), fit.passive(x), rtol=0, atol=0)
    for sigma2 in (0.03, 0.003):
        ref = by_hand(sigma2)
        got = _evidence_dynamics(fit, sigma2)
        torch.testing.assert_close(got.noise_cov, ref.noise_cov, rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(got.passive(x), ref.passive(x), rtol=1e-12, atol=1e-15)
        assert not torch.allclose(got.noise_cov, fit.noise_cov)


def test_evidence_variants_stage_writes_its_table(tmp_path, monkeypatch):
    import recipes.mail_delivery as recipe

    envs: list[dict] = []
    tables: list[dict] = []
    bases: list = []
    rollout, variant_rows = recipe._rollout, recipe._variant_rows

    def spy_rollout(cfg, method, env_kwargs, seeds):
        envs.append(dict(env_kwargs))
        return rollout(cfg, method, env_kwargs, seeds)

    def spy_rows(*args):
        tables.append(variant_rows(*args))
        bases.append(args[1])
        return tables[-1]

    monkeypatch.setattr(recipe, "_rollout", spy_rollout)
    monkeypatch.setattr(recipe, "_variant_rows", spy_rows)
    cfg = quick_config(out_dir=str(tmp_path), members=2)
    rows = evidence_variants(cfg, ("eq13", "corrective"))
    assert [r.key for r in rows] == ["eq13", "corrective"]
    assert list(tables[0]) == list(VARIANTS)  # every listed variant has a row, in order
    eq13, corrective = rows
    assert len(eq13.table3.cells) == 9 and all(c.trials == 1 for c in eq13.table3.cells)
    assert eq13.table2 is not None and [c.trials for c in eq13.table2.cells] == [1, 1, 1]
    assert corrective.table2 is None  # a protocol of Table 3's human only
    assert len(corrective.table3.cells) == 9
    # rollouts: eq13's Table 3 (guide), its Table 2 (no human), the corrective Table 3
    assert len(envs) == 3
    assert envs[0].get("human_protocol", "guide") == "guide" and envs[0]["random_human"]
    assert "human_protocol" not in envs[1] and "random_human" not in envs[1]
    assert envs[2]["human_protocol"] == "correct" and envs[2]["random_human"]
    assert {k: v for k, v in envs[2].items() if k != "human_protocol"} == envs[0]
    text = (tmp_path / "evidence_variants.md").read_text()
    assert text == render_variants(rows, cfg) and "not run" in text
    saved = json.loads((tmp_path / "evidence_variants.json").read_text())
    assert [r["key"] for r in saved["rows"]] == ["eq13", "corrective"]
    assert saved["dev_seeds"] == {"2": 92000, "3": 93000}
    _check_evidence_dynamics(cfg, bases[0].dynamics)
    # a later run of another variant keeps the rows already in the file, in VARIANTS order
    (gated,) = evidence_variants(cfg, ("intent",))
    assert gated.table2 is not None and len(gated.table3.cells) == 9
    saved = json.loads((tmp_path / "evidence_variants.json").read_text())
    assert [r["key"] for r in saved["rows"]] == ["eq13", "corrective", "intent"]
    assert (tmp_path / "evidence_variants.md").read_text() == render_variants(
        [eq13, corrective, gated], cfg
    )
    with pytest.raises(ValueError, match="keys"):
        evidence_variants(cfg, ("eq14",))
    with pytest.raises(ValueError, match="contiguous_seeds"):
        evidence_variants(replace(cfg, contiguous_seeds=True), ("eq13",))
    with pytest.raises(ValueError, match="reuse_peers"):
        evidence_variants(replace(cfg, reuse_peers=True), ("eq13",))
