"""The mail-delivery task of section 6.2.2 on the kinematic arm: layouts, demonstrator, success.

A *layout* places six landmarks in the arm's workspace (base frame, metres; ``x`` forward,
``y`` left, ``z`` up), in the order of :data:`LANDMARKS`: the mail location, the cyan and
orange areas (the via points of "stamping" or "labelling") and mailboxes 0, 1 and 2. A
layout is a tensor ``(..., 6, 3)``. :func:`sample_layouts` draws layouts uniformly from the
boxes of :class:`LayoutRanges` (defaults below, inside the iiwa7's reach from its home
posture) by rejection until every pair of landmarks is at least ``min_separation`` apart in
the horizontal plane:

======================  =================  =================  ===============
landmark                x (m)              y (m)              z (m)
======================  =================  =================  ===============
mail                    0.45 .. 0.65       -0.45 .. -0.28     0.13 .. 0.16
cyan, orange areas      0.40 .. 0.70       -0.14 .. 0.14      0.13 .. 0.16
mailboxes 0, 1, 2       0.40 .. 0.70        0.22 .. 0.45      0.15 .. 0.19
======================  =================  =================  ===============

(``min_separation = 0.12`` m). The cyan and orange areas share one box and so do the three
mailboxes, so in the base frame the modes overlap: what tells them apart is *which* landmark a
demonstration passes, i.e. its position in the landmark frames (Fig. 18).

The three task modes (:data:`MODE_ROUTES`) are {mail → cyan → mailbox 0},
{mail → orange → mailbox 1} and {mail → orange → mailbox 2}. :func:`demonstration_paths` is a
scripted, human-like demonstrator: from the start it reaches the mail, the mode's via area and
its mailbox in three minimum-jerk segments with short dwells (picking, stamping), lifted over
the table on the way (an arc of random height) and bowed sideways by a random amount, with
random segment durations and random offsets of the via points inside the landmarks'
regions. :func:`record_demonstrations` executes the paths on the arm — DLS IK to the next path
point as a joint-position target, the arm's joint servo — batched over demonstrations, and
returns what a LeRobot arm dataset records: joints (``observation.state``), the environment
state (``observation.environment_state``: tool tip, layout, phase, commanded mode, see
:func:`environment_state`) and joint targets (``action``). :func:`save_mail_dataset` writes
them with the mode of every episode as an extra feature.

Success (:func:`advance_route`, :func:`track_routes`, :func:`route_success`): the tool must
enter the mail region, then, after that, the region of the mode's via area and never the other
via area's, and the first mailbox it enters after the mail must be the mode's (the delivery).
Regions are balls around the landmarks (:class:`Regions`). The gymnasium environment with the
intervention model and a mailbox that moves mid-episode is
:class:`~torch_eioc.sim.mail_delivery_env.MailDeliveryEnv`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch

from torch_eioc._validation import check_int, check_last_dim, check_tensor

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset

    from torch_eioc.sim.arm import KinematicArm

__all__ = [
    "ENV_STATE_NAMES",
    "LANDMARKS",
    "MODE_ROUTES",
    "MODE_VIA",
    "N_LANDMARKS",
    "N_MODES",
    "DemonstratorConfig",
    "LayoutRanges",
    "MailRecording",
    "Regions",
    "RouteState",
    "advance_route",
    "compatible_modes",
    "demonstration_paths",
    "environment_state",
    "expected_mode",
    "initial_route",
    "min_separation",
    "record_demonstrations",
    "route_success",
    "sample_layouts",
    "save_mail_dataset",
    "track_routes",
]

#: Landmark names, in the order of a layout's rows.
LANDMARKS: tuple[str, ...] = ("mail", "cyan", "orange", "mailbox0", "mailbox1", "mailbox2")
N_LANDMARKS = len(LANDMARKS)
#: Landmark indices visited by every mode: (mail, via area, mailbox).
MODE_ROUTES: tuple[tuple[int, int, int], ...] = ((0, 1, 3), (0, 2, 4), (0, 2, 5))
N_MODES = len(MODE_ROUTES)
#: Via area of every mode, as an index into ``(cyan, orange)``.
MODE_VIA: tuple[int, ...] = (0, 1, 1)
#: Names of the entries of ``observation.environment_state`` (see :func:`environment_state`).
ENV_STATE_NAMES: tuple[str, ...] = (
    "tool_x",
    "tool_y",
    "tool_z",
    *(f"{name}_{axis}" for name in LANDMARKS for axis in "xyz"),
    "phase",
    *(f"command_mode{m}" for m in range(N_MODES)),
)

_Box = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


def _check_box(name: str, box: _Box) -> None:
    if len(box) != 3 or any(len(r) != 2 or not r[0] <= r[1] for r in box):
        raise ValueError(f"{name} must be three (lo, hi) ranges with lo <= hi, got {box!r}")


@dataclass(frozen=True)
class LayoutRanges:
    """Where :func:`sample_layouts` puts the landmarks (see the module docs for the defaults).

    Attributes:
        mail: ``((x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi))`` of the mail location (m).
        via: The same for the cyan and the orange area.
        mailbox: The same for the three mailboxes.
        min_separation: Smallest horizontal distance between any two landmarks (m, ``>= 0``).
        max_tries: Rejection rounds before :func:`sample_layouts` gives up.
    """

    mail: _Box = ((0.45, 0.65), (-0.45, -0.28), (0.13, 0.16))
    via: _Box = ((0.40, 0.70), (-0.14, 0.14), (0.13, 0.16))
    mailbox: _Box = ((0.40, 0.70), (0.22, 0.45), (0.15, 0.19))
    min_separation: float = 0.12
    max_tries: int = 1000

    def __post_init__(self) -> None:
        """Validate the ranges.

        Raises:
            ValueError: Naming the bad field.
        """
        for name in ("mail", "via", "mailbox"):
            _check_box(name, getattr(self, name))
        if not (math.isfinite(self.min_separation) and self.min_separation >= 0):
            raise ValueError(f"min_separation must be >= 0, got {self.min_separation!r}")
        check_int("max_tries", self.max_tries, 1)

    def boxes(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper corners of every landmark's box.

        Args:
            dtype: Floating dtype of the result.

        Returns:
            ``(lo, hi)``, each ``(6, 3)`` in the order of :data:`LANDMARKS`.
        """
        rows = [self.mail, self.via, self.via, self.mailbox, self.mailbox, self.mailbox]
        lo = torch.tensor([[r[0] for r in box] for box in rows], dtype=dtype)
        hi = torch.tensor([[r[1] for r in box] for box in rows], dtype=dtype)
        return lo, hi


