"""Batched local quadratic cost-to-go models (eq. 5) and their MaxEnt fit.

A component ``k`` is the quadratic cost-to-go of eq. (5), written as the *normalised* negative
log-density of a Gaussian,

    J_k(x) = ½ (x - μ_k)ᵀ Λ_k (x - μ_k) + ½ log det(2π Λ_k⁻¹),

so that ``exp(-J_k)`` integrates to one. The constant does not change the controllers (they use
``∇J_k``) but makes the ensemble of eq. (10) a proper mixture density, comparable across
components and modes.

Parameters are stored raw, as in gpytorch: the covariance ``S_k = Λ_k⁻¹ = L_k L_kᵀ`` is kept as
a lower-triangular ``raw_scale_tril`` whose diagonal passes through a softplus plus a floor
(``diag L_k = softplus(raw) + scale_floor``, so ``det S_k >= scale_floor^(2D)`` and every
``S_k`` is positive definite), and the mixture weights as ``weight_logits`` through
``log_softmax``. An optional ``blocks`` partition of the state dimensions constrains every
covariance (hence every precision) to be block-diagonal, the structure of the task-parameterised
features of eq. (15).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import nn
from torch.nn import functional as F

from torch_eioc._math import LOG_2PI
from torch_eioc._validation import (
    ValidatedModule,
    check_finite,
    check_float,
    check_index,
    check_last_dim,
    check_loaded_tensor,
    check_overflow,
    check_tensor,
    float_data,
    result_dtype,
)

__all__ = [
    "QuadraticCostToGo",
    "apply_quadratic_form",
    "mahalanobis",
    "quadratic_form_weights",
    "shrink_covariance",
    "weighted_moments",
]


def _inverse_softplus(y: torch.Tensor) -> torch.Tensor:
    """Inverse of ``softplus`` for ``y > 0``, stable for small and large ``y``."""
    return y + torch.log(-torch.expm1(-y))


def _block_mask(dim: int, blocks: Sequence[int] | None, device: torch.device) -> torch.Tensor:
    """Boolean ``(D, D)`` mask of the entries allowed by a block partition (all if ``None``)."""
    if blocks is None:
        return torch.ones(dim, dim, dtype=torch.bool, device=device)
    sizes = [int(b) for b in blocks]
    if any(s <= 0 for s in sizes) or sum(sizes) != dim:
        raise ValueError(
            f"blocks must be positive sizes summing to the state dimension {dim}, got {sizes}"
        )
    labels = torch.repeat_interleave(
        torch.arange(len(sizes), device=device), torch.tensor(sizes, device=device)
    )
    return labels[:, None] == labels[None, :]


def shrink_covariance(
    cov: torch.Tensor, shrinkage: float, *, blocks: Sequence[int] | None = None
) -> torch.Tensor:
    """Shrink every diagonal block of covariances towards its mean variance.

    ``C_b ↦ (1 - α) C_b + α (tr C_b / d_b) I`` for every block ``b`` of ``blocks`` (the whole
    matrix if ``None``); off-block entries are scaled by ``1 - α``. This is Ledoit & Wolf's
    shrinkage target per block: it keeps a block's total variance and lifts the thin directions
    of an estimate from few samples.

    Args:
        cov: Covariances ``(..., D, D)``.
        shrinkage: ``α`` in ``[0, 1]`` (``1``: isotropic blocks).
        blocks: Block sizes summing to ``D``, or ``None`` for one block.

    Returns:
        Shrunk covariances ``(..., D, D)``.

    Raises:
        ValueError: If ``shrinkage`` is outside ``[0, 1]`` or ``blocks`` do not sum to ``D``.
    """
    check_tensor("cov", cov)
    if not 0.0 <= shrinkage <= 1.0:
        raise ValueError(f"shrinkage must lie in [0, 1], got {shrinkage}")
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"cov must have shape (..., D, D), got {tuple(cov.shape)}")
    mask = _block_mask(cov.shape[-1], blocks, cov.device)
    share = mask.to(cov.dtype) / mask.sum(-1, keepdim=True).to(cov.dtype)  # (D, D)
    level = torch.diagonal(cov, dim1=-2, dim2=-1) @ share  # (..., D) mean variance per block
    return (1.0 - shrinkage) * cov + shrinkage * torch.diag_embed(level)


def weighted_moments(
    x: torch.Tensor, weight: torch.Tensor, *, check: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted means and (biased, maximum-likelihood) covariances of ``K`` weightings of data.

    This is the MaxEnt fit of Algorithm 2 before regularisation: for each column ``k`` of
    ``weight`` it returns the total weight, the weighted mean and the weighted covariance. A
    sparse ``weight`` (e.g. the one-hot leaf memberships of a forest) costs ``O(nnz · D²)``.

    Args:
        x: Data of shape ``(N, D)``, finite (integers are promoted to the default dtype).
        weight: Non-negative, finite weights of shape ``(N, K)``, dense or sparse COO/CSR.
        check: Validate the entries of a dense ``weight`` (finite, non-negative); ``False``
            skips those two passes over it for weights the caller built so (e.g. EM's).

    Returns:
        ``(total, mean, cov)`` of shapes ``(K,)``, ``(K, D)`` and ``(K, D, D)``, in the promoted
        floating dtype of ``x`` and ``weight``. Columns with zero total weight give a zero mean
        and covariance.

    Raises:
        TypeError: If an argument is not a real tensor.
        ValueError: If shapes disagree or a weight is negative or an entry is not finite.
    """
    x, out_dtype = float_data("x", x)
    check_tensor("weight", weight)
    if weight.is_complex():
        raise TypeError(f"weight must be a real tensor, got dtype {weight.dtype}")
    if x.dim() != 2 or weight.dim() != 2 or weight.shape[0] != x.shape[0]:
        raise ValueError(
            f"x must be (N, D) and weight (N, K), got {tuple(x.shape)} and {tuple(weight.shape)}"
        )
    if weight.layout == torch.strided:
        weight, w_dtype = float_data("weight", weight, out_dtype, finite=check)
        out_dtype = result_dtype(out_dtype, w_dtype)
        weight = weight.to(out_dtype)
    x = x.to(out_dtype)
    dim = x.shape[1]
    # Sufficient statistics [1, x, vec(x xᵀ)] of the data centred on its mean (which keeps the
    # one-pass covariance accurate far from the origin); one (K, N) @ (N, 1 + D + D²) product.
    centre = x.detach().mean(0)  # (D,)
    x = x - centre
    stats = torch.cat(
        [x.new_ones(x.shape[0], 1), x, (x[:, :, None] * x[:, None, :]).reshape(-1, dim * dim)], 1
    )  # (N, 1 + D + D²)
    if weight.layout == torch.strided:
        if check and bool((weight < 0).any()):
            raise ValueError("weight must be non-negative")
        sums = (stats.T @ weight).T  # (K, 1 + D + D²); this order is ~5x faster on CPU
    else:
        coo = (
            weight
            if weight.layout == torch.sparse_coo
            else weight.to_sparse(layout=torch.sparse_coo)
        )
        coo = coo.coalesce()
        check_finite("weight", coo.values())
        if bool((coo.values() < 0).any()):
            raise ValueError("weight must be non-negative")
        coo = coo.to(out_dtype)
        sums = torch.sparse.mm(coo.t(), stats)  # (K, 1 + D + D²), dense
    total = sums[:, 0]  # (K,)
    safe = torch.where(total > 0, total, torch.ones_like(total))
    mean = sums[:, 1 : 1 + dim] / safe[:, None]  # (K, D)
    second = sums[:, 1 + dim :].reshape(-1, dim, dim) / safe[:, None, None]  # (K, D, D)
    cov = second - mean[:, :, None] * mean[:, None, :]
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    mean = torch.where(total[:, None] > 0, mean + centre, mean)
    return total, mean, cov


