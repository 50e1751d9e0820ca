"""LeRobot environment configs: the point mass (``eioc_point_mass``) and the arm tasks.

``lerobot-eval`` builds environments through ``EnvConfig.create_envs``, which looks up
``gym_id`` in the gymnasium registry and, if absent, imports ``package_name`` (by default
``gym_<type>``). Here ``package_name`` is the module whose import registers the environment
(:mod:`torch_eioc.sim.point_mass_env`, :mod:`torch_eioc.sim.arm_env`, ...), so no ``gym_*``
package is needed. The observation key ``agent_pos`` maps to ``observation.state`` and
``environment_state`` to ``observation.environment_state``.

Arm tasks share :class:`EIOCArmEnvConfig` (arm, servo, motor noise and the human push as
``--env.intervention_*`` flags); a task registers its own type in a few lines::

    @EnvConfig.register_subclass("eioc_handwriting")
    @dataclass
    class EIOCHandwritingEnvConfig(EIOCArmEnvConfig):
        task: str | None = "Handwriting-v0"          # gym id torch_eioc/Handwriting-v0
        env_module: ClassVar[str] = "torch_eioc.sim.handwriting_env"  # registers it
        task_state_dim: ClassVar[int] = 2            # extras after the tool tip
        letter: str = "D"                            # task fields ...

        def task_gym_kwargs(self) -> dict[str, Any]:
            return {"letter": self.letter}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

__all__ = ["EIOCArmEnvConfig", "EIOCArmReachEnvConfig", "EIOCPointMassEnvConfig"]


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


_INTERVENTION_KINDS = ("displacement", "force")


@dataclass
class EIOCArmEnvConfig(EnvConfig):  # type: ignore[misc]
    """Shared fields of the arm tasks of :mod:`torch_eioc.sim.arm_env` (not a type itself).

    ``features`` are set from the arm (7 joints) and ``task_state_dim``: ``agent_pos`` (the
    joints, ``observation.state``), ``environment_state`` (tool tip + task extras,
    ``observation.environment_state``) and ``action`` (joint targets).

    ``create_envs`` always builds a ``SyncVectorEnv``: the arm steps in about a millisecond,
    so the worker processes of ``AsyncVectorEnv`` (LeRobot's default for ``--eval.batch_size``
    above 1) cost more than they save, and a forkserver worker must re-import torch and
    pytorch-kinematics (seconds each); the point-mass env was also seen to hang there.

    Attributes:
        task: Gymnasium task name (the id is ``torch_eioc/<task>``).
        fps: Control frequency; the arm's period is ``dt = 1 / fps``.
        episode_length: Maximum steps per episode (gymnasium's time limit).
        arm: ``"iiwa7"`` or ``"panda"``.
        tool_offset: Tool-tip position in the flange frame (m).
        servo_tau: Joint-servo time constant (s, ``0``: ideal position servo).
        motor_noise: Motor-noise standard deviation per step (rad).
        start_std: Standard deviation of the start joints (rad).
        intervention_kind: ``"displacement"`` (metres) or ``"force"`` (newtons).
        intervention_direction: Push direction ``[x, y, z]`` in the base frame.
        intervention_magnitude: Push size (``0``: no push).
        intervention_start_step: First step of the push.
        intervention_duration: Number of steps of the push.
        intervention_stiffness: Impedance stiffness of a force push (N/m).
        intervention_damping: Impedance damping of a force push (N s/m).
        render_size: Side of the rendered frames in pixels (``lerobot-eval`` writes videos).
        env_module: Module whose import registers the task's gymnasium id (class attribute).
        task_state_dim: Number of task extras after the tool tip (class attribute).
        n_joints: Number of joints of the arms (class attribute).
    """

    env_module: ClassVar[str] = "torch_eioc.sim.arm_env"
    task_state_dim: ClassVar[int] = 0
    n_joints: ClassVar[int] = 7

    task: str | None = None
    fps: int = 100
    episode_length: int = 300
    arm: str = "iiwa7"
    tool_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    servo_tau: float = 0.0
    motor_noise: float = 0.0
    start_std: float = 0.0
    intervention_kind: str = "displacement"
    intervention_direction: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    intervention_magnitude: float = 0.0
    intervention_start_step: int = 0
    intervention_duration: int = 0
    intervention_stiffness: float = 500.0
    intervention_damping: float = 50.0
    render_size: int = 96

    def __post_init__(self) -> None:
        """Validate the fields and set ``features`` / ``features_map``.

        Raises:
            ValueError: If a field is out of range (the push is validated by
                :class:`~torch_eioc.sim.arm.Intervention`).
        """
        from torch_eioc.sim.arm import ARM_ASSETS

        if self.fps < 1:
            raise ValueError(f"fps must be a positive int, got {self.fps}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be a positive int, got {self.episode_length}")
        if self.arm not in ARM_ASSETS:
            raise ValueError(f"arm must be one of {sorted(ARM_ASSETS)}, got {self.arm!r}")
        if len(self.tool_offset) != 3:
            raise ValueError(f"tool_offset must hold 3 floats, got {self.tool_offset}")
        self.intervention()  # validates the push fields
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(self.n_joints,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(self.n_joints,)),
            "environment_state": PolicyFeature(
                type=FeatureType.ENV, shape=(3 + self.task_state_dim,)
            ),
        }
        self.features_map = {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }

    def intervention(self) -> Any:
        """The push of the ``--env.intervention_*`` fields.

        Returns:
            A :class:`~torch_eioc.sim.arm.Intervention`.

        Raises:
            ValueError: If a push field is out of range.
        """
        from torch_eioc.sim.arm import Intervention

        return Intervention(
            direction=tuple(float(v) for v in self.intervention_direction),  # type: ignore[arg-type]
            magnitude=float(self.intervention_magnitude),
            start_step=int(self.intervention_start_step),
            duration=int(self.intervention_duration),
            kind=self.intervention_kind,
            stiffness=float(self.intervention_stiffness),
            damping=float(self.intervention_damping),
        )

    @property
    def package_name(self) -> str:
        """Module whose import registers the environment with gymnasium."""
        return self.env_module

    @property
    def gym_id(self) -> str:
        """Gymnasium id ``torch_eioc/<task>``."""
        return f"torch_eioc/{self.task}"

    def task_gym_kwargs(self) -> dict[str, Any]:
        """The task's own keyword arguments of ``gymnasium.make`` (override)."""
        return {}

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``gymnasium.make`` (the env's arguments and the time limit)."""
        return {
            "arm": self.arm,
            "dt": 1.0 / self.fps,
            "tool_offset": tuple(float(v) for v in self.tool_offset),
            "servo_tau": self.servo_tau,
            "motor_noise": self.motor_noise,
            "start_std": self.start_std,
            "intervention": self.intervention().to_dict(),
            "render_size": self.render_size,
            "max_episode_steps": self.episode_length,
            **self.task_gym_kwargs(),
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """``{type: {0: SyncVectorEnv}}`` of ``n_envs`` environments (always synchronous).

        Args:
            n_envs: Number of environments.
            use_async_envs: Ignored (see the class docs).

        Returns:
            LeRobot's ``{suite: {task_id: VectorEnv}}`` mapping.
        """
        return super().create_envs(n_envs, use_async_envs=False)  # type: ignore[no-any-return]


@EnvConfig.register_subclass("eioc_arm_reach")
@dataclass
class EIOCArmReachEnvConfig(EIOCArmEnvConfig):
    """The reaching task :class:`~torch_eioc.sim.arm_env.ArmReachEnv` for LeRobot.

    Attributes:
        goal_range: Half-width of the goal box around the home tool position (m).
        goal_tolerance: Success radius (m).
    """

    task_state_dim: ClassVar[int] = 3

    task: str | None = "ArmReach-v0"
    episode_length: int = 200
    goal_range: float = 0.1
    goal_tolerance: float = 0.01

    def task_gym_kwargs(self) -> dict[str, Any]:
        """``goal_range`` and ``goal_tolerance``."""
        return {"goal_range": self.goal_range, "goal_tolerance": self.goal_tolerance}
