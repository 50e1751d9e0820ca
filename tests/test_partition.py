from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from torch_eioc import partition
from torch_eioc.partition import (
    RandomSubspaceForest,
    candidate_gains,
    gaussian_entropy,
    grouped_gaussian_entropy,
)

# ----------------------------------------------------------------------------- oracles


def _np_entropy(cov: np.ndarray) -> float:
    return float(multivariate_normal(mean=np.zeros(cov.shape[0]), cov=cov).entropy())


def _np_grouped_entropy(cov: np.ndarray, groups: np.ndarray | None) -> float:
    if groups is None:
        return _np_entropy(cov)
    return sum(_np_entropy(cov[np.ix_(groups == g, groups == g)]) for g in np.unique(groups))


def _np_fit_entropy(x: np.ndarray, w: np.ndarray, reg: float, groups: np.ndarray | None) -> float:
    """Entropy of the weighted ML Gaussian fit (+ reg I) of the rows of x."""
    mean = np.average(x, axis=0, weights=w)
    xc = x - mean
    cov = (w[:, None] * xc).T @ xc / w.sum()
    return _np_grouped_entropy(cov + reg * np.eye(x.shape[1]), groups)


def _brute_force_gains(
    z: np.ndarray,
    node: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    w: np.ndarray,
    reg: float,
    groups: np.ndarray | None,
    min_leaf: int,
    subspace: bool = False,
) -> np.ndarray:
    """Eq. (9) candidate by candidate; ``subspace``: the entropy of the candidate feature's
    group only."""
    n_trees, n_nodes, n_cand = feature.shape
    out = np.full((n_trees, n_nodes, n_cand), -np.inf)
    for t in range(n_trees):
        for l in range(n_nodes):  # noqa: E741
            members = (node[t] == l) & (w > 0)
            if not members.any():
                continue
            zn, wn = z[members], w[members]
            for c in range(n_cand):
                j = feature[t, l, c]
                right = zn[:, j] >= threshold[t, l, c]
                if right.sum() < min_leaf or (~right).sum() < min_leaf:
                    continue
                cols = np.arange(z.shape[1])
                if subspace:  # the columns of feature j's group (all of them for one group)
                    cols = cols if groups is None else cols[groups == groups[j]]
                sub = None if subspace or groups is None else groups
                h_parent = _np_fit_entropy(zn[:, cols], wn, reg, sub)
                h_r = _np_fit_entropy(zn[right][:, cols], wn[right], reg, sub)
                h_l = _np_fit_entropy(zn[~right][:, cols], wn[~right], reg, sub)
                frac = wn[right].sum() / wn.sum()
                out[t, l, c] = h_parent - ((1 - frac) * h_l + frac * h_r)
    return out


def _random_spd(g: torch.Generator, shape: tuple[int, ...], d: int) -> torch.Tensor:
    a = torch.randn(*shape, d, d, generator=g, dtype=torch.float64)
    return a @ a.transpose(-1, -2) + 0.5 * torch.eye(d, dtype=torch.float64)


def _forest_inputs(seed: int, n: int = 200, f: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, f, generator=g, dtype=torch.float64)


# ----------------------------------------------------------------------------- entropies


def test_gaussian_entropy_matches_scipy() -> None:
    g = torch.Generator().manual_seed(2)
    cov = _random_spd(g, (3, 2), 4)
    h = gaussian_entropy(cov, reg=0.1)
    assert h.shape == (3, 2)
    ref = torch.tensor(
        [[_np_entropy(c.numpy() + 0.1 * np.eye(4)) for c in row] for row in cov],
        dtype=torch.float64,
    )
    torch.testing.assert_close(h, ref, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="positive definite"):
        gaussian_entropy(-torch.eye(2, dtype=torch.float64))


def test_grouped_entropy_is_sum_of_group_entropies() -> None:
    g = torch.Generator().manual_seed(3)
    cov = _random_spd(g, (2,), 5)
    groups = torch.tensor([0, 1, 0, 2, 1])
    h = grouped_gaussian_entropy(cov, groups, reg=0.01)
    gn = groups.numpy()
    ref = [_np_grouped_entropy(c.numpy() + 0.01 * np.eye(5), gn) for c in cov]
    torch.testing.assert_close(h, torch.tensor(ref, dtype=torch.float64), rtol=1e-12, atol=1e-12)
    # ... which is the entropy of the block-diagonal covariance
    same = (groups[:, None] == groups[None, :]).to(torch.float64)
    torch.testing.assert_close(h, gaussian_entropy(cov * same, reg=0.01), rtol=1e-12, atol=1e-12)
    # one group is the full-covariance entropy
    torch.testing.assert_close(
        grouped_gaussian_entropy(cov, torch.zeros(5, dtype=torch.long)), gaussian_entropy(cov)
    )


