"""LeRobot's own policies on our datasets and in our environment (CI-sized smoke tests).

ACT and Diffusion refuse a dataset whose only observation is ``observation.state``; datasets
written by ``save_demonstrations(..., frame_features={"observation.environment_state": ...})``
and the point-mass env carry
``observation.environment_state`` as well. ACT is trained for a few steps with
``lerobot-train`` and evaluated with ``lerobot-eval`` in ``eioc_point_mass``; Diffusion (from
the ``peers`` extra, ``diffusers``) takes a training step in-process.
"""

from __future__ import annotations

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

from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

from torch_eioc.data.lerobot import save_demonstrations
from torch_eioc.sim.point_mass import (
    PointMassConfig,
    point_mass_demonstrations,
    point_mass_environment_state,
)

REPO = "local/point_mass"
DISCOVER = "--env.discover_packages_path=torch_eioc.integrations.lerobot"
TINY_ACT = [
    "--policy.chunk_size=5",
    "--policy.n_action_steps=5",
    "--policy.dim_model=16",
    "--policy.dim_feedforward=32",
    "--policy.n_heads=2",
    "--policy.n_encoder_layers=1",
    "--policy.n_decoder_layers=1",
    "--policy.n_vae_encoder_layers=1",
    "--policy.latent_dim=4",
]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    demos, _ = point_mass_demonstrations(
        PointMassConfig(n_per_mode=3, horizon=20),
        generator=torch.Generator().manual_seed(11),
        dtype=torch.float32,
    )
    root = tmp_path_factory.mktemp("peers") / "point_mass"
    save_demonstrations(
        demos,
        REPO,
        root=root,
        frame_features={
            "observation.environment_state": point_mass_environment_state(demos.states)
        },
    )
    return root


