"""Numerical constants and small tensor helpers shared by the package's modules."""

from __future__ import annotations

import math

import torch

__all__ = ["LOG_2PI", "matvec", "sym", "time_major"]

LOG_2PI = math.log(2.0 * math.pi)
"""``log 2π``, the constant of the Gaussian log-density (``½ D log 2π`` for ``D`` dimensions)."""


def matvec(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product ``(..., a, b) x (..., b) -> (..., a)``."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def sym(M: torch.Tensor) -> torch.Tensor:
    """Symmetric part ``½ (M + Mᵀ)`` of ``(..., a, a)`` (one fused kernel)."""
    return torch.lerp(M, M.transpose(-1, -2), 0.5)


def time_major(
    t: torch.Tensor, batch: tuple[int, ...], T: int, event: tuple[int, ...]
) -> torch.Tensor:
    """An argument as a contiguous time-major ``(T, b, *event)`` tensor (``b`` the batch size).

    Args:
        t: ``(*batch, T, *event)`` (broadcastable) or ``event`` (time-invariant).
        batch: The batch shape.
        T: The horizon.
        event: The trailing shape of one step's value.
    """
    if t.ndim == len(event):  # time-invariant
        t = t.expand(T, *event)
    t = t.expand(*batch, T, *event).reshape(math.prod(batch), T, *event)
    return t.transpose(0, 1).contiguous()
