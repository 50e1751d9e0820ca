"""The handwriting gymnasium env and its LeRobot env config."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("gymnasium")

import gymnasium as gym

from torch_eioc.sim.handwriting import (
    Canvas,
    HandwritingConfig,
    environment_state,
    letter_demonstrations,
    record_on_arm,
)
from torch_eioc.sim.handwriting_env import GYM_ID, HandwritingEnv

PUSH = {
    "push_magnitude": (0.02, 0.03),
    "push_start": (3, 6),
    "push_duration": 4,
    "push_angle": 15.0,
}


@pytest.fixture(scope="module")
def demo():
    env = HandwritingEnv()
    cfg = HandwritingConfig(n_writers=2, demos_per_writer=1, horizon=30)
    letters = letter_demonstrations(cfg, generator=torch.Generator().manual_seed(2))
    return record_on_arm(env.arm, letters)


def test_observation_is_the_datasets_convention(demo):
    env = gym.make(GYM_ID, episode_steps=30, max_episode_steps=30)
    obs, info = env.reset(seed=0, options={"q0": demo.joints[0, 0].numpy()})
    assert obs["agent_pos"].shape == (7,) and obs["environment_state"].shape == (5,)
    assert env.observation_space.contains(obs)
    expected = environment_state(demo.pen[0, 0])
    np.testing.assert_allclose(obs["environment_state"], expected.numpy(), atol=1e-12)
    assert info["intervention"]["magnitude"] == 0.0 and "letter_style" not in info


@pytest.mark.parametrize("index", [0, 1])
def test_replaying_a_demonstration_writes_its_letter(demo, index):
    style = demo.letters.style_names[int(demo.letters.style[index])]
    env = HandwritingEnv(episode_steps=30, success_style=style)
    env.reset(seed=0, options={"q0": demo.joints[index, 0].numpy()})
    for t in range(30):
        _obs, reward, terminated, _, info = env.step(demo.actions[index, t].numpy())
        assert terminated == (t == 29)
    np.testing.assert_allclose(env.pen_path, demo.pen[index, :, :2].numpy(), atol=1e-9)
    assert info["letter_style"] == style and info["letter_legible"] and info["is_success"]
    assert reward == 1.0 and info["letter_distance"].shape == (2,)
    other = next(s for s in demo.letters.style_names if s != style)
    env = HandwritingEnv(episode_steps=30, success_style=other)
    env.reset(seed=0, options={"q0": demo.joints[index, 0].numpy()})
    for t in range(30):
        _, reward, _, _, info = env.step(demo.actions[index, t].numpy())
    assert not info["is_success"] and reward == 0.0 and info["letter_style"] == style


def test_start_is_the_letters_start_with_jitter():
    env = HandwritingEnv(pen_start_std=0.002)
    starts = []
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        starts.append(obs["environment_state"][3:])
    starts = np.stack(starts)
    np.testing.assert_allclose(starts.mean(0), env.start_point.numpy(), atol=0.004)
    assert starts.std(0).min() > 0
    still = HandwritingEnv()
    obs, _ = still.reset(seed=0)
    np.testing.assert_allclose(obs["environment_state"][3:], still.start_point.numpy(), atol=1e-7)


def test_randomised_push_is_seeded_paired_and_moves_the_pen():
    env = HandwritingEnv(pen_start_std=0.001, **PUSH)
    none = HandwritingEnv(pen_start_std=0.001, **{**PUSH, "push_magnitude": (0.0, 0.0)})
    _, _, rot = (None, *Canvas().frame())
    pushes = []
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        obs_none, info_none = none.reset(seed=seed)
        _again, info_again = env.reset(seed=seed)
        np.testing.assert_array_equal(obs["agent_pos"], obs_none["agent_pos"])  # paired trials
        assert info_again["intervention"] == info["intervention"]
        assert info_none["intervention"]["magnitude"] == 0.0
        push = info["intervention"]
        assert 0.02 <= push["magnitude"] <= 0.03 and 3 <= push["start_step"] <= 6
        d = torch.tensor(push["direction"], dtype=torch.float64)
        uvw = rot.T @ d  # direction in canvas coordinates
        assert abs(float(uvw[2])) < 1e-12
        assert abs(math.degrees(math.atan2(float(uvw[1]), float(uvw[0])))) <= 15.0
        pushes.append(push["magnitude"])
        # holding still, the pen moves by exactly the push over its window
        start = env.pen_path[-1].copy()
        for _ in range(push["start_step"] + push["duration"] + 2):
            env.step(env.joints)
        moved = env.pen_path[-1] - start
        assert np.linalg.norm(moved) == pytest.approx(push["magnitude"], rel=1e-4)
    assert len(set(pushes)) == 6
    # an explicit push in the options wins, without changing the trial's start
    obs, info = env.reset(seed=0, options={"intervention": None})
    assert info["intervention"]["magnitude"] == 0.0


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="letter"):
        HandwritingEnv(letter="Z")
    with pytest.raises(ValueError, match="success_style"):
        HandwritingEnv(success_style="clockwise")
    with pytest.raises(ValueError, match="push_magnitude"):
        HandwritingEnv(push_magnitude=(0.03, 0.01))
    with pytest.raises(ValueError, match="push_direction"):
        HandwritingEnv(push_direction=(0.0, 0.0))
    with pytest.raises(ValueError, match="episode_steps"):
        HandwritingEnv(episode_steps=1)


def test_lerobot_env_config_builds_the_env():
    pytest.importorskip("lerobot.envs")
    from lerobot.envs.factory import make_env

    from torch_eioc.integrations.lerobot import EIOCHandwritingEnvConfig

    cfg = EIOCHandwritingEnvConfig(
        episode_length=12,
        success_style="bowl-first",
        push_magnitude=[0.01, 0.02],
        push_start=[2, 3],
    )
    assert cfg.features["environment_state"].shape == (5,)
    assert cfg.features["agent_pos"].shape == (7,)
    envs = make_env(cfg, n_envs=2)
    vec = next(iter(next(iter(envs.values())).values()))
    obs, _info = vec.reset(seed=[0, 1])
    assert obs["environment_state"].shape == (2, 5)
    inner = vec.envs[0].unwrapped
    assert isinstance(inner, HandwritingEnv) and inner.episode_steps == 12 and inner.dt == 0.05
    assert 0.01 <= inner.episode_intervention.magnitude <= 0.02
    vec.close()
