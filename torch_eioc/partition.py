"""Random-subspace partitioning trees (Algorithm 1) and the random-trees embedding.

A :class:`RandomSubspaceForest` grows ``n_trees`` axis-aligned binary trees on a feature matrix
``z`` of shape ``(N, F)``. Every node draws ``n_candidates`` random tests ``z[:, j] >= η`` and
keeps the one with the largest Gaussian entropy gain (eq. (9), size-weighted), subject to the
minimum leaf size ``N_D^min`` (``min_leaf``). With ``n_candidates=1`` the trees are totally
random (Geurts et al. 2006). At the trajectory level a trajectory's feature vector is its
flattened ``(T+1) * D`` states and ``feature_groups`` assigns each feature to its phase index, so
that the entropy is the sum of per-phase Gaussian entropies (block-diagonal covariance).

All candidates of all nodes of all trees at one depth are scored in one batched tensor
computation: weighted sums of ``z`` and of the (per-group) outer products ``z zᵀ`` per
``(tree, node, candidate)`` are accumulated with a one-hot matrix product (or a sparse product
when the dense one-hot would be large), and the entropies come from one batched Cholesky
factorisation. The only Python loop is over depth.

Trees are stored as tensors in a complete binary layout: node ``i`` has children ``2i + 1``
(left, ``z[:, feature] < threshold``) and ``2i + 2`` (right, ``z[:, feature] >= threshold``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple, Self, overload

import torch
from torch import nn

from torch_eioc._validation import check_int

__all__ = [
    "RandomSubspaceForest",
    "SplitScores",
    "candidate_gains",
    "gaussian_entropy",
    "grouped_gaussian_entropy",
]

_LOG_2PIE = math.log(2.0 * math.pi * math.e)

#: Largest number of elements of the dense ``(trees, samples, nodes, candidates)`` one-hot used
#: to accumulate split statistics; above it a sparse matrix product is used instead.
_DENSE_BUDGET = 1 << 24

#: Deepest tree supported (the complete layout holds ``2 ** (max_depth + 1) - 1`` nodes).
_MAX_DEPTH_LIMIT = 20


class SplitScores(NamedTuple):
    """Scores of candidate splits for a batch of nodes.

    Attributes:
        gain: Size-weighted Gaussian entropy gain of each candidate, shape ``(T, L, C)``;
            ``-inf`` for invalid candidates (a child with fewer than ``min_leaf`` samples, an
            empty node, or a covariance that is not positive definite).
        count_left: Number of positive-weight samples sent left, shape ``(T, L, C)``, long.
        count_right: Number of positive-weight samples sent right, shape ``(T, L, C)``, long.
    """

    gain: torch.Tensor
    count_left: torch.Tensor
    count_right: torch.Tensor


def _check_float_matrix(name: str, x: object) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2:
        raise ValueError(f"{name} must have shape (N, F), got shape {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name} must have at least one row and one column, got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be finite, got non-finite entries")
    return x


def _check_sample_weight(sample_weight: torch.Tensor | None, z: torch.Tensor) -> torch.Tensor:
    n = z.shape[0]
    if sample_weight is None:
        return torch.ones(n, dtype=z.dtype, device=z.device)
    if not isinstance(sample_weight, torch.Tensor):
        raise TypeError(
            f"sample_weight must be a torch.Tensor or None, got {type(sample_weight).__name__}"
        )
    if sample_weight.shape != (n,):
        raise ValueError(
            f"sample_weight must have shape (N,) = ({n},), got {tuple(sample_weight.shape)}"
        )
    w = sample_weight.to(device=z.device, dtype=z.dtype)
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise ValueError("sample_weight must be finite and non-negative")
    if not bool((w > 0).any()):
        raise ValueError("sample_weight must have at least one positive entry")
    return w


def _check_reg(reg: float) -> float:
    if isinstance(reg, bool) or not isinstance(reg, int | float):
        raise TypeError(f"reg must be a float, got {type(reg).__name__}")
    if not math.isfinite(reg) or reg <= 0:
        raise ValueError(f"reg must be a finite positive float, got {reg}")
    return float(reg)


def _check_feature_groups(feature_groups: object, n_features: int | None) -> torch.Tensor:
    if not isinstance(feature_groups, torch.Tensor):
        raise TypeError(
            f"feature_groups must be a torch.Tensor or None, got {type(feature_groups).__name__}"
        )
    if feature_groups.dim() != 1 or feature_groups.shape[0] < 1:
        raise ValueError(
            f"feature_groups must have shape (F,) with F >= 1, got {tuple(feature_groups.shape)}"
        )
    if feature_groups.dtype not in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8):
        raise TypeError(
            f"feature_groups must be an integer tensor, got dtype {feature_groups.dtype}"
        )
    if bool((feature_groups < 0).any()):
        raise ValueError("feature_groups must be non-negative group indices")
    if n_features is not None and feature_groups.shape[0] != n_features:
        raise ValueError(
            f"feature_groups must have shape (F,) = ({n_features},), "
            f"got {tuple(feature_groups.shape)}"
        )
    return feature_groups.long()


class _GroupLayout(NamedTuple):
    """Padded layout of feature groups: ``feature_index (G, S)`` feature ids, ``mask (G, S)``."""

    feature_index: torch.Tensor
    mask: torch.Tensor

    @property
    def n_groups(self) -> int:
        return int(self.feature_index.shape[0])

    @property
    def size(self) -> int:
        return int(self.feature_index.shape[1])


def _group_layout(
    feature_groups: torch.Tensor | None, n_features: int, device: torch.device
) -> _GroupLayout:
    if feature_groups is None or feature_groups.numel() == 0:
        index = torch.arange(n_features, device=device)[None]  # (1, F)
        return _GroupLayout(index, torch.ones_like(index, dtype=torch.bool))
    groups = feature_groups.to(device)
    _, inverse = torch.unique(groups, return_inverse=True)  # (F,)
    n_groups = int(inverse.max()) + 1
    onehot = nn.functional.one_hot(inverse, n_groups)  # (F, G)
    position = (onehot.cumsum(0) - 1).gather(1, inverse[:, None]).squeeze(1)  # (F,)
    size = int(onehot.sum(0).max())
    index = torch.zeros(n_groups, size, dtype=torch.long, device=device)
    mask = torch.zeros(n_groups, size, dtype=torch.bool, device=device)
    index[inverse, position] = torch.arange(n_features, device=device)
    mask[inverse, position] = True
    return _GroupLayout(index, mask)


def _moment_features(z: torch.Tensor, weight: torch.Tensor, layout: _GroupLayout) -> torch.Tensor:
    """Weighted per-sample moment features, shape ``(N, P)`` with ``P = 2 + F + G * S(S+1)/2``.

    Columns: ``w``, ``w · zc`` ``(F)``, the upper triangle of ``w · zc_g zc_gᵀ`` per group
    ``(G * S(S+1)/2)``, and the unweighted indicator ``w > 0`` (for sample counts); ``zc`` is
    ``z`` centred at its weighted mean (the moments are translation invariant, centring limits
    round-off).
    """
    n = z.shape[0]
    zc = z - (weight[:, None] * z).sum(0) / weight.sum()  # (N, F)
    zg = zc[:, layout.feature_index] * layout.mask  # (N, G, S)
    iu, ju = torch.triu_indices(layout.size, layout.size, device=z.device)
    outer = zg[:, :, iu] * zg[:, :, ju]  # (N, G, S(S+1)/2)
    moments = torch.cat([torch.ones_like(zc[:, :1]), zc, outer.reshape(n, -1)], dim=1)
    positive = (weight > 0).to(z.dtype)[:, None]  # (N, 1)
    return torch.cat([weight[:, None] * moments, positive], dim=1)


def _entropy_from_sums(
    sums: torch.Tensor, layout: _GroupLayout, n_features: int, reg: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Grouped Gaussian entropy of the MaxEnt fit of weighted moment sums.

    Args:
        sums: Sums of :func:`_moment_features` columns, shape ``(..., P)``.
        layout: Group layout.
        n_features: ``F``.
        reg: Ridge added to every group covariance.

    Returns:
        Entropy ``(...)`` and a positive-definiteness flag ``(...)`` (bool).
    """
    g, s = layout.n_groups, layout.size
    count = sums[..., 0].clamp_min(torch.finfo(sums.dtype).tiny)  # (...)
    mean = sums[..., 1 : 1 + n_features] / count[..., None]  # (..., F)
    iu, ju = torch.triu_indices(s, s, device=sums.device)
    upper = sums[..., 1 + n_features : 1 + n_features + g * iu.shape[0]]
    upper = upper.reshape(*sums.shape[:-1], g, iu.shape[0]) / count[..., None, None]
    second = sums.new_zeros(*sums.shape[:-1], g, s, s)
    second[..., iu, ju] = upper
    second[..., ju, iu] = upper  # (..., G, S, S)
    mean_g = mean[..., layout.feature_index] * layout.mask  # (..., G, S)
    cov = second - mean_g[..., :, None] * mean_g[..., None, :]  # (..., G, S, S)
    mask = layout.mask.to(sums.dtype)
    diag = reg * mask + (1.0 - mask)  # (G, S): pads get identity
    cov = cov + torch.diag_embed(diag)
    chol, info = torch.linalg.cholesky_ex(cov)
    diag_l = torch.diagonal(chol, dim1=-2, dim2=-1).clamp_min(torch.finfo(sums.dtype).tiny)
    logdet = 2.0 * torch.log(diag_l).sum(-1)
    ok = (info == 0).all(-1)  # (...)
    entropy = 0.5 * (logdet.sum(-1) + n_features * _LOG_2PIE)
    return torch.where(ok, entropy, torch.zeros_like(entropy)), ok


