from __future__ import annotations

import math

import pytest
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score

from torch_eioc.cluster import adjusted_rand_index, kmeans, spectral_clustering
from torch_eioc.partition import RandomSubspaceForest

# ----------------------------------------------------------------------------- ARI


@pytest.mark.parametrize("seed", range(5))
def test_adjusted_rand_index_matches_sklearn(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    n = 50 + 10 * seed
    a = torch.randint(0, 2 + seed, (n,), generator=g)
    b = torch.where(torch.rand(n, generator=g) < 0.6, a, torch.randint(0, 4, (n,), generator=g))
    assert adjusted_rand_index(a, b) == pytest.approx(
        adjusted_rand_score(a.numpy(), b.numpy()), abs=1e-12
    )


def test_adjusted_rand_index_special_cases() -> None:
    a = torch.tensor([0, 0, 1, 1, 2, 2])
    assert adjusted_rand_index(a, torch.tensor([5, 5, 3, 3, 9, 9])) == 1.0  # relabelled
    cases = [
        (torch.zeros(6, dtype=torch.long), torch.zeros(6, dtype=torch.long)),
        (torch.arange(6), torch.arange(6)),
        (torch.zeros(6, dtype=torch.long), torch.arange(6)),
        (a, torch.tensor([0, 1, 0, 1, 0, 1])),
        (torch.tensor([3]), torch.tensor([-1])),
    ]
    for x, y in cases:
        assert adjusted_rand_index(x, y) == pytest.approx(
            adjusted_rand_score(x.numpy(), y.numpy()), abs=1e-12
        )
    with pytest.raises(ValueError, match="same shape"):
        adjusted_rand_index(a, a[:3])
    with pytest.raises(TypeError, match="labels_a must be an integer"):
        adjusted_rand_index(a.double(), a)
    with pytest.raises(ValueError, match="labels_a must be a 1-D integer"):
        adjusted_rand_index(a[None], a)


# ----------------------------------------------------------------------------- k-means


def _blobs(
    g: torch.Generator, n_per: int, centers: torch.Tensor, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    k, f = centers.shape
    x = centers.repeat_interleave(n_per, 0) + scale * torch.randn(
        k * n_per, f, generator=g, dtype=torch.float64
    )
    return x, torch.arange(k).repeat_interleave(n_per)


def test_kmeans_separated_blobs_is_perfect_and_matches_sklearn() -> None:
    g = torch.Generator().manual_seed(0)
    centers = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 5.0], [8.0, 8.0, -8.0]])
    x, y = _blobs(g, 30, centers.double(), 0.5)
    res = kmeans(x, 4, n_init=5, generator=torch.Generator().manual_seed(1))
    assert res.labels.shape == (120,) and res.centers.shape == (4, 3) and res.inertia.shape == ()
    assert adjusted_rand_index(res.labels, y) == 1.0
    # centres are the cluster means, inertia the sum of squared distances
    for k in range(4):
        torch.testing.assert_close(res.centers[k], x[res.labels == k].mean(0))
    inertia = ((x - res.centers[res.labels]) ** 2).sum()
    torch.testing.assert_close(res.inertia, inertia)
    ref = KMeans(4, n_init=5, random_state=0).fit(x.numpy())
    assert float(res.inertia) == pytest.approx(ref.inertia_, rel=1e-9)


def test_kmeans_restarts_never_worse_and_seeded() -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.randn(200, 2, generator=g, dtype=torch.float64)
    one = kmeans(x, 6, n_init=1, generator=torch.Generator().manual_seed(3))
    many = kmeans(x, 6, n_init=20, generator=torch.Generator().manual_seed(3))
    assert float(many.inertia) <= float(one.inertia) + 1e-12
    again = kmeans(x, 6, n_init=20, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again.labels, many.labels) and torch.equal(again.centers, many.centers)
    single = kmeans(x, 1)
    assert torch.all(single.labels == 0)
    torch.testing.assert_close(single.centers[0], x.mean(0))


def test_kmeans_bad_input() -> None:
    x = torch.randn(5, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="n_clusters must be >= 1 and <= 5"):
        kmeans(x, 6)
    with pytest.raises(ValueError, match="n_init"):
        kmeans(x, 2, n_init=0)
    with pytest.raises(ValueError, match="x must have shape"):
        kmeans(x[0], 1)
    with pytest.raises(ValueError, match="x must be finite"):
        kmeans(torch.full((3, 2), math.inf), 1)
    with pytest.raises(TypeError, match="n_clusters must be an int"):
        kmeans(x, 2.0)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- spectral


def test_spectral_clustering_recovers_blocks() -> None:
    g = torch.Generator().manual_seed(4)
    sizes = [12, 20, 8]
    y = torch.repeat_interleave(torch.arange(3), torch.tensor(sizes))
    n = len(y)
    noise = 0.05 * torch.rand(n, n, generator=g, dtype=torch.float64)
    block = (y[:, None] == y[None, :]).double() * (0.6 + 0.4 * torch.rand(n, n, generator=g))
    aff = block + noise
    aff = 0.5 * (aff + aff.T)
    perm = torch.randperm(n, generator=g)
    labels = spectral_clustering(aff[perm][:, perm], 3, generator=torch.Generator().manual_seed(5))
    assert labels.shape == (n,) and labels.dtype == torch.long
    assert adjusted_rand_index(labels, y[perm]) == 1.0


