"""LeRobot environment config of the two-mode point mass (``--env.type=eioc_point_mass``).

``lerobot-eval`` builds environments through ``EnvConfig.create_envs``, which looks up
``gym_id`` in the gymnasium registry and, if absent, imports ``package_name`` (by default
``gym_<type>``). Here ``package_name`` is :mod:`torch_eioc.sim.point_mass_env`, whose import
registers :class:`~torch_eioc.sim.point_mass_env.PointMassEnv`, so no ``gym_*`` package is
needed. The observation key ``agent_pos`` maps to ``observation.state``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_STATE

__all__ = ["EIOCPointMassEnvConfig"]


def _features() -> dict[str, Any]:
    return {
        ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
    }


def _features_map() -> dict[str, str]:
    return {ACTION: ACTION, "agent_pos": OBS_STATE}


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
        render_size: Side of the rendered frames in pixels (``lerobot-eval`` writes videos).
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
    render_size: int = 96
    features: dict[str, PolicyFeature] = field(default_factory=_features)
    features_map: dict[str, str] = field(default_factory=_features_map)

    def __post_init__(self) -> None:
        """Validate the fields.

        Raises:
            ValueError: If ``fps`` or ``episode_length`` is not positive.
        """
        if self.fps < 1:
            raise ValueError(f"fps must be a positive int, got {self.fps}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be a positive int, got {self.episode_length}")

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
            "render_size": self.render_size,
            "max_episode_steps": self.episode_length,
        }
