"""Arm-space policy plumbing: task features via FK, the progress phase, IK actions, the policy."""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("pytorch_kinematics")

from torch_eioc import CostToGoEnsemble, EIOCPolicy, LinearDynamics, QuadraticCostToGo
from torch_eioc.features import (
    ArmTaskFeatures,
    PhaseEstimator,
    TaskToJointAction,
    phase_augmented_dynamics,
)
from torch_eioc.sim.arm import KinematicArm

F64 = torch.float64
S = 1 / math.sqrt(2)
# a canvas tilted 45 degrees about the base x axis: axes u, v in the canvas, n its normal
CANVAS_R = torch.tensor([[1.0, 0.0, 0.0], [0.0, S, -S], [0.0, S, S]], dtype=F64)


@pytest.fixture(scope="module")
def arm() -> KinematicArm:
    return KinematicArm.from_asset("iiwa7", dtype=F64, tool_offset=(0, 0, 0.1))


def _near_home(arm: KinematicArm, shape, gen, scale=0.2) -> torch.Tensor:
    return arm.q_home + scale * torch.randn(*shape, 7, generator=gen, dtype=F64)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(11)


# ---------------------------------------------------------------------- features
@pytest.mark.parametrize("shape", [(), (1,), (3, 4)])
def test_task_features_are_canvas_coordinates(arm, shape, gen) -> None:
    origin = torch.tensor([0.5, 0.1, 0.3], dtype=F64)
    feats = ArmTaskFeatures(arm, origin=origin, rotation=CANVAS_R, dims=(0, 1))
    q = _near_home(arm, shape, gen)
    p = arm.fk(q)
    # independent: dot products of the offset with the canvas axes (columns of R)
    want = torch.stack([(p - origin) @ CANVAS_R[:, 0], (p - origin) @ CANVAS_R[:, 1]], -1)
    obs = torch.cat([q, torch.zeros(*shape, 2, dtype=F64)], -1)  # extra entries are ignored
    torch.testing.assert_close(feats(obs), want)
    torch.testing.assert_close(feats.from_task(feats.to_task(p)), p)
    assert feats.dim == 2


def test_task_features_gradcheck(arm, gen) -> None:
    path = torch.stack([torch.linspace(0.4, 0.7, 6, dtype=F64), torch.zeros(6, dtype=F64)], -1)
    feats = ArmTaskFeatures(arm, dims=(0, 2), phase=PhaseEstimator(path))
    q = _near_home(arm, (2,), gen).requires_grad_()
    known = torch.tensor([0.3, 0.6], dtype=F64)
    assert torch.autograd.gradcheck(lambda q: feats(q, phase=known), (q,))


# ---------------------------------------------------------------------- phase
def test_phase_on_a_straight_path_is_the_projection() -> None:
    path = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=F64)
    est = PhaseEstimator(path, max_advance=1.0)
    y = torch.tensor([[0.25, 0.3], [0.7, -0.2], [-0.5, 0.0], [1.4, 0.1]], dtype=F64)
    torch.testing.assert_close(est(y, stateful=False), torch.tensor([0.25, 0.7, 0.0, 1.0]).double())


def test_phase_follows_progress_not_time() -> None:
    # a closed loop (a letter that ends where it starts), 40 segments
    t = torch.linspace(0, 2 * math.pi, 41, dtype=F64)
    loop = torch.stack([torch.sin(t), 1 - torch.cos(t)], -1)  # starts and ends at (0, 0)
    est = PhaseEstimator(loop)  # max_advance = 3 / 40
    start = est(torch.zeros(1, 2, dtype=F64))
    assert float(start) == pytest.approx(0.0, abs=1e-12)  # not 1, although the end is there too
    # held still (a push that stops the pen): the phase does not move, however many steps
    for _ in range(50):
        held = est(torch.zeros(1, 2, dtype=F64))
    assert float(held) == pytest.approx(0.0, abs=1e-12)
    # moving along the loop at the reference speed: the phase follows the arc length
    for j in range(1, 21):
        phi = est(loop[j].unsqueeze(0))
        assert float(phi) == pytest.approx(j / 40, abs=1e-9)
    # going back along the loop: monotone, the phase stays
    assert float(est(loop[10].unsqueeze(0))) == pytest.approx(0.5, abs=1e-9)
    # jumping ahead: at most max_advance per call
    assert float(est(loop[35].unsqueeze(0))) == pytest.approx(0.5 + 3 / 40, abs=1e-9)
    # an episode longer than the references: the phase saturates at 1
    for _ in range(60):
        end = est(loop[40].unsqueeze(0))
    assert float(end) == 1.0
    est.reset()
    assert float(est(loop[1].unsqueeze(0))) == pytest.approx(1 / 40, abs=1e-9)


