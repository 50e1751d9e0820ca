"""Phase-aligned demonstrations (section 3.1).

Demonstrations are trajectories ``x[0:T]`` with controls ``u[0:T-1]``. The phase index ``t`` is
not a time index: trajectories of different lengths are aligned by rescaling each one to the
phase interval ``[0, 1]`` and resampling it at ``T + 1`` common phases by linear interpolation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import torch

from torch_eioc._validation import check_float, check_int, check_tensor, float_data

__all__ = ["Demonstrations", "align_to_phase"]


def align_to_phase(
    episodes: Sequence[torch.Tensor], n_points: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resample ragged episodes at ``n_points`` common phases by linear interpolation.

    Episode ``i`` of length ``L_i`` is placed on the phase grid ``j / (L_i - 1)``; the output is
    its piecewise-linear interpolant at ``t / (n_points - 1)``, ``t = 0..n_points-1``. The first
    and last frames are kept exactly; an episode already of length ``n_points`` is unchanged.

    Args:
        episodes: Sequence of ``N`` tensors of shapes ``(L_i, D)`` with ``L_i >= 2``.
        n_points: Number of output phases (``T + 1``), at least 2.

    Returns:
        ``(aligned, phase)`` of shapes ``(N, n_points, D)`` and ``(n_points,)``.

    Raises:
        TypeError: If ``episodes`` is not a sequence of real tensors or ``n_points`` not an int.
        ValueError: On an empty sequence, episodes shorter than 2 frames or not finite,
            mismatched feature dimensions or ``n_points < 2``.
    """
    if isinstance(episodes, torch.Tensor | str) or not isinstance(episodes, Sequence):
        raise TypeError(
            f"episodes must be a sequence (e.g. a list) of (L, D) tensors, got "
            f"{type(episodes).__name__}"
        )
    if len(episodes) == 0:
        raise ValueError("episodes must hold at least one episode, got none")
    check_int("n_points", n_points, 2)
    converted = [float_data(f"episodes[{i}]", ep)[0] for i, ep in enumerate(episodes)]
    dtype = converted[0].dtype
    for ep in converted[1:]:
        dtype = torch.promote_types(dtype, ep.dtype)
    episodes = [ep.to(dtype) for ep in converted]
    for i, ep in enumerate(episodes):
        if ep.dim() != 2 or ep.shape[0] < 2:
            raise ValueError(
                f"episodes[{i}] must have shape (L, D) with L >= 2, got {tuple(ep.shape)}"
            )
        if ep.shape[1] != episodes[0].shape[1]:
            raise ValueError(
                f"episodes[{i}] has feature dimension {ep.shape[1]}, "
                f"expected {episodes[0].shape[1]} like episodes[0]"
            )
    ref = episodes[0]
    lengths = torch.tensor([ep.shape[0] for ep in episodes], device=ref.device)  # (N,)
    padded = torch.nn.utils.rnn.pad_sequence(list(episodes), batch_first=True)  # (N, Lmax, D)
    phase = torch.linspace(0.0, 1.0, n_points, dtype=ref.dtype, device=ref.device)  # (P,)
    pos = phase[None, :] * (lengths[:, None] - 1).to(ref.dtype)  # (N, P)
    lo = pos.floor().long().clamp(max=(lengths[:, None] - 2).clamp(min=0))  # (N, P)
    frac = (pos - lo.to(ref.dtype)).unsqueeze(-1)  # (N, P, 1)
    index = lo.unsqueeze(-1).expand(-1, -1, ref.shape[1])
    left = padded.gather(1, index)
    right = padded.gather(1, index + 1)
    return left + frac * (right - left), phase