def min_separation(layouts: torch.Tensor) -> torch.Tensor:
    """Smallest horizontal distance between two landmarks of every layout.

    Args:
        layouts: Layouts ``(..., 6, 3)``.

    Returns:
        Distances ``(...)`` (m).

    Raises:
        ValueError: If ``layouts`` does not have shape ``(..., 6, 3)``.
    """
    _check_layouts("layouts", layouts)
    xy = layouts[..., :2]
    dist: torch.Tensor = (xy.unsqueeze(-2) - xy.unsqueeze(-3)).norm(dim=-1)  # (..., 6, 6)
    eye = torch.eye(N_LANDMARKS, dtype=torch.bool, device=layouts.device)
    return dist.masked_fill(eye, math.inf).flatten(-2).amin(-1)


def _check_layouts(name: str, layouts: torch.Tensor) -> None:
    check_tensor(name, layouts)
    if layouts.dim() < 2 or tuple(layouts.shape[-2:]) != (N_LANDMARKS, 3):
        raise ValueError(
            f"{name} must have shape (..., {N_LANDMARKS}, 3) (landmarks x xyz), "
            f"got {tuple(layouts.shape)}"
        )
    if not layouts.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {layouts.dtype}")


def sample_layouts(
    n: int,
    *,
    ranges: LayoutRanges | None = None,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Draw random layouts (uniform in the boxes, rejected below the minimum separation).

    Every round draws a candidate for every layout still missing and keeps those whose
    landmarks are pairwise at least ``ranges.min_separation`` apart horizontally, so the
    result is uniform over the admissible layouts.

    Args:
        n: Number of layouts (``>= 1``).
        ranges: The boxes and separation (:class:`LayoutRanges` defaults if ``None``).
        generator: Random generator (CPU).
        dtype: Floating dtype.

    Returns:
        Layouts ``(n, 6, 3)``.

    Raises:
        ValueError: If ``n < 1`` or no admissible layout is found in ``ranges.max_tries`` rounds.
    """
    check_int("n", n, 1)
    ranges = LayoutRanges() if ranges is None else ranges
    lo, hi = ranges.boxes(dtype)
    out = torch.empty(n, N_LANDMARKS, 3, dtype=dtype)
    missing = torch.ones(n, dtype=torch.bool)
    for _ in range(ranges.max_tries):
        count = int(missing.sum())
        u = torch.rand(count, N_LANDMARKS, 3, generator=generator, dtype=dtype)
        cand = lo + u * (hi - lo)  # (count, 6, 3)
        ok = min_separation(cand) >= ranges.min_separation
        idx = missing.nonzero().squeeze(-1)[ok]
        out[idx] = cand[ok]
        missing[idx] = False
        if not bool(missing.any()):
            return out
    raise ValueError(
        f"no layout with min_separation={ranges.min_separation} found in {ranges.max_tries} "
        "rounds; widen the boxes or lower the separation"
    )


def compatible_modes(robot_mode: int, human_mode: int) -> bool:
    """Whether a human's intended mode is compatible with the robot's after the via area.

    The robot may switch between modes 1 and 2 (both pass the orange area) but not to or from
    mode 0 (the cyan area) once it has passed its via area.

    Args:
        robot_mode: Robot's mode in ``[0, 3)``.
        human_mode: Human's mode in ``[0, 3)``.

    Returns:
        ``True`` if the modes are equal or ``{1, 2}``.

    Raises:
        ValueError: If a mode is out of range.
    """
    check_int("robot_mode", robot_mode, 0, N_MODES - 1)
    check_int("human_mode", human_mode, 0, N_MODES - 1)
    return robot_mode == human_mode or {robot_mode, human_mode} == {1, 2}


def expected_mode(robot_mode: int, human_mode: int | None) -> int:
    """The mode a correct robot completes: the human's if compatible, else its own.

    Args:
        robot_mode: Robot's mode in ``[0, 3)``.
        human_mode: Human's mode in ``[0, 3)``, or ``None`` (no human).

    Returns:
        The mode whose route counts as success.
    """
    if human_mode is None:
        return check_int("robot_mode", robot_mode, 0, N_MODES - 1)
    return human_mode if compatible_modes(robot_mode, human_mode) else robot_mode


# ---------------------------------------------------------------------- success check
@dataclass(frozen=True)
class Regions:
    """Radii (m) of the balls around the landmarks that count as visiting them.

    Attributes:
        mail: Radius around the mail location.
        via: Radius around the centre of the cyan and orange areas.
        mailbox: Radius around a mailbox.
    """

    mail: float = 0.04
    via: float = 0.05
    mailbox: float = 0.04

    def __post_init__(self) -> None:
        """Validate the radii.

        Raises:
            ValueError: If a radius is not positive.
        """
        for name in ("mail", "via", "mailbox"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive radius, got {value!r}")

    def radii(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """Radius of every landmark ``(6,)``, in the order of :data:`LANDMARKS`."""
        r = (self.mail, self.via, self.via, self.mailbox, self.mailbox, self.mailbox)
        return torch.tensor(r, dtype=dtype)


class RouteState(NamedTuple):
    """Progress of a batch of episodes along the task's route (see :func:`advance_route`).

    Attributes:
        picked: ``(B,)`` bool, the tool has entered the mail region.
        via: ``(B, 2)`` bool, the tool has entered the cyan / orange region after the mail.
        delivered: ``(B,)`` long, the first mailbox entered after the mail (``-1``: none yet).
        delivery_step: ``(B,)`` long, the step of the delivery (``-1``: none yet).
    """

    picked: torch.Tensor
    via: torch.Tensor
    delivered: torch.Tensor
    delivery_step: torch.Tensor


def initial_route(batch: int, device: torch.device | str | None = None) -> RouteState:
    """The route state before the first step: nothing visited.

    Args:
        batch: Number of episodes ``B``.
        device: Device of the tensors.

    Returns:
        A :class:`RouteState` of ``B`` episodes.
    """
    check_int("batch", batch, 1)
    none = torch.full((batch,), -1, dtype=torch.long, device=device)
    return RouteState(
        torch.zeros(batch, dtype=torch.bool, device=device),
        torch.zeros(batch, 2, dtype=torch.bool, device=device),
        none,
        none.clone(),
    )


def advance_route(
    state: RouteState,
    tool: torch.Tensor,
    layouts: torch.Tensor,
    step: int,
    regions: Regions | None = None,
) -> RouteState:
    """Update the route with the tool position of one step.

    In order: a tool inside the mail region marks the mail picked; after that, a tool inside
    a via area's region marks that area visited and a tool inside a mailbox's region delivers
    the mail there (only the first delivery counts; nothing changes after it).

    Args:
        state: Route state of ``B`` episodes.
        tool: Tool positions ``(B, 3)``.
        layouts: Current layouts ``(B, 6, 3)`` (a moved mailbox counts where it is now).
        step: Step index of this tool position (recorded as the delivery step).
        regions: Region radii (:class:`Regions` defaults if ``None``).

    Returns:
        The new state.

    Raises:
        ValueError: On mismatched shapes.
    """
    regions = Regions() if regions is None else regions
    _check_layouts("layouts", layouts)
    check_last_dim("tool", tool, 3)
    n = state.picked.shape[0]
    if tool.shape != (n, 3) or layouts.shape != (n, N_LANDMARKS, 3):
        raise ValueError(
            f"tool must be (B, 3) and layouts (B, 6, 3) with B = {n}, got "
            f"{tuple(tool.shape)} and {tuple(layouts.shape)}"
        )
    radii = regions.radii(tool.dtype).to(tool.device)
    inside = (tool.unsqueeze(-2) - layouts.to(tool)).norm(dim=-1) <= radii  # (B, 6)
    open_ = state.delivered < 0  # (B,)
    picked = state.picked | (inside[:, 0] & open_)
    active = picked & open_
    via = state.via | (inside[:, 1:3] & active.unsqueeze(-1))
    boxes = inside[:, 3:]  # (B, 3)
    new = active & boxes.any(-1)
    first_box = boxes.to(torch.int8).argmax(-1)  # the first box in the region (they are apart)
    delivered = torch.where(new, first_box, state.delivered)
    when = torch.full_like(state.delivery_step, step)
    delivery_step = torch.where(new, when, state.delivery_step)
    return RouteState(picked, via, delivered, delivery_step)


def track_routes(
    tool_paths: torch.Tensor, layouts: torch.Tensor, regions: Regions | None = None
) -> RouteState:
    """The route of whole tool paths (:func:`advance_route` over the steps).

    Args:
        tool_paths: Tool positions ``(B, L, 3)``.
        layouts: Layouts ``(B, 6, 3)`` (fixed) or ``(B, L, 6, 3)`` (one per step).
        regions: Region radii.

    Returns:
        The final :class:`RouteState`.

    Raises:
        ValueError: On mismatched shapes.
    """
    check_tensor("tool_paths", tool_paths)
    if tool_paths.dim() != 3 or tool_paths.shape[-1] != 3:
        raise ValueError(f"tool_paths must have shape (B, L, 3), got {tuple(tool_paths.shape)}")
    n, length = tool_paths.shape[:2]
    _check_layouts("layouts", layouts)
    if layouts.dim() == 3:
        layouts = layouts.unsqueeze(1).expand(n, length, N_LANDMARKS, 3)
    if tuple(layouts.shape) != (n, length, N_LANDMARKS, 3):
        raise ValueError(
            f"layouts must be (B, 6, 3) or (B, L, 6, 3) with (B, L) = {(n, length)}, "
            f"got {tuple(layouts.shape)}"
        )
    state = initial_route(n, tool_paths.device)
    for t in range(length):
        state = advance_route(state, tool_paths[:, t], layouts[:, t], t, regions)
    return state


def route_success(state: RouteState, mode: int | torch.Tensor) -> torch.Tensor:
    """Whether every episode completed a mode's route: the mail, its via area only, its mailbox.

    Args:
        state: Route state of ``B`` episodes.
        mode: The mode of every episode, an int or ``(B,)`` long in ``[0, 3)``.

    Returns:
        ``(B,)`` bool.

    Raises:
        ValueError: If a mode is out of range.
    """
    mode_t = torch.as_tensor(mode, device=state.picked.device).long().expand_as(state.picked)
    if bool(((mode_t < 0) | (mode_t >= N_MODES)).any()):
        raise ValueError(f"mode must lie in [0, {N_MODES}), got {mode_t.tolist()}")
    via_of = torch.tensor(MODE_VIA, device=mode_t.device)[mode_t]  # (B,)
    box_of = torch.tensor([r[2] - 3 for r in MODE_ROUTES], device=mode_t.device)[mode_t]
    right_via = state.via.gather(1, via_of.unsqueeze(-1)).squeeze(-1)
    wrong_via = state.via.gather(1, (1 - via_of).unsqueeze(-1)).squeeze(-1)
    return state.picked & right_via & ~wrong_via & (state.delivered == box_of)


# ---------------------------------------------------------------------- demonstrator
@dataclass(frozen=True)
class DemonstratorConfig:
    """The scripted demonstrator and its execution on the arm.

    Attributes:
        horizon: Transitions ``T`` per demonstration.
        fps: Control frequency (the arm's ``dt = 1 / fps``).
        reach_fraction: Range of the share of ``T`` spent reaching the mail.
        transit_fraction: Range of the share of ``T`` from the mail to the via area.
        dwell_steps: Range of the dwell (steps) at the mail and at the via area.
        final_dwell: Steps the demonstration rests at the mailbox before ``T``.
        lift: Range of the height (m) of the arc over the table between landmarks.
        bow: Largest sideways bow (m) of a segment, uniform in ``±bow``.
        via_jitter: Largest offset (m) of a visited point from a landmark's centre, per axis
            (horizontal).
        ik_iters: DLS iterations per step towards the next path point.
        motor_noise: Motor noise (rad per step) of the recording (``0``: none).
    """

    horizon: int = 80
    fps: int = 10
    reach_fraction: tuple[float, float] = (0.22, 0.26)
    transit_fraction: tuple[float, float] = (0.22, 0.26)
    dwell_steps: tuple[int, int] = (5, 7)
    final_dwell: int = 6
    lift: tuple[float, float] = (0.08, 0.12)
    bow: float = 0.03
    via_jitter: float = 0.012
    ik_iters: int = 6
    motor_noise: float = 0.0

    def __post_init__(self) -> None:
        """Validate the fields.

        Raises:
            ValueError: Naming the bad field.
        """
        check_int("horizon", self.horizon, 12)
        check_int("fps", self.fps, 1)
        check_int("final_dwell", self.final_dwell, 0)
        check_int("ik_iters", self.ik_iters, 1)
        for name in ("reach_fraction", "transit_fraction", "lift"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be a range 0 <= lo <= hi, got {(lo, hi)}")
        if self.reach_fraction[1] + self.transit_fraction[1] >= 0.85:
            raise ValueError(
                "reach_fraction and transit_fraction must leave time for the delivery "
                f"(their highs sum to {self.reach_fraction[1] + self.transit_fraction[1]})"
            )
        d0, d1 = self.dwell_steps
        if not 0 <= d0 <= d1:
            raise ValueError(f"dwell_steps must be a range 0 <= lo <= hi, got {self.dwell_steps}")
        for name in ("bow", "via_jitter", "motor_noise"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")

    @property
    def dt(self) -> float:
        """Control period ``1 / fps`` (s)."""
        return 1.0 / self.fps


def _minimum_jerk(s: torch.Tensor) -> torch.Tensor:
    """``10 s³ - 15 s⁴ + 6 s⁵`` (zero velocity and acceleration at both ends)."""
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _segment(
    a: torch.Tensor, b: torch.Tensor, s: torch.Tensor, lift: torch.Tensor, bow: torch.Tensor
) -> torch.Tensor:
    """Points ``(N, L, 3)`` from ``a`` to ``b`` ``(N, 3)`` at progress ``s`` ``(N, L)``."""
    m = _minimum_jerk(s.clamp(0.0, 1.0)).unsqueeze(-1)  # (N, L, 1)
    line = a.unsqueeze(1) + m * (b - a).unsqueeze(1)  # (N, L, 3)
    bump = (4.0 * m * (1.0 - m)).sqrt()  # (N, L, 1), 1 at the middle: up and down quickly
    d = b - a
    side = torch.stack([-d[:, 1], d[:, 0], torch.zeros_like(d[:, 0])], -1)
    side = side / side.norm(dim=-1, keepdim=True).clamp_min(1e-9)  # (N, 3) horizontal normal
    up = torch.zeros_like(side)
    up[:, 2] = 1.0
    offset = lift[:, None, None] * up.unsqueeze(1) + bow[:, None, None] * side.unsqueeze(1)
    out: torch.Tensor = line + bump * offset
    return out


def demonstration_paths(
    layouts: torch.Tensor,
    modes: torch.Tensor,
    start: torch.Tensor,
    *,
    config: DemonstratorConfig | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Human-like tool paths of the demonstrator (see the module docs), batched.

    Args:
        layouts: Layouts ``(N, 6, 3)``.
        modes: Mode of every demonstration ``(N,)`` long in ``[0, 3)``.
        start: Start tool position ``(3,)`` or ``(N, 3)``.
        config: Demonstrator settings (defaults if ``None``).
        generator: Random generator of the variability (CPU).

    Returns:
        Paths ``(N, T+1, 3)``; ``path[:, 0]`` is the start.

    Raises:
        ValueError: On bad shapes or modes.
    """
    cfg = DemonstratorConfig() if config is None else config
    _check_layouts("layouts", layouts)
    check_tensor("modes", modes)
    n = layouts.shape[0]
    if layouts.dim() != 3 or modes.shape != (n,) or modes.is_floating_point():
        raise ValueError(
            f"layouts must be (N, 6, 3) and modes (N,) integers, got {tuple(layouts.shape)} and "
            f"{tuple(modes.shape)} {modes.dtype}"
        )
    if bool(((modes < 0) | (modes >= N_MODES)).any()):
        raise ValueError(f"modes must lie in [0, {N_MODES}), got {modes.tolist()}")
    dtype = layouts.dtype
    start = start.to(layouts).expand(n, 3)
    horizon = cfg.horizon

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        u = torch.rand(*shape, generator=generator, dtype=dtype)
        return lo + (hi - lo) * u

    route = torch.tensor(MODE_ROUTES, dtype=torch.long)[modes.long().cpu()]  # (N, 3)
    points = layouts.gather(1, route.unsqueeze(-1).expand(n, 3, 3))  # (N, 3, 3) mail, via, box
    jitter = uniform(-cfg.via_jitter, cfg.via_jitter, n, 3, 3)
    jitter[..., 2] = 0.0
    points = points + jitter
    d0, d1 = cfg.dwell_steps
    dwell = torch.randint(d0, d1 + 1, (n, 2), generator=generator).to(dtype)  # (N, 2)
    reach = uniform(*cfg.reach_fraction, n) * horizon
    transit = uniform(*cfg.transit_fraction, n) * horizon
    t1 = reach  # arrival at the mail
    t2 = t1 + dwell[:, 0]  # departure from the mail
    t3 = t2 + transit  # arrival at the via area
    t4 = t3 + dwell[:, 1]  # departure
    t5 = torch.full_like(t1, float(horizon - cfg.final_dwell))  # arrival at the mailbox
    lift = uniform(*cfg.lift, n, 3)
    lift[:, 0] = lift[:, 0] * 0.5  # the start is above the table already
    bow = uniform(-cfg.bow, cfg.bow, n, 3)
    t = torch.arange(horizon + 1, dtype=dtype).unsqueeze(0)  # (1, T+1)
    seg0 = _segment(start, points[:, 0], t / t1[:, None], lift[:, 0], bow[:, 0])
    seg1 = _segment(
        points[:, 0], points[:, 1], (t - t2[:, None]) / (t3 - t2)[:, None], lift[:, 1], bow[:, 1]
    )
    seg2 = _segment(
        points[:, 1], points[:, 2], (t - t4[:, None]) / (t5 - t4)[:, None], lift[:, 2], bow[:, 2]
    )
    path = torch.where((t < t2[:, None]).unsqueeze(-1), seg0, seg1)
    return torch.where((t < t4[:, None]).unsqueeze(-1), path, seg2)  # (N, T+1, 3)


def environment_state(
    tool: torch.Tensor, layouts: torch.Tensor, phase: torch.Tensor, command: torch.Tensor
) -> torch.Tensor:
    """``observation.environment_state`` of the task: ``[tool, layout, phase, command]``.

    Args:
        tool: Tool positions ``(..., 3)``.
        layouts: Layouts ``(..., 6, 3)`` (flattened landmark by landmark).
        phase: Phases ``(...,)``, ``min(t / T, 1)``.
        command: Commanded mode ``(...,)`` long in ``[0, 3)`` (one-hot encoded).

    Returns:
        ``(..., 25)`` in the order of :data:`ENV_STATE_NAMES`.
    """
    _check_layouts("layouts", layouts)
    one_hot = torch.nn.functional.one_hot(command.long(), N_MODES).to(tool)
    return torch.cat(
        [tool, layouts.flatten(-2).to(tool), phase.to(tool).unsqueeze(-1), one_hot], dim=-1
    )


class MailRecording(NamedTuple):
    """Demonstrations executed on the arm (:func:`record_demonstrations`).

    Attributes:
        joints: ``(N, T+1, n)`` joint positions.
        actions: ``(N, T, n)`` joint-position targets.
        env_state: ``(N, T+1, 25)`` environment states (:data:`ENV_STATE_NAMES`).
        tool: ``(N, T+1, 3)`` executed tool positions.
        path: ``(N, T+1, 3)`` the demonstrator's planned tool paths.
        layouts: ``(N, 6, 3)``.
        modes: ``(N,)`` long.
        fps: Frames per second.
    """

    joints: torch.Tensor
    actions: torch.Tensor
    env_state: torch.Tensor
    tool: torch.Tensor
    path: torch.Tensor
    layouts: torch.Tensor
    modes: torch.Tensor
    fps: int


def record_demonstrations(
    arm: KinematicArm,
    layouts: torch.Tensor,
    modes: torch.Tensor,
    *,
    config: DemonstratorConfig | None = None,
    generator: torch.Generator | None = None,
    q0: torch.Tensor | None = None,
) -> MailRecording:
    """Execute demonstrator paths on the arm (DLS IK targets, joint servo), batched.

    At every step the action is the joint target that ``config.ik_iters`` DLS iterations from
    the current joints reach towards the next path point; the arm's servo
    (:meth:`~torch_eioc.sim.arm.KinematicArm.step`, motor noise ``config.motor_noise``) tracks
    it, exactly as :class:`~torch_eioc.sim.mail_delivery_env.MailDeliveryEnv` does without a
    push, so replaying the actions in the env reproduces the joints.

    Args:
        arm: The arm (its ``dt`` should be ``1 / config.fps``).
        layouts: Layouts ``(N, 6, 3)``.
        modes: Modes ``(N,)`` long.
        config: Demonstrator settings.
        generator: Random generator (variability and motor noise).
        q0: Start joints ``(n,)`` or ``(N, n)``; the arm's home posture if ``None``.

    Returns:
        The :class:`MailRecording`.

    Raises:
        ValueError: If the arm's ``dt`` is not ``1 / config.fps`` or shapes are wrong.
    """
    cfg = DemonstratorConfig() if config is None else config
    if not math.isclose(arm.dt, cfg.dt, rel_tol=1e-9):
        raise ValueError(f"arm.dt ({arm.dt}) must equal 1 / config.fps ({cfg.dt})")
    dtype = arm.q_home.dtype
    layouts = layouts.to(dtype)
    n = layouts.shape[0]
    q = (arm.q_home if q0 is None else q0.to(arm.q_home)).expand(n, arm.n_joints).clone()
    q = arm.clamp(q)
    start = arm.fk(q)
    path = demonstration_paths(layouts, modes, start, config=cfg, generator=generator)
    joints, actions, tools = [q], [], [start]
    for t in range(cfg.horizon):
        command = arm.ik(q, path[:, t + 1], iters=cfg.ik_iters, posture_gain=0.05, tol=1e-6)
        q = arm.step(q, command, noise_std=cfg.motor_noise, generator=generator)
        actions.append(command)
        joints.append(q)
        tools.append(arm.fk(q))
    tool = torch.stack(tools, 1)
    phase = torch.arange(cfg.horizon + 1, dtype=dtype) / cfg.horizon
    env = environment_state(
        tool,
        layouts.unsqueeze(1).expand(n, cfg.horizon + 1, N_LANDMARKS, 3),
        phase.expand(n, -1),
        modes.unsqueeze(1).expand(n, cfg.horizon + 1),
    )
    return MailRecording(
        torch.stack(joints, 1),
        torch.stack(actions, 1),
        env,
        tool,
        path,
        layouts,
        modes.long(),
        cfg.fps,
    )


def save_mail_dataset(
    recording: MailRecording,
    root: str | os.PathLike[str],
    *,
    repo_id: str = "local/mail_delivery",
    robot_type: str = "iiwa7",
    joint_names: Sequence[str] | None = None,
) -> LeRobotDataset:
    """Write a recording as a LeRobot dataset (one episode per demonstration).

    ``observation.state`` holds the joints, ``observation.environment_state`` the tool tip,
    the layout, the phase and the commanded mode (:data:`ENV_STATE_NAMES`), ``action`` the
    joint targets and ``mode`` (per episode, on every frame) the demonstrated mode.

    Args:
        recording: The demonstrations.
        root: New folder of the dataset.
        repo_id: Dataset id stored in the metadata.
        robot_type: Robot type stored in the metadata.
        joint_names: Names of the joints (``joint1`` ... if ``None``).

    Returns:
        The written dataset.
    """
    from torch_eioc.data import Demonstrations
    from torch_eioc.data.lerobot import save_demonstrations

    n_joints = recording.joints.shape[-1]
    names = (
        tuple(joint_names)
        if joint_names is not None
        else tuple(f"joint{i + 1}" for i in range(n_joints))
    )
    demos = Demonstrations(
        states=recording.joints,
        actions=recording.actions,
        state_names=names,
        action_names=names,
        fps=float(recording.fps),
        extras={"mode": recording.modes},
    )
    descriptions = [
        f"deliver the mail via the {LANDMARKS[MODE_ROUTES[m][1]]} area to mailbox "
        f"{MODE_ROUTES[m][2] - 3}"
        for m in recording.modes.tolist()
    ]
    return save_demonstrations(
        demos,
        repo_id,
        root=root,
        robot_type=robot_type,
        task=descriptions,
        last_action="repeat",
        frame_features={"observation.environment_state": recording.env_state},
        frame_names={"observation.environment_state": list(ENV_STATE_NAMES)},
    )