def test_phase_over_several_paths_and_batches() -> None:
    # two styles: the same segment walked in opposite directions
    a = torch.stack([torch.linspace(0, 1, 11, dtype=F64), torch.zeros(11, dtype=F64)], -1)
    est = PhaseEstimator(torch.stack([a, a.flip(0)]), max_advance=0.5)
    y = torch.tensor([[[0.1, 0.0], [0.9, 0.0]], [[0.3, 0.1], [0.5, 0.0]]], dtype=F64)
    phi = est(y)  # (2, 2): the nearer end's style gives the smaller phase
    torch.testing.assert_close(phi, torch.tensor([[0.1, 0.1], [0.3, 0.5]], dtype=F64))
    with pytest.raises(ValueError, match="batch shape of this episode"):
        est(y[0])
    with pytest.raises(ValueError, match="paths must have shape"):
        PhaseEstimator(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="max_advance"):
        PhaseEstimator(a, max_advance=0.0)
    with pytest.raises(ValueError, match="phases must be"):
        PhaseEstimator(a, phases=torch.linspace(1, 0, 11, dtype=F64))


# ---------------------------------------------------------------------- actions
def test_velocity_action_is_one_dls_step_to_the_next_state(arm, gen) -> None:
    feats = ArmTaskFeatures(arm)
    act = TaskToJointAction(feats, dt=0.02, damping=0.03, posture_gain=0.1)
    q = _near_home(arm, (5,), gen)
    x = feats(q)
    u = 0.5 * torch.randn(5, 3, generator=gen, dtype=F64)
    want = arm.dls_ik_step(q, arm.fk(q) + 0.02 * u, damping=0.03, posture_gain=0.1)
    torch.testing.assert_close(act(q, x, u), want)
    # more IK iterations reach the target
    exact = TaskToJointAction(feats, dt=0.02, ik_iters=15, damping=1e-3, posture_gain=0.0)
    torch.testing.assert_close(arm.fk(exact(q, x, u)), arm.fk(q) + 0.02 * u, atol=1e-9, rtol=0)


def test_next_state_action_on_a_canvas_stays_on_the_plane(arm, gen) -> None:
    q = _near_home(arm, (4,), gen, scale=0.1)
    origin = arm.fk(arm.q_home)
    path = torch.stack([torch.linspace(0, 0.1, 11, dtype=F64), torch.zeros(11, dtype=F64)], -1)
    feats = ArmTaskFeatures(arm, origin=origin, rotation=CANVAS_R, dims=(0, 1))
    feats_phase = ArmTaskFeatures(
        arm, origin=origin, rotation=CANVAS_R, dims=(0, 1), phase=PhaseEstimator(path)
    )
    eye = torch.eye(2, dtype=F64)
    base = LinearDynamics(eye, 0.01 * eye, eye)
    dyn = phase_augmented_dynamics(base, 10)  # features [u, v, phase]
    act = TaskToJointAction(
        feats_phase, dynamics=dyn, ik_iters=20, damping=1e-3, hold=0.0, posture_gain=0.0
    )
    x = feats_phase(q)
    u = torch.randn(4, 2, generator=gen, dtype=F64)
    target = act.tool_target(q, x, u)
    # the kept coordinates are f(x) + B u, the canvas normal is held at 0
    torch.testing.assert_close(feats.to_task(target)[..., :2], x[..., :2] + 0.01 * u)
    torch.testing.assert_close(feats.to_task(target)[..., 2], torch.zeros(4, dtype=F64))
    q_next = act(q, x, u)
    torch.testing.assert_close(arm.fk(q_next), target, atol=1e-8, rtol=0)
    assert bool(((q_next >= arm.q_lower) & (q_next <= arm.q_upper)).all())
    # hold=None keeps the current normal coordinate instead
    keep = TaskToJointAction(feats_phase, dynamics=dyn, hold=None)
    torch.testing.assert_close(
        feats.to_task(keep.tool_target(q, x, u))[..., 2], feats.to_task(arm.fk(q))[..., 2]
    )


def test_action_map_gradcheck(arm, gen) -> None:
    feats = ArmTaskFeatures(arm, dims=(0, 1))
    act = TaskToJointAction(feats, dt=0.05, hold=0.3, ik_iters=2, max_step=0.5)
    q = _near_home(arm, (2,), gen).requires_grad_()
    u = torch.randn(2, 2, generator=gen, dtype=F64).requires_grad_()
    assert torch.autograd.gradcheck(lambda q, u: act(q, feats(q), u), (q, u))


