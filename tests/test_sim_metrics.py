"""DTW and Wilson intervals against independent computations."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from scipy.stats import binomtest

from torch_eioc.sim.metrics import dtw_distance, success_rate, wilson_interval


def _dtw_loops(a: torch.Tensor, b: torch.Tensor) -> float:
    """The textbook O(NM) double loop of the same recursion, in Python floats."""
    n, m = a.shape[0], b.shape[0]
    d = [[float(torch.linalg.norm(a[i] - b[j])) for j in range(m)] for i in range(n)]
    g = [[math.inf] * m for _ in range(n)]
    for i in range(n):
        for j in range(m):
            if i == 0 and j == 0:
                g[i][j] = 2 * d[0][0]
                continue
            best = math.inf
            if i > 0:
                best = min(best, g[i - 1][j] + d[i][j])
            if j > 0:
                best = min(best, g[i][j - 1] + d[i][j])
            if i > 0 and j > 0:
                best = min(best, g[i - 1][j - 1] + 2 * d[i][j])
            g[i][j] = best
    return g[n - 1][m - 1] / (n + m)


def _dtw_brute(a: torch.Tensor, b: torch.Tensor) -> float:
    """Minimum over every monotone warping path (enumerated), weighted mean distance."""
    n, m = a.shape[0], b.shape[0]
    best = math.inf

    def walk(i: int, j: int, acc: float) -> None:
        nonlocal best
        if i == n - 1 and j == m - 1:
            best = min(best, acc)
            return
        for di, dj, w in ((1, 0, 1), (0, 1, 1), (1, 1, 2)):
            if i + di < n and j + dj < m:
                walk(i + di, j + dj, acc + w * float(torch.linalg.norm(a[i + di] - b[j + dj])))

    walk(0, 0, 2 * float(torch.linalg.norm(a[0] - b[0])))
    return best / (n + m)


@pytest.mark.parametrize("n,m", [(1, 1), (1, 4), (4, 1), (3, 5), (5, 4)])
def test_dtw_matches_path_enumeration(n, m):
    gen = torch.Generator().manual_seed(n * 10 + m)
    a = torch.randn(n, 2, generator=gen, dtype=torch.float64)
    b = torch.randn(m, 2, generator=gen, dtype=torch.float64)
    assert float(dtw_distance(a, b)) == pytest.approx(_dtw_brute(a, b), rel=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtw_batched_equals_loops(dtype):
    gen = torch.Generator().manual_seed(3)
    a = torch.randn(3, 4, 12, 3, generator=gen, dtype=dtype)
    b = torch.randn(4, 9, 3, generator=gen, dtype=dtype)  # broadcasts over the first dim
    out = dtw_distance(a, b)
    assert out.shape == (3, 4) and out.dtype == dtype
    for i, j in itertools.product(range(3), range(4)):
        tol = 1e-12 if dtype == torch.float64 else 1e-5
        assert float(out[i, j]) == pytest.approx(_dtw_loops(a[i, j], b[j]), rel=tol)
    unnorm = dtw_distance(a, b, normalize=False)
    torch.testing.assert_close(unnorm, out * (12 + 9))


def test_dtw_closed_forms():
    t = torch.linspace(0, 1, 50, dtype=torch.float64)
    path = torch.stack([t, t**2], -1)
    # a re-timing that repeats points has distance 0; a constant offset c has distance c
    slow = torch.cat([path[:1].expand(10, 2), path, path[-1:].expand(5, 2)])
    assert float(dtw_distance(path, slow)) == pytest.approx(0.0, abs=1e-15)
    line = torch.stack([t, 0 * t], -1)  # every match is at least 0.3 apart: the diagonal is best
    shifted = line + torch.tensor([0.0, 0.3], dtype=torch.float64)
    assert float(dtw_distance(line, shifted)) == pytest.approx(0.3, rel=1e-12)
    # order matters: a path and its reverse are far apart
    assert float(dtw_distance(path, path.flip(0))) > 0.2


def test_dtw_rejects_bad_input():
    x = torch.zeros(5, 2)
    with pytest.raises(ValueError, match="point dimension"):
        dtw_distance(x, torch.zeros(5, 3))
    with pytest.raises(ValueError, match="broadcast"):
        dtw_distance(torch.zeros(2, 5, 2), torch.zeros(3, 5, 2))
    with pytest.raises(TypeError, match="floating-point"):
        dtw_distance(x.long(), x)
    with pytest.raises(ValueError, match="finite"):
        dtw_distance(x, torch.full((4, 2), math.nan))
    with pytest.raises(ValueError, match="shape"):
        dtw_distance(torch.zeros(2), x)


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (9, 10), (10, 10), (46, 50), (0, 1)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_wilson_matches_scipy(k, n, confidence):
    ref = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    low, high = wilson_interval(k, n, confidence=confidence)
    assert low == pytest.approx(ref.low, abs=1e-12)
    assert high == pytest.approx(ref.high, abs=1e-12)
    assert 0.0 <= low <= k / n <= high <= 1.0


def test_success_rate_and_bad_counts():
    flags = torch.tensor([True] * 46 + [False] * 4)
    rate = success_rate(flags)
    assert (rate.successes, rate.trials, rate.rate) == (46, 50, 0.92)
    assert (rate.low, rate.high) == wilson_interval(46, 50)
    assert str(rate).startswith("0.92 [")
    with pytest.raises(ValueError, match="trials"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)
    with pytest.raises(TypeError, match="successes"):
        wilson_interval(1.0, 10)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 10, confidence=1.0)
    with pytest.raises(TypeError, match="boolean"):
        success_rate(torch.ones(3))
    with pytest.raises(ValueError, match="at least one"):
        success_rate(torch.zeros(0, dtype=torch.bool))
