"""Phase-conditioned quadratics: the time-varying cost-to-go of eq. (5) for the Riccati layer."""

from __future__ import annotations

from typing import NamedTuple

import torch

from torch_eioc._math import LOG_2PI
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.ensemble import CostToGoEnsemble, cost_components

__all__ = ["PhaseLQRCosts", "PhaseQuadratic", "phase_lqr_costs", "quadratic_at_phase"]


def _select(
    comps: QuadraticCostToGo, mode: int | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Means ``(K', D)``, Cholesky factors ``(K', D, D)`` and log-weights ``(K',)`` of a mode.

    All components with their global weights if ``mode`` is ``None``; otherwise those of the
    mode with the weights renormalised within it.
    """
    chol = comps.scale_tril()
    log_w = comps.log_weights()
    if mode is None:
        return comps.mean, chol, log_w
    if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode < comps.n_modes:
        raise ValueError(f"mode must be an integer in [0, {comps.n_modes}), got {mode!r}")
    idx = (comps.mode_index == mode).nonzero().squeeze(-1)  # (K_s,)
    return comps.mean[idx], chol[idx], torch.log_softmax(log_w[idx], -1)


class PhaseQuadratic(NamedTuple):
    """Components of an ensemble over ``[x, φ]`` conditioned on the phase ``φ``.

    ``J_k(x | φ) = ½ (x - mean_k)ᵀ precision_k (x - mean_k) + ½ log det(2π precision_k⁻¹)`` and
    ``log_weight_k = log w_k + log N(φ; μ_φ,k, S_φφ,k)``, so that
    ``-logsumexp_k(log_weight_k - J_k(x | φ)) = J*([x, φ])`` (the joint is reproduced exactly).

    Attributes:
        mean: Conditional means ``(..., K, D-1)``.
        precision: Conditional precisions ``(..., K, D-1, D-1)``; they equal the ``x`` block of
            the joint precision and do not depend on ``φ`` (an expanded view).
        log_weight: Phase-updated, unnormalised log-weights ``(..., K)``.
    """

    mean: torch.Tensor
    precision: torch.Tensor
    log_weight: torch.Tensor

    def cost(self, x: torch.Tensor) -> torch.Tensor:
        """Mixture cost ``-logsumexp_k(log_weight_k - J_k(x | φ))``.

        Args:
            x: States ``(..., D-1)`` (batch shape broadcasting with the phase's).

        Returns:
            Costs ``(...)``; equal to ``J*([x, φ])`` of the original ensemble.
        """
        diff = x.unsqueeze(-2) - self.mean  # (..., K, D-1)
        maha = (diff.unsqueeze(-2) @ self.precision @ diff.unsqueeze(-1)).squeeze(-1).squeeze(-1)
        half_logdet = torch.linalg.cholesky(self.precision).diagonal(dim1=-2, dim2=-1).log().sum(-1)
        costs = 0.5 * maha - half_logdet + 0.5 * diff.shape[-1] * LOG_2PI  # (..., K)
        return -torch.logsumexp(self.log_weight - costs, dim=-1)


def quadratic_at_phase(
    ensemble: CostToGoEnsemble | QuadraticCostToGo,
    phase: torch.Tensor,
    *,
    mode: int | None = None,
) -> PhaseQuadratic:
    """Condition every component of an ensemble over ``[x, φ]`` on the phase (last feature).

    Gaussian conditioning of each ``N([x, φ]; μ_k, S_k)``:
    ``mean = μ_x + S_xφ / S_φφ (φ - μ_φ)``, covariance ``S_xx - S_xφ S_φx / S_φφ`` (whose inverse is
    the ``x`` block ``Λ_xx`` of the joint precision, returned as ``precision``), and the
    log-weight updated by the phase marginal, ``log w_k + log N(φ; μ_φ, S_φφ)``. This turns the
    time-invariant ensemble over ``[x, φ]`` into the time-varying quadratic cost-to-go of eq. (5)
    at every phase, ready for eq. (6) or the Riccati recursion.

    Args:
        ensemble: Ensemble (or components) over ``D`` features, the phase last (``D >= 2``).
        phase: Phases ``(...)``.
        mode: Restrict to this mode's components (``K`` becomes ``K_s``), with weights
            renormalised within the mode before the phase update; all components if ``None``.

    Returns:
        A :class:`PhaseQuadratic` with ``mean (..., K, D-1)``, ``precision (..., K, D-1, D-1)``
        and ``log_weight (..., K)``.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: If ``D < 2``, ``mode`` is out of range, or a phase is outside ``[0, 1]``.
    """
    from torch_eioc.features import check_phase

    comps = cost_components(ensemble, "ensemble")
    out = phase.dtype if isinstance(phase, torch.Tensor) and phase.is_floating_point() else None
    phase = check_phase("phase", phase, comps.mean.dtype)
    out = comps.mean.dtype if out is None else out
    if comps.dim < 2:
        raise ValueError(f"the ensemble must have D >= 2 features ([x, φ]), got D={comps.dim}")
    sel_mean, sel_chol, sel_log_w = _select(comps, mode)
    cov = sel_chol @ sel_chol.mT  # (K, D, D)
    precision = torch.cholesky_inverse(sel_chol)[:, :-1, :-1]  # (K, D-1, D-1)
    s_xp = cov[:, :-1, -1]  # (K, D-1)
    s_pp = cov[:, -1, -1]  # (K,)
    mu_x, mu_p = sel_mean[:, :-1], sel_mean[:, -1]
    ph = phase.to(sel_mean).unsqueeze(-1)  # (..., 1)
    offset = ph - mu_p  # (..., K)
    mean = mu_x + (s_xp / s_pp.unsqueeze(-1)) * offset.unsqueeze(-1)  # (..., K, D-1)
    log_marg = -0.5 * (offset.square() / s_pp + s_pp.log() + LOG_2PI)  # (..., K)
    return PhaseQuadratic(
        mean.to(out),
        precision.expand(*phase.shape, *precision.shape).to(out),
        (sel_log_w + log_marg).to(out),
    )


class PhaseLQRCosts(NamedTuple):
    """Tracking costs for :func:`solve_lqr` from the most responsible component per phase.

    Attributes:
        Q: Stage weights ``(..., T, D-1, D-1)``.
        r: Stage references ``(..., T, D-1)``.
        Q_T: Terminal weight ``(..., D-1, D-1)``.
        r_T: Terminal reference ``(..., D-1)``.
        component: Index of the chosen component at every phase ``(..., T+1)`` (into the mode's
            components when a mode was given).
    """

    Q: torch.Tensor
    r: torch.Tensor
    Q_T: torch.Tensor
    r_T: torch.Tensor
    component: torch.Tensor


def phase_lqr_costs(
    ensemble: CostToGoEnsemble | QuadraticCostToGo,
    phases: torch.Tensor,
    *,
    mode: int | None = None,
) -> PhaseLQRCosts:
    """Turn a phase ensemble into time-varying quadratic tracking costs for :func:`solve_lqr`.

    At every phase ``φ_t`` the component with the largest phase-updated weight (see
    :func:`quadratic_at_phase`) is taken and its conditional precision and mean become
    ``(Q_t, r_t)``: the "most probable cost-to-go model" of Sec. 4.3, used as the tracking cost
    of the Riccati recursion (footnote 1). This is a heuristic: the learned quadratics are
    cost-to-go functions, used here as stage costs; the last phase gives the terminal cost.

    Args:
        ensemble: Ensemble (or components) over ``[x, φ]`` (phase last).
        phases: Phases ``(..., T+1)`` with ``T >= 1``, e.g. ``linspace(0, 1, T + 1)``.
        mode: Restrict to this mode's components; all components if ``None``.

    Returns:
        A :class:`PhaseLQRCosts` with ``Q (..., T, D-1, D-1)``, ``r (..., T, D-1)``,
        ``Q_T``, ``r_T`` and the chosen components ``(..., T+1)``.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: If ``phases`` has fewer than two entries on its last axis, or see
            :func:`quadratic_at_phase`.
    """
    from torch_eioc.features import check_phase

    check_phase("phases", phases)
    if phases.dim() < 1 or phases.shape[-1] < 2:
        raise ValueError(
            f"phases must have shape (..., T+1) with T >= 1, got {tuple(phases.shape)}"
        )
    quad = quadratic_at_phase(ensemble, phases, mode=mode)
    best = quad.log_weight.argmax(-1)  # (..., T+1)
    idx = best[..., None, None]
    mean = quad.mean.gather(-2, idx.expand(*best.shape, 1, quad.mean.shape[-1])).squeeze(-2)
    prec_idx = idx.unsqueeze(-1).expand(*best.shape, 1, *quad.precision.shape[-2:])
    prec = quad.precision.gather(-3, prec_idx).squeeze(-3)  # (..., T+1, n, n)
    return PhaseLQRCosts(
        prec[..., :-1, :, :], mean[..., :-1, :], prec[..., -1, :, :], mean[..., -1, :], best
    )