def mahalanobis(
    x: torch.Tensor,
    mean: torch.Tensor,
    scale_tril: torch.Tensor,
    *,
    scale: float = 1.0,
    offset: torch.Tensor | None = None,
) -> torch.Tensor:
    """``offset_k + scale · ‖x_n - μ_k‖²_{S_k⁻¹}`` for ``N`` points and ``K`` Gaussians.

    Expands ``(x - μ)ᵀΛ(x - μ) = xᵀΛx - 2 μᵀΛx + μᵀΛμ`` so that all pairs cost one
    ``(N, D² + D) @ (D² + D, K)`` matrix product (with the offset folded in) instead of ``K``
    triangular solves with ``N`` right-hand sides. The expansion is computed in float64 about
    the mean of the ``μ_k`` whatever the input dtype, then cast back, which keeps its
    cancellation error near ``1e-16 · |x - c|² · ‖Λ‖``.

    Args:
        x: Points of shape ``(N, D)``.
        mean: Means of shape ``(K, D)``.
        scale_tril: Cholesky factors of the covariances, ``(K, D, D)``.
        scale: Factor of the squared distance.
        offset: Per-Gaussian constant of shape ``(K,)``; zero if ``None``.

    Returns:
        Values of shape ``(N, K)`` in the dtype of ``x``.
    """
    centre, weights, bias = quadratic_form_weights(mean, scale_tril, scale=scale, offset=offset)
    return apply_quadratic_form(x, centre, weights, bias)


