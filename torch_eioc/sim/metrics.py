"""Metrics shared by the simulated tasks: dynamic time warping and success rates.

* :func:`dtw_distance` — dynamic time warping (Sakoe & Chiba 1978, symmetric step pattern with
  a doubled diagonal weight) between batches of paths, normalised so that it is the average
  point distance along the optimal warping path; used to compare a written letter with style
  templates regardless of the writing speed.
* :func:`wilson_interval` / :func:`success_rate` — success rates of randomised trials with
  Wilson score intervals (Wilson 1927), which stay inside ``[0, 1]`` and keep their coverage at
  rates near 0 or 1, where the normal approximation fails.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import NamedTuple

import numpy as np
import torch

from torch_eioc._validation import check_finite, check_tensor

__all__ = ["SuccessRate", "dtw_distance", "success_rate", "wilson_interval"]


def dtw_distance(a: torch.Tensor, b: torch.Tensor, *, normalize: bool = True) -> torch.Tensor:
    """Dynamic time warping distance between paths, batched.

    With the local cost ``d(i, j) = ‖a_i - b_j‖`` the accumulated cost is the recursion

    ``g(0, 0) = 2 d(0, 0)``,
    ``g(i, j) = min(g(i-1, j) + d(i, j), g(i, j-1) + d(i, j), g(i-1, j-1) + 2 d(i, j))``

    (the symmetric step pattern of Sakoe & Chiba). Every warping path from ``(0, 0)`` to
    ``(N-1, M-1)`` then carries step weights summing to ``N + M``, so ``g(N-1, M-1) / (N + M)``
    (``normalize=True``) is the weighted mean point distance along the best path: ``c`` for two
    paths at constant distance ``c``, ``0`` for a path and any re-timing of it that repeats
    points. The recursion runs over the ``N + M - 1`` anti-diagonals, each one tensor operation
    over the batch and the diagonal.

    Args:
        a: Paths ``(..., N, D)``.
        b: Paths ``(..., M, D)``; the batch dimensions broadcast with ``a``'s.
        normalize: Divide by ``N + M``.

    Returns:
        Distances ``(...)`` (the broadcast batch shape), in ``a``'s dtype.

    Raises:
        TypeError: If ``a`` or ``b`` is not a floating-point tensor.
        ValueError: If a path has no point, the point dimensions differ, the batch shapes do
            not broadcast, or an entry is not finite.
    """
    for name, t in (("a", a), ("b", b)):
        check_tensor(name, t)
        if not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
        if t.dim() < 2 or t.shape[-2] < 1 or t.shape[-1] < 1:
            raise ValueError(
                f"{name} must have shape (..., L, D) with L, D >= 1, got {tuple(t.shape)}"
            )
        check_finite(name, t)
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"a and b must have the same point dimension D, got {a.shape[-1]} and {b.shape[-1]}"
        )
    try:
        batch = torch.Size(np.broadcast_shapes(tuple(a.shape[:-2]), tuple(b.shape[:-2])))
    except ValueError as err:
        raise ValueError(
            f"the batch shapes of a {tuple(a.shape[:-2])} and b {tuple(b.shape[:-2])} "
            "do not broadcast"
        ) from err
    b = b.to(a)
    n, m = a.shape[-2], b.shape[-2]
    cost = torch.cdist(
        a.expand(*batch, *a.shape[-2:]).reshape(-1, n, a.shape[-1]),
        b.expand(*batch, *b.shape[-2:]).reshape(-1, m, b.shape[-1]),
        compute_mode="donot_use_mm_for_euclid_dist",  # exact, not ‖a‖² + ‖b‖² - 2 a·b
    )  # (P, N, M)
    inf = torch.tensor(math.inf, dtype=a.dtype, device=a.device)
    rows = torch.arange(n, device=a.device)  # (N,)
    # g on anti-diagonal k = i + j, stored by row i (inf where (i, k - i) is outside the grid)
    prev2 = torch.full((cost.shape[0], n), math.inf, dtype=a.dtype, device=a.device)  # k - 2
    prev1 = prev2.clone()  # k - 1
    prev1[:, 0] = 2.0 * cost[:, 0, 0]
    for k in range(1, n + m - 1):
        cols = k - rows  # (N,)
        valid = (cols >= 0) & (cols < m)
        d = cost[:, rows, cols.clamp(0, m - 1)]  # (P, N)
        up = torch.cat([prev1.new_full((prev1.shape[0], 1), math.inf), prev1[:, :-1]], 1)
        diag = torch.cat([prev2.new_full((prev2.shape[0], 1), math.inf), prev2[:, :-1]], 1)
        g = torch.minimum(torch.minimum(up, prev1) + d, diag + 2.0 * d)  # (P, N)
        prev2, prev1 = prev1, torch.where(valid, g, inf)
    total = prev1[:, n - 1]  # (P,)
    if normalize:
        total = total / (n + m)
    return total.reshape(batch)


def wilson_interval(
    successes: int, trials: int, *, confidence: float = 0.95
) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    With ``p̂ = k / n`` and ``z`` the two-sided standard-normal quantile of ``confidence``:
    ``(p̂ + z²/2n ± z sqrt(p̂(1-p̂)/n + z²/4n²)) / (1 + z²/n)``.

    Args:
        successes: Number of successes ``k``, ``0 <= k <= n``.
        trials: Number of trials ``n >= 1``.
        confidence: Coverage in ``(0, 1)``.

    Returns:
        ``(low, high)`` with ``0 <= low <= k/n <= high <= 1``.

    Raises:
        TypeError: If a count is not an int.
        ValueError: If a count or ``confidence`` is out of range.
    """
    for name, value in (("successes", successes), ("trials", trials)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if trials < 1:
        raise ValueError(f"trials must be at least 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials={trials}], got {successes}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends, no rounding
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


class SuccessRate(NamedTuple):
    """A success rate over randomised trials with its Wilson interval.

    Attributes:
        successes: Number of successful trials.
        trials: Number of trials.
        rate: ``successes / trials``.
        low: Lower end of the Wilson interval.
        high: Upper end of the Wilson interval.
        confidence: Coverage of the interval.
    """

    successes: int
    trials: int
    rate: float
    low: float
    high: float
    confidence: float

    def __str__(self) -> str:
        """E.g. ``"0.92 [0.81, 0.97] (46/50)"``."""
        return f"{self.rate:.2f} [{self.low:.2f}, {self.high:.2f}] ({self.successes}/{self.trials})"


def success_rate(flags: torch.Tensor, *, confidence: float = 0.95) -> SuccessRate:
    """Success rate of a batch of trials with its Wilson interval.

    Args:
        flags: Boolean outcomes ``(n,)`` (or any shape; every entry is a trial), ``n >= 1``.
        confidence: Coverage of the interval in ``(0, 1)``.

    Returns:
        The :class:`SuccessRate`.

    Raises:
        TypeError: If ``flags`` is not a boolean tensor.
        ValueError: If ``flags`` is empty or ``confidence`` is out of range.
    """
    check_tensor("flags", flags)
    if flags.dtype != torch.bool:
        raise TypeError(f"flags must be a boolean tensor, got dtype {flags.dtype}")
    if flags.numel() == 0:
        raise ValueError("flags must hold at least one trial, got none")
    k, n = int(flags.sum()), int(flags.numel())
    low, high = wilson_interval(k, n, confidence=confidence)
    return SuccessRate(k, n, k / n, low, high, confidence)
