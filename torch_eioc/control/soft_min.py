"""The soft-min controller of eq. (11)."""

from __future__ import annotations

import torch

from torch_eioc.control.solver import MixtureSolver
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = ["soft_min_control"]


def soft_min_control(
    ensemble: CostToGoEnsemble,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    *,
    iterations: int = 0,
) -> torch.Tensor:
    """Soft-min controller of eq. (11): ``u = -R⁻¹ Bᵀ ∇J*(x⁺)``.

    Implements eq. (4) with the ensemble cost-to-go of eq. (10), whose gradient is the
    responsibility-weighted sum of local impedance terms, ``∇J*(x) = Σ_k r_k(x) Λ_k (x - μ_k)``
    (eq. 11, :meth:`CostToGoEnsemble.grad`). The paper writes ``R⁻¹ B``; with ``B`` of shape
    ``(D, Du)`` the dimensionally consistent form is ``R⁻¹ Bᵀ``.

    The next state ``x⁺`` at which the gradient is taken is a choice the paper leaves open. With
    ``iterations = 0`` (default) it is the passive next state ``x⁺ = f(x)``: an explicit,
    closed-form controller. With ``iterations = n > 0`` it is refined by ``n`` Picard
    (fixed-point) steps ``x⁺ ← f(x) + B u(x⁺)``, which approach the implicit Bellman control
    ``u = -R⁻¹ Bᵀ ∇J*(f(x) + B u)`` (the stationarity condition of
    :func:`~torch_eioc.control.lq_control` with the whole ensemble) when the map is a
    contraction, e.g. for small ``B R⁻¹ Bᵀ Λ``; no damping or convergence check is applied.
    Computed by :meth:`~torch_eioc.control.MixtureSolver.soft_min` (the gradient of its
    quadratics at ``u``).

    Args:
        ensemble: The cost-to-go ensemble over states of dimension ``D``.
        dynamics: Passive dynamics with the same ``D`` and control dimension ``Du``.
        x: Current states ``(..., D)``.
        iterations: Number of fixed-point refinements of ``x⁺`` (``>= 0``).

    Returns:
        Controls ``(..., Du)``, differentiable in ``x`` and the ensemble parameters.

    Raises:
        TypeError: If an argument has the wrong type, or ``x`` lacks the ensemble's dtype
            and device.
        ValueError: If ``x`` does not have shape ``(..., D)`` or ``iterations`` is negative.
    """
    if not isinstance(ensemble, CostToGoEnsemble):
        raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
    return MixtureSolver(ensemble, dynamics).soft_min(x, iterations=iterations)
