"""Helpers the recipes share for writing their reports (``metrics.json`` and figures)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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