def _cli(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed next to {sys.executable}")
    return found


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [*args, DISCOVER], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr[:3000]
    return proc


def test_act_trains_on_our_dataset_and_runs_in_our_env(dataset_root, tmp_path):
    out = tmp_path / "act"
    _run(
        [
            _cli("lerobot-train"),
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            *TINY_ACT,
            f"--dataset.repo_id={REPO}",
            f"--dataset.root={dataset_root}",
            f"--output_dir={out}",
            "--steps=3",
            "--batch_size=8",
            "--save_freq=3",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
        tmp_path,
    )
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "act"
    assert {"observation.state", "observation.environment_state"} <= set(config["input_features"])
    _run(
        [
            _cli("lerobot-eval"),
            f"--policy.path={ckpt}",
            "--policy.device=cpu",
            "--env.type=eioc_point_mass",
            "--env.episode_length=20",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]
    assert info["n_episodes"] == 2 and 0.0 <= info["pc_success"] <= 100.0


def test_diffusion_takes_a_training_step_on_our_dataset(dataset_root):
    pytest.importorskip("diffusers")
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata(REPO, root=dataset_root)
    cfg = DiffusionConfig(
        device="cpu",
        push_to_hub=False,
        horizon=8,
        n_action_steps=4,
        n_obs_steps=2,
        down_dims=(16, 32),
        num_inference_steps=2,
    )
    policy = make_policy(cfg, ds_meta=meta)
    fps = meta.fps
    delta = {
        "observation.state": [i / fps for i in cfg.observation_delta_indices],
        "observation.environment_state": [i / fps for i in cfg.observation_delta_indices],
        "action": [i / fps for i in cfg.action_delta_indices],
    }
    ds = LeRobotDataset(REPO, root=dataset_root, delta_timestamps=delta, video_backend="pyav")
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    batch = pre(torch.utils.data.default_collate([ds[i] for i in range(0, len(ds), 7)]))
    loss, _ = policy.forward(batch)
    loss.backward()
    assert bool(torch.isfinite(loss))
    assert any(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in policy.parameters())


# ---------------------------------------------------------------------------- mail delivery
@pytest.fixture(scope="module")
def mail_stats(tmp_path_factory) -> tuple[dict[str, dict[str, torch.Tensor]], dict[str, object]]:
    """Stats of a 3-demonstration mail dataset, its features and one noisy observation."""
    pytest.importorskip("pytorch_kinematics")
    from torch_eioc.sim import mail_delivery as md
    from torch_eioc.sim.arm import KinematicArm

    arm = KinematicArm.from_asset("iiwa7", dtype=torch.float64, dt=0.1)
    gen = torch.Generator().manual_seed(5)
    rec = md.record_demonstrations(
        arm,
        md.sample_layouts(3, generator=gen),
        torch.arange(3),
        config=md.DemonstratorConfig(horizon=20),
        generator=gen,
    )
    root = tmp_path_factory.mktemp("mail") / "mail"
    md.save_mail_dataset(rec, root, repo_id="local/mail")
    meta = LeRobotDatasetMetadata("local/mail", root=root)
    stats = {k: {s: torch.as_tensor(v) for s, v in d.items()} for k, d in meta.stats.items()}
    # a trial's observation: a recorded frame with the env's motor noise (0.003 rad) on the joints
    noisy = rec.joints[1, 10] + 0.003 * torch.randn(7, generator=gen, dtype=torch.float64)
    obs = {
        "observation.state": noisy.float().unsqueeze(0),
        "observation.environment_state": rec.env_state[1, 10].float().unsqueeze(0),
        "task": ["deliver"],
    }
    return stats, {"features": meta.features, "obs": obs}


def _normalised(peer: str, mapping: dict[str, str] | None, stats, info) -> dict[str, torch.Tensor]:
    from lerobot.configs import FeatureType
    from lerobot.configs.types import NormalizationMode
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    if peer == "act":
        from lerobot.policies.act.configuration_act import ACTConfig as Config
    else:
        pytest.importorskip("diffusers")
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig as Config
    cfg = Config(device="cpu", push_to_hub=False)
    if mapping is not None:
        cfg.normalization_mapping = {k: NormalizationMode(v) for k, v in mapping.items()}
    feats = dataset_to_policy_features(info["features"])
    cfg.output_features = {k: f for k, f in feats.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {
        k: f for k, f in feats.items() if k.startswith("observation.") and k != "observation.mode"
    }
    pre, _ = make_pre_post_processors(cfg, dataset_stats=stats)
    return pre(dict(info["obs"]))


@pytest.mark.parametrize("peer", ["act", "diffusion"])
def test_mail_peers_normalise_a_noisy_trial_observation_to_order_one(peer, mail_stats):
    from recipes.mail_delivery import MailRecipeConfig, _peer_args

    stats, info = mail_stats
    flag = [a for a in _peer_args(MailRecipeConfig(), peer) if "normalization_mapping" in a]
    assert len(flag) == 1
    mapping = json.loads(flag[0].split("=", 1)[1])
    # LeRobot's defaults: the demonstrations never turn the last joint (it does not move the
    # tool tip), its std / range is ~0, and the motor noise of a trial blows it up
    std = stats["observation.state"]["std"]
    assert float(std[-1]) < 1e-9 < float(std[:-1].min())
    default = _normalised(peer, None, stats, info)
    assert float(default["observation.state"].abs().max()) > 1e4
    # the recipe's mapping: the joints pass unchanged, the environment state is standardised
    # (ACT) or scaled to [-1, 1] by the dataset's range (Diffusion), computed here by hand
    out = _normalised(peer, mapping, stats, info)
    obs = info["obs"]
    assert torch.equal(out["observation.state"], obs["observation.state"])
    env = obs["observation.environment_state"].double()
    s = {k: v.double() for k, v in stats["observation.environment_state"].items()}
    if peer == "act":
        want = (env - s["mean"]) / (s["std"] + 1e-8)
    else:
        want = 2 * (env - s["min"]) / (s["max"] - s["min"]) - 1
    got = out["observation.environment_state"].double()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert float(got.abs().max()) < 20


# ---------------------------------------------------------------------------- handwriting
def test_handwriting_trials_stay_order_one_under_lerobots_default_normalisation(tmp_path):
    """Why the handwriting recipe keeps LeRobot's default normalisation (the mail one cannot).

    As in mail delivery, the demonstrations never turn the last joint and keep the pen on the
    canvas plane, so that joint's and the tool tip's ``x`` spread is round-off; but the
    handwriting env has no motor noise and a push moves the pen in the plane, so a pushed
    trial driven by a demonstration's actions stays at O(1) through LeRobot's own ACT
    (``MEAN_STD``) and Diffusion (``MIN_MAX``) pre-processors.
    """
    pytest.importorskip("pytorch_kinematics")
    from recipes.handwriting import HandwritingRecipeConfig, _env_kwargs
    from torch_eioc.sim import handwriting as hw
    from torch_eioc.sim.arm import KinematicArm
    from torch_eioc.sim.handwriting_env import HandwritingEnv

    cfg = HandwritingRecipeConfig()
    arm = KinematicArm.from_asset(
        "iiwa7", dtype=torch.float64, dt=1 / cfg.fps, tool_offset=(0, 0, 0.1)
    )
    gen = torch.Generator().manual_seed(3)
    task = hw.HandwritingConfig(n_writers=4, horizon=40, fps=cfg.fps)
    rec = hw.record_on_arm(arm, hw.letter_demonstrations(task, generator=gen))
    hw.save_handwriting_dataset(rec, arm, tmp_path / "hw", repo_id="local/hw")
    meta = LeRobotDatasetMetadata("local/hw", root=tmp_path / "hw")
    stats = {k: {s: torch.as_tensor(v) for s, v in d.items()} for k, d in meta.stats.items()}
    span = {
        k: stats[k]["max"] - stats[k]["min"]
        for k in ("observation.state", "observation.environment_state")
    }
    assert float(span["observation.state"][-1]) < 1e-12  # the last joint: round-off only
    assert float(span["observation.environment_state"][0]) < 1e-6  # the tip's x: the plane

    kw = _env_kwargs(cfg, 0.018, success_style=None, pushed=True)
    kw.update(push_start=(3, 6), push_duration=10, episode_steps=40)

    def trials(push: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        env = HandwritingEnv(**{**kw, "push_magnitude": push})
        states, envs = [], []
        for seed in (0, 1):
            obs, _ = env.reset(seed=seed)
            for action in rec.actions[seed].numpy():
                obs, *_ = env.step(action)
                states.append(obs["agent_pos"])
                envs.append(obs["environment_state"])
        return np.array(states), np.array(envs)

    states, envs = trials(cfg.push_magnitude)
    _, unpushed = trials((0.0, 0.0))  # the same trials without the push
    assert float(np.linalg.norm(envs[:, 3:] - unpushed[:, 3:], axis=-1).max()) > 0.01
    info = {
        "features": meta.features,
        "obs": {
            "observation.state": torch.as_tensor(states).float(),
            "observation.environment_state": torch.as_tensor(envs).float(),
            "task": ["write"] * len(states),
        },
    }
    for peer in ("act", "diffusion"):
        out = _normalised(peer, None, stats, info)
        for key in ("observation.state", "observation.environment_state"):
            assert float(out[key].abs().max()) < 5.0, (peer, key)
