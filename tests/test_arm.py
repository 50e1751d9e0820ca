"""The kinematic arm: FK vs hand-computed poses and DH tables, Jacobians, DLS IK, servo, pushes."""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("pytorch_kinematics")

from torch_eioc.sim.arm import (
    ARM_ASSETS,
    SETTLE_TOL,
    Intervention,
    InterventionBatch,
    KinematicArm,
    apply_intervention,
    asset_urdf,
)

F64 = torch.float64
TOOL = 0.1
HALF_PI = math.pi / 2


# ---------------------------------------------------------------------- independent oracles
def _rz(t: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(t), torch.sin(t)
    o, z = torch.ones_like(t), torch.zeros_like(t)
    return torch.stack(
        [
            torch.stack([c, -s, z, z], -1),
            torch.stack([s, c, z, z], -1),
            torch.stack([z, z, o, z], -1),
            torch.stack([z, z, z, o], -1),
        ],
        -2,
    )


def _rx(a: float, like: torch.Tensor) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    m = torch.tensor([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=F64)
    return m.expand(*like.shape, 4, 4)


def _trans(x: float, y: float, z: float, like: torch.Tensor) -> torch.Tensor:
    m = torch.eye(4, dtype=F64)
    m[:3, 3] = torch.tensor([x, y, z], dtype=F64)
    return m.expand(*like.shape, 4, 4)


def iiwa_dh(q: torch.Tensor, tool: float) -> torch.Tensor:
    """Standard DH of the LBR iiwa 7 R800: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
    d = (0.34, 0.0, 0.4, 0.0, 0.4, 0.0, 0.126 + tool)
    alpha = (-HALF_PI, HALF_PI, HALF_PI, -HALF_PI, -HALF_PI, HALF_PI, 0.0)
    t = torch.eye(4, dtype=F64).expand(*q.shape[:-1], 4, 4)
    for i in range(7):
        qi = q[..., i]
        t = t @ _rz(qi) @ _trans(0, 0, d[i], qi) @ _rx(alpha[i], qi)
    return t


def panda_mdh(q: torch.Tensor, tool: float) -> torch.Tensor:
    """Craig's modified DH of the Panda: T_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i)."""
    a = (0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088)
    d = (0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0)
    alpha = (0.0, -HALF_PI, HALF_PI, HALF_PI, -HALF_PI, HALF_PI, HALF_PI)
    t = torch.eye(4, dtype=F64).expand(*q.shape[:-1], 4, 4)
    for i in range(7):
        qi = q[..., i]
        t = t @ _rx(alpha[i], qi) @ _trans(a[i], 0, 0, qi) @ _rz(qi) @ _trans(0, 0, d[i], qi)
    return t @ _trans(0, 0, 0.107 + tool, q[..., 0])


ORACLES = {"iiwa7": iiwa_dh, "panda": panda_mdh}


def _ry(t: float) -> torch.Tensor:
    c, s = math.cos(t), math.sin(t)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64)


def _random_q(arm: KinematicArm, shape: tuple[int, ...], gen: torch.Generator) -> torch.Tensor:
    u = torch.rand(*shape, arm.n_joints, generator=gen, dtype=F64)
    lo, hi = arm.q_lower.to(F64), arm.q_upper.to(F64)
    return lo + (0.1 + 0.8 * u) * (hi - lo)


@pytest.fixture(scope="module", params=sorted(ARM_ASSETS))
def arm64(request: pytest.FixtureRequest) -> KinematicArm:
    return KinematicArm.from_asset(request.param, dtype=F64, tool_offset=(0.0, 0.0, TOOL))


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(20)


# ---------------------------------------------------------------------- forward kinematics
def test_zero_pose_by_hand() -> None:
    iiwa = KinematicArm.from_asset("iiwa7", dtype=F64, tool_offset=(0, 0, TOOL))
    panda = KinematicArm.from_asset("panda", dtype=F64, tool_offset=(0, 0, TOOL))
    zero = torch.zeros(7, dtype=F64)
    # iiwa: straight up, 0.340 + 0.400 + 0.400 + 0.126 m, flange aligned with the base.
    want = torch.eye(4, dtype=F64)
    want[2, 3] = 1.266 + TOOL
    torch.testing.assert_close(iiwa.fk_pose(zero), want)
    # panda: flange at (0.088, 0, 0.333 + 0.316 + 0.384 - 0.107), pointing down.
    want = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=F64))
    want[:3, 3] = torch.tensor([0.088, 0.0, 0.926 - TOOL], dtype=F64)
    torch.testing.assert_close(panda.fk_pose(zero), want)


