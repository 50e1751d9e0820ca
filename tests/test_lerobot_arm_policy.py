"""The ``eioc`` LeRobot policy on an arm dataset (``feature_map="arm_task"``), ``eioc_arm_reach``.

The dataset holds scripted reaches of the simulated iiwa: ``observation.state`` = joints (7,),
``observation.environment_state`` = [tool (3), goal (3)], ``action`` = joint targets. The
policy fits in task space (tool − goal, + phase) and acts in joint targets through DLS IK.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("lerobot.policies")

from lerobot.configs import PreTrainedConfig
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from torch_eioc import Demonstrations
from torch_eioc.data.lerobot import save_demonstrations
from torch_eioc.dynamics import LinearDynamics, transition_log_likelihood
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.integrations.lerobot import LeRobotEIOCConfig, LeRobotEIOCPolicy
from torch_eioc.policy import EIOCPolicy
from torch_eioc.sim.arm_env import ArmReachEnv
from torch_eioc.tuning import typical_gain

REPO = "local/arm_reach"
ENV = "observation.environment_state"
STATE = "observation.state"
FPS, T, N = 100, 40, 10
SMALL = dict(n_modes=1, state_trees=4, trajectory_trees=10, em_iters=3)
ARM = dict(feature_map="arm_task", goal_indices=[3, 4, 5])
DISCOVER = "--env.discover_packages_path=torch_eioc.integrations.lerobot"


def _reaches(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scripted reaches: a minimum-jerk tool path to the goal, tracked by 3 DLS steps."""
    env = ArmReachEnv(start_std=0.05, dt=1.0 / FPS)
    joints, env_states, actions = [], [], []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        goal, start = torch.from_numpy(env.goal), torch.from_numpy(env.tool_position.copy())
        q_ep, s_ep, a_ep = [obs["agent_pos"]], [obs["environment_state"]], []
        for t in range(T):
            s = (t + 1) / T
            target = start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)
            q = torch.from_numpy(obs["agent_pos"])
            for _ in range(3):
                q = env.arm.dls_ik_step(q, target)
            obs, *_ = env.step(q.numpy())
            a_ep.append(q.numpy())
            q_ep.append(obs["agent_pos"])
            s_ep.append(obs["environment_state"])
        joints.append(np.stack(q_ep))
        env_states.append(np.stack(s_ep))
        actions.append(np.stack(a_ep))
    return tuple(torch.from_numpy(np.stack(x)).float() for x in (joints, env_states, actions))  # type: ignore[return-value]


@pytest.fixture(scope="module")
def recorded() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return _reaches(N, seed=0)


@pytest.fixture(scope="module")
def dataset_root(recorded, tmp_path_factory) -> Path:
    joints, env_states, actions = recorded
    root = tmp_path_factory.mktemp("lerobot_arm") / "arm_reach"
    save_demonstrations(
        Demonstrations(states=joints, actions=actions, fps=FPS),
        REPO,
        root=root,
        robot_type="iiwa7",
        frame_features={ENV: env_states},
    )
    return root


@pytest.fixture(scope="module")
def meta(dataset_root) -> LeRobotDatasetMetadata:
    return LeRobotDatasetMetadata(REPO, root=dataset_root)


def _config(**overrides) -> LeRobotEIOCConfig:
    return LeRobotEIOCConfig(**{**SMALL, **ARM, "device": "cpu", "push_to_hub": False, **overrides})


@pytest.fixture(scope="module")
def policy(meta) -> LeRobotEIOCPolicy:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pol = make_policy(_config(), ds_meta=meta)
    # control_cost="auto" (the default): the cost of gain 0.9, so no small-gain warning
    assert not [w for w in caught if "closes only" in str(w.message)]
    assert isinstance(pol.config.control_cost, float)
    assert typical_gain(pol.model.ensemble, pol.model.dynamics) == pytest.approx(0.9, abs=1e-6)
    return pol


def test_explicit_unit_control_cost_warns_of_a_small_gain(meta):
    with pytest.warns(UserWarning, match="one control step closes only"):
        pol = make_policy(_config(control_cost=1.0), ds_meta=meta)
    assert pol.config.control_cost == 1.0 and pol.config.noise_scale == 1.0


