"""Helpers the recipes share: their reports (``metrics.json``, figures) and the dispatch floor."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from torch_eioc.sim.metrics import SuccessRate


def jsonable(value: Any) -> Any:
    """``value`` with every :class:`SuccessRate` a dict, recursively (dicts, lists, tuples)."""
    if isinstance(value, SuccessRate):
        return value._asdict()
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    return value


def save_figure(fig: Any, path: Path) -> str:
    """Save a matplotlib figure at 110 dpi, close it, and return the path as a string."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def dispatch_floor(repeats: int = 25, calls: int = 200) -> float:
    """The per-op dispatch floor: the best of ``repeats`` mean timings of a 4-element add.

    Many short timings, so that on a shared, loaded machine at least one of them runs
    undisturbed (the floor is a property of the machine, not of its load).

    Args:
        repeats: Number of timings (the best is returned).
        calls: Adds per timing.

    Returns:
        Seconds per add.
    """
    a, b = torch.randn(4), torch.randn(4)
    for _ in range(calls):
        a + b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            a + b
        best = min(best, (time.perf_counter() - start) / calls)
    return best
