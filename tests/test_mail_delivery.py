"""The mail-delivery task: layouts, the scripted demonstrator, the route check and the env."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pytest.importorskip("gymnasium")

from torch_eioc.sim import mail_delivery as md
from torch_eioc.sim.arm import KinematicArm
from torch_eioc.sim.mail_delivery_env import GYM_ID, MailDeliveryEnv

F64 = torch.float64


@pytest.fixture(scope="module")
def arm() -> KinematicArm:
    return KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.1)


@pytest.fixture(scope="module")
def recording(arm):
    gen = torch.Generator().manual_seed(3)
    layouts = md.sample_layouts(6, generator=gen)
    modes = torch.arange(6) % 3
    return md.record_demonstrations(arm, layouts, modes, generator=gen)


def test_layout_sampler_respects_ranges_and_separations() -> None:
    ranges = md.LayoutRanges()
    gen = torch.Generator().manual_seed(0)
    layouts = md.sample_layouts(300, ranges=ranges, generator=gen)
    assert layouts.shape == (300, 6, 3) and layouts.dtype == F64
    boxes = [ranges.mail, ranges.via, ranges.via, ranges.mailbox, ranges.mailbox, ranges.mailbox]
    for j, box in enumerate(boxes):
        for axis, (lo, hi) in enumerate(box):
            values = layouts[:, j, axis]
            assert bool((values >= lo).all()) and bool((values <= hi).all()), (j, axis)
    # brute-force horizontal separations, landmark pair by pair
    xy = layouts[..., :2].numpy()
    smallest = np.full(300, np.inf)
    for a, b in itertools.combinations(range(6), 2):
        smallest = np.minimum(smallest, np.hypot(*(xy[:, a] - xy[:, b]).T))
    np.testing.assert_allclose(md.min_separation(layouts).numpy(), smallest, rtol=1e-12)
    assert smallest.min() >= ranges.min_separation
    # seeded, and the boxes are used (not a single point)
    again = md.sample_layouts(300, ranges=ranges, generator=torch.Generator().manual_seed(0))
    assert torch.equal(layouts, again)
    assert float(layouts[:, 3, 1].std()) > 0.03


def test_layout_sampler_rejects_impossible_ranges() -> None:
    tight = md.LayoutRanges(
        via=((0.5, 0.51), (0.0, 0.01), (0.15, 0.15)), min_separation=0.05, max_tries=3
    )
    with pytest.raises(ValueError, match="min_separation"):
        md.sample_layouts(4, ranges=tight, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="mail"):
        md.LayoutRanges(mail=((0.6, 0.5), (0, 1), (0, 1)))


def test_compatible_and_expected_modes() -> None:
    compatible = {(r, h) for r in range(3) for h in range(3) if md.compatible_modes(r, h)}
    assert compatible == {(0, 0), (1, 1), (2, 2), (1, 2), (2, 1)}
    assert md.expected_mode(1, 2) == 2 and md.expected_mode(1, 0) == 1
    assert md.expected_mode(0, 2) == 0 and md.expected_mode(2, None) == 2
    with pytest.raises(ValueError, match="human_mode"):
        md.compatible_modes(0, 3)


def test_scripted_demonstrations_pass_their_own_mode_only(recording) -> None:
    routes = md.track_routes(recording.tool, recording.layouts)
    for mode in range(3):
        ok = md.route_success(routes, mode)
        assert torch.equal(ok, recording.modes == mode), mode
    # the demonstrator tracks its plan and delivers before the horizon
    assert float((recording.tool - recording.path).norm(dim=-1).max()) < 1e-3
    assert bool((routes.delivery_step > 0).all())
    assert bool((routes.delivery_step <= recording.joints.shape[1] - 1).all())


def _straight(points: list[tuple[float, float, float]], steps: int = 20) -> torch.Tensor:
    pts = torch.tensor(points, dtype=F64)
    s = torch.linspace(0, 1, steps, dtype=F64)[:, None]
    return torch.cat([a + s * (b - a) for a, b in itertools.pairwise(pts)])


def test_route_rules_follow_the_order_of_visits() -> None:
    layout = torch.tensor(
        [[0.5, -0.4, 0.15], [0.5, 0.0, 0.15], [0.7, 0.0, 0.15],
         [0.4, 0.3, 0.15], [0.55, 0.3, 0.15], [0.7, 0.3, 0.15]],
        dtype=F64,
    )  # fmt: skip
    up = (0.0, 0.0, 0.2)

    def above(j: int) -> tuple[float, float, float]:
        p = layout[j].tolist()
        return (p[0] + up[0], p[1] + up[1], p[2] + up[2])

    def at(j: int) -> tuple[float, float, float]:
        return tuple(layout[j].tolist())  # type: ignore[return-value]

    # mail -> cyan -> mailbox 0 (lifted between landmarks): mode 0
    good = _straight([above(0), at(0), above(0), above(1), at(1), above(1), above(3), at(3)])
    # cyan before the mail does not count: mail -> mailbox 0 directly fails every mode
    early = _straight([above(1), at(1), above(1), above(0), at(0), above(0), above(3), at(3)])
    # mail -> cyan -> orange -> mailbox 1: two via areas, fails modes 0 and 1
    both = _straight(
        [above(0), at(0), above(0), above(1), at(1), above(1), above(2), at(2), above(2),
         above(4), at(4)]
    )  # fmt: skip
    # mail -> orange -> mailbox 2, then on to mailbox 1: only the first delivery counts
    first = _straight(
        [above(0), at(0), above(0), above(2), at(2), above(2), above(5), at(5), above(5),
         above(4), at(4)]
    )  # fmt: skip
    paths = [good, early, both, first]
    length = max(p.shape[0] for p in paths)
    padded = torch.stack([torch.cat([p, p[-1:].expand(length - p.shape[0], 3)]) for p in paths])
    routes = md.track_routes(padded, layout.expand(4, 6, 3))
    assert routes.delivered.tolist() == [0, 0, 1, 2]
    assert routes.via.tolist() == [[True, False], [False, False], [True, True], [False, True]]
    expected = {0: [True, False, False, False], 1: [False] * 4, 2: [False, False, False, True]}
    for mode, flags in expected.items():
        assert md.route_success(routes, mode).tolist() == flags, mode
    with pytest.raises(ValueError, match="mode"):
        md.route_success(routes, 3)


def test_environment_state_layout() -> None:
    tool = torch.tensor([[0.1, 0.2, 0.3]], dtype=F64)
    layout = torch.arange(18, dtype=F64).reshape(1, 6, 3)
    state = md.environment_state(tool, layout, torch.tensor([0.25], dtype=F64), torch.tensor([2]))
    assert state.shape == (1, len(md.ENV_STATE_NAMES)) == (1, 25)
    assert state[0, :3].tolist() == [0.1, 0.2, 0.3]
    assert state[0, 3:21].tolist() == list(range(18))
    assert state[0, 21:].tolist() == [0.25, 0.0, 0.0, 1.0]
    assert md.ENV_STATE_NAMES[3] == "mail_x" and md.ENV_STATE_NAMES[21] == "phase"


def test_env_replays_a_recording_exactly(recording) -> None:
    env = MailDeliveryEnv(render_mode=None)
    for i in range(recording.joints.shape[0]):
        options = {"layout": recording.layouts[i].numpy(), "robot_mode": int(recording.modes[i])}
        obs, info = env.reset(seed=i, options=options)
        np.testing.assert_array_equal(obs["environment_state"], recording.env_state[i, 0].numpy())
        for t in range(recording.actions.shape[1]):
            obs, reward, terminated, _, info = env.step(recording.actions[i, t].numpy())
            np.testing.assert_allclose(obs["agent_pos"], recording.joints[i, t + 1].numpy())
            np.testing.assert_allclose(
                obs["environment_state"], recording.env_state[i, t + 1].numpy()
            )
            if terminated:
                break
        assert terminated and info["is_success"] and reward == 1.0
        assert info["delivered"] == md.MODE_ROUTES[int(recording.modes[i])][2] - 3


def test_env_seed_fixes_the_trial_whatever_the_options() -> None:
    a = MailDeliveryEnv(render_mode=None)
    b = MailDeliveryEnv(render_mode=None, human_mode=1, move_magnitude=(0.05, 0.06))
    _, ia = a.reset(seed=7)
    _, ib = b.reset(seed=7)
    np.testing.assert_array_equal(ia["layout"], ib["layout"])
    assert ia["robot_mode"] == ib["robot_mode"] and ia["human_mode"] == -1
    assert ib["human_mode"] == 1
    _, ic = a.reset(seed=8)
    assert not np.array_equal(ia["layout"], ic["layout"])


def test_env_moves_the_target_mailbox_on_the_fly() -> None:
    env = MailDeliveryEnv(
        render_mode=None, robot_mode=1, move_magnitude=(0.05, 0.06), move_duration=4
    )
    _, info = env.reset(seed=2)
    before = info["layout"].copy()
    q = env.joints
    for _ in range(env.horizon):
        _, _, terminated, _, info = env.step(q.astype(np.float32))
        assert not terminated
    after = info["layout"]
    moved = np.linalg.norm(after - before, axis=-1)
    assert moved[4] > 0 and np.count_nonzero(moved) == 1  # mailbox 1 only
    assert 0.05 <= moved[4] <= 0.06 + 1e-12 and after[4, 2] == before[4, 2]
    assert float(md.min_separation(torch.from_numpy(after))) >= env.ranges.min_separation
    lo, hi = env.move_phase
    assert round(lo * env.horizon) <= info["moved_step"] <= round(hi * env.horizon)


def test_env_human_pushes_towards_the_human_mailbox() -> None:
    env = MailDeliveryEnv(render_mode=None, robot_mode=0, human_mode=2, push_duration=5)
    _, info = env.reset(seed=4)
    q = env.joints
    tool = [env.tool_position]
    active = []
    for _ in range(env.horizon):
        _, _, terminated, _, info = env.step(q.astype(np.float32))
        tool.append(env.tool_position)
        active.append(info["intervention_active"])
        if terminated:
            break
    start = info["push_step"]
    lo, hi = env.push_phase
    assert round(lo * env.horizon) <= start <= round(hi * env.horizon)
    assert np.flatnonzero(active).tolist() == list(range(start, start + 5))
    push = np.asarray(tool[start + 5]) - np.asarray(tool[start])
    target = info["layout"][5, :2] - np.asarray(tool[start])[:2]
    assert abs(push[2]) < 1e-6  # horizontal
    cos = push[:2] @ target / (np.linalg.norm(push[:2]) * np.linalg.norm(target))
    assert cos > 0.999
    share = np.linalg.norm(push[:2]) / np.linalg.norm(target)
    f0, f1 = env.push_fraction
    assert f0 - 1e-3 <= share <= f1 + 1e-3
    assert info["expected_mode"] == 0  # mode 0 -> 2 is not compatible


def test_env_is_registered_and_validates() -> None:
    import gymnasium as gym

    env = gym.make(GYM_ID, render_mode="rgb_array", max_episode_steps=3)
    obs, _ = env.reset(seed=0)
    assert obs["agent_pos"].shape == (7,) and obs["environment_state"].shape == (25,)
    assert env.render().shape == (96, 96, 3)
    with pytest.raises(ValueError, match="robot_mode"):
        MailDeliveryEnv(robot_mode=3)
    with pytest.raises(ValueError, match="push_fraction"):
        MailDeliveryEnv(push_fraction=(0.5, 1.5))
    with pytest.raises(ValueError, match="layout"):
        MailDeliveryEnv(render_mode=None).reset(options={"layout": np.zeros((5, 3))})


def test_demonstrator_config_validates() -> None:
    with pytest.raises(ValueError, match="reach_fraction"):
        md.DemonstratorConfig(reach_fraction=(0.5, 0.45))
    with pytest.raises(ValueError, match="leave time"):
        md.DemonstratorConfig(reach_fraction=(0.4, 0.45), transit_fraction=(0.4, 0.45))
    assert math.isclose(md.DemonstratorConfig(fps=20).dt, 0.05)


def test_mail_dataset_round_trip(recording, tmp_path) -> None:
    pytest.importorskip("lerobot.datasets")
    from torch_eioc.data.lerobot import load_demonstrations

    sub = recording._replace(
        joints=recording.joints[:3],
        actions=recording.actions[:3],
        env_state=recording.env_state[:3],
        modes=recording.modes[:3],
    )
    written = md.save_mail_dataset(sub, tmp_path / "ds", repo_id="local/mail")
    meta = written.meta.features
    assert meta["observation.environment_state"]["shape"] == (25,)
    assert meta["observation.environment_state"]["names"] == list(md.ENV_STATE_NAMES)
    back = load_demonstrations(
        "local/mail",
        root=tmp_path / "ds",
        frame_keys=("observation.environment_state",),
        extra_keys=("mode",),
        dtype=F64,
    )
    assert torch.equal(back.states, sub.joints) and torch.equal(back.actions, sub.actions)
    assert torch.equal(back.extras["observation.environment_state"], sub.env_state)
    assert back.extras["mode"].long().tolist() == sub.modes.tolist()


def test_lerobot_env_config_builds_the_env() -> None:
    pytest.importorskip("lerobot")
    from torch_eioc.integrations.lerobot import EIOCMailDeliveryEnvConfig

    cfg = EIOCMailDeliveryEnvConfig(robot_mode=2, human_mode=0, move_magnitude=[0.05, 0.07])
    assert cfg.features["environment_state"].shape == (25,)
    kwargs = cfg.gym_kwargs
    assert kwargs["dt"] == 0.1 and kwargs["max_episode_steps"] == 130
    import gymnasium as gym

    env = gym.make(cfg.gym_id, **kwargs)
    _, info = env.reset(seed=1)
    assert info["robot_mode"] == 2 and info["human_mode"] == 0 and info["expected_mode"] == 2
    assert env.unwrapped.move_magnitude == (0.05, 0.07)


def _corrective_env(**kw: object) -> tuple[MailDeliveryEnv, np.ndarray]:
    """A corrective human (mode 0) watching from step 0; mailboxes 30 cm from the tool.

    Mailbox 0 lies along +y from the start tool, mailbox 1 along +x, mailbox 2 along -y; the
    via areas lie 30 cm behind the tool, and the route has the mail and the orange area.
    """
    env = MailDeliveryEnv(
        render_mode=None, robot_mode=1, human_mode=0, human_protocol="correct",
        push_phase=(0.0, 0.0), motor_noise=0.0, start_std=0.0, **kw,
    )  # fmt: skip
    env.reset(seed=1)
    p0 = env.tool_position.copy()
    layout = np.repeat(p0[None], 6, 0)
    layout[:, 0] -= 0.3
    layout[1, 1] += 0.15
    layout[2, 1] -= 0.15
    layout[3] = p0 + np.array([0.0, 0.3, 0.0])
    layout[4] = p0 + np.array([0.3, 0.0, 0.0])
    layout[5] = p0 + np.array([0.0, -0.3, 0.0])
    env.reset(seed=1, options={"layout": layout})
    return env, p0


def _drive(env: MailDeliveryEnv, velocity: tuple[float, float, float], steps: int) -> list:
    """Command the tool by ``velocity`` (m per step) by DLS IK; the infos of the steps."""
    infos = []
    for _ in range(steps):
        q = torch.from_numpy(env.joints).unsqueeze(0)
        target = torch.from_numpy(env.tool_position + np.asarray(velocity)).unsqueeze(0)
        for _ in range(5):
            q = env.arm.dls_ik_step(q, target, damping=1e-3, posture_gain=0.0, limit_gain=0.0)
        infos.append(env.step(q[0].numpy().astype(np.float32))[4])
    return infos


def _past_orange(env: MailDeliveryEnv) -> None:
    route = env._route
    env._route = route._replace(picked=torch.tensor([True]), via=torch.tensor([[False, True]]))


def test_corrective_human_pushes_while_the_robot_heads_elsewhere() -> None:
    env, _ = _corrective_env()
    _past_orange(env)
    tool = [env.tool_position.copy()]
    infos = []
    for _ in range(18):  # the robot heads for mailbox 1 (+x), 1 cm per step
        infos += _drive(env, (0.01, 0.0, 0.0), 1)
        tool.append(env.tool_position.copy())
    active = [t for t, info in enumerate(infos) if info["intervention_active"]]
    # judged from step 3 (3 steps of motion), then after 2 pushed + 3 watched steps, 3 times
    assert active == [3, 4, 8, 9, 13, 14]
    assert infos[-1]["push_step"] == 3 and infos[-1]["push_end"] == 15
    box0 = infos[0]["layout"][3]
    for start in (3, 8, 13):  # each impulse: 5 cm horizontally towards mailbox 0
        moved = tool[start + 2] - tool[start]
        aim = box0[:2] - tool[start][:2]
        assert abs(np.linalg.norm(moved) - 0.05) < 2e-3 and abs(moved[2]) < 1e-6
        assert moved[:2] @ aim / (np.linalg.norm(moved[:2]) * np.linalg.norm(aim)) > 0.999


def test_corrective_human_leaves_a_robot_alone_that_heads_right_or_is_not_past_the_via() -> None:
    env, _ = _corrective_env()
    _past_orange(env)
    infos = _drive(env, (0.0, 0.01, 0.0), 15)  # heads for mailbox 0, the human's
    assert infos[-1]["push_step"] == -1 and not any(i["intervention_active"] for i in infos)
    assert env.heading_mailbox() == 0
    env, _ = _corrective_env()
    infos = _drive(env, (0.01, 0.0, 0.0), 15)  # heads for mailbox 1, but no via area yet
    assert infos[-1]["push_step"] == -1 and env.heading_mailbox() == 1
    env, _ = _corrective_env(min_heading_speed=0.02)
    _past_orange(env)
    infos = _drive(env, (0.01, 0.0, 0.0), 15)  # too slow to be judged
    assert infos[-1]["push_step"] == -1 and env.heading_mailbox() == -1


def test_corrective_human_arguments_are_validated() -> None:
    with pytest.raises(ValueError, match="human_protocol"):
        MailDeliveryEnv(human_protocol="shove")
    with pytest.raises(ValueError, match="impulse_size"):
        MailDeliveryEnv(impulse_size=0.0)
    with pytest.raises(ValueError, match="max_impulses"):
        MailDeliveryEnv(max_impulses=0)
    with pytest.raises(ValueError, match="min_heading_speed"):
        MailDeliveryEnv(min_heading_speed=-1.0)
