"""Clustering of demonstrations: k-means++ and spectral clustering on a tree affinity.

Sect. 4.3: the leaf memberships of the random-subspace trees embed the trajectories in a sparse
high-dimensional space whose affinity (fraction of trees in which two trajectories share a leaf,
:meth:`torch_eioc.partition.RandomSubspaceForest.affinity`) can be clustered into a fixed
number of modes with spectral clustering; k-means on the raw features is the baseline.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torch_eioc._validation import check_float, check_int, check_tensor, float_data


def _check_generator(generator: object) -> None:
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(
            f"generator must be a torch.Generator or None, got {type(generator).__name__}"
        )


__all__ = ["KMeansResult", "adjusted_rand_index", "kmeans", "spectral_clustering"]


class KMeansResult(NamedTuple):
    """Result of :func:`kmeans` (the best of its restarts).

    Attributes:
        labels: Cluster of each sample, shape ``(N,)``, long in ``[0, k)``.
        centers: Cluster centres, shape ``(k, F)``.
        inertia: Sum of squared distances of the samples to their centres, shape ``()``.
        n_iter: Lloyd iterations run (the maximum over restarts).
    """

    labels: torch.Tensor
    centers: torch.Tensor
    inertia: torch.Tensor
    n_iter: int


def _uniform(
    shape: tuple[int, ...], generator: torch.Generator | None, like: torch.Tensor
) -> torch.Tensor:
    device = like.device if generator is None else generator.device
    return torch.rand(shape, generator=generator, dtype=like.dtype, device=device).to(like.device)


def _sq_dist(x: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances, ``x (N, F)``, ``centers (R, k, F)`` -> ``(R, N, k)``."""
    x2 = (x * x).sum(-1)  # (N,)
    c2 = (centers * centers).sum(-1)  # (R, k)
    cross = torch.matmul(centers, x.T).transpose(1, 2)  # (R, N, k)
    return (x2[None, :, None] - 2.0 * cross + c2[:, None, :]).clamp_min(0.0)


def _sample_index(prob: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Draw one index per row of the unnormalised probabilities ``(R, N)`` -> ``(R,)``."""
    cdf = torch.cumsum(prob, dim=-1)  # (R, N)
    total = cdf[:, -1:]
    u = _uniform((prob.shape[0], 1), generator, prob) * total  # (R, 1)
    idx = torch.searchsorted(cdf, u, right=True).squeeze(-1)
    return idx.clamp_max(prob.shape[-1] - 1)


def _kmeans_pp(
    x: torch.Tensor, n_clusters: int, n_init: int, generator: torch.Generator | None
) -> torch.Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) for ``n_init`` restarts -> ``(R, k, F)``."""
    n = x.shape[0]
    first = _sample_index(torch.ones(n_init, n, dtype=x.dtype, device=x.device), generator)
    centers = x[first][:, None, :]  # (R, 1, F)
    d2 = _sq_dist(x, centers)[..., 0]  # (R, N)
    for _ in range(1, n_clusters):  # sequential by construction
        # All points coincide with a centre: fall back to uniform sampling.
        prob = torch.where(d2.sum(-1, keepdim=True) > 0, d2, torch.ones_like(d2))
        idx = _sample_index(prob, generator)  # (R,)
        new = x[idx][:, None, :]  # (R, 1, F)
        centers = torch.cat([centers, new], dim=1)
        d2 = torch.minimum(d2, _sq_dist(x, new)[..., 0])
    return centers


def kmeans(
    x: torch.Tensor,
    n_clusters: int,
    *,
    n_init: int = 10,
    max_iter: int = 100,
    tol: float = 1e-4,
    generator: torch.Generator | None = None,
) -> KMeansResult:
    """Lloyd's k-means with k-means++ seeding, batched over ``n_init`` restarts.

    Every restart is seeded by k-means++ and iterated until the largest squared centre shift is
    at most ``tol`` times the mean feature variance (scikit-learn's criterion) or ``max_iter``
    iterations; the restart with the smallest inertia is returned. An empty cluster keeps its
    previous centre.

    Args:
        x: Samples, shape ``(N, F)``.
        n_clusters: Number of clusters ``k``, ``1 <= k <= N``.
        n_init: Number of restarts ``>= 1``.
        max_iter: Maximum Lloyd iterations ``>= 1``.
        tol: Relative tolerance on the centre shift, ``>= 0``.
        generator: Random generator for the seeding; ``None`` uses the global RNG.

    Returns:
        :class:`KMeansResult` with ``labels (N,)``, ``centers (k, F)`` and ``inertia ()``.

    Raises:
        TypeError: If ``x`` is not a floating-point tensor or a count is not an int.
        ValueError: If shapes or values are invalid.
    """
    x = float_data("x", x)[0]
    if x.dim() != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"x must have shape (N, F) with N, F >= 1, got {tuple(x.shape)}")
    n = x.shape[0]
    k = check_int("n_clusters", n_clusters, 1, n)
    n_init = check_int("n_init", n_init, 1)
    max_iter = check_int("max_iter", max_iter, 1)
    tol = check_float("tol", tol, low=0)
    _check_generator(generator)
    threshold = tol * float(x.var(dim=0, unbiased=False).mean())

    centers = _kmeans_pp(x, k, n_init, generator)  # (R, k, F)
    n_iter = 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
        labels = _sq_dist(x, centers).argmin(-1)  # (R, N)
        onehot = torch.nn.functional.one_hot(labels, k).to(x.dtype)  # (R, N, k)
        counts = onehot.sum(1)  # (R, k)
        sums = torch.matmul(onehot.transpose(1, 2), x)  # (R, k, F)
        new = torch.where(
            counts[..., None] > 0, sums / counts.clamp_min(1.0)[..., None], centers
        )  # (R, k, F)
        shift = float(((new - centers) ** 2).sum(-1).max())
        centers = new
        if shift <= threshold:
            break
    d2 = _sq_dist(x, centers)  # (R, N, k)
    best_d2, labels = d2.min(-1)  # (R, N)
    inertia = best_d2.sum(-1)  # (R,)
    best = int(inertia.argmin())
    return KMeansResult(labels[best], centers[best], inertia[best], n_iter)


