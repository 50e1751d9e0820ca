"""Random-subspace partitioning trees (Algorithm 1) and the random-trees embedding.

A :class:`RandomSubspaceForest` grows ``n_trees`` axis-aligned binary trees on a feature matrix
``z`` of shape ``(N, F)``. Every node draws ``n_candidates`` random tests ``z[:, j] >= η`` and
keeps the one with the largest Gaussian entropy gain (eq. (9), size-weighted), subject to the
minimum leaf size ``N_D^min`` (``min_leaf``). With ``n_candidates=1`` the trees are totally
random (Geurts et al. 2006). At the trajectory level a trajectory's feature vector is its
flattened ``(T+1) * D`` states and ``feature_groups`` assigns each feature to its phase index, so
that the entropy is the sum of per-phase Gaussian entropies (block-diagonal covariance);
``subspace_gain=True`` scores a test by the entropy gain of its own feature's group alone.

All candidates of all nodes of all trees at one depth are scored in one batched pass over the
samples, in time and memory linear in ``trees × samples × candidates``: for every (tree, sample)
the outcomes of the node's candidate tests are packed into a bit pattern, and the weighted
moment features ``[w, w z, w z zᵀ]`` (per feature group) are summed per
``(tree, node, pattern)`` with ``scatter_add_``; the per-candidate sums of both children follow
by contracting the patterns with their bits. With many moments (trajectory-level features) and
few nodes the sums are one-hot matrix products over chunks of samples instead. Candidates that
send the same samples to the same side get identical sums, so ties go to the first of them. The
entropies come from one batched Cholesky factorisation. The random members that define the
thresholds are found with running per-node member counts, without sorting (up to 16 nodes per
depth). Passes over the samples go in chunks of a fixed number of elements (cache-sized on CPU),
so the temporaries stay small; the only other Python loop is over depth.

Trees are stored as tensors in a complete binary layout: node ``i`` has children ``2i + 1``
(left, ``z[:, feature] < threshold``) and ``2i + 2`` (right, ``z[:, feature] >= threshold``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import NamedTuple, Self, overload

import torch
from torch import nn

from torch_eioc._validation import (
    ValidatedModule,
    check_bool,
    check_int,
    check_loaded_tensor,
    float_data,
)

__all__ = [
    "RandomSubspaceForest",
    "SplitScores",
    "candidate_gains",
    "gaussian_entropy",
    "grouped_gaussian_entropy",
]

_LOG_2PIE = math.log(2.0 * math.pi * math.e)

#: Elements (roughly ``trees × samples × max(candidates, moments)``) processed per chunk of
#: samples on CPU; small enough for the temporaries to stay in cache. Accelerators use
#: :data:`_CHUNK_ELEMENTS_ACCELERATOR`.
_CHUNK_ELEMENTS = 1 << 19
_CHUNK_ELEMENTS_ACCELERATOR = 1 << 26
#: Elements of each of the two reused buffers of the descent by a per-pattern table, per chunk
#: of samples on CPU (1 MiB long); accelerators use :data:`_CHUNK_ELEMENTS_ACCELERATOR`.
_DESCENT_ELEMENTS = 1 << 17
#: The descent uses the per-pattern move table (``(L + 1) · 2 ** C`` entries per tree) only
#: for at least this many samples per entry; below, the per-node code (measured crossover).
_DESCENT_TABLE_RATIO = 4

#: Most candidates packed into one bit pattern (``2 ** bits`` bins per node and pattern group).
_MAX_PATTERN_BITS = 8

#: On CPU the scatter bins are replicated (at most ``_MAX_BIN_COPIES`` times) up to
#: ``_MIN_SCATTER_BINS`` per (tree, moment), so that consecutive adds rarely hit one address.
_MIN_SCATTER_BINS = 32
_MAX_BIN_COPIES = 8

#: Up to this many nodes per depth, every sample is tested against the candidates of all the
#: nodes (streaming, no per-sample table lookups) and its own node's outcomes are selected.
_BROADCAST_NODES = 2

#: Most ``(groups, trees, moments, nodes + 1, patterns)`` bins of one depth's moment sums.
_BINS = 1 << 24

#: From this many moments per sample (and up to ``_DENSE_NODES`` nodes), the child sums are
#: one-hot matrix products instead of bit-pattern scatters.
_DENSE_MOMENTS = 64
_DENSE_NODES = 16

#: Most nodes per depth for which the threshold members are located with running per-node
#: counts (linear in ``nodes × samples``); deeper levels use one stable sort per depth.
_COUNT_NODES = 16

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
    x = float_data(name, x, finite=False)[0]  # the dtype rule: integers are promoted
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
    """Padded layout of feature groups.

    ``feature_index (G, S)`` feature ids, ``mask (G, S)`` their validity and ``group (F,)`` the
    group of every feature (all ``0`` without groups).
    """

    feature_index: torch.Tensor
    mask: torch.Tensor
    group: torch.Tensor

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
        return _GroupLayout(
            index, torch.ones_like(index, dtype=torch.bool), torch.zeros_like(index[0])
        )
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
    return _GroupLayout(index, mask, inverse)


def _weighted_centre(z: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean of the features, shape ``(F,)`` (the centre of :func:`_moment_features`)."""
    return (weight[:, None] * z).sum(0) / weight.sum()


def _moment_features(
    z: torch.Tensor, weight: torch.Tensor, layout: _GroupLayout, centre: torch.Tensor | None = None
) -> torch.Tensor:
    """Weighted per-sample moment features, shape ``(N, P)`` with ``P = 2 + F + G * S(S+1)/2``.

    Columns: ``w``, ``w · zc`` ``(F)``, the upper triangle of ``w · zc_g zc_gᵀ`` per group
    ``(G * S(S+1)/2)``, and the unweighted indicator ``w > 0`` (for sample counts); ``zc`` is
    ``z`` centred at its weighted mean ``centre`` (:func:`_weighted_centre`, computed if
    ``None``; the moments are translation invariant, centring limits round-off).
    """
    n = z.shape[0]
    zc = z - (_weighted_centre(z, weight) if centre is None else centre)  # (N, F)
    zg = zc[:, layout.feature_index] * layout.mask  # (N, G, S)
    iu, ju = torch.triu_indices(layout.size, layout.size, device=z.device)
    outer = zg[:, :, iu] * zg[:, :, ju]  # (N, G, S(S+1)/2)
    moments = torch.cat([torch.ones_like(zc[:, :1]), zc, outer.reshape(n, -1)], dim=1)
    positive = (weight > 0).to(z.dtype)[:, None]  # (N, 1)
    return torch.cat([weight[:, None] * moments, positive], dim=1)


