"""Defaults for a new task: how far one control step goes, and a control cost that goes far enough.

The one-step controller of eq. (6), ``u = argmin ½ uᵀ R u + J_k(f(x) + B u)``, for one
quadratic component ``J_k = ½‖x' − μ_k‖²_{Λ_k}`` moves the predicted next state
``f(x) + B u`` from ``f(x)`` towards ``μ_k`` by

    ``f + B u − μ_k = (I − G_k) (f − μ_k)``,  ``G_k = B (R + Bᵀ Λ_k B)⁻¹ Bᵀ Λ_k``,

(by Woodbury ``G_k = M (M + S_k)⁻¹`` with ``M = B R⁻¹ Bᵀ`` and ``S_k = Λ_k⁻¹``). The non-zero
eigenvalues of ``G_k`` are those of ``(R + H_k)⁻¹ H_k`` with ``H_k = Bᵀ Λ_k B``, each in
``[0, 1)``: the fraction of the gap that one step closes along each control direction (the
*per-step gain*; with a phase feature, ``Λ_k`` of the state block is the precision of the
component conditioned on the phase, because ``B`` has no phase row). When the gain is small, a
closed loop lags behind the demonstrations' phase: a control cost chosen without looking at the
data (``R = I``) often gives gains of a few tenths on a new task.

:func:`step_gain` computes the gains, :func:`warn_if_small_gain` warns when the typical one is
small, and :func:`control_cost_for_gain` returns the factor ``c`` such that with ``c · R`` the
weighted median gain over the components equals a target (default ``0.9``: each step closes
90% of the gap to the component it is drawn to), derived from the fitted ensemble, i.e. from
the demonstrations' spread. Use it for the controller's dynamics, e.g.
``LinearDynamics(A, B, c * R)``; the fit's likelihood can keep its own ``R``.
"""

from __future__ import annotations

import math
import warnings

import torch

from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = ["control_cost_for_gain", "step_gain", "typical_gain", "warn_if_small_gain"]


def _check(ensemble: CostToGoEnsemble, dynamics: PassiveDynamics) -> None:
    if not isinstance(ensemble, CostToGoEnsemble):
        raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
    if not isinstance(dynamics, PassiveDynamics):
        raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
    if dynamics.state_dim != ensemble.dim:
        raise ValueError(
            f"dynamics.state_dim ({dynamics.state_dim}) must equal the ensemble dimension "
            f"({ensemble.dim})"
        )


def _generalised_eigenvalues(ensemble: CostToGoEnsemble, dynamics: PassiveDynamics) -> torch.Tensor:
    """Eigenvalues ``λ_ki`` of ``R⁻¹ H_k`` (``H_k = Bᵀ Λ_k B``), ``(K, Du)``, ascending, ``>= 0``.

    The gain of ``c · R`` along direction ``i`` is ``λ_ki / (c + λ_ki)``.
    """
    precision = ensemble.components.precision()  # (K, D, D)
    B = dynamics.B.to(precision)  # (D, Du)
    R = dynamics.R.to(precision)  # (Du, Du)
    H = B.T @ precision @ B  # (K, Du, Du)
    chol = torch.linalg.cholesky(R)  # R = C Cᵀ: R⁻¹ H ~ C⁻¹ H C⁻ᵀ (symmetric)
    left = torch.linalg.solve_triangular(chol, H, upper=False)  # C⁻¹ H
    sym = torch.linalg.solve_triangular(chol, left.transpose(-1, -2), upper=False)
    sym = 0.5 * (sym + sym.transpose(-1, -2))
    eigenvalues: torch.Tensor = torch.linalg.eigvalsh(sym)
    return eigenvalues.clamp_min(0.0)  # (K, Du)


def step_gain(ensemble: CostToGoEnsemble, dynamics: PassiveDynamics) -> torch.Tensor:
    """Per-step gains of the one-step LQ controller towards every component.

    Args:
        ensemble: The cost-to-go ensemble over ``D`` features (``K`` components).
        dynamics: Passive dynamics over the same features (``B``, ``R``).

    Returns:
        ``(K, Du)``: the eigenvalues of ``(R + Bᵀ Λ_k B)⁻¹ Bᵀ Λ_k B`` in ascending order (the
        fraction of the gap closed by one step along each control direction), in ``[0, 1)``.

    Raises:
        TypeError: If ``ensemble`` or ``dynamics`` has the wrong type.
        ValueError: If their dimensions differ.
    """
    _check(ensemble, dynamics)
    lam = _generalised_eigenvalues(ensemble, dynamics)
    return lam / (1.0 + lam)


