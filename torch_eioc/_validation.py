"""Argument checks shared by the package: each raises an error that names the argument."""

from __future__ import annotations

import torch

__all__ = [
    "check_finite",
    "check_last_dim",
    "check_tensor",
    "segment_logsumexp",
]


def check_tensor(name: str, value: object) -> torch.Tensor:
    """Return ``value`` if it is a tensor, else raise ``TypeError`` naming ``name``.

    Args:
        name: Argument name used in the message.
        value: The object to check.

    Returns:
        The tensor itself.

    Raises:
        TypeError: If ``value`` is not a ``torch.Tensor``.
    """
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    return value


def check_finite(name: str, value: torch.Tensor) -> torch.Tensor:
    """Raise ``ValueError`` if ``value`` holds NaN or infinity.

    Args:
        name: Argument name used in the message.
        value: Tensor of any shape.

    Returns:
        The tensor itself.

    Raises:
        ValueError: If any entry is not finite; the message gives the first bad index.
    """
    bad = ~torch.isfinite(value)
    if bool(bad.any()):
        index = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name} must be finite, found {value[index].item()} at index {index} "
            f"(shape {tuple(value.shape)})"
        )
    return value


def check_last_dim(name: str, value: torch.Tensor, size: int) -> torch.Tensor:
    """Raise ``ValueError`` unless ``value`` has shape ``(..., size)``.

    Args:
        name: Argument name used in the message.
        value: Tensor of shape ``(..., size)``.
        size: Expected size of the last dimension.

    Returns:
        The tensor itself.

    Raises:
        ValueError: If the last dimension is missing or has the wrong size.
    """
    if value.dim() == 0 or value.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {tuple(value.shape)}")
    return value


def segment_logsumexp(values: torch.Tensor, index: torch.Tensor, n_groups: int) -> torch.Tensor:
    """Log-sum-exp of the last axis of ``values`` within the groups given by ``index``.

    The entries are gathered into a padded ``(..., G, L)`` layout (``L`` the largest group,
    padding ``-inf``) and reduced with ``torch.logsumexp``: no scatter, so it is fast on CPU and
    GPU and differentiable.

    Args:
        values: Tensor of shape ``(..., K)``; ``-inf`` entries are allowed.
        index: Long tensor of shape ``(K,)`` with entries in ``[0, n_groups)``.
        n_groups: Number of groups ``G``.

    Returns:
        Tensor of shape ``(..., G)`` with ``out[..., g] = logsumexp(values[..., index == g])``
        (``-inf`` for an empty group).
    """
    if n_groups == 1:
        return torch.logsumexp(values, dim=-1, keepdim=True)
    padded = _padded_index(index, n_groups)  # (G, L), K marks padding
    pad = values.new_full((*values.shape[:-1], 1), float("-inf"))
    return torch.logsumexp(torch.cat([values, pad], dim=-1)[..., padded], dim=-1)


def _padded_index(index: torch.Tensor, n_groups: int) -> torch.Tensor:
    """``(G, L)`` matrix whose row ``g`` lists the positions of group ``g`` (padded with ``K``)."""
    k = index.shape[0]
    order = torch.argsort(index, stable=True)  # (K,)
    counts = torch.bincount(index, minlength=n_groups)  # (G,)
    starts = torch.cumsum(counts, 0) - counts  # (G,)
    width = int(counts.max()) if k > 0 else 0
    slot = torch.arange(k, device=index.device) - starts[index[order]]  # (K,)
    out = torch.full((n_groups, max(width, 1)), k, dtype=torch.long, device=index.device)
    out[index[order], slot] = order
    return out
