"""The handwriting task on the arm as a gymnasium environment (``torch_eioc/Handwriting-v0``).

:class:`HandwritingEnv` is an :class:`~torch_eioc.sim.arm_env.ArmEnv` with a pen (a tool offset)
on the :class:`~torch_eioc.sim.handwriting.Canvas`. An episode starts with the pen at the start
of the letter (the first point of the ``start_style`` template, jittered by ``pen_start_std``)
and lasts ``episode_steps`` steps; the action is joint-position targets. ``environment_state``
is the tool tip ``(3,)`` in the base frame followed by the pen's canvas coordinates ``(u, v)``
(:data:`~torch_eioc.sim.handwriting.ENV_STATE_NAMES`), exactly what
:func:`~torch_eioc.sim.handwriting.save_handwriting_dataset` records.

At the last step the written path (the pen's canvas coordinates at every step since reset) is
judged by :class:`~torch_eioc.sim.handwriting.LegibilityCheck` with the style templates and the
``legibility_threshold``: ``info`` then holds ``letter_style`` (the nearest style's name),
``letter_legible`` and ``letter_distance`` (DTW to every template, metres), and
``is_success`` is true if the letter is legible and of ``success_style`` (any style if
``None``). The reward is ``1`` on that step if it succeeds.

Pushes: the base's fixed ``intervention``, or, with ``push_magnitude`` set, a push drawn at
every reset from the env's random generator — magnitude uniform in ``push_magnitude``, first
step uniform in ``push_start``, direction ``push_direction`` (canvas ``(u, v)``) turned by an
angle uniform in ``±push_angle`` degrees — so that ``lerobot-eval`` runs randomised trials from
its seeds. An ``intervention`` in ``reset(options=...)`` overrides the episode's push; the random
push is drawn anyway, so that a seed gives the same start whatever the push (and
``push_magnitude=(0, 0)`` gives the same trials without a push).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from gymnasium.envs.registration import registry

from torch_eioc.sim.arm import Intervention, InterventionBatch
from torch_eioc.sim.arm_env import ArmEnv
from torch_eioc.sim.handwriting import (
    LETTERS,
    Canvas,
    LegibilityCheck,
    letter_template,
    style_templates,
)

__all__ = ["GYM_ID", "HandwritingEnv", "register"]

#: The gymnasium id under which :class:`HandwritingEnv` is registered.
GYM_ID = "torch_eioc/Handwriting-v0"


class HandwritingEnv(ArmEnv):
    """Write a letter on the canvas with the arm (see the module docs).

    Attributes:
        canvas: The writing plane.
        letter: The letter.
        check: The legibility check (templates and threshold).
        success_style: Index of the style that counts as success (``None``: any).
        pen_path: The pen's canvas coordinates of the episode so far, ``(t + 1, 2)``.
    """

    task_state_dim: ClassVar[int] = 2
    task_state_names: ClassVar[tuple[str, ...]] = ("pen_u", "pen_v")
    terminate_on_success: ClassVar[bool] = False

    def __init__(
        self,
        *,
        letter: str = "D",
        start_style: str | None = None,
        success_style: str | None = None,
        legibility_threshold: float = 0.015,
        episode_steps: int = 130,
        pen_start_std: float = 0.0,
        canvas: Canvas | None = None,
        push_magnitude: Sequence[float] | None = None,
        push_start: Sequence[int] = (6, 12),
        push_duration: int = 10,
        push_direction: Sequence[float] = (1.0, 0.0),
        push_angle: float = 0.0,
        dt: float = 0.05,
        tool_offset: Sequence[float] = (0.0, 0.0, 0.1),
        **kwargs: Any,
    ) -> None:
        """Create the environment.

        Args:
            letter: A key of :data:`~torch_eioc.sim.handwriting.LETTERS`.
            start_style: Style whose first point is the start (the letter's first style if
                ``None``).
            success_style: Style that counts as success, or ``None`` for any legible letter.
            legibility_threshold: DTW threshold (m) of a legible letter (positive).
            episode_steps: Steps of an episode; the letter is judged at the last one.
            pen_start_std: Standard deviation (m) of the start on the canvas (``>= 0``).
            canvas: The writing plane (:class:`~torch_eioc.sim.handwriting.Canvas` defaults).
            push_magnitude: ``(lo, hi)`` range (m) of randomised displacement pushes, or
                ``None`` to use the base's fixed ``intervention``.
            push_start: ``(lo, hi)`` range of the push's first step (inclusive).
            push_duration: Steps of a randomised push (positive).
            push_direction: Canvas direction ``(u, v)`` of a randomised push.
            push_angle: Half-range (degrees, ``>= 0``) of the random turn of the direction.
            dt: Control period (s).
            tool_offset: Pen tip in the flange frame (m).
            **kwargs: Further arguments of :class:`~torch_eioc.sim.arm_env.ArmEnv`.

        Raises:
            ValueError: If an argument is out of range.
        """
        if letter not in LETTERS:
            raise ValueError(f"letter must be one of {sorted(LETTERS)}, got {letter!r}")
        styles = LETTERS[letter]
        for name, value in (("start_style", start_style), ("success_style", success_style)):
            if value is not None and value not in styles:
                raise ValueError(f"{name} must be one of {list(styles)} or None, got {value!r}")
        if episode_steps < 2:
            raise ValueError(f"episode_steps must be at least 2, got {episode_steps}")
        if not pen_start_std >= 0:
            raise ValueError(f"pen_start_std must be non-negative, got {pen_start_std}")
        if push_magnitude is not None:
            lo, hi = (float(v) for v in push_magnitude)
            if not 0 <= lo <= hi:
                raise ValueError(
                    f"push_magnitude must be a range 0 <= lo <= hi, got {push_magnitude}"
                )
        s0, s1 = (int(v) for v in push_start)
        if not 0 <= s0 <= s1:
            raise ValueError(f"push_start must be a range 0 <= lo <= hi, got {push_start}")
        if push_duration < 1:
            raise ValueError(f"push_duration must be positive, got {push_duration}")
        direction = np.asarray(push_direction, dtype=np.float64)
        if direction.shape != (2,) or not np.linalg.norm(direction) > 0:
            raise ValueError(f"push_direction must be a non-zero (u, v), got {push_direction}")
        if not push_angle >= 0:
            raise ValueError(f"push_angle must be non-negative, got {push_angle}")
        super().__init__(dt=dt, tool_offset=tool_offset, **kwargs)
        self.canvas = Canvas() if canvas is None else canvas
        self.letter = letter
        self.check = LegibilityCheck(style_templates(letter), float(legibility_threshold))
        self.style_names = styles
        self.success_style = None if success_style is None else styles.index(success_style)
        self.start_point = letter_template(letter, start_style or styles[0], 2)[0]  # (2,)
        self.episode_steps = int(episode_steps)
        self.pen_start_std = float(pen_start_std)
        self.push_magnitude = None if push_magnitude is None else (lo, hi)
        self.push_start = (s0, s1)
        self.push_duration = int(push_duration)
        self.push_direction = direction / np.linalg.norm(direction)
        self.push_angle = float(push_angle)
        self.task = "eioc_handwriting"
        self.task_description = f'write the letter "{letter}"'
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        self._pen: list[npt.NDArray[np.float64]] = []
        self._verdict: dict[str, Any] = {}

    # ------------------------------------------------------------------ task hooks
    def _pen_uv(self) -> npt.NDArray[np.float64]:
        uvw = self.canvas.to_canvas(torch.from_numpy(self.tool_position))
        return uvw[:2].numpy()

    def task_reset(self, options: Mapping[str, Any]) -> None:
        """Draw the randomised push of the episode (unless ``options`` fixes one)."""
        self._pen = []
        self._verdict = {}
        if self.push_magnitude is None:
            return
        rng = self.np_random  # always drawn, so that a given seed gives the same start
        lo, hi = self.push_magnitude
        angle = math.radians(self.push_angle) * float(rng.uniform(-1.0, 1.0))
        c, s = math.cos(angle), math.sin(angle)
        du, dv = self.push_direction
        uv = (c * du - s * dv, s * du + c * dv)
        _, rot = self.canvas.frame()
        direction = uv[0] * rot[:, 0] + uv[1] * rot[:, 1]
        push = Intervention(
            direction=tuple(float(v) for v in direction),  # type: ignore[arg-type]
            magnitude=float(rng.uniform(lo, hi)),
            start_step=int(rng.integers(self.push_start[0], self.push_start[1] + 1)),
            duration=self.push_duration,
            kind="displacement",
        )
        if "intervention" not in options:
            self._episode_push = push
            self._push_batch = InterventionBatch.stack([push], dtype=torch.float64)

    def initial_joints(self) -> npt.NDArray[np.float64]:
        """Joints with the pen at the letter's start (jittered on the canvas), by IK from home."""
        start = self.start_point.clone()
        if self.pen_start_std > 0:
            start = start + self.pen_start_std * torch.from_numpy(self.np_random.standard_normal(2))
        target = self.canvas.to_world(start)
        q = self.arm.ik(self.arm.q_home, target, iters=400, tol=1e-8)
        return q.numpy()

    def _record_pen(self) -> npt.NDArray[np.float64]:
        """The pen now ``(2,)``, appended to :attr:`pen_path` once per step."""
        if len(self._pen) <= self.step_count:
            self._pen.append(self._pen_uv())
        return self._pen[-1]

    def task_state(self) -> npt.NDArray[np.float64]:
        """The pen's canvas coordinates ``(2,)``."""
        return self._record_pen().copy()

    @property
    def pen_path(self) -> npt.NDArray[np.float64]:
        """The pen's canvas coordinates at every step of the episode so far ``(t + 1, 2)``."""
        return np.stack(self._pen) if self._pen else np.zeros((0, 2))

    def _judge(self) -> dict[str, Any]:
        if not self._verdict and self.step_count >= self.episode_steps:
            self._record_pen()
            verdict = self.check.classify(torch.from_numpy(self.pen_path))
            style = int(verdict.style)
            self._verdict = {
                "letter_style": self.style_names[style],
                "letter_legible": bool(verdict.legible),
                "letter_distance": verdict.distance.numpy(),
                "success": bool(verdict.legible)
                and (self.success_style is None or style == self.success_style),
            }
        return self._verdict

    def is_success(self) -> bool:
        """At the last step: the letter is legible and of ``success_style``."""
        return bool(self._judge().get("success", False))

    def _info(self) -> dict[str, Any]:
        info = super()._info()
        verdict = self._judge()
        if verdict:
            info.update({k: v for k, v in verdict.items() if k != "success"})
        return info

    def step(self, action: npt.NDArray[np.float32]) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """One control step (see :meth:`ArmEnv.step`); the episode ends at ``episode_steps``.

        Args:
            action: Joint targets ``(n,)``.

        Returns:
            ``(observation, reward, terminated, truncated, info)``; ``terminated`` at the last
            step.
        """
        obs, reward, _, truncated, info = super().step(action)
        return obs, reward, self.step_count >= self.episode_steps, truncated, info

    def render_marks(self) -> list[tuple[npt.NDArray[np.float64], float, tuple[int, int, int]]]:
        """The letter's start (green)."""
        start = self.canvas.to_world(self.start_point).numpy()
        return [(start[:2], 0.01, (0, 170, 0))]


def register() -> None:
    """Register :class:`HandwritingEnv` with gymnasium as :data:`GYM_ID` (idempotent)."""
    if GYM_ID not in registry:
        gym.register(id=GYM_ID, entry_point=f"{__name__}:HandwritingEnv")


register()
