"""A kinematic 7-DoF arm on pytorch-kinematics: FK, Jacobians, DLS IK, a joint servo and pushes.

The arm is a serial chain built by :func:`pytorch_kinematics.build_serial_chain_from_urdf` from a
URDF shipped in :mod:`torch_eioc.assets` (``"iiwa7"``: a KUKA LBR iiwa 7 R800-like chain,
``"panda"``: a Franka Panda-like chain, both written from the arms' public kinematic
parameters, no meshes) or from any URDF string. :class:`KinematicArm` wraps the chain as an
:class:`torch.nn.Module` (limits, home posture and tool offset are buffers, so ``.to()`` and
``state_dict()`` work) and offers, for joints ``q`` of shape ``(..., n)`` with any leading batch
dims, in float32 or float64, on CPU or CUDA:

* :meth:`KinematicArm.fk` / :meth:`~KinematicArm.fk_pose`: the tool-tip position ``(..., 3)``
  and pose ``(..., 4, 4)`` in the base frame;
* :meth:`KinematicArm.jacobian`: the positional Jacobian ``∂p/∂q`` ``(..., 3, n)``;
* :meth:`KinematicArm.dls_ik_step` / :meth:`~KinematicArm.ik`: damped-least-squares task-space
  control with a null-space posture term and joint-limit handling, differentiable;
* :meth:`KinematicArm.step`: the joint servo that tracks a joint-position command (the LeRobot
  action) at the fixed control period ``dt``, with velocity limits and optional motor noise.

pytorch-kinematics parses the URDF and validates the chain (joint order, names, limits);
:meth:`KinematicArm.kinematic_chain` returns its ``SerialChain`` (the oracle of the tests and
the peer of the benchmark). The hot path is a fused kernel of this module over the same chain:
the joint origins (read from the URDF in float64; pytorch-kinematics parses ``rpy`` in float32,
which limits a float64 chain to about ``3e-8`` m) and axes are buffers, every joint rotation
comes from Rodrigues' formula for all joints at once, and the frames are composed with one
matrix product per joint, so FK, the Jacobian ``z_i × (p - p_i)`` and a DLS step cost a few
dozen tensor operations for any batch (pytorch-kinematics' frames-first ``(F, B, 4, 4)``
tensors and ``(B, 6, n)`` Jacobian never leave this module). pytorch-kinematics is imported
lazily (``pip install torch_eioc[kinematics]``).

:class:`Intervention` is the compliant human push of section 5 / Fig. 14: a task-space
displacement or force over a window of control steps; :func:`apply_intervention` applies a
batch of them (one per environment) after the servo step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from importlib import resources
from typing import TYPE_CHECKING, Any, NamedTuple

import torch
from torch import nn

from torch_eioc._validation import check_int, check_last_dim, check_tensor, float_data

if TYPE_CHECKING:
    import pytorch_kinematics as pk

__all__ = [
    "ARM_ASSETS",
    "SETTLE_TOL",
    "ArmAsset",
    "IKResult",
    "Intervention",
    "InterventionBatch",
    "InterventionStep",
    "KinematicArm",
    "apply_intervention",
    "asset_urdf",
]


class ArmAsset(NamedTuple):
    """A URDF shipped in :mod:`torch_eioc.assets`.

    Attributes:
        file: File name inside the package's ``assets`` folder.
        end_link: Name of the last link of the serial chain (the flange).
        q_home: Default home posture ``(n,)`` (elbow bent, flange pointing down, in front of the
            base, away from singularities and joint limits).
    """

    file: str
    end_link: str
    q_home: tuple[float, ...]


#: The arms shipped with the package, by name.
ARM_ASSETS: dict[str, ArmAsset] = {
    "iiwa7": ArmAsset("iiwa7.urdf", "iiwa7_flange", (0.0, 0.6, 0.0, -1.4, 0.0, 1.14, 0.0)),
    "panda": ArmAsset(
        "panda.urdf",
        "panda_flange",
        (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4),
    ),
}

_KINDS = ("displacement", "force")


def asset_urdf(name: str) -> str:
    """The URDF text of a shipped arm.

    Args:
        name: A key of :data:`ARM_ASSETS` (``"iiwa7"`` or ``"panda"``).

    Returns:
        The URDF as a string.

    Raises:
        ValueError: If ``name`` is not a shipped arm.
    """
    if name not in ARM_ASSETS:
        raise ValueError(f"name must be one of {sorted(ARM_ASSETS)}, got {name!r}")
    path = resources.files("torch_eioc.assets").joinpath(ARM_ASSETS[name].file)
    return path.read_text(encoding="utf-8")


def _rpy_matrix(rpy: Sequence[float]) -> torch.Tensor:
    """URDF ``rpy`` (fixed-axis x, y, z) as a float64 rotation ``Rz(y) Ry(p) Rx(r)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y),
                              math.sin(y))  # fmt: skip
    return torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=torch.float64,
    )