def test_spectral_clustering_bad_input() -> None:
    aff = torch.eye(4, dtype=torch.float64)
    with pytest.raises(ValueError, match="affinity must have shape"):
        spectral_clustering(aff[:3], 2)
    asym = aff.clone()
    asym[0, 1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        spectral_clustering(asym, 2)
    with pytest.raises(ValueError, match="non-negative"):
        spectral_clustering(-aff, 2)
    with pytest.raises(ValueError, match="n_clusters must be >= 1 and <= 4"):
        spectral_clustering(aff, 5)
    with pytest.raises(TypeError, match="affinity must be a real tensor"):
        spectral_clustering(aff.to(torch.complex128), 2)


# ----------------------------------------------------------------------------- trajectories


def _circle_styles(
    g: torch.Generator, n_styles: int, n_per: int = 30, horizon: int = 30
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit circles traversed counter-clockwise from angle 0, clockwise from 0, and (third
    style) counter-clockwise from pi/2: the same set of visited points, different stroke
    direction / start. Each trajectory is written at a random horizontal position (offset
    ~ N(0, 2^2)), which dominates the Euclidean geometry, plus small noise."""
    phase = torch.linspace(0.0, 1.0, horizon + 1, dtype=torch.float64)
    trajs, labels = [], []
    for s, (start, direction) in enumerate(
        [(0.0, 1.0), (0.0, -1.0), (math.pi / 2, 1.0)][:n_styles]
    ):
        angle = start + direction * 2.0 * math.pi * phase  # (T+1,)
        xy = torch.stack([torch.cos(angle), torch.sin(angle)], -1).expand(n_per, -1, -1).clone()
        xy[..., 0] += 2.0 * torch.randn(n_per, 1, generator=g, dtype=torch.float64)
        xy += 0.05 * torch.randn(xy.shape, generator=g, dtype=torch.float64)
        trajs.append(xy)
        labels.append(torch.full((n_per,), s))
    return torch.cat(trajs), torch.cat(labels)


@pytest.mark.parametrize("n_styles", [2, 3])
def test_forest_affinity_clusters_stroke_direction_better_than_kmeans(n_styles: int) -> None:
    x, y = _circle_styles(torch.Generator().manual_seed(10 + n_styles), n_styles)
    n, t1, d = x.shape
    z = x.reshape(n, t1 * d)  # flattened trajectories
    groups = torch.arange(t1).repeat_interleave(d)  # phase index of each feature
    forest = RandomSubspaceForest(
        n_trees=60,
        n_candidates=3,
        min_leaf=3,
        max_depth=3,
        feature_groups=groups,
        generator=torch.Generator().manual_seed(0),
    ).fit(z)
    labels = spectral_clustering(
        forest.affinity(z), n_styles, generator=torch.Generator().manual_seed(1)
    )
    ari_forest = adjusted_rand_index(labels, y)
    km = kmeans(z, n_styles, generator=torch.Generator().manual_seed(1))
    ari_kmeans = adjusted_rand_index(km.labels, y)
    # k-means follows the dominant nuisance (the position on the page), not the style
    ref = KMeans(n_styles, n_init=10, random_state=0).fit(z.numpy())
    assert adjusted_rand_score(y.numpy(), ref.labels_) < 0.3
    assert ari_forest >= 0.95
    assert ari_kmeans < 0.3
    assert ari_forest >= ari_kmeans
    # our k-means reaches an optimum as good as scikit-learn's (up to local optima)
    assert float(km.inertia) <= 1.01 * float(ref.inertia_)


def _one_group_modes(
    seed: int, n_per: int = 8, n_noise: int = 60
) -> tuple[torch.Tensor, torch.Tensor]:
    """Three modes that differ only in three of ``n_noise + 3`` one-feature groups: the distance
    to landmark ``k`` at the goal is ~0.005 for mode ``k`` and in ``[0.1, 0.4]`` for the others;
    the other features are independent uniform nuisance in ``[0, 0.5]``."""
    g = torch.Generator().manual_seed(seed)
    n = 3 * n_per
    y = torch.arange(n) % 3
    far = 0.1 + 0.3 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    near = 0.01 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    goal = torch.where(torch.nn.functional.one_hot(y, 3).bool(), near, far)
    noise = 0.5 * torch.rand(n, n_noise, generator=g, dtype=torch.float64)
    return torch.cat([noise, goal], 1), y


@pytest.mark.parametrize("seed", [1, 4])
def test_subspace_gain_finds_modes_that_differ_in_few_groups(seed: int) -> None:
    z, y = _one_group_modes(seed)
    groups = torch.arange(z.shape[1])  # one group per feature: diagonal entropies

    def ari(subspace_gain: bool) -> float:
        forest = RandomSubspaceForest(
            n_trees=100,
            n_candidates=30,
            min_leaf=3,
            max_depth=3,
            reg=1e-6,
            feature_groups=groups,
            subspace_gain=subspace_gain,
            generator=torch.Generator().manual_seed(0),
        ).fit(z)
        labels = spectral_clustering(
            forest.affinity(z), 3, generator=torch.Generator().manual_seed(0)
        )
        return adjusted_rand_index(labels, y)

    # the summed gain of eq. (9) over all groups prefers nuisance splits (many small gains of
    # 24-sample entropies outvote the one large gain of the separating group); scoring a
    # candidate by its own group's gain finds the modes
    subspace, summed = ari(True), ari(False)
    km = kmeans(z, 3, n_init=50, generator=torch.Generator().manual_seed(0))
    assert subspace >= 0.95
    assert summed < subspace - 0.3
    assert adjusted_rand_index(km.labels, y) < 0.3