def quadratic_form_weights(
    mean: torch.Tensor,
    scale_tril: torch.Tensor,
    *,
    scale: float = 1.0,
    offset: torch.Tensor | None = None,
    centre: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The parameter-only half of :func:`mahalanobis` (cacheable while parameters are fixed).

    Args:
        mean: Means of shape ``(K, D)``.
        scale_tril: Cholesky factors of the covariances, ``(K, D, D)``.
        scale: Factor of the squared distance.
        offset: Per-Gaussian constant of shape ``(K,)``; zero if ``None``.
        centre: Expansion point ``(D,)`` (in ``mean``'s dtype); ``None``: the mean of the
            ``μ_k``. A fixed centre near the data lets callers reuse the points' features
            across parameter updates (the cancellation error is the same).

    Returns:
        ``(centre (D,), weights (K, D² + D), bias (K,))``, the last two in float64 (or wider).
    """
    dtype = mean.dtype
    wide = torch.float64 if dtype in (torch.float16, torch.bfloat16, torch.float32) else dtype
    centre = mean.detach().mean(0) if centre is None else centre  # (D,)
    mc = (mean - centre).to(wide)  # (K, D)
    prec = torch.cholesky_inverse(scale_tril.to(wide))  # (K, D, D)
    pm = (prec @ mc.unsqueeze(-1)).squeeze(-1)  # (K, D) = Λ μ
    dim = mean.shape[-1]
    weights = scale * torch.cat([prec.reshape(-1, dim * dim), -2.0 * pm], dim=-1)  # (K, D²+D)
    bias = scale * (pm * mc).sum(-1)  # (K,)
    if offset is not None:
        bias = bias + offset.to(wide)
    return centre, weights, bias


def apply_quadratic_form(
    x: torch.Tensor,
    centre: torch.Tensor,
    weights: torch.Tensor,
    bias: torch.Tensor,
    *,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Evaluate the expanded quadratic forms of :func:`quadratic_form_weights` at ``x``.

    Args:
        x: Points of shape ``(N, D)``.
        centre: ``(D,)`` expansion point.
        weights: ``(K, D² + D)`` weights.
        bias: ``(K,)`` constants.
        dtype: Dtype of the result; ``None``: that of ``x``.

    Returns:
        Values of shape ``(N, K)`` in ``dtype``.
    """
    dim = x.shape[-1]
    xc = (x - centre).to(weights.dtype)  # (N, D)
    outer = (xc.unsqueeze(-1) * xc.unsqueeze(-2)).reshape(-1, dim * dim)  # (N, D²)
    feats = torch.cat([outer, xc], dim=-1)  # (N, D² + D)
    return torch.addmm(bias, feats, weights.T).to(x.dtype if dtype is None else dtype)  # (N, K)


class QuadraticCostToGo(ValidatedModule):
    """``K`` batched local quadratic cost-to-go models (eq. 5), normalised as Gaussian densities.

    Each component carries a mean ``μ_k``, a covariance ``S_k = Λ_k⁻¹`` (stored as a raw Cholesky
    factor), a log-weight, the mode it belongs to and the ensemble member (random-subspace tree)
    that produced it.

    Attributes:
        mean: Parameter of shape ``(K, D)``.
        raw_scale_tril: Parameter of shape ``(K, D, D)``; only the lower triangle (within blocks)
            is used, the diagonal through ``softplus(.) + scale_floor``.
        weight_logits: Parameter of shape ``(K,)``; ``log_weights = log_softmax(weight_logits)``.
        mode_index: Long buffer of shape ``(K,)`` with values in ``[0, n_modes)``.
        member_index: Long buffer of shape ``(K,)`` with values in ``[0, n_members)``.
        tril_mask: Bool buffer of shape ``(D, D)``: the free entries of the Cholesky factor.
    """

    mode_index: torch.Tensor
    member_index: torch.Tensor
    tril_mask: torch.Tensor

    def __init__(
        self,
        mean: torch.Tensor,
        scale_tril: torch.Tensor,
        *,
        log_weights: torch.Tensor | None = None,
        mode_index: torch.Tensor | None = None,
        member_index: torch.Tensor | None = None,
        blocks: Sequence[int] | None = None,
        scale_floor: float = 1e-6,
    ) -> None:
        """Build the components from means and covariance Cholesky factors.

        Args:
            mean: Means of shape ``(K, D)``.
            scale_tril: Lower-triangular Cholesky factors of the covariances, ``(K, D, D)``, with
                diagonal entries greater than ``scale_floor``. Entries outside ``blocks`` are
                ignored.
            log_weights: Log mixture weights of shape ``(K,)``; normalised internally. Uniform
                if ``None``.
            mode_index: Mode of every component, long ``(K,)``; all zeros if ``None``. Every mode
                in ``[0, max + 1)`` must own at least one component.
            member_index: Ensemble member of every component, long ``(K,)``; all zeros if
                ``None``. Every member in ``[0, max + 1)`` must own at least one component.
            blocks: Sizes of a partition of the ``D`` state dimensions into consecutive blocks;
                the covariances are block-diagonal. Full covariances if ``None``.
            scale_floor: Positive lower bound added to the softplus of the Cholesky diagonal.

        Raises:
            TypeError: If a tensor argument is not a tensor.
            ValueError: On wrong shapes, non-finite values, a diagonal not above
                ``scale_floor``, or an index tensor whose length is not ``K``.
        """
        super().__init__()
        mean, mean_dtype = float_data("mean", mean, finite=False)
        scale_tril, tril_dtype = float_data("scale_tril", scale_tril, finite=False)
        dtype = result_dtype(mean_dtype, tril_dtype)
        mean, scale_tril = mean.to(dtype), scale_tril.to(dtype)
        if mean.dim() != 2:
            raise ValueError(f"mean must have shape (K, D), got {tuple(mean.shape)}")
        n_comp, dim = mean.shape
        if scale_tril.shape != (n_comp, dim, dim):
            raise ValueError(
                f"scale_tril must have shape (K, D, D) = {(n_comp, dim, dim)}, "
                f"got {tuple(scale_tril.shape)}"
            )
        check_finite("mean", mean)
        check_finite("scale_tril", scale_tril)
        self.scale_floor = check_float("scale_floor", scale_floor, low=0, low_open=True)
        self.blocks = None if blocks is None else tuple(int(b) for b in blocks)
        mask = torch.tril(_block_mask(dim, blocks, mean.device))
        self.register_buffer("tril_mask", mask)

        diag = torch.diagonal(scale_tril, dim1=-2, dim2=-1)  # (K, D)
        if bool((diag <= scale_floor).any()):
            raise ValueError(
                f"scale_tril diagonal must exceed scale_floor={scale_floor}, "
                f"got minimum {diag.min().item():.3g}"
            )
        raw = torch.where(mask, torch.tril(scale_tril, -1), torch.zeros_like(scale_tril))
        raw = raw + torch.diag_embed(_inverse_softplus(diag - scale_floor))
        self.mean = nn.Parameter(mean.detach().clone(memory_format=torch.contiguous_format))
        self.raw_scale_tril = nn.Parameter(
            raw.detach().clone(memory_format=torch.contiguous_format)
        )

        if log_weights is None:
            log_weights = torch.zeros(n_comp, dtype=mean.dtype, device=mean.device)
        log_weights = float_data("log_weights", log_weights, mean.dtype, finite=False)[0]
        if log_weights.shape != (n_comp,):
            raise ValueError(
                f"log_weights must have shape (K,) = ({n_comp},), got {tuple(log_weights.shape)}"
            )
        if (
            bool(torch.isnan(log_weights).any())
            or bool((log_weights == math.inf).any())
            or not bool(torch.isfinite(log_weights).any())
        ):
            raise ValueError(
                "log_weights must be finite or -inf (a zero weight), with at least one finite entry"
            )
        self.weight_logits = nn.Parameter(log_weights.detach().clone().to(mean.dtype))

        self._form_key: object = None
        self._form: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.n_modes = self._register_index("mode_index", mode_index, n_comp, mean.device)
        self.n_members = self._register_index("member_index", member_index, n_comp, mean.device)

    def _register_index(
        self, name: str, index: torch.Tensor | None, n_comp: int, device: torch.device
    ) -> int:
        if index is None:
            index = torch.zeros(n_comp, dtype=torch.long, device=device)
        count = check_index(name, index, n_comp)
        self.register_buffer(name, index.detach().clone().long().to(device))
        return count

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_moments(
        cls,
        mean: torch.Tensor,
        cov: torch.Tensor,
        weights: torch.Tensor | None = None,
        *,
        reg: float = 0.0,
        mode_index: torch.Tensor | None = None,
        member_index: torch.Tensor | None = None,
        blocks: Sequence[int] | None = None,
        scale_floor: float = 1e-6,
        shrinkage: float = 0.0,
    ) -> QuadraticCostToGo:
        """MaxEnt fit from moments: ``μ_k = mean_k`` and ``Λ_k⁻¹ = cov_k + reg·I``.

        With ``blocks`` the off-block entries of ``cov`` are dropped, which is the
        maximum-likelihood block-diagonal Gaussian for the same data. With ``shrinkage = α``
        every diagonal block ``C_b`` (the whole matrix without ``blocks``) is first shrunk
        towards its mean variance, ``(1 - α) C_b + α (tr C_b / d_b) I`` (Ledoit & Wolf's
        target): a few samples in a block give a rank-deficient ``C_b`` whose thin directions
        would otherwise dominate (``α = 1``: isotropic blocks).

        Args:
            mean: Means of shape ``(K, D)``.
            cov: Covariances of shape ``(K, D, D)``.
            weights: Non-negative weights of shape ``(K,)`` with a positive sum (e.g.
                ``|D_k| / (|D| M)`` of eq. 10); uniform if ``None``.
            reg: Non-negative ridge added to every covariance, once.
            mode_index: See ``__init__``.
            member_index: See ``__init__``.
            blocks: See ``__init__``.
            scale_floor: See ``__init__``.
            shrinkage: ``α`` in ``[0, 1]``, see above.

        Returns:
            The fitted components.

        Raises:
            ValueError: If a regularised covariance is not positive definite, ``reg`` is
                negative, ``shrinkage`` is outside ``[0, 1]``, or the weights are negative or
                do not sum to a positive value.
        """
        mean, mean_dtype = float_data("mean", mean)
        cov, cov_dtype = float_data("cov", cov, finite=False)
        dtype = result_dtype(mean_dtype, cov_dtype)
        mean, cov = mean.to(dtype), cov.to(dtype)
        if mean.dim() != 2 or cov.shape != (*mean.shape, mean.shape[-1]):
            raise ValueError(
                f"mean must be (K, D) and cov (K, D, D), got {tuple(mean.shape)} and "
                f"{tuple(cov.shape)}"
            )
        reg = check_float("reg", reg, low=0)
        shrinkage = check_float("shrinkage", shrinkage, low=0, high=1)
        check_finite("cov", cov)
        dim = mean.shape[-1]
        mask = _block_mask(dim, blocks, mean.device)
        cov = torch.where(mask, 0.5 * (cov + cov.transpose(-1, -2)), torch.zeros_like(cov))
        if shrinkage > 0:
            cov = shrink_covariance(cov, shrinkage, blocks=blocks)
        cov = cov + reg * torch.eye(dim, dtype=cov.dtype, device=cov.device)
        chol, info = torch.linalg.cholesky_ex(cov)
        if bool((info > 0).any()):
            bad = (info > 0).nonzero().flatten().tolist()
            raise ValueError(
                f"cov + reg*I must be positive definite (reg={reg}); not so for components {bad}"
            )
        log_weights = None
        if weights is not None:
            weights = float_data("weights", weights, dtype)[0]
            if weights.shape != mean.shape[:1]:
                raise ValueError(
                    f"weights must have shape (K,) = ({mean.shape[0]},), got {tuple(weights.shape)}"
                )
            if bool((weights < 0).any()) or not float(weights.sum()) > 0:
                raise ValueError(
                    f"weights must be non-negative with a positive sum, got sum "
                    f"{float(weights.sum()):.3g} and minimum {float(weights.min()):.3g}"
                )
            log_weights = weights.log()
        return cls(
            mean,
            chol,
            log_weights=log_weights,
            mode_index=mode_index,
            member_index=member_index,
            blocks=blocks,
            scale_floor=scale_floor,
        )

    # ------------------------------------------------------------------ derived quantities
    @property
    def n_components(self) -> int:
        """Number of components ``K``."""
        return int(self.mean.shape[0])

    @property
    def dim(self) -> int:
        """State dimension ``D``."""
        return int(self.mean.shape[1])

    def scale_tril(self) -> torch.Tensor:
        """Cholesky factors ``L_k`` of the covariances ``S_k = L_k L_kᵀ``, shape ``(K, D, D)``."""
        raw = self.raw_scale_tril
        strict = torch.where(self.tril_mask, torch.tril(raw, -1), torch.zeros_like(raw))
        diag = F.softplus(torch.diagonal(raw, dim1=-2, dim2=-1)) + self.scale_floor  # (K, D)
        return strict + torch.diag_embed(diag)

    def covariance(self) -> torch.Tensor:
        """Covariances ``S_k = Λ_k⁻¹`` of shape ``(K, D, D)``."""
        chol = self.scale_tril()
        return chol @ chol.transpose(-1, -2)

    def precision(self) -> torch.Tensor:
        """Precisions ``Λ_k`` of shape ``(K, D, D)`` (the matrices of eq. 5)."""
        return torch.cholesky_inverse(self.scale_tril())

    def log_weights(self) -> torch.Tensor:
        """Normalised log mixture weights of shape ``(K,)`` (sum of weights is one)."""
        return torch.log_softmax(self.weight_logits, dim=-1)

    def log_normalizer(self) -> torch.Tensor:
        """``½ log det(2π Λ_k⁻¹)`` of shape ``(K,)``, the constant making ``e^{-J_k}`` a density."""
        diag = torch.diagonal(self.scale_tril(), dim1=-2, dim2=-1)
        return diag.log().sum(-1) + 0.5 * self.dim * LOG_2PI

    # ------------------------------------------------------------------ evaluation
    def _input(self, x: object, name: str = "x") -> tuple[torch.Tensor, torch.dtype]:
        """States ``(..., D)`` under the dtype rule: ``x`` in the module dtype, result dtype."""
        value, out = float_data(name, x, self.mean.dtype)
        check_last_dim(name, value, self.dim)
        return value, out

    def _wide_costs(self, x: torch.Tensor) -> torch.Tensor:
        """``J_k(x)`` ``(..., K)`` in float64 (the expansion's dtype) for validated ``x``.

        Unchecked: a cost may be ``+inf`` where it overflows even float64.
        """
        form = self._cost_form()
        wide = apply_quadratic_form(x.reshape(-1, self.dim), *form, dtype=form[1].dtype)
        return wide.reshape(*x.shape[:-1], self.n_components)  # (..., K)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Per-component cost-to-go ``J_k(x)`` (eq. 5, normalised).

        Args:
            x: Finite states of shape ``(..., D)``; a floating ``x`` gives costs in its dtype,
                an integer one is promoted to the module's dtype (the package's dtype rule).

        Returns:
            Costs of shape ``(..., K)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If the last dimension of ``x`` is not ``D``, ``x`` is not finite, or a
                cost overflows the result dtype (``x`` too far from a component for it).
        """
        xs, out = self._input(x)
        flat = xs.reshape(-1, self.dim)  # (N, D)
        costs = apply_quadratic_form(flat, *self._cost_form(), dtype=out)
        check_overflow("x", costs, self.n_components)
        return costs.reshape(*xs.shape[:-1], self.n_components)  # (..., K)

    def _cost_form(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weights of ``J_k`` as an expanded quadratic form, cached while the parameters are fixed.

        The cache is used only when no gradient can flow to the parameters (no autograd, or
        parameters that do not require grad); it is keyed on the parameters' storage, version
        counters, dtype and device, so in-place updates, ``load_state_dict`` and ``.to()``
        invalidate it.
        """
        params = (self.mean, self.raw_scale_tril)
        cacheable = not (torch.is_grad_enabled() and any(p.requires_grad for p in params))
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in params)
        if cacheable and self._form_key == key and self._form is not None:
            return self._form
        form = quadratic_form_weights(
            self.mean, self.scale_tril(), scale=0.5, offset=self.log_normalizer()
        )
        if cacheable:
            centre, weights, bias = form
            self._form_key, self._form = key, (centre.detach(), weights.detach(), bias.detach())
        return form

    def grad(self, x: torch.Tensor) -> torch.Tensor:
        """Closed-form gradient ``∇J_k(x) = Λ_k (x - μ_k)`` of every component.

        Args:
            x: Finite states of shape ``(..., D)`` (dtype rule as in :meth:`forward`).

        Returns:
            Gradients of shape ``(..., K, D)``.

        Raises:
            TypeError: If ``x`` is not a real tensor.
            ValueError: If ``x`` is not ``(..., D)`` or not finite, or a gradient overflows.
        """
        xs, out = self._input(x)
        g = self._grad(xs).to(out)
        check_overflow("x", g, self.n_components * self.dim)
        return g

    def _grad(self, x: torch.Tensor) -> torch.Tensor:
        """``Λ_k (x - μ_k)`` ``(..., K, D)`` for validated ``x`` in the module dtype."""
        flat = x.reshape(-1, self.dim)
        chol = self.scale_tril()
        diff = flat.T.unsqueeze(0) - self.mean.unsqueeze(-1)  # (K, D, N)
        g = torch.cholesky_solve(diff, chol)  # (K, D, N)
        return g.permute(2, 0, 1).reshape(*x.shape[:-1], self.n_components, self.dim)

    # ------------------------------------------------------------------ state dict
    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Validate the entries of a state dict this module will load (see ``load_state_dict``).

        Raises:
            TypeError: If an entry is not a tensor of the right kind.
            ValueError: If an entry has the wrong shape, is not finite (``weight_logits`` may
                hold ``-inf``), gives a covariance that is not positive definite, or an index
                is out of range or not contiguous from 0 (the message names the key).
        """
        k, d = self.n_components, self.dim
        check_loaded_tensor(state_dict, prefix + "mean", shape=(k, d))
        raw = check_loaded_tensor(state_dict, prefix + "raw_scale_tril", shape=(k, d, d))
        logits = check_loaded_tensor(state_dict, prefix + "weight_logits", shape=(k,), finite=False)
        if logits is not None and (
            bool(torch.isnan(logits).any())
            or bool((logits == math.inf).any())
            or not bool(torch.isfinite(logits).any())
        ):
            raise ValueError(
                f"state_dict[{prefix + 'weight_logits'!r}] must be finite or -inf, with at "
                "least one finite entry"
            )
        for name in ("mode_index", "member_index"):
            index = check_loaded_tensor(state_dict, prefix + name, kind="int")
            if index is not None:
                check_index(f"state_dict[{prefix + name!r}]", index, k)
        mask = check_loaded_tensor(state_dict, prefix + "tril_mask", shape=(d, d), kind="bool")
        if mask is not None and not torch.equal(mask.cpu(), self.tril_mask.cpu()):
            raise ValueError(
                f"state_dict[{prefix + 'tril_mask'!r}] differs from this module's block "
                f"structure (blocks={self.blocks})"
            )
        if raw is not None:
            diag = F.softplus(torch.diagonal(raw.detach(), dim1=-2, dim2=-1)) + self.scale_floor
            strict = torch.tril(raw.detach(), -1) * self.tril_mask.to(raw.device)
            chol = strict + torch.diag_embed(diag)
            cov = chol @ chol.transpose(-1, -2)
            info = torch.linalg.cholesky_ex(cov)[1] if bool(torch.isfinite(cov).all()) else None
            if info is None or bool((info > 0).any()):
                raise ValueError(
                    f"state_dict[{prefix + 'raw_scale_tril'!r}] must give finite, positive-"
                    "definite covariances"
                )

    def _after_load(self) -> None:
        # The sizes derived from the index buffers.
        self.n_modes = int(self.mode_index.max()) + 1 if self.n_components else 0
        self.n_members = int(self.member_index.max()) + 1 if self.n_components else 0

    def extra_repr(self) -> str:
        """Summary shown by ``print(module)``."""
        return (
            f"n_components={self.n_components}, dim={self.dim}, n_modes={self.n_modes}, "
            f"n_members={self.n_members}, blocks={self.blocks}"
        )