def _batch(envs: list[ArmReachEnv], obs: list[dict]) -> dict[str, torch.Tensor]:
    return {
        STATE: torch.from_numpy(np.stack([o["agent_pos"] for o in obs])).float(),
        ENV: torch.from_numpy(np.stack([o["environment_state"] for o in obs])).float(),
    }


# ---------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"feature_map": "pixels"}, "feature_map must be one of"),
        ({"phase": "time"}, "phase must be one of"),
        ({"arm": "ur5"}, "arm must be one of"),
        ({"chunk_size": 2}, "chunk_size must be 1 with feature_map='arm_task'"),
        ({"task_dims": [1, 0]}, "task_dims must be increasing"),
        ({"goal_indices": [3, 4]}, "goal_indices must be 3"),
        ({"tool_offset": [0.0]}, "tool_offset must hold 3 floats"),
        ({"ik_iters": 0}, "ik_iters must be a positive int"),
        ({"normalization_mapping": {"STATE": "MEAN_STD"}}, "must be IDENTITY with"),
    ],
)
def test_arm_config_rejects_bad_fields(overrides, match):
    with pytest.raises(ValueError, match=match):
        _config(**overrides)


def test_arm_features_are_validated():
    from lerobot.configs import FeatureType, PolicyFeature

    bad = _config(goal_indices=[3, 4, 9])
    bad.input_features = {
        STATE: PolicyFeature(type=FeatureType.STATE, shape=(7,)),
        ENV: PolicyFeature(type=FeatureType.ENV, shape=(6,)),
    }
    bad.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}
    with pytest.raises(ValueError, match=r"goal_indices=\[3, 4, 9\] need the input feature"):
        LeRobotEIOCPolicy(bad)
    bad.goal_indices = [3, 4, 5]
    bad.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(6,))}
    with pytest.raises(ValueError, match=r"of shape \(7,\) \(joints, joint targets\)"):
        LeRobotEIOCPolicy(bad)


# ---------------------------------------------------------------------- fit in task space
def test_fit_is_in_task_space(policy, recorded):
    cfg = policy.config
    assert cfg.horizon == T and cfg.dt == pytest.approx(1.0 / FPS)
    assert policy.model.ensemble.dim == 4  # tool - goal (3) + phase
    joints, env_states, _ = recorded
    # Oracle: the env's own record of the tool tip and the goal.
    want = env_states[..., :3] - env_states[..., 3:6]
    obs = torch.cat([joints, env_states], -1)
    phase = (torch.arange(T + 1) / T).expand(N, -1)
    got = policy.model.feature_map_module.features(obs, phase)
    torch.testing.assert_close(got[..., :3], want, atol=2e-6, rtol=0)
    torch.testing.assert_close(got[..., 3], phase, atol=0, rtol=0)


def test_action_is_the_ik_of_the_task_control(policy, recorded):
    """select_action = one DLS step towards fk(q) + dt·u, u the task-space belief control."""
    joints, env_states, _ = recorded
    q, s = joints[:3, 5], env_states[:3, 5]  # (3, 7), (3, 6)
    policy.reset()
    for _ in range(5):  # the clock phase is step 5 / T on the sixth call
        policy.select_action({STATE: joints[:3, 0], ENV: env_states[:3, 0]})
    action = policy.select_action({STATE: q, ENV: s})
    assert action.shape == (3, 7)
    # Independent composition: the same (one-mode, so belief-free) ensemble in task space,
    # without maps, then one DLS step of the arm.
    assert policy.model.n_modes == 1
    bare = EIOCPolicy(policy.model.ensemble, policy.model.dynamics, controller="belief")
    arm = policy.model.feature_map_module.task.arm
    p = arm.fk(q)
    x = torch.cat([p - s[:, 3:], torch.full((3, 1), 5 / T)], -1)
    u = bare.select_action(x)
    want = arm.dls_ik_step(q, p + cfg_dt(policy) * u)
    torch.testing.assert_close(action, want, atol=1e-5, rtol=0)


def cfg_dt(policy: LeRobotEIOCPolicy) -> float:
    assert policy.config.dt is not None
    return policy.config.dt


