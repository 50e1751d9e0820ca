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

from collections.abc import Callable, Mapping

import torch
from torch import nn

from torch_eioc._math import LOG_2PI
from torch_eioc._validation import (
    ValidatedModule,
    check_choice,
    check_finite,
    check_float,
    check_last_dim,
    check_loaded_tensor,
    check_overflow,
    check_tensor,
    float_data,
    result_dtype,
    segment_logsumexp,
)
from torch_eioc.cost import QuadraticCostToGo, mahalanobis
from torch_eioc.ensemble import CostToGoEnsemble, cost_components

__all__ = [
    "LinearDynamics",
    "PassiveDynamics",
    "log_partition",
    "maxent_log_likelihood",
    "maxent_lower_bound",
    "transition_log_likelihood",
    "transition_moments",
]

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


class PassiveDynamics(ValidatedModule):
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
        B, b_dtype = float_data("B", B)
        R, r_dtype = float_data("R", R)
        dtype = result_dtype(b_dtype, r_dtype)
        if noise_cov is not None:
            noise_cov, n_dtype = float_data("noise_cov", noise_cov)
            dtype = result_dtype(dtype, n_dtype)
            noise_cov = noise_cov.to(dtype)
        B, R = B.to(dtype), R.to(dtype)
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
        sigma2 = check_float("sigma2", sigma2, low=0, low_open=True)
        floor = check_float("floor", floor, low=0, low_open=True)
        if noise_cov is None:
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

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the buffers (the module's dtype)."""
        return self.B.dtype

    def _states(self, name: str, x: object) -> tuple[torch.Tensor, torch.dtype]:
        value, out = float_data(name, x, self.dtype)
        check_last_dim(name, value, self.state_dim)
        return value, out

    def _f_of(self, x: torch.Tensor) -> torch.Tensor:
        """``f(x)`` for validated states in the module dtype; checks what ``f`` returns."""
        fn = self.f_module if self.f_module is not None else self._f
        assert fn is not None
        out = fn(x)
        if not isinstance(out, torch.Tensor) or out.shape != x.shape:
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(f"f must map (..., D) to (..., D), got {got} for {tuple(x.shape)}")
        bad = ~torch.isfinite(out)
        if bool(bad.any()):
            index = tuple(int(i) for i in bad.nonzero()[0])
            raise ValueError(
                f"the dynamics' f returned a non-finite value ({out[index].item()}) at index "
                f"{index} for finite states; check f (e.g. its parameters) or the states' range"
            )
        return out.to(self.dtype)

    def passive(self, x: torch.Tensor) -> torch.Tensor:
        """Passive (uncontrolled, noise-free) next state ``f(x)``.

        Args:
            x: Finite states of shape ``(..., D)``; the result has ``x``'s floating dtype (an
                integer ``x`` is promoted to the module's dtype), ``f`` runs in the module's.

        Returns:
            Next states of shape ``(..., D)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` is not ``(..., D)`` or not finite, or ``f`` returns a tensor of
                another shape or non-finite values.
        """
        value, out = self._states("x", x)
        return self._f_of(value).to(out)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Noise-free controlled step ``f(x) + B u`` of eq. (1).

        Args:
            x: Finite states of shape ``(..., D)``.
            u: Finite controls of shape ``(..., Du)``.

        Returns:
            Next states of shape ``(..., D)`` in the promoted dtype of ``x`` and ``u``.

        Raises:
            TypeError: If an argument is not a real tensor.
            ValueError: If a shape is wrong or an entry is not finite (see :meth:`passive`).
        """
        value, out = self._states("x", x)
        u_value, u_out = float_data("u", u, self.dtype)
        check_last_dim("u", u_value, self.control_dim)
        nxt = self._f_of(value) + u_value @ self.B.T
        return nxt.to(result_dtype(out, u_out))

    def passive_log_prob(self, x: torch.Tensor, x_next: torch.Tensor) -> torch.Tensor:
        """``log P0(x'|x) = log N(x'; f(x), Σ0)``.

        Args:
            x: Finite states of shape ``(..., D)``.
            x_next: Finite next states of shape ``(..., D)``.

        Returns:
            Log-densities of shape ``(...)`` in the promoted dtype of ``x`` and ``x_next``.

        Raises:
            TypeError: If an argument is not a real tensor.
            ValueError: If a shape is wrong or an entry is not finite (see :meth:`passive`).
        """
        value, out = self._states("x", x)
        nxt, out_next = self._states("x_next", x_next)
        log_p = _gaussian_log_prob(nxt - self._f_of(value), self.noise_scale_tril)
        return log_p.to(result_dtype(out, out_next))

    # ------------------------------------------------------------------ state dict
    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Validate the entries of a state dict these dynamics will load.

        Raises:
            TypeError: If an entry is not a floating tensor.
            ValueError: If an entry has the wrong shape or is not finite, or ``R`` or
                ``noise_cov`` is not symmetric positive definite (the message names the key).
        """
        d, du = self.state_dim, self.control_dim
        shapes = {"B": (d, du), "R": (du, du), "noise_cov": (d, d)}
        shapes.update({"noise_scale_tril": (d, d), "control_cov": (d, d)})
        for name, shape in shapes.items():
            value = check_loaded_tensor(state_dict, prefix + name, shape=shape)
            if value is not None and name in ("R", "noise_cov"):
                _check_pd(f"state_dict[{prefix + name!r}]", value.detach())

    def _after_load(self) -> None:
        # The derived buffers: the Cholesky factor of Σ0 and B R⁻¹ Bᵀ.
        with torch.no_grad():
            chol, info = torch.linalg.cholesky_ex(self.noise_cov)
            r_chol, r_info = torch.linalg.cholesky_ex(self.R)
            if not bool((info > 0).any()) and not bool((r_info > 0).any()):
                control_cov = self.B @ torch.cholesky_solve(self.B.T, r_chol)
                self.noise_scale_tril.copy_(chol)
                self.control_cov.copy_(0.5 * (control_cov + control_cov.T))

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
        A = float_data("A", A)[0]
        B = float_data("B", B)[0]
        dim = B.shape[0] if B.dim() == 2 else -1
        if A.shape != (dim, dim):
            raise ValueError(f"A must have shape (D, D) = {(dim, dim)}, got {tuple(A.shape)}")
        super().__init__(
            self._linear, B.to(result_dtype(A.dtype, B.dtype)), R, noise_cov=noise_cov,
            sigma2=sigma2, floor=floor,
        )  # fmt: skip
        if c is None:
            c = torch.zeros(dim, dtype=A.dtype, device=A.device)
        c = float_data("c", c)[0]
        if c.shape != (dim,):
            raise ValueError(f"c must have shape (D,) = ({dim},), got {tuple(c.shape)}")
        self.register_buffer("A", A.detach().clone().to(self.dtype))
        self.register_buffer("c", c.detach().clone().to(self.dtype))

    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Validate ``A`` ``(D, D)`` and ``c`` ``(D,)`` (finite), then the base buffers.

        Raises:
            TypeError: If an entry is not a floating tensor.
            ValueError: If an entry has the wrong shape or is not finite.
        """
        d = self.state_dim
        check_loaded_tensor(state_dict, prefix + "A", shape=(d, d))
        check_loaded_tensor(state_dict, prefix + "c", shape=(d,))
        super()._check_state(state_dict, prefix)

    def _linear(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.A.T + self.c


# ---------------------------------------------------------------------- likelihoods
def _gaussian_log_prob(diff: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """``log N(diff; 0, L Lᵀ)`` for ``diff`` ``(..., D)`` and one factor ``chol`` ``(D, D)``."""
    white: torch.Tensor = torch.linalg.solve_triangular(
        chol, diff.unsqueeze(-1), upper=False
    ).squeeze(-1)
    half_logdet = torch.diagonal(chol).log().sum()
    return -0.5 * white.square().sum(-1) - half_logdet - 0.5 * diff.shape[-1] * LOG_2PI


def check_dynamics(
    comps: QuadraticCostToGo, dynamics: object, cost: str = "cost"
) -> PassiveDynamics:
    """Check that ``dynamics`` is passive dynamics over the states of ``comps``, in its dtype.

    Args:
        comps: The cost's components (dimension ``D``).
        dynamics: The object to check.
        cost: How the messages name the cost (``"cost"``, ``"ensemble"``).

    Returns:
        ``dynamics``.

    Raises:
        TypeError: If ``dynamics`` is not a :class:`PassiveDynamics` or not in the cost's dtype.
        ValueError: If its ``state_dim`` is not ``D``.
    """
    if not isinstance(dynamics, PassiveDynamics):
        raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
    if dynamics.state_dim != comps.dim:
        raise ValueError(
            f"dynamics.state_dim ({dynamics.state_dim}) must equal the {cost} dimension "
            f"({comps.dim})"
        )
    if dynamics.dtype != comps.mean.dtype:
        raise TypeError(
            f"dynamics must have the {cost}'s dtype {comps.mean.dtype}, got {dynamics.dtype}; "
            "convert one of them with .to(dtype)"
        )
    return dynamics


def _check_pair(
    comps: QuadraticCostToGo, dynamics: object, x: object, x_next: object | None
) -> tuple[PassiveDynamics, torch.Tensor, torch.Tensor | None, torch.dtype]:
    """Validated dynamics, ``x`` and ``x_next`` in the cost's dtype, and the result dtype."""
    dyn = check_dynamics(comps, dynamics)
    value, out = comps._input(x, "x")
    if x_next is None:
        return dyn, value, None, out
    nxt, out_next = comps._input(x_next, "x_next")
    return dyn, value, nxt, result_dtype(out, out_next)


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
        Log-partition values of shape ``(..., K)`` in ``x``'s floating dtype.

    Raises:
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the cost's.
        ValueError: On mismatched dimensions or non-finite states.
    """
    comps = cost_components(cost)
    dyn, xs, _, out = _check_pair(comps, dynamics, x, None)
    return check_overflow("x", _log_partition(comps, dyn, xs).to(out), comps.n_components)


def _log_partition(
    comps: QuadraticCostToGo, dynamics: PassiveDynamics, x: torch.Tensor
) -> torch.Tensor:
    """:func:`log_partition` for validated ``x`` in the cost's dtype."""
    f = dynamics._f_of(x).reshape(-1, comps.dim)  # (N, D)
    total = dynamics.noise_cov + comps.covariance()  # (K, D, D)
    chol = torch.linalg.cholesky(total)  # (K, D, D)
    half_logdet = torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)  # (K,)
    out = mahalanobis(
        f, comps.mean, chol, scale=-0.5, offset=-half_logdet - 0.5 * comps.dim * LOG_2PI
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
        Log-likelihoods of the shape given by ``reduction``, in the promoted floating dtype of
        ``x`` and ``x_next``.

    Raises:
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the cost's.
        ValueError: On mismatched dimensions, non-finite states or an unknown ``reduction``.
    """
    comps = cost_components(cost)
    check_choice("reduction", reduction, _REDUCTIONS)
    dyn, xs, nxt, out = _check_pair(comps, dynamics, x, x_next)
    assert nxt is not None
    log_p0 = _gaussian_log_prob(nxt - dyn._f_of(xs), dyn.noise_scale_tril).unsqueeze(-1)
    numerator = log_p0 - comps.forward(nxt)  # (..., K)
    log_z = check_overflow("x", _log_partition(comps, dyn, xs), comps.n_components)
    return check_overflow("x", _reduce(comps, numerator, log_z, reduction).to(out))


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
        ``(y, Z)`` of shapes ``(..., K, D)`` and ``(K, D, D)``, in ``x``'s floating dtype.

    Raises:
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the cost's.
        ValueError: On mismatched dimensions or non-finite states.
    """
    comps = cost_components(cost)
    dyn, xs, _, out = _check_pair(comps, dynamics, x, None)
    sigma0 = dyn.noise_cov  # (D, D)
    chol = torch.linalg.cholesky(sigma0 + comps.covariance())  # (K, D, D)
    f = dyn._f_of(xs)  # (..., D)
    diff = comps.mean - f.unsqueeze(-2)  # (..., K, D)
    gain_t = torch.cholesky_solve(sigma0.expand_as(chol), chol)  # (K, D, D) = (Σ0+S)⁻¹ Σ0
    y = f.unsqueeze(-2) + (diff.unsqueeze(-2) @ gain_t).squeeze(-2)  # (..., K, D)
    z = sigma0 - sigma0 @ gain_t  # (K, D, D)
    return y.to(out), (0.5 * (z + z.transpose(-1, -2))).to(out)


def maxent_log_likelihood(
    cost: QuadraticCostToGo | CostToGoEnsemble, x_next: torch.Tensor, *, reduction: str = "global"
) -> torch.Tensor:
    """MaxEnt (``Σ0 → ∞``) log-likelihood ``log N(x'; μ_k, S_k) = -J_k(x')``.

    Args:
        cost: Components (or an ensemble) with state dimension ``D``.
        x_next: Next states of shape ``(..., D)``.
        reduction: As in :func:`transition_log_likelihood`; ``"global"`` gives ``-J*(x')``.

    Returns:
        Log-likelihoods of the shape given by ``reduction``, in ``x_next``'s floating dtype.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: On a wrong shape, non-finite states or an unknown ``reduction``.
    """
    comps = cost_components(cost)
    check_choice("reduction", reduction, _REDUCTIONS)
    nxt, out = comps._input(x_next, "x_next")
    return _reduce(comps, -comps.forward(nxt), None, reduction).to(out)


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
        Lower bounds of shape ``(..., K)``, in the promoted floating dtype of ``x`` and
        ``x_next``.

    Raises:
        TypeError: If an argument has the wrong type, or the dynamics' dtype is not the cost's.
        ValueError: On mismatched dimensions or non-finite states.
    """
    comps = cost_components(cost)
    dyn, xs, nxt, out = _check_pair(comps, dynamics, x, x_next)
    assert nxt is not None
    diff = nxt - dyn._f_of(xs)
    white: torch.Tensor = torch.linalg.solve_triangular(
        dyn.noise_scale_tril, diff.unsqueeze(-1), upper=False
    ).squeeze(-1)
    bound = -comps.forward(nxt) - 0.5 * white.square().sum(-1, keepdim=True)
    return bound.to(out)
