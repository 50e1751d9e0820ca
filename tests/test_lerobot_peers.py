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
