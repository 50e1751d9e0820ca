"""The point-mass gymnasium env: observations, obstacle collisions, pushes, vector envs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("gymnasium")

from torch_eioc.sim.point_mass import point_mass_environment_state
from torch_eioc.sim.point_mass_env import PointMassEnv, make_env


def _drive(env: PointMassEnv, action, steps: int):
    """Apply a constant action until termination; every (obs, terminated, info)."""
    out = []
    for _ in range(steps):
        obs, _, terminated, _, info = env.step(np.asarray(action, dtype=np.float32))
        out.append((obs, terminated, info))
        if terminated:
            break
    return out


def test_observation_holds_position_and_environment_state():
    env = PointMassEnv(start_std=0.1)
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"agent_pos", "environment_state"}
    assert env.observation_space.contains(obs)
    expected = point_mass_environment_state(torch.from_numpy(obs["agent_pos"]))
    np.testing.assert_array_equal(obs["environment_state"], expected.numpy())
    obs, *_ = env.step(np.array([1.0, -2.0], dtype=np.float32))
    pos = obs["agent_pos"]
    np.testing.assert_allclose(obs["environment_state"], np.r_[env.goal - pos, env.obstacle - pos])


def test_straight_path_through_the_obstacle_fails():
    env = PointMassEnv(start_std=0.0)  # obstacle: radius detour / 2 = 0.25 around (0.5, 0)
    env.reset(seed=0)
    out = _drive(env, (1.0, 0.0), 40)  # x = 0.05 k: the segment (0.25, 0.30) enters the disk
    assert len(out) == 6
    obs, terminated, info = out[-1]
    assert terminated and info["collision"] and not info["is_success"]
    np.testing.assert_allclose(obs["agent_pos"], [0.30, 0.0], atol=1e-12)
    assert not any(step[2]["collision"] for step in out[:-1])
    # Without the obstacle the same path reaches the goal.
    free = PointMassEnv(start_std=0.0, obstacle_radius=0.0)
    free.reset(seed=0)
    obs, terminated, info = _drive(free, (1.0, 0.0), 40)[-1]
    assert terminated and info["is_success"] and not info["collision"]


def test_a_fast_step_cannot_jump_through_the_obstacle():
    # Steps of 0.35: end points at distance 0.15 from the centre, radius 0.1, segment crosses it.
    env = PointMassEnv(start_std=0.0, dt=0.1, obstacle_radius=0.1)
    env.reset(seed=0)
    out = _drive(env, (3.5, 0.0), 5)
    assert len(out) == 2 and out[-1][2]["collision"]
    assert min(np.linalg.norm(o["agent_pos"] - env.obstacle) for o, *_ in out) > 0.1


def test_push_at_a_given_step():
    env = PointMassEnv(start_std=0.05)
    obs0, _ = env.reset(seed=1, options={"push": {"step": 3, "displacement": (0.0, -0.6)}})
    out = _drive(env, (0.0, 0.0), 4)
    positions = [o["agent_pos"] for o, *_ in out]
    np.testing.assert_array_equal(positions[1], obs0["agent_pos"])
    np.testing.assert_allclose(positions[2], obs0["agent_pos"] + [0.0, -0.6], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(positions[3], positions[2])
    assert [info["pushed"] for *_, info in out] == [False, False, True, True]
    # A constructor default applies to every episode; options={"push": None} disables it.
    env = PointMassEnv(push_step=1, push_displacement=(0.1, 0.2))
    obs0, _ = env.reset(seed=0)
    pushed = _drive(env, (0, 0), 1)[0][0]["agent_pos"]
    np.testing.assert_allclose(pushed, obs0["agent_pos"] + [0.1, 0.2])
    obs0, _ = env.reset(seed=0, options={"push": None})
    np.testing.assert_array_equal(_drive(env, (0, 0), 1)[0][0]["agent_pos"], obs0["agent_pos"])


def test_a_push_into_the_obstacle_is_a_collision():
    env = PointMassEnv(start_std=0.0)
    env.reset(seed=0, options={"push": {"step": 1, "displacement": (0.5, 0.0)}})
    ((_, terminated, info),) = _drive(env, (0.0, 0.0), 1)
    assert terminated and info["collision"]


@pytest.mark.parametrize(
    ("push", "match"),
    [
        ({"step": 0, "displacement": (0, 0)}, "push step must be an int >= 1"),
        ({"step": 2, "displacement": (0, np.nan)}, "2 finite numbers"),
        ({"step": 2}, "keys 'step' and 'displacement'"),
    ],
)
def test_bad_push(push, match):
    env = PointMassEnv()
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"push": push})
    if "displacement" in push:
        with pytest.raises(ValueError, match=match):
            PointMassEnv(push_step=push["step"], push_displacement=push["displacement"])


def test_bad_obstacle_radius():
    with pytest.raises(ValueError, match="obstacle_radius must be non-negative"):
        PointMassEnv(obstacle_radius=-0.1)


def test_lerobot_config_flags_reach_the_env():
    pytest.importorskip("lerobot.envs")
    from dataclasses import make_dataclass

    import draccus
    from lerobot.envs.configs import EnvConfig

    from torch_eioc.integrations.lerobot import EIOCPointMassEnvConfig

    Cli = make_dataclass("Cli", [("env", EnvConfig, None)])  # lerobot-eval's `env` field

    args = [
        "--env.type=eioc_point_mass",
        "--env.push_step=2",
        "--env.push_displacement=[0.0,-0.6]",
        "--env.obstacle_radius=0.2",
    ]
    cfg = draccus.parse(Cli, args=args).env
    assert isinstance(cfg, EIOCPointMassEnvConfig)
    env = make_env(**cfg.gym_kwargs)
    assert env.unwrapped.obstacle_radius == 0.2
    obs0, _ = env.reset(seed=0)
    for _ in range(2):
        obs, *_ = env.step(np.zeros(2, dtype=np.float32))
    np.testing.assert_allclose(obs["agent_pos"], obs0["agent_pos"] + [0.0, -0.6])
    with pytest.raises(ValueError, match="push_step must be an int >= 1"):
        EIOCPointMassEnvConfig(push_step=0)


def test_async_vector_env_matches_the_sync_one():
    """``use_async_envs=True`` is synchronous by default; opted in, forkserver workers work."""
    pytest.importorskip("lerobot.envs")
    from lerobot.envs import make_env as lerobot_make_env

    from torch_eioc.integrations.lerobot import EIOCPointMassEnvConfig

    default = EIOCPointMassEnvConfig(episode_length=10, noise_std=0.01)
    vec = lerobot_make_env(default, n_envs=2, use_async_envs=True)["eioc_point_mass"][0]
    assert type(vec).__name__ == "SyncVectorEnv"  # the default runs synchronously
    vec.close()
    cfg = EIOCPointMassEnvConfig(episode_length=10, noise_std=0.01, async_envs=True)
    results = []
    for use_async in (True, False):
        vec = lerobot_make_env(cfg, n_envs=2, use_async_envs=use_async)["eioc_point_mass"][0]
        assert type(vec).__name__ == ("AsyncVectorEnv" if use_async else "SyncVectorEnv")
        obs, _ = vec.reset(seed=[0, 1])
        steps = [obs["agent_pos"]]
        for _ in range(3):
            obs, *_ = vec.step(np.full((2, 2), 0.5, dtype=np.float32))
            steps.append(obs["environment_state"])
        vec.close()
        results.append(steps)
    for a, b in zip(*results, strict=True):
        np.testing.assert_array_equal(a, b)