def test_batched_joint_targets_drive_the_arm_to_the_goal(policy):
    envs = [ArmReachEnv(start_std=0.05, dt=1.0 / FPS) for _ in range(3)]
    obs = [env.reset(seed=100 + i)[0] for i, env in enumerate(envs)]
    policy.reset()
    done = [False] * 3
    for _ in range(120):
        action = policy.select_action(_batch(envs, obs))
        assert action.shape == (3, 7) and action.dtype == torch.float32
        for i, env in enumerate(envs):
            if not done[i]:
                obs[i], _, done[i], _, _ = env.step(action[i].double().numpy())
        if all(done):
            break
    distances = [float(np.linalg.norm(env.tool_position - env.goal)) for env in envs]
    assert all(done), distances
    assert max(distances) <= 0.01


def test_intent_gate_runs_in_task_space(policy, tmp_path):
    """The gate observes the task-space control; one mode: it cannot move the belief."""
    policy.save_pretrained(tmp_path / "ckpt")
    overrides = ["--intent_gate=true", "--intent_threshold=0.05", "--intent_goal_phase=1.0"]
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "ckpt", cli_overrides=overrides)
    gated = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt", config=cfg)
    assert gated.model.intent_gate is not None and gated.model.intent_gate.goal_phase == 1.0
    envs = [ArmReachEnv(start_std=0.05, dt=1.0 / FPS) for _ in range(2)]
    obs = [env.reset(seed=200 + i)[0] for i, env in enumerate(envs)]
    policy.reset()
    gated.reset()
    for _ in range(6):
        batch = _batch(envs, obs)
        action = gated.select_action(batch)
        assert torch.equal(action, policy.select_action(batch))
        assert gated.model.gate_decision.shape == (2,)
        for i, env in enumerate(envs):
            obs[i] = env.step(action[i].double().numpy())[0]
    gate_state = gated.model.episode_state()[4]
    assert gate_state is not None and gate_state.u.shape == (2, 3)  # the task-space control


def test_chunk_leaves_the_episode_state(policy, recorded):
    joints, env_states, _ = recorded
    batch = {STATE: joints[:2, 0], ENV: env_states[:2, 0]}
    policy.reset()
    chunk = policy.predict_action_chunk(batch)
    again = policy.predict_action_chunk(batch)
    assert chunk.shape == (2, 1, 7) and torch.equal(chunk, again)
    torch.testing.assert_close(policy.select_action(batch), chunk[:, 0], rtol=0, atol=0)


# ---------------------------------------------------------------------- training loss
def _pairs(root: Path) -> dict[str, torch.Tensor]:
    delta = {STATE: [0.0, 1.0 / FPS], ENV: [0.0, 1.0 / FPS]}
    ds = LeRobotDataset(REPO, root=root, delta_timestamps=delta, video_backend="pyav")
    index = [i for i in range(len(ds)) if i % 7 == 0 or i % (T + 1) == T]
    return torch.utils.data.default_collate([ds[i] for i in index])


def test_forward_nll_is_eq7_in_task_space(policy, dataset_root):
    batch = _pairs(dataset_root)
    loss, info = policy.forward(batch)
    env, pad = batch[ENV], batch[f"{STATE}_is_pad"][:, 1]
    frame = torch.round(batch["timestamp"].double() * FPS).float()
    rel = env[..., :3] - env[..., 3:6]  # (B, 2, 3), recorded by the env
    x = torch.cat([rel[:, 0], (frame / T)[:, None]], -1)[~pad]
    x_next = torch.cat([rel[:, 1], ((frame + 1) / T)[:, None]], -1)[~pad]
    eye = torch.eye(3)
    dyn = phase_augmented_dynamics(LinearDynamics(eye, eye / FPS, eye), T)
    expected = -transition_log_likelihood(policy.model.ensemble, dyn, x, x_next).mean()
    assert bool(pad.any())
    # features from FK of float32 joints vs the env's float64 record: ~1e-6 m
    torch.testing.assert_close(loss, expected, rtol=2e-3, atol=2e-2)
    assert info["nll"] == pytest.approx(float(loss.detach()))


