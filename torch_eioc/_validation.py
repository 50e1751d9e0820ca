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

    Args:
        values: Tensor of shape ``(..., K)``; ``-inf`` entries are allowed.
        index: Long tensor of shape ``(K,)`` with entries in ``[0, n_groups)``.
        n_groups: Number of groups ``G``; every group must own at least one entry.

    Returns:
        Tensor of shape ``(..., G)`` with ``out[..., g] = logsumexp(values[..., index == g])``.
    """
    batch = values.shape[:-1]
    flat = values.reshape(-1, values.shape[-1])  # (N, K)
    idx = index.expand_as(flat)
    # The shift is a stabiliser only: the result does not depend on it, so it carries no gradient.
    shift = torch.full(
        (flat.shape[0], n_groups), float("-inf"), dtype=flat.dtype, device=flat.device
    )
    shift = shift.scatter_reduce(1, idx, flat.detach(), reduce="amax", include_self=True)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))  # (N, G)
    summed = torch.zeros_like(shift).scatter_add(1, idx, (flat - shift.gather(1, idx)).exp())
    return (summed.log() + shift).reshape(*batch, n_groups)