def _serial_chain(
    urdf: str, end_link: str, joint_names: Sequence[str]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint origins ``(n + 1, 4, 4)`` and unit axes ``(n, 3)`` of the chain ending at ``end_link``.

    Origin ``i < n`` is the fixed transform from joint ``i - 1``'s frame (the base for ``i = 0``)
    to joint ``i``'s frame, fixed joints folded in; origin ``n`` goes from the last joint to
    ``end_link``. Read from the URDF in float64.
    """
    import xml.etree.ElementTree as ET

    root = ET.fromstring(urdf)
    by_child = {}
    for joint in root.iter("joint"):
        child = joint.find("child")
        if child is not None:
            by_child[child.get("link")] = joint
    path = []
    link: str | None = end_link
    while link in by_child:
        joint = by_child[link]
        path.append(joint)
        parent = joint.find("parent")
        link = None if parent is None else parent.get("link")
    path.reverse()
    offsets, axes, names = [], [], []
    acc = torch.eye(4, dtype=torch.float64)
    for joint in path:
        origin = joint.find("origin")
        xyz = (
            [0.0, 0.0, 0.0]
            if origin is None
            else [float(v) for v in origin.get("xyz", "0 0 0").split()]
        )
        rpy = (
            [0.0, 0.0, 0.0]
            if origin is None
            else [float(v) for v in origin.get("rpy", "0 0 0").split()]
        )
        local = torch.eye(4, dtype=torch.float64)
        local[:3, :3] = _rpy_matrix(rpy)
        local[:3, 3] = torch.tensor(xyz, dtype=torch.float64)
        acc = acc @ local
        kind = joint.get("type")
        if kind == "fixed":
            continue
        if kind not in ("revolute", "continuous"):
            raise ValueError(
                f"joint {joint.get('name')!r} has type {kind!r}; only revolute, continuous and "
                "fixed joints are supported"
            )
        axis_el = joint.find("axis")
        axis = torch.tensor(
            [1.0, 0.0, 0.0]
            if axis_el is None
            else [float(v) for v in axis_el.get("xyz", "1 0 0").split()],
            dtype=torch.float64,
        )
        offsets.append(acc)
        axes.append(axis / axis.norm())
        names.append(joint.get("name"))
        acc = torch.eye(4, dtype=torch.float64)
    offsets.append(acc)
    if tuple(names) != tuple(joint_names):
        raise ValueError(
            f"the URDF path to end_link={end_link!r} has joints {names}, but pytorch-kinematics "
            f"found {list(joint_names)}"
        )
    return torch.stack(offsets), torch.stack(axes)


def _velocity_limits(urdf: str, joint_names: Sequence[str]) -> list[float]:
    """The ``velocity`` attribute of every named joint's ``<limit>`` (``inf`` where absent)."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(urdf)
    found: dict[str, float] = {}
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if limit is not None and limit.get("velocity") is not None:
            found[str(joint.get("name"))] = float(limit.get("velocity", "inf"))
    return [found.get(name, math.inf) for name in joint_names]


class IKResult(NamedTuple):
    """Result of :meth:`KinematicArm.ik_solve`.

    Attributes:
        q: Joints ``(..., n)`` after the last iteration.
        error: Task-space position error ``‖x_target - fk(q)‖`` ``(...,)`` in metres.
        iterations: DLS iterations run.
        converged: ``(...,)`` bool, ``error <= tol``.
    """

    q: torch.Tensor
    error: torch.Tensor
    iterations: int
    converged: torch.Tensor


class KinematicArm(nn.Module):
    """A serial arm on pytorch-kinematics with a tool tip, DLS IK and a joint servo.

    Attributes:
        n_joints: Number of actuated joints ``n`` (7 for the shipped arms).
        joint_names: Names of the ``n`` joints, base to tip.
        dt: Control period of :meth:`step` in seconds.
        servo_tau: Time constant of the first-order joint servo (``0``: ideal position servo).
        motor_noise: Default standard deviation (rad) of the motor noise added by :meth:`step`.
        q_lower: Buffer ``(n,)``, lower joint limits (rad).
        q_upper: Buffer ``(n,)``, upper joint limits (rad).
        v_max: Buffer ``(n,)``, joint velocity limits (rad/s).
        q_home: Buffer ``(n,)``, home posture (also the default null-space posture).
        tool_offset: Buffer ``(3,)``, tool-tip position in the flange frame (m).

    Args:
        urdf: URDF text of the robot.
        end_link: Last link of the serial chain (the flange).
        q_home: Home posture ``(n,)``; the middle of the joint range if ``None``.
        dt: Control period (positive, seconds).
        tool_offset: Tool-tip position in the flange frame (3 floats, metres).
        servo_tau: Servo time constant (``>= 0`` seconds).
        motor_noise: Default motor-noise standard deviation (``>= 0`` rad per step).
        dtype: Floating dtype of the buffers.
        device: Device of the buffers.
        name: Name of the arm (for messages and ``repr``).

    Raises:
        ValueError: If an argument is out of range, ``end_link`` is not in the URDF or
            ``q_home`` has the wrong size or lies outside the joint limits.
    """

    q_lower: torch.Tensor
    q_upper: torch.Tensor
    v_max: torch.Tensor
    q_home: torch.Tensor
    tool_offset: torch.Tensor
    joint_origins: torch.Tensor
    axis_skew: torch.Tensor
    axis_skew2: torch.Tensor
    joint_axes: torch.Tensor

    def __init__(
        self,
        urdf: str,
        *,
        end_link: str,
        q_home: Sequence[float] | torch.Tensor | None = None,
        dt: float = 0.01,
        tool_offset: Sequence[float] = (0.0, 0.0, 0.0),
        servo_tau: float = 0.0,
        motor_noise: float = 0.0,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        name: str = "arm",
    ) -> None:
        super().__init__()
        import pytorch_kinematics as pk

        if not (isinstance(dt, int | float) and dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite float, got {dt!r}")
        if not (servo_tau >= 0 and math.isfinite(servo_tau)):
            raise ValueError(f"servo_tau must be a non-negative float, got {servo_tau!r}")
        if not (motor_noise >= 0 and math.isfinite(motor_noise)):
            raise ValueError(f"motor_noise must be a non-negative float, got {motor_noise!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype, got {dtype}")
        offset = tuple(float(v) for v in tool_offset)
        if len(offset) != 3 or not all(math.isfinite(v) for v in offset):
            raise ValueError(f"tool_offset must be 3 finite floats (m), got {tool_offset!r}")
        try:
            chain = pk.build_serial_chain_from_urdf(urdf, end_link)
        except (KeyError, ValueError, AttributeError) as err:
            raise ValueError(
                f"end_link={end_link!r} does not end a chain of the URDF: {err}"
            ) from err
        names = tuple(chain.get_joint_parameter_names())
        n = len(names)
        if n == 0:
            raise ValueError(f"the chain ending at end_link={end_link!r} has no actuated joint")
        lower, upper = chain.get_joint_limits()
        lo = torch.tensor(lower, dtype=torch.float64)
        hi = torch.tensor(upper, dtype=torch.float64)
        if q_home is None:
            home = 0.5 * (lo + hi)
        else:
            home = torch.as_tensor(q_home, dtype=torch.float64).detach().cpu().reshape(-1)
        if home.shape != (n,):
            raise ValueError(f"q_home must have shape ({n},), got {tuple(home.shape)}")
        if not bool(((home >= lo) & (home <= hi)).all()):
            raise ValueError(
                f"q_home must lie within the joint limits [{lo.tolist()}, {hi.tolist()}], "
                f"got {home.tolist()}"
            )
        self.name = str(name)
        self.urdf = urdf
        self.end_link = end_link
        self.joint_names = names
        self.n_joints = n
        self.dt = float(dt)
        self.servo_tau = float(servo_tau)
        self.motor_noise = float(motor_noise)
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        self.register_buffer("q_lower", lo.to(**kw))
        self.register_buffer("q_upper", hi.to(**kw))
        self.register_buffer(
            "v_max", torch.tensor(_velocity_limits(urdf, names), dtype=torch.float64).to(**kw)
        )
        self.register_buffer("q_home", home.to(**kw))
        self.register_buffer("tool_offset", torch.tensor(offset, dtype=torch.float64).to(**kw))
        origins, axes = _serial_chain(urdf, end_link, names)
        x, y, z = axes.unbind(-1)
        zero = torch.zeros_like(x)
        skew = torch.stack(
            [
                torch.stack([zero, -z, y], -1),
                torch.stack([z, zero, -x], -1),
                torch.stack([-y, x, zero], -1),
            ],
            -2,
        )  # (n, 3, 3): skew(a) v = a × v
        # the kinematic model, not learned state: buffers, but not in the state dict
        self.register_buffer("joint_origins", origins.to(**kw), persistent=False)
        self.register_buffer("joint_axes", axes.to(**kw), persistent=False)
        self.register_buffer("axis_skew", skew.to(**kw), persistent=False)
        self.register_buffer("axis_skew2", (skew @ skew).to(**kw), persistent=False)
        # pytorch-kinematics chains are not nn.Modules and convert in place: keep one per
        # (dtype, device) actually used, built from the URDF text.
        self._chains: dict[tuple[torch.dtype, torch.device], pk.SerialChain] = {
            (torch.float32, torch.device("cpu")): chain
        }

    @classmethod
    def from_asset(
        cls,
        name: str,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        dt: float = 0.01,
        tool_offset: Sequence[float] = (0.0, 0.0, 0.0),
        q_home: Sequence[float] | torch.Tensor | None = None,
        servo_tau: float = 0.0,
        motor_noise: float = 0.0,
    ) -> KinematicArm:
        """Build a shipped arm (see :data:`ARM_ASSETS`).

        Args:
            name: ``"iiwa7"`` or ``"panda"``.
            dtype: Floating dtype of the buffers.
            device: Device of the buffers.
            dt: Control period (seconds).
            tool_offset: Tool-tip position in the flange frame (m), e.g. ``(0, 0, 0.1)`` for a
                10 cm pen.
            q_home: Home posture; the asset's default if ``None``.
            servo_tau: Servo time constant (seconds, ``0``: ideal position servo).
            motor_noise: Default motor-noise standard deviation (rad per step).

        Returns:
            The arm.

        Raises:
            ValueError: If ``name`` is unknown or an argument is out of range.
        """
        asset = ARM_ASSETS.get(name)
        if asset is None:
            raise ValueError(f"name must be one of {sorted(ARM_ASSETS)}, got {name!r}")
        return cls(
            asset_urdf(name),
            end_link=asset.end_link,
            q_home=asset.q_home if q_home is None else q_home,
            dt=dt,
            tool_offset=tool_offset,
            servo_tau=servo_tau,
            motor_noise=motor_noise,
            dtype=dtype,
            device=device,
            name=name,
        )

    # ------------------------------------------------------------------ kinematics
    def kinematic_chain(
        self, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
    ) -> pk.SerialChain:
        """The pytorch-kinematics ``SerialChain`` of this arm (flange, no tool offset).

        Args:
            dtype: Its dtype.
            device: Its device.

        Returns:
            A chain cached per ``(dtype, device)`` (pytorch-kinematics converts chains in place).
        """
        key = (dtype, torch.device(device))
        chain = self._chains.get(key)
        if chain is None:
            import pytorch_kinematics as pk

            chain = pk.build_serial_chain_from_urdf(self.urdf, self.end_link)
            chain = chain.to(dtype=dtype, device=key[1])
            self._chains[key] = chain
        return chain

    def _check_q(self, name: str, q: torch.Tensor) -> torch.Tensor:
        # the package's dtype rule: finite, floating kept, integers promoted (default dtype)
        return check_last_dim(name, float_data(name, q)[0], self.n_joints)

    def _joint_frames(self, q: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """World frames of the ``n`` joints (each ``(..., 4, 4)``) and the tool pose."""
        q = self._check_q("q", q)
        s, c = torch.sin(q)[..., None, None], torch.cos(q)[..., None, None]  # (..., n, 1, 1)
        skew, skew2 = self.axis_skew.to(q), self.axis_skew2.to(q)  # (n, 3, 3)
        rot = s * skew + (1 - c) * skew2  # (..., n, 3, 3) Rodrigues, minus the identity
        rot4 = torch.nn.functional.pad(rot, (0, 1, 0, 1))  # (..., n, 4, 4)
        origins = self.joint_origins.to(q)  # (n + 1, 4, 4)
        local = origins[:-1] + origins[:-1] @ rot4  # (..., n, 4, 4) origin @ [R 0; 0 1]
        frame = local[..., 0, :, :]
        frames = [frame]
        for i in range(1, self.n_joints):
            frame = frame @ local[..., i, :, :]
            frames.append(frame)
        flange = frame @ origins[-1]  # (..., 4, 4)
        tool = flange[..., :3, 3] + (flange[..., :3, :3] @ self.tool_offset.to(q)[:, None])[..., 0]
        column = torch.cat([tool, q.new_ones((*q.shape[:-1], 1))], dim=-1)  # (..., 4)
        pose = torch.cat([flange[..., :3], column.unsqueeze(-1)], dim=-1)  # (..., 4, 4)
        return frames, pose

    def fk_pose(self, q: torch.Tensor) -> torch.Tensor:
        """Homogeneous pose of the tool tip in the base frame.

        Args:
            q: Joints ``(..., n)``.

        Returns:
            Pose ``(..., 4, 4)``: flange rotation, tool-tip position.

        Raises:
            TypeError: If ``q`` is not a floating-point tensor.
            ValueError: If ``q`` does not have shape ``(..., n)``.
        """
        return self._joint_frames(q)[1]

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        """Tool-tip position in the base frame.

        Args:
            q: Joints ``(..., n)``.

        Returns:
            Positions ``(..., 3)`` in metres.

        Raises:
            TypeError: If ``q`` is not a floating-point tensor.
            ValueError: If ``q`` does not have shape ``(..., n)``.
        """
        return self._joint_frames(q)[1][..., :3, 3]

    def fk_and_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Tool-tip position and positional Jacobian from one FK pass.

        Column ``i`` of the Jacobian is ``z_i × (p - p_i)``, with ``z_i`` joint ``i``'s axis
        and ``p_i`` its origin in the base frame and ``p`` the tool tip.

        Args:
            q: Joints ``(..., n)``.

        Returns:
            ``(x, J)``: positions ``(..., 3)`` and ``J = ∂x/∂q`` ``(..., 3, n)``.

        Raises:
            TypeError: If ``q`` is not a floating-point tensor.
            ValueError: If ``q`` does not have shape ``(..., n)``.
        """
        frames, pose = self._joint_frames(q)
        stacked = torch.stack(frames, dim=-3)  # (..., n, 4, 4)
        z = (stacked[..., :3, :3] @ self.joint_axes.to(q)[:, :, None])[..., 0]  # (..., n, 3)
        tip = pose[..., :3, 3]  # (..., 3)
        lever = tip.unsqueeze(-2) - stacked[..., :3, 3]  # (..., n, 3)
        jac = torch.linalg.cross(z, lever, dim=-1).transpose(-1, -2)  # (..., 3, n)
        return tip, jac

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Positional Jacobian of the tool tip, ``∂fk(q)/∂q``.

        Args:
            q: Joints ``(..., n)``.

        Returns:
            ``J`` ``(..., 3, n)`` in the base frame.

        Raises:
            TypeError: If ``q`` is not a floating-point tensor.
            ValueError: If ``q`` does not have shape ``(..., n)`` or is empty.
        """
        return self.fk_and_jacobian(q)[1]

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp joints into the joint limits.

        Args:
            q: Joints ``(..., n)``.

        Returns:
            ``clamp(q, q_lower, q_upper)`` ``(..., n)``.
        """
        q = self._check_q("q", q)
        return torch.minimum(torch.maximum(q, self.q_lower.to(q)), self.q_upper.to(q))

    # ------------------------------------------------------------------ task-space control
    def dls_ik_step(
        self,
        q: torch.Tensor,
        x_target: torch.Tensor,
        *,
        damping: float = 0.05,
        posture_gain: float = 0.1,
        q_posture: torch.Tensor | None = None,
        max_step: float | None = None,
        gain: float = 1.0,
        limit_margin: float = 0.1,
        limit_gain: float = 0.5,
    ) -> torch.Tensor:
        """One damped-least-squares task-space step with a null-space posture term.

        With the position error ``e = gain · (x_target - fk(q))``, the positional Jacobian
        ``J`` and the damped pseudo-inverse ``J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹``,

            ``Δq = J⁺ e + (I - J⁺ J) Δq₀``,   ``Δq₀ = k_p (q_posture - q) + k_l g(q)``,

        computed as ``Δq₀ + Jᵀ (J Jᵀ + λ² I)⁻¹ (e - J Δq₀)`` with one Cholesky solve of a
        ``3 × 3`` system. ``g`` pushes joints out of a band of width ``limit_margin`` (rad) inside
        each limit, linearly in the penetration (``g_i = (relu(lo_i + m - q_i) - relu(q_i -
        hi_i + m)) / m``), and acts in the null space (the task wins). If ``max_step`` is given,
        ``Δq`` is scaled uniformly so that ``max_i |Δq_i| <= max_step``. The result is clamped
        into the joint limits. Differentiable in ``q`` and ``x_target`` (almost everywhere).

        Args:
            q: Joints ``(..., n)``.
            x_target: Tool-tip target ``(..., 3)`` (broadcast against ``q``'s batch shape).
            damping: ``λ`` (m, positive): trades accuracy near singularities for bounded steps.
            posture_gain: ``k_p`` (``>= 0``) of the null-space pull towards ``q_posture``.
            q_posture: Posture ``(..., n)`` or ``(n,)``; :attr:`q_home` if ``None``.
            max_step: Largest joint change per step (rad, positive), or ``None``.
            gain: Fraction of the task error corrected per step (``(0, 1]``).
            limit_margin: Width ``m`` of the limit-avoidance band (rad, positive).
            limit_gain: ``k_l`` (``>= 0``) of the limit avoidance.

        Returns:
            ``q_next`` ``(..., n)`` within the joint limits.

        Raises:
            TypeError: If ``q`` or ``x_target`` is not a floating-point tensor.
            ValueError: On wrong shapes or an option out of range.
        """
        q = self._check_q("q", q)
        check_tensor("x_target", x_target)
        check_last_dim("x_target", x_target, 3)
        for name, value, ok in (
            ("damping", damping, damping > 0),
            ("posture_gain", posture_gain, posture_gain >= 0),
            ("gain", gain, 0 < gain <= 1),
            ("limit_margin", limit_margin, limit_margin > 0),
            ("limit_gain", limit_gain, limit_gain >= 0),
            ("max_step", max_step, max_step is None or max_step > 0),
        ):
            if not ok:
                raise ValueError(f"{name} is out of range, got {value!r}")
        x, jac = self.fk_and_jacobian(q)  # (..., 3), (..., 3, n)
        err = gain * (x_target.to(x) - x)  # (..., 3)
        lo, hi = self.q_lower.to(q), self.q_upper.to(q)
        posture = self.q_home.to(q) if q_posture is None else q_posture.to(q)
        if posture.shape[-1:] != (self.n_joints,):
            raise ValueError(
                f"q_posture must have shape (..., {self.n_joints}), got {tuple(posture.shape)}"
            )
        push = (
            torch.relu(lo + limit_margin - q) - torch.relu(q - hi + limit_margin)
        ) / limit_margin  # (..., n)
        dq0 = posture_gain * (posture - q) + limit_gain * push  # (..., n)
        gram = jac @ jac.transpose(-1, -2)  # (..., 3, 3)
        gram = gram + (damping**2) * torch.eye(3, dtype=q.dtype, device=q.device)
        resid = (err - (jac @ dq0.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)  # (..., 3, 1)
        chol = torch.linalg.cholesky(gram)  # (..., 3, 3), broadcast against resid below
        dq = dq0 + (jac.transpose(-1, -2) @ torch.cholesky_solve(resid, chol)).squeeze(-1)
        if max_step is not None:
            biggest = dq.abs().amax(dim=-1, keepdim=True)  # (..., 1)
            dq = dq * torch.clamp(max_step / biggest.clamp_min(1e-30), max=1.0)
        return torch.minimum(torch.maximum(q + dq, lo), hi)

    def ik_solve(
        self,
        q0: torch.Tensor,
        x_target: torch.Tensor,
        *,
        iters: int = 100,
        tol: float = 1e-4,
        damping: float = 0.01,
        posture_gain: float = 0.0,
        q_posture: torch.Tensor | None = None,
        max_step: float | None = 0.2,
    ) -> IKResult:
        """Repeated :meth:`dls_ik_step` until every target is within ``tol``.

        Converged configurations are frozen; the loop stops when all are within ``tol`` or
        after ``iters`` steps.

        Args:
            q0: Initial joints ``(..., n)``.
            x_target: Targets ``(..., 3)``.
            iters: Maximum number of DLS steps (``>= 1``).
            tol: Position tolerance (m, positive).
            damping: ``λ`` of every step.
            posture_gain: Null-space posture gain of every step.
            q_posture: Null-space posture (:attr:`q_home` if ``None``).
            max_step: Largest joint change per step (rad) or ``None``.

        Returns:
            An :class:`IKResult`.

        Raises:
            ValueError: If an option is out of range or a shape is wrong.
        """
        check_int("iters", iters, 1)
        if not tol > 0:
            raise ValueError(f"tol must be positive, got {tol!r}")
        q = self._check_q("q0", q0)
        check_tensor("x_target", x_target)
        check_last_dim("x_target", x_target, 3)
        target = x_target.to(q)
        shape = (q[..., 0] + target[..., 0]).shape  # the broadcast batch shape
        q = q.expand(*shape, self.n_joints)
        target = target.expand(*shape, 3)
        error = (target - self.fk(q)).norm(dim=-1)  # (...,)
        done = error <= tol
        it = 0
        while it < iters and not bool(done.all()):
            q_next = self.dls_ik_step(
                q,
                target,
                damping=damping,
                posture_gain=posture_gain,
                q_posture=q_posture,
                max_step=max_step,
            )
            q = torch.where(done.unsqueeze(-1), q, q_next)
            error = (target - self.fk(q)).norm(dim=-1)
            done = error <= tol
            it += 1
        return IKResult(q, error, it, done)

    def ik(
        self,
        q0: torch.Tensor,
        x_target: torch.Tensor,
        *,
        iters: int = 100,
        tol: float = 1e-4,
        damping: float = 0.01,
        posture_gain: float = 0.0,
        q_posture: torch.Tensor | None = None,
        max_step: float | None = 0.2,
    ) -> torch.Tensor:
        """Joints that put the tool tip at ``x_target`` (repeated DLS; see :meth:`ik_solve`).

        Args:
            q0: Initial joints ``(..., n)``.
            x_target: Targets ``(..., 3)``.
            iters: Maximum number of DLS steps.
            tol: Position tolerance (m).
            damping: ``λ`` of every step.
            posture_gain: Null-space posture gain of every step.
            q_posture: Null-space posture (:attr:`q_home` if ``None``).
            max_step: Largest joint change per step (rad) or ``None``.

        Returns:
            Joints ``(..., n)`` (check :meth:`ik_solve`'s ``converged`` for unreachable targets).
        """
        return self.ik_solve(
            q0,
            x_target,
            iters=iters,
            tol=tol,
            damping=damping,
            posture_gain=posture_gain,
            q_posture=q_posture,
            max_step=max_step,
        ).q

    # ------------------------------------------------------------------ joint servo
    def step(
        self,
        q: torch.Tensor,
        command: torch.Tensor,
        *,
        noise_std: float | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Advance the joint servo by one control period ``dt`` towards a position command.

        First-order servo: the commanded change ``α (command - q)`` with
        ``α = 1 - exp(-dt / servo_tau)`` (``α = 1`` for ``servo_tau = 0``, an ideal position
        servo) is scaled uniformly so that no joint exceeds its velocity limit
        (``|Δq_i| <= v_max_i dt``; the joint-space direction is kept), motor noise
        ``N(0, noise_std²)`` is added per joint, and the result is clamped into the limits.

        Args:
            q: Joints ``(..., n)``.
            command: Joint-position command ``(..., n)`` (the LeRobot action).
            noise_std: Motor-noise standard deviation (rad, ``>= 0``); :attr:`motor_noise` if
                ``None``.
            generator: Random generator of the noise (required for reproducible noise).

        Returns:
            ``q_next`` ``(..., n)``.

        Raises:
            TypeError: If ``q`` or ``command`` is not a floating-point tensor.
            ValueError: On wrong shapes, a non-finite command or a negative ``noise_std``.
        """
        q = self._check_q("q", q)
        command = self._check_q("command", command)
        if not bool(torch.isfinite(command).all()):
            raise ValueError(f"command must be finite, got {command}")
        std = self.motor_noise if noise_std is None else float(noise_std)
        if not std >= 0:
            raise ValueError(f"noise_std must be non-negative, got {noise_std!r}")
        alpha = 1.0 if self.servo_tau == 0 else -math.expm1(-self.dt / self.servo_tau)
        dq = alpha * (command.to(q) - q)  # (..., n)
        bound = self.v_max.to(q) * self.dt  # (n,)
        ratio = (dq.abs() / bound).amax(dim=-1, keepdim=True)  # (..., 1)
        dq = dq / ratio.clamp_min(1.0)
        q_next = q + dq
        if std > 0:
            noise = torch.randn(q_next.shape, dtype=q.dtype, device=q.device, generator=generator)
            q_next = q_next + std * noise
        return self.clamp(q_next)

    def extra_repr(self) -> str:
        """Summary shown by ``print(module)``."""
        return (
            f"name={self.name!r}, n_joints={self.n_joints}, dt={self.dt}, "
            f"tool_offset={self.tool_offset.tolist()}, servo_tau={self.servo_tau}"
        )


# ---------------------------------------------------------------------- human intervention
@dataclass(frozen=True)
class Intervention:
    """A compliant human push on the tool tip over a window of control steps (Fig. 14).

    The push is active at the steps ``start_step <= t < start_step + duration`` (``t`` counts
    :meth:`~torch_eioc.sim.arm_env.ArmEnv.step` calls since ``reset``, from 0) and acts along
    the unit vector ``d`` of ``direction`` in the base frame. The arm is modelled as a joint
    servo that moves a set-point ``q_s`` towards the commanded joints (:meth:`KinematicArm.step`)
    and a Cartesian impedance around the set-point's tool position ``x_s = fk(q_s)``; without a
    push the tool sits at ``x_s`` exactly. See :func:`apply_intervention`.

    * ``kind="displacement"`` (``magnitude`` in metres): the human guides the tool by
      ``magnitude`` in total, at a constant ``magnitude / duration`` per step; during the window
      the robot's own command is overridden (kinesthetic guidance: the set-point follows the
      tool), so the tool ends the window ``magnitude · d`` away from where it started it,
      whatever the policy commands. Afterwards the servo tracks the commands again.
    * ``kind="force"`` (``magnitude`` in newtons): a constant force ``F = magnitude · d`` on the
      impedance with stiffness ``K`` (N/m) and damping ``D`` (N s/m):
      ``D ẋ = F - K (x - x_s)``, integrated exactly over a step with the new set-point,
      ``x' = x_s + F/K + (x - x_s - F/K) exp(-K dt / D)``. The same law (with ``F = 0``) lets a
      deflection spring back after the window, until it is below ``1 µm``, when the tool snaps
      back onto the set-point. A policy that holds a fixed target is deflected by
      ``(F/K)(1 - exp(-K t / D))`` (at most ``F/K``); a policy whose command follows the
      observed joints yields, moving ``(F/K)(1 - exp(-K dt / D)) ≈ F dt / D`` per step.

    The default ``K = 500 N/m``, ``D = 50 N s/m`` (time constant 0.1 s) is a soft Cartesian
    impedance of a collaborative arm.

    Attributes:
        direction: Push direction ``(3,)`` in the base frame (its unit vector is used; non-zero
            if ``magnitude > 0``).
        magnitude: Metres (``"displacement"``) or newtons (``"force"``), ``>= 0``; ``0`` is no
            push.
        start_step: First step of the window (``>= 0``).
        duration: Number of steps of the window (``>= 0``; ``0`` is no push).
        kind: ``"displacement"`` or ``"force"``.
        stiffness: ``K`` of the force response (N/m, positive).
        damping: ``D`` of the force response (N s/m, positive).
    """

    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    magnitude: float = 0.0
    start_step: int = 0
    duration: int = 0
    kind: str = "displacement"
    stiffness: float = 500.0
    damping: float = 50.0

    def __post_init__(self) -> None:
        """Validate and normalise the fields.

        Raises:
            ValueError: Naming the field that is out of range.
        """
        direction = tuple(float(v) for v in self.direction)
        if len(direction) != 3 or not all(math.isfinite(v) for v in direction):
            raise ValueError(f"direction must be 3 finite floats, got {self.direction!r}")
        object.__setattr__(self, "direction", direction)
        if not (math.isfinite(self.magnitude) and self.magnitude >= 0):
            raise ValueError(f"magnitude must be a finite float >= 0, got {self.magnitude!r}")
        if self.magnitude > 0 and math.hypot(*direction) == 0:
            raise ValueError("direction must be non-zero when magnitude > 0, got (0, 0, 0)")
        check_int("start_step", self.start_step, 0)
        check_int("duration", self.duration, 0)
        if self.kind not in _KINDS:
            raise ValueError(f"kind must be one of {list(_KINDS)}, got {self.kind!r}")
        for name in ("stiffness", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive float, got {value!r}")

    @property
    def enabled(self) -> bool:
        """Whether the push does anything (``magnitude > 0`` and ``duration > 0``)."""
        return self.magnitude > 0 and self.duration > 0

    @property
    def unit_direction(self) -> tuple[float, float, float]:
        """The direction normalised to unit length (``(0, 0, 0)`` if it is zero)."""
        norm = math.hypot(*self.direction)
        if norm == 0:
            return (0.0, 0.0, 0.0)
        x, y, z = self.direction
        return (x / norm, y / norm, z / norm)

    def active(self, step: int) -> bool:
        """Whether the push acts at control step ``step``.

        Args:
            step: Step index since ``reset`` (from 0).

        Returns:
            ``True`` inside the window of an enabled push.
        """
        return self.enabled and self.start_step <= step < self.start_step + self.duration

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (for ``info`` and ``reset(options=...)``)."""
        out = asdict(self)
        out["direction"] = list(self.direction)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Intervention:
        """Build from a mapping of field names (e.g. ``reset(options={"intervention": ...})``).

        Args:
            values: Field values; missing fields take their defaults.

        Returns:
            The intervention.

        Raises:
            TypeError: If ``values`` is not a mapping.
            ValueError: On an unknown key or a field out of range.
        """
        if not isinstance(values, Mapping):
            raise TypeError(f"values must be a mapping, got {type(values).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown intervention keys {unknown}; known keys are {sorted(known)}")
        kwargs = dict(values)
        if "direction" in kwargs:
            kwargs["direction"] = tuple(float(v) for v in kwargs["direction"])
        for key in ("start_step", "duration"):
            if key in kwargs and isinstance(kwargs[key], float) and kwargs[key].is_integer():
                kwargs[key] = int(kwargs[key])
        return cls(**kwargs)


class InterventionBatch(NamedTuple):
    """One :class:`Intervention` per environment, as tensors (see :meth:`stack`).

    Attributes:
        direction: ``(B, 3)`` unit directions.
        magnitude: ``(B,)`` metres or newtons (``0``: none).
        start_step: ``(B,)`` long.
        duration: ``(B,)`` long.
        is_force: ``(B,)`` bool, ``kind == "force"``.
        stiffness: ``(B,)`` N/m.
        damping: ``(B,)`` N s/m.
    """

    direction: torch.Tensor
    magnitude: torch.Tensor
    start_step: torch.Tensor
    duration: torch.Tensor
    is_force: torch.Tensor
    stiffness: torch.Tensor
    damping: torch.Tensor

    @classmethod
    def stack(
        cls,
        interventions: Sequence[Intervention | None],
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> InterventionBatch:
        """Stack per-environment interventions (``None``: no push) into tensors.

        Args:
            interventions: ``B`` interventions or ``None``.
            dtype: Floating dtype of the float fields.
            device: Device of all fields.

        Returns:
            The batch.

        Raises:
            TypeError: If an entry is neither an :class:`Intervention` nor ``None``.
        """
        items = []
        for i, item in enumerate(interventions):
            if item is None:
                item = Intervention()
            if not isinstance(item, Intervention):
                raise TypeError(
                    f"interventions[{i}] must be an Intervention or None, got {type(item).__name__}"
                )
            items.append(item)
        kw: dict[str, Any] = {"dtype": dtype, "device": device}
        mag = [it.magnitude if it.enabled else 0.0 for it in items]
        return cls(
            direction=torch.tensor([it.unit_direction for it in items], **kw).reshape(-1, 3),
            magnitude=torch.tensor(mag, **kw),
            start_step=torch.tensor([it.start_step for it in items], device=device),
            duration=torch.tensor([it.duration for it in items], device=device),
            is_force=torch.tensor([it.kind == "force" for it in items], device=device),
            stiffness=torch.tensor([it.stiffness for it in items], **kw),
            damping=torch.tensor([it.damping for it in items], **kw),
        )

    def active(self, step: int | torch.Tensor) -> torch.Tensor:
        """Which pushes act at ``step``.

        Args:
            step: Step index, an int or ``(B,)`` long (one per environment).

        Returns:
            ``(B,)`` bool.
        """
        step_t = torch.as_tensor(step, device=self.start_step.device)
        return (
            (self.magnitude > 0)
            & (step_t >= self.start_step)
            & (step_t < self.start_step + self.duration)
        )


class InterventionStep(NamedTuple):
    """Result of :func:`apply_intervention`.

    Attributes:
        q: Actual joints ``(B, n)`` after the step (observed).
        setpoint: Servo set-point ``(B, n)`` after the step (the state :meth:`KinematicArm.step`
            advances next).
        offset: ``(B, 3)`` ``fk(q) - fk(q_servo)``: how far the push put the tool from where the
            robot alone would have.
        active: ``(B,)`` bool, the push acts at this step.
    """

    q: torch.Tensor
    setpoint: torch.Tensor
    offset: torch.Tensor
    active: torch.Tensor


#: Deflections below this (m) snap back onto the set-point once the push is over.
SETTLE_TOL = 1e-6


def apply_intervention(
    arm: KinematicArm,
    batch: InterventionBatch,
    step: int | torch.Tensor,
    q: torch.Tensor,
    setpoint: torch.Tensor,
    q_servo: torch.Tensor,
    *,
    ik_iters: int = 3,
) -> InterventionStep:
    """One control step of a batch of pushes on the servo's result (see :class:`Intervention`).

    With the tool ``x = fk(q)`` before the step and the new set-point ``x_s = fk(q_servo)``
    (``q_servo = arm.step(setpoint, command)``), the tool target of the step is

    * displacement, inside the window: ``x + (magnitude / duration) · d``; the set-point
      becomes the resulting joints (the human guides the arm);
    * force, inside the window or while a deflection ``|x - fk(setpoint)| >= SETTLE_TOL``
      remains: ``x_s + F/K + (x - x_s - F/K) exp(-K dt / D)`` (``F = 0`` after the window); the
      set-point stays ``q_servo``;
    * otherwise ``x_s``: the joints are ``q_servo`` exactly.

    The joints reaching a target come from ``ik_iters`` DLS steps (damping ``1e-3`` m, no
    posture term, joint limits respected) started at ``q`` (displacement) or ``q_servo``
    (force). Environments are independent: each has its own push, window and kind.

    Args:
        arm: The arm.
        batch: ``B`` interventions.
        step: Step index of this transition since reset, an int or ``(B,)`` long.
        q: Actual joints ``(B, n)`` before the step.
        setpoint: Set-point ``(B, n)`` before the step.
        q_servo: Set-point ``(B, n)`` after the servo step towards the command.
        ik_iters: DLS iterations realising a target (``>= 1``).

    Returns:
        An :class:`InterventionStep`.

    Raises:
        ValueError: If the shapes do not match the batch.
    """
    check_int("ik_iters", ik_iters, 1)
    n_env = batch.magnitude.shape[0]
    for name, value in (("q", q), ("setpoint", setpoint), ("q_servo", q_servo)):
        arm._check_q(name, value)
        if value.shape != (n_env, arm.n_joints):
            raise ValueError(
                f"{name} must have shape (B, n) = ({n_env}, {arm.n_joints}), "
                f"got {tuple(value.shape)}"
            )
    active = batch.active(step).to(q.device)  # (B,)
    is_force = batch.is_force.to(q.device)  # (B,)
    deflected = (q != setpoint).any(dim=-1)  # (B,) a force deflection is still decaying
    engaged = active | (deflected & is_force)
    if not bool(engaged.any()):
        return InterventionStep(q_servo, q_servo, torch.zeros_like(q_servo[:, :3]), active)
    x = arm.fk(q)  # (B, 3)
    x_servo = arm.fk(q_servo)  # (B, 3)
    direction = batch.direction.to(x)  # (B, 3)
    magnitude = batch.magnitude.to(x).unsqueeze(-1)  # (B, 1)
    per_step = magnitude / batch.duration.to(x.dtype).clamp_min(1.0).unsqueeze(-1)
    target_disp = x + per_step * direction  # (B, 3)
    stiffness = batch.stiffness.to(x).unsqueeze(-1)
    decay = torch.exp(-stiffness * arm.dt / batch.damping.to(x).unsqueeze(-1))  # (B, 1)
    force = torch.where(active.unsqueeze(-1), magnitude * direction, torch.zeros_like(x))
    rest = x_servo + force / stiffness  # (B, 3) static equilibrium of the impedance
    target_force = rest + (x - rest) * decay
    force_env = is_force.unsqueeze(-1)  # (B, 1)
    target = torch.where(force_env, target_force, target_disp)
    q_ik = torch.where(force_env, q_servo, q)
    for _ in range(ik_iters):
        q_ik = arm.dls_ik_step(q_ik, target, damping=1e-3, posture_gain=0.0, limit_gain=0.0)
    settled = is_force & ~active & ((target_force - x_servo).norm(dim=-1) < SETTLE_TOL)
    use_ik = (engaged & ~settled).unsqueeze(-1)  # (B, 1)
    q_next = torch.where(use_ik, q_ik, q_servo)
    guided = (active & ~is_force).unsqueeze(-1)
    new_setpoint = torch.where(guided, q_next, q_servo)
    offset = torch.where(use_ik, arm.fk(q_next) - x_servo, torch.zeros_like(x))
    return InterventionStep(q_next, new_setpoint, offset, active)
