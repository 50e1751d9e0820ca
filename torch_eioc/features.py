"""Feature maps: the phase feature of finite-horizon tasks, and arm-space features and actions.

For a finite-horizon task the cost-to-go depends on the phase ``φ ∈ [0, 1]`` (section 3.1 and
footnote 1). Appending ``φ`` to the state lets every local quadratic model depend on it; the
phase evolves deterministically, ``φ' = φ + 1/T``, so the augmented passive dynamics are
``[f(x), φ + 1/T]`` with no control acting on ``φ`` and a small noise floor that keeps ``Σ0``
full rank. Conditioning a component on ``φ`` (Gaussian conditioning) gives a quadratic in ``x``
at every phase, ready for the LQR layer.

An arm dataset records joints and joint targets, while the cost-to-go lives in a task space
(the pen on the canvas). :class:`ArmTaskFeatures` maps joints to task coordinates through the
arm's forward kinematics (plus a phase), :class:`PhaseEstimator` gives a phase that follows
the task's progress along reference paths rather than the step counter, and
:class:`TaskToJointAction` turns the task-space control of eq. (6) back into joint targets
through damped-least-squares IK. All are ``nn.Module`` s, batched and differentiable, and plug
into :class:`~torch_eioc.policy.EIOCPolicy` as ``feature_map`` / ``action_map``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

from torch_eioc._validation import check_float, check_int, check_last_dim, check_tensor, float_data
from torch_eioc.dynamics import PassiveDynamics

if TYPE_CHECKING:
    from torch_eioc.dynamics import LinearDynamics
    from torch_eioc.ensemble import CostToGoEnsemble
    from torch_eioc.sim.arm import KinematicArm

__all__ = [
    "ArmTaskFeatures",
    "FrameToJointAction",
    "PhaseEstimator",
    "TaskFrameFeatures",
    "TaskToJointAction",
    "append_phase",
    "frame_coordinates",
    "frame_dynamics",
    "phase_augmented_dynamics",
    "task_parameterised_ensemble",
]


def check_phase(name: str, phase: object, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Validate phases: a real tensor with every entry in ``[0, 1]`` (the documented range).

    Args:
        name: Argument name used in the messages.
        phase: Phases of any shape.
        dtype: Dtype to convert to (``None``: keep floating, promote integers).

    Returns:
        The phases as a floating tensor.

    Raises:
        TypeError: If ``phase`` is not a real tensor.
        ValueError: If an entry is NaN or outside ``[0, 1]``.
    """
    value = float_data(name, phase, dtype)[0]
    bad = (value < 0) | (value > 1)
    if bool(bad.any()):
        index = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name} must lie in [0, 1] (the phase of a demonstration), got {value[index].item()} "
            f"at index {index}"
        )
    return value


