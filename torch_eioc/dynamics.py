"""Passive dynamics and the transition likelihood of eqs. (3) and (7).

The agent follows the control-affine dynamics of eq. (1) with Gaussian noise,
``x' = f(x) + B u + N(0, Σ0)``, and the control cost ``½ uᵀ R u``. For the linearly solvable
formulation the noise is ``Σ0 = σ² B R⁻¹ Bᵀ``, which is rank-deficient whenever ``B`` has fewer
columns than the state has dimensions (e.g. a pendulum's angle is not actuated). We add a
documented floor, ``Σ0 = σ² B R⁻¹ Bᵀ + floor·I`` (default ``floor = 1e-6``), so that the passive
density ``P0(x'|x) = N(x'; f(x), Σ0)`` exists; everything else is computed in covariance form and
never inverts ``Σ0`` per component.

For one component ``J_k(x) = ½‖x - μ_k‖²_{Λ_k} + ½ log det(2π S_k)`` (``S_k = Λ_k⁻¹``) the product
of Gaussians identity gives eq. (3) in closed form (eq. 7):

    P_k(x'|x) = P0(x'|x) e^{-J_k(x')} / Z_k(x) = N(x'; y_k, Z_k),
    Z_k(x) = ∫ P0(x'|x) e^{-J_k(x')} dx' = N(f(x); μ_k, Σ0 + S_k),
    y_k = f + Σ0 (Σ0 + S_k)⁻¹ (μ_k - f),     Z_k = Σ0 - Σ0 (Σ0 + S_k)⁻¹ Σ0.

With the ensemble ``J* = -log Σ_k w_k e^{-J_k}`` eq. (3) becomes a mixture of experts,
``P(x'|x) = Σ_k π_k(x) P_k(x'|x)`` with gates ``π_k(x) ∝ w_k Z_k(x)``. The MaxEnt limit
``Σ0 → ∞`` is the plain Gaussian ``N(x'; μ_k, S_k)``; Proposition 1 (eq. 17) is the bound
``log P_k(x'|x) >= log N(x'; μ_k, S_k) - ½‖x' - f(x)‖²_{Σ0⁻¹}``, whose gap
``½ log(|Σ0 + S_k| / |Σ0|) + ½‖f - μ_k‖²_{(Σ0 + S_k)⁻¹}`` vanishes as ``Σ0`` grows.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from torch_eioc._validation import check_finite, check_last_dim, check_tensor, segment_logsumexp
from torch_eioc.cost import QuadraticCostToGo, mahalanobis
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = [
    "LinearDynamics",
    "PassiveDynamics",
    "log_partition",
    "maxent_log_likelihood",
    "maxent_lower_bound",
    "transition_log_likelihood",
    "transition_moments",
]

_LOG_2PI = math.log(2.0 * math.pi)
_REDUCTIONS = ("components", "global", "member", "mode")


def _check_pd(name: str, matrix: torch.Tensor) -> torch.Tensor:
    """Cholesky factor of a symmetric positive-definite matrix, or a ``ValueError`` naming it."""
    if not torch.allclose(matrix, matrix.transpose(-1, -2), rtol=1e-6, atol=1e-10):
        raise ValueError(f"{name} must be symmetric")
    chol: torch.Tensor
    chol, info = torch.linalg.cholesky_ex(matrix)
    if bool((info > 0).any()):
        eig = torch.linalg.eigvalsh(matrix).min().item()
        raise ValueError(f"{name} must be positive definite, smallest eigenvalue is {eig:.3g}")
    return chol


class PassiveDynamics(nn.Module):
    """Control-affine stochastic dynamics ``x' = f(x) + B u + N(0, Σ0)`` of eq. (1).

    Attributes:
        B: Buffer ``(D, Du)``, the constant input gain.
        R: Buffer ``(Du, Du)``, the control cost weight (positive definite).
        noise_cov: Buffer ``(D, D)``, ``Σ0`` (positive definite).
        control_cov: Buffer ``(D, D)``, ``B R⁻¹ Bᵀ``.
    """

    B: torch.Tensor
    R: torch.Tensor
    noise_cov: torch.Tensor
    noise_scale_tril: torch.Tensor
    control_cov: torch.Tensor

    def __init__(
        self,
        f: Callable[[torch.Tensor], torch.Tensor] | nn.Module,
        B: torch.Tensor,
        R: torch.Tensor,
        *,
        noise_cov: torch.Tensor | None = None,
        sigma2: float = 1.0,
        floor: float = 1e-6,
    ) -> None:
        """Define the dynamics.

        Args:
            f: Passive dynamics mapping ``(..., D)`` to ``(..., D)``; an ``nn.Module`` is
                registered as a submodule (so it moves with ``.to()``).
            B: Input gain of shape ``(D, Du)``.
            R: Control cost weight of shape ``(Du, Du)``, symmetric positive definite.
            noise_cov: ``Σ0`` of shape ``(D, D)``; if ``None``, ``σ² B R⁻¹ Bᵀ + floor·I``.
            sigma2: Noise scale ``σ²`` of the default ``Σ0`` (positive).
            floor: Ridge of the default ``Σ0`` (positive), making it full rank.

        Raises:
            ValueError: On wrong shapes, a non-PD ``R`` or ``noise_cov``, or non-positive
                ``sigma2`` / ``floor``.
        """
        super().__init__()
        if not callable(f):
            raise TypeError(f"f must be callable, got {type(f).__name__}")
        check_tensor("B", B)
        check_tensor("R", R)
        if B.dim() != 2:
            raise ValueError(f"B must have shape (D, Du), got {tuple(B.shape)}")
        dim, n_u = B.shape
        if R.shape != (n_u, n_u):
            raise ValueError(f"R must have shape (Du, Du) = {(n_u, n_u)}, got {tuple(R.shape)}")
        check_finite("B", B)
        check_finite("R", R)
        r_chol = _check_pd("R", R)
        self.f_module: nn.Module | None = f if isinstance(f, nn.Module) else None
        self._f: Callable[[torch.Tensor], torch.Tensor] | None = (
            None if isinstance(f, nn.Module) else f
        )
        self.register_buffer("B", B.detach().clone())
        self.register_buffer("R", R.detach().clone())
        control_cov = B @ torch.cholesky_solve(B.T, r_chol)  # (D, D)
        control_cov = 0.5 * (control_cov + control_cov.T)
        self.register_buffer("control_cov", control_cov)
        if noise_cov is None:
            if not sigma2 > 0 or not floor > 0:
                raise ValueError(f"sigma2 and floor must be positive, got {sigma2} and {floor}")
            noise_cov = sigma2 * control_cov + floor * torch.eye(
                dim, dtype=B.dtype, device=B.device
            )
        else:
            check_tensor("noise_cov", noise_cov)
            if noise_cov.shape != (dim, dim):
                raise ValueError(
                    f"noise_cov must have shape (D, D) = {(dim, dim)}, got {tuple(noise_cov.shape)}"
                )
            check_finite("noise_cov", noise_cov)
        chol = _check_pd("noise_cov", noise_cov)
        self.register_buffer("noise_cov", noise_cov.detach().clone())
        self.register_buffer("noise_scale_tril", chol)
        self.sigma2 = float(sigma2)
        self.floor = float(floor)

    @property
    def state_dim(self) -> int:
        """State dimension ``D``."""
        return int(self.B.shape[0])

    @property
    def control_dim(self) -> int:
        """Control dimension ``Du``."""
        return int(self.B.shape[1])

    def passive(self, x: torch.Tensor) -> torch.Tensor:
        """Passive (uncontrolled, noise-free) next state ``f(x)``.

        Args:
            x: States of shape ``(..., D)``.

        Returns:
            Next states of shape ``(..., D)``.
        """
        check_last_dim("x", x, self.state_dim)
        fn = self.f_module if self.f_module is not None else self._f
        assert fn is not None
        out = fn(x)
        if out.shape != x.shape:
            raise ValueError(
                f"f must map (..., D) to (..., D), got {tuple(out.shape)} for {tuple(x.shape)}"
            )
        return out

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Noise-free controlled step ``f(x) + B u`` of eq. (1).

        Args:
            x: States of shape ``(..., D)``.
            u: Controls of shape ``(..., Du)``.

        Returns:
            Next states of shape ``(..., D)``.
        """
        check_last_dim("u", u, self.control_dim)
        return self.passive(x) + u @ self.B.T

    def passive_log_prob(self, x: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """``log P0(x'|x) = log N(x'; f(x), Σ0)``.

        Args:
            x: States of shape ``(..., D)``.
            x_next: Next states of shape ``(..., D)``.

        Returns:
            Log-densities of shape ``(...)``.
        """
        check_last_dim("x_next", x_next, self.state_dim)
        return _gaussian_log_prob(x_next - self.passive(x), self.noise_scale_tril)

    def extra_repr(self) -> str:
        """Summary shown by ``print(module)``."""
        return f"state_dim={self.state_dim}, control_dim={self.control_dim}, floor={self.floor}"


class LinearDynamics(PassiveDynamics):
    """Linear passive dynamics ``f(x) = A x + c`` (the LQ setting of eq. 5)."""

    A: torch.Tensor
    c: torch.Tensor

    def __init__(
        self,
        A: torch.Tensor,
        B: torch.Tensor,
        R: torch.Tensor,
        *,
        c: torch.Tensor | None = None,
        noise_cov: torch.Tensor | None = None,
        sigma2: float = 1.0,
        floor: float = 1e-6,
    ) -> None:
        """Define ``x' = A x + c + B u + N(0, Σ0)``.

        Args:
            A: State matrix of shape ``(D, D)``.
            B: Input gain of shape ``(D, Du)``.
            R: Control cost weight of shape ``(Du, Du)``.
            c: Drift of shape ``(D,)``; zero if ``None``.
            noise_cov: See :class:`PassiveDynamics`.
            sigma2: See :class:`PassiveDynamics`.
            floor: See :class:`PassiveDynamics`.

        Raises:
            ValueError: On wrong shapes (and everything :class:`PassiveDynamics` checks).
        """
        check_tensor("A", A)
        check_tensor("B", B)
        dim = B.shape[0] if B.dim() == 2 else -1
        if A.shape != (dim, dim):
            raise ValueError(f"A must have shape (D, D) = {(dim, dim)}, got {tuple(A.shape)}")
        super().__init__(self._linear, B, R, noise_cov=noise_cov, sigma2=sigma2, floor=floor)
        if c is None:
            c = torch.zeros(dim, dtype=A.dtype, device=A.device)
        check_tensor("c", c)
        if c.shape != (dim,):
            raise ValueError(f"c must have shape (D,) = ({dim},), got {tuple(c.shape)}")
        self.register_buffer("A", A.detach().clone())
        self.register_buffer("c", c.detach().clone())

    def _linear(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.A.T + self.c


# ---------------------------------------------------------------------- likelihoods
def _gaussian_log_prob(diff: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """``log N(diff; 0, L Lᵀ)`` for ``diff`` ``(..., D)`` and one factor ``chol`` ``(D, D)``."""
    white: torch.Tensor = torch.linalg.solve_triangular(
        chol, diff.unsqueeze(-1), upper=False
    ).squeeze(-1)
    half_logdet = torch.diagonal(chol).log().sum()
    return -0.5 * white.square().sum(-1) - half_logdet - 0.5 * diff.shape[-1] * _LOG_2PI


def _components(cost: QuadraticCostToGo | CostToGoEnsemble) -> QuadraticCostToGo:
    if isinstance(cost, CostToGoEnsemble):
        return cost.components
    if isinstance(cost, QuadraticCostToGo):
        return cost
    raise TypeError(
        f"cost must be a QuadraticCostToGo or CostToGoEnsemble, got {type(cost).__name__}"
    )


def _check_pair(
    comps: QuadraticCostToGo, dynamics: PassiveDynamics, x: torch.Tensor, x_next: torch.Tensor
) -> None:
    if not isinstance(dynamics, PassiveDynamics):
        raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
    if dynamics.state_dim != comps.dim:
        raise ValueError(
            f"dynamics.state_dim ({dynamics.state_dim}) must equal the cost dimension ({comps.dim})"
        )
    check_tensor("x", x)
    check_tensor("x_next", x_next)
    check_last_dim("x", x, comps.dim)
    check_last_dim("x_next", x_next, comps.dim)


def log_partition(
    cost: QuadraticCostToGo | CostToGoEnsemble, dynamics: PassiveDynamics, x: torch.Tensor
) -> torch.Tensor:
    """``log Z_k(x) = log ∫ P0(x'|x) e^{-J_k(x')} dx' = log N(f(x); μ_k, Σ0 + S_k)``.

    This is the denominator of eq. (3) for every component and, up to the weights, the log-gate
    of the mixture of experts.

    Args:
        cost: Components (or an ensemble) with state dimension ``D``.
        dynamics: Passive dynamics with the same ``D``.
        x: States of shape ``(..., D)``.

    Returns:
        Log-partition values of shape ``(..., K)``.
    """
    comps = _components(cost)
    _check_pair(comps, dynamics, x, x)
    f = dynamics.passive(x).reshape(-1, comps.dim)  # (N, D)
    total = dynamics.noise_cov + comps.covariance()  # (K, D, D)
    chol = torch.linalg.cholesky(total)  # (K, D, D)
    half_logdet = torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)  # (K,)
    out = mahalanobis(
        f, comps.mean, chol, scale=-0.5, offset=-half_logdet - 0.5 * comps.dim * _LOG_2PI
    )
    return out.reshape(*x.shape[:-1], comps.n_components)  # (..., K)


def _reduce(
    comps: QuadraticCostToGo,
    numerator: torch.Tensor,
    denominator: torch.Tensor | None,
    reduction: str,
) -> torch.Tensor:
    """Mixture log-likelihoods ``LSE_g(log w + num) - LSE_g(log w + den)`` over groups."""
    if reduction == "components":
        return numerator if denominator is None else numerator - denominator
    if reduction == "global":
        index, n_groups = torch.zeros_like(comps.mode_index), 1
    elif reduction == "member":
        index, n_groups = comps.member_index, comps.n_members
    elif reduction == "mode":
        index, n_groups = comps.mode_index, comps.n_modes
    else:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    log_w = comps.log_weights()
    out = segment_logsumexp(log_w + numerator, index, n_groups)
    if denominator is None:
        out = out - segment_logsumexp(log_w, index, n_groups)
    else:
        out = out - segment_logsumexp(log_w + denominator, index, n_groups)
    return out.squeeze(-1) if reduction == "global" else out


def transition_log_likelihood(
    cost: QuadraticCostToGo | CostToGoEnsemble,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    x_next: torch.Tensor,
    *,
    reduction: str = "global",
) -> torch.Tensor:
    """Exact log-likelihood ``log P(x'|x)`` of eq. (3) with quadratic cost-to-go (eq. 7).

    Computed as ``log P0(x'|x) - J_k(x') - log Z_k(x)`` (identical to ``log N(x'; y_k, Z_k)`` of
    eq. 7, see :func:`transition_moments`), which needs only Cholesky factors of ``Σ0`` and of
    ``Σ0 + S_k``.

    Args:
        cost: Components (or an ensemble) with state dimension ``D``.
        dynamics: Passive dynamics with the same ``D``.
        x: States of shape ``(..., D)``.
        x_next: Next states of shape ``(..., D)``.
        reduction: ``"components"`` gives every component's own eq. (7) likelihood ``(..., K)``;
            ``"global"`` the mixture-of-experts likelihood of the whole ensemble ``(...)``;
            ``"member"`` / ``"mode"`` the mixture restricted to each member ``(..., M)`` or mode
            ``(..., S)`` with weights renormalised within the group.

    Returns:
        Log-likelihoods of the shape given by ``reduction``.

    Raises:
        ValueError: On mismatched dimensions or an unknown ``reduction``.
    """
    comps = _components(cost)
    _check_pair(comps, dynamics, x, x_next)
    log_p0 = dynamics.passive_log_prob(x, x_next).unsqueeze(-1)  # (..., 1)
    numerator = log_p0 - comps.forward(x_next)  # (..., K)
    return _reduce(comps, numerator, log_partition(comps, dynamics, x), reduction)


def transition_moments(
    cost: QuadraticCostToGo | CostToGoEnsemble, dynamics: PassiveDynamics, x: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``y_k`` and covariance ``Z_k`` of every component's transition density (eq. 7).

    Uses the covariance form ``y = f + Σ0 (Σ0 + S)⁻¹ (μ - f)``, ``Z = Σ0 - Σ0 (Σ0 + S)⁻¹ Σ0``,
    which stays valid for a rank-deficient ``Σ0``.

    Args:
        cost: Components (or an ensemble) with state dimension ``D``.
        dynamics: Passive dynamics with the same ``D``.
        x: States of shape ``(..., D)``.

    Returns:
        ``(y, Z)`` of shapes ``(..., K, D)`` and ``(K, D, D)``.
    """
    comps = _components(cost)
    _check_pair(comps, dynamics, x, x)
    sigma0 = dynamics.noise_cov  # (D, D)
    chol = torch.linalg.cholesky(sigma0 + comps.covariance())  # (K, D, D)
    f = dynamics.passive(x)  # (..., D)
    diff = comps.mean - f.unsqueeze(-2)  # (..., K, D)
    gain_t = torch.cholesky_solve(sigma0.expand_as(chol), chol)  # (K, D, D) = (Σ0+S)⁻¹ Σ0
    y = f.unsqueeze(-2) + (diff.unsqueeze(-2) @ gain_t).squeeze(-2)  # (..., K, D)
    z = sigma0 - sigma0 @ gain_t  # (K, D, D)
    return y, 0.5 * (z + z.transpose(-1, -2))


def maxent_log_likelihood(
    cost: QuadraticCostToGo | CostToGoEnsemble, x_next: torch.Tensor, *, reduction: str = "global"
) -> torch.Tensor:
    """MaxEnt (``Σ0 → ∞``) log-likelihood ``log N(x'; μ_k, S_k) = -J_k(x')``.

    Args:
        cost: Components (or an ensemble) with state dimension ``D``.
        x_next: Next states of shape ``(..., D)``.
        reduction: As in :func:`transition_log_likelihood`; ``"global"`` gives ``-J*(x')``.

    Returns:
        Log-likelihoods of the shape given by ``reduction``.
    """
    comps = _components(cost)
    check_tensor("x_next", x_next)
    check_last_dim("x_next", x_next, comps.dim)
    return _reduce(comps, -comps.forward(x_next), None, reduction)


def maxent_lower_bound(
    cost: QuadraticCostToGo | CostToGoEnsemble,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    x_next: torch.Tensor,
) -> torch.Tensor:
    """Proposition 1 (eq. 17): ``log N(x'; μ_k, S_k) - ½‖x' - f(x)‖²_{Σ0⁻¹}`` per component.

    Every component's exact log-likelihood (eq. 7) is at least this value, and the gap vanishes
    as ``Σ0`` grows. The second term is free of ``μ, Λ``, so the MaxEnt fit maximises the bound.

    Args:
        cost: Components (or an ensemble) with state dimension ``D``.
        dynamics: Passive dynamics with the same ``D``.
        x: States of shape ``(..., D)``.
        x_next: Next states of shape ``(..., D)``.

    Returns:
        Lower bounds of shape ``(..., K)``.
    """
    comps = _components(cost)
    _check_pair(comps, dynamics, x, x_next)
    diff = x_next - dynamics.passive(x)
    white: torch.Tensor = torch.linalg.solve_triangular(
        dynamics.noise_scale_tril, diff.unsqueeze(-1), upper=False
    ).squeeze(-1)
    return -comps.forward(x_next) - 0.5 * white.square().sum(-1, keepdim=True)