@pytest.mark.parametrize("angle", [-1.1, 0.4, 2.0])
def test_single_joint_rotations_by_hand(angle: float) -> None:
    iiwa = KinematicArm.from_asset("iiwa7", dtype=F64, tool_offset=(0, 0, TOOL))
    panda = KinematicArm.from_asset("panda", dtype=F64, tool_offset=(0, 0, TOOL))
    for arm, joint, pivot, rest, rot in (
        # iiwa joint 2 (about +y at the shoulder, 0.34 m): the rest of the arm swings in x-z.
        (iiwa, 1, (0, 0, 0.34), (0, 0, 0.926 + TOOL), _ry(angle)),
        # iiwa joint 4 (about -y at the elbow, 0.74 m).
        (iiwa, 3, (0, 0, 0.74), (0, 0, 0.526 + TOOL), _ry(-angle)),
        # panda joint 1 (about z at the base): the zero-pose tip rotates about z.
        (panda, 0, (0, 0, 0), (0.088, 0, 0.926 - TOOL), None),
        # panda joint 2 (about +y at 0.333 m).
        (panda, 1, (0, 0, 0.333), (0.088, 0, 0.593 - TOOL), _ry(angle)),
    ):
        if rot is None:
            c, s = math.cos(angle), math.sin(angle)
            rot = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=F64)
        q = torch.zeros(7, dtype=F64)
        q[joint] = angle
        want = torch.tensor(pivot, dtype=F64) + rot @ torch.tensor(rest, dtype=F64)
        torch.testing.assert_close(arm.fk(q), want, msg=f"{arm.name} joint {joint + 1}")


@pytest.mark.parametrize("shape", [(), (1,), (3, 4)])
def test_fk_matches_dh_tables(arm64: KinematicArm, shape: tuple[int, ...], gen) -> None:
    q = _random_q(arm64, shape, gen)
    pose = arm64.fk_pose(q)
    assert pose.shape == (*shape, 4, 4)
    torch.testing.assert_close(pose, ORACLES[arm64.name](q, TOOL))
    torch.testing.assert_close(arm64.fk(q), pose[..., :3, 3])


def test_float32_matches_float64(gen) -> None:
    arm32 = KinematicArm.from_asset("iiwa7", tool_offset=(0, 0, TOOL))
    q = _random_q(arm32, (5,), gen)
    x, jac = arm32.fk_and_jacobian(q.float())
    assert x.dtype == jac.dtype == torch.float32
    torch.testing.assert_close(x.double(), iiwa_dh(q, TOOL)[..., :3, 3], atol=1e-5, rtol=0)
    assert arm32.jacobian(q).dtype == F64  # the joints' dtype is used
    torch.testing.assert_close(
        arm32.jacobian(q),
        KinematicArm.from_asset("iiwa7", dtype=F64, tool_offset=(0, 0, TOOL)).jacobian(q),
    )


