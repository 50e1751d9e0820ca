"""The arm gymnasium environments and their LeRobot env configs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("gymnasium")

import gymnasium as gym

from torch_eioc.sim.arm import Intervention, KinematicArm
from torch_eioc.sim.arm_env import REACH_GYM_ID, ArmEnv, ArmReachEnv

F64 = torch.float64
UP = {"direction": [0.0, 0.0, 1.0], "magnitude": 0.03, "start_step": 2, "duration": 5}


def _rollout(env: ArmEnv, steps: int, command=None):
    """Hold-in-place (command None) or fixed-command rollout; returns observations and infos."""
    observations, infos = [], []
    for _ in range(steps):
        target = env.joints if command is None else command
        obs, _, _, _, info = env.step(target)
        observations.append(obs)
        infos.append(info)
    return observations, infos


def test_reset_and_step_shapes_and_spaces() -> None:
    env = gym.make(REACH_GYM_ID, max_episode_steps=5)
    obs, info = env.reset(seed=0)
    assert obs["agent_pos"].shape == (7,) and obs["agent_pos"].dtype == np.float64
    assert obs["environment_state"].shape == (6,)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (7,)
    unwrapped = env.unwrapped
    assert isinstance(unwrapped, ArmReachEnv)
    # environment_state = [tool tip, goal]; the tool tip is the FK of the joints
    arm = KinematicArm.from_asset("iiwa7", dtype=F64)
    tip = arm.fk(torch.from_numpy(obs["agent_pos"])).numpy()
    np.testing.assert_allclose(obs["environment_state"][:3], tip, atol=1e-12)
    np.testing.assert_allclose(obs["environment_state"][3:], unwrapped.goal)
    assert set(info) >= {"is_success", "intervention", "intervention_active", "tool_position"}
    truncated = False
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert truncated and not terminated and reward == 0.0
    assert env.render().shape == (96, 96, 3)


def test_seeding_is_deterministic() -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = ArmReachEnv(start_std=0.05, motor_noise=1e-3, goal_range=0.1)
        obs, _ = env.reset(seed=seed)
        out = [np.concatenate([obs["agent_pos"], obs["environment_state"]])]
        for _ in range(4):
            obs, *_ = env.step(env.joints)
            out.append(np.concatenate([obs["agent_pos"], obs["environment_state"]]))
        return out

    a, b, c = run(5), run(5), run(6)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0]) and not np.allclose(a[-1], c[-1])


def test_reach_succeeds_with_dls_commands() -> None:
    env = ArmReachEnv(goal_tolerance=0.005)
    env.reset(seed=1)
    arm = env.arm
    goal = torch.from_numpy(env.goal)
    terminated = False
    for _ in range(100):
        q = torch.from_numpy(env.joints)
        command = arm.dls_ik_step(q, goal, max_step=0.02).numpy()
        _, reward, terminated, _, info = env.step(command)
        if terminated:
            break
    assert terminated and reward == 1.0 and info["is_success"]


@pytest.mark.parametrize("fixed", [False, True])
def test_displacement_push_from_reset_options_moves_the_tool(fixed: bool) -> None:
    env = ArmReachEnv()
    obs, info = env.reset(seed=0, options={"intervention": UP})
    assert info["intervention"]["magnitude"] == 0.03
    start = obs["environment_state"][:3].copy()
    command = env.joints.copy() if fixed else None
    observations, infos = _rollout(env, 7, command)
    assert [i["intervention_active"] for i in infos] == [False, False] + [True] * 5
    moved = observations[-1]["environment_state"][:3] - start
    np.testing.assert_allclose(moved, [0.0, 0.0, 0.03], atol=1e-6)
    # the push is for this episode only; the env's default has none
    _, info = env.reset(seed=0)
    assert info["intervention"]["magnitude"] == 0.0


def test_force_push_from_the_constructor_deflects_by_f_over_k() -> None:
    push = Intervention(
        direction=(1, 0, 0), magnitude=5.0, start_step=0, duration=100, kind="force"
    )
    env = ArmEnv(arm="panda", intervention=push)
    obs, _ = env.reset(seed=0)
    start = obs["environment_state"].copy()
    observations, infos = _rollout(env, 100, command=env.joints.copy())
    moved = observations[-1]["environment_state"] - start
    want = 5.0 / 500.0 * (1 - np.exp(-500.0 * 0.01 * 100 / 50.0))
    np.testing.assert_allclose(moved, [want, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(infos[-1]["intervention_offset"], [want, 0.0, 0.0], atol=1e-6)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="arm must be one of"):
        ArmEnv(arm="ur5")
    with pytest.raises(ValueError, match="render_size"):
        ArmEnv(render_size=15)
    with pytest.raises(ValueError, match="kind must be one of"):
        ArmEnv(intervention={"kind": "shove"})
    env = ArmReachEnv()
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"push": 1})
    env.reset(seed=0, options={"lerobot_new_rollout": True})  # LeRobot's own key is ignored
    with pytest.raises(ValueError, match=r"action must be a finite array of shape \(7,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match=r"options\['q0'\]"):
        env.reset(options={"q0": [0.0] * 3})


# ---------------------------------------------------------------------- LeRobot
pytest.importorskip("lerobot.envs")

from lerobot.envs.configs import EnvConfig  # noqa: E402


@dataclass
class _Pipeline:  # how lerobot-eval nests the env config
    env: EnvConfig


def test_lerobot_config_builds_a_sync_vector_env_with_the_push() -> None:
    from lerobot.envs.factory import make_env
    from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

    from torch_eioc.integrations.lerobot import EIOCArmEnvConfig, EIOCArmReachEnvConfig

    cls = EnvConfig.get_choice_class("eioc_arm_reach")
    assert cls is EIOCArmReachEnvConfig and issubclass(cls, EIOCArmEnvConfig)
    cfg = EIOCArmReachEnvConfig(
        episode_length=8,
        intervention_magnitude=0.02,
        intervention_direction=[0.0, 1.0, 0.0],
        intervention_start_step=1,
        intervention_duration=4,
    )
    assert cfg.features["environment_state"].shape == (6,)
    assert cfg.features_map["environment_state"] == OBS_ENV_STATE
    assert cfg.features_map["agent_pos"] == OBS_STATE
    envs = make_env(cfg, n_envs=2, use_async_envs=True)  # forced synchronous
    env = envs["eioc_arm_reach"][0]
    assert isinstance(env, gym.vector.SyncVectorEnv)
    obs, _ = env.reset(seed=[0, 1])
    start = obs["environment_state"][:, :3].copy()
    for _ in range(5):
        obs, _, _, _, info = env.step(obs["agent_pos"].astype(np.float32))
    moved = obs["environment_state"][:, :3] - start
    np.testing.assert_allclose(moved, [[0.0, 0.02, 0.0]] * 2, atol=1e-5)  # float32 actions
    assert info["intervention_active"].tolist() == [True, True]
    env.close()


def test_lerobot_cli_flags_set_the_push() -> None:
    import draccus

    from torch_eioc.integrations.lerobot import EIOCArmReachEnvConfig

    flags = {
        "type": "eioc_arm_reach",
        "arm": "panda",
        "intervention_kind": "force",
        "intervention_direction": "[1,0,0]",
        "intervention_magnitude": "8",
        "intervention_start_step": "10",
        "intervention_duration": "20",
    }
    args = [f"--env.{key}={value}" for key, value in flags.items()]
    cfg = draccus.parse(_Pipeline, args=args).env
    assert isinstance(cfg, EIOCArmReachEnvConfig)
    push = cfg.intervention()
    assert push == Intervention(
        direction=(1.0, 0.0, 0.0), magnitude=8.0, start_step=10, duration=20, kind="force"
    )
    assert cfg.gym_kwargs["arm"] == "panda" and cfg.gym_kwargs["intervention"]["kind"] == "force"
    with pytest.raises(ValueError, match="kind must be one of"):
        EIOCArmReachEnvConfig(intervention_kind="shove")
    with pytest.raises(ValueError, match="arm must be one of"):
        EIOCArmReachEnvConfig(arm="ur5")
