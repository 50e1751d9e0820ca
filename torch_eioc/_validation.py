"""Argument checks shared by the package: each raises an error that names the argument.

Besides the single-argument checks this module holds the three pieces every public entry point
shares:

* :func:`float_data` applies the package's dtype rule to a data tensor (see the README,
  "Dtypes"): a floating input keeps its dtype for the result, an integer or boolean input is
  promoted (to the module's dtype, else ``torch.get_default_dtype()``), complex inputs are
  rejected, and non-finite entries raise ``ValueError`` naming the argument.
* :class:`Spec` / :func:`validate_fields` check the fields of a configuration dataclass from a
  per-field table (type, range, choices), so that adding a field is one line.
* :func:`load_state_dict_safely` (used by every public module's ``load_state_dict``) validates a
  state dict before anything is copied, converts PyTorch's size and key errors into a
  ``ValueError`` naming the key, and restores the module if loading fails half-way.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal

import torch
from torch import nn

__all__ = [
    "Spec",
    "ValidatedModule",
    "all_finite",
    "check_bool",
    "check_choice",
    "check_finite",
    "check_float",
    "check_int",
    "check_last_dim",
    "check_loaded_tensor",
    "check_overflow",
    "check_tensor",
    "float_data",
    "load_state_dict_safely",
    "logsumexp",
    "result_dtype",
    "segment_logsumexp",
    "validate_fields",
    "validating",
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
        raise TypeError(f"{name} must be an int, got {_type_name(value)}")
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
    if all_finite(value):
        return value
    bad = ~torch.isfinite(value)
    if bool(bad.any()):
        index = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"{name} must be finite, found {value[index].item()} at index {index} "
            f"(shape {tuple(value.shape)})"
        )
    return value


def all_finite(value: torch.Tensor) -> bool:
    """Whether every entry of a tensor is finite (one fused min/max pass, one synchronisation).

    ``aminmax`` propagates NaN and keeps infinities, and is about 20x faster on the CPU than
    ``isfinite(value).all()``, which allocates a boolean tensor; tensors of up to 256 entries
    use the latter (three dispatches instead of five).

    Args:
        value: Tensor of any shape (integer and boolean tensors are always finite).

    Returns:
        ``True`` if no entry is NaN or infinite.
    """
    if value.numel() == 0 or not (value.is_floating_point() or value.is_complex()):
        return True
    if value.is_complex() or value.numel() <= 256:  # small: fewest dispatches
        return bool(torch.isfinite(value).all())
    low, high = torch.aminmax(value.detach())
    return bool(torch.isfinite(torch.stack([low, high])).all())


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


def _type_name(value: object) -> str:
    """``"float 2.5"``, ``"str '2'"``: the type of a scalar with its value, else the type."""
    if isinstance(value, str | bool | int | float):
        return f"{type(value).__name__} {value!r}"
    return type(value).__name__


def check_bool(name: str, value: object) -> bool:
    """Return ``value`` if it is a ``bool`` (a string such as ``"false"`` is an error).

    Args:
        name: Argument name used in the message.
        value: The object to check.

    Returns:
        The bool itself.

    Raises:
        TypeError: If ``value`` is not a ``bool``.
    """
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool (True or False), got {_type_name(value)}")
    return value


def check_float(
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Return ``value`` as a float if it is a finite real number in the given range.

    Ints are accepted (``reg=0`` is the number ``0.0``); bools, strings and tensors are not.

    Args:
        name: Argument name used in the message.
        value: The object to check.
        low: Lower bound, or ``None``.
        high: Upper bound, or ``None``.
        low_open: Exclude ``low`` itself.
        high_open: Exclude ``high`` itself.

    Returns:
        ``float(value)``.

    Raises:
        TypeError: If ``value`` is not an int or float.
        ValueError: If it is NaN, infinite or out of range; the message gives the range.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{name} must be a real number (int or float), got {_type_name(value)}")
    number = float(value)
    below = low is not None and (number <= low if low_open else number < low)
    above = high is not None and (number >= high if high_open else number > high)
    if not math.isfinite(number) or below or above:
        if low is not None and high is not None:
            where = f"lie in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low == 0:
            where = "be positive" if low_open else "be non-negative"
        elif low is not None:
            where = f"be {'>' if low_open else '>='} {low:g}"
        elif high is not None:
            where = f"be {'<' if high_open else '<='} {high:g}"
        else:
            where = "be finite"
        raise ValueError(f"{name} must {where}, got {value}")
    return number


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """Return ``value`` if it is one of the strings ``choices``.

    Args:
        name: Argument name used in the message.
        value: The object to check.
        choices: The allowed strings.

    Returns:
        The string itself.

    Raises:
        TypeError: If ``value`` is not a string.
        ValueError: If it is not one of ``choices``.
    """
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {list(choices)} (a str), got {_type_name(value)}")
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


# ---------------------------------------------------------------------- configuration tables
@dataclass(frozen=True)
class Spec:
    """Type and range of one configuration field (a row of a config's validation table).

    Attributes:
        kind: ``"int"``, ``"float"``, ``"bool"``, ``"str"`` (any string), ``"choice"`` or
            ``"ints"`` (a non-empty tuple of ints, each within ``low`` / ``high``).
        low: Lower bound of an ``int`` or ``float`` field (of every entry of ``ints``).
        high: Upper bound of an ``int`` or ``float`` field.
        low_open: Exclude ``low`` (``float`` fields; e.g. "positive").
        high_open: Exclude ``high`` (``float`` fields).
        choices: Allowed values of a ``choice`` field.
        optional: ``None`` is allowed too.
    """

    kind: Literal["int", "float", "bool", "str", "choice", "ints"]
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] = ()
    optional: bool = False

    def check(self, name: str, value: object) -> None:
        """Raise ``TypeError`` / ``ValueError`` naming ``name`` unless ``value`` fits.

        Args:
            name: The field name used in the message.
            value: The field's value.

        Raises:
            TypeError: On a value of the wrong type (``2.5`` or ``"2"`` for an int).
            ValueError: On a value out of range or not among the choices.
        """
        if value is None and self.optional:
            return
        suffix = " or None" if self.optional else ""
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"{name} must be an int{suffix}, got {_type_name(value)}")
            low = None if self.low is None else int(self.low)
            high = None if self.high is None else int(self.high)
            if (low is not None and value < low) or (high is not None and value > high):
                if high is None:
                    raise ValueError(f"{name} must be at least {low}{suffix}, got {value}")
                raise ValueError(f"{name} must be an int in [{low}, {high}]{suffix}, got {value}")
        elif self.kind == "float":
            if value is None:
                raise TypeError(f"{name} must be a real number, got None")
            check_float(
                name,
                value,
                low=self.low,
                high=self.high,
                low_open=self.low_open,
                high_open=self.high_open,
            )
        elif self.kind == "bool":
            check_bool(name, value)
        elif self.kind == "str":
            if not isinstance(value, str):
                raise TypeError(f"{name} must be a str{suffix}, got {_type_name(value)}")
        elif self.kind == "ints":
            if not isinstance(value, tuple | list) or not value:
                raise TypeError(
                    f"{name} must be a non-empty tuple of ints{suffix}, got {_type_name(value)}"
                )
            for i, item in enumerate(value):
                Spec("int", low=self.low, high=self.high).check(f"{name}[{i}]", item)
        else:
            check_choice(name, value, self.choices)


def validate_fields(
    config: object,
    specs: Mapping[str, Spec],
    *,
    every_field: bool = True,
    owner: str | None = None,
) -> None:
    """Check every field of a dataclass ``config`` against its row of ``specs``.

    With ``every_field`` each field of the dataclass must have a row (so that a new field
    cannot be left unchecked); a float field given as an int is stored as a float.

    Args:
        config: A dataclass instance (frozen or not).
        specs: One :class:`Spec` per field name.
        every_field: Require a row for every field (else fields without one are skipped, e.g.
            those a base class validates).
        owner: Prefix of the names in the messages (``"PendulumParams"`` gives
            ``PendulumParams.m``); the bare field name if ``None``.

    Raises:
        TypeError: On a field of the wrong type (the message names the field).
        ValueError: On a field out of range (the message names the field).
        RuntimeError: If a field of the dataclass has no row (a programming error).
    """
    for item in fields(config):  # type: ignore[arg-type]
        if not item.init:
            continue
        spec = specs.get(item.name)
        if spec is None and not every_field:
            continue
        if spec is None:
            raise RuntimeError(f"{type(config).__name__}.{item.name} has no validation spec")
        value = getattr(config, item.name)
        spec.check(item.name if owner is None else f"{owner}.{item.name}", value)
        if spec.kind == "float" and isinstance(value, int):
            object.__setattr__(config, item.name, float(value))


# ---------------------------------------------------------------------- the dtype rule
def float_data(
    name: str,
    value: object,
    dtype: torch.dtype | None = None,
    *,
    finite: bool = True,
) -> tuple[torch.Tensor, torch.dtype]:
    """Apply the package's dtype rule to a data tensor.

    A floating ``value`` keeps its dtype for the result; an integer or boolean one is promoted
    (never truncated) to ``dtype`` or, without one, to ``torch.get_default_dtype()``. The
    returned tensor is converted to the computation dtype ``dtype`` (a module's dtype) if given.

    Args:
        name: Argument name used in the messages.
        value: The object to check.
        dtype: The dtype of the module that computes with it, or ``None``.
        finite: Raise on NaN or infinite entries.

    Returns:
        ``(tensor, result_dtype)``: the tensor in the computation dtype and the dtype the
        caller's result must have.

    Raises:
        TypeError: If ``value`` is not a tensor, or is complex.
        ValueError: If ``finite`` and an entry is NaN or infinite.
    """
    check_tensor(name, value)
    assert isinstance(value, torch.Tensor)
    if value.is_complex():
        raise TypeError(f"{name} must be a real tensor, got dtype {value.dtype}")
    if value.is_floating_point():
        out = value.dtype
    else:
        out = torch.get_default_dtype() if dtype is None else dtype
        value = value.to(out)
    if finite:
        check_finite(name, value)
    if dtype is not None and value.dtype != dtype:
        value = value.to(dtype)
    return value, out


def result_dtype(*dtypes: torch.dtype) -> torch.dtype:
    """The promoted floating dtype of several results (float32 and float64 give float64).

    Args:
        *dtypes: Floating dtypes.

    Returns:
        Their promotion.
    """
    out = dtypes[0]
    for other in dtypes[1:]:
        out = torch.promote_types(out, other)
    return out


# ---------------------------------------------------------------------- safe state-dict loading
_LOADING = threading.local()


@contextlib.contextmanager
def _restoring() -> Iterator[None]:
    previous = getattr(_LOADING, "restoring", False)
    _LOADING.restoring = True
    try:
        yield
    finally:
        _LOADING.restoring = previous


def validating() -> bool:
    """Whether state-dict validation is on (it is off while a failed load is undone).

    Returns:
        ``False`` only inside :func:`load_state_dict_safely`'s restore step.
    """
    return not getattr(_LOADING, "restoring", False)


def load_state_dict_safely(
    module: nn.Module, state_dict: object, *, strict: bool = True, assign: bool = False
) -> Any:
    """``nn.Module.load_state_dict`` that validates first and never leaves a half-loaded module.

    1. ``state_dict`` must be a mapping of names to tensors (``TypeError`` naming the key).
    2. Every submodule that defines ``_check_state(state_dict, prefix)`` checks the entries it
       will read (finiteness, index ranges, positive-definite factors, consistent sizes) and
       raises ``ValueError`` naming the key, before anything is copied.
    3. The state dict is loaded; PyTorch's missing / unexpected key and size-mismatch errors
       become a ``ValueError`` naming the keys. If loading fails at any point, the module's
       previous parameters and buffers (and the sizes derived from them) are restored.

    Args:
        module: The module to load into.
        state_dict: The state dict.
        strict: As in ``nn.Module.load_state_dict``.
        assign: As in ``nn.Module.load_state_dict``.

    Returns:
        ``nn.Module.load_state_dict``'s named tuple of missing and unexpected keys.

    Raises:
        TypeError: If ``state_dict`` is not a mapping of tensors.
        ValueError: If an entry is invalid or does not fit the module (the message names it).
    """
    if not isinstance(state_dict, Mapping):
        raise TypeError(
            f"state_dict must be a mapping of names to tensors, got {type(state_dict).__name__}"
        )
    for key, value in state_dict.items():
        if not isinstance(key, str):
            raise TypeError(f"state_dict keys must be strings, got {key!r}")
        if not isinstance(value, torch.Tensor) and not key.endswith("_extra_state"):
            raise TypeError(
                f"state_dict[{key!r}] must be a torch.Tensor, got {type(value).__name__}"
            )
    for prefix, sub in reversed(list(module.named_modules())):  # innermost first
        check = getattr(sub, "_check_state", None)
        if callable(check):
            check(state_dict, prefix + "." if prefix else "")
    backup = {key: value.detach().clone() for key, value in module.state_dict().items()}
    try:
        return nn.Module.load_state_dict(module, state_dict, strict=strict, assign=assign)
    except Exception as err:
        with _restoring():
            nn.Module.load_state_dict(module, backup, strict=False)
        if isinstance(err, RuntimeError):
            message = str(err).replace("\n\t", " ").replace("\n", " ")
            raise ValueError(
                f"state_dict does not fit this {type(module).__name__}: {message}"
            ) from None
        raise


def check_overflow(name: str, values: torch.Tensor, per: int = 1) -> torch.Tensor:
    """Raise ``ValueError`` if values computed from finite ``name`` overflowed (inf or NaN).

    Args:
        name: The input the values were computed from (named in the message).
        values: The computed values, ``(..., per)`` or any shape.
        per: Number of values per input point (for the index in the message).

    Returns:
        ``values`` itself.

    Raises:
        ValueError: If any value is not finite.
    """
    if all_finite(values):
        return values
    bad = ~torch.isfinite(values)
    if bool(bad.any()):
        first = int(bad.reshape(-1).nonzero()[0]) // max(per, 1)
        hint = (
            "rescale the states"
            if values.dtype == torch.float64
            else (f"pass {name} in float64 or rescale the states")
        )
        raise ValueError(
            f"{name} is too far from the model for {values.dtype}: the result overflows "
            f"(first at point {first} of the flattened batch); {hint}"
        )
    return values


class ValidatedModule(nn.Module):
    """``nn.Module`` whose ``load_state_dict`` is :func:`load_state_dict_safely`.

    Subclasses validate their own entries in ``_check_state(state_dict, prefix)`` (also when a
    parent that is not a ``ValidatedModule`` loads them), may resize data-dependent buffers to
    the incoming tensors in ``_prepare_load`` and recompute derived state in ``_after_load``.
    """

    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Validate this module's entries of ``state_dict`` (``ValueError`` naming the key)."""

    def _prepare_load(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Resize buffers whose shape depends on the fitted data to the incoming tensors."""

    def _after_load(self) -> None:
        """Recompute the state derived from the loaded parameters and buffers."""

    def _load_from_state_dict(
        self,
        state_dict: dict[str, Any],
        prefix: str,
        local_metadata: dict[str, Any],
        strict: bool,
        missing_keys: list[str],
        unexpected_keys: list[str],
        error_msgs: list[str],
    ) -> None:
        if validating():
            self._check_state(state_dict, prefix)
        self._prepare_load(state_dict, prefix)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        self._after_load()

    def load_state_dict(
        self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
    ) -> Any:
        """Validate, then load, a state dict; on failure the module is left unchanged.

        Args:
            state_dict: Names to tensors, as from ``state_dict()``.
            strict: Require exactly this module's keys.
            assign: Assign the tensors instead of copying into the existing ones.

        Returns:
            The named tuple of missing and unexpected keys.

        Raises:
            TypeError: If ``state_dict`` is not a mapping of tensors.
            ValueError: If an entry is invalid or does not fit (the message names the key).
        """
        return load_state_dict_safely(self, state_dict, strict=strict, assign=assign)


def check_index(name: str, index: object, n_comp: int) -> int:
    """Validate a ``(K,)`` mode or member index; return the number of groups (``max + 1``).

    Args:
        name: The argument's name, used in the error messages.
        index: The index tensor, expected ``(K,)`` of an integer dtype.
        n_comp: The number of components ``K``.

    Returns:
        The number of groups, ``max(index) + 1`` (``0`` when ``K = 0``).

    Raises:
        TypeError: If ``index`` is not a tensor or not of an integer dtype.
        ValueError: If ``index`` is not ``(K,)``, holds a negative value, or
            its values are not contiguous from 0.
    """
    check_tensor(name, index)
    assert isinstance(index, torch.Tensor)
    if index.is_floating_point() or index.is_complex() or index.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer tensor, got dtype {index.dtype}")
    if index.shape != (n_comp,):
        raise ValueError(f"{name} must have shape (K,) = ({n_comp},), got {tuple(index.shape)}")
    if n_comp == 0:
        return 0
    if bool((index < 0).any()):
        raise ValueError(f"{name} must hold non-negative integers, got minimum {int(index.min())}")
    count = int(index.max()) + 1
    if count > n_comp:
        raise ValueError(
            f"{name} values must be contiguous from 0 (at most K - 1 = {n_comp - 1}), "
            f"got maximum {count - 1}"
        )
    present = torch.bincount(index.long(), minlength=count) > 0
    if not bool(present.all()):
        missing = (~present).nonzero().flatten().tolist()
        raise ValueError(f"{name} values must be contiguous from 0; missing {missing}")
    return count


def check_loaded_tensor(
    state_dict: Mapping[str, object],
    key: str,
    *,
    shape: tuple[int, ...] | None = None,
    kind: Literal["float", "int", "bool"] = "float",
    finite: bool = True,
) -> torch.Tensor | None:
    """Validate one entry of a state dict (if present) and return it.

    Args:
        state_dict: The state dict.
        key: The full key.
        shape: The expected shape, or ``None`` for any.
        kind: The expected kind of dtype.
        finite: Whether a floating entry must be finite.

    Returns:
        The tensor, or ``None`` if ``key`` is absent.

    Raises:
        TypeError: If the entry is not a tensor of the expected kind.
        ValueError: If it has the wrong shape or non-finite entries.
    """
    value = state_dict.get(key)
    if value is None:
        return None
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"state_dict[{key!r}] must be a torch.Tensor, got {type(value).__name__}")
    ok = {
        "float": value.is_floating_point(),
        "int": not value.is_floating_point()
        and not value.is_complex()
        and value.dtype != torch.bool,
        "bool": value.dtype == torch.bool,
    }[kind]
    if not ok:
        raise TypeError(f"state_dict[{key!r}] must be a {kind} tensor, got dtype {value.dtype}")
    if shape is not None and tuple(value.shape) != shape:
        raise ValueError(f"state_dict[{key!r}] must have shape {shape}, got {tuple(value.shape)}")
    if finite and kind == "float":
        check_finite(f"state_dict[{key!r}]", value)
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
    flat, pad, padded, identity = _padded_layout(index, n_groups)  # (G L,), (G, L)
    shape = (*values.shape[:-1], *pad.shape)
    if identity:  # contiguous groups of one size: a view, no copy
        return logsumexp(values.reshape(shape), dim=-1)
    gathered = values.index_select(-1, flat).reshape(shape)  # (..., G, L), a fresh tensor
    if padded:
        grad = torch.is_grad_enabled() and gathered.requires_grad
        fill = gathered.masked_fill if grad else gathered.masked_fill_
        gathered = fill(pad, float("-inf"))
    return logsumexp(gathered, dim=-1, overwrite=True)


# Layouts of recently used groupings. Each entry keeps a reference to its index tensor, so no
# other tensor can reuse that memory while the entry lives; with the version counter (bumped by
# in-place writes), shape, stride and device the key identifies the index's contents.
_LAYOUTS: dict[tuple[object, ...], tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool, bool]] = {}


def _padded_layout(
    index: torch.Tensor, n_groups: int
) -> tuple[torch.Tensor, torch.Tensor, bool, bool]:
    """The gather layout of a grouping (cached).

    Returns:
        The flat gather index ``(G L,)``, the padding mask ``(G, L)``, whether there is
        padding, and whether the gather is the identity (sorted groups of one size).
    """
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
        return hit[1], hit[2], hit[3], hit[4]
    padded = _padded_index(index, n_groups)  # (G, L), K marks padding
    pad = padded == index.shape[0]
    flat = torch.where(pad, 0, padded).reshape(-1)
    any_pad = bool(pad.any())
    identity = not any_pad and bool((flat == torch.arange(flat.shape[0], device=flat.device)).all())
    if len(_LAYOUTS) >= 32:
        _LAYOUTS.pop(next(iter(_LAYOUTS)))
    _LAYOUTS[key] = (index, flat, pad, any_pad, identity)
    return flat, pad, any_pad, identity


def logsumexp(values: torch.Tensor, dim: int, *, overwrite: bool = False) -> torch.Tensor:
    """``torch.logsumexp`` that is 2-3x faster on large CPU tensors, with the same result.

    Terms more than 80 (float32) or 700 (float64) below the maximum are clamped there before
    the exponential: they change the sum by less than ``1e-34`` (resp. ``1e-304``) relative to
    the maximum's term, and the clamp keeps the exponential out of its slow subnormal range.
    Without autograd the intermediate is updated in place, which avoids large temporaries.

    Args:
        values: Tensor of any shape; ``-inf`` entries are allowed.
        dim: Dimension to reduce.
        overwrite: Without autograd, use ``values`` itself as the intermediate (a temporary
            of the caller's: a fresh large allocation costs more than the pass itself).

    Returns:
        ``log Σ exp(values)`` over ``dim`` (``-inf`` where every entry is ``-inf``).
    """
    peak = values.amax(dim, keepdim=True).detach()
    finite = torch.isfinite(peak)
    shift = torch.where(finite, peak, torch.zeros_like(peak))
    floor = -80.0 if torch.finfo(values.dtype).bits <= 32 else -700.0
    if torch.is_grad_enabled() and values.requires_grad:
        terms = (values - shift).clamp(min=floor).exp()
    elif overwrite:
        terms = values.sub_(shift).clamp_(min=floor).exp_()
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
