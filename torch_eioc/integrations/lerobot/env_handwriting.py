r"""LeRobot environment config of the handwriting task (``--env.type=eioc_handwriting``).

The task is :class:`~torch_eioc.sim.handwriting_env.HandwritingEnv` (gymnasium id
``torch_eioc/Handwriting-v0``): write a letter on the canvas with the arm's pen, judged at the
last step by DTW to the style templates. Every push field of the arm base
(``--env.intervention_*``) works; ``--env.push_magnitude=[lo,hi]`` instead draws a randomised
push per episode from ``lerobot-eval``'s seeds (see the env's docs), e.g. the adaptation trials of
``recipes/handwriting.py``::

    lerobot-eval --policy.path=... --env.type=eioc_handwriting \\
        --env.success_style=bowl-first --env.legibility_threshold=0.015 \\
        --env.push_magnitude='[0.015,0.03]' --env.push_start='[6,12]' --env.push_angle=15
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.envs.configs import EnvConfig

from torch_eioc.integrations.lerobot.env_eioc import EIOCArmEnvConfig

__all__ = ["EIOCHandwritingEnvConfig"]


@EnvConfig.register_subclass("eioc_handwriting")
@dataclass
class EIOCHandwritingEnvConfig(EIOCArmEnvConfig):
    """The handwriting task for LeRobot (``environment_state`` = tool tip + pen ``(u, v)``).

    Attributes:
        letter: The letter (``"D"``, ``"O"`` or ``"U"``).
        start_style: Style whose first point is the start (the letter's first if ``None``).
        success_style: Style that counts as success (``None``: any legible letter).
        legibility_threshold: DTW threshold (m) of a legible letter.
        pen_start_std: Standard deviation (m) of the start on the canvas.
        push_magnitude: ``[lo, hi]`` range (m) of a randomised push per episode, or ``None``
            for the fixed ``--env.intervention_*`` push.
        push_start: ``[lo, hi]`` range of the randomised push's first step.
        push_duration: Steps of the randomised push.
        push_direction: Canvas direction ``[u, v]`` of the randomised push.
        push_angle: Half-range (degrees) of the random turn of its direction.
    """

    env_module: ClassVar[str] = "torch_eioc.sim.handwriting_env"
    task_state_dim: ClassVar[int] = 2

    task: str | None = "Handwriting-v0"
    fps: int = 20
    episode_length: int = 130
    tool_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.1])
    letter: str = "D"
    start_style: str | None = None
    success_style: str | None = None
    legibility_threshold: float = 0.015
    pen_start_std: float = 0.001
    push_magnitude: list[float] | None = None
    push_start: list[int] = field(default_factory=lambda: [6, 12])
    push_duration: int = 10
    push_direction: list[float] = field(default_factory=lambda: [1.0, 0.0])
    push_angle: float = 0.0

    def task_gym_kwargs(self) -> dict[str, Any]:
        """The handwriting arguments (the episode ends at ``episode_length``)."""
        return {
            "letter": self.letter,
            "start_style": self.start_style,
            "success_style": self.success_style,
            "legibility_threshold": self.legibility_threshold,
            "episode_steps": self.episode_length,
            "pen_start_std": self.pen_start_std,
            "push_magnitude": None if self.push_magnitude is None else tuple(self.push_magnitude),
            "push_start": tuple(self.push_start),
            "push_duration": self.push_duration,
            "push_direction": tuple(self.push_direction),
            "push_angle": self.push_angle,
        }
