r"""LeRobot environment config of the mail-delivery task (``--env.type=eioc_mail_delivery``).

The task is :class:`~torch_eioc.sim.mail_delivery_env.MailDeliveryEnv` (gymnasium id
``torch_eioc/MailDelivery-v0``): deliver the mail via the commanded mode's area to its mailbox
in a random layout, judged at the delivery. ``observation.environment_state`` is the tool tip,
the layout, the phase and the commanded mode (25 values). A mailbox that moves mid-episode and
a simulated human who pushes towards the mailbox of another mode are set by flags, e.g. the
trials of ``recipes/mail_delivery.py``::

    lerobot-eval --policy.path=... --env.type=eioc_mail_delivery --env.robot_mode=1 \\
        --env.motor_noise=0.003 --env.move_magnitude='[0.05,0.08]'          # Table 2
    lerobot-eval --policy.path=... --env.type=eioc_mail_delivery --env.robot_mode=1 \\
        --env.human_mode=2 --env.motor_noise=0.003                           # Table 3

``--env.human_protocol=correct`` (with ``--env.impulse_size`` etc.) gives the corrective human.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.envs.configs import EnvConfig

from torch_eioc.integrations.lerobot.env_eioc import EIOCArmEnvConfig

__all__ = ["EIOCMailDeliveryEnvConfig"]


@EnvConfig.register_subclass("eioc_mail_delivery")
@dataclass
class EIOCMailDeliveryEnvConfig(EIOCArmEnvConfig):
    """The mail-delivery task for LeRobot (see the env's docs for every field's meaning).

    Attributes:
        horizon: Nominal steps of the task (the phase reaches 1 there).
        robot_mode: Commanded mode (``None``: drawn per episode).
        human_mode: The simulated human's mode (``None``: no human).
        random_human: Draw the human's mode per episode (all pairs in one run).
        move_magnitude: ``[lo, hi]`` (m) of the target mailbox's move (``[0, 0]``: none).
        move_phase: ``[lo, hi]`` of the move's first step, as a fraction of ``horizon``.
        move_duration: Steps over which the mailbox slides.
        push_phase: ``[lo, hi]`` of the push's first step, as a fraction of ``horizon``.
        push_fraction: ``[lo, hi]`` share of the horizontal distance to the human's mailbox.
        push_duration: Steps of the push.
        human_protocol: ``"guide"`` (one push) or ``"correct"`` (corrective impulses while
            the robot does not head to the human's mailbox).
        impulse_size: Displacement (m) of one corrective impulse (``> 0``).
        impulse_steps: Steps of one impulse (``>= 1``).
        reaction_steps: Steps the corrective human waits after an impulse and judges the
            heading over (``>= 1``).
        max_impulses: Largest number of impulses per episode (``>= 1``).
        min_heading_speed: Least mean tool speed (m per step) that is judged (``>= 0``).
    """

    env_module: ClassVar[str] = "torch_eioc.sim.mail_delivery_env"
    task_state_dim: ClassVar[int] = 22

    task: str | None = "MailDelivery-v0"
    fps: int = 10
    episode_length: int = 130
    horizon: int = 80
    robot_mode: int | None = None
    human_mode: int | None = None
    random_human: bool = False
    move_magnitude: list[float] = field(default_factory=lambda: [0.0, 0.0])
    move_phase: list[float] = field(default_factory=lambda: [0.65, 0.8])
    move_duration: int = 10
    push_phase: list[float] = field(default_factory=lambda: [0.74, 0.8])
    push_fraction: list[float] = field(default_factory=lambda: [0.6, 0.8])
    push_duration: int = 8
    human_protocol: str = "guide"
    impulse_size: float = 0.05
    impulse_steps: int = 2
    reaction_steps: int = 3
    max_impulses: int = 3
    min_heading_speed: float = 0.003

    def __post_init__(self) -> None:
        """Validate the fields (the human's protocol as the env does) and set the features.

        Raises:
            ValueError: If a field is out of range.
        """
        from torch_eioc.sim.mail_delivery_env import check_human_protocol

        check_human_protocol(
            self.human_protocol,
            self.impulse_size,
            self.impulse_steps,
            self.reaction_steps,
            self.max_impulses,
            self.min_heading_speed,
        )
        super().__post_init__()

    def task_gym_kwargs(self) -> dict[str, Any]:
        """The mail-delivery arguments of the environment."""
        return {
            "horizon": self.horizon,
            "robot_mode": self.robot_mode,
            "human_mode": self.human_mode,
            "random_human": self.random_human,
            "move_magnitude": tuple(self.move_magnitude),
            "move_phase": tuple(self.move_phase),
            "move_duration": self.move_duration,
            "push_phase": tuple(self.push_phase),
            "push_fraction": tuple(self.push_fraction),
            "push_duration": self.push_duration,
            "human_protocol": self.human_protocol,
            "impulse_size": self.impulse_size,
            "impulse_steps": self.impulse_steps,
            "reaction_steps": self.reaction_steps,
            "max_impulses": self.max_impulses,
            "min_heading_speed": self.min_heading_speed,
        }
