"""A gymnasium environment for the two-mode planar point mass of :mod:`torch_eioc.sim.point_mass`.

The agent starts near the origin and must reach the goal ``(1, 0)``; the demonstrations pass
the obstacle on the left, through ``(0.5, +h)``, or on the right, through ``(0.5, -h)``. The
dynamics are the integrator of :func:`~torch_eioc.sim.point_mass.point_mass_dynamics`,
``x' = x + dt·u`` with the action ``u`` a velocity, plus optional Gaussian process noise.

Observations follow LeRobot's conventions: a dict with the key ``"agent_pos"`` (mapped to
``observation.state`` by ``lerobot-eval``). An episode terminates with success when the agent is
within ``goal_tolerance`` of the goal (and, with ``require_via=True``, has passed within
``via_tolerance`` of one of the two via points); ``info["is_success"]`` reports it and
``info["side"]`` says which via point was passed (``+1`` left, ``-1`` right, ``0`` none). The
reward is sparse: ``1`` on the step that succeeds, else ``0``.

Importing this module registers the environment with gymnasium as :data:`GYM_ID` (requires
``gymnasium``, installed with LeRobot); ``gymnasium.make(GYM_ID, max_episode_steps=60)``
builds it. The LeRobot ``EnvConfig`` (``--env.type=eioc_point_mass``) lives in
:mod:`torch_eioc.integrations.lerobot.env_eioc`.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.envs.registration import registry

from torch_eioc._validation import check_bool, check_float, check_int
from torch_eioc.sim.point_mass import PointMassConfig

__all__ = ["GYM_ID", "PointMassEnv"]

#: The gymnasium id under which :class:`PointMassEnv` is registered.
GYM_ID = "torch_eioc/TwoModePointMass-v0"

_DEFAULTS = PointMassConfig()
_Obs = dict[str, Any]  # {"agent_pos": float64 (2,)}


class PointMassEnv(gym.Env[_Obs, npt.NDArray[np.float32]]):
    """The two-mode point-mass task as a gymnasium environment.

    Attributes:
        goal: ``(2,)`` goal position ``(1, 0)``.
        via_points: ``(2, 2)`` via points ``(0.5, +h)`` (left) and ``(0.5, -h)`` (right).
        task: Short task name (read by ``lerobot-eval``).
        task_description: Natural-language task description (read by ``lerobot-eval``).
    """

    metadata: dict[str, Any] = {  # noqa: RUF012  (gymnasium's convention)
        "render_modes": ["rgb_array"],
        "render_fps": round(1.0 / _DEFAULTS.dt),
    }

    def __init__(
        self,
        *,
        dt: float = _DEFAULTS.dt,
        detour: float = _DEFAULTS.detour,
        start_std: float = 0.02,
        noise_std: float = 0.0,
        goal_tolerance: float = 0.05,
        require_via: bool = False,
        via_tolerance: float = 0.15,
        max_speed: float = 5.0,
        render_mode: str | None = "rgb_array",
        render_size: int = 96,
    ) -> None:
        """Create the environment.

        Args:
            dt: Control period in seconds (positive); ``metadata["render_fps"]`` is ``1/dt``.
            detour: Lateral offset ``h`` of the via points (positive).
            start_std: Standard deviation of the start position around the origin (>= 0).
            noise_std: Standard deviation of the process noise added per step (>= 0).
            goal_tolerance: Success radius around the goal (positive).
            require_via: Also require having passed near a via point for success.
            via_tolerance: Radius around a via point that counts as passing it (positive).
            max_speed: Bound of every action component (positive); actions are clipped.
            render_mode: ``"rgb_array"`` or ``None``.
            render_size: Side of the rendered square image in pixels (even, >= 16).

        Raises:
            ValueError: If an argument is out of range.
        """
        super().__init__()
        for name, value in (
            ("dt", dt),
            ("detour", detour),
            ("goal_tolerance", goal_tolerance),
            ("via_tolerance", via_tolerance),
            ("max_speed", max_speed),
        ):
            check_float(name, value, low=0, low_open=True)
        for name, value in (("start_std", start_std), ("noise_std", noise_std)):
            check_float(name, value, low=0)
        check_bool("require_via", require_via)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        check_int("render_size", render_size, -(2**62))  # the type; the range below
        if render_size < 16 or render_size % 2:
            raise ValueError(f"render_size must be an even int >= 16, got {render_size}")
        self.dt = float(dt)
        self.detour = float(detour)
        self.start_std = float(start_std)
        self.noise_std = float(noise_std)
        self.goal_tolerance = float(goal_tolerance)
        self.require_via = bool(require_via)
        self.via_tolerance = float(via_tolerance)
        self.max_speed = float(max_speed)
        self.render_mode = render_mode
        self.render_size = int(render_size)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        self.goal = np.array([1.0, 0.0])
        self.via_points = np.array([[0.5, self.detour], [0.5, -self.detour]])
        self.task = "eioc_point_mass"
        self.task_description = (
            "move the point mass from the origin to the goal (1, 0), passing the obstacle at "
            "(0.5, 0) on either side"
        )
        self.observation_space = spaces.Dict(
            {"agent_pos": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)}
        )
        self.action_space = spaces.Box(-self.max_speed, self.max_speed, (2,), np.float32)
        self._pos: npt.NDArray[np.float64] = np.zeros(2)
        self._trail: list[npt.NDArray[np.float64]] = []
        self._via_hit: npt.NDArray[np.bool_] = np.zeros(2, dtype=bool)

    # ------------------------------------------------------------------ gymnasium API
    def _obs(self) -> _Obs:
        return {"agent_pos": self._pos.copy()}

    def _info(self) -> dict[str, Any]:
        side = 1 if self._via_hit[0] else -1 if self._via_hit[1] else 0
        return {
            "is_success": self._success(),
            "side": side,
            "distance_to_goal": float(np.linalg.norm(self._pos - self.goal)),
        }

    def _success(self) -> bool:
        at_goal = bool(np.linalg.norm(self._pos - self.goal) <= self.goal_tolerance)
        return at_goal and (not self.require_via or bool(self._via_hit.any()))

    def _update_via(self) -> None:
        dist = np.linalg.norm(self.via_points - self._pos, axis=-1)  # (2,)
        self._via_hit |= dist <= self.via_tolerance

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[_Obs, dict[str, Any]]:
        """Start an episode near the origin.

        Args:
            seed: Seed of the environment's random generator.
            options: Unused (accepted for the gymnasium API).

        Returns:
            The observation ``{"agent_pos": (2,)}`` and the info dict.
        """
        super().reset(seed=seed)
        self._pos = self.start_std * self.np_random.standard_normal(2)
        self._via_hit = np.zeros(2, dtype=bool)
        self._trail = [self._pos.copy()]
        return self._obs(), self._info()

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[_Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply a velocity for one control period: ``x' = x + dt·u (+ noise)``.

        Args:
            action: Velocity ``(2,)``; clipped to ``[-max_speed, max_speed]``.

        Returns:
            ``(observation, reward, terminated, truncated, info)``; ``truncated`` is always
            ``False`` (``gymnasium.make(..., max_episode_steps=...)`` adds the time limit).

        Raises:
            ValueError: If the action does not have shape ``(2,)`` or is not finite.
        """
        try:
            u = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"action must be a finite array of shape (2,), got {action!r}"
            ) from err
        if u.shape != (2,) or not np.isfinite(u).all():
            raise ValueError(f"action must be a finite array of shape (2,), got {u!r}")
        u = np.clip(u, -self.max_speed, self.max_speed)
        self._pos = self._pos + self.dt * u
        if self.noise_std > 0:
            self._pos = self._pos + self.noise_std * self.np_random.standard_normal(2)
        self._update_via()
        self._trail.append(self._pos.copy())
        success = self._success()
        return self._obs(), float(success), success, False, self._info()

    def render(self) -> npt.NDArray[np.uint8] | None:
        """Draw the task: via points (grey), goal (green), trail (blue) and agent (red).

        Returns:
            An RGB image ``(render_size, render_size, 3)`` (uint8), or ``None`` without a
            render mode.
        """
        if self.render_mode is None:
            return None
        size = self.render_size
        image = np.full((size, size, 3), 255, dtype=np.uint8)
        lo, hi = np.array([-0.25, -0.75]), np.array([1.25, 0.75])
        grid = (np.arange(size) + 0.5) / size
        gx = lo[0] + grid[None, :] * (hi[0] - lo[0])  # (1, S) world x of every column
        gy = hi[1] - grid[:, None] * (hi[1] - lo[1])  # (S, 1) world y of every row

        def disk(center: npt.NDArray[np.float64], radius: float) -> npt.NDArray[np.bool_]:
            return np.asarray((gx - center[0]) ** 2 + (gy - center[1]) ** 2 <= radius**2)

        image[disk(np.array([0.5, 0.0]), 0.5 * self.detour)] = (60, 60, 60)  # obstacle
        for via in self.via_points:
            image[disk(via, self.via_tolerance)] = (200, 200, 200)
        image[disk(self.goal, self.goal_tolerance)] = (0, 170, 0)
        for point in self._trail[:-1]:
            image[disk(point, 0.012)] = (40, 90, 220)
        image[disk(self._pos, 0.03)] = (220, 30, 30)
        return image


def register() -> None:
    """Register :class:`PointMassEnv` with gymnasium as :data:`GYM_ID` (idempotent)."""
    if GYM_ID not in registry:
        gym.register(id=GYM_ID, entry_point=f"{__name__}:PointMassEnv")


register()