def test_module_conversions() -> None:
    arm = KinematicArm.from_asset("panda")
    assert arm.q_lower.dtype == torch.float32
    arm = arm.double()
    assert arm.q_home.dtype == F64 and arm.tool_offset.dtype == F64
    assert set(arm.state_dict()) == {"q_lower", "q_upper", "v_max", "q_home", "tool_offset"}
    torch.testing.assert_close(
        arm.v_max, torch.tensor([2.175] * 4 + [2.61] * 3, dtype=F64), rtol=0, atol=1e-4
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(gen) -> None:
    arm = KinematicArm.from_asset("iiwa7", dtype=F64)
    q = _random_q(arm, (6,), gen)
    x, jac = arm.to("cuda").fk_and_jacobian(q.cuda())
    x0, jac0 = arm.cpu().fk_and_jacobian(q)
    torch.testing.assert_close(x.cpu(), x0)
    torch.testing.assert_close(jac.cpu(), jac0)


# ---------------------------------------------------------------------- Jacobian and DLS
@pytest.mark.parametrize("shape", [(), (3, 4)])
def test_jacobian_matches_finite_differences(arm64, shape, gen) -> None:
    q = _random_q(arm64, shape, gen)
    jac = arm64.jacobian(q)
    assert jac.shape == (*shape, 3, 7)
    eps = 1e-6
    for fk in (arm64.fk, lambda q: ORACLES[arm64.name](q, TOOL)[..., :3, 3]):
        step = eps * torch.eye(7, dtype=F64)  # (7, 7)
        cols = [(fk(q + step[i]) - fk(q - step[i])) / (2 * eps) for i in range(7)]
        torch.testing.assert_close(jac, torch.stack(cols, -1), atol=1e-8, rtol=0)


def test_kernel_matches_pytorch_kinematics(arm64, gen) -> None:
    q = _random_q(arm64, (5,), gen)
    chain = arm64.kinematic_chain(F64)
    tool = torch.tensor([0.0, 0.0, TOOL], dtype=F64)
    flange = chain.forward_kinematics(q).get_matrix()  # (5, 4, 4)
    jac6, pose = chain.jacobian(q, locations=tool, ret_eef_pose=True)  # (5, 6, 7)
    # pytorch-kinematics parses URDF rpy in float32: the panda's chain is exact to ~3e-8 only
    torch.testing.assert_close(arm64.fk_pose(q), pose, atol=1e-7, rtol=0)
    torch.testing.assert_close(
        arm64.fk_pose(q)[..., :3, :3], flange[..., :3, :3], atol=1e-7, rtol=0
    )
    torch.testing.assert_close(arm64.jacobian(q), jac6[:, :3], atol=1e-7, rtol=0)


def test_dls_step_gradcheck(arm64, gen) -> None:
    q = _random_q(arm64, (2,), gen).requires_grad_()
    target = (arm64.fk(q.detach()) + 0.05).requires_grad_()
    posture = _random_q(arm64, (2,), gen).requires_grad_()

    def step(q, target, posture):
        return arm64.dls_ik_step(q, target, q_posture=posture, max_step=0.3, posture_gain=0.2)

    assert torch.autograd.gradcheck(step, (q, target, posture))


def test_dls_step_solves_the_damped_problem(arm64, gen) -> None:
    # Without posture and limit terms the step is argmin |J dq - e|^2 + lambda^2 |dq|^2.
    q = _random_q(arm64, (4,), gen)
    target = arm64.fk(q) + 0.03 * torch.randn(4, 3, generator=gen, dtype=F64)
    lam = 0.07
    dq = arm64.dls_ik_step(q, target, damping=lam, posture_gain=0.0, limit_gain=0.0) - q
    jac = arm64.jacobian(q)
    err = target - arm64.fk(q)
    stacked = torch.cat([jac, lam * torch.eye(7, dtype=F64).expand(4, 7, 7)], dim=-2)
    rhs = torch.cat([err, torch.zeros(4, 7, dtype=F64)], dim=-1).unsqueeze(-1)
    want = torch.linalg.lstsq(stacked, rhs).solution.squeeze(-1)
    torch.testing.assert_close(dq, want)


def test_null_space_posture_term_does_not_move_the_tip(arm64, gen) -> None:
    q = _random_q(arm64, (3,), gen)
    x = arm64.fk(q)
    posture = _random_q(arm64, (3,), gen)
    q1 = arm64.dls_ik_step(q, x, damping=1e-4, posture_gain=0.05, q_posture=posture, limit_gain=0)
    dq = q1 - q
    # the joints move towards the posture, in the (damped) null space of J: J dq ~ 0
    assert float((dq * (posture - q)).sum(-1).min()) > 0
    tip = (arm64.jacobian(q) @ dq.unsqueeze(-1)).squeeze(-1).norm(dim=-1)
    assert float((tip / dq.norm(dim=-1)).max()) < 1e-5


def test_dls_converges_to_reachable_targets(arm64, gen) -> None:
    goal_q = _random_q(arm64, (16,), gen)
    home = arm64.q_home.expand(16, 7)
    target = arm64.fk(goal_q)
    close = arm64.fk(home) + 0.2 * (target - arm64.fk(home))
    result = arm64.ik_solve(home, close, iters=200, tol=1e-6)
    assert bool(result.converged.all()), result.error
    torch.testing.assert_close(arm64.fk(result.q), close, atol=2e-6, rtol=0)
    assert bool((result.q >= arm64.q_lower).all() and (result.q <= arm64.q_upper).all())


def test_dls_respects_joint_limits(arm64, gen) -> None:
    # Far, unreachable targets push the joints to their limits, never beyond.
    q = arm64.q_home.expand(32, 7)
    far = 3.0 * torch.nn.functional.normalize(torch.randn(32, 3, generator=gen, dtype=F64), dim=-1)
    for _ in range(60):
        q = arm64.dls_ik_step(q, far, damping=0.05, limit_gain=0.0, posture_gain=0.0)
        assert bool((q >= arm64.q_lower).all() and (q <= arm64.q_upper).all())
    assert bool(((q == arm64.q_lower) | (q == arm64.q_upper)).any())


def test_limit_avoidance_pulls_joints_off_their_limits(arm64) -> None:
    q = arm64.q_home.clone()
    q[2] = arm64.q_upper[2] - 0.01  # inside the avoidance band of joint 3
    x = arm64.fk(q)
    q1 = arm64.dls_ik_step(q, x, posture_gain=0.0, limit_gain=0.5, limit_margin=0.1)
    assert float(q1[2]) < float(q[2])


def test_dls_max_step_bounds_the_joint_change(arm64) -> None:
    q = arm64.q_home
    q1 = arm64.dls_ik_step(q, arm64.fk(q) + 0.3, max_step=0.01)
    assert float((q1 - q).abs().max()) == pytest.approx(0.01, rel=1e-9)


def test_bad_arguments() -> None:
    arm = KinematicArm.from_asset("iiwa7")
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 7\)"):
        arm.fk(torch.zeros(6))
    # the package's dtype rule: integer joint angles are promoted, complex ones rejected
    assert arm.fk(torch.zeros(7, dtype=torch.long)).dtype == torch.get_default_dtype()
    with pytest.raises(TypeError, match="q must be a real tensor"):
        arm.fk(torch.zeros(7, dtype=torch.complex128))
    with pytest.raises(ValueError, match="q must be finite"):
        arm.fk(torch.full((7,), float("nan")))
    with pytest.raises(ValueError, match="damping"):
        arm.dls_ik_step(arm.q_home, torch.zeros(3), damping=0.0)
    with pytest.raises(ValueError, match=r"x_target must have shape \(\.\.\., 3\)"):
        arm.dls_ik_step(arm.q_home, torch.zeros(2))
    with pytest.raises(ValueError, match="name must be one of"):
        KinematicArm.from_asset("ur5")
    with pytest.raises(ValueError, match="q_home must lie within"):
        KinematicArm.from_asset("panda", q_home=[0.0] * 7)  # joint 4 must be negative
    with pytest.raises(ValueError, match="end_link"):
        KinematicArm(asset_urdf("iiwa7"), end_link="nope")
    with pytest.raises(ValueError, match="dt must be"):
        KinematicArm.from_asset("iiwa7", dt=0.0)
    with pytest.raises(ValueError, match="command must be finite"):
        arm.step(arm.q_home, torch.full((7,), math.nan))