def _segment_sums(
    phi: torch.Tensor, loc: torch.Tensor, member: torch.Tensor, right: torch.Tensor, n_nodes: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sums of moment features per node and per (node, candidate) right child.

    Args:
        phi: Moment features, shape ``(N, P)``.
        loc: Node of each sample at this depth, shape ``(T, N)``, long in ``[0, L)``.
        member: Whether the sample is in a node and has positive weight, shape ``(T, N)``.
        right: Whether each sample goes right under each candidate, shape ``(T, C, N)``.
        n_nodes: ``L``.

    Returns:
        Node sums ``(T, L, P)`` and right-child sums ``(T, L, C, P)``.
    """
    n_trees, n_cand, n = right.shape
    p = phi.shape[1]
    if n_trees * n_nodes * n_cand * n <= _DENSE_BUDGET:
        nodes = torch.arange(n_nodes, device=loc.device)[None, :, None]
        in_node = (loc[:, None, :] == nodes) & member[:, None, :]  # (T, L, N)
        in_node_f = in_node.to(phi.dtype)
        parent = torch.matmul(in_node_f, phi)  # (T, L, P)
        mat = in_node_f[:, :, None, :] * right.to(phi.dtype)[:, None, :, :]  # (T, L, C, N)
        sums = torch.matmul(mat.reshape(n_trees, n_nodes * n_cand, n), phi)
        return parent, sums.reshape(n_trees, n_nodes, n_cand, p)
    tree = torch.arange(n_trees, device=loc.device)[:, None]
    cols = torch.arange(n, device=loc.device)[None, :].expand(n_trees, n)
    node_key = tree * n_nodes + loc  # (T, N)
    cand = torch.arange(n_cand, device=loc.device)[None, :, None]
    key = node_key[:, None, :] * n_cand + cand  # (T, C, N)
    keep = right & member[:, None, :]  # (T, C, N)
    # Indices are built in range here, so the (slow) invariant checks are skipped explicitly.
    with torch.sparse.check_sparse_tensor_invariants(enable=False):  # type: ignore[no-untyped-call]
        mat_p = torch.sparse_coo_tensor(
            torch.stack([node_key[member], cols[member]]),
            torch.ones(int(member.sum()), dtype=phi.dtype, device=phi.device),
            (n_trees * n_nodes, n),
        )
        parent_sp: torch.Tensor = torch.sparse.mm(mat_p, phi)
        mat_r = torch.sparse_coo_tensor(
            torch.stack([key[keep], cols[:, None, :].expand_as(key)[keep]]),
            torch.ones(int(keep.sum()), dtype=phi.dtype, device=phi.device),
            (n_trees * n_nodes * n_cand, n),
        )
        sums_sp: torch.Tensor = torch.sparse.mm(mat_r, phi)
    return parent_sp.reshape(n_trees, n_nodes, p), sums_sp.reshape(n_trees, n_nodes, n_cand, p)


def _candidate_values(zt: torch.Tensor, feature: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
    """Value of each candidate's feature for each sample, shape ``(T, C, N)``.

    ``zt (F, N)`` is ``z.T``, ``feature (T, L, C)``, ``loc (T, N)`` in ``[0, L)``.
    """
    n_trees, _, n_cand = feature.shape
    n = zt.shape[1]
    index = loc[:, None, :].expand(n_trees, n_cand, n)  # (T, C, N)
    sample_feature = feature.transpose(1, 2).gather(2, index)  # (T, C, N)
    return zt.gather(0, sample_feature.reshape(-1, n)).reshape(n_trees, n_cand, n)


def _group_by_node(key: torch.Tensor, n_keys: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stable grouping of samples by key, per tree (a stable argsort of ``key`` along ``N``).

    Args:
        key: Group of each sample, shape ``(T, N)``, long in ``[0, n_keys)``.
        n_keys: Number of groups ``K``.

    Returns:
        ``order (T, N)``: sample indices grouped by key, in index order within a group; and
        ``counts (T, K)``: group sizes.
    """
    n_trees = key.shape[0]
    order = torch.argsort(key, dim=1, stable=True)
    tree = torch.arange(n_trees, device=key.device)[:, None]
    counts = torch.bincount((tree * n_keys + key).reshape(-1), minlength=n_trees * n_keys)
    return order, counts.reshape(n_trees, n_keys)


def _pair_thresholds(
    zt: torch.Tensor,
    feature: torch.Tensor,
    loc: torch.Tensor,
    member: torch.Tensor,
    u: torch.Tensor,
) -> torch.Tensor:
    """Thresholds uniform between the values of two random members of each node.

    Members are grouped by node with one stable sort per depth; member ``j`` of node ``l`` is
    drawn as ``floor(u * count_l)``, so no per-candidate pass over the samples is needed.

    Args:
        zt: ``z.T``, shape ``(F, N)``.
        feature: Candidate features, shape ``(T, L, C)``.
        loc: Node of each sample, shape ``(T, N)`` in ``[0, L)``.
        member: Whether the sample counts in its node, shape ``(T, N)``.
        u: Uniform draws in ``[0, 1)``, shape ``(T, L, C, 3)``: two member picks and the
            position between their values.

    Returns:
        Thresholds, shape ``(T, L, C)``; ``0`` for empty nodes.
    """
    n_trees, n_nodes, n_cand = feature.shape
    key = torch.where(member, loc, n_nodes)  # (T, N): non-members sort last
    order, counts = _group_by_node(key, n_nodes + 1)  # (T, N), (T, L + 1)
    counts = counts[:, :n_nodes]  # (T, L)
    start = torch.cumsum(counts, 1) - counts  # (T, L)
    size = counts[..., None, None]  # (T, L, 1, 1)
    offset = torch.minimum((u[..., :2] * size).long(), (size - 1).clamp_min(0))  # (T, L, C, 2)
    pick = (start[..., None, None] + offset).reshape(n_trees, -1)  # (T, L * C * 2)
    sample = order.gather(1, pick).reshape(n_trees, n_nodes, n_cand, 2)
    values = zt[feature[..., None].expand_as(sample), sample]  # (T, L, C, 2)
    lo, hi = values.min(-1).values, values.max(-1).values
    threshold = lo + u[..., 2] * (hi - lo)
    return torch.where(counts[..., None] > 0, threshold, torch.zeros_like(threshold))


def _score(
    values: torch.Tensor,
    threshold: torch.Tensor,
    phi: torch.Tensor,
    layout: _GroupLayout,
    loc: torch.Tensor,
    member: torch.Tensor,
    n_features: int,
    reg: float,
    min_leaf: int,
) -> tuple[SplitScores, torch.Tensor]:
    """Batched scoring of candidate splits of all nodes of all trees at one depth.

    Args:
        values: Candidate feature values, shape ``(T, C, N)`` (:func:`_candidate_values`).
        threshold: Candidate thresholds, shape ``(T, L, C)``.
        phi: Moment features, shape ``(N, P)`` (:func:`_moment_features`).
        layout: Feature group layout.
        loc: Node of each sample, shape ``(T, N)``, long in ``[0, L)``.
        member: Whether the sample counts in its node, shape ``(T, N)``.
        n_features: ``F``.
        reg: Covariance ridge.
        min_leaf: Minimum child size.

    Returns:
        The scores ``(T, L, C)`` and the routing mask ``right`` ``(T, C, N)``.
    """
    n_nodes = threshold.shape[1]
    index = loc[:, None, :].expand_as(values)  # (T, C, N)
    right = values >= threshold.transpose(1, 2).gather(2, index)  # (T, C, N)
    parent, sums_right = _segment_sums(phi, loc, member, right, n_nodes)
    sums_left = parent[:, :, None, :] - sums_right  # (T, L, C, P)
    count_parent = parent[..., -1].round().long()  # (T, L)
    count_right = sums_right[..., -1].round().long()  # (T, L, C)
    count_left = count_parent[..., None] - count_right
    h_parent, ok_parent = _entropy_from_sums(parent, layout, n_features, reg)  # (T, L)
    h_right, ok_right = _entropy_from_sums(sums_right, layout, n_features, reg)  # (T, L, C)
    h_left, ok_left = _entropy_from_sums(sums_left, layout, n_features, reg)  # (T, L, C)
    n_parent = parent[..., 0].clamp_min(torch.finfo(phi.dtype).tiny)[..., None]  # (T, L, 1)
    frac_right = (sums_right[..., 0] / n_parent).clamp(0.0, 1.0)  # (T, L, C)
    gain = h_parent[..., None] - ((1.0 - frac_right) * h_left + frac_right * h_right)
    valid = (
        (count_left >= min_leaf)
        & (count_right >= min_leaf)
        & ok_parent[..., None]
        & ok_left
        & ok_right
    )
    gain = torch.where(valid, gain, torch.full_like(gain, -math.inf))
    return SplitScores(gain, count_left, count_right), right


def candidate_gains(
    z: torch.Tensor,
    node: torch.Tensor,
    feature: torch.Tensor,
    threshold: torch.Tensor,
    *,
    sample_weight: torch.Tensor | None = None,
    reg: float = 1e-3,
    feature_groups: torch.Tensor | None = None,
    min_leaf: int = 1,
) -> SplitScores:
    """Score candidate axis-aligned splits of many nodes of many trees at once.

    Implements the size-weighted form of eq. (9):
    ``ΔH = H(D) − [n_l / n · H(D_l) + n_r / n · H(D_r)]``, where ``H`` is the entropy of the
    MaxEnt (maximum-likelihood) Gaussian fit of a node's weighted samples with covariance
    ``Σ + reg·I``, ``H = ½ log det(2πe Σ)`` summed over feature groups (block-diagonal
    covariance), ``n`` are total sample weights, and a sample goes right iff
    ``z[:, feature] >= threshold``.

    Moments are accumulated as raw weighted sums of the globally centred features, so all
    candidates of all nodes of all trees are scored by one batched computation.

    Args:
        z: Features, shape ``(N, F)``.
        node: Node of each sample in each tree at this depth, shape ``(T, N)``, long, values in
            ``[0, L)`` or ``-1`` for samples in no node.
        feature: Candidate feature indices, shape ``(T, L, C)``, long in ``[0, F)``.
        threshold: Candidate thresholds, shape ``(T, L, C)``.
        sample_weight: Non-negative sample weights, shape ``(N,)``; ``None`` for ones.
        reg: Ridge ``reg > 0`` added to every covariance.
        feature_groups: Group index of each feature, shape ``(F,)``; ``None`` for one group.
        min_leaf: Minimum number of positive-weight samples in each child.

    Returns:
        :class:`SplitScores` with tensors of shape ``(T, L, C)``.

    Raises:
        TypeError: If an argument has the wrong type or dtype.
        ValueError: If shapes, index ranges or values are invalid.
    """
    z = _check_float_matrix("z", z)
    n, n_features = z.shape
    for name, t in (("node", node), ("feature", feature), ("threshold", threshold)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if node.dim() != 2 or node.shape[1] != n or node.dtype != torch.long:
        raise ValueError(
            f"node must be a long tensor of shape (T, N) with N = {n}, "
            f"got {tuple(node.shape)} {node.dtype}"
        )
    n_trees = node.shape[0]
    if feature.dim() != 3 or feature.shape[0] != n_trees or feature.dtype != torch.long:
        raise ValueError(
            f"feature must be a long tensor of shape (T, L, C) with T = {n_trees}, "
            f"got {tuple(feature.shape)} {feature.dtype}"
        )
    if threshold.shape != feature.shape:
        raise ValueError(
            f"threshold must have the shape of feature {tuple(feature.shape)}, "
            f"got {tuple(threshold.shape)}"
        )
    n_nodes = feature.shape[1]
    if bool(((node < -1) | (node >= n_nodes)).any()):
        raise ValueError(f"node must have values in [-1, {n_nodes}), got out-of-range entries")
    if bool(((feature < 0) | (feature >= n_features)).any()):
        raise ValueError(f"feature must have values in [0, {n_features}), got out-of-range entries")
    reg = _check_reg(reg)
    min_leaf = check_int("min_leaf", min_leaf, 1)
    groups = None if feature_groups is None else _check_feature_groups(feature_groups, n_features)
    weight = _check_sample_weight(sample_weight, z)
    layout = _group_layout(groups, n_features, z.device)
    phi = _moment_features(z, weight, layout)
    node = node.to(z.device)
    loc = node.clamp_min(0)
    member = (node >= 0) & (weight > 0)[None, :]
    values = _candidate_values(z.T, feature.to(z.device), loc)
    scores, _ = _score(
        values,
        threshold.to(device=z.device, dtype=z.dtype),
        phi,
        layout,
        loc,
        member,
        n_features,
        reg,
        min_leaf,
    )
    return scores


def gaussian_entropy(cov: torch.Tensor, *, reg: float = 0.0) -> torch.Tensor:
    """Differential entropy of Gaussians, ``H = ½ log det(2πe (Σ + reg·I))``.

    Args:
        cov: Covariance matrices, shape ``(..., D, D)``.
        reg: Non-negative ridge added to the diagonal.

    Returns:
        Entropies, shape ``(...)``.

    Raises:
        ValueError: If ``cov`` is not square or ``Σ + reg·I`` is not positive definite.
    """
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"cov must have shape (..., D, D), got {tuple(cov.shape)}")
    if not math.isfinite(reg) or reg < 0:
        raise ValueError(f"reg must be finite and non-negative, got {reg}")
    d = cov.shape[-1]
    eye = torch.eye(d, dtype=cov.dtype, device=cov.device)
    chol, info = torch.linalg.cholesky_ex(cov + reg * eye)
    if bool((info != 0).any()):
        raise ValueError("cov + reg * I must be positive definite")
    logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    return 0.5 * (logdet + d * _LOG_2PIE)


def grouped_gaussian_entropy(
    cov: torch.Tensor, feature_groups: torch.Tensor, *, reg: float = 0.0
) -> torch.Tensor:
    """Entropy of the block-diagonal Gaussian defined by feature groups.

    The sum over groups of the entropies of the diagonal blocks ``Σ[g, g]`` (plus ``reg·I``);
    this is the trajectory-level entropy of eq. (9) with one group per phase.

    Args:
        cov: Full covariance matrices, shape ``(..., F, F)``; off-block entries are ignored.
        feature_groups: Group index of each feature, shape ``(F,)``, integer.
        reg: Non-negative ridge added to the diagonal.

    Returns:
        Entropies, shape ``(...)``.

    Raises:
        ValueError: If shapes mismatch or a block is not positive definite.
    """
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"cov must have shape (..., F, F), got {tuple(cov.shape)}")
    n_features = cov.shape[-1]
    groups = _check_feature_groups(feature_groups, n_features)
    layout = _group_layout(groups, n_features, cov.device)
    idx = layout.feature_index
    block = cov[..., idx[:, :, None], idx[:, None, :]]  # (..., G, S, S)
    pair = layout.mask[:, :, None] & layout.mask[:, None, :]  # (G, S, S)
    block = torch.where(pair, block, torch.zeros_like(block))
    pad = torch.diag_embed((~layout.mask).to(cov.dtype))  # identity on padded slots
    h = gaussian_entropy(block + pad + reg * torch.diag_embed(layout.mask.to(cov.dtype)))
    n_pad = int((~layout.mask).sum())
    return h.sum(-1) - 0.5 * n_pad * _LOG_2PIE