def _weighted_median(values: torch.Tensor, weights: torch.Tensor) -> float:
    order = torch.argsort(values)
    cum = torch.cumsum(weights[order], 0)
    idx = int(torch.searchsorted(cum, 0.5 * cum[-1]).clamp(max=values.numel() - 1))
    return float(values[order][idx])


def typical_gain(ensemble: CostToGoEnsemble, dynamics: PassiveDynamics) -> float:
    """Weighted median (component weights) of every component's mean per-step gain.

    Args:
        ensemble: The cost-to-go ensemble.
        dynamics: Passive dynamics over the same features.

    Returns:
        A number in ``[0, 1)``.
    """
    gains = step_gain(ensemble, dynamics).mean(-1)  # (K,)
    weights = ensemble.components.log_weights().exp().to(gains)
    return _weighted_median(gains.detach(), weights.detach())


def warn_if_small_gain(
    ensemble: CostToGoEnsemble, dynamics: PassiveDynamics, *, threshold: float = 0.5
) -> float:
    """Warn (``UserWarning``) when the typical per-step gain is below ``threshold``.

    Args:
        ensemble: The cost-to-go ensemble.
        dynamics: The controller's passive dynamics.
        threshold: Gain below which to warn, in ``(0, 1)``.

    Returns:
        The typical gain (:func:`typical_gain`).

    Raises:
        ValueError: If ``threshold`` is not in ``(0, 1)``.
    """
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must lie in (0, 1), got {threshold}")
    gain = typical_gain(ensemble, dynamics)
    if gain < threshold:
        c = control_cost_for_gain(ensemble, dynamics)
        warnings.warn(
            f"with this control cost R, one control step closes only {gain:.2f} of the gap to "
            f"the cost-to-go minimum (typical component); closed loops will lag behind the "
            f"demonstrations. Scaling R by {c:.3g} gives a gain of 0.9 "
            "(torch_eioc.tuning.control_cost_for_gain)",
            UserWarning,
            stacklevel=2,
        )
    return gain


def control_cost_for_gain(
    ensemble: CostToGoEnsemble, dynamics: PassiveDynamics, gain: float = 0.9
) -> float:
    """The factor ``c`` for which the controller with ``c · R`` has the typical gain ``gain``.

    The typical gain (:func:`typical_gain`) decreases strictly with ``c``; ``c`` is found by
    bisection on ``log c`` to a relative accuracy of ``1e-10``.

    Args:
        ensemble: The cost-to-go ensemble (fitted to the demonstrations).
        dynamics: Passive dynamics over the same features (its ``R`` is the unit).
        gain: Target typical per-step gain, in ``(0, 1)``.

    Returns:
        ``c > 0``.

    Raises:
        ValueError: If ``gain`` is not in ``(0, 1)`` or the ensemble has no controllable
            curvature (``Bᵀ Λ_k B = 0`` for every component).
    """
    if not 0.0 < gain < 1.0:
        raise ValueError(f"gain must lie in (0, 1), got {gain}")
    _check(ensemble, dynamics)
    lam = _generalised_eigenvalues(ensemble, dynamics).detach().double()  # (K, Du)
    weights = ensemble.components.log_weights().exp().detach().double()
    if not bool((lam > 0).any()):
        raise ValueError("the ensemble has no curvature along the control directions (B' Λ B = 0)")

    def typical(log_c: float) -> float:
        return _weighted_median((lam / (math.exp(log_c) + lam)).mean(-1), weights)

    positive = lam[lam > 0]
    lo = math.log(float(positive.min())) - 40.0
    hi = math.log(float(positive.max())) + 40.0
    if typical(lo) < gain:
        raise ValueError(
            f"no control cost reaches the gain {gain}: the typical component has too little "
            "curvature along the control directions"
        )
    while hi - lo > 1e-10:
        mid = 0.5 * (lo + hi)
        if typical(mid) > gain:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))
