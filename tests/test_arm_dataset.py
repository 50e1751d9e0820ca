"""Arm episodes as a LeRobot dataset: joints, environment state and joint-target actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("lerobot.datasets")

from lerobot.datasets import LeRobotDataset

from torch_eioc import Demonstrations
from torch_eioc.data import align_to_phase
from torch_eioc.data.lerobot import load_demonstrations, save_demonstrations
from torch_eioc.sim.arm_env import ArmReachEnv

REPO = "local/arm"
ENV_STATE = "observation.environment_state"
F64 = torch.float64


def _record(n: int, steps: int, push: dict | None = None):
    """Reach episodes under DLS joint-target commands: joints, env states, actions."""
    env = ArmReachEnv(start_std=0.02, motor_noise=1e-4)
    joints, env_states, actions = [], [], []
    for i in range(n):
        options = {} if push is None or i % 2 else {"intervention": push}
        obs, _ = env.reset(seed=i, options=options)
        q_ep, s_ep, a_ep = [obs["agent_pos"]], [obs["environment_state"]], []
        goal = torch.from_numpy(env.goal)
        for _ in range(steps):
            q = torch.from_numpy(obs["agent_pos"])
            command = env.arm.dls_ik_step(q, goal, max_step=0.02).numpy()
            obs, *_ = env.step(command)
            a_ep.append(command)
            q_ep.append(obs["agent_pos"])
            s_ep.append(obs["environment_state"])
        joints.append(np.stack(q_ep))
        env_states.append(np.stack(s_ep))
        actions.append(np.stack(a_ep))
    return (
        torch.from_numpy(np.stack(joints)),
        torch.from_numpy(np.stack(env_states)),
        torch.from_numpy(np.stack(actions)),
    )


@pytest.fixture(scope="module")
def recorded():
    push = {"direction": [0, 1, 0], "magnitude": 0.02, "start_step": 3, "duration": 3}
    return _record(3, 10, push)


def test_arm_round_trip_is_exact(recorded, tmp_path) -> None:
    joints, env_states, actions = recorded
    names = [f"joint{i + 1}" for i in range(7)]
    demos = Demonstrations(
        states=joints, actions=actions, state_names=names, action_names=names, fps=100
    )
    state_names = ["tool_x", "tool_y", "tool_z", *ArmReachEnv.task_state_names]
    written = save_demonstrations(
        demos,
        REPO,
        root=tmp_path / "ds",
        robot_type="iiwa7",
        frame_features={ENV_STATE: env_states},
        frame_names={ENV_STATE: state_names},
    )
    meta = written.meta.features
    assert meta["observation.state"]["shape"] == (7,) and meta["action"]["shape"] == (7,)
    assert meta[ENV_STATE]["shape"] == (6,) and meta[ENV_STATE]["names"] == state_names
    # LeRobot's own frame access (float32 tensors) sees all three
    frame = LeRobotDataset(REPO, root=tmp_path / "ds", video_backend="pyav")[12]
    for key, value in ((ENV_STATE, env_states), ("observation.state", joints)):
        assert torch.equal(frame[key], value[1, 1].to(frame[key].dtype)), key
    assert torch.equal(frame["action"], actions[1, 1].to(frame["action"].dtype))
    back = load_demonstrations(REPO, root=tmp_path / "ds", frame_keys=(ENV_STATE,))
    assert torch.equal(back.states, joints)
    assert back.actions is not None and torch.equal(back.actions, actions)
    assert torch.equal(back.extras[ENV_STATE], env_states)
    assert back.state_names == tuple(names)
    # the environment state as the learner's state space
    task = load_demonstrations(REPO, root=tmp_path / "ds", state_key=ENV_STATE)
    assert torch.equal(task.states, env_states) and task.state_names == tuple(state_names)


def test_frame_keys_are_resampled_with_the_states(recorded, tmp_path) -> None:
    joints, env_states, actions = recorded
    save_demonstrations(
        Demonstrations(states=joints, actions=actions, fps=100),
        REPO,
        root=tmp_path / "ds",
        frame_features={ENV_STATE: env_states},
    )
    back = load_demonstrations(REPO, root=tmp_path / "ds", frame_keys=(ENV_STATE,), horizon=5)
    want, _ = align_to_phase(list(env_states), 6)
    torch.testing.assert_close(back.extras[ENV_STATE], want)
    torch.testing.assert_close(back.states, align_to_phase(list(joints), 6)[0])


def test_bad_frame_features(recorded, tmp_path) -> None:
    joints, env_states, actions = recorded
    demos = Demonstrations(states=joints, actions=actions, fps=100)
    with pytest.raises(ValueError, match=r"must have shape \(N, T\+1, d\) = \(3, 11, d\)"):
        save_demonstrations(
            demos, REPO, root=tmp_path / "a", frame_features={ENV_STATE: env_states[:, :-1]}
        )
    with pytest.raises(ValueError, match="same name as another feature"):
        save_demonstrations(
            demos, REPO, root=tmp_path / "b", frame_features={"observation.state": env_states}
        )
    with pytest.raises(ValueError, match="must hold d = 6 names"):
        save_demonstrations(
            demos,
            REPO,
            root=tmp_path / "c",
            frame_features={ENV_STATE: env_states},
            frame_names={ENV_STATE: ["x"]},
        )
    save_demonstrations(demos, REPO, root=tmp_path / "d")
    with pytest.raises(ValueError, match="is not a feature of the dataset"):
        load_demonstrations(REPO, root=tmp_path / "d", frame_keys=(ENV_STATE,))
    with pytest.raises(TypeError, match="frame_keys must be a sequence"):
        load_demonstrations(REPO, root=tmp_path / "d", frame_keys=ENV_STATE)  # type: ignore[arg-type]


def test_recorded_env_state_is_the_fk_of_the_joints(recorded) -> None:
    joints, env_states, _ = recorded
    env = ArmReachEnv()
    tip = env.arm.fk(joints)
    torch.testing.assert_close(tip, env_states[..., :3], atol=1e-12, rtol=0)
    assert env_states.dtype == F64
