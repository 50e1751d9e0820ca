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

from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

from torch_eioc._validation import check_float, check_int, check_last_dim, check_tensor, float_data
from torch_eioc.dynamics import PassiveDynamics

if TYPE_CHECKING:
    from torch_eioc.sim.arm import KinematicArm

__all__ = [
    "ArmTaskFeatures",
    "PhaseEstimator",
    "TaskToJointAction",
    "append_phase",
    "phase_augmented_dynamics",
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
