"""Handwriting demonstrations: letters in several styles, simulated writers, and legibility.

Section 6.2.1 of the paper learns the styles of a letter "D" written by 60 people (120
demonstrations) and lets the robot adapt its style under a human push (Fig. 14). This module
simulates that data set.

**Letters and styles** (:data:`LETTERS`). A style is one continuous stroke (the pen stays on
the canvas). The two styles of "D" visit exactly the same points in opposite order and
direction (Fig. 3b): ``"stem-first"`` writes the stem downwards and then the bowl
counter-clockwise from the bottom back to the top; ``"bowl-first"`` writes the bowl clockwise
from the top to the bottom and then the stem upwards. Both start and end at the top of the
stem, so the start alone does not reveal the style, and the first motion (down or right) does.
"O" is an ellipse from the top, counter-clockwise or clockwise; "U" is written from its left
or from its right arm (again the same points, reversed).

**Writers** (:func:`letter_demonstrations`). Every simulated writer has one style (the styles
are balanced over the writers) and a random affine shape (scale, aspect, shear, rotation,
offset); each of their demonstrations perturbs that shape a little, warps the time (a random
smooth speed profile that starts and ends slowly) and adds tremor (two sinusoids of 6-10 Hz).
Every random choice comes from the caller's ``torch.Generator``.

**Coordinates.** Canvas coordinates ``(u, v)`` are in metres on the writing plane, ``v`` up,
with the letter box centred at ``(0, 0)``; :class:`Canvas` places the plane in the robot's
workspace (``u, v`` axes and the normal ``w``).

**Legibility** (:class:`LegibilityCheck`). A written path is compared by DTW
(:func:`~torch_eioc.sim.metrics.dtw_distance`) with the noise-free template of every style; it
is legible if the nearest template is closer than a threshold calibrated on held-out
demonstrations, and its style is that template's.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import torch

from torch_eioc._validation import check_finite, check_tensor
from torch_eioc.data import Demonstrations
from torch_eioc.sim.metrics import dtw_distance

if TYPE_CHECKING:
    from torch_eioc.sim.arm import KinematicArm

__all__ = [
    "ENV_STATE_KEY",
    "ENV_STATE_NAMES",
    "LETTERS",
    "ArmDemos",
    "Canvas",
    "HandwritingConfig",
    "LegibilityCheck",
    "LetterDemos",
    "LetterVerdict",
    "environment_state",
    "letter_demonstrations",
    "letter_template",
    "record_on_arm",
    "save_handwriting_dataset",
    "style_templates",
    "task_description",
]

#: The styles of every letter, in label order (label ``i`` is ``LETTERS[letter][i]``).
LETTERS: dict[str, tuple[str, ...]] = {
    "D": ("stem-first", "bowl-first"),
    "O": ("counterclockwise", "clockwise"),
    "U": ("left-start", "right-start"),
}

_DENSE = 2001  # points of the dense polyline a template is resampled from


def _check_letter(letter: str, style: str | None = None) -> None:
    if letter not in LETTERS:
        raise ValueError(f"letter must be one of {sorted(LETTERS)}, got {letter!r}")
    if style is not None and style not in LETTERS[letter]:
        raise ValueError(
            f"style of {letter!r} must be one of {list(LETTERS[letter])}, got {style!r}"
        )


def _arc(cx: float, cy: float, rx: float, ry: float, a0: float, a1: float, n: int) -> torch.Tensor:
    t = torch.linspace(a0, a1, n, dtype=torch.float64)
    return torch.stack([cx + rx * torch.cos(t), cy + ry * torch.sin(t)], -1)


def _line(p0: tuple[float, float], p1: tuple[float, float], n: int) -> torch.Tensor:
    t = torch.linspace(0.0, 1.0, n, dtype=torch.float64)[:, None]
    return (1 - t) * torch.tensor(p0, dtype=torch.float64) + t * torch.tensor(
        p1, dtype=torch.float64
    )


def _first_style(letter: str) -> tuple[torch.Tensor, float]:
    """Polyline of the first style of ``letter`` in letter units (height 1) and its width."""
    n = 400
    if letter == "D":  # stem down, then the bowl counter-clockwise from the bottom
        width = 0.6
        pts = torch.cat(
            [
                _line((0, 1), (0, 0), n),
                _arc(0, 0.5, width, 0.5, -math.pi / 2, math.pi / 2, 2 * n)[1:],
            ]
        )
    elif letter == "O":  # from the top, counter-clockwise
        width = 0.8
        pts = _arc(0.4, 0.5, 0.4, 0.5, math.pi / 2, math.pi / 2 + 2 * math.pi, 3 * n)
    else:  # "U" from the top of its left arm
        width = 0.7
        r = 0.35
        pts = torch.cat(
            [
                _line((0, 1), (0, r), n),
                _arc(r, r, r, r, math.pi, 2 * math.pi, n)[1:],
                _line((2 * r, r), (2 * r, 1), n)[1:],
            ]
        )
    return pts, width


def _resample_arclength(pts: torch.Tensor, n_points: int) -> torch.Tensor:
    """``n_points`` points equally spaced in arc length along the polyline ``pts`` ``(P, 2)``."""
    seg = (pts[1:] - pts[:-1]).norm(dim=-1)  # (P-1,)
    s = torch.cat([seg.new_zeros(1), seg.cumsum(0)])
    s = s / s[-1]
    target = torch.linspace(0.0, 1.0, n_points, dtype=pts.dtype)
    idx = torch.searchsorted(s, target, right=True).clamp(1, len(s) - 1)
    lo, hi = s[idx - 1], s[idx]
    frac = ((target - lo) / (hi - lo).clamp_min(1e-300))[:, None]
    return pts[idx - 1] + frac * (pts[idx] - pts[idx - 1])


def letter_template(
    letter: str,
    style: str,
    n_points: int = 200,
    *,
    height: float = 0.1,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The noise-free path of one style, equally spaced in arc length.

    Args:
        letter: A key of :data:`LETTERS`.
        style: One of ``LETTERS[letter]``.
        n_points: Number of points ``P`` (at least 2).
        height: Letter height in metres (positive).
        dtype: Floating dtype of the result.
        device: Device of the result.

    Returns:
        Canvas coordinates ``(P, 2)`` in metres, letter box centred at the origin; the first
        point is where the pen starts.

    Raises:
        ValueError: On an unknown letter or style, ``n_points < 2`` or ``height <= 0``.
    """
    _check_letter(letter, style)
    if n_points < 2:
        raise ValueError(f"n_points must be at least 2, got {n_points}")
    if not height > 0:
        raise ValueError(f"height must be positive, got {height}")
    pts, width = _first_style(letter)
    if LETTERS[letter].index(style) == 1:
        pts = pts.flip(0)  # the same points, reversed order and direction
    path = _resample_arclength(pts, n_points)
    path = (path - torch.tensor([width / 2, 0.5], dtype=torch.float64)) * height
    return path.to(dtype=dtype, device=device)


