"""Handwriting on the arm: recording, the LeRobot round trip, and ACT accepting the dataset."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("lerobot.datasets")
pytest.importorskip("pytorch_kinematics")

from torch_eioc.data.lerobot import load_demonstrations
from torch_eioc.sim.arm import KinematicArm
from torch_eioc.sim.handwriting import (
    ENV_STATE_KEY,
    ENV_STATE_NAMES,
    Canvas,
    HandwritingConfig,
    environment_state,
    letter_demonstrations,
    record_on_arm,
    save_handwriting_dataset,
)

F64 = torch.float64
REPO = "local/handwriting_D"


@pytest.fixture(scope="module")
def arm() -> KinematicArm:
    return KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.05, tool_offset=(0.0, 0.0, 0.1))


@pytest.fixture(scope="module")
def recorded(arm):
    cfg = HandwritingConfig(n_writers=2, demos_per_writer=2, horizon=12)
    letters = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(5))
    return record_on_arm(arm, letters)


@pytest.fixture(scope="module")
def dataset_root(recorded, arm, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hw") / "ds"
    save_handwriting_dataset(recorded, arm, root, dtype=F64)
    return root


def test_recording_follows_the_pen_path(arm, recorded):
    n, t1 = recorded.letters.paths.shape[:2]
    assert recorded.joints.shape == (n, t1, 7) and recorded.actions.shape == (n, t1 - 1, 7)
    assert recorded.pen.shape == (n, t1, 3)
    # the measured pen is the FK of the measured joints, on the canvas, on the letter path
    pen = Canvas().to_canvas(arm.fk(recorded.joints))
    torch.testing.assert_close(pen, recorded.pen)
    assert float((recorded.pen[..., :2] - recorded.letters.paths).norm(dim=-1).max()) < 1e-6
    assert float(recorded.pen[..., 2].abs().max()) < 1e-6
    # the ideal servo reaches every command: the next joints are the command
    torch.testing.assert_close(recorded.joints[:, 1:], recorded.actions)
    assert bool((recorded.joints >= arm.q_lower).all() and (recorded.joints <= arm.q_upper).all())


def test_dt_must_match_the_letters(recorded):
    slow = KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.01)
    with pytest.raises(ValueError, match=r"arm\.dt"):
        record_on_arm(slow, recorded.letters)
    arm = KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.05)
    with pytest.raises(ValueError, match="ik_iters"):
        record_on_arm(arm, recorded.letters, ik_iters=0)
    with pytest.raises(TypeError, match="letters"):
        record_on_arm(arm, recorded.letters.paths)


def test_lerobot_round_trip_is_exact(recorded, dataset_root):
    back = load_demonstrations(REPO, root=dataset_root, extra_keys=("style", "writer"))
    assert torch.equal(back.states, recorded.joints)
    assert back.actions is not None and torch.equal(back.actions, recorded.actions)
    assert torch.equal(back.extras["style"], recorded.letters.style)
    assert torch.equal(back.extras["writer"], recorded.letters.writer)
    assert back.fps == 20.0 and back.state_names[0].startswith("iiwa7")
    pen = load_demonstrations(REPO, root=dataset_root, state_key=ENV_STATE_KEY, action_key=None)
    assert torch.equal(pen.states, environment_state(recorded.pen))
    torch.testing.assert_close(pen.states[..., 3:], recorded.pen[..., :2], rtol=0, atol=0)
    assert pen.state_names == ENV_STATE_NAMES
    info = json.loads((dataset_root / "meta" / "info.json").read_text())
    assert info["robot_type"] == "iiwa7"
    tasks = (dataset_root / "meta" / "tasks.parquet").exists()
    assert tasks


def _cli(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed next to {sys.executable}")
    return found


def test_act_trains_on_the_dataset(dataset_root, tmp_path):
    """LeRobot's ACT config accepts the handwriting dataset: two training steps by the CLI."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    out = tmp_path / "act"
    proc = subprocess.run(
        [
            _cli("lerobot-train"),
            "--policy.type=act",
            "--policy.chunk_size=4",
            "--policy.n_action_steps=4",
            "--policy.dim_model=16",
            "--policy.dim_feedforward=32",
            "--policy.n_heads=2",
            "--policy.n_encoder_layers=1",
            "--policy.n_vae_encoder_layers=1",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={REPO}",
            f"--dataset.root={dataset_root}",
            f"--output_dir={out}",
            "--steps=2",
            "--batch_size=4",
            "--save_freq=2",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    model = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model / "config.json").read_text())
    assert config["type"] == "act"
    assert config["input_features"]["observation.state"]["shape"] == [7]
    assert config["input_features"][ENV_STATE_KEY]["shape"] == [5]
    assert config["output_features"]["action"]["shape"] == [7]
