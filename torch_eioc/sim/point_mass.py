"""A planar point mass with two demonstrated modes: pass an obstacle on the left or the right.

The smallest task with a latent mode that the state alone does not reveal at the start: every
demonstration starts near the origin and ends near the goal ``(1, 0)``, but half of them swing
through ``(0.5, +h)`` and half through ``(0.5, -h)``. The dynamics are a velocity-controlled
integrator ``x' = x + dt·u`` (``f = identity``, ``B = dt·I``), so the demonstrations are optimal
for a time-varying quadratic cost-to-go per mode.

The task's geometry: the goal :data:`GOAL` ``(1, 0)`` and a disk-shaped obstacle centred at
:data:`OBSTACLE` ``(0.5, 0)`` of radius ``detour / 2`` (the gymnasium environment of
:mod:`torch_eioc.sim.point_mass_env` ends an episode that enters it as a failure). LeRobot
policies that need an environment state (ACT, Diffusion) read
:func:`point_mass_environment_state`, the goal and obstacle relative to the point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torch_eioc._validation import Spec, validate_fields
from torch_eioc.data import Demonstrations
from torch_eioc.dynamics import LinearDynamics

__all__ = [
    "GOAL",
    "OBSTACLE",
    "PointMassConfig",
    "point_mass_demonstrations",
    "point_mass_dynamics",
    "point_mass_environment_state",
]

#: Goal position of the task.
GOAL = (1.0, 0.0)
#: Centre of the obstacle; its radius is ``detour / 2``.
OBSTACLE = (0.5, 0.0)


@dataclass(frozen=True)
class PointMassConfig:
    """Settings of the two-mode point-mass task.

    Attributes:
        n_per_mode: Demonstrations per mode (positive).
        horizon: Number of transitions ``T`` per demonstration (at least 2).
        detour: Lateral offset ``h`` of the via point (positive).
        noise_std: Standard deviation of the state noise added to every frame (non-negative).
        dt: Control period in seconds (positive).
    """

    n_per_mode: int = 20
    horizon: int = 30
    detour: float = 0.5
    noise_std: float = 0.01
    dt: float = 0.05

    def __post_init__(self) -> None:
        """Validate the fields against :data:`_SPECS`.

        Raises:
            TypeError: Naming a field of the wrong type.
            ValueError: Naming a field out of range.
        """
        validate_fields(self, _SPECS)


_SPECS = {
    "n_per_mode": Spec("int", low=1),
    "horizon": Spec("int", low=2),
    "detour": Spec("float", low=0, low_open=True),
    "noise_std": Spec("float", low=0),
    "dt": Spec("float", low=0, low_open=True),
}


def _check_cfg(cfg: object) -> PointMassConfig:
    if not isinstance(cfg, PointMassConfig):
        raise TypeError(f"cfg must be a PointMassConfig, got {type(cfg).__name__}")
    return cfg


def point_mass_dynamics(
    cfg: PointMassConfig, *, dtype: torch.dtype = torch.float64, device: torch.device | None = None
) -> LinearDynamics:
    """Velocity-controlled planar point mass ``x' = x + dt·u`` with ``R = I``.

    Args:
        cfg: Task settings (``dt``).
        dtype: Floating dtype of the buffers.
        device: Device of the buffers.

    Returns:
        The passive dynamics, with the default noise ``Σ0 = B R⁻¹ Bᵀ + 1e-6·I``.
    """
    cfg = _check_cfg(cfg)
    eye = torch.eye(2, dtype=dtype, device=device)
    return LinearDynamics(eye, cfg.dt * eye, eye)


def point_mass_environment_state(positions: torch.Tensor) -> torch.Tensor:
    """The environment state of the point-mass task: goal and obstacle relative to the point.

    ``[GOAL - p, OBSTACLE - p]``, what :class:`~torch_eioc.sim.point_mass_env.PointMassEnv`
    emits as ``observation["environment_state"]`` (LeRobot's ``observation.environment_state``).

    Args:
        positions: Positions ``p`` of shape ``(..., 2)``, floating point.

    Returns:
        ``(..., 4)`` in the dtype and on the device of ``positions``.

    Raises:
        TypeError: If ``positions`` is not a floating-point tensor.
        ValueError: If its last dimension is not 2.
    """
    if not isinstance(positions, torch.Tensor) or not positions.is_floating_point():
        got = positions.dtype if isinstance(positions, torch.Tensor) else type(positions).__name__
        raise TypeError(f"positions must be a floating-point tensor, got {got}")
    if positions.dim() < 1 or positions.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., 2), got {tuple(positions.shape)}")
    anchors = positions.new_tensor([GOAL, OBSTACLE])  # (2, 2)
    return (anchors - positions.unsqueeze(-2)).flatten(-2)  # (..., 4)


def point_mass_demonstrations(
    cfg: PointMassConfig,
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> tuple[Demonstrations, torch.Tensor]:
    """Sample demonstrations of both modes.

    Each path is ``p(φ) = (φ, ±h sin(π φ) + a sin(2π φ))`` over the phase ``φ ∈ [0, 1]``, with a
    random start offset, amplitude jitter ``a`` and Gaussian state noise.

    Args:
        cfg: Task settings.
        generator: Random generator (seeded by the caller for reproducibility).
        dtype: Floating dtype of the result.

    Returns:
        ``(demos, modes)``: demonstrations with states ``(2 n, T+1, 2)`` and actions
        ``(2 n, T, 2)`` (velocities), and the true mode of each, long ``(2 n,)`` (0 = left).
    """
    cfg = _check_cfg(cfg)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator or None, got {type(generator).__name__}"
        )
    n = 2 * cfg.n_per_mode
    modes = torch.arange(n) % 2  # (N,)
    sign = 1.0 - 2.0 * modes.to(dtype)  # (N,)
    phase = torch.linspace(0.0, 1.0, cfg.horizon + 1, dtype=dtype)  # (T+1,)
    jitter = 0.05 * torch.randn(n, 1, generator=generator, dtype=dtype)
    start = 0.02 * torch.randn(n, 1, 2, generator=generator, dtype=dtype)
    px = phase.expand(n, -1)
    py = sign[:, None] * cfg.detour * torch.sin(math.pi * phase) + jitter * torch.sin(
        2 * math.pi * phase
    )
    blend = (1.0 - phase)[None, :, None]
    states = torch.stack([px, py], -1) + blend * start  # (N, T+1, 2)
    states = states + cfg.noise_std * torch.randn(states.shape, generator=generator, dtype=dtype)
    actions = (states[:, 1:] - states[:, :-1]) / cfg.dt  # (N, T, 2)
    demos = Demonstrations(
        states=states,
        actions=actions,
        phase=phase,
        state_names=("x", "y"),
        action_names=("vx", "vy"),
        fps=1.0 / cfg.dt,
    )
    return demos, modes
