"""LeRobot environment configs: the point mass (``eioc_point_mass``) and the arm tasks.

``lerobot-eval`` builds environments through ``EnvConfig.create_envs``, which looks up
``gym_id`` in the gymnasium registry and, if absent, imports ``package_name`` (by default
``gym_<type>``). Here ``package_name`` is the module whose import registers the environment
(:mod:`torch_eioc.sim.point_mass_env`, :mod:`torch_eioc.sim.arm_env`, ...), so no ``gym_*``
package is needed. The observation key ``agent_pos`` maps to ``observation.state`` and
``environment_state`` to ``observation.environment_state``.

Point-mass vector environments: :meth:`EIOCPointMassEnvConfig.create_envs` runs the copies
synchronously even under LeRobot's default ``--eval.use_async_envs=true`` (logging one line
saying so), because a step takes microseconds while every asynchronous worker first imports
torch (measured: 20 episodes in 60 s synchronously, 468 s with 10 workers on a loaded 2-core
machine). ``--env.async_envs=true`` opts in to the asynchronous vector env, which works: the
copies are built with the picklable :func:`torch_eioc.sim.point_mass_env.make_env`, so the
``forkserver`` workers register the environment (with LeRobot's own closure over
``gymnasium.make`` they could not find it, and ``lerobot-eval`` hung).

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

import functools
import logging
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
        async_envs: Honour ``use_async_envs=True`` (LeRobot's default); by default the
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
    async_envs: bool = False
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
            use_async_envs: With ``async_envs`` and ``n_envs > 1``,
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
        if use_async_envs and n_envs > 1 and not self.async_envs:
            logging.getLogger(__name__).info(
                "eioc_point_mass runs its %d copies synchronously: a step takes microseconds and "
                "each asynchronous worker would first import torch (--env.async_envs=true to "
                "use workers anyway)",
                n_envs,
            )
        if use_async_envs and n_envs > 1 and self.async_envs:
            vec: Any = gym.vector.AsyncVectorEnv(
                fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver"
            )
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}


_INTERVENTION_KINDS = ("displacement", "force")


@dataclass
class EIOCArmEnvConfig(EnvConfig):  # type: ignore[misc]
    """Shared fields of the arm tasks of :mod:`torch_eioc.sim.arm_env` (not a type itself).

    ``features`` are set from the arm (7 joints) and ``task_state_dim``: ``agent_pos`` (the
    joints, ``observation.state``), ``environment_state`` (tool tip + task extras,
    ``observation.environment_state``) and ``action`` (joint targets).

    ``create_envs`` builds a ``SyncVectorEnv`` unless ``async_envs`` is set: the arm steps in
    about a millisecond, so the worker processes of ``AsyncVectorEnv`` (LeRobot's default for
    ``--eval.batch_size`` above 1) cost more than they save; each forkserver worker re-imports
    torch and pytorch-kinematics (two workers took 25 s to start and step on the 2-core CI
    machine, where 10 synchronous steps take about 30 ms). ``--env.async_envs=true`` honours
    ``--eval.use_async_envs`` (the arm env works in ``AsyncVectorEnv``).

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
        async_envs: Let ``--eval.use_async_envs`` choose ``AsyncVectorEnv`` (default: always
            synchronous).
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
    async_envs: bool = False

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
        """``{type: {0: VectorEnv}}`` of ``n_envs`` environments (see the class docs).

        Args:
            n_envs: Number of environments.
            use_async_envs: ``AsyncVectorEnv`` if ``async_envs`` is set, else ignored.

        Returns:
            LeRobot's ``{suite: {task_id: VectorEnv}}`` mapping.
        """
        use_async = bool(use_async_envs and self.async_envs)
        return super().create_envs(n_envs, use_async_envs=use_async)  # type: ignore[no-any-return]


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