def spectral_clustering(
    affinity: torch.Tensor,
    n_clusters: int,
    *,
    generator: torch.Generator | None = None,
    n_init: int = 10,
) -> torch.Tensor:
    """Spectral clustering of a symmetric affinity matrix (Ng, Jordan & Weiss 2001).

    Forms ``D^{-1/2} A D^{-1/2}`` (``D`` the degrees; isolated samples get a zero row), takes
    its ``k`` leading eigenvectors (``torch.linalg.eigh``), normalises the rows to unit length
    and clusters them with :func:`kmeans` (k-means++ with ``n_init`` restarts). Used on the
    random-trees-embedding affinity of Sect. 4.3.

    Args:
        affinity: Symmetric non-negative affinity, shape ``(N, N)``.
        n_clusters: Number of clusters ``k``, ``1 <= k <= N``.
        generator: Random generator for k-means; ``None`` uses the global RNG.
        n_init: Number of k-means restarts ``>= 1``.

    Returns:
        Cluster labels, shape ``(N,)``, long in ``[0, k)``.

    Raises:
        TypeError: If ``affinity`` is not a floating-point tensor.
        ValueError: If ``affinity`` is not square, symmetric, finite and non-negative, or
            ``n_clusters`` is out of range.
    """
    affinity = float_data("affinity", affinity)[0]
    if affinity.dim() != 2 or affinity.shape[0] != affinity.shape[1] or affinity.shape[0] < 1:
        raise ValueError(f"affinity must have shape (N, N), got {tuple(affinity.shape)}")
    if bool((affinity < 0).any()):
        raise ValueError("affinity must be finite and non-negative")
    scale = float(affinity.abs().max())
    eps = 100.0 * torch.finfo(affinity.dtype).eps * max(scale, 1.0)
    if float((affinity - affinity.T).abs().max()) > eps:
        raise ValueError("affinity must be symmetric")
    n = affinity.shape[0]
    k = check_int("n_clusters", n_clusters, 1, n)
    check_int("n_init", n_init, 1)
    _check_generator(generator)
    sym = 0.5 * (affinity + affinity.T)
    degree = sym.sum(-1)  # (N,)
    inv_sqrt = torch.where(degree > 0, degree.clamp_min(1e-300).rsqrt(), torch.zeros_like(degree))
    normalised = inv_sqrt[:, None] * sym * inv_sqrt[None, :]  # (N, N)
    _, vectors = torch.linalg.eigh(normalised)  # ascending eigenvalues
    embedding = vectors[:, -k:]  # (N, k)
    norm = embedding.norm(dim=-1, keepdim=True)
    embedding = torch.where(norm > 0, embedding / norm.clamp_min(1e-300), embedding)
    return kmeans(embedding, k, n_init=n_init, generator=generator).labels


def adjusted_rand_index(labels_a: torch.Tensor, labels_b: torch.Tensor) -> float:
    """Adjusted Rand index of two labelings (Hubert & Arabie 1985), as in scikit-learn.

    Computed from the pair-confusion matrix with exact integer arithmetic; equals
    ``sklearn.metrics.adjusted_rand_score`` (1.0 for identical partitions up to relabelling,
    about 0 for independent ones).

    Args:
        labels_a: Integer labels, shape ``(N,)``.
        labels_b: Integer labels, shape ``(N,)``.

    Returns:
        The adjusted Rand index, a float in ``[-0.5, 1]``.

    Raises:
        TypeError: If a labeling is not an integer tensor.
        ValueError: If the labelings are not 1-D tensors of the same, positive length.
    """
    for name, t in (("labels_a", labels_a), ("labels_b", labels_b)):
        check_tensor(name, t)
        if t.is_floating_point() or t.is_complex():
            raise TypeError(f"{name} must be an integer (or bool) tensor, got dtype {t.dtype}")
        if t.dim() != 1:
            raise ValueError(
                f"{name} must be a 1-D integer tensor of shape (N,), got {tuple(t.shape)}"
            )
    if labels_a.shape != labels_b.shape:
        raise ValueError(
            f"labels_a and labels_b must have the same shape, got {tuple(labels_a.shape)} "
            f"and {tuple(labels_b.shape)}"
        )
    n = labels_a.shape[0]
    if n == 0:
        raise ValueError("labels_a must have at least one entry")
    _, a = torch.unique(labels_a, return_inverse=True)
    _, b = torch.unique(labels_b.to(labels_a.device), return_inverse=True)
    n_b = int(b.max()) + 1
    contingency = torch.bincount(a * n_b + b).to(torch.int64)  # (n_a * n_b,) flattened
    sum_squares = int((contingency * contingency).sum())
    size_a = torch.bincount(a).to(torch.int64)
    size_b = torch.bincount(b).to(torch.int64)
    sum_a = int((size_a * size_a).sum())
    sum_b = int((size_b * size_b).sum())
    tp = sum_squares - n
    fp = sum_b - sum_squares
    fn = sum_a - sum_squares
    tn = n * n - fp - fn - sum_squares
    if fn == 0 and fp == 0:
        return 1.0
    return 2.0 * (tp * tn - fn * fp) / ((tp + fn) * (fn + tn) + (tp + fp) * (fp + tn))