# ---------------------------------------------------------------------- servo
def test_servo_tracks_within_velocity_limits(gen) -> None:
    arm = KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.01)
    q = arm.q_home.expand(3, 7)
    small = q + 0.001
    torch.testing.assert_close(arm.step(q, small), small)  # ideal servo: reached in one step
    far = q + torch.tensor([1.0, -0.5, 0.2, 0.0, 0.0, 0.0, 0.1], dtype=F64)
    q1 = arm.step(q, far)
    # the limiting joint moves at its velocity limit, the others proportionally (same direction)
    ratio = ((q1 - q).abs() / (arm.v_max * arm.dt)).amax(-1)
    torch.testing.assert_close(ratio, torch.ones(3, dtype=F64))
    direction = torch.nn.functional.normalize(far - q, dim=-1)
    torch.testing.assert_close(torch.nn.functional.normalize(q1 - q, dim=-1), direction)


def test_servo_first_order_lag_and_noise() -> None:
    arm = KinematicArm.from_asset("panda", dtype=F64, dt=0.01, servo_tau=0.05)
    q = arm.q_home
    cmd = q + 0.002
    alpha = 1 - math.exp(-0.01 / 0.05)
    torch.testing.assert_close(arm.step(q, cmd), q + alpha * 0.002)
    a = arm.step(q, cmd, noise_std=1e-3, generator=torch.Generator().manual_seed(3))
    b = arm.step(q, cmd, noise_std=1e-3, generator=torch.Generator().manual_seed(3))
    c = arm.step(q, cmd, noise_std=1e-3, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(a, c)


# ---------------------------------------------------------------------- interventions
def _hold(arm: KinematicArm, batch: InterventionBatch, q: torch.Tensor, steps: int, fixed: bool):
    """Run the servo with a hold-in-place (fixed=False) or fixed-target command."""
    q_cmd, setpoint = q.clone(), q.clone()
    offsets = []
    for t in range(steps):
        command = q_cmd if fixed else q
        result = apply_intervention(arm, batch, t, q, setpoint, arm.step(setpoint, command))
        q, setpoint = result.q, result.setpoint
        offsets.append(result.offset)
    return q, offsets


def test_displacement_moves_the_tool_by_the_magnitude() -> None:
    arm = KinematicArm.from_asset("iiwa7", dtype=F64, tool_offset=(0, 0, TOOL))
    pushes = [
        Intervention(direction=(0, 0, 2.0), magnitude=0.03, start_step=5, duration=5),
        Intervention(direction=(1, 1, 0), magnitude=0.05, start_step=0, duration=10),
        None,
    ]
    batch = InterventionBatch.stack(pushes, dtype=F64)
    q0 = arm.q_home.expand(3, 7).clone()
    x0 = arm.fk(q0)
    for fixed in (False, True):  # the human overrides the command inside the window
        q, _ = _hold(arm, batch, q0, 10, fixed=fixed)
        moved = arm.fk(q) - x0
        want = torch.stack(
            [
                torch.tensor([0, 0, 0.03], dtype=F64),
                0.05 * torch.tensor([1, 1, 0], dtype=F64) / math.sqrt(2),
                torch.zeros(3, dtype=F64),
            ]
        )
        torch.testing.assert_close(moved, want, atol=1e-6, rtol=0)


def test_force_deflects_a_stiff_controller_by_f_over_k_and_springs_back() -> None:
    arm = KinematicArm.from_asset("panda", dtype=F64, dt=0.01)
    push = Intervention(
        direction=(0, 1, 0),
        magnitude=10.0,
        start_step=0,
        duration=100,
        kind="force",
        stiffness=400.0,
        damping=40.0,
    )
    batch = InterventionBatch.stack([push], dtype=F64)
    q0 = arm.q_home.expand(1, 7).clone()
    x0 = arm.fk(q0)
    q, offsets = _hold(arm, batch, q0, 400, fixed=True)
    # D x' = F - K (x - x0) from rest: deflection (F/K)(1 - exp(-K t / D)) along y, then decay
    a = math.exp(-400.0 * 0.01 / 40.0)
    for t in (0, 4, 99, 100, 130):
        peak = 10.0 / 400.0 * (1 - a ** min(t + 1, 100))
        want = peak * a ** max(t + 1 - 100, 0)
        torch.testing.assert_close(
            offsets[t], torch.tensor([[0.0, want, 0.0]], dtype=F64), atol=1e-7, rtol=0
        )
    # below the settle tolerance the tool is back on the set-point exactly
    assert torch.equal(q, q0)
    assert float(offsets[-1].abs().max()) == 0.0 and 0.025 * a**200 < SETTLE_TOL
    torch.testing.assert_close(arm.fk(q), x0)


def test_force_on_a_yielding_controller_moves_at_f_over_d() -> None:
    arm = KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.01)
    push = Intervention(direction=(1, 0, 0), magnitude=5.0, duration=10, kind="force")
    batch = InterventionBatch.stack([push], dtype=F64)
    q0 = arm.q_home.expand(1, 7).clone()
    q, _ = _hold(arm, batch, q0, 10, fixed=False)
    # x_{t+1} = x_t + (F/K)(1 - exp(-K dt/D)) per step ~ F dt / D
    per_step = 5.0 / 500.0 * (1 - math.exp(-500.0 * 0.01 / 50.0))
    moved = arm.fk(q) - arm.fk(q0)
    torch.testing.assert_close(
        moved, torch.tensor([[10 * per_step, 0, 0]], dtype=F64), atol=1e-6, rtol=0
    )


