"""The ``eioc`` LeRobot policy's options: normalisation, position control, chunks, mode records."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot.policies")
pytest.importorskip("gymnasium")

from lerobot.configs import NormalizationMode
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors

from torch_eioc.data.lerobot import load_demonstrations, save_demonstrations
from torch_eioc.dynamics import LinearDynamics
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.integrations.lerobot import LeRobotEIOCConfig, LeRobotEIOCPolicy
from torch_eioc.learn import EnsembleIOC
from torch_eioc.policy import EIOCPolicy
from torch_eioc.sim.point_mass import PointMassConfig, point_mass_demonstrations

REPO = "local/point_mass"
SMALL = dict(n_modes=2, state_trees=4, trajectory_trees=10, em_iters=2)
NORMALISED = {
    "STATE": NormalizationMode.MEAN_STD,
    "ACTION": NormalizationMode.MIN_MAX,
    "ENV": NormalizationMode.IDENTITY,
    "VISUAL": NormalizationMode.IDENTITY,
}


@pytest.fixture(scope="module")
def demos():
    d, _ = point_mass_demonstrations(
        PointMassConfig(n_per_mode=4, horizon=20),
        generator=torch.Generator().manual_seed(5),
        dtype=torch.float32,
    )
    return d


@pytest.fixture(scope="module")
def velocity_meta(demos, tmp_path_factory):
    root = tmp_path_factory.mktemp("vel") / "ds"
    save_demonstrations(demos, REPO, root=root)
    return LeRobotDatasetMetadata(REPO, root=root)


@pytest.fixture(scope="module")
def position_meta(demos, tmp_path_factory):
    # A position-controlled robot: the action is the next target position, x' = u.
    root = tmp_path_factory.mktemp("pos") / "ds"
    save_demonstrations(replace(demos, actions=demos.states[:, 1:].clone()), REPO, root=root)
    return LeRobotDatasetMetadata(REPO, root=root)


def _config(**overrides) -> LeRobotEIOCConfig:
    return LeRobotEIOCConfig(**{**SMALL, "device": "cpu", "push_to_hub": False, **overrides})


@pytest.fixture(scope="module")
def plain(velocity_meta):
    return make_policy(_config(), ds_meta=velocity_meta)


# ---------------------------------------------------------------------- normalisation
@pytest.fixture(scope="module")
def normalised(velocity_meta):
    return make_policy(_config(normalization_mapping=NORMALISED), ds_meta=velocity_meta)


def test_normalisation_maps_follow_the_dataset_statistics(normalised, velocity_meta):
    stats = velocity_meta.stats
    s, a = stats["observation.state"], stats["action"]
    # LeRobot's formulas: MEAN_STD (x - mean) / (std + eps), MIN_MAX 2 (x - min) / (max - min) - 1.
    np.testing.assert_allclose(normalised.state_scale.numpy(), s["std"] + 1e-8, rtol=1e-6)
    np.testing.assert_allclose(normalised.state_offset.numpy(), s["mean"], rtol=1e-6, atol=1e-9)
    half_range = (a["max"] - a["min"]) / 2
    np.testing.assert_allclose(normalised.action_scale.numpy(), half_range, rtol=1e-6)
    np.testing.assert_allclose(
        normalised.action_offset.numpy(), (a["max"] + a["min"]) / 2, rtol=1e-6, atol=1e-6
    )


def test_normalised_fit_and_actions_against_a_direct_computation(normalised, velocity_meta):
    cfg = normalised.config
    a_x, b_x = normalised.state_scale, normalised.state_offset
    # Oracle: Algorithm 2 on the standardised states with x_n' = x_n + dt diag(1/a_x) w.
    demos = load_demonstrations(REPO, root=velocity_meta.root, action_key=None)
    standard = replace(demos, states=(demos.states - b_x) / a_x)
    dyn = LinearDynamics(torch.eye(2), 0.05 * torch.diag(1 / a_x), torch.eye(2))
    direct, report = EnsembleIOC(cfg.eioc_config()).fit(standard, dyn)
    torch.testing.assert_close(normalised.model.ensemble.components.mean, direct.components.mean)
    # The policy through LeRobot's processors acts in physical units: u = a_u u_n + b_u is the
    # velocity w of the plain EIOCPolicy on the standardised state.
    pre, post = make_pre_post_processors(cfg, dataset_stats=velocity_meta.stats)
    # control_cost="auto": the controller's R = c I with c from the fit, the same Σ0 (σ² = c)
    c = cfg.control_cost
    assert isinstance(c, float) and cfg.noise_scale == pytest.approx(c)
    tuned = phase_augmented_dynamics(
        LinearDynamics(torch.eye(2), 0.05 * torch.diag(1 / a_x), c * torch.eye(2), sigma2=c),
        cfg.horizon,
        phase_noise=cfg.phase_noise,
    )
    torch.testing.assert_close(tuned.noise_cov, report.dynamics.noise_cov)
    oracle = EIOCPolicy(direct, tuned, belief_filter=normalised.model.belief_filter)
    x = torch.tensor([[0.01, 0.02], [0.2, 0.3], [0.3, -0.25]])
    normalised.reset()
    oracle.reset()
    for t in range(4):
        u = post(normalised.select_action(pre({"observation.state": x})))
        w = oracle.select_action(torch.cat([(x - b_x) / a_x, torch.full((3, 1), t / 20)], -1))
        torch.testing.assert_close(u, w, rtol=1e-4, atol=1e-4)
        x = x + 0.05 * u


def test_normalised_policy_reaches_the_goal(normalised, velocity_meta):
    from torch_eioc.sim.point_mass_env import make_env

    pre, post = make_pre_post_processors(normalised.config, dataset_stats=velocity_meta.stats)
    successes = 0
    for seed in range(3):
        env = make_env(max_episode_steps=40)
        obs, _ = env.reset(seed=seed)
        normalised.reset()
        for _ in range(40):
            state = torch.as_tensor(obs["agent_pos"], dtype=torch.float32)[None]
            batch = pre({"observation.state": state})
            action = post(normalised.select_action(batch))
            obs, _, terminated, truncated, info = env.step(action[0].numpy())
            if terminated or truncated:
                break
        successes += int(info["is_success"])
    assert successes == 3


def test_normalisation_needs_statistics(velocity_meta):
    cfg = make_policy(_config(normalization_mapping=NORMALISED), ds_meta=velocity_meta).config
    with pytest.raises(ValueError, match=r"MEAN_STD needs dataset statistics"):
        LeRobotEIOCPolicy(cfg).set_normalisation(None)


# ---------------------------------------------------------------------- position control
def test_position_dynamics_is_the_integrator_of_the_velocity(plain, position_meta):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the configured dynamics explains the actions
        pos = make_policy(_config(dynamics="position"), ds_meta=position_meta)
    assert pos.dynamics_residuals["position"] == pytest.approx(0.0, abs=1e-6)
    assert pos.dynamics_residuals["integrator"] > 0.5  # the warning threshold
    # Same states, same internal model: the same ensemble as the velocity-controlled fit.
    torch.testing.assert_close(
        pos.model.ensemble.components.mean, plain.model.ensemble.components.mean, rtol=0, atol=0
    )
    # u = x + dt w, with w the integrator policy's velocity.
    x = torch.tensor([[0.0, 0.01], [0.1, 0.2]])
    pos.reset()
    plain.reset()
    for _ in range(3):
        u = pos.select_action({"observation.state": x})
        w = plain.select_action({"observation.state": x})
        torch.testing.assert_close(u, x + 0.05 * w)
        x = u  # the position-controlled plant, x' = u


def test_mismatched_dynamics_warn(position_meta):
    with pytest.warns(UserWarning, match=r"set --policy\.dynamics=position"):
        make_policy(_config(), ds_meta=position_meta)


# ---------------------------------------------------------------------- chunks
def test_action_chunk_is_a_side_effect_free_look_ahead(velocity_meta):
    pol = make_policy(_config(chunk_size=6), ds_meta=velocity_meta)
    x0 = torch.tensor([[0.01, -0.02], [0.02, 0.03]])
    pol.reset()
    first = pol.predict_action_chunk({"observation.state": x0})
    second = pol.predict_action_chunk({"observation.state": x0})
    assert first.shape == (2, 6, 2) and torch.equal(first, second)
    assert pol._step == 0 and not pol.model.episode_state()[1]
    # On a plant that follows the model's mean, the closed loop gives the same actions.
    x = x0
    for k in range(6):
        u = pol.select_action({"observation.state": x})
        torch.testing.assert_close(u, first[:, k], rtol=1e-5, atol=1e-6)
        x = x + 0.05 * u
    # Mid-episode, a chunk does not disturb the episode either.
    belief, step = pol.model.belief.clone(), pol._step
    pol.predict_action_chunk({"observation.state": x})
    assert torch.equal(pol.model.belief, belief) and pol._step == step
    pol.reset()
    assert pol.predict_action_chunk({"observation.state": x0[0]}).shape == (6, 2)


# ---------------------------------------------------------------------- mode records
def test_mode_representatives_are_the_most_typical_members(plain, velocity_meta, tmp_path):
    cfg = plain.config
    membership = plain.fit_report.mode_membership.numpy()  # (N, S)
    states = load_demonstrations(REPO, root=velocity_meta.root, action_key=None).states.numpy()
    assert cfg.mode_sizes == membership.sum(0).tolist()
    for s, rep in enumerate(cfg.mode_representatives):  # brute force, mode by mode
        members = np.flatnonzero(membership[:, s])
        mean = states[members].mean(0)
        dists = [np.linalg.norm(states[i] - mean) for i in members]
        assert rep == members[int(np.argmin(dists))] and membership[rep, s]
    plain.save_pretrained(tmp_path / "ckpt")
    saved = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert saved["mode_representatives"] == cfg.mode_representatives
    assert saved["mode_sizes"] == cfg.mode_sizes
    ckpt = tmp_path / "ckpt"
    loaded = LeRobotEIOCPolicy.from_pretrained(ckpt, config=replace(cfg, mode_names=["l", "r"]))
    assert loaded.config.mode_names == ["l", "r"]
    with pytest.raises(ValueError, match="mode_names must name the 2 fitted modes"):
        LeRobotEIOCPolicy.from_pretrained(ckpt, config=replace(cfg, mode_names=["l"]))