def test_bad_arguments(arm) -> None:
    feats = ArmTaskFeatures(arm, dims=(0, 1))
    with pytest.raises(ValueError, match="dims must be"):
        ArmTaskFeatures(arm, dims=(1, 0))
    with pytest.raises(ValueError, match="orthonormal"):
        ArmTaskFeatures(arm, rotation=2 * torch.eye(3))
    with pytest.raises(TypeError, match="arm must be a KinematicArm"):
        ArmTaskFeatures(torch.nn.Linear(7, 3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="phase must estimate over the 2"):
        ArmTaskFeatures(arm, dims=(0, 1), phase=PhaseEstimator(torch.zeros(3, 3)))
    with pytest.raises(ValueError, match="hold must be a float or 1 floats"):
        TaskToJointAction(feats, hold=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"dynamics.state_dim \(3\) must equal"):
        eye = torch.eye(3, dtype=F64)
        TaskToJointAction(feats, dynamics=LinearDynamics(eye, eye, eye))
    with pytest.raises(ValueError, match=r"obs must have shape \(\.\.\., D_obs >= 7\)"):
        feats(torch.zeros(3, dtype=F64))


# ---------------------------------------------------------------------- the policy
def _reach_policy(arm: KinematicArm, goal: torch.Tensor, **kw) -> EIOCPolicy:
    dt = 0.02
    eye = torch.eye(3, dtype=F64)
    comps = QuadraticCostToGo.from_moments(goal[None], (1e-4 * eye)[None], torch.ones(1, dtype=F64))
    dynamics = LinearDynamics(eye, dt * eye, 1e-3 * eye)
    feats = ArmTaskFeatures(arm)
    return EIOCPolicy(
        CostToGoEnsemble(comps),
        dynamics,
        feature_map=feats,
        action_map=TaskToJointAction(feats, dynamics=dynamics, **kw),
        controller="fixed",
        mode=0,
    )


def test_policy_acts_in_joint_space_through_the_maps(arm, gen) -> None:
    goal = arm.fk(arm.q_home) + torch.tensor([0.05, -0.04, 0.03], dtype=F64)
    policy = _reach_policy(arm, goal)
    bare = EIOCPolicy(policy.ensemble, policy.dynamics, controller="fixed", mode=0)
    q = _near_home(arm, (3,), gen, scale=0.05)
    action = policy.select_action(q)
    assert action.shape == (3, 7)
    x = arm.fk(q)
    u = bare.select_action(x)  # the same controller on the task features
    torch.testing.assert_close(action, policy.action_map(q, x, u))
    assert set(policy.state_dict()) >= {"action_map.q_posture", "feature_map_module.origin"}
    # differentiable through both maps
    q_req = q.clone().requires_grad_()
    policy.reset()
    policy(q_req).sum().backward()
    assert q_req.grad is not None and bool(torch.isfinite(q_req.grad).all())


def test_policy_reaches_the_goal_on_the_arm(arm) -> None:
    # closed loop: eq. (6) towards a single quadratic at the goal, through IK, on the servo
    goal = arm.fk(arm.q_home) + torch.tensor([0.06, 0.05, -0.04], dtype=F64)
    policy = _reach_policy(arm, goal, max_step=0.05)
    q = arm.q_home.clone()
    for _ in range(120):
        q = arm.step(q, policy.select_action(q))
    assert float((arm.fk(q) - goal).norm()) < 1e-3


def test_policy_reset_resets_the_phase(arm) -> None:
    path = torch.stack([torch.linspace(0.5, 0.7, 11, dtype=F64), torch.zeros(11, dtype=F64)], -1)
    feats = ArmTaskFeatures(arm, dims=(0, 1), phase=PhaseEstimator(path))
    eye = torch.eye(3, dtype=F64)
    comps = QuadraticCostToGo.from_moments(
        torch.zeros(1, 3, dtype=F64), eye[None], torch.ones(1, dtype=F64)
    )
    policy = EIOCPolicy(CostToGoEnsemble(comps), LinearDynamics(eye, eye, eye), feature_map=feats)
    policy.select_action(arm.q_home)
    assert feats.phase is not None and feats.phase._started
    policy.reset()
    assert not feats.phase._started
    with pytest.raises(TypeError, match=r"action_map must be an nn\.Module"):
        EIOCPolicy(policy.ensemble, policy.dynamics, action_map=lambda o, x, u: u)  # type: ignore[arg-type]
