"""LeRobot environment config of the two-mode point mass (``--env.type=eioc_point_mass``).

``lerobot-eval`` builds environments through ``EnvConfig.create_envs``, which looks up
``gym_id`` in the gymnasium registry and, if absent, imports ``package_name`` (by default
``gym_<type>``). Here ``package_name`` is :mod:`torch_eioc.sim.point_mass_env`, whose import
registers :class:`~torch_eioc.sim.point_mass_env.PointMassEnv`, so no ``gym_*`` package is
needed. The observation keys ``agent_pos`` and ``environment_state`` map to
``observation.state`` and ``observation.environment_state``.

Vector environments: :meth:`EIOCPointMassEnvConfig.create_envs` runs the copies
synchronously even under LeRobot's default ``--eval.use_async_envs=true`` (logging one line
saying so), because a step takes microseconds while every asynchronous worker first imports
torch (measured: 20 episodes in 60 s synchronously, 468 s with 10 workers on a loaded 2-core
machine). ``--env.allow_async=true`` opts in to the asynchronous vector env, which works: the
copies are built with the picklable :func:`torch_eioc.sim.point_mass_env.make_env`, so the
``forkserver`` workers register the environment (with LeRobot's own closure over
``gymnasium.make`` they could not find it, and ``lerobot-eval`` hung).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

__all__ = ["EIOCPointMassEnvConfig"]


def _features() -> dict[str, Any]:
    return {
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
        "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(4,)),
    }


def _features_map() -> dict[str, str]:
    return {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}


@EnvConfig.register_subclass("eioc_point_mass")
@dataclass
class EIOCPointMassEnvConfig(EnvConfig):  # type: ignore[misc]
    """The two-mode point mass of :mod:`torch_eioc.sim.point_mass_env` for LeRobot.

    Attributes:
        task: Gymnasium task name (the id is ``torch_eioc/<task>``).
        fps: Control frequency; the integrator step is ``dt = 1 / fps``.
        episode_length: Maximum steps per episode (gymnasium's time limit).
        detour: Lateral offset ``h`` of the via points.
        start_std: Standard deviation of the start around the origin.
        noise_std: Standard deviation of the process noise per step.
        goal_tolerance: Success radius around the goal ``(1, 0)``.
        require_via: Also require having passed near a via point for success.
        via_tolerance: Radius around a via point that counts as passing it.
        max_speed: Bound of every action component.
        obstacle_radius: Radius of the obstacle around ``(0.5, 0)``; an episode whose path
            enters it fails (``None``: ``detour / 2``, the drawn disk; ``0``: no collisions).
        push_step: Step at whose end every episode's agent is pushed by ``push_displacement``
            (``None``: no push).
        push_displacement: The push ``[dx, dy]``
            (``--env.push_displacement="[0.0,-0.6]"``).
        render_size: Side of the rendered frames in pixels (``lerobot-eval`` writes videos).
        allow_async: Honour ``use_async_envs=True`` (LeRobot's default); by default the
            copies run synchronously, which is faster for this environment.
    """

    task: str | None = "TwoModePointMass-v0"
    fps: int = 20
    episode_length: int = 60
    detour: float = 0.5
    start_std: float = 0.02
    noise_std: float = 0.0
    goal_tolerance: float = 0.05
    require_via: bool = False
    via_tolerance: float = 0.15
    max_speed: float = 5.0
    obstacle_radius: float | None = None
    push_step: int | None = None
    push_displacement: tuple[float, float] = (0.0, 0.0)
    render_size: int = 96
    allow_async: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=_features)
    features_map: dict[str, str] = field(default_factory=_features_map)

    def __post_init__(self) -> None:
        """Validate the fields.

        Raises:
            ValueError: If ``fps`` or ``episode_length`` is not positive or a push field is
                invalid.
        """
        if self.fps < 1:
            raise ValueError(f"fps must be a positive int, got {self.fps}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be a positive int, got {self.episode_length}")
        if self.push_step is not None and self.push_step < 1:
            raise ValueError(f"push_step must be an int >= 1 or None, got {self.push_step}")
        if len(self.push_displacement) != 2:
            raise ValueError(
                f"push_displacement must hold 2 numbers [dx, dy], got {self.push_displacement}"
            )
        self.push_displacement = (
            float(self.push_displacement[0]),
            float(self.push_displacement[1]),
        )

    @property
    def package_name(self) -> str:
        """Module whose import registers the environment with gymnasium."""
        return "torch_eioc.sim.point_mass_env"

    @property
    def gym_id(self) -> str:
        """Gymnasium id ``torch_eioc/<task>``."""
        return f"torch_eioc/{self.task}"

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``gymnasium.make`` (the env's arguments and the time limit)."""
        return {
            "dt": 1.0 / self.fps,
            "detour": self.detour,
            "start_std": self.start_std,
            "noise_std": self.noise_std,
            "goal_tolerance": self.goal_tolerance,
            "require_via": self.require_via,
            "via_tolerance": self.via_tolerance,
            "max_speed": self.max_speed,
            "obstacle_radius": self.obstacle_radius,
            "push_step": self.push_step,
            "push_displacement": self.push_displacement,
            "render_size": self.render_size,
            "max_episode_steps": self.episode_length,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, Any]:
        """``{"eioc_point_mass": {0: VectorEnv}}`` of ``n_envs`` copies (see the module docs).

        Args:
            n_envs: Number of environments (positive).
            use_async_envs: With ``allow_async`` and ``n_envs > 1``,
                ``gymnasium.vector.AsyncVectorEnv`` (``forkserver`` workers); otherwise
                ``SyncVectorEnv`` (a request for asynchronous envs is logged and ignored).

        Returns:
            LeRobot's ``{suite: {task_id: vector env}}`` mapping.

        Raises:
            ValueError: If ``n_envs`` is not positive.
        """
        import gymnasium as gym
        from gymnasium.vector import AutoresetMode

        from torch_eioc.sim.point_mass_env import make_env

        if n_envs < 1:
            raise ValueError(f"n_envs must be a positive int, got {n_envs}")
        make_one = functools.partial(
            make_env, disable_env_checker=self.disable_env_checker, **self.gym_kwargs
        )
        fns = [make_one] * n_envs
        if use_async_envs and n_envs > 1 and not self.allow_async:
            logging.getLogger(__name__).info(
                "eioc_point_mass runs its %d copies synchronously: a step takes microseconds and "
                "each asynchronous worker would first import torch (--env.allow_async=true to "
                "use workers anyway)",
                n_envs,
            )
        if use_async_envs and n_envs > 1 and self.allow_async:
            vec: Any = gym.vector.AsyncVectorEnv(
                fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver"
            )
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}