def append_phase(states: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """Append the phase as a last feature to every state of every trajectory.

    Args:
        states: Finite trajectories of shape ``(..., T+1, D)``.
        phase: Phases of shape ``(T+1,)`` in ``[0, 1]``.

    Returns:
        Augmented trajectories of shape ``(..., T+1, D+1)`` in ``states``' floating dtype.

    Raises:
        TypeError: If an argument is not a real tensor.
        ValueError: If ``phase`` does not have one entry per time index or lies outside
            ``[0, 1]``, or ``states`` is not finite.
    """
    states = float_data("states", states)[0]
    phase = check_phase("phase", phase)
    if states.dim() < 2 or phase.shape != states.shape[-2:-1]:
        raise ValueError(
            f"phase must have shape (T+1,) = ({states.shape[-2] if states.dim() >= 2 else '?'},),"
            f" got {tuple(phase.shape)}"
        )
    ph = phase.to(states).expand(*states.shape[:-1]).unsqueeze(-1)  # (..., T+1, 1)
    return torch.cat([states, ph], dim=-1)


class _PhaseAugmented(nn.Module):
    """``[x, φ] ↦ [f(x), φ + dphase]``."""

    def __init__(self, base: PassiveDynamics, dphase: float) -> None:
        super().__init__()
        self.base = base
        self.dphase = float(dphase)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        check_last_dim("z", z, self.base.state_dim + 1)
        x, phase = z[..., :-1], z[..., -1:]
        return torch.cat([self.base.passive(x), phase + self.dphase], dim=-1)


def phase_augmented_dynamics(
    dynamics: PassiveDynamics, horizon: int, *, phase_noise: float = 1e-6
) -> PassiveDynamics:
    """Passive dynamics on ``[x, φ]`` with ``φ' = φ + 1/T`` and no control on ``φ``.

    Args:
        dynamics: Dynamics on the ``D``-dimensional state.
        horizon: Number of transitions ``T`` (positive).
        phase_noise: Variance of the phase noise (positive), the floor that keeps ``Σ0`` full
            rank in the phase direction.

    Returns:
        Dynamics on ``D + 1`` dimensions: ``B = [B; 0]``, same ``R``,
        ``Σ0 = blockdiag(Σ0, phase_noise)``.

    Raises:
        TypeError: If ``dynamics`` is not a ``PassiveDynamics`` or an option has the wrong type.
        ValueError: If ``horizon`` or ``phase_noise`` is not positive.
    """
    if not isinstance(dynamics, PassiveDynamics):
        raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
    check_int("horizon", horizon, 1)
    phase_noise = check_float("phase_noise", phase_noise, low=0, low_open=True)
    B = torch.cat([dynamics.B, dynamics.B.new_zeros(1, dynamics.control_dim)], dim=0)
    dim = dynamics.state_dim
    noise = dynamics.noise_cov.new_zeros(dim + 1, dim + 1)
    noise[:dim, :dim] = dynamics.noise_cov
    noise[dim, dim] = phase_noise
    return PassiveDynamics(_PhaseAugmented(dynamics, 1.0 / horizon), B, dynamics.R, noise_cov=noise)


# ---------------------------------------------------------------------- arm-space features
class PhaseEstimator(nn.Module):
    """Task progress ``φ ∈ [0, 1]`` from the nearest point on reference paths (monotone).

    The references are ``M`` paths in task space (e.g. the mean demonstration of every style)
    sampled at the phases ``φ_j`` (``linspace(0, 1, T+1)`` by default). Each call projects the
    task position ``y`` on every segment of every path within the search window
    ``[φ_prev, φ_prev + max_advance]`` (the whole of ``[0, max_advance]`` on the first call after
    :meth:`reset`) and returns the phase of the nearest projection. So the phase

    * follows progress, not time: a push that holds or delays the tool holds the phase, and an
      episode may last any number of steps (the phase saturates at 1 at the end of the path);
    * is monotone (never decreases) and cannot skip ahead by more than ``max_advance`` per call,
      so a path that crosses itself (a letter that ends where it starts) is not short-cut.

    Calls are batched: ``y`` of shape ``(..., k)`` keeps one progress per batch element; the
    batch shape is fixed between resets. Without state (``stateful=False`` in :meth:`forward`),
    the nearest point over the whole path is returned (for offline use, e.g. labelling data).
    Differentiable in ``y`` (piecewise).

    Args:
        paths: Reference paths ``(M, T+1, k)`` or one path ``(T+1, k)``.
        phases: Phase of every path sample ``(T+1,)``, non-decreasing from 0 to 1; default
            ``linspace(0, 1, T+1)``.
        max_advance: Largest phase advance per call (positive); default ``3 / T`` (the task
            may run up to three times faster than the references).

    Raises:
        ValueError: On a path shorter than 2 samples, bad phases or ``max_advance <= 0``.
    """

    paths: torch.Tensor
    phases: torch.Tensor
    progress: torch.Tensor

    def __init__(
        self,
        paths: torch.Tensor,
        *,
        phases: torch.Tensor | None = None,
        max_advance: float | None = None,
    ) -> None:
        super().__init__()
        check_tensor("paths", paths)
        if paths.dim() == 2:
            paths = paths.unsqueeze(0)
        if paths.dim() != 3 or paths.shape[1] < 2 or paths.shape[2] < 1:
            raise ValueError(
                f"paths must have shape (M, T+1, k) or (T+1, k) with T+1 >= 2, "
                f"got {tuple(paths.shape)}"
            )
        if not paths.is_floating_point():
            raise ValueError(f"paths must be floating point, got {paths.dtype}")
        t1 = paths.shape[1]
        if phases is None:
            phases = torch.linspace(0.0, 1.0, t1, dtype=paths.dtype, device=paths.device)
        check_tensor("phases", phases)
        if phases.shape != (t1,) or bool((phases.diff() < 0).any()):
            raise ValueError(
                f"phases must be a non-decreasing tensor of shape ({t1},), got {phases}"
            )
        advance = 3.0 / (t1 - 1) if max_advance is None else float(max_advance)
        if not advance > 0:
            raise ValueError(f"max_advance must be positive, got {max_advance}")
        self.max_advance = advance
        self.register_buffer("paths", paths.detach().clone())
        self.register_buffer("phases", phases.detach().to(paths).clone())
        self.register_buffer("progress", paths.new_zeros(0), persistent=False)
        self._started = False

    @property
    def dim(self) -> int:
        """Task dimension ``k``."""
        return int(self.paths.shape[-1])

    def reset(self) -> None:
        """Start a new episode: the next call searches from phase 0."""
        self._started = False
        self.progress = self.paths.new_zeros(0)

    def _project(
        self, y: torch.Tensor, window: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Squared distance and phase ``(..., M, T)`` of the nearest point of every segment.

        With a window ``(lo, hi)`` (each ``(..., 1, 1)``), only the part of each segment whose
        phase lies in ``[lo, hi]`` counts; segments outside it get the distance ``inf``.
        """
        paths = self.paths.to(y)
        a, b = paths[:, :-1], paths[:, 1:]  # (M, T, k)
        seg = b - a
        tiny = torch.finfo(y.dtype).tiny
        length2 = (seg * seg).sum(-1).clamp_min(tiny)  # (M, T)
        rel = y[..., None, None, :] - a  # (..., M, T, k)
        frac = ((rel * seg).sum(-1) / length2).clamp(0.0, 1.0)  # (..., M, T)
        ph = self.phases.to(y)
        ph0, dph = ph[:-1], ph[1:] - ph[:-1]  # (T,)
        if window is not None:
            lo, hi = window
            span = dph.clamp_min(tiny)
            f_lo = ((lo - ph0) / span).clamp(0.0, 1.0)  # (..., 1, T)
            f_hi = ((hi - ph0) / span).clamp(0.0, 1.0)
            frac = torch.minimum(torch.maximum(frac, f_lo), f_hi)
        dist2 = (rel - frac.unsqueeze(-1) * seg).pow(2).sum(-1)  # (..., M, T)
        if window is not None:
            inside = (ph0 + dph >= lo) & (ph0 <= hi)  # (..., 1, T)
            dist2 = torch.where(inside, dist2, torch.full_like(dist2, torch.inf))
        return dist2, ph0 + frac * dph

    def forward(self, y: torch.Tensor, *, stateful: bool = True) -> torch.Tensor:
        """The phase of task positions.

        Args:
            y: Task positions ``(..., k)``.
            stateful: Update and respect the episode's progress (see the class docs); if
                ``False``, the nearest point over the whole of every path, without state.

        Returns:
            Phases ``(...,)`` in ``[0, 1]``.

        Raises:
            ValueError: If ``y`` does not have shape ``(..., k)`` or its batch shape differs
                from the episode's.
        """
        check_tensor("y", y)
        check_last_dim("y", y, self.dim)
        window = None
        if stateful:
            batch = y.shape[:-1]
            if self._started and self.progress.shape != batch:
                raise ValueError(
                    f"y must have the batch shape of this episode {tuple(self.progress.shape)}, "
                    f"got {tuple(batch)}; call reset() to change it"
                )
            prev = (
                self.progress.to(y)
                if self._started
                else torch.zeros(batch, dtype=y.dtype, device=y.device)
            )
            lo = prev[..., None, None]  # (..., 1, 1)
            window = (lo, lo + self.max_advance)
        dist2, phase = self._project(y, window)
        best = dist2.flatten(-2).argmin(-1, keepdim=True)  # (..., 1)
        out = phase.flatten(-2).gather(-1, best).squeeze(-1).clamp(0.0, 1.0)  # (...,)
        if stateful:
            self.progress = out.detach()
            self._started = True
        return out

    def extra_repr(self) -> str:
        """Summary shown by ``print(module)``."""
        m, t1, k = self.paths.shape
        return f"paths={m}, samples={t1}, dim={k}, max_advance={self.max_advance:.4g}"


def _frame_tensors(
    origin: Sequence[float] | torch.Tensor | None,
    rotation: Sequence[Sequence[float]] | torch.Tensor | None,
    like: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    o = torch.zeros(3) if origin is None else torch.as_tensor(origin).detach().cpu()
    r = torch.eye(3) if rotation is None else torch.as_tensor(rotation).detach().cpu()
    o, r = o.to(like), r.to(like)
    if o.shape != (3,):
        raise ValueError(f"origin must have shape (3,), got {tuple(o.shape)}")
    if r.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {tuple(r.shape)}")
    ortho = r.T @ r
    if not torch.allclose(ortho, torch.eye(3).to(ortho), atol=1e-5):
        raise ValueError(f"rotation must be orthonormal (columns = task axes), got {r.tolist()}")
    return o, r


class ArmTaskFeatures(nn.Module):
    """Joints → task features: tool-tip coordinates in a task frame (FK), plus a phase.

    The tool tip ``p = fk(q)`` is expressed in the task frame with origin ``o`` and axes the
    columns of ``rotation`` (``y = Rᵀ (p - o)``), and the coordinates ``dims`` of ``y`` are kept
    (e.g. ``(0, 1)`` for a pen on a canvas whose normal is the frame's z axis). With a
    :class:`PhaseEstimator` the phase of the kept coordinates is appended, so the features are
    ``[y_dims, φ]`` of size ``k + 1`` (``k`` without it).

    Args:
        arm: The :class:`~torch_eioc.sim.arm.KinematicArm` (a submodule; its ``n`` joints are
            the first ``n`` observation entries).
        origin: Task-frame origin ``(3,)`` in the base frame (default the base origin).
        rotation: Task axes as the columns of an orthonormal ``(3, 3)`` (default identity).
        dims: Task-frame coordinates kept, a subset of ``(0, 1, 2)`` in increasing order.
        phase: Phase estimator over the kept coordinates, or ``None`` for no phase feature.

    Raises:
        TypeError: If ``arm`` or ``phase`` has the wrong type.
        ValueError: On a bad frame, bad ``dims`` or a phase estimator of another dimension.
    """

    origin: torch.Tensor
    rotation: torch.Tensor

    def __init__(
        self,
        arm: KinematicArm,
        *,
        origin: Sequence[float] | torch.Tensor | None = None,
        rotation: Sequence[Sequence[float]] | torch.Tensor | None = None,
        dims: Sequence[int] = (0, 1, 2),
        phase: PhaseEstimator | None = None,
    ) -> None:
        super().__init__()
        from torch_eioc.sim.arm import KinematicArm

        if not isinstance(arm, KinematicArm):
            raise TypeError(f"arm must be a KinematicArm, got {type(arm).__name__}")
        kept = tuple(int(d) for d in dims)
        if not kept or any(d not in (0, 1, 2) for d in kept) or list(kept) != sorted(set(kept)):
            raise ValueError(f"dims must be increasing distinct entries of (0, 1, 2), got {dims}")
        if phase is not None and not isinstance(phase, PhaseEstimator):
            raise TypeError(f"phase must be a PhaseEstimator or None, got {type(phase).__name__}")
        if phase is not None and phase.dim != len(kept):
            raise ValueError(
                f"phase must estimate over the {len(kept)} kept coordinates, got dim {phase.dim}"
            )
        o, r = _frame_tensors(origin, rotation, arm.q_home)
        self.arm = arm
        self.dims = kept
        self.phase = phase
        self.register_buffer("origin", o)
        self.register_buffer("rotation", r)

    @property
    def dim(self) -> int:
        """Feature dimension ``k`` (``+ 1`` with a phase)."""
        return len(self.dims) + int(self.phase is not None)

    def reset(self) -> None:
        """Start a new episode (resets the phase estimator)."""
        if self.phase is not None:
            self.phase.reset()

    def to_task(self, p: torch.Tensor) -> torch.Tensor:
        """All three task-frame coordinates of base-frame points.

        Args:
            p: Points ``(..., 3)`` in the base frame.

        Returns:
            ``Rᵀ (p - o)`` ``(..., 3)``.
        """
        return (p - self.origin.to(p)) @ self.rotation.to(p)

    def from_task(self, y: torch.Tensor) -> torch.Tensor:
        """Base-frame points of task-frame coordinates (the inverse of :meth:`to_task`).

        Args:
            y: Task-frame coordinates ``(..., 3)``.

        Returns:
            ``o + R y`` ``(..., 3)``.
        """
        return self.origin.to(y) + y @ self.rotation.to(y).T

    def forward(self, obs: torch.Tensor, phase: torch.Tensor | None = None) -> torch.Tensor:
        """Task features of observations whose first ``n`` entries are the joints.

        Args:
            obs: Observations ``(..., D_obs)`` with ``D_obs >= n``.
            phase: Known phases ``(...,)`` (e.g. from frame indices) instead of the estimator's;
                used only with a phase feature.

        Returns:
            Features ``(..., k)`` or ``(..., k + 1)`` ``[y_dims, φ]``.

        Raises:
            ValueError: If ``obs`` has fewer than ``n`` entries or ``phase`` the wrong shape.
        """
        check_tensor("obs", obs)
        n = self.arm.n_joints
        if obs.dim() == 0 or obs.shape[-1] < n:
            raise ValueError(f"obs must have shape (..., D_obs >= {n}), got {tuple(obs.shape)}")
        y = self.to_task(self.arm.fk(obs[..., :n]))[..., list(self.dims)]  # (..., k)
        if self.phase is None:
            return y
        if phase is None:
            phi = self.phase(y)
        else:
            check_tensor("phase", phase)
            if phase.shape != y.shape[:-1]:
                raise ValueError(
                    f"phase must have shape {tuple(y.shape[:-1])}, got {tuple(phase.shape)}"
                )
            phi = phase.to(y)
        return torch.cat([y, phi.unsqueeze(-1)], dim=-1)


class TaskToJointAction(nn.Module):
    """Task-space control → joint targets through damped-least-squares IK.

    The controller of :class:`~torch_eioc.policy.EIOCPolicy` returns a control ``u`` in the
    feature space of :class:`ArmTaskFeatures` (eq. 6). This module turns it into the joint
    target that a LeRobot arm dataset records as ``action``:

    1. the task-space next-state target: ``x' = f(x) + B u`` (the mean of eq. 1) with
       ``dynamics``, or, without it, ``x' = x + dt · u`` (``u`` a task-space velocity); its
       first ``k`` entries are the kept task coordinates (a phase entry is dropped);
    2. the tool target: the kept coordinates of the task frame set to ``x'``, the others to
       ``hold`` (e.g. ``0``: on the canvas plane) or, with ``hold=None``, to the current ones;
       mapped to the base frame with :meth:`ArmTaskFeatures.from_task`;
    3. ``ik_iters`` :meth:`~torch_eioc.sim.arm.KinematicArm.dls_ik_step` steps from the
       observed joints (null-space posture term and joint limits included).

    Args:
        features: The feature map whose frame and coordinates the control lives in.
        dynamics: Passive dynamics of the feature space (``f``, ``B``), or ``None`` for the
            velocity form with ``dt`` (the arm's ``dt`` by default).
        dt: Step of the velocity form (positive); ignored with ``dynamics``.
        hold: Value of the task-frame coordinates not in ``features.dims`` (a float for all,
            or one per coordinate), or ``None`` to keep their current values.
        ik_iters: DLS steps per action (``>= 1``).
        damping: DLS damping ``λ`` (m).
        posture_gain: Null-space posture gain.
        q_posture: Null-space posture ``(n,)``; the arm's home posture if ``None``.
        max_step: Largest joint change per action (rad) or ``None``.

    Raises:
        TypeError: If ``features`` or ``dynamics`` has the wrong type.
        ValueError: If an option is out of range or the dynamics' state dimension is not the
            features'.
    """

    hold_values: torch.Tensor
    q_posture: torch.Tensor

    def __init__(
        self,
        features: ArmTaskFeatures,
        *,
        dynamics: PassiveDynamics | None = None,
        dt: float | None = None,
        hold: float | Sequence[float] | None = 0.0,
        ik_iters: int = 1,
        damping: float = 0.05,
        posture_gain: float = 0.1,
        q_posture: torch.Tensor | None = None,
        max_step: float | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(features, ArmTaskFeatures):
            raise TypeError(f"features must be an ArmTaskFeatures, got {type(features).__name__}")
        if dynamics is not None:
            if not isinstance(dynamics, PassiveDynamics):
                raise TypeError(
                    f"dynamics must be a PassiveDynamics or None, got {type(dynamics).__name__}"
                )
            if dynamics.state_dim != features.dim:
                raise ValueError(
                    f"dynamics.state_dim ({dynamics.state_dim}) must equal the feature "
                    f"dimension ({features.dim})"
                )
        step = features.arm.dt if dt is None else float(dt)
        if not step > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if isinstance(ik_iters, bool) or not isinstance(ik_iters, int) or ik_iters < 1:
            raise ValueError(f"ik_iters must be a positive int, got {ik_iters!r}")
        if not damping > 0:
            raise ValueError(f"damping must be positive, got {damping}")
        if not posture_gain >= 0:
            raise ValueError(f"posture_gain must be non-negative, got {posture_gain}")
        if max_step is not None and not max_step > 0:
            raise ValueError(f"max_step must be positive or None, got {max_step}")
        others = [d for d in (0, 1, 2) if d not in features.dims]
        ref = features.arm.q_home
        if hold is None:
            values = ref.new_zeros(len(others))
        else:
            values = torch.as_tensor(hold, dtype=ref.dtype).to(ref.device).reshape(-1)
            if values.numel() == 1:
                values = values.expand(len(others)).clone()
            if values.shape != (len(others),):
                raise ValueError(
                    f"hold must be a float or {len(others)} floats (one per coordinate not in "
                    f"dims), got {hold!r}"
                )
        posture = ref.clone() if q_posture is None else q_posture.detach().to(ref).clone()
        if posture.shape != ref.shape:
            raise ValueError(
                f"q_posture must have shape {tuple(ref.shape)}, got {tuple(posture.shape)}"
            )
        self.features = features
        self.dynamics = dynamics
        self.dt = step
        self.hold_current = hold is None
        self.others = tuple(others)
        # position of frame coordinate d in [kept..., others...]
        self._order = [(*features.dims, *others).index(d) for d in (0, 1, 2)]
        self.ik_iters = ik_iters
        self.damping = float(damping)
        self.posture_gain = float(posture_gain)
        self.max_step = None if max_step is None else float(max_step)
        self.register_buffer("hold_values", values)
        self.register_buffer("q_posture", posture)

    def tool_target(
        self, obs: torch.Tensor, features: torch.Tensor, control: torch.Tensor
    ) -> torch.Tensor:
        """The tool-tip target in the base frame (steps 1 and 2 of the class docs).

        Args:
            obs: Observations ``(..., D_obs)`` (the joints first).
            features: Features ``(..., D)`` of ``obs``.
            control: Controls ``(..., Du)``.

        Returns:
            Targets ``(..., 3)`` in the base frame.

        Raises:
            ValueError: On inconsistent shapes.
        """
        feat = self.features
        k = len(feat.dims)
        check_last_dim("features", features, feat.dim)
        if self.dynamics is not None:
            x_next = self.dynamics.step(features, control)  # (..., D)
        else:
            check_last_dim("control", control, k)
            x_next = features[..., :k] + self.dt * control
        task_next = x_next[..., :k]  # (..., k)
        if self.hold_current:
            n = feat.arm.n_joints
            current = feat.to_task(feat.arm.fk(obs[..., :n]))  # (..., 3)
            rest = current[..., list(self.others)]
        else:
            rest = self.hold_values.to(task_next).expand(*task_next.shape[:-1], len(self.others))
        y = torch.cat([task_next, rest], dim=-1)[..., self._order]  # (..., 3) frame order
        return feat.from_task(y)

    def forward(
        self, obs: torch.Tensor, features: torch.Tensor, control: torch.Tensor
    ) -> torch.Tensor:
        """Joint targets that move the tool towards the controlled next task state.

        Args:
            obs: Observations ``(..., D_obs)`` whose first ``n`` entries are the joints.
            features: Their features ``(..., D)`` (what the controller saw).
            control: The controller's output ``(..., Du)``.

        Returns:
            Joint targets ``(..., n)`` within the joint limits.

        Raises:
            ValueError: On inconsistent shapes.
        """
        check_tensor("obs", obs)
        arm = self.features.arm
        n = arm.n_joints
        if obs.dim() == 0 or obs.shape[-1] < n:
            raise ValueError(f"obs must have shape (..., D_obs >= {n}), got {tuple(obs.shape)}")
        target = self.tool_target(obs, features, control)
        q = obs[..., :n].to(target)
        for _ in range(self.ik_iters):
            q = arm.dls_ik_step(
                q,
                target,
                damping=self.damping,
                posture_gain=self.posture_gain,
                q_posture=self.q_posture,
                max_step=self.max_step,
            )
        return q


# ---------------------------------------------------------------------- task-parameterised frames
def _check_rotations(rotations: torch.Tensor | None, n_frames: int) -> torch.Tensor | None:
    if rotations is None:
        return None
    check_tensor("rotations", rotations)
    if rotations.shape != (n_frames, 3, 3):
        raise ValueError(
            f"rotations must have shape (F, 3, 3) = ({n_frames}, 3, 3), "
            f"got {tuple(rotations.shape)}"
        )
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    ortho = rotations.transpose(-1, -2) @ rotations
    if not torch.allclose(ortho, eye.expand_as(ortho), atol=1e-5):
        raise ValueError("rotations must be orthonormal (the columns are every frame's axes)")
    return rotations


def frame_coordinates(
    points: torch.Tensor, origins: torch.Tensor, rotations: torch.Tensor | None = None
) -> torch.Tensor:
    """Points expressed in every landmark frame, concatenated (the features of Fig. 17).

    Frame ``j`` has origin ``o_j`` and axes the columns of ``R_j``; a base-frame point ``p`` has
    the coordinates ``R_jᵀ (p - o_j)`` in it.

    Args:
        points: Base-frame points ``(..., 3)``.
        origins: Frame origins ``(..., F, 3)`` (batch dims broadcast with ``points``').
        rotations: Frame axes ``(F, 3, 3)`` (fixed), or ``None`` for axis-aligned frames.

    Returns:
        ``[R_1ᵀ (p - o_1), ..., R_Fᵀ (p - o_F)]`` ``(..., 3F)``.

    Raises:
        ValueError: On bad shapes or non-orthonormal rotations.
    """
    check_tensor("points", points)
    check_tensor("origins", origins)
    check_last_dim("points", points, 3)
    if origins.dim() < 2 or origins.shape[-1] != 3:
        raise ValueError(f"origins must have shape (..., F, 3), got {tuple(origins.shape)}")
    rel = points.unsqueeze(-2) - origins.to(points)  # (..., F, 3)
    rot = _check_rotations(rotations, origins.shape[-2])
    if rot is not None:
        rel = (rel.unsqueeze(-2) @ rot.to(points)).squeeze(-2)  # row-vector Rᵀ (p - o)
    return rel.flatten(-2)


def frame_dynamics(
    n_frames: int,
    dt: float,
    *,
    rotations: torch.Tensor | None = None,
    control_weight: float = 1.0,
    sigma2: float = 1.0,
    floor: float = 1e-6,
    dtype: torch.dtype = torch.float64,
) -> LinearDynamics:
    """Passive dynamics of the frame features when the tool moves with velocity ``u``.

    The tool steps by ``dt · u`` (``u`` ``(3,)`` in the base frame) and the landmarks stay put,
    so every frame's coordinates step by ``dt R_jᵀ u``: ``x' = x + B u`` with
    ``B = dt [R_1ᵀ; ...; R_Fᵀ]`` ``(3F, 3)``, ``R = control_weight · I``. ``Σ0 = σ² B R⁻¹ Bᵀ +
    floor · I`` is rank 3 plus the floor (the frames move together).
    :func:`phase_augmented_dynamics` (or :attr:`EIOCConfig.phase_feature`) adds the phase.

    Args:
        n_frames: Number of frames ``F`` (``>= 1``).
        dt: Control period (positive).
        rotations: Frame axes ``(F, 3, 3)`` or ``None`` (axis-aligned).
        control_weight: Scale of ``R`` (positive).
        sigma2: ``σ²`` of ``Σ0`` (positive).
        floor: Ridge of ``Σ0`` (positive).
        dtype: Floating dtype.

    Returns:
        The :class:`~torch_eioc.dynamics.LinearDynamics` on ``3F`` dimensions.

    Raises:
        ValueError: If an argument is out of range.
    """
    from torch_eioc.dynamics import LinearDynamics

    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive int, got {n_frames!r}")
    if not dt > 0 or not control_weight > 0:
        raise ValueError(f"dt and control_weight must be positive, got {dt} and {control_weight}")
    rot = _check_rotations(rotations, n_frames)
    eye = torch.eye(3, dtype=dtype)
    gains = eye.expand(n_frames, 3, 3) if rot is None else rot.to(dtype).transpose(-1, -2)
    B = dt * gains.reshape(3 * n_frames, 3)
    dim = 3 * n_frames
    return LinearDynamics(
        torch.eye(dim, dtype=dtype), B, control_weight * eye, sigma2=sigma2, floor=floor
    )


class TaskFrameFeatures(nn.Module):
    """Joints and landmark poses → the tool in every landmark frame, plus a phase (eq. 15).

    The task-parameterised state of section 6.2.2 (Fig. 17): the tool tip ``p = fk(q)`` is
    expressed in each of ``F`` landmark frames whose origins the observation carries (e.g.
    ``observation.environment_state`` holding the layout) and, optionally, followed by a phase
    read from the observation, so the features are
    ``[R_1ᵀ (p - o_1), ..., R_Fᵀ (p - o_F), φ]`` of size ``3F (+ 1)``. The cost-to-go over them
    is block-diagonal per frame (:attr:`blocks`, the ``EIOCConfig.blocks`` of the learner), so
    it factorises over the frames and the frame in which the demonstrations agree dominates.

    The observation layout is ``obs[..., :n]`` the joints, ``obs[..., frames_at : frames_at +
    3F]`` the frame origins in the base frame (landmark by landmark, ``x, y, z``) and
    ``obs[..., phase_at]`` the phase.

    Args:
        arm: The :class:`~torch_eioc.sim.arm.KinematicArm` (a submodule).
        n_frames: Number of frames ``F``.
        frames_at: Index in the observation of the first origin coordinate.
        phase_at: Index of the phase in the observation, or ``None`` for no phase feature.
        rotations: Fixed frame axes ``(F, 3, 3)`` (columns), or ``None`` for axis-aligned
            frames.

    Raises:
        TypeError: If ``arm`` is not a ``KinematicArm``.
        ValueError: On bad indices or rotations.
    """

    rotations: torch.Tensor | None

    def __init__(
        self,
        arm: KinematicArm,
        n_frames: int,
        *,
        frames_at: int,
        phase_at: int | None = None,
        rotations: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        from torch_eioc.sim.arm import KinematicArm

        if not isinstance(arm, KinematicArm):
            raise TypeError(f"arm must be a KinematicArm, got {type(arm).__name__}")
        for name, value, low in (("n_frames", n_frames, 1), ("frames_at", frames_at, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        if phase_at is not None and (
            isinstance(phase_at, bool) or not isinstance(phase_at, int) or phase_at < 0
        ):
            raise ValueError(f"phase_at must be a non-negative int or None, got {phase_at!r}")
        rot = _check_rotations(rotations, n_frames)
        self.arm = arm
        self.n_frames = n_frames
        self.frames_at = frames_at
        self.phase_at = phase_at
        self.register_buffer("rotations", None if rot is None else rot.detach().clone())

    @property
    def dim(self) -> int:
        """Feature dimension ``3F`` (``+ 1`` with a phase)."""
        return 3 * self.n_frames + int(self.phase_at is not None)

    @property
    def blocks(self) -> tuple[int, ...]:
        """Block sizes of the block-diagonal precision: ``3`` per frame, ``1`` for the phase."""
        return (3,) * self.n_frames + ((1,) if self.phase_at is not None else ())

    @property
    def obs_dim(self) -> int:
        """Smallest observation size the layout needs."""
        last = max(self.arm.n_joints, self.frames_at + 3 * self.n_frames)
        return last if self.phase_at is None else max(last, self.phase_at + 1)

    def origins(self, obs: torch.Tensor) -> torch.Tensor:
        """Frame origins ``(..., F, 3)`` of observations ``(..., D_obs)``."""
        block = obs[..., self.frames_at : self.frames_at + 3 * self.n_frames]
        return block.reshape(*obs.shape[:-1], self.n_frames, 3)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Features of observations.

        Args:
            obs: Observations ``(..., D_obs)`` laid out as in the class docs.

        Returns:
            Features ``(..., 3F)`` or ``(..., 3F + 1)``.

        Raises:
            ValueError: If ``obs`` is too short for the layout.
        """
        check_tensor("obs", obs)
        if obs.dim() == 0 or obs.shape[-1] < self.obs_dim:
            raise ValueError(
                f"obs must have shape (..., D_obs >= {self.obs_dim}), got {tuple(obs.shape)}"
            )
        n = self.arm.n_joints
        p = self.arm.fk(obs[..., :n])  # (..., 3)
        x = frame_coordinates(p, self.origins(obs).to(p), self.rotations)
        if self.phase_at is None:
            return x
        return torch.cat([x, obs[..., self.phase_at : self.phase_at + 1].to(x)], dim=-1)


class FrameToJointAction(nn.Module):
    """Tool-velocity control of :func:`frame_dynamics` → joint targets through DLS IK.

    The control ``u`` of the frame features is the tool's base-frame velocity, so the tool
    target is ``fk(q) + dt · u``, reached by ``ik_iters``
    :meth:`~torch_eioc.sim.arm.KinematicArm.dls_ik_step` iterations from the observed joints.

    Args:
        features: The feature map (its arm).
        dt: Step of the control (positive; the arm's ``dt`` if ``None``).
        ik_iters: DLS iterations (``>= 1``).
        damping: DLS damping (m, positive).
        posture_gain: Null-space posture gain (``>= 0``).
        max_speed: Largest tool speed (m/s) of a target, or ``None``.

    Raises:
        TypeError: If ``features`` is not a :class:`TaskFrameFeatures`.
        ValueError: If an option is out of range.
    """

    def __init__(
        self,
        features: TaskFrameFeatures,
        *,
        dt: float | None = None,
        ik_iters: int = 4,
        damping: float = 0.01,
        posture_gain: float = 0.05,
        max_speed: float | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(features, TaskFrameFeatures):
            raise TypeError(f"features must be a TaskFrameFeatures, got {type(features).__name__}")
        step = features.arm.dt if dt is None else float(dt)
        if not step > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        if isinstance(ik_iters, bool) or not isinstance(ik_iters, int) or ik_iters < 1:
            raise ValueError(f"ik_iters must be a positive int, got {ik_iters!r}")
        if not damping > 0 or not posture_gain >= 0:
            raise ValueError(
                f"damping must be positive and posture_gain >= 0, got {damping}, {posture_gain}"
            )
        if max_speed is not None and not max_speed > 0:
            raise ValueError(f"max_speed must be positive or None, got {max_speed}")
        self.features = features
        self.dt = step
        self.ik_iters = ik_iters
        self.damping = float(damping)
        self.posture_gain = float(posture_gain)
        self.max_speed = None if max_speed is None else float(max_speed)

    def applied_control(self, obs: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """The tool velocity the targets command: ``control`` speed-limited ``(..., 3)``.

        Args:
            obs: Observations ``(..., D_obs)`` (their dtype is the result's).
            control: Tool velocities ``(..., 3)``.

        Returns:
            ``u · min(1, max_speed / ‖u‖)`` (``u`` itself without a ``max_speed``).
        """
        check_last_dim("control", control, 3)
        u = control.to(obs)
        if self.max_speed is not None:
            speed = u.norm(dim=-1, keepdim=True)
            u = u * (self.max_speed / speed.clamp_min(self.max_speed))
        return u

    def tool_target(self, obs: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """The tool target ``fk(q) + dt · u`` ``(..., 3)`` (speed-limited)."""
        arm = self.features.arm
        q = obs[..., : arm.n_joints]
        return arm.fk(q) + self.dt * self.applied_control(q, control)

    def forward(
        self, obs: torch.Tensor, features: torch.Tensor, control: torch.Tensor
    ) -> torch.Tensor:
        """Joint targets ``(..., n)`` for the controls ``(..., 3)`` at observations ``obs``.

        Args:
            obs: Observations ``(..., D_obs)`` (the joints first).
            features: Their features (unused; the signature of an ``EIOCPolicy`` action map).
            control: Tool velocities ``(..., 3)``.

        Returns:
            Joint targets within the limits.
        """
        check_tensor("obs", obs)
        arm = self.features.arm
        target = self.tool_target(obs, control)
        q = obs[..., : arm.n_joints].to(target)
        for _ in range(self.ik_iters):
            q = arm.dls_ik_step(q, target, damping=self.damping, posture_gain=self.posture_gain)
        return q


def task_parameterised_ensemble(
    ensemble: CostToGoEnsemble,
    n_frames: int,
    *,
    null_precision: float = 1e-3,
    normalised: bool = True,
) -> CostToGoEnsemble:
    """Task-parameterised inference: every component as a product of its frame Gaussians.

    A component fitted on :class:`TaskFrameFeatures` ``x = [x_1, ..., x_F, z]`` (``x_j = p -
    o_j`` the tool in frame ``j`` (axis-aligned), ``z`` further features such as the phase)
    with a block-diagonal precision ``blockdiag(Λ_1, ..., Λ_F, Λ_z)`` scores the 3F frame
    coordinates as ``F`` independent observations. In a given layout they all derive from the
    one tool position ``p``, and TP-GMM inference (Calinon 2015) scores ``p`` by the product
    of the frame Gaussians, renormalised: ``N(p; m, Λ̄⁻¹)`` with ``Λ̄ = Σ_j Λ_j`` and
    ``m = Λ̄⁻¹ Σ_j Λ_j (o_j + μ_j)`` — the density of the tool given the layout, free of the
    layout-dependent constant ``½ Σ_j ‖o_j + μ_j - m‖²_{Λ_j}`` by which the frames disagree
    (which the raw density adds, and which swamps the mode evidence in an unseen layout).

    The returned ensemble has, for every component, the same mean and, over the frame
    coordinates, the precision ``P = Wᵀ Λ̄ W + ε Π`` with ``W = [Λ̄⁻¹ Λ_1, ..., Λ̄⁻¹ Λ_F]``
    (``(3, 3F)``, so ``W (x - μ) = p - m`` for every ``x`` of any layout) and ``Π`` the
    projector on the null space of ``W``; ``ε = null_precision · det(W Wᵀ)^{-1/(3F-3)}``
    makes ``det P = det Λ̄ · null_precision^{3F-3}`` for every component. So, for every ``x``
    that a layout allows, its costs are ``-log N(p; m_k, Λ̄_k⁻¹) - log N(z; μ_z, Λ_z⁻¹)``
    up to one constant shared by all components (and ``½ ε ‖Π (x - μ)‖²``, below
    ``null_precision`` times the squared distances): mode costs, beliefs, responsibilities
    and the LQ controls of the ensemble are those of the product model. The weights, modes and
    members are kept; the other features ``z`` keep their blocks.

    With ``normalised=False`` the components are the paper's unnormalised quadratic
    cost-to-go functions of eq. (15) instead, ``½ ‖p - m_k‖²_{Λ̄_k} + ½ ‖z - μ_z‖²_{Λ_z}``, up
    to one constant shared by all components: ``ε_k`` is chosen per component so that every
    component has the same determinant (the smallest ``ε_k`` is ``null_precision``), so the
    log-normalisers ``½ log det(2π P_k⁻¹)`` cancel. Mode costs are then the paper's
    ``-log Σ_k w_k e^{-J_k}`` (weights within the mode): a tighter model is not rewarded with
    a lower cost where two modes predict the same motion, which would bias the belief filter
    (eq. 13) during shared segments.

    Args:
        ensemble: An ensemble on ``3F + k`` features whose precisions are block-diagonal with
            ``3 × 3`` frame blocks first (e.g. fitted with ``EIOCConfig(blocks=(3,) * F +
            (1,))``).
        n_frames: Number of frames ``F >= 2``.
        null_precision: Precision (positive, small) given to the feature directions that no
            tool position reaches.
        normalised: Product densities (``True``) or the unnormalised quadratics (``False``).

    Returns:
        The product-of-Gaussians ensemble on the same features (float64 internally, cast back).

    Raises:
        TypeError: If ``ensemble`` is not a :class:`~torch_eioc.ensemble.CostToGoEnsemble`.
        ValueError: If the dimensions or the block structure do not match ``n_frames``.
    """
    from torch_eioc.cost import QuadraticCostToGo
    from torch_eioc.ensemble import CostToGoEnsemble

    if not isinstance(ensemble, CostToGoEnsemble):
        raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 2:
        raise ValueError(f"n_frames must be an int >= 2, got {n_frames!r}")
    if not null_precision > 0:
        raise ValueError(f"null_precision must be positive, got {null_precision}")
    comps = ensemble.components
    d, dim = 3 * n_frames, comps.dim
    if dim < d:
        raise ValueError(f"the ensemble has {dim} features, fewer than 3 * n_frames = {d}")
    with torch.no_grad():
        cov = comps.covariance().to(torch.float64)  # (K, D, D)
        frame_cov = cov[:, :d, :d]
        # (K, F, 3, F, 3) -> the F diagonal 3 x 3 blocks (K, F, 3, 3)
        grid = frame_cov.reshape(-1, n_frames, 3, n_frames, 3)
        diag = torch.diagonal(grid, dim1=1, dim2=3).permute(0, 3, 1, 2)  # (K, F, 3, 3)
        eye_f = torch.eye(n_frames, dtype=torch.bool, device=cov.device)
        off = grid.masked_fill(eye_f[None, :, None, :, None], 0.0)
        scale = frame_cov.abs().amax().clamp_min(1e-300)
        leak = torch.cat([off.flatten(1), cov[:, :d, d:].flatten(1)], 1).abs()
        if bool((leak > 1e-9 * scale).any()):
            raise ValueError(
                "ensemble must have block-diagonal covariances with 3 x 3 frame blocks first "
                "(fit with EIOCConfig(blocks=(3,) * n_frames + ...))"
            )
        blocks = torch.cholesky_inverse(torch.linalg.cholesky(diag))  # (K, F, 3, 3) Λ_j
        total = blocks.sum(1)  # (K, 3, 3) Λ̄
        gains = torch.linalg.solve(total.unsqueeze(1), blocks)  # (K, F, 3, 3) Λ̄⁻¹ Λ_j
        w = gains.permute(0, 2, 1, 3).reshape(-1, 3, d)  # (K, 3, 3F)
        wwt = w @ w.transpose(-1, -2)  # (K, 3, 3)
        pinv = torch.linalg.solve(wwt, w).transpose(-1, -2)  # (K, 3F, 3) W⁺ = Wᵀ (W Wᵀ)⁻¹
        eye = torch.eye(d, dtype=torch.float64, device=cov.device)
        null = eye - pinv @ w  # (K, 3F, 3F) Π
        log_det_wwt = torch.linalg.slogdet(wwt)[1]  # (K,)
        if normalised:  # det P_k = det Λ̄_k · null_precision^(3F-3)
            log_eps = math.log(null_precision) - log_det_wwt / (d - 3)  # (K,)
        else:  # det P_k · det Λ_z,k equal for all k, the smallest ε_k = null_precision
            rest = (  # log det Λ_z of the other features
                -torch.linalg.slogdet(cov[:, d:, d:])[1]
                if dim > d
                else torch.zeros_like(log_det_wwt)
            )
            log_pdet = torch.linalg.slogdet(total)[1] + log_det_wwt + rest  # (K,)
            log_eps = math.log(null_precision) + (log_pdet.max() - log_pdet) / (d - 3)
        eps = log_eps.exp()
        # P⁻¹ = W⁺ Λ̄⁻¹ W⁺ᵀ + Π / ε (P's two parts act on complementary subspaces)
        new_cov = cov.clone()
        new_cov[:, :d, :d] = (
            pinv @ torch.linalg.solve(total, pinv.transpose(-1, -2)) + null / eps[:, None, None]
        )
        result = QuadraticCostToGo.from_moments(
            comps.mean.detach().to(torch.float64),
            new_cov,
            comps.log_weights().detach().to(torch.float64).exp(),
            mode_index=comps.mode_index,
            member_index=comps.member_index,
            scale_floor=min(comps.scale_floor, 1e-9),
        )
    return CostToGoEnsemble(result.to(comps.mean.dtype))