def _entropy_from_sums(
    sums: torch.Tensor,
    layout: _GroupLayout,
    n_features: int,
    reg: float,
    *,
    per_group: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Grouped Gaussian entropy of the MaxEnt fit of weighted moment sums.

    Args:
        sums: Sums of :func:`_moment_features` columns, shape ``(..., P)``.
        layout: Group layout.
        n_features: ``F``.
        reg: Ridge added to every group covariance.
        per_group: Return the entropy and flag of every group, shape ``(..., G)``, instead of
            their sum and conjunction.

    Returns:
        Entropy ``(...)`` and a positive-definiteness flag ``(...)`` (bool); ``(..., G)`` each
        with ``per_group``.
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
    logdet = 2.0 * torch.log(diag_l).sum(-1)  # (..., G)
    if per_group:
        ok_g = info == 0  # (..., G)
        sizes = layout.mask.sum(-1).to(sums.dtype)  # (G,)
        entropy_g = 0.5 * (logdet + sizes * _LOG_2PIE)
        return torch.where(ok_g, entropy_g, torch.zeros_like(entropy_g)), ok_g
    ok = (info == 0).all(-1)  # (...)
    entropy = 0.5 * (logdet.sum(-1) + n_features * _LOG_2PIE)
    return torch.where(ok, entropy, torch.zeros_like(entropy)), ok


def _chunks(
    n: int, n_rows: int, width: int, device: torch.device, scale: int = 1
) -> list[tuple[int, int]]:
    """Equal chunks ``[start, end)`` of ``n`` samples, each of about ``_CHUNK_ELEMENTS``.

    Args:
        n: Number of samples.
        n_rows: Rows processed per sample (the number of trees).
        width: Elements per (row, sample), e.g. ``max(candidates, moments)``.
        device: Device of the data (accelerators use larger chunks).
        scale: Multiplier of the element budget.

    Returns:
        The chunk bounds, covering ``[0, n)`` in order.
    """
    budget = scale * (_CHUNK_ELEMENTS if device.type == "cpu" else _CHUNK_ELEMENTS_ACCELERATOR)
    step = max(1, budget // max(1, n_rows * width))
    n_chunks = max(1, round(n / step))  # chunks of 2/3 to 3/2 of the budget
    step = -(-n // n_chunks)
    return [(s, min(n, s + step)) for s in range(0, n, step)]


def _accumulation_dtype(dtype: torch.dtype, device: torch.device) -> torch.dtype:
    """Dtype of the moment sums: float64, except on MPS (no float64) where float32."""
    if device.type == "mps":
        return torch.promote_types(dtype, torch.float32)
    return torch.float64


def _pattern_bits(n_cand: int, n_nodes: int, n_samples: int, n_trees: int, p: int) -> int:
    """Candidates packed per bit pattern, balancing the scatter against the bins.

    With ``b`` bits and ``G = ceil(C / b)`` groups, the scatter adds ``G · N`` moment rows per
    tree and the bins hold ``G · (L + 1) · 2 ** b`` rows per tree (zeroed, reduced and
    contracted: about three passes); ``b`` minimises the sum, at most ``_MAX_PATTERN_BITS``
    and within ``_BINS`` elements.
    """
    best_bits, best_cost = 1, math.inf
    for bits in range(1, min(n_cand, _MAX_PATTERN_BITS) + 1):
        groups = -(-n_cand // bits)
        rows = groups * (n_nodes + 1) << bits
        if bits > 1 and n_trees * p * rows > _BINS:
            break
        cost = groups * n_samples + 3 * rows
        if cost <= best_cost:  # ties go to more bits (fewer groups)
            best_bits, best_cost = bits, cost
    return best_bits


def _pattern_sums(
    z: torch.Tensor,
    phi: torch.Tensor,
    node: torch.Tensor,
    first: int,
    feature: torch.Tensor,
    threshold: torch.Tensor,
    patterns: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Node and right-child sums by bit patterns (few moments, see :func:`_split_sums`).

    For each (tree, sample) the outcomes ``z[n, feature] >= threshold`` of the candidates of the
    sample's node are packed into a bit pattern (``b`` candidates per pattern group) and the
    moments are summed per ``(tree, node, pattern)`` with one ``scatter_add_`` per group:
    ``O(T · N · (C + P · ceil(C / b)))``. A candidate's right-child sums are the sums over the
    patterns with its bit set.

    Args:
        z: Features, shape ``(N, F)``.
        phi: Moments, shape ``(N, P)``, in the accumulation dtype.
        node: Node id of each sample, shape ``(T, N)``; node ``l`` is id ``first + l``.
        first: Id of node ``0``.
        feature: Candidate features, shape ``(T, L, C)``.
        threshold: Candidate thresholds, shape ``(T, L, C)``, in ``z``'s dtype.
        patterns: If a list and all candidates fit one pattern (``C <= b``), the pattern of
            every sample's own node (bit ``c``: ``z[n, feature] >= threshold`` of candidate
            ``c``; arbitrary for samples in no scored node), shape ``(T, N)``, uint8, is
            appended to it.

    Returns:
        Node sums ``(T, L, P)`` and right-child sums ``(T, L, C, P)``.
    """
    n_trees, n_nodes, n_cand = feature.shape
    n, n_features = z.shape
    p = phi.shape[1]
    device = z.device
    bits = _pattern_bits(n_cand, n_nodes, n, n_trees, p)
    n_groups = -(-n_cand // bits)
    record = None
    if patterns is not None and n_groups == 1:
        record = torch.empty(n_trees, n, dtype=torch.uint8, device=device)
        patterns.append(record)
    n_bins = (n_nodes + 1) << bits  # bin row 0: samples in no scored node
    # Row 0 of the tables is a dummy for samples outside the scored nodes.
    feat_tab = torch.cat([feature.new_zeros(n_trees, 1, n_cand), feature], 1)
    thr_tab = torch.cat([threshold.new_zeros(n_trees, 1, n_cand), threshold], 1)
    feat_tab = feat_tab.reshape(-1, n_cand)  # (T (L + 1), C)
    thr_tab = thr_tab.reshape(-1, n_cand)
    cand = torch.arange(n_cand, device=device)
    # (C, G): candidate c adds 2 ** (c mod b) to the pattern of its group.
    pack = torch.where(
        (cand // bits)[:, None] == torch.arange(n_groups, device=device)[None, :],
        torch.pow(2.0, (cand % bits).to(torch.float32))[:, None],
        torch.zeros((), dtype=torch.float32, device=device),
    )
    tree_row = torch.arange(n_trees, device=device)[:, None] * (n_nodes + 1)  # (T, 1)
    phi_t = phi.T.contiguous()  # (P, N): scatters along a contiguous sample axis
    # Few bins serialise the scatter on a few memory locations: on CPU, spread the samples over
    # replicas of the bins (by sample index, so chunking does not matter), summed at the end.
    copies = min(_MAX_BIN_COPIES, -(-_MIN_SCATTER_BINS // n_bins)) if device.type == "cpu" else 1
    copy_of = torch.arange(n, device=device) % copies * n_bins  # (N,)
    bins = torch.zeros(n_groups, n_trees, p, copies * n_bins, dtype=phi.dtype, device=device)
    zt = z.T.contiguous()  # (F, N)
    broadcast = n_nodes <= _BROADCAST_NODES
    all_features = feature.reshape(-1)  # (T L C,)
    all_thresholds = threshold[..., None]  # (T, L, C, 1)
    width = max(n_cand * (n_nodes if broadcast else 1), p)
    for s, e in _chunks(n, n_trees, width, device):
        m = e - s
        local = (node[:, s:e] - (first - 1)).clamp_min_(0)  # (T, m): 0 = no scored node
        if broadcast:  # test every sample against the candidates of all nodes, then select
            values = zt[:, s:e].index_select(0, all_features).view(n_trees, n_nodes, n_cand, m)
            right = torch.empty(n_trees, n_nodes, n_cand, m, dtype=torch.float32, device=device)
            torch.ge(values, all_thresholds, out=right)  # 0/1 straight into float32
            pattern = pack.T @ right  # (T, L, G, m)
            if n_nodes > 1:  # samples in no scored node (bin row 0) take node 0's pattern
                at = (local - 1).clamp_min_(0)[:, None, None, :].expand(-1, 1, n_groups, -1)
                pattern = pattern.gather(1, at)
            pattern = pattern[:, 0]  # (T, G, m)
        else:
            rows = (local + tree_row).reshape(-1)
            feat = feat_tab.index_select(0, rows).view(n_trees, m, n_cand)
            thr = thr_tab.index_select(0, rows).view(n_trees, m, n_cand)
            values = z[s:e][None].expand(n_trees, m, n_features).gather(2, feat)
            right = torch.empty(n_trees, m, n_cand, dtype=torch.float32, device=device)
            torch.ge(values, thr, out=right)
            pattern = (right @ pack).transpose(1, 2)  # (T, G, m)
        if record is not None:
            record[:, s:e] = pattern[:, 0]  # exact small integers
        key = pattern.long().add_(((local << bits) + copy_of[s:e])[:, None, :])  # (T, G, m)
        src = phi_t[None, :, s:e].expand(n_trees, p, m)
        for g in range(n_groups):  # one group unless more than _MAX_PATTERN_BITS candidates
            bins[g].scatter_add_(2, key[:, g : g + 1].expand(n_trees, p, m), src)
    bins = bins.view(n_groups, n_trees, p, copies, n_bins).sum(3)
    sums = bins.view(n_groups, n_trees, p, n_nodes + 1, 1 << bits)[:, :, :, 1:]  # (G, T, P, L, K)
    parent = sums[0].sum(-1).transpose(1, 2)  # (T, L, P)
    codes = torch.arange(1 << bits, device=device)
    bit = (codes[None, :] >> torch.arange(bits, device=device)[:, None]) & 1  # (b, K)
    right = torch.einsum("gtplk,bk->tlgbp", sums, bit.to(phi.dtype))  # (T, L, G, b, P)
    return parent, right.reshape(n_trees, n_nodes, -1, p)[:, :, :n_cand]


def _dense_sums(
    z: torch.Tensor,
    phi: torch.Tensor,
    node: torch.Tensor,
    first: int,
    feature: torch.Tensor,
    threshold: torch.Tensor,
    bounds: list[tuple[int, int]],
    acc: torch.dtype,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Node and right-child sums by one-hot matrix products (many moments).

    Per chunk of samples, the ``(T, L (C + 1), m)`` indicators of "in node ``l`` and right of
    candidate ``c``" (and "in node ``l``") multiply the ``(m, P)`` moments in ``phi``'s dtype,
    and the chunk products are summed in ``acc``: ``O(T · N · L · C · P)`` multiply-adds at
    matrix-product speed, which beats the pattern scatter when ``P`` is large and ``L`` small
    (trajectory-level features).

    Args:
        z: Features, shape ``(N, F)``.
        phi: Moments, shape ``(N, P)``.
        node: Node id of each sample, shape ``(T, N)``; node ``l`` is id ``first + l``.
        first: Id of node ``0``.
        feature: Candidate features, shape ``(T, L, C)``.
        threshold: Candidate thresholds, shape ``(T, L, C)``, in ``z``'s dtype.
        bounds: Chunks of samples (:func:`_chunks`).
        acc: Dtype of the sums.

    Returns:
        Node sums ``(T, L, P)`` and right-child sums ``(T, L, C, P)``, in ``acc`` (in
        ``phi``'s dtype if there is a single chunk).
    """
    n_trees, n_nodes, n_cand = feature.shape
    p = phi.shape[1]
    device = z.device
    zt = z.T.contiguous()  # (F, N)
    ids = torch.arange(first, first + n_nodes, device=device)[None, :, None]  # (1, L, 1)
    all_features = feature.reshape(-1)  # (T L C,)
    all_thresholds = threshold[..., None]  # (T, L, C, 1)
    sums = torch.zeros((), dtype=acc, device=device)
    for s, e in bounds:
        m = e - s
        values = zt[:, s:e].index_select(0, all_features).view(n_trees, n_nodes, n_cand, m)
        mat = torch.empty(n_trees, n_nodes, n_cand + 1, m, dtype=phi.dtype, device=device)
        torch.ge(values, all_thresholds, out=mat[:, :, :n_cand])
        torch.eq(node[:, None, s:e], ids, out=mat[:, :, n_cand])  # in node l
        mat[:, :, :n_cand] *= mat[:, :, n_cand, None]
        chunk = mat.view(-1, m) @ phi[s:e]
        sums = chunk if len(bounds) == 1 else sums + chunk  # one chunk: kept in phi's dtype
    sums = sums.view(n_trees, n_nodes, n_cand + 1, p)
    return sums[:, :, n_cand], sums[:, :, :n_cand]


def _signatures(positive: torch.Tensor, exact_sum: int, dtype: torch.dtype) -> torch.Tensor | None:
    """Fixed pseudo-random integer signatures of the positive-weight samples.

    Sums of up to ``exact_sum`` of them are exact in ``dtype``, so equal signature sums
    identify equal sample sets (up to a chance of about ``2 ** -32`` per pair of sets).

    Args:
        positive: Positive-weight samples, shape ``(N,)``, bool.
        exact_sum: Most signatures summed in ``dtype`` at once.
        dtype: Floating dtype of the sums.

    Returns:
        Signatures, shape ``(N, S)`` in ``dtype`` (zero for zero-weight samples), or ``None``
        if ``dtype`` cannot hold exact sums of ``exact_sum`` of them.
    """
    digits = round(-math.log2(torch.finfo(dtype).eps)) + 1  # 24 for float32, 53 for float64
    bits = digits - exact_sum.bit_length()  # signatures below 2 ** bits
    if bits < 4:
        return None
    bits = min(bits, 32)
    n_columns = -(-32 // bits)
    gen = torch.Generator(positive.device).manual_seed(0)
    n = positive.shape[0]
    sig = torch.randint(0, 1 << bits, (n, n_columns), generator=gen, device=positive.device)
    return sig.to(dtype) * positive[:, None]


def _split_sums(
    z: torch.Tensor,
    phi: torch.Tensor,
    node: torch.Tensor,
    first: int,
    feature: torch.Tensor,
    threshold: torch.Tensor,
    patterns: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sums of moment features per node and per (node, candidate) child.

    Linear in the samples, in chunks of samples, with no ``(T, L, N)`` one-hot matrix and no
    sort: by bit patterns (:func:`_pattern_sums`) for few moments, by one-hot matrix products
    (:func:`_dense_sums`) for many moments and few nodes. Candidates that send the same
    positive-weight samples of a node right get the sums of the first of them, so that their
    gains tie exactly and the first is chosen whatever the rounding: equal sets are recognised
    by exact integer sums of fixed pseudo-random sample signatures (and equal counts).

    Args:
        z: Features, shape ``(N, F)``.
        phi: Moment features, shape ``(N, P)`` (:func:`_moment_features`); zero rows (zero
            weight) contribute nothing, the last column counts positive-weight samples.
        node: Node id of each sample in each tree, shape ``(T, N)``, long; the nodes scored are
            ``first, ..., first + L - 1`` and other ids are ignored.
        first: Id of node ``0`` of ``feature``.
        feature: Candidate features, shape ``(T, L, C)``, long in ``[0, F)``.
        threshold: Candidate thresholds, shape ``(T, L, C)``, in ``z``'s dtype.
        patterns: Passed to :func:`_pattern_sums` (the bit patterns of the candidates' tests,
            when that path is taken with one pattern group).

    Returns:
        Node sums ``(T, L, P)``, left-child sums ``(T, L, C, P)`` and right-child sums
        ``(T, L, C, P)``, in float64 (float32 on MPS; ``z``'s dtype for one-hot products over a
        single chunk).
    """
    n_trees, n_nodes, n_cand = feature.shape
    n = z.shape[0]
    p = phi.shape[1]
    device = z.device
    acc = _accumulation_dtype(z.dtype, device)
    positive = phi[:, -1] > 0
    if p >= _DENSE_MOMENTS and n_nodes <= _DENSE_NODES:
        # Chunk products in z's dtype (float32 for half inputs), summed in the accumulation dtype.
        work = z.dtype if z.dtype in (torch.float32, torch.float64) else torch.float32
        bounds = _chunks(n, n_trees, n_nodes * (n_cand + 1), device, scale=16)
        # Signature sums must be exact per chunk in ``work`` and over all chunks in ``acc``.
        longest = n if work == acc else max(e - s for s, e in bounds)
        signature = _signatures(positive, longest, work)
        moments = phi.to(work) if signature is None else torch.cat([phi.to(work), signature], 1)
        parent, right = _dense_sums(z, moments, node, first, feature, threshold, bounds, acc)
    else:
        signature = _signatures(positive, n, acc)
        moments = phi.to(acc) if signature is None else torch.cat([phi.to(acc), signature], 1)
        parent, right = _pattern_sums(z, moments, node, first, feature, threshold, patterns)
    if signature is not None:
        key = right[..., p - 1 :]  # (T, L, C, 1 + S): count and signature sums, exact
        same = (key[..., :, None, :] == key[..., None, :, :]).all(-1)  # (T, L, C, C)
        index = torch.arange(n_cand, device=device)
        first_tied = torch.where(same, index, n_cand).amin(-1)  # (T, L, C)
        right, parent = right[..., :p].contiguous(), parent[..., :p].contiguous()
        if bool((first_tied != index).any()):
            right = right.gather(2, first_tied[..., None].expand_as(right))
    return parent, parent[:, :, None, :] - right, right


def _members_at_ranks(
    node: torch.Tensor, first: int, positive: torch.Tensor, rank: torch.Tensor
) -> torch.Tensor:
    """The members of given ranks (in sample-index order) of every node, without sorting.

    Members of node ``l`` are the positive-weight samples with ``node == first + l``. One pass
    over the samples in chunks keeps running per-node member counts; within a chunk the
    per-node cumulative counts locate the wanted ranks (``searchsorted``). Linear in
    ``nodes × trees × samples``; for more than :data:`_COUNT_NODES` nodes one stable sort of
    the node ids is used instead.

    Args:
        node: Node id of each sample in each tree, shape ``(T, N)``, long.
        first: Id of node ``0``.
        positive: Whether each sample has positive weight, shape ``(N,)``, bool.
        rank: Wanted ranks, shape ``(T, L, Q)``, long; a rank outside ``[0, count)`` gives
            sample ``0``.

    Returns:
        Sample indices, shape ``(T, L, Q)``, long.
    """
    n_trees, n_nodes, n_query = rank.shape
    n = node.shape[1]
    device = node.device
    if first == 0 and n_nodes == 1:  # the root: its members are the positive samples
        index = torch.nonzero(positive).squeeze(1)  # (N_+,)
        valid = (rank >= 0) & (rank < index.shape[0])
        return torch.where(valid, index[rank.clamp(0, max(index.shape[0] - 1, 0))], 0)
    if n_nodes > _COUNT_NODES:
        key = torch.where(positive[None, :] & (node >= first), node - first, n_nodes)  # (T, N)
        order = torch.argsort(key, dim=1, stable=True)
        tree = torch.arange(n_trees, device=device)[:, None]
        counts = torch.bincount(
            (tree * (n_nodes + 1) + key).reshape(-1), minlength=n_trees * (n_nodes + 1)
        ).reshape(n_trees, n_nodes + 1)[:, :n_nodes]
        start = torch.cumsum(counts, 1) - counts  # (T, L)
        valid = (rank >= 0) & (rank < counts[..., None])
        pick = (start[..., None] + rank.clamp_min(0)).clamp_max(n - 1).reshape(n_trees, -1)
        sample = order.gather(1, pick).reshape(n_trees, n_nodes, n_query)
        return torch.where(valid, sample, 0)
    found = torch.zeros_like(rank)
    index_dtype = torch.int32 if n < 2**31 else torch.long  # int32 counts: half the traffic
    rank = rank.to(index_dtype)
    seen = torch.zeros(n_trees, n_nodes, 1, dtype=index_dtype, device=device)
    ids = torch.arange(first, first + n_nodes, device=device)[None, :, None]  # (1, L, 1)
    for s, e in _chunks(n, n_trees, n_nodes, device):
        chunk = torch.where(positive[None, s:e], node[:, s:e], -1)  # (T, m)
        count = torch.cumsum(chunk[:, None, :] == ids, dim=2, dtype=index_dtype)  # (T, L, m)
        wanted = rank - seen  # (T, L, Q): rank within this chunk
        at = torch.searchsorted(count, wanted, right=True)  # first position with count > wanted
        here = (wanted >= 0) & (at < e - s)
        found = torch.where(here, at.long() + s, found)
        seen = seen + count[..., -1:]
    return found


def _pair_thresholds(
    zt: torch.Tensor,
    feature: torch.Tensor,
    node: torch.Tensor,
    first: int,
    positive: torch.Tensor,
    counts: torch.Tensor,
    u: torch.Tensor,
) -> torch.Tensor:
    """Thresholds uniform between the values of two random members of each node.

    Member ``j`` (in sample-index order) of node ``l`` is drawn as ``floor(u * count_l)``.

    Args:
        zt: ``z.T``, shape ``(F, N)``.
        feature: Candidate features, shape ``(T, L, C)``.
        node: Node id of each sample, shape ``(T, N)``; node ``l`` is id ``first + l``.
        first: Id of node ``0``.
        positive: Positive-weight samples, shape ``(N,)``, bool.
        counts: Number of members of each node, shape ``(T, L)``, long.
        u: Uniform draws in ``[0, 1)``, shape ``(T, L, C, 3)``: two member picks and the
            position between their values.

    Returns:
        Thresholds, shape ``(T, L, C)``; ``0`` for empty nodes.
    """
    n_trees, n_nodes, n_cand = feature.shape
    size = counts[..., None, None]  # (T, L, 1, 1)
    offset = torch.minimum((u[..., :2] * size).long(), (size - 1).clamp_min(0))  # (T, L, C, 2)
    sample = _members_at_ranks(node, first, positive, offset.reshape(n_trees, n_nodes, -1))
    sample = sample.reshape(n_trees, n_nodes, n_cand, 2)
    values = zt[feature[..., None].expand_as(sample), sample]  # (T, L, C, 2)
    lo, hi = values.min(-1).values, values.max(-1).values
    threshold = lo + u[..., 2] * (hi - lo)
    return torch.where(counts[..., None] > 0, threshold, torch.zeros_like(threshold))


def _descend(
    zt: torch.Tensor,
    node: torch.Tensor,
    first: int,
    feature: torch.Tensor,
    threshold: torch.Tensor,
    step: torch.Tensor,
) -> None:
    """One level of descent, in place and in chunks of samples.

    A sample at node ``first + l`` moves to ``node + step[:, l] + (z[feature] >= threshold)``;
    nodes that do not split have ``step = 0`` and ``threshold = +inf``, so their samples (and
    samples at other depths) stay.

    Args:
        zt: ``z.T``, shape ``(F, N)``.
        node: Node id of each sample, shape ``(T, N)``, long; updated in place.
        first: Id of the first node of the tables.
        feature: Split feature per node, shape ``(T, L)``, long in ``[0, F)``.
        threshold: Split threshold per node, shape ``(T, L)``; ``+inf`` where not split.
        step: ``left child − node`` per split node, ``0`` elsewhere, shape ``(T, L)``, long.
    """
    n_trees = node.shape[0]
    n = node.shape[1]
    # Column 0 of the tables is a dummy (no move) for samples at other depths.
    feat_tab = torch.cat([feature.new_zeros(n_trees, 1), feature], 1)  # (T, L + 1)
    thr_tab = torch.cat([threshold.new_full((n_trees, 1), math.inf), threshold], 1)
    step_tab = torch.cat([step.new_zeros(n_trees, 1), step], 1)
    for s, e in _chunks(n, n_trees, 1, node.device):
        current = node[:, s:e]  # a view: updated in place
        local = (current - (first - 1)).clamp_min_(0)  # (T, m)
        value = zt[:, s:e].gather(0, feat_tab.gather(1, local))
        current += step_tab.gather(1, local)
        current += value >= thr_tab.gather(1, local)


def _descend_by_pattern(
    node: torch.Tensor,
    first: int,
    pattern: torch.Tensor,
    best: torch.Tensor,
    step: torch.Tensor,
    n_cand: int,
    by_table: bool | None = None,
) -> None:
    """One level of descent by the recorded outcomes of the candidates' tests, in place.

    Same moves as :func:`_descend` with the chosen candidates' features and thresholds: the
    outcomes were computed by the same comparisons when the candidates were scored
    (:func:`_pattern_sums`), so one table lookup per (tree, sample) replaces the feature lookup.
    Two equivalent lookups: a per-node code ``step · 256 + (bit mask of the chosen candidate)``
    (``T × (L + 1)`` entries, two more passes per sample), or, when the table is small next to
    the samples (``(L + 1) · 2 ** C <= N / _DESCENT_TABLE_RATIO``), the move of a sample at node
    ``first + l`` with pattern ``p``, ``step[:, l] + bit best[:, l] of p``, tabulated for the
    ``2 ** n_cand`` patterns of every node (one gather per sample).

    Args:
        node: Node id of each sample, shape ``(T, N)``, long; updated in place.
        first: Id of the first node of the tables.
        pattern: Bit patterns of the candidates' outcomes at each sample's node, shape
            ``(T, N)``, uint8 (bit ``c`` for candidate ``c < n_cand``).
        best: Chosen candidate per node, shape ``(T, L)``, long; ``-1`` where not split.
        step: ``left child − node`` per split node, ``0`` elsewhere, shape ``(T, L)``, long.
        n_cand: Number of candidates ``C <= 8`` (the patterns are below ``2 ** C``).
        by_table: Force the per-pattern table (``True``) or the per-node code (``False``);
            ``None``: by the size rule above.
    """
    n_trees, n = node.shape
    n_nodes = best.shape[1]
    codes = 1 << n_cand
    if by_table is None:
        by_table = (n_nodes + 1) * codes * _DESCENT_TABLE_RATIO <= n
    if not by_table:
        # code = step · 256 + (bit mask of the chosen candidate); column 0: other depths
        mask = torch.where(best >= 0, torch.ones_like(best) << best.clamp_min(0), 0)  # (T, L)
        code = torch.cat([step.new_zeros(n_trees, 1), (step << 8) + mask], 1)  # (T, L + 1)
        for s, e in _chunks(n, n_trees, 1, node.device):
            current = node[:, s:e]  # a view: updated in place
            local = (current - (first - 1)).clamp_min_(0)  # (T, m)
            move = code.gather(1, local)
            current += move >> 8
            current += (pattern[:, s:e].long() & move) != 0
        return
    # moves (T, L + 1, 2^C), row 0 for samples at other depths (no move); int32 while the
    # steps (below first + L + 1) fit
    small = first + n_nodes + 1 < 2**31
    table = torch.zeros(
        n_trees, n_nodes + 1, codes, dtype=torch.int32 if small else torch.long, device=node.device
    )
    values = torch.arange(codes, device=node.device)  # (2^C,)
    torch.add(
        step[..., None],
        (values >> best.clamp_min(0)[..., None]) & (best[..., None] >= 0),
        out=table[:, 1:],
    )
    table = table.view(n_trees, -1)
    # small chunks and two buffers for all of them: fresh MiB-sized temporaries cost a page
    # fault per page on CPU (more than the arithmetic)
    budget = _DESCENT_ELEMENTS if node.device.type == "cpu" else _CHUNK_ELEMENTS_ACCELERATOR
    width = min(n, max(1, budget // n_trees))
    index_buf = node.new_empty(n_trees * width)
    move_buf = table.new_empty(n_trees * width)
    for s in range(0, n, width):
        e = min(n, s + width)
        current = node[:, s:e]  # a view: updated in place
        index = index_buf[: n_trees * (e - s)].view(n_trees, e - s)
        torch.sub(current, first - 1, out=index).clamp_min_(0).mul_(codes)
        index += pattern[:, s:e]
        move = move_buf[: n_trees * (e - s)].view(n_trees, e - s)
        current += torch.gather(table, 1, index, out=move)


def _leaf_of(leaf_id: torch.Tensor, node: torch.Tensor) -> torch.Tensor:
    """Leaf ids of the final nodes, transposed to ``(N, T)``, in chunks of samples.

    Args:
        leaf_id: Leaf id of every node, shape ``(T, V)``, long.
        node: Final node of each sample, shape ``(T, N)``, long.

    Returns:
        Leaf ids, shape ``(N, T)``, long.
    """
    n_trees, n = node.shape
    out = torch.empty(n, n_trees, dtype=torch.long, device=node.device)
    for s, e in _chunks(n, n_trees, 1, node.device):
        out[s:e] = leaf_id.gather(1, node[:, s:e]).T
    return out


def _score(
    z: torch.Tensor,
    phi: torch.Tensor,
    node: torch.Tensor,
    first: int,
    feature: torch.Tensor,
    threshold: torch.Tensor,
    layout: _GroupLayout,
    reg: float,
    min_leaf: int,
    patterns: list[torch.Tensor] | None = None,
    feature_group: torch.Tensor | None = None,
) -> tuple[SplitScores, torch.Tensor, torch.Tensor]:
    """Batched scoring of candidate splits of all nodes of all trees at one depth.

    Args:
        z: Features, shape ``(N, F)``.
        phi: Moment features, shape ``(N, P)`` (:func:`_moment_features`).
        node: Node id of each sample, shape ``(T, N)``; node ``l`` is id ``first + l``.
        first: Id of node ``0``.
        feature: Candidate features, shape ``(T, L, C)``.
        threshold: Candidate thresholds, shape ``(T, L, C)``.
        layout: Feature group layout.
        reg: Covariance ridge.
        min_leaf: Minimum child size.
        patterns: Passed to :func:`_split_sums`.
        feature_group: Layout group of every feature, shape ``(F,)`` long: score a candidate
            by the entropy gain of its own feature's group only (``subspace_gain``); ``None``:
            by the gain summed over all groups.

    Returns:
        The scores, shape ``(T, L, C)``, and the moment sums of the left and right children,
        shape ``(T, L, C, P)``, as accumulated (:func:`_split_sums`).
    """
    n_features = z.shape[1]
    sums = _split_sums(z, phi, node, first, feature, threshold, patterns)
    parent, left, right = (t.to(z.dtype) for t in sums)
    count_right = right[..., -1].round().long()  # (T, L, C)
    count_left = left[..., -1].round().long()
    if feature_group is None:
        h_parent, ok_parent = _entropy_from_sums(parent, layout, n_features, reg)  # (T, L)
        h_parent, ok_parent = h_parent[..., None], ok_parent[..., None]  # (T, L, 1)
        h_right, ok_right = _entropy_from_sums(right, layout, n_features, reg)  # (T, L, C)
        h_left, ok_left = _entropy_from_sums(left, layout, n_features, reg)  # (T, L, C)
    else:  # the entropies of each candidate's own group only
        group = feature_group[feature]  # (T, L, C)

        def own(sums_: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            h, ok = _entropy_from_sums(sums_, layout, n_features, reg, per_group=True)
            if h.dim() == group.dim():  # the parents (T, L, G)
                return h.gather(-1, group), ok.gather(-1, group)
            return h.gather(-1, group[..., None])[..., 0], ok.gather(-1, group[..., None])[..., 0]

        h_parent, ok_parent = own(parent)  # (T, L, C)
        h_right, ok_right = own(right)
        h_left, ok_left = own(left)
    n_parent = parent[..., 0].clamp_min(torch.finfo(z.dtype).tiny)[..., None]  # (T, L, 1)
    frac_right = (right[..., 0] / n_parent).clamp(0.0, 1.0)  # (T, L, C)
    gain = h_parent - ((1.0 - frac_right) * h_left + frac_right * h_right)
    valid = (count_left >= min_leaf) & (count_right >= min_leaf) & ok_parent & ok_left & ok_right
    gain = torch.where(valid, gain, torch.full_like(gain, -math.inf))
    return SplitScores(gain, count_left, count_right), sums[1], sums[2]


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
    subspace_gain: bool = False,
) -> SplitScores:
    """Score candidate axis-aligned splits of many nodes of many trees at once.

    Implements the size-weighted form of eq. (9):
    ``ΔH = H(D) − [n_l / n · H(D_l) + n_r / n · H(D_r)]``, where ``H`` is the entropy of the
    MaxEnt (maximum-likelihood) Gaussian fit of a node's weighted samples with covariance
    ``Σ + reg·I``, ``H = ½ log det(2πe Σ)`` summed over feature groups (block-diagonal
    covariance), ``n`` are total sample weights, and a sample goes right iff
    ``z[:, feature] >= threshold``.

    Moments are accumulated as raw weighted sums of the globally centred features (in float64,
    float32 on MPS), so all candidates of all nodes of all trees are scored by one batched pass
    over the samples, linear in ``T · N · C``. Candidates that send the same positive-weight
    samples of a node to the same sides get bit-identical scores (the sample sets are compared
    through exact sums of fixed pseudo-random integer signatures; skipped only on MPS for more
    than about a million samples), so the first of them wins a tie whatever the rounding.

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
        subspace_gain: Score a candidate by the gain of the entropy of its own feature's group
            only (``H`` restricted to the random subspace the candidate was drawn from) instead
            of the sum over all groups; then only candidates of the same group tie exactly.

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
    subspace_gain = check_bool("subspace_gain", subspace_gain)
    weight = _check_sample_weight(sample_weight, z)
    layout = _group_layout(groups, n_features, z.device)
    phi = _moment_features(z, weight, layout)
    scores, _, _ = _score(
        z,
        phi,
        node.to(z.device),
        0,
        feature.to(z.device),
        threshold.to(device=z.device, dtype=z.dtype),
        layout,
        reg,
        min_leaf,
        feature_group=layout.group if subspace_gain else None,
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


class RandomSubspaceForest(ValidatedModule):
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

    With ``subspace_gain=True`` a candidate on feature ``j`` is scored by the entropy gain of
    ``j``'s feature group alone (the random subspace the test was drawn from, Algorithm 1's
    ``ΔH(D, {ζ_{t,l}}, η)``) rather than of all groups: with many groups, a large gain of one
    group that separates modes is then not outvoted by many small gains of groups that only
    reflect the sample's spread (with one group both scores agree).

    Per depth, :meth:`fit` draws from ``generator`` first the candidate features
    (``randint(F, (T, L, C))``) and then the uniforms (``rand(T, L, C, 3)``, in ``z``'s dtype:
    two member picks ``floor(u * count)`` into the node's members in index order, and ``u``).
    Candidates that split a node's samples the same way have exactly equal gains (see
    :func:`candidate_gains`), and the first of them is chosen.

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
        subspace_gain: Score a candidate by the entropy gain of its own feature's group only
            (see above; :func:`candidate_gains`).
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
        subspace_gain: bool = False,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.n_trees = check_int("n_trees", n_trees, 1)
        self.n_candidates = check_int("n_candidates", n_candidates, 1)
        self.min_leaf = check_int("min_leaf", min_leaf, 1)
        self.max_depth = check_int("max_depth", max_depth, 0, _MAX_DEPTH_LIMIT)
        self.reg = _check_reg(reg)
        self.subspace_gain = check_bool("subspace_gain", subspace_gain)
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
        # Leaf moment sums and centre of the last fit in this process (not saved).
        self._train_sums: tuple[torch.Tensor, torch.Tensor] | None = None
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
            + (", subspace_gain=True" if self.subspace_gain else "")
        )

    # ------------------------------------------------------------------ fitting
    def fit(
        self, z: torch.Tensor, sample_weight: torch.Tensor | None = None
    ) -> RandomSubspaceForest:
        """Grow all trees level by level on ``z`` (Algorithm 1, batched over trees).

        Every depth scores all candidates of all nodes of all trees in one batched pass over
        the samples (see :func:`candidate_gains`), locates the threshold members with running
        per-node counts and sends the samples down: time and memory ``O(T · N · C)`` per depth,
        with no sort (for depths with at most 16 nodes) and no ``(T, L, N)`` one-hot. The
        Python loops are over depth and over cache-sized chunks of samples. The buffers are
        replaced by tensors on ``z``'s device (thresholds in ``z``'s dtype), and
        ``train_leaves_`` holds the leaf of each training sample (equal to ``apply(z)``). The
        samples go down by the outcomes of the tests that scored the chosen candidates (when
        the candidates fit one bit pattern), and the chosen children's moment sums are kept for
        :meth:`train_leaf_moments`.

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
        feature_group = layout.group if self.subspace_gain else None
        centre = _weighted_centre(z, weight)  # (F,), kept with the leaves' sums
        phi = _moment_features(z, weight, layout, centre)  # (N, P)
        zt = z.T.contiguous()  # (F, N)

        n_trees, n_cand, v = self.n_trees, self.n_candidates, self.n_nodes_max
        feature = torch.full((n_trees, v), -1, dtype=torch.long, device=device)
        threshold = torch.zeros(n_trees, v, dtype=dtype, device=device)
        left = torch.full((n_trees, v), -1, dtype=torch.long, device=device)
        # Global node id of every sample; samples with node < first sit in earlier leaves.
        node = torch.zeros(n_trees, n, dtype=torch.long, device=device)
        counts = positive.sum().expand(n_trees, 1)  # (T, L) positive members per node
        # Moment sums of every node (the root's, then the chosen children's at every depth).
        acc = _accumulation_dtype(dtype, device)
        node_sums = torch.zeros(n_trees, v, phi.shape[1], dtype=acc, device=device)
        node_sums[:, 0] = phi.to(acc).sum(0)
        for depth in range(self.max_depth):
            n_nodes, first = 2**depth, 2**depth - 1
            cand_feature = _draw_int(n_features, (n_trees, n_nodes, n_cand), self.generator, device)
            u = _draw_uniform((n_trees, n_nodes, n_cand, 3), self.generator, dtype, device)
            cand_threshold = _pair_thresholds(
                zt, cand_feature, node, first, positive, counts, u
            )  # (T, L, C)
            patterns: list[torch.Tensor] = []
            scores, sum_left, sum_right = _score(
                z,
                phi,
                node,
                first,
                cand_feature,
                cand_threshold,
                layout,
                self.reg,
                self.min_leaf,
                patterns,
                feature_group,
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
            # Member counts of the children (left 2l, right 2l + 1) under the chosen candidates:
            # the descent below uses the same comparison as the scores.
            child = torch.cat([scores.count_left, scores.count_right], 2)  # (T, L, 2C)
            child = child.gather(2, torch.stack([best, best + n_cand], -1))  # (T, L, 2)
            counts = torch.where(split[..., None], child, 0).reshape(n_trees, 2 * n_nodes)
            pick = best[..., None, None].expand(-1, -1, 1, phi.shape[1])  # (T, L, 1, P)
            child_sums = torch.cat([sum_left.gather(2, pick), sum_right.gather(2, pick)], 2)
            child_sums = torch.where(split[..., None, None], child_sums.to(acc), 0)
            node_sums[:, 2 * first + 1 : 2 * first + 1 + 2 * n_nodes] = child_sums.reshape(
                n_trees, 2 * n_nodes, -1
            )  # children of node first + l: 2 (first + l) + 1 and + 2
            step = torch.where(split, global_id + 1, 0)  # left child 2 i + 1 = i + (i + 1)
            if patterns:  # the scores' own test outcomes send the samples down
                _descend_by_pattern(
                    node, first, patterns[0], torch.where(split, best, -1), step, n_cand
                )
            else:
                inf = torch.full_like(best_threshold, math.inf)
                _descend(
                    zt, node, first, best_feature, torch.where(split, best_threshold, inf), step
                )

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
        self.train_leaves_ = _leaf_of(leaf_id, node)
        self._train_sums = (node_sums[is_leaf], centre)
        self.n_features_ = torch.tensor(n_features, dtype=torch.long, device=device)
        self.feature_groups = self.feature_groups.to(device)
        return self

    def train_leaf_moments(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Weighted moments of the training samples of every leaf, from the fit's own sums.

        The moment sums that scored the chosen splits (accumulated in float64, float32 on MPS)
        give, for every leaf in the global leaf order (:attr:`leaf_offsets`), what
        :func:`torch_eioc.cost.weighted_moments` computes from ``z`` and the sample-weighted
        embedding ``sample_weight[:, None] * embedding(z)``, up to rounding, without another
        pass over the samples.

        Returns:
            ``(total, mean, cov)`` of shapes ``(K,)``, ``(K, F)`` and ``(K, F, F)`` with
            ``K = total_leaves``, in the fitted ``z``'s dtype and on its device; a leaf with zero
            total weight gets a zero mean and covariance.

        Raises:
            RuntimeError: If the forest was not fitted in this process (e.g. loaded from a state
                dict) or was fitted with ``feature_groups`` (whose sums hold only the
                within-group second moments).
        """
        if self._train_sums is None:
            raise RuntimeError(
                "train_leaf_moments needs a forest fitted in this process; call fit(z) first"
            )
        if self.feature_groups.numel() > 0 and int(torch.unique(self.feature_groups).numel()) > 1:
            raise RuntimeError(
                "train_leaf_moments needs a forest fitted without feature_groups (one group)"
            )
        sums, centre = self._train_sums
        f = centre.shape[0]
        total = sums[:, 0]  # (K,)
        safe = torch.where(total > 0, total, torch.ones_like(total))
        mean = sums[:, 1 : 1 + f] / safe[:, None]  # centred, (K, F)
        iu, ju = torch.triu_indices(f, f, device=sums.device)
        upper = sums[:, 1 + f : 1 + f + iu.shape[0]] / safe[:, None]
        second = sums.new_zeros(sums.shape[0], f, f)
        second[:, iu, ju] = upper
        second[:, ju, iu] = upper
        cov = second - mean[:, :, None] * mean[:, None, :]  # (K, F, F), symmetric
        mean = torch.where(total[:, None] > 0, mean + centre.to(sums.dtype), mean)
        dtype = centre.dtype
        return total.to(dtype), mean.to(dtype), cov.to(dtype)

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
        zt = z.T.contiguous()  # (F, N)
        internal = self.left >= 0  # (T, V)
        ids = torch.arange(self.n_nodes_max, device=z.device)
        inf = torch.full_like(self.threshold, math.inf)
        threshold = torch.where(internal, self.threshold, inf)  # compared in promoted dtype
        step = torch.where(internal, self.left - ids, 0)
        feature = self.feature.clamp_min(0)
        for depth in range(self.max_depth):
            ids_d = slice(2**depth - 1, 2 ** (depth + 1) - 1)
            _descend(zt, node, 2**depth - 1, feature[:, ids_d], threshold[:, ids_d], step[:, ids_d])
        return _leaf_of(self.leaf_id, node)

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
    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Validate the entries of a state dict this forest will load.

        Raises:
            TypeError: If an entry is not a tensor of the right kind.
            ValueError: If an entry has the wrong shape, a non-finite threshold, or a node,
                feature or leaf index out of range (the message names the key).
        """
        t, v = self.n_trees, self.n_nodes_max
        check_loaded_tensor(state_dict, prefix + "threshold", shape=(t, v))
        n_feat = check_loaded_tensor(state_dict, prefix + "n_features_", shape=(), kind="int")
        f = int(n_feat) if n_feat is not None else int(self.n_features_)
        bounds = {"feature": (-1, max(f, 1) - 1), "left": (-1, v - 1), "right": (-1, v - 1)}
        bounds["leaf_id"] = (-1, v - 1)
        for name, (low, high) in bounds.items():
            value = check_loaded_tensor(state_dict, prefix + name, shape=(t, v), kind="int")
            if value is not None and bool(((value < low) | (value > high)).any()):
                raise ValueError(
                    f"state_dict[{prefix + name!r}] must hold indices in [{low}, {high}], got "
                    f"[{int(value.min())}, {int(value.max())}]"
                )
        leaves = check_loaded_tensor(state_dict, prefix + "n_leaves", shape=(t,), kind="int")
        if leaves is not None and bool(((leaves < 0) | (leaves > v)).any()):
            raise ValueError(f"state_dict[{prefix + 'n_leaves'!r}] must lie in [0, {v}]")
        train = check_loaded_tensor(state_dict, prefix + "train_leaves_", kind="int")
        if train is not None and (train.dim() != 2 or train.shape[1] != t):
            raise ValueError(
                f"state_dict[{prefix + 'train_leaves_'!r}] must have shape (N, {t}), got "
                f"{tuple(train.shape)}"
            )
        if train is not None and train.numel() and leaves is not None:
            if bool(((train < 0) | (train >= leaves.to(train.device))).any()):
                raise ValueError(
                    f"state_dict[{prefix + 'train_leaves_'!r}] must hold leaf indices in "
                    f"[0, n_leaves) of each tree"
                )

    def _prepare_load(self, state_dict: Mapping[str, object], prefix: str) -> None:
        # Data-dependent buffers (thresholds' dtype, training assignment size, feature groups)
        # are resized to the incoming tensors so a fresh module loads a fitted state exactly.
        n_trees, v = self.n_trees, self.n_nodes_max
        self._train_sums = None  # the loaded state has no training sums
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