def _draw_uniform(
    shape: tuple[int, ...],
    generator: torch.Generator | None,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    gen_device = device if generator is None else generator.device
    return torch.rand(shape, generator=generator, dtype=dtype, device=gen_device).to(device)


def _draw_int(
    high: int,
    shape: tuple[int, ...],
    generator: torch.Generator | None,
    device: torch.device,
) -> torch.Tensor:
    gen_device = device if generator is None else generator.device
    return torch.randint(high, shape, generator=generator, device=gen_device).to(device)


class RandomSubspaceForest(nn.Module):
    """Forest of random-subspace partitioning trees (Algorithm 1), batched over trees.

    Each node draws ``n_candidates`` random tests ``z[:, j] >= η``: the feature ``j`` is uniform
    over the ``F`` features and the threshold is uniform between the values of feature ``j`` of
    two members of the node drawn uniformly at random (with replacement, among its
    positive-weight samples): ``η = a + u (b − a)``, ``a <= b`` those two values, ``u ~ U[0, 1)``.
    Unlike a threshold uniform over the node's range, this follows the data's quantiles (it is
    invariant to monotone transforms of a feature) and rarely produces a child smaller than
    ``min_leaf``. The candidate with the largest size-weighted Gaussian entropy gain (eq. (9),
    see :func:`candidate_gains`) is chosen among those whose two children both hold at least
    ``min_leaf`` positive-weight samples; if no candidate is valid, or the node is at depth
    ``max_depth``, the node becomes a leaf. A split is made whenever it is valid, whatever the
    sign of its gain, as in Algorithm 1. ``n_candidates=1`` gives totally random trees.

    Per depth, :meth:`fit` draws from ``generator`` first the candidate features
    (``randint(F, (T, L, C))``) and then the uniforms (``rand(T, L, C, 3)``, in ``z``'s dtype:
    two member picks ``floor(u * count)`` into the node's members in index order, and ``u``).

    The module holds only buffers (no parameters), so ``state_dict`` round-trips a fitted
    forest exactly, including the dtype of the thresholds and the training leaf assignment.

    Buffers (``T = n_trees``, ``V = 2 ** (max_depth + 1) − 1`` nodes in a complete layout):
        feature: ``(T, V)`` long, split feature of internal nodes, ``-1`` otherwise.
        threshold: ``(T, V)``, split threshold of internal nodes, ``0`` otherwise.
        left, right: ``(T, V)`` long, child node ids of internal nodes, ``-1`` otherwise.
        leaf_id: ``(T, V)`` long, leaf index in ``[0, n_leaves[t])`` of leaves (numbered in
            node order), ``-1`` for internal and unreached nodes.
        n_leaves: ``(T,)`` long, leaves per tree (``0`` before ``fit``).
        train_leaves_: ``(N, T)`` long, leaf of each training sample in each tree.
        feature_groups: ``(F,)`` long group index per feature, or empty for one group.
        n_features_: ``()`` long, ``F`` seen by ``fit`` (``0`` before ``fit``).

    Args:
        n_trees: Number of trees ``T >= 1``.
        n_candidates: Random (feature, threshold) candidates per node (``N_x`` in the paper).
        min_leaf: Minimum number of samples in a leaf (``N_D^min``), ``>= 1``.
        max_depth: Maximum depth ``>= 0`` (``0``: the root is the only leaf), at most 20.
        reg: Ridge ``reg > 0`` added to the covariances of the entropy (eq. (9)).
        feature_groups: Group index of each feature, shape ``(F,)``; the entropy is the sum of
            per-group Gaussian entropies (block-diagonal covariance). ``None``: one group (full
            covariance).
        generator: Random generator consumed by :meth:`fit`; ``None`` uses the global RNG.

    Raises:
        TypeError: If an argument has the wrong type.
        ValueError: If an argument is out of range.
    """

    feature: torch.Tensor
    threshold: torch.Tensor
    left: torch.Tensor
    right: torch.Tensor
    leaf_id: torch.Tensor
    n_leaves: torch.Tensor
    train_leaves_: torch.Tensor
    feature_groups: torch.Tensor
    n_features_: torch.Tensor

    def __init__(
        self,
        *,
        n_trees: int,
        n_candidates: int = 1,
        min_leaf: int = 5,
        max_depth: int = 3,
        reg: float = 1e-3,
        feature_groups: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.n_trees = check_int("n_trees", n_trees, 1)
        self.n_candidates = check_int("n_candidates", n_candidates, 1)
        self.min_leaf = check_int("min_leaf", min_leaf, 1)
        self.max_depth = check_int("max_depth", max_depth, 0, _MAX_DEPTH_LIMIT)
        self.reg = _check_reg(reg)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(
                f"generator must be a torch.Generator or None, got {type(generator).__name__}"
            )
        self.generator = generator
        groups = (
            torch.zeros(0, dtype=torch.long)
            if feature_groups is None
            else _check_feature_groups(feature_groups, None).clone()
        )
        shape = (self.n_trees, self.n_nodes_max)
        self.register_buffer("feature", torch.full(shape, -1, dtype=torch.long))
        self.register_buffer("threshold", torch.zeros(shape))
        self.register_buffer("left", torch.full(shape, -1, dtype=torch.long))
        self.register_buffer("right", torch.full(shape, -1, dtype=torch.long))
        self.register_buffer("leaf_id", torch.full(shape, -1, dtype=torch.long))
        self.register_buffer("n_leaves", torch.zeros(self.n_trees, dtype=torch.long))
        self.register_buffer("train_leaves_", torch.zeros(0, self.n_trees, dtype=torch.long))
        self.register_buffer("feature_groups", groups)
        self.register_buffer("n_features_", torch.zeros((), dtype=torch.long))

    # ------------------------------------------------------------------ properties
    @property
    def n_nodes_max(self) -> int:
        """Number of node slots per tree, ``2 ** (max_depth + 1) − 1``."""
        return int(2 ** (self.max_depth + 1) - 1)

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has been called (or a fitted state loaded)."""
        return int(self.n_features_) > 0

    @property
    def leaf_offsets(self) -> torch.Tensor:
        """Offset of each tree's first leaf in the global leaf numbering, shape ``(T,)``."""
        return torch.cumsum(self.n_leaves, 0) - self.n_leaves

    @property
    def total_leaves(self) -> int:
        """Total number of leaves over all trees."""
        return int(self.n_leaves.sum())

    def extra_repr(self) -> str:
        """Summarise the configuration."""
        return (
            f"n_trees={self.n_trees}, n_candidates={self.n_candidates}, "
            f"min_leaf={self.min_leaf}, max_depth={self.max_depth}, reg={self.reg}"
        )

    # ------------------------------------------------------------------ fitting
    def fit(
        self, z: torch.Tensor, sample_weight: torch.Tensor | None = None
    ) -> RandomSubspaceForest:
        """Grow all trees level by level on ``z`` (Algorithm 1, batched over trees).

        Every depth scores all candidates of all nodes of all trees in one tensor computation
        (see :func:`candidate_gains`); the only Python loop is over depth. The buffers are
        replaced by tensors on ``z``'s device (thresholds in ``z``'s dtype), and
        ``train_leaves_`` holds the leaf of each training sample (equal to ``apply(z)``).

        Args:
            z: Features, shape ``(N, F)``.
            sample_weight: Non-negative weights, shape ``(N,)``; ``None`` for ones. Only
                positive-weight samples count towards ``min_leaf`` and the threshold draws;
                zero-weight samples are routed like the others.

        Returns:
            ``self``.

        Raises:
            TypeError: If an input has the wrong type or dtype.
            ValueError: If an input has the wrong shape or invalid values.
        """
        z = _check_float_matrix("z", z)
        n, n_features = z.shape
        device, dtype = z.device, z.dtype
        groups: torch.Tensor | None = None
        if self.feature_groups.numel() > 0:
            groups = _check_feature_groups(self.feature_groups, n_features).to(device)
        weight = _check_sample_weight(sample_weight, z)
        positive = weight > 0  # (N,)
        layout = _group_layout(groups, n_features, device)
        phi = _moment_features(z, weight, layout)  # (N, P)
        zt = z.T.contiguous()  # (F, N)

        n_trees, n_cand, v = self.n_trees, self.n_candidates, self.n_nodes_max
        feature = torch.full((n_trees, v), -1, dtype=torch.long, device=device)
        threshold = torch.zeros(n_trees, v, dtype=dtype, device=device)
        left = torch.full((n_trees, v), -1, dtype=torch.long, device=device)
        node = torch.zeros(n_trees, n, dtype=torch.long, device=device)  # global node ids
        active = torch.ones(n_trees, n, dtype=torch.bool, device=device)
        for depth in range(self.max_depth):
            n_nodes, first = 2**depth, 2**depth - 1
            loc = (node - first).clamp_min(0)  # (T, N), valid where active
            member = active & positive[None, :]  # (T, N)
            cand_feature = _draw_int(n_features, (n_trees, n_nodes, n_cand), self.generator, device)
            u = _draw_uniform((n_trees, n_nodes, n_cand, 3), self.generator, dtype, device)
            values = _candidate_values(zt, cand_feature, loc)  # (T, C, N)
            cand_threshold = _pair_thresholds(zt, cand_feature, loc, member, u)  # (T, L, C)
            scores, go_right = _score(
                values,
                cand_threshold,
                phi,
                layout,
                loc,
                member,
                n_features,
                self.reg,
                self.min_leaf,
            )
            best_gain, best = scores.gain.max(dim=-1)  # (T, L)
            split = torch.isfinite(best_gain)  # (T, L)
            ids = slice(first, first + n_nodes)
            best_feature = cand_feature.gather(2, best[..., None]).squeeze(-1)
            best_threshold = cand_threshold.gather(2, best[..., None]).squeeze(-1)
            feature[:, ids] = torch.where(split, best_feature, -1)
            threshold[:, ids] = torch.where(split, best_threshold, torch.zeros_like(best_threshold))
            global_id = torch.arange(first, first + n_nodes, device=device)[None, :]
            left[:, ids] = torch.where(split, 2 * global_id + 1, -1)
            sample_split = split.gather(1, loc) & active  # (T, N)
            sample_best = best.gather(1, loc)  # (T, N)
            sample_right = go_right.gather(1, sample_best[:, None, :]).squeeze(1)  # (T, N)
            node = torch.where(sample_split, 2 * node + 1 + sample_right.long(), node)
            active = sample_split

        parent = (torch.arange(1, v, device=device) - 1) // 2  # (V - 1,)
        reached = torch.ones(n_trees, v, dtype=torch.bool, device=device)
        reached[:, 1:] = left[:, parent] >= 0
        is_leaf = reached & (left < 0)
        leaf_id = torch.where(is_leaf, torch.cumsum(is_leaf.long(), 1) - 1, -1)
        right = torch.where(left >= 0, left + 1, -1)

        self.feature = feature
        self.threshold = threshold
        self.left = left
        self.right = right
        self.leaf_id = leaf_id
        self.n_leaves = is_leaf.sum(1)
        self.train_leaves_ = leaf_id.gather(1, node).T.contiguous()
        self.n_features_ = torch.tensor(n_features, dtype=torch.long, device=device)
        self.feature_groups = self.feature_groups.to(device)
        return self

    # ------------------------------------------------------------------ inference
    def _check_input(self, z: torch.Tensor) -> torch.Tensor:
        if not self.is_fitted:
            raise RuntimeError("RandomSubspaceForest is not fitted; call fit(z) first")
        z = _check_float_matrix("z", z)
        f = int(self.n_features_)
        if z.shape[1] != f:
            raise ValueError(f"z must have shape (N, F) with F = {f}, got {tuple(z.shape)}")
        return z.to(self.threshold.device)

    @overload
    def apply(self, z: torch.Tensor) -> torch.Tensor: ...

    @overload
    def apply(self, z: Callable[[nn.Module], None]) -> Self: ...

    def apply(self, z: torch.Tensor | Callable[[nn.Module], None]) -> torch.Tensor | Self:
        """Leaf of each sample in each tree (vectorised descent, loop over depth only).

        A sample goes to the right child iff ``z[:, feature] >= threshold``. Called with a
        callable instead of a tensor, this is :meth:`torch.nn.Module.apply` (so parent modules'
        ``.apply(fn)`` keeps working).

        Args:
            z: Features, shape ``(N, F)`` (or a function of a module, see above).

        Returns:
            Local leaf ids, shape ``(N, T)``, long in ``[0, n_leaves[t])`` (or ``self``).

        Raises:
            RuntimeError: If the forest is not fitted.
            ValueError: If ``z`` has the wrong shape or non-finite entries.
        """
        if not isinstance(z, torch.Tensor) and callable(z):
            return super().apply(z)
        return self.leaves(z)

    def leaves(self, z: torch.Tensor) -> torch.Tensor:
        """Leaf of each sample in each tree; same as :meth:`apply` for a tensor.

        Args:
            z: Features, shape ``(N, F)``.

        Returns:
            Local leaf ids, shape ``(N, T)``, long in ``[0, n_leaves[t])``.

        Raises:
            RuntimeError: If the forest is not fitted.
            ValueError: If ``z`` has the wrong shape or non-finite entries.
        """
        z = self._check_input(z)
        n = z.shape[0]
        node = torch.zeros(self.n_trees, n, dtype=torch.long, device=z.device)  # (T, N)
        zt = z.T  # (F, N)
        for _ in range(self.max_depth):
            feat = self.feature.gather(1, node)  # (T, N)
            internal = feat >= 0
            value = zt.gather(0, feat.clamp_min(0))  # (T, N)
            go_right = value >= self.threshold.gather(1, node)  # compared in promoted dtype
            child = torch.where(go_right, self.right.gather(1, node), self.left.gather(1, node))
            node = torch.where(internal, child, node)
        return self.leaf_id.gather(1, node).T.contiguous()

    def global_leaves(self, z: torch.Tensor) -> torch.Tensor:
        """Global leaf index (tree offset + local leaf id) of each sample in each tree.

        Args:
            z: Features, shape ``(N, F)``.

        Returns:
            Global leaf ids, shape ``(N, T)``, long in ``[0, total_leaves)``.
        """
        return self.leaves(z) + self.leaf_offsets[None, :]

    def embedding(self, z: torch.Tensor) -> torch.Tensor:
        """Random-trees embedding: one-hot leaf memberships over all trees (Sect. 4.3).

        Args:
            z: Features, shape ``(N, F)``.

        Returns:
            Sparse COO tensor of shape ``(N, total_leaves)`` in ``z``'s dtype with exactly
            ``T`` ones per row (columns ordered by :attr:`leaf_offsets`).
        """
        leaves = self.global_leaves(z)  # (N, T)
        n = leaves.shape[0]
        rows = torch.arange(n, device=leaves.device).repeat_interleave(self.n_trees)
        indices = torch.stack([rows, leaves.reshape(-1)])
        values = torch.ones(n * self.n_trees, dtype=z.dtype, device=leaves.device)
        with torch.sparse.check_sparse_tensor_invariants(enable=False):  # type: ignore[no-untyped-call]
            emb = torch.sparse_coo_tensor(
                indices, values, (n, self.total_leaves), is_coalesced=True
            )
        return emb

    def _dense_embedding(self, z: torch.Tensor) -> torch.Tensor:
        leaves = self.global_leaves(z)  # (N, T)
        out = torch.zeros(leaves.shape[0], self.total_leaves, dtype=z.dtype, device=leaves.device)
        return out.scatter_(1, leaves, 1.0)

    def affinity(self, z: torch.Tensor, other: torch.Tensor | None = None) -> torch.Tensor:
        """Fraction of trees in which two samples share a leaf, ``E Eᵀ / T``.

        Args:
            z: Features, shape ``(N, F)``.
            other: Optional second set of samples, shape ``(M, F)``; defaults to ``z``.

        Returns:
            Affinity matrix, shape ``(N, M)`` (``(N, N)`` when ``other`` is ``None``), entries in
            ``[0, 1]``, symmetric with unit diagonal when ``other`` is ``None``.
        """
        e = self._dense_embedding(z)  # (N, total_leaves)
        e2 = e if other is None else self._dense_embedding(other)
        return (e @ e2.T) / self.n_trees

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Alias of :meth:`apply`.

        Args:
            z: Features, shape ``(N, F)``.

        Returns:
            Local leaf ids, shape ``(N, T)``.
        """
        return self.leaves(z)

    # ------------------------------------------------------------------ state dict
    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        # Data-dependent buffers (thresholds' dtype, training assignment size, feature groups)
        # are resized to the incoming tensors so a fresh module loads a fitted state exactly.
        n_trees, v = self.n_trees, self.n_nodes_max
        for name in ("threshold", "train_leaves_", "feature_groups"):
            incoming = state_dict.get(prefix + name)
            if not isinstance(incoming, torch.Tensor):
                continue
            if name == "threshold":
                compatible = tuple(incoming.shape) == (n_trees, v)
            elif name == "train_leaves_":
                compatible = incoming.dim() == 2 and incoming.shape[1] == n_trees
            else:
                compatible = incoming.dim() == 1
            if compatible:
                current = self._buffers[name]
                device = incoming.device if current is None else current.device
                self._buffers[name] = torch.empty_like(incoming, device=device)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