def style_templates(
    letter: str,
    n_points: int = 200,
    *,
    height: float = 0.1,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The templates of all styles of ``letter`` (see :func:`letter_template`).

    Args:
        letter: A key of :data:`LETTERS`.
        n_points: Number of points ``P`` per template.
        height: Letter height in metres.
        dtype: Floating dtype of the result.
        device: Device of the result.

    Returns:
        ``(S, P, 2)``, style ``i`` being ``LETTERS[letter][i]``.
    """
    _check_letter(letter)
    return torch.stack(
        [
            letter_template(letter, s, n_points, height=height, dtype=dtype, device=device)
            for s in LETTERS[letter]
        ]
    )


@dataclass(frozen=True)
class HandwritingConfig:
    """Settings of the simulated writers (defaults: the paper's 60 writers x 2 letters "D").

    Attributes:
        letter: A key of :data:`LETTERS`.
        n_writers: Number of simulated writers (at least the number of styles).
        demos_per_writer: Demonstrations per writer (positive).
        horizon: Transitions ``T`` per demonstration (``T + 1`` frames, at least 2).
        fps: Frames per second (positive int; LeRobot stores an int).
        height: Letter height in metres (positive).
        scale_std: Standard deviation of a writer's log scale of width and height.
        shear_std: Standard deviation of a writer's shear (slant).
        rotation_std: Standard deviation of a writer's rotation in radians.
        offset_std: Standard deviation of a writer's offset in metres.
        demo_jitter: Per-demonstration shape variation as a fraction of the writer's (>= 0).
        time_warp_std: Amplitude of the log speed variation (>= 0; 0: constant speed profile).
        tremor_std: Amplitude of the tremor in metres (>= 0).
    """

    letter: str = "D"
    n_writers: int = 60
    demos_per_writer: int = 2
    horizon: int = 100
    fps: int = 20
    height: float = 0.1
    scale_std: float = 0.08
    shear_std: float = 0.12
    rotation_std: float = 0.06
    offset_std: float = 0.004
    demo_jitter: float = 0.3
    time_warp_std: float = 0.25
    tremor_std: float = 3e-4

    def __post_init__(self) -> None:
        """Validate every field; the message names the bad one."""
        _check_letter(self.letter)
        n_styles = len(LETTERS[self.letter])
        if self.n_writers < n_styles:
            raise ValueError(
                f"n_writers must be at least the number of styles ({n_styles}), "
                f"got {self.n_writers}"
            )
        if self.demos_per_writer < 1:
            raise ValueError(f"demos_per_writer must be positive, got {self.demos_per_writer}")
        if self.horizon < 2:
            raise ValueError(f"horizon must be at least 2, got {self.horizon}")
        if isinstance(self.fps, bool) or not isinstance(self.fps, int) or self.fps < 1:
            raise ValueError(f"fps must be a positive int, got {self.fps!r}")
        if not self.height > 0:
            raise ValueError(f"height must be positive, got {self.height}")
        for name in ("scale_std", "shear_std", "rotation_std", "offset_std", "demo_jitter",
                     "time_warp_std", "tremor_std"):  # fmt: skip
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be finite and non-negative, got {value}")

    @property
    def n_demos(self) -> int:
        """Number of demonstrations ``N = n_writers * demos_per_writer``."""
        return self.n_writers * self.demos_per_writer

    @property
    def styles(self) -> tuple[str, ...]:
        """The styles of :attr:`letter`."""
        return LETTERS[self.letter]


class LetterDemos(NamedTuple):
    """Simulated letter demonstrations in canvas coordinates.

    Attributes:
        paths: Pen positions ``(N, T+1, 2)`` in metres on the canvas.
        style: Style label of every demonstration ``(N,)`` (long, index into ``style_names``).
        writer: Writer of every demonstration ``(N,)`` (long); demonstrations of one writer are
            consecutive.
        letter: The letter.
        style_names: Names of the styles, ``LETTERS[letter]``.
        fps: Frames per second.
    """

    paths: torch.Tensor
    style: torch.Tensor
    writer: torch.Tensor
    letter: str
    style_names: tuple[str, ...]
    fps: int


def _affine(log_scale: torch.Tensor, shear: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """``Rot(θ) [[1, k], [0, 1]] diag(e^{s_u}, e^{s_v})``: ``(..., 2)``, ``(...)``, ``(...)``."""
    c, s = rotation.cos(), rotation.sin()
    rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (..., 2, 2)
    one, zero = torch.ones_like(shear), torch.zeros_like(shear)
    sh = torch.stack([torch.stack([one, shear], -1), torch.stack([zero, one], -1)], -2)
    return rot @ sh @ torch.diag_embed(log_scale.exp())


def letter_demonstrations(
    cfg: HandwritingConfig,
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> LetterDemos:
    """Sample the demonstrations of ``cfg.n_writers`` simulated writers.

    Writer ``w`` writes demonstrations ``w * demos_per_writer ...`` in one style; the styles
    are assigned to the writers by a random permutation of a balanced list (each style gets
    ``n_writers / S`` writers, rounded). A demonstration is the style's template (on a dense
    arc-length grid) passed through the writer's affine map times a small per-demonstration
    one, sampled at the arc-length fractions ``s(τ_t)`` of a random monotone time warp
    (``s' ∝ (0.25 + 30 τ²(1-τ)²) exp(Σ_k c_k sin(kπτ + φ_k))``, ``s(0) = 0``, ``s(1) = 1``), plus
    tremor ``Σ_j a_j sin(2π f_j t + ψ_j)`` per axis.

    Args:
        cfg: Writer settings.
        generator: Random generator (seed it for reproducibility).
        dtype: Floating dtype of the paths.

    Returns:
        The :class:`LetterDemos` with ``N = cfg.n_demos`` paths of ``T + 1 = cfg.horizon + 1``
        frames.
    """
    gen = generator
    styles = cfg.styles
    n_styles = len(styles)
    n_w, per = cfg.n_writers, cfg.demos_per_writer
    n = n_w * per
    t1 = cfg.horizon + 1
    f64 = torch.float64

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=f64)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=gen, dtype=f64)

    writer_style = (torch.arange(n_w) % n_styles)[torch.randperm(n_w, generator=gen)]  # (W,)
    style = writer_style.repeat_interleave(per)  # (N,)
    writer = torch.arange(n_w).repeat_interleave(per)  # (N,)

    dense = torch.stack(
        [letter_template(cfg.letter, s, _DENSE, height=cfg.height) for s in styles]
    )  # (S, P, 2)

    # shapes: the writer's affine map, perturbed per demonstration
    w_scale = cfg.scale_std * randn(n_w, 2)
    w_shear = cfg.shear_std * randn(n_w)
    w_rot = cfg.rotation_std * randn(n_w)
    w_off = cfg.offset_std * randn(n_w, 2)
    j = cfg.demo_jitter
    scale = w_scale.repeat_interleave(per, 0) + j * cfg.scale_std * randn(n, 2)
    shear = w_shear.repeat_interleave(per) + j * cfg.shear_std * randn(n)
    rot = w_rot.repeat_interleave(per) + j * cfg.rotation_std * randn(n)
    offset = w_off.repeat_interleave(per, 0) + j * cfg.offset_std * randn(n, 2)
    affine = _affine(scale, shear, rot)  # (N, 2, 2)

    # time warp: arc-length fraction s at every frame
    fine = 8 * cfg.horizon + 1
    tau = torch.linspace(0.0, 1.0, fine, dtype=f64)  # (F,)
    k = torch.arange(1, 4, dtype=f64)  # (3,)
    amp = cfg.time_warp_std * randn(n, 3) / k  # (N, 3)
    phase = 2 * math.pi * rand(n, 3)
    log_speed = (
        amp[:, :, None] * torch.sin(math.pi * k[None, :, None] * tau + phase[:, :, None])
    ).sum(1)
    speed = (0.25 + 30 * tau**2 * (1 - tau) ** 2) * log_speed.exp()  # (N, F)
    s = torch.cat([speed.new_zeros(n, 1), ((speed[:, 1:] + speed[:, :-1]) / 2).cumsum(1)], 1)
    s = s / s[:, -1:]
    s = s[:, ::8]  # (N, T+1)
    pos = s * (_DENSE - 1)
    lo = pos.floor().long().clamp(0, _DENSE - 2)  # (N, T+1)
    frac = (pos - lo.to(f64))[..., None]
    base = dense[style]  # (N, P, 2)
    idx = lo[..., None].expand(-1, -1, 2)
    path = base.gather(1, idx) * (1 - frac) + base.gather(1, idx + 1) * frac  # (N, T+1, 2)
    path = torch.einsum("nij,ntj->nti", affine, path) + offset[:, None, :]

    # tremor: two sinusoids per axis
    t = torch.arange(t1, dtype=f64) / cfg.fps  # (T+1,)
    freq = 6.0 + 4.0 * rand(n, 2, 2)  # (N, axis, j)
    psi = 2 * math.pi * rand(n, 2, 2)
    a = cfg.tremor_std * randn(n, 2, 2).abs() / math.sqrt(2)
    tremor = (a[..., None] * torch.sin(2 * math.pi * freq[..., None] * t + psi[..., None])).sum(2)
    path = path + tremor.transpose(1, 2)  # (N, T+1, 2)
    return LetterDemos(path.to(dtype), style, writer, cfg.letter, styles, cfg.fps)


# ---------------------------------------------------------------------------- the canvas
@dataclass(frozen=True)
class Canvas:
    """A writing plane in the robot's base frame.

    A canvas point ``(u, v)`` is at ``origin + u · u_axis + v · v_axis``; ``w`` is the signed
    distance along the normal ``u_axis × v_axis``. The default is a vertical plane 0.55 m in
    front of the base, centred 0.45 m above it, read from the robot's side (``u`` to the
    robot's right, ``v`` up).

    Attributes:
        origin: ``(3,)`` position of the canvas origin in metres.
        u_axis: ``(3,)`` unit vector of ``u``.
        v_axis: ``(3,)`` unit vector of ``v``, orthogonal to ``u_axis``.
    """

    origin: tuple[float, float, float] = (0.55, 0.0, 0.45)
    u_axis: tuple[float, float, float] = (0.0, -1.0, 0.0)
    v_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        """Check that the axes are orthonormal 3-vectors."""
        for name in ("origin", "u_axis", "v_axis"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(float(c)) for c in value):
                raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
        u, v = (
            torch.tensor(self.u_axis, dtype=torch.float64),
            torch.tensor(self.v_axis, dtype=torch.float64),
        )
        if (
            abs(float(u.norm()) - 1) > 1e-9
            or abs(float(v.norm()) - 1) > 1e-9
            or abs(float(u @ v)) > 1e-9
        ):
            raise ValueError(
                f"u_axis and v_axis must be orthonormal, got {self.u_axis} and {self.v_axis}"
            )

    def frame(
        self, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Origin ``(3,)`` and rotation ``(3, 3)`` whose columns are ``u``, ``v``, ``w``."""
        u = torch.tensor(self.u_axis, dtype=dtype, device=device)
        v = torch.tensor(self.v_axis, dtype=dtype, device=device)
        rot = torch.stack([u, v, torch.linalg.cross(u, v)], -1)  # (3, 3)
        return torch.tensor(self.origin, dtype=dtype, device=device), rot

    def to_world(self, uv: torch.Tensor, w: torch.Tensor | float = 0.0) -> torch.Tensor:
        """Canvas coordinates to base-frame positions.

        Args:
            uv: ``(..., 2)`` canvas coordinates (or ``(..., 3)`` with ``w`` as the last).
            w: Normal offset ``(...)`` or a float, used when ``uv`` has 2 columns.

        Returns:
            ``(..., 3)`` positions in the robot's base frame.

        Raises:
            ValueError: If ``uv`` does not end in 2 or 3.
        """
        check_tensor("uv", uv)
        if uv.dim() < 1 or uv.shape[-1] not in (2, 3):
            raise ValueError(f"uv must have shape (..., 2) or (..., 3), got {tuple(uv.shape)}")
        if uv.shape[-1] == 2:
            w_t = torch.as_tensor(w, dtype=uv.dtype, device=uv.device).expand(uv.shape[:-1])
            uv = torch.cat([uv, w_t[..., None]], -1)
        origin, rot = self.frame(dtype=uv.dtype, device=uv.device)
        return origin + uv @ rot.T

    def to_canvas(self, xyz: torch.Tensor) -> torch.Tensor:
        """Base-frame positions to canvas coordinates ``(u, v, w)``.

        Args:
            xyz: ``(..., 3)`` positions.

        Returns:
            ``(..., 3)``: ``u``, ``v`` and the normal distance ``w``.

        Raises:
            ValueError: If ``xyz`` does not end in 3.
        """
        check_tensor("xyz", xyz)
        if xyz.dim() < 1 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz must have shape (..., 3), got {tuple(xyz.shape)}")
        origin, rot = self.frame(dtype=xyz.dtype, device=xyz.device)
        return (xyz - origin) @ rot


# ---------------------------------------------------------------------------- legibility
class LetterVerdict(NamedTuple):
    """What :meth:`LegibilityCheck.classify` says about written paths.

    Attributes:
        style: Nearest style ``(...)`` (long).
        distance: DTW distance to every style template ``(..., S)`` in metres.
        legible: Whether the nearest distance is below the threshold ``(...)`` (bool).
    """

    style: torch.Tensor
    distance: torch.Tensor
    legible: torch.Tensor


@dataclass(frozen=True)
class LegibilityCheck:
    """Is a written path a legible letter, and in which style?

    Attributes:
        templates: ``(S, P, 2)`` noise-free path of every style (canvas metres).
        threshold: DTW distance (metres) below which a path is legible.
    """

    templates: torch.Tensor
    threshold: float

    def __post_init__(self) -> None:
        """Validate the templates and the threshold."""
        check_tensor("templates", self.templates)
        if (
            self.templates.dim() != 3
            or self.templates.shape[-1] != 2
            or self.templates.shape[1] < 2
        ):
            raise ValueError(
                "templates must have shape (S, P, 2) with P >= 2, "
                f"got {tuple(self.templates.shape)}"
            )
        check_finite("templates", self.templates)
        if not (self.threshold > 0 and math.isfinite(self.threshold)):
            raise ValueError(f"threshold must be positive and finite, got {self.threshold}")

    def classify(self, paths: torch.Tensor) -> LetterVerdict:
        """Classify written paths by their DTW distance to the style templates.

        Args:
            paths: Pen paths ``(..., L, 2)`` in canvas metres (any number of points ``L``).

        Returns:
            The :class:`LetterVerdict`.

        Raises:
            ValueError: If ``paths`` is not ``(..., L, 2)`` or not finite.
        """
        check_tensor("paths", paths)
        if paths.dim() < 2 or paths.shape[-1] != 2:
            raise ValueError(f"paths must have shape (..., L, 2), got {tuple(paths.shape)}")
        dist = dtw_distance(paths.unsqueeze(-3), self.templates.to(paths))  # (..., S)
        best, style = dist.min(-1)
        return LetterVerdict(style, dist, best < self.threshold)

    @classmethod
    def calibrate(
        cls,
        templates: torch.Tensor,
        paths: torch.Tensor,
        style: torch.Tensor,
        *,
        quantile: float = 1.0,
        margin: float = 1.5,
    ) -> LegibilityCheck:
        """Calibrate the threshold on held-out demonstrations.

        The threshold is ``margin`` times the ``quantile`` of the DTW distances of the
        held-out demonstrations to their own style's template: every human-like letter of the
        held-out set (``quantile=1``) passes with room ``margin`` for the robot's own
        execution.

        Args:
            templates: ``(S, P, 2)`` style templates.
            paths: Held-out demonstrations ``(N, L, 2)``.
            style: Their style labels ``(N,)`` (long, in ``[0, S)``).
            quantile: Quantile in ``(0, 1]`` of the held-out distances.
            margin: Factor ``>= 1`` applied to it.

        Returns:
            The calibrated check.

        Raises:
            ValueError: On inconsistent shapes, labels out of range, or ``quantile`` /
                ``margin`` out of range.
        """
        check_tensor("paths", paths)
        check_tensor("style", style)
        if paths.dim() != 3 or paths.shape[-1] != 2 or style.shape != paths.shape[:1]:
            raise ValueError(
                f"paths must be (N, L, 2) and style (N,), got {tuple(paths.shape)} and "
                f"{tuple(style.shape)}"
            )
        if (
            style.is_floating_point()
            or int(style.min()) < 0
            or int(style.max()) >= templates.shape[0]
        ):
            raise ValueError(f"style must hold integer labels in [0, {templates.shape[0]})")
        if not 0.0 < quantile <= 1.0:
            raise ValueError(f"quantile must lie in (0, 1], got {quantile}")
        if not margin >= 1.0:
            raise ValueError(f"margin must be at least 1, got {margin}")
        own = dtw_distance(paths, templates.to(paths)[style])  # (N,)
        return cls(templates, float(margin * torch.quantile(own, quantile)))


# ---------------------------------------------------------------------------- on the arm
class ArmDemos(NamedTuple):
    """Letter demonstrations executed on a simulated arm (what a LeRobot dataset records).

    Attributes:
        joints: Measured joints ``(N, T+1, n)`` (``observation.state``).
        actions: Joint-position commands ``(N, T, n)`` sent to the servo (``action``).
        pen: Pen tip in canvas coordinates ``(N, T+1, 3)``, ``(u, v, w)``
            (``observation.environment_state``).
        letters: The canvas-space demonstrations the arm followed (labels, writers).
    """

    joints: torch.Tensor
    actions: torch.Tensor
    pen: torch.Tensor
    letters: LetterDemos


def record_on_arm(
    arm: KinematicArm,
    letters: LetterDemos,
    *,
    canvas: Canvas | None = None,
    ik_iters: int = 20,
    ik_tol: float = 1e-7,
) -> ArmDemos:
    """Write the letters with the arm: IK to the pen path, executed by the joint servo.

    All demonstrations run as one batch. The arm starts at the joints that put the pen on the
    first point (IK from :attr:`~torch_eioc.sim.arm.KinematicArm.q_home`); at every step the
    command is the IK solution for the next pen point, warm-started at the measured joints,
    and the servo (:meth:`~torch_eioc.sim.arm.KinematicArm.step`) executes it.

    Args:
        arm: The arm (its ``dt`` should be ``1 / letters.fps``).
        letters: Canvas-space demonstrations ``(N, T+1, 2)``.
        canvas: The writing plane; :class:`Canvas` defaults if ``None``.
        ik_iters: DLS iterations per command (``>= 1``).
        ik_tol: IK position tolerance in metres (positive).

    Returns:
        The :class:`ArmDemos`, in the arm's dtype.

    Raises:
        TypeError: If ``letters`` is not :class:`LetterDemos`.
        ValueError: If ``arm.dt`` differs from ``1 / letters.fps``, or ``ik_iters`` /
            ``ik_tol`` is out of range.
    """
    if not isinstance(letters, LetterDemos):
        raise TypeError(f"letters must be LetterDemos, got {type(letters).__name__}")
    if isinstance(ik_iters, bool) or not isinstance(ik_iters, int) or ik_iters < 1:
        raise ValueError(f"ik_iters must be a positive int, got {ik_iters!r}")
    if not ik_tol > 0:
        raise ValueError(f"ik_tol must be positive, got {ik_tol}")
    canvas = Canvas() if canvas is None else canvas
    if abs(arm.dt * letters.fps - 1.0) > 1e-9:
        raise ValueError(
            f"arm.dt must be 1 / letters.fps = {1.0 / letters.fps}, got {arm.dt} (the commands "
            "would be executed at another speed than the demonstrations were written)"
        )
    ref = arm.q_home
    targets = canvas.to_world(letters.paths.to(ref))  # (N, T+1, 3)
    n, t1 = targets.shape[:2]
    q = arm.ik(ref.expand(n, -1), targets[:, 0], iters=20 * ik_iters, tol=ik_tol)
    joints, actions = [q], []
    for t in range(t1 - 1):
        command = arm.ik(q, targets[:, t + 1], iters=ik_iters, tol=ik_tol)  # (N, n)
        q = arm.step(q, command)
        actions.append(command)
        joints.append(q)
    joint_path = torch.stack(joints, 1)  # (N, T+1, n)
    pen = canvas.to_canvas(arm.fk(joint_path))  # (N, T+1, 3)
    return ArmDemos(joint_path, torch.stack(actions, 1), pen, letters)


#: Names of the ``observation.environment_state`` entries of a handwriting dataset and env:
#: the tool (pen) tip in the robot's base frame, then the pen on the canvas.
ENV_STATE_NAMES = ("tool_x", "tool_y", "tool_z", "pen_u", "pen_v")
#: LeRobot key of the pen state.
ENV_STATE_KEY = "observation.environment_state"


def environment_state(pen: torch.Tensor, canvas: Canvas | None = None) -> torch.Tensor:
    """The ``environment_state`` of pen positions: tool tip in the base frame, then ``(u, v)``.

    Args:
        pen: Pen canvas coordinates ``(..., 3)`` (``u, v, w``).
        canvas: The canvas (:class:`Canvas` defaults if ``None``).

    Returns:
        ``(..., 5)``, see :data:`ENV_STATE_NAMES`.
    """
    canvas = Canvas() if canvas is None else canvas
    return torch.cat([canvas.to_world(pen), pen[..., :2]], -1)


def task_description(letter: str) -> str:
    """The LeRobot task string of a letter (``'write the letter "D"'``)."""
    _check_letter(letter)
    return f'write the letter "{letter}"'


def save_handwriting_dataset(
    demos: ArmDemos,
    arm: KinematicArm,
    root: str | os.PathLike[str],
    *,
    canvas: Canvas | None = None,
    repo_id: str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Any:
    """Write arm demonstrations as a LeRobot dataset (through the project's LeRobot writer).

    Features: ``observation.state`` = joints ``(n,)`` (named after the arm's joints),
    ``observation.environment_state`` = the tool tip in the base frame and the pen ``(u, v)``
    on the canvas (:data:`ENV_STATE_NAMES`; what
    :class:`~torch_eioc.sim.handwriting_env.HandwritingEnv` observes),
    ``action`` = joint-position commands ``(n,)``, and the per-episode labels ``style`` and
    ``writer`` (int64, repeated on every frame; policies ignore them). The task string is
    :func:`task_description`.

    Args:
        demos: The recorded demonstrations.
        arm: The arm that wrote them (joint names, robot type).
        root: New folder of the dataset (must not exist).
        canvas: The canvas of ``demos.pen`` (:class:`Canvas` defaults if ``None``).
        repo_id: Dataset id; ``"local/handwriting_<letter>"`` if ``None``.
        dtype: Stored dtype of the float features.

    Returns:
        The written ``LeRobotDataset``.
    """
    from torch_eioc.data.lerobot import save_demonstrations

    letters = demos.letters
    data = Demonstrations(
        states=demos.joints,
        actions=demos.actions,
        state_names=arm.joint_names,
        action_names=arm.joint_names,
        fps=float(letters.fps),
        extras={"style": letters.style, "writer": letters.writer},
    )
    return save_demonstrations(
        data,
        repo_id or f"local/handwriting_{letters.letter}",
        root=root,
        robot_type=arm.name,
        task=task_description(letters.letter),
        last_action="repeat",
        dtype=dtype,
        frame_features={ENV_STATE_KEY: environment_state(demos.pen, canvas).to(dtype)},
        frame_names={ENV_STATE_KEY: ENV_STATE_NAMES},
    )