def test_intervention_window_and_validation() -> None:
    push = Intervention(direction=(0, 0, 1), magnitude=0.02, start_step=3, duration=2)
    assert [push.active(t) for t in range(6)] == [False, False, False, True, True, False]
    assert not Intervention(magnitude=0.0, duration=5).active(0)
    batch = InterventionBatch.stack([push, None], dtype=F64)
    assert batch.active(torch.tensor([3, 3])).tolist() == [True, False]
    assert batch.active(5).tolist() == [False, False]
    assert Intervention.from_dict(push.to_dict()) == push
    with pytest.raises(ValueError, match="unknown intervention keys"):
        Intervention.from_dict({"magnitud": 1.0})
    with pytest.raises(ValueError, match="kind must be one of"):
        Intervention(kind="shove")
    with pytest.raises(ValueError, match="direction must be non-zero"):
        Intervention(direction=(0, 0, 0), magnitude=1.0, duration=1)
    with pytest.raises(ValueError, match="magnitude"):
        Intervention(magnitude=-1.0)
    with pytest.raises(ValueError, match="start_step"):
        Intervention(start_step=-1)
    with pytest.raises(TypeError, match="interventions"):
        InterventionBatch.stack([push, "push"])  # type: ignore[list-item]


def test_assets_ship_with_the_package_and_load_lazily() -> None:
    import subprocess
    import sys
    import tomllib
    from importlib import resources
    from pathlib import Path

    names = {p.name for p in resources.files("torch_eioc.assets").iterdir()}
    assert {"iiwa7.urdf", "panda.urdf"} <= names
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "*.urdf" in pyproject["tool"]["setuptools"]["package-data"]["torch_eioc.assets"]
    code = (
        "import sys, torch_eioc.sim.arm, torch_eioc.features; "
        "print('pytorch_kinematics' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
