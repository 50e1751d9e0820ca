"""Argument checks shared by the package: each raises an error that names the argument."""

from __future__ import annotations

import torch

__all__ = [
    "check_finite",
    "check_int",
    "check_last_dim",
    "check_tensor",
    "logsumexp",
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


def check_int(name: str, value: object, minimum: int, maximum: int | None = None) -> int:
    """Return ``value`` if it is an int (not a bool) in ``[minimum, maximum]``.

    Args:
        name: Argument name used in the message.
        value: The object to check.
        minimum: Smallest allowed value.
        maximum: Largest allowed value, or ``None`` for no bound.

    Returns:
        The int itself.

    Raises:
        TypeError: If ``value`` is not an int.
        ValueError: If it is out of range.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum or (maximum is not None and value > maximum):
        upper = "" if maximum is None else f" and <= {maximum}"
        raise ValueError(f"{name} must be >= {minimum}{upper}, got {value}")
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
        return logsumexp(values, dim=-1).unsqueeze(-1)
    flat, pad = _padded_layout(index, n_groups)  # (G L,), (G, L)
    gathered = values.index_select(-1, flat).reshape(*values.shape[:-1], *pad.shape)  # (..., G, L)
    return logsumexp(gathered.masked_fill(pad, float("-inf")), dim=-1)


# Layouts of recently used groupings. Each entry keeps a reference to its index tensor, so no
# other tensor can reuse that memory while the entry lives; with the version counter (bumped by
# in-place writes), shape, stride and device the key identifies the index's contents.
_LAYOUTS: dict[tuple[object, ...], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}


def _padded_layout(index: torch.Tensor, n_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat gather index ``(G L,)`` and padding mask ``(G, L)`` of a grouping (cached)."""
    key = (
        index.data_ptr(),
        index._version,
        tuple(index.shape),
        index.stride(),
        n_groups,
        index.device,
    )
    hit = _LAYOUTS.get(key)
    if hit is not None:
        return hit[1], hit[2]
    padded = _padded_index(index, n_groups)  # (G, L), K marks padding
    pad = padded == index.shape[0]
    flat = torch.where(pad, 0, padded).reshape(-1)
    if len(_LAYOUTS) >= 32:
        _LAYOUTS.pop(next(iter(_LAYOUTS)))
    _LAYOUTS[key] = (index, flat, pad)
    return flat, pad


def logsumexp(values: torch.Tensor, dim: int) -> torch.Tensor:
    """``torch.logsumexp`` that is 2-3x faster on large CPU tensors, with the same result.

    Terms more than 80 (float32) or 700 (float64) below the maximum are clamped there before
    the exponential: they change the sum by less than ``1e-34`` (resp. ``1e-304``) relative to
    the maximum's term, and the clamp keeps the exponential out of its slow subnormal range.
    Without autograd the intermediate is updated in place, which avoids large temporaries.

    Args:
        values: Tensor of any shape; ``-inf`` entries are allowed.
        dim: Dimension to reduce.

    Returns:
        ``log Σ exp(values)`` over ``dim`` (``-inf`` where every entry is ``-inf``).
    """
    peak = values.amax(dim, keepdim=True).detach()
    finite = torch.isfinite(peak)
    shift = torch.where(finite, peak, torch.zeros_like(peak))
    floor = -80.0 if torch.finfo(values.dtype).bits <= 32 else -700.0
    if torch.is_grad_enabled() and values.requires_grad:
        terms = (values - shift).clamp(min=floor).exp()
    else:
        terms = (values - shift).clamp_(min=floor).exp_()
    total = terms.sum(dim)
    out = total.log() + shift.squeeze(dim)
    # rows that are entirely -inf (or hold +inf) keep torch's semantics
    return torch.where(finite.squeeze(dim), out, peak.squeeze(dim))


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
