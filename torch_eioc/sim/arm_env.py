"""Gymnasium environments of the kinematic arm of :mod:`torch_eioc.sim.arm`, with human pushes.

:class:`ArmEnv` is the base every arm task subclasses (the handwriting and mail-delivery tasks,
and :class:`ArmReachEnv` here). The action is a joint-position target ``(n,)`` (what a LeRobot
arm dataset records as ``action``), tracked by the arm's joint servo at the control period
``dt``; an optional :class:`~torch_eioc.sim.arm.Intervention` pushes the tool tip during the
episode (:func:`~torch_eioc.sim.arm.apply_intervention`). Observations follow LeRobot's
conventions, a dict with

* ``"agent_pos"``: the joint positions ``(n,)`` → ``observation.state``;
* ``"environment_state"``: the tool-tip position ``(3,)`` followed by the task's extras
  (:meth:`ArmEnv.task_state`) → ``observation.environment_state``.

``info`` holds ``is_success``, ``step`` (the number of steps taken), ``tool_position`` ``(3,)``,
``intervention_active`` (bool), ``intervention_offset`` ``(3,)`` (how far the push put the tool
from where the robot alone would have, this step) and ``intervention`` (the episode's push as a
dict of its fields; ``magnitude = 0`` is none). The reward is sparse: ``1`` on success.

A task subclass overrides a few hooks: :meth:`ArmEnv.task_reset` (sample the episode, e.g. a
goal, from ``self.np_random``), :meth:`ArmEnv.initial_joints` (the start posture),
:meth:`ArmEnv.task_state` and :attr:`ArmEnv.task_state_dim` (extras of ``environment_state``),
:meth:`ArmEnv.is_success` and optionally :meth:`ArmEnv.render_marks`; see :class:`ArmReachEnv`.

Importing this module registers :class:`ArmReachEnv` with gymnasium as :data:`REACH_GYM_ID`.
The LeRobot ``EnvConfig`` (``--env.type=eioc_arm_reach``, and the base other arm tasks extend)
lives in :mod:`torch_eioc.integrations.lerobot.env_eioc`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from gymnasium import spaces
from gymnasium.envs.registration import registry

from torch_eioc.sim.arm import (
    ARM_ASSETS,
    Intervention,
    InterventionBatch,
    KinematicArm,
    apply_intervention,
)

__all__ = ["REACH_GYM_ID", "ArmEnv", "ArmReachEnv", "register"]

#: The gymnasium id under which :class:`ArmReachEnv` is registered.
REACH_GYM_ID = "torch_eioc/ArmReach-v0"

_Obs = dict[str, Any]  # {"agent_pos": float64 (n,), "environment_state": float64 (3 + k,)}
_F64 = torch.float64
#: Option keys of ``reset`` that LeRobot's evaluation loop passes (ignored here).
_FOREIGN_OPTION_PREFIX = "lerobot_"


def _as_intervention(value: object, name: str) -> Intervention:
    if value is None:
        return Intervention()
    if isinstance(value, Intervention):
        return value
    if isinstance(value, Mapping):
        return Intervention.from_dict(value)
    raise TypeError(f"{name} must be an Intervention, a dict of its fields or None, got {value!r}")


class ArmEnv(gym.Env[_Obs, npt.NDArray[np.float32]]):
    """A 7-DoF kinematic arm tracking joint-position targets, with optional human pushes.

    Subclass it for a task (see the module docs); used directly it is a task-free arm whose
    ``environment_state`` is the tool tip only and which never succeeds.

    Attributes:
        arm: The :class:`~torch_eioc.sim.arm.KinematicArm` (float64, CPU).
        intervention: The default push of every episode (``reset(options=...)`` overrides it
            for one episode).
        task: Short task name (read by ``lerobot-eval``).
        task_description: Natural-language task description (read by ``lerobot-eval``).
        task_state_dim: Number ``k`` of task extras in ``environment_state`` (class attribute).
        task_state_names: Names of the ``k`` extras (class attribute).
        terminate_on_success: End the episode on the step that succeeds (class attribute).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 100}  # noqa: RUF012
    task_state_dim: ClassVar[int] = 0
    task_state_names: ClassVar[tuple[str, ...]] = ()
    terminate_on_success: ClassVar[bool] = True

    def __init__(
        self,
        *,
        arm: str = "iiwa7",
        dt: float = 0.01,
        tool_offset: Sequence[float] = (0.0, 0.0, 0.0),
        servo_tau: float = 0.0,
        motor_noise: float = 0.0,
        start_std: float = 0.0,
        intervention: Intervention | Mapping[str, Any] | None = None,
        render_mode: str | None = "rgb_array",
        render_size: int = 96,
    ) -> None:
        """Create the environment.

        Args:
            arm: A shipped arm, ``"iiwa7"`` or ``"panda"``.
            dt: Control period in seconds (positive); ``metadata["render_fps"]`` is ``1/dt``.
            tool_offset: Tool-tip position in the flange frame (m).
            servo_tau: Joint-servo time constant (s, ``0``: ideal position servo).
            motor_noise: Motor-noise standard deviation per step (rad, ``>= 0``).
            start_std: Standard deviation of the start joints around the task's
                :meth:`initial_joints` (rad, ``>= 0``).
            intervention: Default push of every episode (an
                :class:`~torch_eioc.sim.arm.Intervention` or a dict of its fields), or ``None``.
            render_mode: ``"rgb_array"`` or ``None``.
            render_size: Side of the rendered square image in pixels (even, >= 16).

        Raises:
            ValueError: If an argument is out of range.
            TypeError: If ``intervention`` has the wrong type.
        """
        super().__init__()
        if arm not in ARM_ASSETS:
            raise ValueError(f"arm must be one of {sorted(ARM_ASSETS)}, got {arm!r}")
        if not start_std >= 0:
            raise ValueError(f"start_std must be non-negative, got {start_std}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        if render_size < 16 or render_size % 2:
            raise ValueError(f"render_size must be an even int >= 16, got {render_size}")
        self.arm = KinematicArm.from_asset(
            arm,
            dtype=_F64,
            dt=dt,
            tool_offset=tool_offset,
            servo_tau=servo_tau,
            motor_noise=motor_noise,
        )
        self.arm_name = arm
        self.dt = float(dt)
        self.start_std = float(start_std)
        self.intervention = _as_intervention(intervention, "intervention")
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        self.task = "eioc_arm"
        self.task_description = "move the arm with joint-position targets"
        n = self.arm.n_joints
        lo = self.arm.q_lower.numpy().astype(np.float32)
        hi = self.arm.q_upper.numpy().astype(np.float32)
        self.action_space = spaces.Box(lo, hi, (n,), np.float32)
        self.observation_space = spaces.Dict(
            {
                "agent_pos": spaces.Box(
                    lo.astype(np.float64), hi.astype(np.float64), (n,), np.float64
                ),
                "environment_state": spaces.Box(
                    -np.inf, np.inf, shape=(3 + self.task_state_dim,), dtype=np.float64
                ),
            }
        )
        self._q = self.arm.q_home.clone().unsqueeze(0)  # (1, n) actual joints
        self._setpoint = self._q.clone()  # (1, n) servo set-point
        self._x = self.arm.fk(self._q)[0].numpy()  # (3,) tool tip of the actual joints
        self._step_count = 0
        self._episode_push = self.intervention
        self._push_batch = InterventionBatch.stack([self._episode_push], dtype=_F64)
        self._push_active = False
        self._push_offset = np.zeros(3)
        self._noise_gen = torch.Generator()
        self._trail: list[npt.NDArray[np.float64]] = []

    # ------------------------------------------------------------------ task hooks
    def task_reset(self, options: Mapping[str, Any]) -> None:
        """Sample the task of a new episode from ``self.np_random`` (override; default none).

        Args:
            options: The ``reset`` options (task-specific keys included).
        """

    def task_option_keys(self) -> tuple[str, ...]:
        """Option keys of ``reset`` the task understands besides ``intervention`` and ``q0``."""
        return ()

    def initial_joints(self) -> npt.NDArray[np.float64]:
        """Start posture ``(n,)`` before the ``start_std`` jitter (override; default home)."""
        return self.arm.q_home.numpy().copy()

    def task_state(self) -> npt.NDArray[np.float64]:
        """The task's extras of ``environment_state``, ``(task_state_dim,)`` (override)."""
        return np.zeros(0)

    def is_success(self) -> bool:
        """Whether the task is solved in the current state (override; default never)."""
        return False

    def render_marks(self) -> list[tuple[npt.NDArray[np.float64], float, tuple[int, int, int]]]:
        """Extra disks ``(xy position (2,), radius m, RGB)`` drawn by :meth:`render`."""
        return []

    # ------------------------------------------------------------------ state
    @property
    def joints(self) -> npt.NDArray[np.float64]:
        """Actual joint positions ``(n,)``."""
        return self._q[0].numpy().copy()

    @property
    def tool_position(self) -> npt.NDArray[np.float64]:
        """Tool-tip position ``(3,)`` in the base frame (m)."""
        return self._x.copy()

    @property
    def step_count(self) -> int:
        """Number of steps taken since ``reset``."""
        return self._step_count

    @property
    def episode_intervention(self) -> Intervention:
        """The push of the current episode."""
        return self._episode_push

    def _obs(self) -> _Obs:
        env_state = np.concatenate([self.tool_position, self.task_state()])
        return {"agent_pos": self.joints, "environment_state": env_state}

    def _info(self) -> dict[str, Any]:
        return {
            "is_success": self.is_success(),
            "step": self._step_count,
            "tool_position": self.tool_position,
            "intervention_active": self._push_active,
            "intervention_offset": self._push_offset.copy(),
            "intervention": self._episode_push.to_dict(),
        }

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[_Obs, dict[str, Any]]:
        """Start an episode.

        Args:
            seed: Seed of the environment's random generator (start jitter, task sampling and
                motor noise).
            options: Optional ``"intervention"`` (an :class:`~torch_eioc.sim.arm.Intervention`,
                a dict of its fields, or ``None`` for no push) for this episode only, ``"q0"``
                (start joints ``(n,)``, no jitter) and the task's keys
                (:meth:`task_option_keys`). Keys starting with ``"lerobot_"`` are ignored.

        Returns:
            The observation and the info dict.

        Raises:
            ValueError: On an unknown option key or a bad value.
        """
        super().reset(seed=seed)
        options = dict(options or {})
        known = {"intervention", "q0", *self.task_option_keys()}
        unknown = sorted(
            k for k in options if k not in known and not k.startswith(_FOREIGN_OPTION_PREFIX)
        )
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; known options are {sorted(known)}")
        self._episode_push = (
            _as_intervention(options["intervention"], "options['intervention']")
            if "intervention" in options
            else self.intervention
        )
        self._push_batch = InterventionBatch.stack([self._episode_push], dtype=_F64)
        self._noise_gen.manual_seed(int(self.np_random.integers(2**62)))
        self.task_reset(options)
        n = self.arm.n_joints
        if "q0" in options:
            q0 = np.asarray(options["q0"], dtype=np.float64)
            if q0.shape != (n,) or not np.isfinite(q0).all():
                raise ValueError(f"options['q0'] must be a finite array of shape ({n},), got {q0}")
        else:
            q0 = np.asarray(self.initial_joints(), dtype=np.float64)
            if self.start_std > 0:
                q0 = q0 + self.start_std * self.np_random.standard_normal(n)
        q = self.arm.clamp(torch.from_numpy(q0.copy()).unsqueeze(0))
        self._q, self._setpoint = q, q.clone()
        self._x = self.arm.fk(q)[0].numpy()
        self._step_count = 0
        self._push_active = False
        self._push_offset = np.zeros(3)
        self._trail = [self.tool_position]
        return self._obs(), self._info()

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[_Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        """Track a joint-position target for one control period, then apply the push.

        Args:
            action: Joint targets ``(n,)`` (rad); clipped to the joint limits.

        Returns:
            ``(observation, reward, terminated, truncated, info)``; ``truncated`` is always
            ``False`` (``gymnasium.make(..., max_episode_steps=...)`` adds the time limit).

        Raises:
            ValueError: If the action does not have shape ``(n,)`` or is not finite.
        """
        n = self.arm.n_joints
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (n,) or not np.isfinite(u).all():
            raise ValueError(f"action must be a finite array of shape ({n},), got {u!r}")
        command = self.arm.clamp(torch.from_numpy(u.copy()).unsqueeze(0))
        servo = self.arm.step(self._setpoint, command, generator=self._noise_gen)
        result = apply_intervention(
            self.arm, self._push_batch, self._step_count, self._q, self._setpoint, servo
        )
        self._q, self._setpoint = result.q, result.setpoint
        self._x = self.arm.fk(result.q)[0].numpy()
        self._push_active = bool(result.active[0])
        self._push_offset = result.offset[0].numpy().copy()
        self._step_count += 1
        self._trail.append(self.tool_position)
        success = self.is_success()
        terminated = success and self.terminate_on_success
        return self._obs(), float(success), terminated, False, self._info()

    def render(self) -> npt.NDArray[np.uint8] | None:
        """Top view (base x-y plane) of the tool trail (blue), tool (red) and task marks.

        Returns:
            An RGB image ``(render_size, render_size, 3)`` (uint8), or ``None`` without a
            render mode.
        """
        if self.render_mode is None:
            return None
        size = self.render_size
        image = np.full((size, size, 3), 255, dtype=np.uint8)
        half = 0.9  # metres shown on each side of the base
        grid = (np.arange(size) + 0.5) / size
        gx = -half + grid[None, :] * 2 * half  # (1, S) world x of every column
        gy = half - grid[:, None] * 2 * half  # (S, 1) world y of every row

        def disk(center: npt.NDArray[np.float64], radius: float) -> npt.NDArray[np.bool_]:
            return np.asarray((gx - center[0]) ** 2 + (gy - center[1]) ** 2 <= radius**2)

        image[disk(np.zeros(2), 0.06)] = (120, 120, 120)  # base
        for center, radius, color in self.render_marks():
            image[disk(np.asarray(center, dtype=np.float64), radius)] = color
        for point in self._trail[:-1]:
            image[disk(point, 0.01)] = (40, 90, 220)
        color = (240, 140, 0) if self._push_active else (220, 30, 30)
        image[disk(self._trail[-1], 0.025)] = color
        return image


class ArmReachEnv(ArmEnv):
    """Reach a random goal with the tool tip (the minimal arm task, ``torch_eioc/ArmReach-v0``).

    The goal is drawn uniformly from a box of half-width ``goal_range`` around the home tool
    position; ``environment_state`` is ``[tool (3), goal (3)]``; success is a tool-goal distance
    below ``goal_tolerance``. ``reset(options={"goal": (3,)})`` fixes the goal.
    """

    task_state_dim: ClassVar[int] = 3
    task_state_names: ClassVar[tuple[str, ...]] = ("goal_x", "goal_y", "goal_z")

    def __init__(
        self,
        *,
        goal_range: float = 0.1,
        goal_tolerance: float = 0.01,
        **kwargs: Any,
    ) -> None:
        """Create the environment.

        Args:
            goal_range: Half-width of the goal box around the home tool position (m, >= 0).
            goal_tolerance: Success radius (m, positive).
            **kwargs: Arguments of :class:`ArmEnv`.

        Raises:
            ValueError: If an argument is out of range.
        """
        if not goal_range >= 0:
            raise ValueError(f"goal_range must be non-negative, got {goal_range}")
        if not goal_tolerance > 0:
            raise ValueError(f"goal_tolerance must be positive, got {goal_tolerance}")
        super().__init__(**kwargs)
        self.goal_range = float(goal_range)
        self.goal_tolerance = float(goal_tolerance)
        self.task = "eioc_arm_reach"
        self.task_description = "move the arm's tool tip to the goal"
        self.home_position = self.arm.fk(self.arm.q_home).numpy()  # (3,)
        self.goal = self.home_position.copy()

    def task_option_keys(self) -> tuple[str, ...]:
        """``("goal",)``: a fixed goal ``(3,)`` for the episode."""
        return ("goal",)

    def task_reset(self, options: Mapping[str, Any]) -> None:
        """Draw the goal (or take ``options["goal"]``)."""
        if "goal" in options:
            goal = np.asarray(options["goal"], dtype=np.float64)
            if goal.shape != (3,) or not np.isfinite(goal).all():
                raise ValueError(
                    f"options['goal'] must be a finite array of shape (3,), got {goal}"
                )
            self.goal = goal
        else:
            offset = self.np_random.uniform(-self.goal_range, self.goal_range, size=3)
            self.goal = self.home_position + offset

    def task_state(self) -> npt.NDArray[np.float64]:
        """The goal ``(3,)``."""
        return self.goal.copy()

    def is_success(self) -> bool:
        """Tool within ``goal_tolerance`` of the goal."""
        return bool(np.linalg.norm(self.tool_position - self.goal) <= self.goal_tolerance)

    def render_marks(self) -> list[tuple[npt.NDArray[np.float64], float, tuple[int, int, int]]]:
        """The goal (green)."""
        return [(self.goal[:2], max(self.goal_tolerance, 0.02), (0, 170, 0))]


def register() -> None:
    """Register :class:`ArmReachEnv` with gymnasium as :data:`REACH_GYM_ID` (idempotent)."""
    if REACH_GYM_ID not in registry:
        gym.register(id=REACH_GYM_ID, entry_point=f"{__name__}:ArmReachEnv")


register()
