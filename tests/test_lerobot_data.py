"""LeRobot dataset I/O: exact round trips, foreign datasets, phase alignment and bad inputs."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot.datasets")

from lerobot.datasets import LeRobotDataset

from torch_eioc import Demonstrations
from torch_eioc.data.lerobot import load_demonstrations, save_demonstrations
from torch_eioc.sim.point_mass import PointMassConfig, point_mass_demonstrations

F64 = torch.float64
REPO = "local/test"


@pytest.fixture
def demos() -> Demonstrations:
    gen = torch.Generator().manual_seed(7)
    base, modes = point_mass_demonstrations(
        PointMassConfig(n_per_mode=2, horizon=6), generator=gen, dtype=F64
    )
    extras = {
        "mode": modes,  # (N,) int64
        "layout": torch.randn(4, 3, 2, generator=gen, dtype=F64),  # (N, 3, 2)
        "left": modes == 0,  # (N,) bool
    }
    return replace(base, extras=extras)


def _create(root, features, fps=10):
    return LeRobotDataset.create(
        REPO, fps, features, root=root, use_videos=False, video_backend="pyav"
    )


def _vec(dim, dtype="float32", names=None):
    return {"dtype": dtype, "shape": (dim,), "names": names}


def test_round_trip_is_exact(demos, tmp_path):
    written = save_demonstrations(demos, REPO, root=tmp_path / "ds")
    assert written.meta.total_episodes == 4 and written.meta.total_frames == 4 * 7
    assert written.meta.features["observation.state"]["dtype"] == "float64"
    for source in (
        dict(dataset_or_repo_id=REPO, root=tmp_path / "ds"),
        {"dataset_or_repo_id": written},
    ):
        back = load_demonstrations(**source, extra_keys=("mode", "layout", "left"))
        assert torch.equal(back.states, demos.states)
        assert back.actions is not None and torch.equal(back.actions, demos.actions)
        assert back.state_names == ("x", "y") and back.action_names == ("vx", "vy")
        assert back.fps == 20.0
        assert back.lengths.tolist() == [7, 7, 7, 7]
        for key, value in demos.extras.items():
            assert back.extras[key].dtype == value.dtype
            assert torch.equal(back.extras[key], value), key


@pytest.mark.parametrize("last_action", ["zeros", "repeat"])
def test_last_frame_action_is_padding(demos, tmp_path, last_action):
    written = save_demonstrations(demos, REPO, root=tmp_path / "ds", last_action=last_action)
    table = written.hf_dataset.with_format("arrow", columns=["action", "frame_index"])[:]
    actions = np.stack(table.column("action").to_numpy(zero_copy_only=False)).reshape(4, 7, 2)
    expected = 0.0 * demos.actions[:, -1] if last_action == "zeros" else demos.actions[:, -1]
    np.testing.assert_array_equal(actions[:, -1], expected.numpy())
    np.testing.assert_array_equal(actions[:, :-1], demos.actions.numpy())
    back = load_demonstrations(REPO, root=tmp_path / "ds")
    assert torch.equal(back.actions, demos.actions)


def test_dtype_and_episode_selection(demos, tmp_path):
    save_demonstrations(demos, REPO, root=tmp_path / "ds")
    back = load_demonstrations(
        REPO, root=tmp_path / "ds", episodes=[3, 1], dtype=torch.float32, action_key=None
    )
    assert back.actions is None and back.states.dtype == torch.float32
    assert torch.equal(back.states, demos.states[[3, 1]].float())


def _write_ragged(root, lengths, gen):
    features = {
        "observation.state": _vec(3, "float64", ["a", "b", "c"]),
        "action": _vec(1, "float64"),
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "observation.environment_state": _vec(4),
    }
    ds = _create(root, features)
    states, actions = [], []
    for length in lengths:
        s = torch.randn(length, 3, generator=gen, dtype=F64)
        a = torch.randn(length, 1, generator=gen, dtype=F64)
        for t in range(length):
            ds.add_frame(
                {
                    "observation.state": s[t].numpy(),
                    "action": a[t].numpy(),
                    "next.reward": np.array([t], dtype=np.float32),
                    "next.done": np.array([t == length - 1]),
                    "observation.environment_state": np.full(4, t, dtype=np.float32),
                    "task": "ragged",
                }
            )
        ds.save_episode()
        states.append(s)
        actions.append(a)
    ds.finalize()
    return states, actions


def test_foreign_ragged_dataset_is_phase_aligned(tmp_path, gen):
    states, actions = _write_ragged(tmp_path / "ds", (5, 9, 7), gen)
    back = load_demonstrations(REPO, root=tmp_path / "ds")
    oracle = Demonstrations.from_episodes(states, actions)
    assert back.states.shape == (3, 9, 3) and back.actions.shape == (3, 8, 1)
    torch.testing.assert_close(back.states, oracle.states, rtol=0, atol=0)
    torch.testing.assert_close(back.actions, oracle.actions, rtol=0, atol=0)
    assert back.lengths.tolist() == [5, 9, 7]
    assert back.state_names == ("a", "b", "c") and back.action_names is None
    assert back.fps == 10.0
    short = load_demonstrations(REPO, root=tmp_path / "ds", horizon=3)
    torch.testing.assert_close(
        short.states, Demonstrations.from_episodes(states, actions, horizon=3).states
    )
    with pytest.raises(ValueError, match="phase_align=True"):
        load_demonstrations(REPO, root=tmp_path / "ds", phase_align=False)


def test_foreign_dataset_other_keys(tmp_path, gen):
    _write_ragged(tmp_path / "ds", (4, 4), gen)
    back = load_demonstrations(
        REPO,
        root=tmp_path / "ds",
        state_key="observation.environment_state",
        action_key=None,
        extra_keys=("next.done",),
    )
    assert back.states.dtype == torch.float32 and back.states.shape == (2, 4, 4)
    torch.testing.assert_close(back.states[0, :, 0], torch.arange(4.0), rtol=0, atol=0)
    assert back.extras["next.done"].tolist() == [False, False]  # first frame of each episode


# ---------------------------------------------------------------------- bad inputs
def test_missing_root_never_creates_or_downloads(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="never downloads"):
        load_demonstrations(REPO, root=missing)
    assert not missing.exists()


def test_missing_and_bad_keys(demos, tmp_path):
    save_demonstrations(demos, REPO, root=tmp_path / "ds")
    root = tmp_path / "ds"
    with pytest.raises(ValueError, match=r"state_key='obs' is not a feature.*observation\.state"):
        load_demonstrations(REPO, root=root, state_key="obs")
    with pytest.raises(ValueError, match=r"extra_keys='nope' is not a feature.*'layout'"):
        load_demonstrations(REPO, root=root, extra_keys=("nope",))
    with pytest.raises(ValueError, match=r"vector feature of shape \(D,\), got shape \(3, 2\)"):
        load_demonstrations(REPO, root=root, state_key="layout")
    with pytest.raises(ValueError, match="numeric feature"):
        load_demonstrations(REPO, root=root, state_key="left")
    with pytest.raises(ValueError, match=r"episodes must lie in \[0, 4\)"):
        load_demonstrations(REPO, root=root, episodes=[0, 4])
    with pytest.raises(ValueError, match="must not repeat"):
        load_demonstrations(REPO, root=root, episodes=[1, 1])
    with pytest.raises(ValueError, match="at least one episode"):
        load_demonstrations(REPO, root=root, episodes=[])


def test_string_feature_is_not_numeric(tmp_path):
    ds = _create(tmp_path / "ds", {"observation.state": _vec(2), "note": _vec(1, "string")})
    for _ in range(2):
        ds.add_frame({"observation.state": np.zeros(2, np.float32), "note": "x", "task": "t"})
    ds.save_episode()
    ds.finalize()
    with pytest.raises(ValueError, match=r"state_key='note' must name a numeric feature.*'string'"):
        load_demonstrations(REPO, root=tmp_path / "ds", state_key="note", action_key=None)


def test_empty_dataset(tmp_path):
    _create(tmp_path / "ds", {"observation.state": _vec(2)}).finalize()
    with pytest.raises(ValueError, match="holds no episodes"):
        load_demonstrations(REPO, root=tmp_path / "ds")


def test_short_episode_and_nan(tmp_path):
    ds = _create(tmp_path / "ds", {"observation.state": _vec(2), "action": _vec(2)})
    for length, nan_at in ((3, None), (4, 2), (1, None)):
        for t in range(length):
            state = np.ones(2, np.float32)
            if t == nan_at:
                state[1] = np.nan
            ds.add_frame(
                {"observation.state": state, "action": np.zeros(2, np.float32), "task": "t"}
            )
        ds.save_episode()
    ds.finalize()
    root = tmp_path / "ds"
    with pytest.raises(ValueError, match="episode 2 has 1 frame"):
        load_demonstrations(REPO, root=root, episodes=[0, 2])
    with pytest.raises(ValueError, match=r"'observation.state' of episode 1 .*NaN.* at frame 2"):
        load_demonstrations(REPO, root=root, episodes=[0, 1])
    assert load_demonstrations(REPO, root=root, episodes=[0]).states.shape == (1, 3, 2)


def test_save_errors(demos, tmp_path):
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError, match="already exists"):
        save_demonstrations(demos, REPO, root=tmp_path / "taken")
    with pytest.raises(ValueError, match="fps must be a positive integer"):
        save_demonstrations(demos, REPO, root=tmp_path / "a", fps=12.5)
    with pytest.raises(ValueError, match="fps must be given"):
        save_demonstrations(replace(demos, fps=None), REPO, root=tmp_path / "b")
    with pytest.raises(ValueError, match="reserved by LeRobot"):
        save_demonstrations(
            replace(demos, extras={"index": torch.zeros(4)}), REPO, root=tmp_path / "c"
        )
    with pytest.raises(ValueError, match="task must be a string or hold N = 4"):
        save_demonstrations(demos, REPO, root=tmp_path / "d", task=["a", "b"])
    with pytest.raises(ValueError, match="last_action must be one of"):
        save_demonstrations(demos, REPO, root=tmp_path / "e", last_action="hold")
    with pytest.raises(TypeError, match="demos must be Demonstrations"):
        save_demonstrations(demos.states, REPO, root=tmp_path / "f")
    assert not any((tmp_path / name).exists() for name in "abcdef")


def test_overwrite_replaces_a_dataset_only(demos, tmp_path):
    root = tmp_path / "ds"
    save_demonstrations(demos, REPO, root=root)
    with pytest.raises(FileExistsError, match="pass overwrite=True"):
        save_demonstrations(demos, REPO, root=root)
    shorter = replace(
        demos, states=demos.states[:2], actions=demos.actions[:2], extras={}, phase=None
    )
    save_demonstrations(shorter, REPO, root=root, overwrite=True)
    back = load_demonstrations(REPO, root=root)
    assert torch.equal(back.states, shorter.states) and back.extras == {}
    # A folder that is neither a dataset nor empty is never deleted.
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="is not a LeRobot dataset"):
        save_demonstrations(demos, REPO, root=other, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    empty = tmp_path / "empty"
    empty.mkdir()
    save_demonstrations(demos, REPO, root=empty, overwrite=True)
    assert (empty / "meta" / "info.json").is_file()


def test_point_mass_environment_state_is_stored_per_frame(demos, tmp_path):
    from torch_eioc.sim.point_mass import point_mass_environment_state

    env_state = point_mass_environment_state(demos.states)  # (N, T+1, 4)
    root = tmp_path / "ds"
    key = "observation.environment_state"
    ds = save_demonstrations(demos, REPO, root=root, frame_features={key: env_state})
    assert ds.meta.features[key]["shape"] == (4,)
    back = load_demonstrations(REPO, root=root, state_key=key)
    assert torch.equal(back.states, env_state)
    # [goal - p, obstacle - p] against its definition.
    p = demos.states
    goal, obstacle = torch.tensor([1.0, 0.0], dtype=F64), torch.tensor([0.5, 0.0], dtype=F64)
    expected = torch.cat([goal - p, obstacle - p], -1)
    torch.testing.assert_close(env_state, expected, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"positions must have shape \(\.\.\., 2\)"):
        point_mass_environment_state(torch.zeros(3))
    with pytest.raises(TypeError, match="positions must be a floating-point tensor"):
        point_mass_environment_state(torch.zeros(3, 2, dtype=torch.long))


def test_import_torch_eioc_does_not_import_lerobot():
    code = (
        "import sys, torch_eioc, torch_eioc.data.lerobot, torch_eioc.integrations; "
        "assert 'lerobot' not in sys.modules, 'lerobot imported'"
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