def test_action_term_is_differentiable_through_fk_and_ik(meta, dataset_root):
    pol = make_policy(_config(action_weight=1.0), ds_meta=meta)
    batch = _pairs(dataset_root)
    loss, info = pol.forward(batch)
    assert set(info) == {"nll", "action_mse"}
    # Oracle: the one-mode task-space control at [tool - goal, t / T], one DLS step of the arm.
    assert pol.model.n_modes == 1
    q, env = batch[STATE][:, 0], batch[ENV][:, 0]
    frame = torch.round(batch["timestamp"].double() * FPS).float()
    arm = pol.model.feature_map_module.task.arm
    bare = EIOCPolicy(pol.model.ensemble, pol.model.dynamics, controller="belief")
    with torch.no_grad():
        p = arm.fk(q)
        u = bare.select_action(torch.cat([p - env[:, 3:], (frame / T)[:, None]], -1))
        want = (arm.dls_ik_step(q, p + u / FPS) - batch["action"]).pow(2).mean()
    assert info["action_mse"] == pytest.approx(float(want), rel=1e-4)
    loss.backward()
    grads = [p.grad for p in pol.get_optim_params()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)
    assert any(bool(g.abs().sum() > 0) for g in grads)


# ---------------------------------------------------------------------- save / load, progress
@pytest.mark.parametrize("phase", ["clock", "progress"])
def test_save_load_reproduces_joint_targets(meta, recorded, tmp_path, phase):
    pol = make_policy(_config(phase=phase), ds_meta=meta)
    if phase == "progress":
        paths = pol.state_dict()["arm_phase_paths"]
        assert paths.shape == (1, T + 1, 3)
    pol.save_pretrained(tmp_path / "ckpt")
    loaded = LeRobotEIOCPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.state_dict().keys() == pol.state_dict().keys()
    joints, env_states, _ = recorded
    pol.reset()
    loaded.reset()
    for t in range(0, T, 8):
        batch = {STATE: joints[:2, t], ENV: env_states[:2, t]}
        assert torch.equal(pol.select_action(batch), loaded.select_action(batch))


def test_progress_phase_follows_the_demonstration(meta, recorded):
    pol = make_policy(_config(phase="progress"), ds_meta=meta)
    joints, env_states, _ = recorded
    fmap = pol.model.feature_map_module
    fmap.reset()
    obs = torch.cat([joints[:1], env_states[:1]], -1)[0]  # (T+1, 13), one demonstration
    phases = torch.stack([fmap.features(o[None])[0, -1] for o in obs])
    assert bool((phases.diff() >= 0).all())  # monotone
    assert float(phases[-1]) > 0.8 and float(phases[0]) < 0.2


# ---------------------------------------------------------------------- command line
def _cli(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed next to {sys.executable}")
    return found


def _run(args: list[str], tmp: Path) -> None:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    proc = subprocess.run(
        [*args, DISCOVER], cwd=tmp, env=env, capture_output=True, text=True, timeout=240
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr[:3000]


def test_cli_arm_train_and_eval(dataset_root, tmp_path):
    out = tmp_path / "run"
    _run(
        [
            _cli("lerobot-train"),
            "--policy.type=eioc",
            *(f"--policy.{key}={value}" for key, value in SMALL.items()),
            "--policy.feature_map=arm_task",
            "--policy.goal_indices=[3,4,5]",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={REPO}",
            f"--dataset.root={dataset_root}",
            f"--output_dir={out}",
            "--steps=4",
            "--batch_size=32",
            "--log_freq=2",
            "--save_freq=4",
            "--num_workers=0",
            "--wandb.enable=false",
        ],
        tmp_path,
    )
    trained = out / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((trained / "config.json").read_text())
    assert config["feature_map"] == "arm_task" and config["horizon"] == T
    _run(
        [
            _cli("lerobot-eval"),
            f"--policy.path={trained}",
            "--policy.device=cpu",
            "--env.type=eioc_arm_reach",
            "--env.episode_length=120",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]
    assert info["n_episodes"] == 2
    assert info["pc_success"] == 100.0  # both reaches end within the goal tolerance
