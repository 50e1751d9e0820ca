"""The ``eioc`` LeRobot policy and the ``eioc_point_mass`` env, in Python and through the CLIs.

The command-line tests (``test_cli_*``; select them with ``-k cli``) run ``lerobot-train`` and
``lerobot-eval`` from the interpreter's ``bin`` folder on CPU, offline, on a small local dataset.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot.policies")
pytest.importorskip("gymnasium")

from lerobot.configs import PreTrainedConfig
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.envs import make_env
from lerobot.envs.configs import EnvConfig
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors

from torch_eioc.data.lerobot import load_demonstrations, save_demonstrations
from torch_eioc.dynamics import LinearDynamics, transition_log_likelihood
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.integrations.lerobot import (
    EIOCPointMassEnvConfig,
    LeRobotEIOCConfig,
    LeRobotEIOCPolicy,
)
from torch_eioc.intent import IntentGate
from torch_eioc.learn import EnsembleIOC
from torch_eioc.sim.point_mass import PointMassConfig, point_mass_demonstrations

REPO = "local/point_mass"
SMALL = dict(n_modes=2, state_trees=4, trajectory_trees=10, em_iters=3)
DISCOVER = "--env.discover_packages_path=torch_eioc.integrations.lerobot"


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    demos, _ = point_mass_demonstrations(
        PointMassConfig(n_per_mode=4, horizon=20),
        generator=torch.Generator().manual_seed(3),
        dtype=torch.float32,
    )
    root = tmp_path_factory.mktemp("lerobot") / "point_mass"
    save_demonstrations(demos, REPO, root=root)
    return root


@pytest.fixture(scope="module")
def meta(dataset_root) -> LeRobotDatasetMetadata:
    return LeRobotDatasetMetadata(REPO, root=dataset_root)


def _config(**overrides) -> LeRobotEIOCConfig:
    return LeRobotEIOCConfig(**{**SMALL, "device": "cpu", "push_to_hub": False, **overrides})


@pytest.fixture(scope="module")
def policy(meta) -> LeRobotEIOCPolicy:
    return make_policy(_config(), ds_meta=meta)


def _dataset(root, pairs=True):
    delta = {"observation.state": [0.0, 0.05]} if pairs else None
    return LeRobotDataset(REPO, root=root, delta_timestamps=delta, video_backend="pyav")


def _batch(dataset_root):
    ds = _dataset(dataset_root)
    # Every fifth frame and every episode's last frame (21 frames per episode: padded pairs).
    index = [i for i in range(len(ds)) if i % 5 == 0 or i % 21 == 20]
    return torch.utils.data.default_collate([ds[i] for i in index])


# ---------------------------------------------------------------------- registration, config
def test_types_are_registered():
    assert "eioc" in PreTrainedConfig.get_known_choices()
    assert get_policy_class("eioc") is LeRobotEIOCPolicy
    assert EnvConfig.get_choice_class("eioc_point_mass") is EIOCPointMassEnvConfig


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"normalization_mapping": {"STATE": "LOG"}}, "is not a valid NormalizationMode"),
        ({"chunk_size": 0}, "chunk_size must be at least 1"),
        ({"mode_names": ["a", "a"]}, "must not repeat"),
        ({"controller": "greedy"}, "controller must be one of"),
        ({"controller": "fixed"}, "mode must be a non-negative int"),
        ({"belief_transition": "random"}, "belief_transition must be one of"),
        ({"nll_weight": 0.0, "action_weight": 0.0}, "not both zero"),
        ({"n_modes": 0}, "n_modes must be at least 1"),
        ({"dynamics": "pendulum"}, "dynamics must be one of"),
        ({"dt": -1.0}, "dt must be positive"),
        ({"control_cost": "manual"}, "control_cost must be a positive float or 'auto'"),
        ({"control_cost": -1.0}, "control_cost must be positive"),
        ({"belief_tempering": 0.0}, "belief_tempering must be positive"),
        ({"intent_gate": True}, "intent_threshold must be a positive float with intent_gate"),
        ({"intent_threshold": 0.0}, "intent_threshold must be positive"),
        ({"intent_hold": -1}, "intent_hold must be at least 0"),
        ({"intent_min_transition": 1.0}, r"intent_min_transition must lie in \(0, 1\)"),
        ({"intent_min_transition": 0.0}, r"intent_min_transition must lie in \(0, 1\)"),
        ({"intent_compatible": "switch"}, "intent_compatible must be one of"),
        ({"intent_own": "follow"}, "intent_own must be one of"),
        (
            {"intent_gate": True, "intent_threshold": 0.1, "compile_step": True},
            "intent_gate=True runs the eager step: it needs compile_step=False",
        ),
        (
            {
                "intent_gate": True,
                "intent_threshold": 0.1,
                "intent_goal_phase": 1.0,
                "phase_feature": False,
            },
            "intent_goal_phase=1.0 needs phase_feature=True",
        ),
    ],
)
def test_config_rejects_bad_fields(overrides, match):
    with pytest.raises(ValueError, match=match):
        _config(**overrides)


def test_features_are_validated():
    cfg = _config()
    with pytest.raises(ValueError, match=r"needs the input feature 'observation\.state'"):
        LeRobotEIOCPolicy(cfg)
    with pytest.raises(TypeError, match="config must be a LeRobotEIOCConfig"):
        LeRobotEIOCPolicy(object())


# ---------------------------------------------------------------------- initial fit
def test_init_runs_the_em_fit_on_the_dataset(policy, dataset_root):
    cfg = policy.config
    assert cfg.dt == pytest.approx(0.05) and cfg.horizon == 20 and cfg.dataset_fps == 20.0
    ensemble = policy.model.ensemble
    assert ensemble.n_modes == 2 and ensemble.dim == 3  # (x, y, phase)
    # Oracle: Algorithm 2 run directly on the same demonstrations and dynamics.
    demos = load_demonstrations(REPO, root=dataset_root, action_key=None)
    eye = torch.eye(2)
    direct, _ = EnsembleIOC(cfg.eioc_config()).fit(demos, LinearDynamics(eye, 0.05 * eye, eye))
    torch.testing.assert_close(ensemble.components.mean, direct.components.mean, rtol=0, atol=0)
    torch.testing.assert_close(
        ensemble.components.log_weights(), direct.components.log_weights(), rtol=0, atol=0
    )
    assert policy.fit_report is not None and policy.fit_report.components_per_mode


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cum = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cum, 0.5 * cum[-1])])


def test_auto_control_cost_is_the_documented_gain_09_cost(policy):
    """``control_cost="auto"``: the weighted median over the components of the mean eigenvalue
    of ``(c I + Bᵀ Λ_k B)⁻¹ Bᵀ Λ_k B`` is 0.9, and ``Σ0`` is that of the unit-cost fit."""
    cfg = policy.config
    c = cfg.control_cost
    assert isinstance(c, float) and cfg.noise_scale == pytest.approx(c, rel=1e-12)
    comps = policy.model.ensemble.components
    precision = comps.precision().detach().double().numpy()  # (K, 3, 3), over [x, y, φ]
    B = np.zeros((3, 2))
    B[:2] = 0.05 * np.eye(2)  # dt·I, no phase row
    H = np.einsum("di,kde,ej->kij", B, precision, B)  # Bᵀ Λ_k B (K, 2, 2), R = I the unit
    lam = np.linalg.eigvalsh(H)
    gains = (lam / (c + lam)).mean(-1)  # eigenvalues of (cI + H)^-1 H, per component
    weights = comps.log_weights().exp().detach().double().numpy()
    assert _weighted_median(gains, weights) == pytest.approx(0.9, abs=1e-6)
    dyn = policy.model.dynamics
    torch.testing.assert_close(dyn.R, c * torch.eye(2))
    # Σ0 = σ² B R⁻¹ Bᵀ + floor·I of the unit-cost fit: 0.05² I on (x, y)
    torch.testing.assert_close(dyn.noise_cov[:2, :2], (0.05**2 + cfg.noise_floor) * torch.eye(2))


def test_auto_control_cost_reaches_the_goal_where_the_unit_cost_lags(policy, tmp_path):
    policy.save_pretrained(tmp_path / "ckpt")
    unit_cfg = PreTrainedConfig.from_pretrained(
        tmp_path / "ckpt", cli_overrides=["--control_cost=1.0", "--noise_scale=1.0"]
    )
    unit = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=unit_cfg)
    torch.testing.assert_close(unit.model.dynamics.R, torch.eye(2))
    x0 = 0.02 * torch.randn(8, 2, generator=torch.Generator().manual_seed(0))
    final = {}
    for name, p in (("auto", policy), ("unit", unit)):
        p.reset()
        x = x0.clone()
        for _ in range(p.config.horizon + 1):
            x = x + p.config.dt * p.select_action({"observation.state": x})
        final[name] = float((x - torch.tensor([1.0, 0.0])).norm(dim=-1).max())
    policy.reset()
    # measured: auto 0.013, R = I 0.074 from the goal after T + 1 steps
    assert final["auto"] < 0.03 < 0.05 < final["unit"], final


def test_empty_policy_needs_weights(meta):
    empty = LeRobotEIOCPolicy(make_policy(_config(), ds_meta=meta).config)
    with pytest.raises(RuntimeError, match="no ensemble yet"):
        empty.select_action({"observation.state": torch.zeros(1, 2)})
    with pytest.raises(ValueError, match="not an eioc policy checkpoint"):
        empty.load_state_dict({"weight": torch.zeros(1)})


# ---------------------------------------------------------------------- save / load
def test_save_load_reproduces_actions_exactly(policy, tmp_path):
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.horizon == policy.config.horizon and loaded.config.dt == policy.config.dt
    assert loaded.state_dict().keys() == policy.state_dict().keys()
    for key, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    obs = torch.tensor([[0.01, -0.02], [0.0, 0.03], [0.02, 0.0]])
    policy.reset()
    loaded.reset()
    for _ in range(5):
        a = policy.select_action({"observation.state": obs})
        b = loaded.select_action({"observation.state": obs})
        assert a.shape == (3, 2) and torch.equal(a, b)
        obs = obs + 0.05 * a
    assert torch.equal(policy.model.belief, loaded.model.belief)
    assert loaded.predict_action_chunk({"observation.state": obs}).shape == (3, 1, 2)


def test_loaded_policy_follows_config_overrides(policy, tmp_path):
    policy.save_pretrained(tmp_path / "ckpt")
    overrides = ["--controller=mixture", "--belief_transition=identity"]
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt", cli_overrides=overrides)
    loaded = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)
    assert loaded.model.controller == "mixture"
    torch.testing.assert_close(
        loaded.model.belief_filter.transition_matrix(), torch.eye(2), rtol=0, atol=1e-6
    )
    for key in ("mean", "raw_scale_tril", "weight_logits"):
        name = f"model.ensemble.components.{key}"
        assert torch.equal(loaded.state_dict()[name], policy.state_dict()[name])


def test_compile_step_reaches_the_model(policy, tmp_path):
    with pytest.raises(TypeError, match=r"compile_step must be a bool \(True or False\), got str"):
        _config(compile_step="yes")
    assert policy.config.compile_step is False and policy.model.compile_step is False
    policy.save_pretrained(tmp_path / "ckpt")
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt", cli_overrides=["--compile_step=true"])
    loaded = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)
    assert loaded.config.compile_step is True and loaded.model.compile_step is True


def test_belief_evidence_reaches_the_model(policy, tmp_path):
    with pytest.raises(ValueError, match=r"belief_evidence must be one of"):
        _config(belief_evidence="likelihood")
    assert policy.config.belief_evidence == "state" and policy.model.evidence == "state"
    policy.save_pretrained(tmp_path / "ckpt")
    cfg = PreTrainedConfig.from_pretrained(
        tmp_path / "ckpt", cli_overrides=["--belief_evidence=transition"]
    )
    loaded = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)
    assert loaded.config.belief_evidence == "transition" and loaded.model.evidence == "transition"
    loaded.reset()
    x = 0.02 * torch.randn(4, 2, generator=torch.Generator().manual_seed(1))
    for _ in range(loaded.config.horizon + 1):
        x = x + loaded.config.dt * loaded.select_action({"observation.state": x})
    assert float((x - torch.tensor([1.0, 0.0])).norm(dim=-1).max()) < 0.1


def test_intent_gate_fields_are_type_checked():
    with pytest.raises(TypeError, match=r"intent_gate must be a bool \(True or False\), got str"):
        _config(intent_gate="yes")
    with pytest.raises(TypeError, match="intent_hold must be an int, got float"):
        _config(intent_hold=2.5)


def _gated(policy, tmp_path, overrides):
    policy.save_pretrained(tmp_path / "ckpt")
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt", cli_overrides=overrides)
    return LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)


def test_intent_gate_reaches_the_model_with_the_configured_values(policy, tmp_path):
    assert policy.config.intent_gate is False and policy.model.intent_gate is None
    overrides = [
        "--intent_gate=true",
        "--intent_threshold=0.25",
        "--intent_hold=4",
        "--intent_goal_phase=1.0",
        "--intent_min_transition=0.01",
        "--intent_compatible=follow",
        "--intent_own=predict",
    ]
    gate = _gated(policy, tmp_path, overrides).model.intent_gate
    assert isinstance(gate, IntentGate)
    assert (gate.threshold, gate.hold, gate.goal_phase, gate.min_transition) == (0.25, 4, 1.0, 0.01)
    assert (gate.compatible, gate.own) == ("follow", "predict")
    defaults = _gated(policy, tmp_path, ["--intent_gate=true", "--intent_threshold=0.5"])
    gate = defaults.model.intent_gate  # IntentGate's own defaults
    reference = IntentGate(threshold=0.5)
    assert isinstance(gate, IntentGate) and repr(gate) == repr(reference)


def test_disabled_intent_gate_leaves_the_actions_bit_identical(policy, tmp_path):
    """An older checkpoint (no intent fields) and one with unused intent fields act alike."""
    policy.save_pretrained(tmp_path / "old")
    config_file = tmp_path / "old" / "config.json"
    fields = json.loads(config_file.read_text())
    assert "intent_gate" in fields
    old = {k: v for k, v in fields.items() if not k.startswith("intent_")}
    config_file.write_text(json.dumps(old))
    before = LeRobotEIOCPolicy.from_pretrained(tmp_path / "old")
    unused = ["--intent_gate=false", "--intent_threshold=1e-6", "--intent_hold=3"]
    after = _gated(policy, tmp_path, unused)
    assert before.model.intent_gate is None and after.model.intent_gate is None
    before.reset()
    after.reset()
    x = 0.02 * torch.randn(3, 2, generator=torch.Generator().manual_seed(2))
    for t in range(8):
        a = before.select_action({"observation.state": x})
        b = after.select_action({"observation.state": x})
        assert torch.equal(a, b), t
        x = x + before.config.dt * a + (0.1 if t == 3 else 0.0)  # a push: no gate either way
    assert torch.equal(before.model.belief, after.model.belief)


def test_intent_gate_gates_a_push_the_transition_forbids(policy, tmp_path):
    """With ``T = I`` a push away from the believed mode is gated, one along it is compatible.

    Both rows follow the believed mode (the upper path) to step 6, then one is pushed up (its
    own mode: compatible, decision 1) and one down (the lower mode, which ``T = I`` forbids:
    gated, decision 2) for ``1 + hold`` steps; unpushed steps have no disturbance (0).
    """
    hold = 2
    overrides = ["--belief_transition=identity", "--intent_gate=true"]
    gated = _gated(
        policy, tmp_path, [*overrides, "--intent_threshold=0.05", f"--intent_hold={hold}"]
    )
    gated.reset()
    x = torch.zeros(2, 2)
    decisions = []
    for t in range(12):
        a = gated.select_action({"observation.state": x})
        decisions.append(gated.model.gate_decision.tolist())
        x = x + gated.config.dt * a
        if t == 6:
            x = x + torch.tensor([[0.0, 0.15], [0.0, -0.15]])
    believed = int(gated.model.belief.argmax(-1)[0])
    assert believed == 1 and float(x[0, 1]) > 0.2  # the upper path
    assert decisions == [[0, 0]] * 7 + [[1, 2]] * (1 + hold) + [[0, 0]] * (12 - 8 - hold)


def test_lqr_controller_override_reaches_the_goal(policy, tmp_path):
    policy.save_pretrained(tmp_path / "ckpt")
    overrides = ["--controller=lqr", "--control_bound=3.0"]
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt", cli_overrides=overrides)
    loaded = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)
    assert loaded.model.controller == "lqr" and loaded.model.lqr is not None
    loaded.reset()
    x = torch.tensor([[0.01, -0.02], [0.0, 0.03]])
    for _ in range(loaded.config.horizon + 5):
        u = loaded.select_action({"observation.state": x})
        assert u.shape == (2, 2) and float(u.abs().max()) <= 3.0 + 1e-6
        x = x + loaded.config.dt * u
    assert float((x - torch.tensor([1.0, 0.0])).norm(dim=-1).max()) < 0.1
    with pytest.raises(ValueError, match="phase_feature"):
        _config(controller="lqr", phase_feature=False)


# ---------------------------------------------------------------------- training loss
def test_forward_is_the_eq7_nll_of_the_pairs(policy, dataset_root):
    batch = _batch(dataset_root)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=None)
    batch = pre(batch)
    loss, info = policy.forward(batch)
    # Oracle: the eq. (7) likelihood of the phase-augmented pairs, padded pairs dropped.
    state, pad = batch["observation.state"], batch["observation.state_is_pad"][:, 1]
    frame = torch.round(batch["timestamp"].double() * 20).float()
    horizon = policy.config.horizon
    x = torch.cat([state[:, 0], (frame / horizon)[:, None]], -1)[~pad]
    x_next = torch.cat([state[:, 1], ((frame + 1) / horizon)[:, None]], -1)[~pad]
    eye = torch.eye(2)
    dyn = phase_augmented_dynamics(LinearDynamics(eye, 0.05 * eye, eye), horizon)
    expected = -transition_log_likelihood(policy.model.ensemble, dyn, x, x_next).mean()
    assert bool(pad.any()) and bool((~pad).any())
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-5)
    assert info["nll"] == pytest.approx(float(expected.detach()), rel=1e-5)
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (state.shape[0],)
    torch.testing.assert_close(per_sample.mean(), loss)
    loss.backward()
    grads = [p.grad for p in policy.get_optim_params()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert any(bool(g.abs().sum() > 0) for g in grads)
    policy.zero_grad()


def test_action_loss_term(meta, dataset_root):
    pol = make_policy(_config(nll_weight=0.0, action_weight=1.0), ds_meta=meta)
    ds = _dataset(dataset_root, pairs=False)
    batch = torch.utils.data.default_collate([ds[i] for i in range(0, 60, 3)])
    loss, info = pol.forward(batch)
    assert set(info) == {"action_mse"} and bool(torch.isfinite(loss))
    loss.backward()
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in pol.parameters())


# ---------------------------------------------------------------------- environment
def test_env_builds_through_lerobot_and_succeeds_with_demo_velocities():
    cfg = EIOCPointMassEnvConfig(episode_length=40)
    envs = make_env(cfg, n_envs=2)
    env = envs["eioc_point_mass"][0]
    obs, _ = env.reset(seed=[0, 1])
    assert obs["agent_pos"].shape == (2, 2)
    done = np.zeros(2, dtype=bool)
    for t in range(20):  # the mode-0 path of point_mass_demonstrations, 20 steps
        phase = np.array([t / 20, (t + 1) / 20])
        velocity = np.diff(np.stack([phase, 0.5 * np.sin(np.pi * phase)], -1), axis=0)[0] * 20
        obs, reward, terminated, _, _ = env.step(np.tile(velocity, (2, 1)))
        done |= terminated
    assert done.all() and reward.tolist() == [1.0, 1.0]
    assert env.call("render")[0].shape == (96, 96, 3)
    env.close()


def test_env_bad_arguments():
    from torch_eioc.sim.point_mass_env import PointMassEnv

    with pytest.raises(ValueError, match="dt must be positive"):
        PointMassEnv(dt=0.0)
    with pytest.raises(ValueError, match="render_size must be an even int"):
        PointMassEnv(render_size=15)
    env = PointMassEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be a finite array of shape \(2,\)"):
        env.step(np.array([np.nan, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match="episode_length must be a positive int"):
        EIOCPointMassEnvConfig(episode_length=0)


# ---------------------------------------------------------------------- command line
def _cli(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed next to {sys.executable}")
    return found


def _run(args: list[str], tmp: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [*args, DISCOVER], cwd=tmp, env=env, capture_output=True, text=True, timeout=240
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    # No tracebacks (torchcodec without FFmpeg used to print ~100 lines of them).
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr[:3000]
    return proc


@pytest.fixture(scope="module")
def trained(dataset_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    _run(
        [
            _cli("lerobot-train"),
            "--policy.type=eioc",
            *(f"--policy.{key}={value}" for key, value in SMALL.items()),
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={REPO}",
            f"--dataset.root={dataset_root}",
            f"--output_dir={out}",
            "--steps=20",
            "--batch_size=64",
            "--log_freq=5",
            "--save_freq=20",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
        out.parent,
    )
    return out / "checkpoints" / "last" / "pretrained_model"


def _full_nll(policy: LeRobotEIOCPolicy, dataset_root: Path) -> float:
    ds = _dataset(dataset_root)
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    with torch.no_grad():
        return float(policy.forward(batch)[0])


def test_cli_train_decreases_the_loss(trained, meta, dataset_root):
    assert (trained / "model.safetensors").is_file()
    config = json.loads((trained / "config.json").read_text())
    assert config["type"] == "eioc" and config["horizon"] == 20 and config["dt"] == 0.05
    tuned = LeRobotEIOCPolicy.from_pretrained(trained)
    initial = make_policy(_config(), ds_meta=meta)  # the same (seeded) EM initialisation
    assert _full_nll(tuned, dataset_root) < _full_nll(initial, dataset_root)


def test_cli_eval_reports_a_success_rate(trained, tmp_path):
    out = tmp_path / "eval"
    _run(
        [
            _cli("lerobot-eval"),
            f"--policy.path={trained}",
            "--policy.device=cpu",
            "--env.type=eioc_point_mass",
            "--eval.n_episodes=4",
            "--eval.batch_size=2",  # LeRobot's default use_async_envs=true
            f"--output_dir={out}",
        ],
        tmp_path,
    )
    info = json.loads((out / "eval_info.json").read_text())["overall"]
    assert info["n_episodes"] == 4
    assert 0.0 <= info["pc_success"] <= 100.0
    assert info["pc_success"] >= 75.0  # the two-mode policy reaches the goal from the start


def test_plugin_distribution_is_discovered():
    try:
        importlib.metadata.distribution("lerobot_policy_eioc")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("the lerobot_policy_eioc plugin distribution is not installed")
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins as r; r(); "
        "from lerobot.configs.policies import PreTrainedConfig as P; "
        "from lerobot.envs.configs import EnvConfig as E; "
        "assert 'eioc' in P.get_known_choices() and 'eioc_point_mass' in E.get_known_choices()"
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
