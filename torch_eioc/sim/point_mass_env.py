"""A gymnasium environment for the two-mode planar point mass of :mod:`torch_eioc.sim.point_mass`.

The agent starts near the origin and must reach the goal ``(1, 0)``; the demonstrations pass
the obstacle on the left, through ``(0.5, +h)``, or on the right, through ``(0.5, -h)``. The
dynamics are the integrator of :func:`~torch_eioc.sim.point_mass.point_mass_dynamics`,
``x' = x + dt·u`` with the action ``u`` a velocity, plus optional Gaussian process noise.

Observations follow LeRobot's conventions: a dict with ``"agent_pos"`` (the position ``(2,)``,
mapped to ``observation.state`` by ``lerobot-eval``) and ``"environment_state"`` (the goal and
the obstacle centre relative to the position, ``(4,)``, see
:func:`~torch_eioc.sim.point_mass.point_mass_environment_state`; mapped to
``observation.environment_state``, which LeRobot's ACT and Diffusion policies need).

An episode terminates with success when the agent is within ``goal_tolerance`` of the goal
(and, with ``require_via=True``, has passed within ``via_tolerance`` of one of the two via
points). It terminates as a **failure** when the path enters the obstacle, the disk of radius
``obstacle_radius`` (default ``detour / 2``, the disk drawn by :meth:`PointMassEnv.render`)
around ``(0.5, 0)``: every step's segment is tested, so a fast step cannot jump through it, and
``info["collision"]`` becomes ``True``. ``info["is_success"]`` reports success and
``info["side"]`` which via point was passed (``+1`` left, ``-1`` right, ``0`` none). The reward
is sparse: ``1`` on the step that succeeds, else ``0``.

Interventions: a *push* displaces the agent by ``displacement`` at the end of step number
``step`` (counted from 1 after ``reset``), as a disturbance the policy must recover from — with
the two-mode task, a push across the obstacle's axis makes the other mode the better one. Set it
per episode with ``env.reset(options={"push": {"step": 12, "displacement": (0.0, -0.6)}})``
(``{"push": None}`` disables it) or for every episode with the constructor arguments
``push_step`` / ``push_displacement`` (``--env.push_step`` / ``--env.push_displacement`` of
``lerobot-eval``). ``info["pushed"]`` is ``True`` from the push on.

Importing this module registers the environment with gymnasium as :data:`GYM_ID` (requires
``gymnasium``, installed with LeRobot); ``gymnasium.make(GYM_ID, max_episode_steps=60)``
builds it, and :func:`make_env` does the same from any process (it is picklable, so
asynchronous vector environments can use it). The LeRobot ``EnvConfig``
(``--env.type=eioc_point_mass``) lives in :mod:`torch_eioc.integrations.lerobot.env_eioc`.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces
from gymnasium.envs.registration import registry

from torch_eioc._validation import check_bool, check_float, check_int
from torch_eioc.sim.point_mass import GOAL, OBSTACLE, PointMassConfig

__all__ = ["GYM_ID", "PointMassEnv", "make_env"]

#: The gymnasium id under which :class:`PointMassEnv` is registered.
GYM_ID = "torch_eioc/TwoModePointMass-v0"

_DEFAULTS = PointMassConfig()
_Obs = dict[str, Any]  # {"agent_pos": float64 (2,), "environment_state": float64 (4,)}


class PointMassEnv(gym.Env[_Obs, npt.NDArray[np.float32]]):
    """The two-mode point-mass task as a gymnasium environment.

    Attributes:
        goal: ``(2,)`` goal position ``(1, 0)``.
        obstacle: ``(2,)`` centre of the obstacle ``(0.5, 0)``.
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
        obstacle_radius: float | None = None,
        push_step: int | None = None,
        push_displacement: tuple[float, float] = (0.0, 0.0),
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
            obstacle_radius: Radius of the obstacle around ``(0.5, 0)`` (>= 0; ``0`` disables
                collisions); default ``detour / 2``.
            push_step: Default push of every episode: the step (>= 1) at whose end the agent
                is displaced by ``push_displacement``; ``None`` for no push. ``reset``'s
                ``options={"push": ...}`` overrides it for one episode.
            push_displacement: Default push displacement ``(dx, dy)`` (finite).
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
        radius = 0.5 * float(detour) if obstacle_radius is None else float(obstacle_radius)
        if not radius >= 0:
            raise ValueError(f"obstacle_radius must be non-negative or None, got {obstacle_radius}")
        self._default_push = self._check_push(
            None if push_step is None else {"step": push_step, "displacement": push_displacement},
            "push_step / push_displacement",
        )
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
        self.obstacle_radius = radius
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        self.goal = np.array(GOAL)
        self.obstacle = np.array(OBSTACLE)
        self.via_points = np.array([[0.5, self.detour], [0.5, -self.detour]])
        self.task = "eioc_point_mass"
        self.task_description = (
            "move the point mass from the origin to the goal (1, 0), passing the obstacle at "
            "(0.5, 0) on either side without touching it"
        )
        self.observation_space = spaces.Dict(
            {
                "agent_pos": spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64),
                "environment_state": spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64),
            }
        )
        self.action_space = spaces.Box(-self.max_speed, self.max_speed, (2,), np.float32)
        self._pos: npt.NDArray[np.float64] = np.zeros(2)
        self._trail: list[npt.NDArray[np.float64]] = []
        self._via_hit: npt.NDArray[np.bool_] = np.zeros(2, dtype=bool)
        self._collided = False
        self._steps = 0
        self._push = self._default_push
        self._pushed = False

    @staticmethod
    def _check_push(push: Any, name: str) -> tuple[int, npt.NDArray[np.float64]] | None:
        """``(step, displacement)`` of a push spec ``{"step": k, "displacement": (dx, dy)}``."""
        if push is None:
            return None
        if not isinstance(push, dict) or set(push) != {"step", "displacement"}:
            raise ValueError(
                f"{name} must be None or a dict with the keys 'step' and 'displacement', "
                f"got {push!r}"
            )
        step = push["step"]
        if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 1:
            raise ValueError(f"{name}: the push step must be an int >= 1, got {step!r}")
        disp = np.asarray(push["displacement"], dtype=np.float64)
        if disp.shape != (2,) or not np.isfinite(disp).all():
            raise ValueError(
                f"{name}: the push displacement must be 2 finite numbers (dx, dy), got "
                f"{push['displacement']!r}"
            )
        return int(step), disp

    # ------------------------------------------------------------------ gymnasium API
    def _obs(self) -> _Obs:
        return {
            "agent_pos": self._pos.copy(),
            "environment_state": np.concatenate([self.goal - self._pos, self.obstacle - self._pos]),
        }

    def _info(self) -> dict[str, Any]:
        side = 1 if self._via_hit[0] else -1 if self._via_hit[1] else 0
        return {
            "is_success": self._success(),
            "side": side,
            "collision": self._collided,
            "pushed": self._pushed,
            "distance_to_goal": float(np.linalg.norm(self._pos - self.goal)),
        }

    def _success(self) -> bool:
        if self._collided:
            return False
        at_goal = bool(np.linalg.norm(self._pos - self.goal) <= self.goal_tolerance)
        return at_goal and (not self.require_via or bool(self._via_hit.any()))

    def _hits_obstacle(self, start: npt.NDArray[np.float64], end: npt.NDArray[np.float64]) -> bool:
        """Whether the segment ``start → end`` comes within ``obstacle_radius`` of the centre."""
        if self.obstacle_radius == 0:
            return False
        seg = end - start
        length2 = float(seg @ seg)
        s = 0.0 if length2 == 0 else float(np.clip((self.obstacle - start) @ seg / length2, 0, 1))
        closest = start + s * seg
        return bool(np.linalg.norm(closest - self.obstacle) < self.obstacle_radius)

    def _update_via(self) -> None:
        dist = np.linalg.norm(self.via_points - self._pos, axis=-1)  # (2,)
        self._via_hit |= dist <= self.via_tolerance

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[_Obs, dict[str, Any]]:
        """Start an episode near the origin.

        Args:
            seed: Seed of the environment's random generator.
            options: ``{"push": {"step": k, "displacement": (dx, dy)}}`` displaces the agent at
                the end of step ``k`` of this episode (``{"push": None}``: no push); without
                the key the constructor's default push applies. Other keys are ignored.

        Returns:
            The observation ``{"agent_pos": (2,), "environment_state": (4,)}`` and the info
            dict.

        Raises:
            ValueError: If ``options["push"]`` is malformed.
        """
        super().reset(seed=seed)
        if options is not None and "push" in options:
            self._push = self._check_push(options["push"], "options['push']")
        else:
            self._push = self._default_push
        self._pos = self.start_std * self.np_random.standard_normal(2)
        self._via_hit = np.zeros(2, dtype=bool)
        self._collided = False
        self._steps = 0
        self._pushed = False
        self._trail = [self._pos.copy()]
        return self._obs(), self._info()

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[_Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply a velocity for one control period: ``x' = x + dt·u (+ noise) (+ push)``.

        The episode terminates on success or when the step's segment enters the obstacle
        (a failure, ``info["collision"] = True``).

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
        start = self._pos
        self._pos = self._pos + self.dt * u
        if self.noise_std > 0:
            self._pos = self._pos + self.noise_std * self.np_random.standard_normal(2)
        self._steps += 1
        if self._push is not None and self._steps == self._push[0]:
            self._pos = self._pos + self._push[1]
            self._pushed = True
        self._collided = self._collided or self._hits_obstacle(start, self._pos)
        self._update_via()
        self._trail.append(self._pos.copy())
        success = self._success()
        return self._obs(), float(success), success or self._collided, False, self._info()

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

        image[disk(self.obstacle, self.obstacle_radius)] = (60, 60, 60)  # obstacle
        for via in self.via_points:
            image[disk(via, self.via_tolerance)] = (200, 200, 200)
        image[disk(self.goal, self.goal_tolerance)] = (0, 170, 0)
        for point in self._trail[:-1]:
            image[disk(point, 0.012)] = (40, 90, 220)
        image[disk(self._pos, 0.03)] = (220, 30, 30)
        return image


def make_env(**kwargs: Any) -> gym.Env[_Obs, npt.NDArray[np.float32]]:
    """``gymnasium.make(GYM_ID, **kwargs)``, usable in a fresh process.

    A module-level function (so ``functools.partial(make_env, ...)`` pickles by reference): a
    worker of ``gymnasium.vector.AsyncVectorEnv`` that unpickles it imports this module, which
    registers :data:`GYM_ID` there too.

    Args:
        **kwargs: Arguments of ``gymnasium.make`` (``max_episode_steps``,
            ``disable_env_checker``) and of :class:`PointMassEnv`.

    Returns:
        The environment, wrapped by ``gymnasium.make``.
    """
    register()
    return gym.make(GYM_ID, **kwargs)


def register() -> None:
    """Register :class:`PointMassEnv` with gymnasium as :data:`GYM_ID` (idempotent)."""
    if GYM_ID not in registry:
        gym.register(id=GYM_ID, entry_point=f"{__name__}:PointMassEnv")


register()