@dataclass(frozen=True)
class Demonstrations:
    """A set of ``N`` phase-aligned demonstrations.

    Attributes:
        states: ``(N, T+1, D)`` state (feature) trajectories ``x[0:T]``.
        actions: ``(N, T, Du)`` recorded controls ``u[0:T-1]``, or ``None``.
        phase: ``(T+1,)`` phase of every index in ``[0, 1]``; ``linspace(0, 1, T+1)`` if omitted.
        state_names: Names of the ``D`` state features, or ``None``.
        action_names: Names of the ``Du`` action features, or ``None``.
        fps: Recording frequency in Hz, or ``None`` when unknown.
        extras: Per-episode arrays, each of shape ``(N, ...)`` (e.g. task layouts).
        lengths: ``(N,)`` original episode lengths before alignment, or ``None``.
    """

    states: torch.Tensor
    actions: torch.Tensor | None = None
    phase: torch.Tensor | None = None
    state_names: tuple[str, ...] | None = None
    action_names: tuple[str, ...] | None = None
    fps: float | None = None
    extras: Mapping[str, torch.Tensor] = field(default_factory=dict)
    lengths: torch.Tensor | None = None

    def __post_init__(self) -> None:
        """Validate shapes, finiteness, ranges and names; promote integer data.

        Integer or boolean ``states`` / ``actions`` / ``phase`` are promoted to
        ``torch.get_default_dtype()`` (floating ones keep their dtype).

        Raises:
            TypeError: If a field has the wrong type (e.g. a complex or non-tensor ``states``).
            ValueError: On a wrong shape, a non-finite state or action, a ``phase`` outside
                ``[0, 1]`` or not non-decreasing, a non-positive ``fps``, or names of the wrong
                length.
        """
        from torch_eioc.features import check_phase

        states = float_data("states", self.states, finite=False)[0]
        if states.dim() != 3 or states.shape[0] < 1 or states.shape[1] < 2:
            raise ValueError(
                f"states must have shape (N, T+1, D) with N >= 1 and T+1 >= 2, "
                f"got {tuple(states.shape)}"
            )
        if states.shape[2] < 1:
            raise ValueError(f"states must have D >= 1 features, got {tuple(states.shape)}")
        float_data("states", states)
        object.__setattr__(self, "states", states)
        n, t1, dim = self.states.shape
        if self.actions is not None:
            actions = float_data("actions", self.actions, finite=False)[0]
            if actions.dim() != 3 or actions.shape[:2] != (n, t1 - 1):
                raise ValueError(
                    f"actions must have shape (N, T, Du) = ({n}, {t1 - 1}, Du), "
                    f"got {tuple(actions.shape)}"
                )
            float_data("actions", actions)
            object.__setattr__(self, "actions", actions)
        if self.phase is None:
            phase = torch.linspace(0.0, 1.0, t1, dtype=self.states.dtype, device=self.states.device)
            object.__setattr__(self, "phase", phase)
        else:
            check_tensor("phase", self.phase)
            if self.phase.shape != (t1,):
                raise ValueError(
                    f"phase must have shape (T+1,) = ({t1},), got {tuple(self.phase.shape)}"
                )
            phase = check_phase("phase", self.phase)
            if t1 > 1 and bool((phase[1:] < phase[:-1]).any()):
                raise ValueError("phase must be non-decreasing along the trajectory")
            object.__setattr__(self, "phase", phase)
        if self.state_names is not None:
            object.__setattr__(self, "state_names", tuple(self.state_names))
            if len(self.state_names) != dim:
                raise ValueError(
                    f"state_names must have D = {dim} names, got {len(self.state_names)}"
                )
        if self.action_names is not None:
            object.__setattr__(self, "action_names", tuple(self.action_names))
            du = None if self.actions is None else self.actions.shape[-1]
            if du is None or len(self.action_names) != du:
                raise ValueError(
                    f"action_names must have Du = {du} names, got {len(self.action_names)}"
                )
        if self.fps is not None:
            object.__setattr__(self, "fps", check_float("fps", self.fps, low=0, low_open=True))
        for key, value in self.extras.items():
            check_tensor(f"extras[{key!r}]", value)
            if value.dim() == 0 or value.shape[0] != n:
                raise ValueError(
                    f"extras[{key!r}] must have shape (N, ...) with N = {n}, "
                    f"got {tuple(value.shape)}"
                )
        object.__setattr__(self, "extras", dict(self.extras))
        if self.lengths is not None:
            check_tensor("lengths", self.lengths)
            if self.lengths.shape != (n,):
                raise ValueError(
                    f"lengths must have shape (N,) = ({n},), got {tuple(self.lengths.shape)}"
                )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_episodes(
        cls,
        states: Sequence[torch.Tensor],
        actions: Sequence[torch.Tensor] | None = None,
        *,
        horizon: int | None = None,
        state_names: Sequence[str] | None = None,
        action_names: Sequence[str] | None = None,
        fps: float | None = None,
        extras: Mapping[str, torch.Tensor] | None = None,
    ) -> Demonstrations:
        """Phase-align ragged episodes (section 3.1) into one set of demonstrations.

        Args:
            states: ``N`` state trajectories of shapes ``(L_i, D)``, ``L_i >= 2``.
            actions: ``N`` control sequences of shapes ``(L_i - 1, Du)`` (or ``(L_i, Du)``, in
                which case the last control is dropped), or ``None``.
            horizon: Number of transitions ``T`` of the aligned set; defaults to the longest
                episode's ``L_i - 1``. Equal-length episodes with ``horizon=None`` are stacked
                unchanged.
            state_names: See :class:`Demonstrations`.
            action_names: See :class:`Demonstrations`.
            fps: See :class:`Demonstrations`.
            extras: See :class:`Demonstrations`.

        Returns:
            The aligned demonstrations; ``lengths`` holds the original ``L_i``.

        Raises:
            ValueError: On empty input, short episodes or inconsistent shapes.
        """
        if isinstance(states, torch.Tensor | str) or not isinstance(states, Sequence):
            raise TypeError(
                f"states must be a sequence (e.g. a list) of (L, D) tensors, got "
                f"{type(states).__name__}"
            )
        if len(states) == 0:
            raise ValueError("states must hold at least one episode, got none")
        for i, ep in enumerate(states):
            check_tensor(f"states[{i}]", ep)
        if horizon is not None:
            check_int("horizon", horizon, 1)
        lengths = torch.tensor([s.shape[0] if s.dim() > 0 else 0 for s in states])
        n_points = int(lengths.max()) if horizon is None else int(horizon) + 1
        try:
            aligned, phase = align_to_phase(states, n_points)
        except (TypeError, ValueError) as err:  # name the argument as the caller wrote it
            raise type(err)(str(err).replace("episodes[", "states[")) from None
        aligned_actions = None
        if actions is not None:
            if len(actions) != len(states):
                raise ValueError(
                    f"actions must hold one sequence per episode ({len(states)}), "
                    f"got {len(actions)}"
                )
            trimmed = []
            for i, (a, s) in enumerate(zip(actions, states, strict=True)):
                check_tensor(f"actions[{i}]", a)
                if a.dim() != 2 or a.shape[0] not in (s.shape[0] - 1, s.shape[0]):
                    raise ValueError(
                        f"actions[{i}] must have shape (L-1, Du) or (L, Du) with L = "
                        f"{s.shape[0]}, got {tuple(a.shape)}"
                    )
                trimmed.append(a[: s.shape[0] - 1])
            if any(a.shape[0] < 2 for a in trimmed):
                # One control per episode: nothing to interpolate, repeat it.
                trimmed = [a.expand(2, -1) if a.shape[0] == 1 else a for a in trimmed]
            aligned_actions, _ = align_to_phase(trimmed, n_points - 1)
        return cls(
            states=aligned,
            actions=aligned_actions,
            phase=phase,
            state_names=None if state_names is None else tuple(state_names),
            action_names=None if action_names is None else tuple(action_names),
            fps=fps,
            extras={} if extras is None else dict(extras),
            lengths=lengths.to(aligned.device),
        )

    # ------------------------------------------------------------------ views
    @property
    def n_trajectories(self) -> int:
        """Number of demonstrations ``N``."""
        return int(self.states.shape[0])

    @property
    def horizon(self) -> int:
        """Number of transitions ``T`` per demonstration."""
        return int(self.states.shape[1]) - 1

    @property
    def state_dim(self) -> int:
        """State dimension ``D``."""
        return int(self.states.shape[2])

    def state_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """All transitions ``(x_t, x_{t+1})`` flattened over demonstrations and phases.

        Returns:
            ``(x, x_next)``, both of shape ``(N * T, D)``, ordered demonstration-major.
        """
        dim = self.state_dim
        return (
            self.states[:, :-1].reshape(-1, dim),
            self.states[:, 1:].reshape(-1, dim),
        )

    def subset(self, index: torch.Tensor | Sequence[int] | slice) -> Demonstrations:
        """Demonstrations selected by an index over the first axis.

        Args:
            index: Long/bool tensor, list of ints or slice over ``N``.

        Returns:
            A new :class:`Demonstrations` with the selected episodes.
        """
        idx = index if isinstance(index, slice | torch.Tensor) else torch.as_tensor(index)
        return replace(
            self,
            states=self.states[idx],
            actions=None if self.actions is None else self.actions[idx],
            extras={k: v[idx] for k, v in self.extras.items()},
            lengths=None if self.lengths is None else self.lengths[idx],
        )

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Demonstrations:
        """Copy to a device and/or floating dtype (extras keep their dtype, move device).

        Args:
            device: Target device.
            dtype: Target floating dtype for ``states``, ``actions`` and ``phase``.

        Returns:
            The converted demonstrations.
        """
        assert self.phase is not None  # set in __post_init__

        def conv(t: torch.Tensor) -> torch.Tensor:
            return t.to(device=device, dtype=dtype)

        return replace(
            self,
            states=conv(self.states),
            actions=None if self.actions is None else conv(self.actions),
            phase=conv(self.phase),
            extras={k: v.to(device=device) for k, v in self.extras.items()},
            lengths=None if self.lengths is None else self.lengths.to(device=device),
        )