# ----------------------------------------------------------------------------- split scores


_ACCUMULATIONS = [
    "one_chunk",
    "one_sample_chunks",
    "one_bit_patterns",
    "broadcast_nodes",
    "dense",
    "dense_one_sample_chunks",
]


def _set_accumulation(accumulation: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if "one_sample_chunks" in accumulation:
        monkeypatch.setattr(partition, "_CHUNK_ELEMENTS", 0)
        monkeypatch.setattr(partition, "_DESCENT_ELEMENTS", 1)  # the descent's own chunks
    if "table_descent" in accumulation:  # the per-pattern move table at every level
        monkeypatch.setattr(partition, "_DESCENT_TABLE_RATIO", 0)
    if "code_descent" in accumulation:  # the per-node code at every level
        monkeypatch.setattr(partition, "_DESCENT_TABLE_RATIO", 1 << 62)
    if accumulation == "one_bit_patterns":  # one pattern group per candidate
        monkeypatch.setattr(partition, "_MAX_PATTERN_BITS", 1)
    if accumulation == "broadcast_nodes":  # test all samples against every node's candidates
        monkeypatch.setattr(partition, "_BROADCAST_NODES", 3)
    if accumulation.startswith("dense"):  # one-hot matrix products instead of bit patterns
        monkeypatch.setattr(partition, "_DENSE_MOMENTS", 1)


@pytest.mark.parametrize(
    ("grouped", "subspace"), [(False, False), (True, False), (True, True), (False, True)]
)
@pytest.mark.parametrize("accumulation", _ACCUMULATIONS)
def test_candidate_gains_match_brute_force(
    grouped: bool, subspace: bool, accumulation: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    _set_accumulation(accumulation, monkeypatch)
    g = torch.Generator().manual_seed(4)
    n, f, n_trees, n_nodes, n_cand = 40, 4, 2, 3, 4
    z = torch.randn(n, f, generator=g, dtype=torch.float64)
    z[:, 1] += 3.0  # away from the origin: exercises the centring
    node = torch.randint(-1, n_nodes, (n_trees, n), generator=g)
    node[:, :2] = 2  # node 2 is small; some candidates are invalid there
    node[:, 2:] = torch.where(node[:, 2:] == 2, 1, node[:, 2:])
    feature = torch.randint(0, f, (n_trees, n_nodes, n_cand), generator=g)
    quant = torch.rand(n_trees, n_nodes, n_cand, generator=g, dtype=torch.float64)
    threshold = torch.quantile(z, 0.2 + 0.6 * quant.reshape(-1), dim=0)  # (TLC, F)
    threshold = threshold.gather(1, feature.reshape(-1, 1)).reshape(n_trees, n_nodes, n_cand)
    w = torch.rand(n, generator=g, dtype=torch.float64) + 0.1
    w[5:8] = 0.0
    groups = torch.tensor([0, 1, 1, 0]) if grouped else None
    reg, min_leaf = 1e-2, 3
    scores = candidate_gains(
        z,
        node,
        feature,
        threshold,
        sample_weight=w,
        reg=reg,
        feature_groups=groups,
        min_leaf=min_leaf,
        subspace_gain=subspace,
    )
    ref = _brute_force_gains(
        z.numpy(),
        node.numpy(),
        feature.numpy(),
        threshold.numpy(),
        w.numpy(),
        reg,
        None if groups is None else groups.numpy(),
        min_leaf,
        subspace,
    )
    ref_t = torch.from_numpy(ref)
    assert torch.equal(torch.isinf(scores.gain), torch.isinf(ref_t))
    assert torch.isfinite(ref_t).sum() > 5 and torch.isinf(ref_t).sum() > 0
    finite = torch.isfinite(ref_t)
    torch.testing.assert_close(scores.gain[finite], ref_t[finite], rtol=1e-9, atol=1e-9)
    # counts of positive-weight samples
    pos = (w > 0).numpy()
    for t in range(n_trees):
        for l in range(n_nodes):  # noqa: E741
            members = (node[t].numpy() == l) & pos
            for c in range(n_cand):
                r = z.numpy()[members, feature[t, l, c]] >= threshold[t, l, c].item()
                assert scores.count_right[t, l, c] == r.sum()
                assert scores.count_left[t, l, c] == (~r).sum()


@pytest.mark.parametrize("accumulation", _ACCUMULATIONS)
def test_candidates_with_the_same_split_tie_exactly(
    accumulation: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    _set_accumulation(accumulation, monkeypatch)
    g = torch.Generator().manual_seed(18)
    z = torch.randn(60, 2, generator=g, dtype=torch.float64)
    z[:, 0] = torch.where(z[:, 0].abs() < 0.3, z[:, 0] + 0.6 * z[:, 0].sign(), z[:, 0])
    z[0, 0] = 0.0  # a zero-weight sample inside the gap (-0.3, 0.3) of feature 0
    w = torch.rand(60, generator=g, dtype=torch.float64) + 0.5
    w[0] = 0.0
    node = torch.zeros(1, 60, dtype=torch.long)
    node[0, 30:] = 1  # two nodes
    # candidates 1, 2 and 4 send every positive-weight sample the same way; 0 and 3 differ
    feature = torch.tensor([[[1, 0, 0, 1, 0]] * 2])
    threshold = torch.tensor([[[0.0, -0.25, 0.1, 0.5, 0.29]] * 2], dtype=torch.float64)
    gain = candidate_gains(z, node, feature, threshold, sample_weight=w, min_leaf=2).gain
    assert torch.isfinite(gain).all()
    assert torch.equal(gain[..., 1], gain[..., 2]) and torch.equal(gain[..., 1], gain[..., 4])
    assert not torch.equal(gain[..., 0], gain[..., 1])
    ref = _brute_force_gains(
        z.numpy(), node.numpy(), feature.numpy(), threshold.numpy(), w.numpy(), 1e-3, None, 2
    )
    torch.testing.assert_close(gain, torch.from_numpy(ref), rtol=1e-9, atol=1e-9)


def test_candidate_gains_bad_input() -> None:
    z = torch.randn(10, 2, dtype=torch.float64)
    node = torch.zeros(1, 10, dtype=torch.long)
    feat = torch.zeros(1, 1, 2, dtype=torch.long)
    thr = torch.zeros(1, 1, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="node must"):
        candidate_gains(z, node[:, :5], feat, thr)
    with pytest.raises(TypeError, match="subspace_gain must be a bool"):
        candidate_gains(z, node, feat, thr, subspace_gain="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="feature must have values"):
        candidate_gains(z, node, feat + 2, thr)
    with pytest.raises(ValueError, match="threshold must have the shape"):
        candidate_gains(z, node, feat, thr[..., :1])
    with pytest.raises(ValueError, match="reg must be"):
        candidate_gains(z, node, feat, thr, reg=0.0)
    with pytest.raises(ValueError, match="feature_groups must have shape"):
        candidate_gains(z, node, feat, thr, feature_groups=torch.zeros(3, dtype=torch.long))


# ----------------------------------------------------------------------------- the forest


def _leaf_depths(forest: RandomSubspaceForest) -> torch.Tensor:
    ids = torch.arange(forest.n_nodes_max)
    depth = torch.floor(torch.log2((ids + 1).double())).long()
    return depth[None, :].expand_as(forest.leaf_id)[forest.leaf_id >= 0]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("n_candidates", [1, 4])
def test_forest_structure_invariants(dtype: torch.dtype, n_candidates: int) -> None:
    z = _forest_inputs(5).to(dtype)
    forest = RandomSubspaceForest(
        n_trees=12,
        n_candidates=n_candidates,
        min_leaf=7,
        max_depth=4,
        generator=torch.Generator().manual_seed(0),
    ).fit(z)
    leaves = forest.train_leaves_
    assert leaves.shape == (200, 12) and leaves.dtype == torch.long
    # exactly one leaf per tree for each sample, ids in range
    assert torch.all(leaves >= 0) and torch.all(leaves < forest.n_leaves[None, :])
    assert torch.equal(forest.apply(z), leaves)
    # leaf sizes >= min_leaf and every leaf non-empty
    sizes = torch.bincount(forest.global_leaves(z).reshape(-1), minlength=forest.total_leaves)
    assert sizes.shape == (forest.total_leaves,)
    assert int(sizes.min()) >= 7
    # depth <= max_depth, and most trees actually split
    assert int(_leaf_depths(forest).max()) <= 4
    assert float(forest.n_leaves.double().mean()) > 4
    # consistent tensor layout
    internal = forest.left >= 0
    ids = torch.arange(forest.n_nodes_max)[None, :].expand_as(forest.left)
    assert torch.equal(forest.left[internal], 2 * ids[internal] + 1)
    assert torch.equal(forest.right[internal], 2 * ids[internal] + 2)
    assert torch.all(forest.feature[internal] >= 0) and torch.all(forest.feature[~internal] == -1)
    assert torch.all(forest.leaf_id[internal] == -1)
    assert forest.threshold.dtype == dtype
    # the split rule: right iff z[:, feature] >= threshold, at the root
    root_right = z[:, forest.feature[:, 0].clamp_min(0)] >= forest.threshold[:, 0]
    leaf_node = torch.stack(
        [torch.nonzero(forest.leaf_id[t] >= 0).squeeze(1)[leaves[:, t]] for t in range(12)], 1
    )
    in_right_subtree = leaf_node.clone()
    for _ in range(forest.max_depth):
        in_right_subtree = torch.where(
            in_right_subtree > 2, (in_right_subtree - 1) // 2, in_right_subtree
        )
    split_root = internal[:, 0]
    assert torch.equal((in_right_subtree == 2)[:, split_root], root_right[:, split_root])


def test_forest_min_leaf_counts_positive_weights_only() -> None:
    z = _forest_inputs(6)
    w = torch.ones(200, dtype=torch.float64)
    w[::2] = 0.0
    forest = RandomSubspaceForest(
        n_trees=8,
        n_candidates=2,
        min_leaf=10,
        max_depth=5,
        generator=torch.Generator().manual_seed(1),
    ).fit(z, sample_weight=w)
    assert torch.equal(forest.apply(z), forest.train_leaves_)
    pos_leaves = forest.global_leaves(z)[w > 0].reshape(-1)
    sizes = torch.bincount(pos_leaves, minlength=forest.total_leaves)
    assert int(sizes.min()) >= 10


def test_forest_splits_two_blobs_at_the_root() -> None:
    g = torch.Generator().manual_seed(7)
    n = 100
    label = torch.arange(2 * n) >= n
    z = torch.randn(2 * n, 3, generator=g, dtype=torch.float64)
    z[:, 0] += torch.where(label, 6.0, -6.0)  # separated along feature 0 only
    forest = RandomSubspaceForest(
        n_trees=10,
        n_candidates=100,
        min_leaf=5,
        max_depth=2,
        generator=torch.Generator().manual_seed(2),
    ).fit(z)
    assert torch.all(forest.feature[:, 0] == 0)
    right = z[:, 0][:, None] >= forest.threshold[None, :, 0]  # (N, T)
    assert torch.equal(right, label[:, None].expand_as(right))


def test_fit_picks_the_best_candidate_at_the_root() -> None:
    # White-box: replay the generator to get the root's candidates (fit draws the features,
    # then the uniforms, for each depth) and compare the chosen split with a brute-force argmax.
    z = _forest_inputs(8, n=60, f=3)
    n_trees, n_cand, reg = 6, 5, 1e-3
    forest = RandomSubspaceForest(
        n_trees=n_trees,
        n_candidates=n_cand,
        min_leaf=4,
        max_depth=1,
        reg=reg,
        generator=torch.Generator().manual_seed(3),
    ).fit(z)
    g = torch.Generator().manual_seed(3)
    feat = torch.randint(3, (n_trees, 1, n_cand), generator=g)
    u = torch.rand((n_trees, 1, n_cand, 3), generator=g, dtype=torch.float64)
    picks = (u[..., :2] * 60).long().clamp_max(59)  # two random members of the root
    values = z[picks, feat[..., None].expand_as(picks)]  # (T, 1, C, 2)
    lo, hi = values.min(-1).values, values.max(-1).values
    thr = lo + u[..., 2] * (hi - lo)
    ref = _brute_force_gains(
        z.numpy(),
        np.zeros((n_trees, 60), dtype=np.int64),
        feat.numpy(),
        thr.numpy(),
        np.ones(60),
        reg,
        None,
        4,
    )[:, 0, :]
    best = ref.argmax(-1)
    valid = np.isfinite(ref).any(-1)
    assert valid.sum() >= 3
    for t in range(n_trees):
        if valid[t]:
            assert forest.feature[t, 0] == feat[t, 0, best[t]]
            torch.testing.assert_close(forest.threshold[t, 0], thr[t, 0, best[t]])
        else:
            assert forest.feature[t, 0] == -1


def test_forest_seeding() -> None:
    z = _forest_inputs(9)

    def fit(seed: int) -> RandomSubspaceForest:
        return RandomSubspaceForest(
            n_trees=5,
            n_candidates=2,
            min_leaf=5,
            max_depth=3,
            generator=torch.Generator().manual_seed(seed),
        ).fit(z)

    a, b, c = fit(0), fit(0), fit(1)
    for name, buf in a.state_dict().items():
        assert torch.equal(buf, b.state_dict()[name]), name
    assert not torch.equal(a.threshold, c.threshold)


def test_forest_state_dict_round_trip() -> None:
    z = _forest_inputs(10)
    groups = torch.tensor([0, 0, 1])
    forest = RandomSubspaceForest(
        n_trees=7,
        n_candidates=3,
        min_leaf=5,
        max_depth=3,
        feature_groups=groups,
        generator=torch.Generator().manual_seed(4),
    ).fit(z)
    buffer = io.BytesIO()
    torch.save(forest.state_dict(), buffer)
    buffer.seek(0)
    fresh = RandomSubspaceForest(n_trees=7, n_candidates=3, min_leaf=5, max_depth=3)
    assert not fresh.is_fitted
    fresh.load_state_dict(torch.load(buffer, weights_only=True))
    assert fresh.is_fitted
    for name, buf in forest.state_dict().items():
        loaded = fresh.state_dict()[name]
        assert loaded.dtype == buf.dtype and torch.equal(loaded, buf), name
    z_new = _forest_inputs(11, n=50)
    assert torch.equal(fresh.apply(z_new), forest.apply(z_new))
    assert torch.equal(fresh.apply(z), forest.train_leaves_)
    with pytest.raises(ValueError, match=r"state_dict\[.threshold.\] must have shape \(6, 15\)"):
        RandomSubspaceForest(n_trees=6, max_depth=3).load_state_dict(forest.state_dict())


def test_embedding_affinity_and_offsets() -> None:
    z = _forest_inputs(12, n=80)
    forest = RandomSubspaceForest(
        n_trees=9,
        n_candidates=1,
        min_leaf=4,
        max_depth=3,
        generator=torch.Generator().manual_seed(5),
    ).fit(z)
    offsets = forest.leaf_offsets
    assert offsets[0] == 0
    assert torch.equal(offsets[1:], torch.cumsum(forest.n_leaves, 0)[:-1])
    emb = forest.embedding(z)
    assert emb.is_sparse and emb.shape == (80, forest.total_leaves)
    dense = emb.to_dense()
    assert torch.all(dense.sum(1) == 9)
    leaves = forest.global_leaves(z)
    assert torch.equal(dense.nonzero()[:, 1].reshape(80, 9), leaves)
    aff = forest.affinity(z)
    ref = (leaves[:, None, :] == leaves[None, :, :]).double().mean(-1)
    torch.testing.assert_close(aff, ref, rtol=0, atol=1e-15)
    torch.testing.assert_close(aff.diagonal(), torch.ones(80, dtype=torch.float64))
    cross = forest.affinity(z[:10], z[10:30])
    torch.testing.assert_close(cross, ref[:10, 10:30], rtol=0, atol=1e-15)


def test_max_depth_zero_and_totally_random_trees() -> None:
    z = _forest_inputs(13, n=30)
    root = RandomSubspaceForest(n_trees=3, max_depth=0).fit(z)
    assert torch.all(root.n_leaves == 1) and torch.all(root.apply(z) == 0)
    forest = RandomSubspaceForest(
        n_trees=20,
        n_candidates=1,
        min_leaf=3,
        max_depth=2,
        generator=torch.Generator().manual_seed(6),
    ).fit(z)
    # totally random trees: the root features vary across trees
    assert len(torch.unique(forest.feature[:, 0][forest.feature[:, 0] >= 0])) > 1


def test_forest_module_apply_still_applies_functions() -> None:
    forest = RandomSubspaceForest(n_trees=2)
    seen: list[str] = []
    assert forest.apply(lambda m: seen.append(type(m).__name__)) is forest
    assert seen == ["RandomSubspaceForest"]


def test_forest_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n_trees"):
        RandomSubspaceForest(n_trees=0)
    with pytest.raises(TypeError, match="n_trees"):
        RandomSubspaceForest(n_trees=2.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_candidates"):
        RandomSubspaceForest(n_trees=2, n_candidates=0)
    with pytest.raises(ValueError, match="min_leaf"):
        RandomSubspaceForest(n_trees=2, min_leaf=0)
    with pytest.raises(ValueError, match="max_depth"):
        RandomSubspaceForest(n_trees=2, max_depth=-1)
    with pytest.raises(ValueError, match="reg"):
        RandomSubspaceForest(n_trees=2, reg=-1.0)
    with pytest.raises(ValueError, match="reg"):
        RandomSubspaceForest(n_trees=2, reg=math.nan)
    with pytest.raises(ValueError, match="feature_groups"):
        RandomSubspaceForest(n_trees=2, feature_groups=torch.tensor([0, -1]))
    with pytest.raises(TypeError, match="feature_groups"):
        RandomSubspaceForest(n_trees=2, feature_groups=torch.tensor([0.0, 1.0]))
    with pytest.raises(TypeError, match="generator"):
        RandomSubspaceForest(n_trees=2, generator=0)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="subspace_gain must be a bool"):
        RandomSubspaceForest(n_trees=2, subspace_gain=1)  # type: ignore[arg-type]
    forest = RandomSubspaceForest(n_trees=2, feature_groups=torch.tensor([0, 1]))
    z = torch.randn(20, 3, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="not fitted"):
        forest.apply(z)
    with pytest.raises(ValueError, match="feature_groups must have shape"):
        forest.fit(z)
    forest = RandomSubspaceForest(n_trees=2)
    with pytest.raises(ValueError, match="z must have shape"):
        forest.fit(z[0])
    with pytest.raises(ValueError, match="z must be finite"):
        forest.fit(torch.full((4, 2), math.nan))
    with pytest.raises(ValueError, match="sample_weight must have shape"):
        forest.fit(z, sample_weight=torch.ones(3))
    with pytest.raises(ValueError, match="sample_weight must be finite and non-negative"):
        forest.fit(z, sample_weight=-torch.ones(20))
    with pytest.raises(ValueError, match="at least one positive"):
        forest.fit(z, sample_weight=torch.zeros(20))
    forest.fit(z)
    with pytest.raises(ValueError, match="F = 3"):
        forest.apply(z[:, :2])


@pytest.mark.parametrize(
    ("variant", "n_candidates"),
    [
        ("one_sample_chunks", 3),
        ("one_sample_chunks", 1),
        ("one_bit_patterns", 3),
        ("dense", 3),
        ("dense_one_sample_chunks", 3),
        ("sorted_member_search", 3),
        ("table_descent", 3),
        ("table_descent_one_sample_chunks", 3),
        ("table_descent", 1),
        ("code_descent", 3),
        ("code_descent_one_sample_chunks", 3),
    ],
)
def test_fit_does_not_depend_on_chunking_or_member_search(
    variant: str, n_candidates: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    z = _forest_inputs(14, n=120, f=4)
    groups = torch.tensor([0, 0, 1, 1])

    def fit() -> RandomSubspaceForest:
        return RandomSubspaceForest(
            n_trees=6,
            n_candidates=n_candidates,
            min_leaf=4,
            max_depth=3,
            feature_groups=groups,
            generator=torch.Generator().manual_seed(7),
        ).fit(z)

    reference = fit()
    if variant == "sorted_member_search":  # a stable sort instead of running per-node counts
        monkeypatch.setattr(partition, "_COUNT_NODES", 0)
    else:
        _set_accumulation(variant, monkeypatch)
    other = fit()
    for name, buf in reference.state_dict().items():
        assert torch.equal(buf, other.state_dict()[name]), name


@pytest.mark.parametrize("by_table", [True, False])
@pytest.mark.parametrize("first", [3, 2**31 - 2])  # int32 and int64 move tables
def test_descend_by_pattern_matches_brute_force(
    by_table: bool, first: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(partition, "_DESCENT_ELEMENTS", 5)  # chunks of 2 samples (T = 2)
    monkeypatch.setattr(partition, "_CHUNK_ELEMENTS", 5)
    g = torch.Generator().manual_seed(21)
    n, n_trees, n_nodes, n_cand = 37, 2, 4, 5
    # ids first - 1 (a leaf above, stays) .. first + L - 1; id 0 also stays
    node = first - 1 + torch.randint(0, n_nodes + 1, (n_trees, n), generator=g)
    node[:, :3] = 0
    pattern = torch.randint(0, 1 << n_cand, (n_trees, n), generator=g).to(torch.uint8)
    best = torch.randint(-1, n_cand, (n_trees, n_nodes), generator=g)
    best[:, 0] = -1  # not split
    best[:, 1] = n_cand - 1  # the top bit
    step = torch.where(best >= 0, first + torch.arange(n_nodes) + 1, 0)
    expected = node.clone()
    for t in range(n_trees):
        for i in range(n):
            local = int(node[t, i]) - first
            if 0 <= local < n_nodes and int(best[t, local]) >= 0:
                bit = (int(pattern[t, i]) >> int(best[t, local])) & 1
                expected[t, i] += int(step[t, local]) + bit
    got = node.clone()
    partition._descend_by_pattern(got, first, pattern, best, step, n_cand, by_table=by_table)
    assert torch.equal(got, expected)
    assert not torch.equal(got, node)


# ----------------------------------------------------------------------------- member search


@pytest.mark.parametrize("path", ["counts", "sort"])
def test_members_at_ranks_match_stable_order(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    if path == "sort":
        monkeypatch.setattr(partition, "_COUNT_NODES", 0)
    monkeypatch.setattr(partition, "_CHUNK_ELEMENTS", 64)  # several chunks
    g = torch.Generator().manual_seed(15)
    n, n_trees, first, n_nodes, n_query = 300, 3, 3, 4, 6
    node = torch.randint(0, 2 * first + 1, (n_trees, n), generator=g)  # ids 0..6, 3..6 scored
    positive = torch.rand(n, generator=g) > 0.3
    rank = torch.randint(-1, 45, (n_trees, n_nodes, n_query), generator=g)
    found = partition._members_at_ranks(node, first, positive, rank)
    for t in range(n_trees):
        for l in range(n_nodes):  # noqa: E741
            members = np.nonzero((node[t].numpy() == first + l) & positive.numpy())[0]
            for q in range(n_query):
                j = int(rank[t, l, q])
                expected = members[j] if 0 <= j < len(members) else 0
                assert int(found[t, l, q]) == expected
    # the root: the positive samples in index order
    root = partition._members_at_ranks(
        torch.zeros(n_trees, n, dtype=torch.long), 0, positive, rank[:, :1]
    )
    pos = np.nonzero(positive.numpy())[0]
    ref = np.where((rank[:, :1] >= 0) & (rank[:, :1] < len(pos)), pos[rank[:, :1].clamp(0)], 0)
    assert torch.equal(root, torch.from_numpy(ref))


# ----------------------------------------------------------------------------- loop reference


def _reference_forest(
    z: torch.Tensor,
    w: torch.Tensor,
    *,
    n_trees: int,
    n_cand: int,
    min_leaf: int,
    max_depth: int,
    reg: float,
    groups: np.ndarray | None,
    seed: int,
    subspace: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Algorithm 1 node by node, with the documented draw order; returns feature, threshold
    and the final node of each sample, shapes (T, V), (T, V), (T, N)."""
    g = torch.Generator().manual_seed(seed)
    n, f = z.shape
    v = 2 ** (max_depth + 1) - 1
    zn, wn = z.numpy(), w.numpy()
    feature = np.full((n_trees, v), -1)
    threshold = np.zeros((n_trees, v))
    node = np.zeros((n_trees, n), dtype=np.int64)
    for depth in range(max_depth):
        n_nodes, first = 2**depth, 2**depth - 1
        feat = torch.randint(f, (n_trees, n_nodes, n_cand), generator=g).numpy()
        u = torch.rand((n_trees, n_nodes, n_cand, 3), generator=g, dtype=z.dtype).numpy()
        thr = np.zeros((n_trees, n_nodes, n_cand))
        for t in range(n_trees):
            for l in range(n_nodes):  # noqa: E741
                members = np.nonzero((node[t] == first + l) & (wn > 0))[0]
                for c in range(n_cand):
                    if len(members) == 0:
                        continue
                    j = np.minimum(
                        (u[t, l, c, :2] * len(members)).astype(np.int64), len(members) - 1
                    )
                    a, b = zn[members[j], feat[t, l, c]]
                    lo, hi = min(a, b), max(a, b)
                    thr[t, l, c] = lo + u[t, l, c, 2] * (hi - lo)
        local = np.where(node >= first, node - first, -1)
        gains = _brute_force_gains(zn, local, feat, thr, wn, reg, groups, min_leaf, subspace)
        for t in range(n_trees):
            for l in range(n_nodes):  # noqa: E741
                if not np.isfinite(gains[t, l]).any():
                    continue
                c = int(np.argmax(gains[t, l]))
                i = first + l
                feature[t, i], threshold[t, i] = feat[t, l, c], thr[t, l, c]
                at = node[t] == i
                node[t, at] = 2 * i + 1 + (zn[at, feat[t, l, c]] >= thr[t, l, c])
    return feature, threshold, node


@pytest.mark.parametrize(
    ("n_cand", "max_depth", "weighted", "grouped", "accumulation", "subspace"),
    [
        (1, 3, False, False, "one_chunk", False),
        (3, 6, True, False, "one_chunk", False),
        (4, 3, True, True, "one_chunk", False),
        (4, 3, True, True, "dense", False),
        (10, 3, False, False, "one_chunk", False),  # two pattern groups
        (6, 3, True, True, "one_chunk", True),
        (6, 3, False, True, "dense", True),
    ],
)
def test_forest_matches_loop_reference(
    n_cand: int,
    max_depth: int,
    weighted: bool,
    grouped: bool,
    accumulation: str,
    subspace: bool,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _set_accumulation(accumulation, monkeypatch)
    # max_depth 6 scores 32 nodes at depth 5: exercises the sorted member search as well.
    z = _forest_inputs(16, n=150, f=3)
    g = torch.Generator().manual_seed(17)
    w = torch.rand(150, generator=g, dtype=torch.float64) + 0.2 if weighted else torch.ones(150)
    if weighted:
        w[::4] = 0.0
    w = w.to(torch.float64)
    groups = torch.tensor([0, 1, 1]) if grouped else None
    feature, threshold, node = _reference_forest(
        z,
        w,
        n_trees=3,
        n_cand=n_cand,
        min_leaf=3,
        max_depth=max_depth,
        reg=1e-2,
        groups=None if groups is None else groups.numpy(),
        seed=8,
        subspace=subspace,
    )
    forest = RandomSubspaceForest(
        n_trees=3,
        n_candidates=n_cand,
        min_leaf=3,
        max_depth=max_depth,
        reg=1e-2,
        feature_groups=groups,
        subspace_gain=subspace,
        generator=torch.Generator().manual_seed(8),
    ).fit(z, sample_weight=w)
    assert (feature >= 0).sum() > 6  # the reference does split
    assert torch.equal(forest.feature, torch.from_numpy(feature))
    torch.testing.assert_close(forest.threshold, torch.from_numpy(threshold), rtol=0, atol=0)
    leaves = forest.leaf_id.gather(1, torch.from_numpy(node)).T
    assert torch.all(leaves >= 0)
    assert torch.equal(forest.train_leaves_, leaves)
    assert torch.equal(forest.apply(z), leaves)


@pytest.mark.parametrize(
    ("dtype", "n_features", "n_candidates", "max_depth"),
    [
        (torch.float64, 3, 1, 3),
        (torch.float32, 3, 3, 3),
        (torch.float64, 10, 2, 2),  # 67 moments: the one-hot product sums
        (torch.float64, 2, 1, 0),  # the root only
    ],
)
def test_train_leaf_moments_match_weighted_moments(
    dtype: torch.dtype, n_features: int, n_candidates: int, max_depth: int
) -> None:
    from torch_eioc.cost import weighted_moments

    gen = torch.Generator().manual_seed(21)
    z = (3.0 + torch.randn(120, n_features, generator=gen, dtype=torch.float64)).to(dtype)
    weight = torch.rand(120, generator=gen, dtype=torch.float64).to(dtype)
    weight[::7] = 0.0  # zero-weight samples are routed but do not count
    forest = RandomSubspaceForest(
        n_trees=6,
        n_candidates=n_candidates,
        min_leaf=4,
        max_depth=max_depth,
        generator=torch.Generator().manual_seed(22),
    ).fit(z, sample_weight=weight)
    total, mean, cov = forest.train_leaf_moments()
    # Oracle: the float64 moments of the sample-weighted one-hot leaf memberships.
    onehot = forest.embedding(z.double()).to_dense() * weight.double()[:, None]
    ref_total, ref_mean, ref_cov = weighted_moments(z.double(), onehot)
    assert total.dtype == mean.dtype == cov.dtype == dtype
    assert total.shape == (forest.total_leaves,)
    assert mean.shape == (forest.total_leaves, n_features)
    assert cov.shape == (forest.total_leaves, n_features, n_features)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(total.double(), ref_total, rtol=tol, atol=tol)
    torch.testing.assert_close(mean.double(), ref_mean, rtol=tol, atol=tol)
    torch.testing.assert_close(cov.double(), ref_cov, rtol=tol, atol=tol)
    assert torch.equal(cov, cov.transpose(-1, -2))


def test_train_leaf_moments_need_a_fit_without_groups() -> None:
    z = _forest_inputs(23)
    forest = RandomSubspaceForest(n_trees=3, max_depth=2)
    with pytest.raises(RuntimeError, match="fitted in this process"):
        forest.train_leaf_moments()
    forest.fit(z)
    fresh = RandomSubspaceForest(n_trees=3, max_depth=2)
    fresh.load_state_dict(forest.state_dict())
    with pytest.raises(RuntimeError, match="fitted in this process"):
        fresh.train_leaf_moments()
    grouped = RandomSubspaceForest(n_trees=3, max_depth=2, feature_groups=torch.tensor([0, 0, 1]))
    with pytest.raises(RuntimeError, match="without feature_groups"):
        grouped.fit(z).train_leaf_moments()
