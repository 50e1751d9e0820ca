"""The mail-delivery task as a gymnasium environment (``torch_eioc/MailDelivery-v0``).

:class:`MailDeliveryEnv` is an :class:`~torch_eioc.sim.arm_env.ArmEnv`: the action is a
joint-position target, tracked by the arm's servo (with its motor noise). Every reset draws,
from the environment's random generator and in this order whatever the options, a layout
(:func:`~torch_eioc.sim.mail_delivery.sample_layouts`), the robot's commanded mode (used if
``robot_mode`` is ``None``), the human's mode (used if ``random_human``), a mailbox move and a
human push, so that a seed fixes the trial
and ``lerobot-eval``'s seeds give paired randomised trials. ``environment_state`` is
``[tool (3), layout (18), phase (1), commanded mode one-hot (3)]``
(:data:`~torch_eioc.sim.mail_delivery.ENV_STATE_NAMES`), what the demonstrations record; the
phase is ``min(t / horizon, 1)`` after ``t`` steps.

* **Mailbox moved on the fly** (``move_magnitude = (lo, hi)`` with ``hi > 0``): from a step
  drawn uniformly from ``move_phase · horizon``, the target mailbox of the commanded mode slides
  (minimum jerk, over ``move_duration`` steps) by a distance uniform in ``move_magnitude`` in a
  random horizontal direction that keeps it at least ``min_separation`` from the other
  landmarks (the first of 16 evenly spaced directions from a random one that does; the
  farthest one if none does). The observation shows where it is at every step.
* **Simulated human** (``human_mode`` set): at a step drawn from ``push_phase · horizon``, the
  human guides the tool (a displacement :class:`~torch_eioc.sim.arm.Intervention`, the robot's
  command overridden) horizontally towards the human's target mailbox, by a fraction drawn
  from ``push_fraction`` of the horizontal distance, over ``push_duration`` steps. The
  direction is taken from the tool at the push's first step (``human_protocol="guide"``, the
  default).
* **Corrective human** (``human_protocol="correct"``, our reading of Table 3's protocol: the
  human "intervenes by physically moving the robot motion if he/she thinks that the robot is
  not following the correct task mode", with "an impulsive correction", Fig. 22): from the
  same drawn step, once the tool has visited a via area and left both via regions, the human
  watches the tool. Whenever it has moved at least
  ``min_heading_speed`` m per step over the last ``reaction_steps`` steps and that horizontal
  motion points closer (in angle) to another mailbox than to the human's, the human gives an
  impulse: a displacement of ``impulse_size`` m horizontally towards the human's mailbox over
  ``impulse_steps`` steps. The human then waits ``reaction_steps`` steps before judging again,
  at most ``max_impulses`` times per episode; a robot heading to the human's mailbox is left
  alone (the human releases). ``info["push_end"]`` is the step after the last pushed one.

The episode terminates at the delivery — the first mailbox region the tool enters after the
mail's (:func:`~torch_eioc.sim.mail_delivery.advance_route`) — and ``is_success`` is true if
the route is the expected mode's: the human's if compatible with the robot's (equal, or modes
1 and 2, which share the orange area), else the robot's own
(:func:`~torch_eioc.sim.mail_delivery.expected_mode`). ``info`` adds ``layout`` ``(6, 3)``,
``robot_mode``, ``human_mode`` (``-1``: none), ``expected_mode``, ``picked``, ``via``
(cyan/orange visited), ``delivered`` (``-1``: not yet), ``moved_step`` (``-1``: no move) and
``push_step`` (``-1``: no push). ``reset(options=...)`` accepts ``layout``, ``robot_mode`` and
``human_mode`` (``None`` for none) besides the base's ``intervention`` and ``q0``.

Importing this module registers the environment as :data:`GYM_ID`; the LeRobot config is
``--env.type=eioc_mail_delivery``
(:class:`~torch_eioc.integrations.lerobot.env_mail_delivery.EIOCMailDeliveryEnvConfig`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from gymnasium.envs.registration import registry

from torch_eioc.sim.arm import Intervention, InterventionBatch
from torch_eioc.sim.arm_env import ArmEnv
from torch_eioc.sim.mail_delivery import (
    ENV_STATE_NAMES,
    MODE_ROUTES,
    N_LANDMARKS,
    N_MODES,
    LayoutRanges,
    Regions,
    advance_route,
    expected_mode,
    initial_route,
    min_separation,
    route_success,
    sample_layouts,
)

__all__ = ["GYM_ID", "MailDeliveryEnv", "register"]

#: The gymnasium id under which :class:`MailDeliveryEnv` is registered.
GYM_ID = "torch_eioc/MailDelivery-v0"

_F64 = torch.float64
_PROTOCOLS = ("guide", "correct")
_COLOURS = (
    (150, 110, 60),
    (0, 190, 200),
    (250, 150, 0),
    (40, 40, 160),
    (150, 40, 150),
    (40, 140, 40),
)


def _range(name: str, value: Sequence[float], lo: float, hi: float) -> tuple[float, float]:
    a, b = (float(v) for v in value)
    if not lo <= a <= b <= hi:
        raise ValueError(f"{name} must be a range {lo} <= lo <= hi <= {hi}, got {tuple(value)}")
    return a, b


def _mode(name: str, value: object, allow_none: bool) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an int in [0, {N_MODES}) or None, got {value!r}")
    if not 0 <= int(value) < N_MODES:
        raise ValueError(f"{name} must be in [0, {N_MODES}), got {value}")
    return int(value)


class MailDeliveryEnv(ArmEnv):
    """Deliver the mail via the right area to the right mailbox (see the module docs).

    Attributes:
        layout: Current landmark positions ``(6, 3)`` (a moved mailbox where it is now).
        robot_mode: The commanded mode of the episode.
        human_mode: The human's mode (``None``: no human).
        horizon: Nominal steps of the task (the phase reaches 1 there).
    """

    task_state_dim: ClassVar[int] = len(ENV_STATE_NAMES) - 3
    task_state_names: ClassVar[tuple[str, ...]] = ENV_STATE_NAMES[3:]
    terminate_on_success: ClassVar[bool] = False

    def __init__(
        self,
        *,
        horizon: int = 80,
        robot_mode: int | None = None,
        human_mode: int | None = None,
        random_human: bool = False,
        ranges: LayoutRanges | None = None,
        regions: Regions | None = None,
        move_magnitude: Sequence[float] = (0.0, 0.0),
        move_phase: Sequence[float] = (0.65, 0.8),
        push_phase: Sequence[float] = (0.74, 0.8),
        push_fraction: Sequence[float] = (0.6, 0.8),
        push_duration: int = 8,
        move_duration: int = 10,
        human_protocol: str = "guide",
        impulse_size: float = 0.05,
        impulse_steps: int = 2,
        reaction_steps: int = 3,
        max_impulses: int = 3,
        min_heading_speed: float = 0.003,
        dt: float = 0.1,
        **kwargs: Any,
    ) -> None:
        """Create the environment.

        Args:
            horizon: Nominal task steps ``T`` (the demonstrations' length, ``>= 1``).
            robot_mode: Commanded mode in ``[0, 3)``, or ``None`` to draw one per episode.
            human_mode: Human's mode in ``[0, 3)``, or ``None`` for no human.
            random_human: Draw the human's mode per episode (uniform; overrides
                ``human_mode``), e.g. for all (robot, human) pairs in one ``lerobot-eval`` run.
            ranges: Layout boxes and separation (defaults if ``None``).
            regions: Visit radii (defaults if ``None``).
            move_magnitude: Range (m) of the mailbox jump; ``(0, 0)`` for none.
            move_phase: Range of the jump's step as a fraction of ``horizon``.
            push_phase: Range of the push's first step as a fraction of ``horizon``.
            push_fraction: Range of the push's share of the horizontal distance to the
                human's mailbox, in ``[0, 1]``.
            push_duration: Steps of the push (``>= 1``).
            move_duration: Steps over which the mailbox slides to its new place (``>= 1``;
                ``1``: a jump), along a minimum-jerk profile.
            human_protocol: ``"guide"`` (one push of ``push_fraction`` over
                ``push_duration`` steps) or ``"correct"`` (impulses while the robot does not
                head to the human's mailbox, see the module docs).
            impulse_size: Displacement (m) of one corrective impulse (``> 0``).
            impulse_steps: Steps of one impulse (``>= 1``).
            reaction_steps: Steps the corrective human waits after an impulse, and over which
                the robot's heading is judged (``>= 1``).
            max_impulses: Largest number of impulses per episode (``>= 1``).
            min_heading_speed: Least mean tool speed (m per step) at which the corrective
                human judges the heading (``>= 0``).
            dt: Control period (s).
            **kwargs: Further arguments of :class:`~torch_eioc.sim.arm_env.ArmEnv`.

        Raises:
            ValueError: If an argument is out of range.
        """
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        self.robot_mode_option = _mode("robot_mode", robot_mode, True)
        self.human_mode_option = _mode("human_mode", human_mode, True)
        self.random_human = bool(random_human)
        self.move_magnitude = _range("move_magnitude", move_magnitude, 0.0, math.inf)
        self.move_phase = _range("move_phase", move_phase, 0.0, math.inf)
        self.push_phase = _range("push_phase", push_phase, 0.0, math.inf)
        self.push_fraction = _range("push_fraction", push_fraction, 0.0, 1.0)
        if human_protocol not in _PROTOCOLS:
            raise ValueError(f"human_protocol must be one of {_PROTOCOLS}, got {human_protocol!r}")
        for name, value in (
            ("push_duration", push_duration),
            ("move_duration", move_duration),
            ("impulse_steps", impulse_steps),
            ("reaction_steps", reaction_steps),
            ("max_impulses", max_impulses),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not (math.isfinite(impulse_size) and impulse_size > 0):
            raise ValueError(f"impulse_size must be a positive float, got {impulse_size!r}")
        if not (math.isfinite(min_heading_speed) and min_heading_speed >= 0):
            raise ValueError(f"min_heading_speed must be a float >= 0, got {min_heading_speed!r}")
        self.human_protocol = human_protocol
        self.impulse_size = float(impulse_size)
        self.impulse_steps = impulse_steps
        self.reaction_steps = reaction_steps
        self.max_impulses = max_impulses
        self.min_heading_speed = float(min_heading_speed)
        super().__init__(dt=dt, **kwargs)
        self.horizon = horizon
        self.push_duration = push_duration
        self.move_duration = move_duration
        self.ranges = LayoutRanges() if ranges is None else ranges
        self.regions = Regions() if regions is None else regions
        self.task = "eioc_mail_delivery"
        self.task_description = "deliver the mail via the right area to the right mailbox"
        self.layout = np.zeros((N_LANDMARKS, 3))
        self.robot_mode = 0
        self.human_mode: int | None = None
        self._route = initial_route(1)
        # first step, box, old and new position
        self._move: tuple[int, int, npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None
        self._moved_step = -1
        self._push_plan: tuple[int, float] | None = None  # first step, fraction
        self._push_step = -1
        self._push_end = -1
        self._impulses = 0
        self._next_judge = 0

    # ------------------------------------------------------------------ task hooks
    def task_option_keys(self) -> tuple[str, ...]:
        """``("layout", "robot_mode", "human_mode")``."""
        return ("layout", "robot_mode", "human_mode")

    def _draw_move(
        self, layout: npt.NDArray[np.float64], box: int, gen: torch.Generator
    ) -> tuple[int, int, npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        lo, hi = self.move_magnitude
        u = torch.rand(3, generator=gen, dtype=_F64).numpy()
        m0, m1 = self.move_phase
        step = round(self.horizon * (m0 + float(u[0]) * (m1 - m0)))
        distance = lo + u[1] * (hi - lo)
        angles = 2 * math.pi * (u[2] + np.arange(16) / 16)
        cand = np.repeat(layout[None], 16, axis=0)  # (16, 6, 3)
        cand[:, box, 0] += distance * np.cos(angles)
        cand[:, box, 1] += distance * np.sin(angles)
        sep = min_separation(torch.from_numpy(cand)).numpy()  # (16,)
        ok = np.nonzero(sep >= self.ranges.min_separation)[0]
        pick = int(ok[0]) if ok.size else int(sep.argmax())
        return step, box, layout[box].copy(), cand[pick, box].copy()

    def task_reset(self, options: Mapping[str, Any]) -> None:
        """Draw the layout, the mode, the mailbox move and the push (see the module docs)."""
        gen = torch.Generator().manual_seed(int(self.np_random.integers(2**62)))
        layout = sample_layouts(1, ranges=self.ranges, generator=gen)[0].numpy()
        drawn_mode, drawn_human = (int(v) for v in torch.randint(N_MODES, (2,), generator=gen))
        push_u = torch.rand(2, generator=gen, dtype=_F64).numpy()
        if "layout" in options:
            layout = np.asarray(options["layout"], dtype=np.float64)
            if layout.shape != (N_LANDMARKS, 3) or not np.isfinite(layout).all():
                raise ValueError(
                    f"options['layout'] must be a finite array of shape ({N_LANDMARKS}, 3), "
                    f"got {layout}"
                )
        mode = options.get("robot_mode", self.robot_mode_option)
        self.robot_mode = drawn_mode if mode is None else _mode("robot_mode", mode, False) or 0
        human = options.get(
            "human_mode", drawn_human if self.random_human else self.human_mode_option
        )
        self.human_mode = _mode("human_mode", human, True)
        self.layout = layout.copy()
        box = MODE_ROUTES[self.robot_mode][2]
        move = self._draw_move(layout, box, gen)
        self._move = move if self.move_magnitude[1] > 0 else None
        p0, p1 = self.push_phase
        push_start = round(self.horizon * (p0 + float(push_u[0]) * (p1 - p0)))
        f0, f1 = self.push_fraction
        self._push_plan = (
            None if self.human_mode is None else (push_start, f0 + push_u[1] * (f1 - f0))
        )
        self._moved_step = -1
        self._push_step = -1
        self._push_end = -1
        self._impulses = 0
        self._next_judge = push_start
        self._route = initial_route(1)

    def task_state(self) -> npt.NDArray[np.float64]:
        """``[layout (18), phase (1), commanded mode one-hot (3)]``."""
        phase = min(self.step_count / self.horizon, 1.0)
        command = np.zeros(N_MODES)
        command[self.robot_mode] = 1.0
        return np.concatenate([self.layout.reshape(-1), [phase], command])

    def _update_route(self) -> None:
        tool = torch.from_numpy(self.tool_position).unsqueeze(0)
        layout = torch.from_numpy(self.layout).unsqueeze(0)
        self._route = advance_route(self._route, tool, layout, self.step_count, self.regions)

    @property
    def expected_mode(self) -> int:
        """The mode whose route counts as success this episode."""
        return expected_mode(self.robot_mode, self.human_mode)

    @property
    def delivered(self) -> int:
        """The mailbox the mail was delivered to (``-1``: not yet)."""
        return int(self._route.delivered[0])

    def is_success(self) -> bool:
        """The expected mode's route is complete (mail, its via area only, its mailbox)."""
        return bool(route_success(self._route, self.expected_mode)[0])

    def render_marks(self) -> list[tuple[npt.NDArray[np.float64], float, tuple[int, int, int]]]:
        """The landmarks: mail (brown), cyan, orange, mailboxes 0, 1, 2 (blue, purple, green)."""
        radii = self.regions.radii().numpy()
        return [(self.layout[i, :2], float(radii[i]), _COLOURS[i]) for i in range(N_LANDMARKS)]

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode (see :meth:`ArmEnv.reset` and the module docs for the options).

        Args:
            seed: Seed of the environment's random generator.
            options: ``layout``, ``robot_mode``, ``human_mode``, ``intervention``, ``q0``.

        Returns:
            The observation and the info dict.
        """
        obs, info = super().reset(seed=seed, options=options)
        self._update_route()
        return obs, self._mail_info(info)

    def _mail_info(self, info: dict[str, Any]) -> dict[str, Any]:
        info.update(
            layout=self.layout.copy(),
            robot_mode=self.robot_mode,
            human_mode=-1 if self.human_mode is None else self.human_mode,
            expected_mode=self.expected_mode,
            picked=bool(self._route.picked[0]),
            via=self._route.via[0].numpy().copy(),
            delivered=self.delivered,
            moved_step=self._moved_step,
            push_step=self._push_step,
            push_end=self._push_end,
        )
        return info

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[dict[str, Any], SupportsFloat, bool, bool, dict[str, Any]]:
        """Apply the mailbox move and start the push when due, then step the arm.

        Args:
            action: Joint targets ``(n,)``.

        Returns:
            ``(observation, reward, terminated, truncated, info)``; terminated at the delivery,
            reward ``1`` if it is a success.
        """
        t = self.step_count
        if self._move is not None and self._move[0] <= t < self._move[0] + self.move_duration:
            first, box, old, new = self._move
            s = (t + 1 - first) / self.move_duration
            blend = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))  # minimum jerk
            self.layout[box] = old + blend * (new - old)
            self._moved_step = first
        if self._push_plan is not None and self.human_mode is not None:
            if self.human_protocol == "guide":
                self._guide(t)
            else:
                self._correct(t)
        obs, _, _, truncated, info = super().step(action)
        self._update_route()
        delivered = self.delivered >= 0
        success = self.is_success()
        info["is_success"] = success
        return obs, float(success), delivered, truncated, self._mail_info(info)

    def _start_push(self, t: int, magnitude: float, duration: int) -> bool:
        """Push the tool horizontally towards the human's mailbox from step ``t``."""
        if self.human_mode is None:
            return False
        target = self.layout[MODE_ROUTES[self.human_mode][2], :2]
        offset = target - self.tool_position[:2]
        if float(np.linalg.norm(offset)) == 0:
            return False
        push = Intervention(
            direction=(float(offset[0]), float(offset[1]), 0.0),
            magnitude=magnitude,
            start_step=t,
            duration=duration,
        )
        self._episode_push = push
        self._push_batch = InterventionBatch.stack([push], dtype=_F64)
        if self._push_step < 0:
            self._push_step = t
        self._push_end = t + duration
        return True

    def _guide(self, t: int) -> None:
        """``"guide"``: one push of the drawn fraction of the distance, at the drawn step."""
        if self._push_plan is None or t != self._push_plan[0] or self.human_mode is None:
            return
        target = self.layout[MODE_ROUTES[self.human_mode][2], :2]
        distance = float(np.linalg.norm(target - self.tool_position[:2]))
        self._start_push(t, self._push_plan[1] * distance, self.push_duration)

    def heading_mailbox(self) -> int:
        """The mailbox the tool's recent horizontal motion points to (``-1``: too slow).

        The motion is the tool's displacement over the last ``reaction_steps`` steps; the
        mailbox is the one whose direction from the tool makes the smallest angle with it.
        """
        k = self.reaction_steps
        if len(self._trail) <= k:
            return -1
        now = self._trail[-1][:2]
        motion = now - self._trail[-1 - k][:2]
        speed = float(np.linalg.norm(motion))
        if speed < self.min_heading_speed * k:
            return -1
        boxes = self.layout[[MODE_ROUTES[m][2] for m in range(N_MODES)], :2] - now  # (3, 2)
        cos = boxes @ motion / (np.linalg.norm(boxes, axis=-1) * speed).clip(1e-12)
        return int(np.argmax(cos))

    def _past_via(self) -> bool:
        """The tool has visited a via area (after the mail) and is outside both via regions."""
        if not bool(self._route.via[0].any()):
            return False
        gap = np.linalg.norm(self.layout[1:3] - self.tool_position, axis=-1)  # (2,)
        return bool((gap > self.regions.via).all())

    def _correct(self, t: int) -> None:
        """``"correct"``: an impulse whenever the robot does not head to the human's mailbox."""
        if self.human_mode is None or t < self._next_judge or self._impulses >= self.max_impulses:
            return
        if not self._past_via():
            self._next_judge = t + 1
            return
        heading = self.heading_mailbox()
        if heading < 0 or heading == self.human_mode:
            self._next_judge = t + 1
            return
        if self._start_push(t, self.impulse_size, self.impulse_steps):
            self._impulses += 1
        self._next_judge = t + self.impulse_steps + self.reaction_steps


def register() -> None:
    """Register :class:`MailDeliveryEnv` with gymnasium as :data:`GYM_ID` (idempotent)."""
    if GYM_ID not in registry:
        gym.register(id=GYM_ID, entry_point=f"{__name__}:MailDeliveryEnv")


register()
