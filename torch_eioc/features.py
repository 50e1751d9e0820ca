"""Feature maps: the phase feature of finite-horizon tasks.

For a finite-horizon task the cost-to-go depends on the phase ``φ ∈ [0, 1]`` (section 3.1 and
footnote 1). Appending ``φ`` to the state lets every local quadratic model depend on it; the
phase evolves deterministically, ``φ' = φ + 1/T``, so the augmented passive dynamics are
``[f(x), φ + 1/T]`` with no control acting on ``φ`` and a small noise floor that keeps ``Σ0``
full rank. Conditioning a component on ``φ`` (Gaussian conditioning) gives a quadratic in ``x``
at every phase, ready for the LQR layer.
"""

from __future__ import annotations

import torch
from torch import nn

from torch_eioc._validation import check_float, check_int, check_last_dim, float_data
from torch_eioc.dynamics import PassiveDynamics

__all__ = ["append_phase", "phase_augmented_dynamics"]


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
