"""Recursive mode (style) belief over the ensemble's modes (Sec. 5, eq. 13), in log space.

The latent task mode evolves as a Markov chain with a row-stochastic transition matrix ``T``
(``T[i, j] = P(next mode j | current mode i)``) and the per-mode cost-to-go functions act as the
observation model, ``p(x | s) ∝ exp(-J_s(x))``. :class:`ModeBeliefFilter` keeps the log-belief
``log s`` ``(..., S)`` and implements the forward (filtering) recursion of eq. (13); it also
learns ``T`` from demonstrations by Baum–Welch EM or by the gradient of the marginal likelihood,
which the paper leaves open ("T can be estimated by counting the occurrences of mode
transition").
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple, Protocol

import torch
from torch import nn

from torch_eioc._validation import (
    ValidatedModule,
    check_bool,
    check_float,
    check_int,
    check_loaded_tensor,
    float_data,
    result_dtype,
    segment_logsumexp,
)
from torch_eioc.dynamics import PassiveDynamics, log_partition
from torch_eioc.ensemble import CostToGoEnsemble

__all__ = [
    "ModeBeliefFilter",
    "ModeCostModel",
    "TransitionFitReport",
    "filter_update",
    "mode_log_partition",
    "transition_mode_costs",
]

_TRANSITION_NAMES = ("uniform", "identity", "sticky")


def _log_tiny(dtype: torch.dtype) -> float:
    """Log of the smallest positive normal number of ``dtype``: the stand-in for ``log 0``."""
    return math.log(torch.finfo(dtype).tiny)


class ModeCostModel(Protocol):
    """Anything that scores states under each mode, e.g. the cost-to-go ensemble.

    Attributes:
        n_modes: The number of modes ``S``.
    """

    @property
    def n_modes(self) -> int:
        """The number of modes ``S``."""
        ...

    def mode_costs(self, x: torch.Tensor) -> torch.Tensor:
        """Per-mode cost-to-go ``J_s(x)``.

        Args:
            x: States ``(..., D)``.

        Returns:
            Costs ``(..., S)``.
        """
        ...


class TransitionFitReport(NamedTuple):
    """Result of :meth:`ModeBeliefFilter.fit_transition`.

    Attributes:
        log_likelihood: Total log marginal likelihood of all sequences ``(iterations + 1,)``,
            before the first and after every EM update (non-decreasing when
            ``pseudocount == 0``).
        objective: The quantity EM increases monotonically ``(iterations + 1,)``: the log
            likelihood plus the log Dirichlet prior ``pseudocount * Σ_ij log T_ij``.
        iterations: The number of EM updates performed.
        converged: Whether the objective improvement fell below the tolerance.
        transition: The fitted row-stochastic transition matrix ``(S, S)``.
    """

    log_likelihood: torch.Tensor
    objective: torch.Tensor
    iterations: int
    converged: bool
    transition: torch.Tensor


def _validate_transition(transition: torch.Tensor) -> torch.Tensor:
    """Check that ``transition`` is a square, non-negative, row-stochastic matrix."""
    if not isinstance(transition, torch.Tensor) or not transition.is_floating_point():
        raise TypeError(
            f"transition must be a floating-point torch.Tensor, got {type(transition).__name__}"
        )
    if transition.ndim != 2 or transition.shape[0] != transition.shape[1]:
        raise ValueError(
            f"transition must be a square matrix (S, S), got shape {tuple(transition.shape)}"
        )
    if not bool(torch.isfinite(transition).all()) or bool((transition < 0).any()):
        raise ValueError(f"transition must be finite and non-negative, got {transition.tolist()}")
    sums = transition.sum(-1)
    tol = 1e-5 if transition.dtype == torch.float64 else 1e-4
    if bool(((sums - 1).abs() > tol).any()):
        raise ValueError(
            f"transition must be row-stochastic (each row summing to 1), got row sums "
            f"{sums.tolist()}"
        )
    return transition


def _validate_prior(prior: torch.Tensor, n_modes: int) -> torch.Tensor:
    """Check that ``prior`` is a probability vector ``(S,)``."""
    if not isinstance(prior, torch.Tensor) or not prior.is_floating_point():
        raise TypeError(f"prior must be a floating-point torch.Tensor, got {type(prior).__name__}")
    if prior.shape != (n_modes,):
        raise ValueError(f"prior must have shape ({n_modes},), got {tuple(prior.shape)}")
    if not bool(torch.isfinite(prior).all()) or bool((prior < 0).any()):
        raise ValueError(f"prior must be finite and non-negative, got {prior.tolist()}")
    total = float(prior.sum())
    tol = 1e-5 if prior.dtype == torch.float64 else 1e-4
    if abs(total - 1.0) > tol:
        raise ValueError(f"prior must sum to 1, got sum {total}")
    return prior


def _safe_log(p: torch.Tensor) -> torch.Tensor:
    """``log p`` with zeros mapped to the log of the dtype's tiny number (finite)."""
    return p.log().clamp_min(_log_tiny(p.dtype))


def _predict(log_belief: torch.Tensor, log_transition: torch.Tensor) -> torch.Tensor:
    """Markov prediction ``log (sᵀ T)_j = logsumexp_i(log s_i + log T_ij)``.

    Maps ``(..., S)`` and ``(S, S)`` to ``(..., S)``.
    """
    return torch.logsumexp(log_belief.unsqueeze(-1) + log_transition, dim=-2)


def _log_disagreement(centred: torch.Tensor, tempering: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log β, log(1 − β))`` of the disagreement weight ``β = 1 − exp(−Δ / τ)``, ``(..., 1)``.

    ``Δ = max_s J_s − min_s J_s`` is the spread of the modes' costs at the state (``+inf`` when a
    mode is ruled out, then ``β = 1``); ``centred`` are the costs minus their minimum, so
    ``Δ = max centred``. ``log(1 − β) = −Δ / τ`` exactly and ``log β = log(−expm1(−Δ / τ))``
    (``-inf`` where the modes agree exactly).
    """
    spread = centred.amax(dim=-1, keepdim=True)  # (..., 1), >= 0
    log_keep = -spread / tempering
    # β = 0 where the costs coincide (one mode, or equal costs): a constant -inf, whose
    # gradient is 0 (the double `where` keeps log(0)'s infinite derivative out of backward)
    agree = spread == 0
    safe = torch.where(agree, torch.ones_like(log_keep), log_keep)
    log_weight = torch.where(agree, -math.inf, torch.log(-torch.expm1(safe)))
    return log_weight, log_keep


def _logaddexp(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``log(exp a + exp b)``, with a finite (zero) gradient where both are ``-inf``."""
    both = (a == -math.inf) & (b == -math.inf)
    zero = torch.zeros_like(a)
    out = torch.logaddexp(torch.where(both, zero, a), torch.where(both, zero, b))
    return torch.where(both, a, out)


def _temper(
    log_belief: torch.Tensor, log_updated: torch.Tensor, centred: torch.Tensor, tempering: float
) -> torch.Tensor:
    """The tempered update ``(1 − β) s + β s⁺`` in log space, ``(..., S)`` (normalised).

    Args:
        log_belief: The belief before the update (normalised) ``(..., S)``.
        log_updated: The eq. (13) update ``s⁺`` (normalised) ``(..., S)``.
        centred: The centred costs of the observed state ``(..., S)``.
        tempering: ``τ > 0``.
    """
    log_weight, log_keep = _log_disagreement(centred, tempering)
    return _logaddexp(log_keep + log_belief, log_weight + log_updated)


def _posterior(
    log_pred: torch.Tensor,
    centred: torch.Tensor,
    tempering: float | None,
    log_before: torch.Tensor | None = None,
) -> torch.Tensor:
    """The correction of eq. (13), tempered when ``tempering`` is set, ``(..., S)``.

    ``s⁺ = softmax(log_pred - centred)``; with ``tempering = τ`` the tempered update
    ``(1 − β) s + β s⁺`` of the class docstring, with ``s`` the belief before the update,
    ``log_before`` (``log_pred`` when ``None``: a correction without a prediction).

    Args:
        log_pred: The predicted log-belief ``(..., S)``.
        centred: The centred evidence costs of the observation ``(..., S)``.
        tempering: ``τ > 0`` or ``None``.
        log_before: The belief before the prediction ``(..., S)``, or ``None``.
    """
    posterior = torch.log_softmax(log_pred - centred, dim=-1)
    if tempering is None:
        return posterior
    before = torch.log_softmax(log_pred if log_before is None else log_before, dim=-1)
    return _temper(before, posterior, centred, tempering)


def _forward(
    log_pred: torch.Tensor, log_transition: torch.Tensor, costs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scaled forward recursion (eq. 13 over a sequence), in log space.

    Args:
        log_pred: Predicted log-belief of the first observation ``(..., S)``.
        log_transition: ``log T`` ``(S, S)``.
        costs: Per-mode costs ``(..., L, S)`` (centred or not).

    Returns:
        Normalised filtered log-beliefs ``(..., L, S)`` and the per-step log normalisers
        ``log Σ_j pred_j exp(-J_j)`` ``(..., L)`` (their sum is the log marginal likelihood).
    """
    beliefs: list[torch.Tensor] = []
    norms: list[torch.Tensor] = []
    for t in range(costs.shape[-2]):
        if t > 0:
            log_pred = _predict(beliefs[-1], log_transition)
        joint = log_pred - costs[..., t, :]  # (..., S)
        norm = torch.logsumexp(joint, dim=-1, keepdim=True)  # (..., 1)
        beliefs.append(joint - norm)
        norms.append(norm.squeeze(-1))
    return torch.stack(beliefs, dim=-2), torch.stack(norms, dim=-1)


def _check_log_belief(
    log_belief: object, n_modes: int, dtype: torch.dtype, name: str = "log_belief"
) -> tuple[torch.Tensor, torch.dtype]:
    """Validate a log-belief argument ``(..., S)``: (it in ``dtype``, the result dtype).

    Entries must be finite or ``-inf`` (a zero probability), with a finite entry per state.
    """
    value, out = float_data(name, log_belief, dtype, finite=False)
    if value.ndim < 1 or value.shape[-1] != n_modes:
        raise ValueError(f"{name} must have shape (..., {n_modes}), got {tuple(value.shape)}")
    finite = torch.isfinite(value)
    ok = (finite | (value == -math.inf)).all() & finite.any(-1).all()  # one synchronisation
    if value.numel() and not bool(ok):
        raise ValueError(
            f"{name} must hold log-probabilities (finite or -inf, a finite entry per state), got "
            "NaN, +inf or an all -inf state"
        )
    return value, out


def _centred_costs(
    mode_costs: object, n_modes: int, min_ndim: int, expected: str, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.dtype]:
    """Validate mode costs ``(..., S)`` and shift them by their per-state minimum ``(..., 1)``.

    Each entry must be finite or ``+inf``, with at least one finite mode per state; that holds
    exactly when the minimum is finite (``amin`` propagates NaN and ``-inf``), so one reduction
    both validates and centres. The posterior is invariant to the shift; removing it keeps
    ``log s - J`` at the scale of the cost *differences*, so far-away states (every
    ``J ≈ 1e6``) lose no precision. The shift is taken in the wider of the input's and the
    module's dtype, so a float32 filter resolves cost differences of float64 costs ``J ≈ 1e12``.
    Returns the centred costs in ``dtype``, the shift (in the wider dtype) and the result dtype
    of the dtype rule.
    """
    floating = isinstance(mode_costs, torch.Tensor) and mode_costs.is_floating_point()
    raw, out = float_data("mode_costs", mode_costs, finite=False)
    out = out if floating else dtype  # integer costs: the module's dtype
    mode_costs = raw.to(torch.promote_types(raw.dtype, dtype))
    if mode_costs.ndim < min_ndim or mode_costs.shape[-1] != n_modes:
        raise ValueError(f"mode_costs must have shape {expected}, got {tuple(mode_costs.shape)}")
    shift = mode_costs.amin(dim=-1, keepdim=True)  # (..., 1)
    if not bool(torch.isfinite(shift).all()):
        raise ValueError(
            "mode_costs must be finite or +inf, with at least one finite mode per state; got "
            f"NaN, -inf or all-+inf costs at {int((~torch.isfinite(shift)).sum())} state(s)"
        )
    return (mode_costs - shift).to(dtype), shift, out


def filter_update(
    log_belief: torch.Tensor,
    mode_costs: torch.Tensor,
    log_transition: torch.Tensor | None,
    *,
    tempering: float | None,
) -> torch.Tensor:
    """The update of :meth:`ModeBeliefFilter.update` as a function of tensors (no checks).

    Args:
        log_belief: Normalised log-belief ``(..., S)``.
        mode_costs: Finite per-mode costs ``(..., S)``.
        log_transition: ``log T`` ``(S, S)`` for the prediction of eq. (13), or ``None`` for a
            correction only.
        tempering: ``τ`` of the tempered update, or ``None``.

    Returns:
        The normalised posterior log-belief ``(..., S)``.
    """
    centred = mode_costs - mode_costs.amin(dim=-1, keepdim=True)
    pred = log_belief if log_transition is None else _predict(log_belief, log_transition)
    return _posterior(pred, centred, tempering, log_belief)


def _check_model(ensemble: object, dynamics: object) -> CostToGoEnsemble:
    """Check an (ensemble, dynamics) pair of the transition evidence; the ensemble."""
    if not isinstance(ensemble, CostToGoEnsemble):
        raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
    if not isinstance(dynamics, PassiveDynamics):
        raise TypeError(f"dynamics must be a PassiveDynamics, got {type(dynamics).__name__}")
    return ensemble


def mode_log_partition(
    ensemble: CostToGoEnsemble, dynamics: PassiveDynamics, x: torch.Tensor
) -> torch.Tensor:
    """Per-mode log normaliser of the transition density, ``log Z_s(x)``.

    ``Z_s(x) = ∫ P0(x'|x) e^{-J_s(x')} dx' = Σ_{k ∈ s} (w_k / W_s) Z_k(x)`` with the
    components' ``Z_k(x) = N(f(x); μ_k, Σ0 + S_k)`` (eq. 7,
    :func:`~torch_eioc.dynamics.log_partition`) and ``J_s`` the mode cost of
    :meth:`~torch_eioc.ensemble.CostToGoEnsemble.mode_costs` (weights renormalised within the
    mode): the denominator of mode ``s``'s transition density
    ``p(x'|x, s) = P0(x'|x) e^{-J_s(x')} / Z_s(x)`` (eq. 3).

    Args:
        ensemble: The cost-to-go ensemble over ``D`` features with ``S`` modes.
        dynamics: Passive dynamics over the same ``D`` features, in the ensemble's dtype.
        x: States ``(..., D)``.

    Returns:
        ``log Z_s(x)`` ``(..., S)`` in ``x``'s floating dtype.

    Raises:
        TypeError: If ``ensemble`` or ``dynamics`` has the wrong type or dtype.
        ValueError: On mismatched dimensions or non-finite states.
    """
    comps = _check_model(ensemble, dynamics).components
    log_z = log_partition(ensemble, dynamics, x)  # (..., K), validated
    log_w = comps.log_weights().to(log_z.dtype)
    index, s = comps.mode_index, comps.n_modes
    return segment_logsumexp(log_w + log_z, index, s) - segment_logsumexp(log_w, index, s)


def transition_mode_costs(
    ensemble: CostToGoEnsemble,
    dynamics: PassiveDynamics,
    x: torch.Tensor,
    x_next: torch.Tensor,
) -> torch.Tensor:
    """Transition evidence of the modes: ``-log p(x'|x, s)`` up to a mode-independent term.

    With known passive dynamics ``P0(x'|x) = N(x'; f(x), Σ0)`` mode ``s``'s controlled
    transition density is eq. (3), ``p(x'|x, s) = P0(x'|x) e^{-J_s(x')} / Z_s(x)``, so

        ``-log p(x'|x, s) = J_s(x') + log Z_s(x) - log P0(x'|x)``;

    this returns ``J_s(x') + log Z_s(x)`` (the last term is the same for every mode and drops
    out of the belief). Used as the filter's evidence instead of ``J_s(x')`` (eq. 13),
    ``s⁺ ∝ (sᵀ T) ⊙ p(x'|x, ·)``, every mode's evidence is normalised per starting state:
    at a state far from a mode's demonstrations ``log Z_s(x)`` cancels the part of
    ``J_s(x')`` that any step from ``x`` pays, and only how well the mode predicts the step
    counts. In the MaxEnt limit ``Σ0 → ∞`` every ``Z_k(x)`` tends to the same value and the
    evidence to eq. (13)'s ``J_s(x')``.

    Args:
        ensemble: The cost-to-go ensemble over ``D`` features with ``S`` modes.
        dynamics: Passive dynamics over the same ``D`` features, in the ensemble's dtype.
        x: States ``(..., D)``.
        x_next: Next states ``(..., D)`` (same batch shape, or broadcastable to it).

    Returns:
        Costs ``(..., S)`` in the promoted floating dtype of ``x`` and ``x_next``.

    Raises:
        TypeError: If ``ensemble`` or ``dynamics`` has the wrong type or dtype.
        ValueError: On mismatched dimensions or non-finite states.
    """
    log_z = mode_log_partition(ensemble, dynamics, x)
    costs = ensemble.mode_costs(x_next)
    return costs + log_z


class ModeBeliefFilter(ValidatedModule):
    """Bayesian filter of the latent task mode (Sec. 5, eq. 13), in log space.

    The belief over the ``S`` modes evolves as ``s⁺ ∝ (sᵀ T) ⊙ exp(-J(x⁺))``: a Markov
    prediction with the row-stochastic transition ``T`` followed by a correction with the
    per-mode cost-to-go ``J_s`` of the new state. The paper writes the prediction ``T s`` (a
    column-stochastic convention); with our row-stochastic ``T[i, j] = P(j | i)`` it is ``sᵀ T``.
    Everything is kept in log space and normalised with ``log_softmax``, so the belief stays
    finite when all costs are huge (far-away states) or when some, not all, are ``+inf``.

    ``T`` is stored as row logits ``transition_logits (S, S)`` (an ``nn.Parameter`` when
    ``learnable``, else a buffer) and read through :meth:`log_transition` (row ``log_softmax``).
    Zero transition probabilities (the identity matrix, or zeros passed to :meth:`from_matrix`)
    are stored as the finite logit ``log(finfo(dtype).tiny)`` (about -87 in float32, -708 in
    float64) rather than ``-inf``, so logits, ``logsumexp`` and gradients stay finite; the
    resulting leak (below ``1.2e-38``) is far under any tolerance. A uniform ``T`` gives the
    instantaneous posterior ``softmax(-J(x_t))`` (the multi-mode behaviour-cloning baseline); the
    identity gives the Bayes posterior of a static mode, ``softmax(log prior - Σ_t J_t)``.

    Tempered evidence (``tempering=τ``, off by default). Where the modes' cost-to-go coincide
    (every mode converging on one goal, a shared segment) eq. (13) still applies the transition
    every step: the belief relaxes towards the transition's stationary distribution, and small
    cost differences (noise) decide the mode. With ``tempering=τ`` (in nats) each update is
    weighted by how much the modes disagree at the observed state,

        ``s⁺ = (1 − β) s + β · eq13(s)``,  ``β = 1 − exp(−Δ / τ)``,  ``Δ = max_s J_s − min_s J_s``:

    an observation where the modes' costs differ by ``Δ ≫ τ`` is the full eq. (13) update,
    one where they coincide (``Δ = 0``) leaves the belief unchanged (neither the evidence nor the
    transition moves it; a mode ruled out, ``J = +inf``, gives ``β = 1``). It applies to
    :meth:`step`, :meth:`correct` (with the prediction ``s`` itself), :meth:`filter` and the
    policies built on them; :meth:`log_marginal_likelihood` and :meth:`fit_transition` remain the
    exact hidden-Markov likelihood of eq. (13).

    Args:
        n_modes: The number of modes ``S``.
        transition: ``"uniform"``, ``"identity"``, ``"sticky"`` (diagonal ``stickiness``, the
            rest spread uniformly), or a row-stochastic matrix ``(S, S)``.
        stickiness: The diagonal of the ``"sticky"`` transition, in ``[0, 1]``.
        prior: Initial mode probabilities ``(S,)``; uniform when ``None``. Stored as the
            buffer ``prior_logits`` (log-probabilities).
        learnable: Whether ``transition_logits`` is an ``nn.Parameter`` (else a buffer).
        tempering: ``τ > 0`` of the tempered update (nats of cost spread at which an
            observation counts ``1 − 1/e ≈ 63%``), or ``None`` for eq. (13) as written.

    Raises:
        ValueError: If ``n_modes`` is not positive, ``transition`` is an unknown name or not a
            row-stochastic ``(S, S)`` matrix, ``stickiness`` is outside ``[0, 1]``, ``prior``
            is not a probability vector ``(S,)`` or ``tempering`` is not positive.
        TypeError: If ``transition`` or ``prior`` is not a floating tensor.
    """

    transition_logits: torch.Tensor
    prior_logits: torch.Tensor

    def __init__(
        self,
        n_modes: int,
        *,
        transition: torch.Tensor | str = "uniform",
        stickiness: float = 0.9,
        prior: torch.Tensor | None = None,
        learnable: bool = True,
        tempering: float | None = None,
    ) -> None:
        super().__init__()
        self.n_modes = check_int("n_modes", n_modes, 1)
        self.learnable = check_bool("learnable", learnable)
        self.tempering: float | None = (
            None
            if tempering is None
            else check_float("tempering", tempering, low=0.0, low_open=True)
        )
        stickiness = check_float("stickiness", stickiness, low=0.0, high=1.0)
        if isinstance(transition, str):
            dtype = prior.dtype if isinstance(prior, torch.Tensor) else torch.get_default_dtype()
            device = prior.device if isinstance(prior, torch.Tensor) else None
            if transition == "uniform":
                logits = torch.zeros(n_modes, n_modes, dtype=dtype, device=device)
            elif transition == "identity":
                eye = torch.eye(n_modes, dtype=torch.bool, device=device)
                logits = torch.full(
                    (n_modes, n_modes), _log_tiny(dtype), dtype=dtype, device=device
                ).masked_fill(eye, 0.0)
            elif transition == "sticky":
                if not 0.0 <= stickiness <= 1.0:
                    raise ValueError(f"stickiness must lie in [0, 1], got {stickiness}")
                off = (1.0 - stickiness) / (n_modes - 1) if n_modes > 1 else 0.0
                eye = torch.eye(n_modes, dtype=dtype, device=device)
                probs = eye * (stickiness if n_modes > 1 else 1.0) + (1 - eye) * off
                logits = _safe_log(probs)
            else:
                raise ValueError(
                    f"transition must be one of {_TRANSITION_NAMES} or an (S, S) tensor, "
                    f"got {transition!r}"
                )
        else:
            _validate_transition(transition)
            if transition.shape[0] != n_modes:
                raise ValueError(
                    f"transition must have shape ({n_modes}, {n_modes}), "
                    f"got {tuple(transition.shape)}"
                )
            logits = _safe_log(transition.detach().clone())
        if learnable:
            self.transition_logits = nn.Parameter(logits)
        else:
            self.register_buffer("transition_logits", logits)
        if prior is None:
            log_prior = torch.full((n_modes,), -math.log(n_modes), dtype=logits.dtype)
        else:
            log_prior = _safe_log(_validate_prior(prior, n_modes).detach().clone())
        self.register_buffer("prior_logits", log_prior.to(logits.device, logits.dtype))

    # ---- constructors --------------------------------------------------------------------------
    @classmethod
    def uniform(
        cls,
        n_modes: int,
        *,
        prior: torch.Tensor | None = None,
        learnable: bool = True,
        tempering: float | None = None,
    ) -> ModeBeliefFilter:
        """A filter with the uniform transition ``T_ij = 1/S`` (maximal responsiveness).

        Args:
            n_modes: The number of modes ``S``.
            prior: Initial mode probabilities ``(S,)``; uniform when ``None``.
            learnable: Whether the transition logits are a parameter.
            tempering: ``τ`` of the tempered update (see the class docstring) or ``None``.

        Returns:
            The filter.
        """
        return cls(
            n_modes, transition="uniform", prior=prior, learnable=learnable, tempering=tempering
        )

    @classmethod
    def identity(
        cls,
        n_modes: int,
        *,
        prior: torch.Tensor | None = None,
        learnable: bool = True,
        tempering: float | None = None,
    ) -> ModeBeliefFilter:
        """A filter with the identity transition: a static mode (maximal robustness).

        Off-diagonal probabilities are the dtype's tiny number (finite logits), see the class
        docstring.

        Args:
            n_modes: The number of modes ``S``.
            prior: Initial mode probabilities ``(S,)``; uniform when ``None``.
            learnable: Whether the transition logits are a parameter.
            tempering: ``τ`` of the tempered update (see the class docstring) or ``None``.

        Returns:
            The filter.
        """
        return cls(
            n_modes, transition="identity", prior=prior, learnable=learnable, tempering=tempering
        )

    @classmethod
    def sticky(
        cls,
        n_modes: int,
        stay: float = 0.9,
        *,
        prior: torch.Tensor | None = None,
        learnable: bool = True,
        tempering: float | None = None,
    ) -> ModeBeliefFilter:
        """A diagonally dominant transition: ``T_ii = stay``, ``T_ij = (1 - stay)/(S - 1)``.

        Args:
            n_modes: The number of modes ``S``.
            stay: The probability of keeping the current mode, in ``[0, 1]``.
            prior: Initial mode probabilities ``(S,)``; uniform when ``None``.
            learnable: Whether the transition logits are a parameter.
            tempering: ``τ`` of the tempered update (see the class docstring) or ``None``.

        Returns:
            The filter.

        Raises:
            ValueError: If ``stay`` is outside ``[0, 1]``.
        """
        return cls(
            n_modes,
            transition="sticky",
            stickiness=stay,
            prior=prior,
            learnable=learnable,
            tempering=tempering,
        )

    @classmethod
    def from_matrix(
        cls,
        transition: torch.Tensor,
        *,
        prior: torch.Tensor | None = None,
        learnable: bool = True,
        tempering: float | None = None,
    ) -> ModeBeliefFilter:
        """A filter with a given row-stochastic transition matrix.

        Args:
            transition: ``T`` ``(S, S)``, non-negative, rows summing to 1; zeros become the
                dtype's tiny number.
            prior: Initial mode probabilities ``(S,)``; uniform when ``None``.
            learnable: Whether the transition logits are a parameter.
            tempering: ``τ`` of the tempered update (see the class docstring) or ``None``.

        Returns:
            The filter, in the dtype and on the device of ``transition``.

        Raises:
            ValueError: If ``transition`` is not square, has negative or non-finite entries or
                rows not summing to 1 (the row sums are reported).
            TypeError: If ``transition`` is not a floating tensor.
        """
        _validate_transition(transition)
        return cls(
            transition.shape[0],
            transition=transition,
            prior=prior,
            learnable=learnable,
            tempering=tempering,
        )

    def extra_repr(self) -> str:
        """Summary shown by ``repr``."""
        return f"n_modes={self.n_modes}, learnable={self.learnable}, tempering={self.tempering}"

    # ---- model -----------------------------------------------------------------------------
    def log_transition(self) -> torch.Tensor:
        """Row-normalised log transition matrix ``log T`` ``(S, S)`` (``log_softmax`` of logits).

        Returns:
            ``log T`` ``(S, S)``; ``log T[i, j] = log P(next mode j | current mode i)``.
        """
        return torch.log_softmax(self.transition_logits, dim=-1)

    def transition_matrix(self) -> torch.Tensor:
        """The row-stochastic transition matrix ``T`` ``(S, S)``.

        Returns:
            ``T`` ``(S, S)``.
        """
        return self.log_transition().exp()

    def initial_log_belief(self, batch_shape: tuple[int, ...] | torch.Size = ()) -> torch.Tensor:
        """The prior log-belief, expanded to a batch.

        Args:
            batch_shape: Leading batch shape ``(...)``.

        Returns:
            ``log s_0`` ``(..., S)`` (a fresh tensor).
        """
        log_prior = torch.log_softmax(self.prior_logits, dim=-1)
        return log_prior.expand(*batch_shape, self.n_modes).clone()

    # ---- filtering (eq. 13) -----------------------------------------------------------------
    def predict(self, log_belief: torch.Tensor) -> torch.Tensor:
        """Markov prediction ``log (sᵀ T)`` of the next mode.

        Args:
            log_belief: Current log-belief ``(..., S)``.

        Returns:
            Predicted log-belief ``(..., S)`` (normalised when the input is).

        Raises:
            TypeError: If ``log_belief`` is not a real tensor.
            ValueError: If the last dimension of ``log_belief`` is not ``S`` or it holds NaN,
                ``+inf`` or an all ``-inf`` state.
        """
        value, out = _check_log_belief(log_belief, self.n_modes, self._dtype)
        return _predict(value, self.log_transition()).to(out)

    def correct(self, log_predicted: torch.Tensor, mode_costs: torch.Tensor) -> torch.Tensor:
        """Bayes correction with the cost-to-go evidence: ``log_softmax(log s - J)``.

        With ``tempering``: ``(1 − β) s + β softmax(log s − J)`` (see the class docstring).

        Args:
            log_predicted: Predicted log-belief ``(..., S)``.
            mode_costs: Per-mode costs ``J_s(x)`` ``(..., S)``, finite or ``+inf`` (not all).

        Returns:
            Normalised posterior log-belief ``(..., S)`` (batch shapes broadcast).

        Raises:
            TypeError: If an argument is not a real tensor.
            ValueError: If a last dimension is not ``S``, ``log_predicted`` holds NaN or
                ``+inf``, or the costs are NaN, ``-inf`` or all ``+inf`` for some state.
        """
        value, out = _check_log_belief(log_predicted, self.n_modes, self._dtype, "log_predicted")
        return self._correct(value, out, mode_costs)

    @property
    def _dtype(self) -> torch.dtype:
        return self.prior_logits.dtype

    def _correct(
        self,
        log_predicted: torch.Tensor,
        out: torch.dtype,
        mode_costs: object,
        log_before: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Correction of a validated prediction; ``log_before`` is the tempered update's ``s``."""
        centred, _, cost_out = _centred_costs(
            mode_costs, self.n_modes, 1, f"(..., {self.n_modes})", self._dtype
        )
        posterior = _posterior(log_predicted, centred, self.tempering, log_before)
        return posterior.to(result_dtype(out, cost_out))

    def step(self, log_belief: torch.Tensor, mode_costs: torch.Tensor) -> torch.Tensor:
        """One filter update after observing ``x⁺``.

        Implements eq. (13): ``log s⁺_j = logsumexp_i(log s_i + log T_ij) - J_j(x⁺)``,
        normalised with ``log_softmax``; with ``tempering`` the tempered update
        ``(1 − β) s + β s⁺`` of the class docstring.

        Args:
            log_belief: Current log-belief ``(..., S)``.
            mode_costs: Per-mode costs of the new state ``J_s(x⁺)`` ``(..., S)``, finite or
                ``+inf`` (not all).

        Returns:
            Updated, normalised log-belief ``(..., S)`` (batch shapes broadcast).

        Raises:
            TypeError: If an argument is not a real tensor.
            ValueError: If a last dimension is not ``S``, ``log_belief`` holds NaN or ``+inf``,
                or the costs are NaN, ``-inf`` or all ``+inf`` for some state.
        """
        value, out = _check_log_belief(log_belief, self.n_modes, self._dtype)
        return self._correct(_predict(value, self.log_transition()), out, mode_costs, value)

    def update(
        self, log_belief: torch.Tensor, mode_costs: torch.Tensor, *, predict: bool = True
    ) -> torch.Tensor:
        """:meth:`step` (``predict=True``) or :meth:`correct` of inputs the caller has checked.

        For a control loop that validated its inputs once: ``log_belief`` is a normalised
        log-belief ``(..., S)`` and ``mode_costs`` ``(..., S)`` are finite, both in the
        module's dtype. Nothing is checked and nothing synchronises (a fixed graph for
        ``torch.compile``); the values are those of :meth:`step` / :meth:`correct`.

        Args:
            log_belief: The current log-belief (``predict=True``) or the predicted one
                ``(..., S)``.
            mode_costs: Finite per-mode costs ``J_s(x⁺)`` ``(..., S)``.
            predict: Apply the Markov prediction first (:meth:`step`); ``False`` corrects
                ``log_belief`` directly (:meth:`correct`, e.g. the prior at the first step).

        Returns:
            The normalised posterior log-belief ``(..., S)``.
        """
        log_t = self.log_transition() if predict else None
        return filter_update(log_belief, mode_costs, log_t, tempering=self.tempering)

    def forward(self, log_belief: torch.Tensor, mode_costs: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`step` (eq. 13).

        Args:
            log_belief: Current log-belief ``(..., S)``.
            mode_costs: Per-mode costs of the new state ``(..., S)``.

        Returns:
            Updated, normalised log-belief ``(..., S)``.

        Raises:
            ValueError: See :meth:`step`.
        """
        return self.step(log_belief, mode_costs)

    def _prepare(
        self, mode_costs: object, log_belief0: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None, torch.dtype]:
        """Validated inputs of a sequence (see :meth:`filter`).

        Returns the centred costs ``(..., L, S)``, their shift ``(..., L, 1)``, the predicted
        log-belief of the first observation ``(..., S)``, the validated ``log_belief0`` (or
        ``None``) and the result dtype.
        """
        centred, shift, out = _centred_costs(
            mode_costs, self.n_modes, 2, f"(..., L, {self.n_modes})", self._dtype
        )
        if log_belief0 is None:
            return centred, shift, self.initial_log_belief(), None, out
        value, out0 = _check_log_belief(log_belief0, self.n_modes, self._dtype, "log_belief0")
        log_pred = _predict(value, self.log_transition())
        return centred, shift, log_pred, value, result_dtype(out, out0)

    def _forward_pass(
        self, mode_costs: object, log_belief0: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Validated exact forward pass of eq. (13), never tempered.

        Returns the log-beliefs ``(..., L, S)`` and the log normalisers of the uncentred costs
        ``(..., L)`` (their sum is the log marginal likelihood).
        """
        centred, shift, log_pred, _, out = self._prepare(mode_costs, log_belief0)
        log_alpha, log_c = _forward(log_pred, self.log_transition(), centred)
        return log_alpha.to(out), (log_c - shift.squeeze(-1)).to(out)

    def _forward_tempered(
        self,
        log_pred: torch.Tensor,
        log_T: torch.Tensor,
        centred: torch.Tensor,
        log_belief0: torch.Tensor | None,
    ) -> torch.Tensor:
        """The tempered recursion over a sequence: log-beliefs ``(..., L, S)``."""
        assert self.tempering is not None
        before = log_pred if log_belief0 is None else log_belief0
        beliefs: list[torch.Tensor] = []
        for t in range(centred.shape[-2]):
            if t > 0:
                before = beliefs[-1]
                log_pred = _predict(before, log_T)
            beliefs.append(_posterior(log_pred, centred[..., t, :], self.tempering, before))
        return torch.stack(beliefs, dim=-2)

    def filter(
        self, mode_costs: torch.Tensor, log_belief0: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Run the filter (eq. 13) over a sequence of observations.

        Args:
            mode_costs: Per-mode costs ``J_s(x_t)`` of the observed states ``(..., L, S)``.
            log_belief0: The filtered log-belief ``(..., S)`` of the time step *before* the
                first observation; every observation is then preceded by a prediction, i.e.
                the result equals ``L`` calls of :meth:`step`. When ``None``, the prior is the
                predicted belief of the first observation (no transition applied before it),
                the hidden-Markov convention also used by :meth:`log_marginal_likelihood` and
                :meth:`fit_transition`.

        Returns:
            Normalised log-beliefs after each observation ``(..., L, S)`` (of the tempered
            update when ``tempering`` is set).

        Raises:
            ValueError: If a last dimension is not ``S``, ``mode_costs`` has no time axis, or
                the costs are NaN, ``-inf`` or all ``+inf`` for some state.
        """
        if self.tempering is None:
            return self._forward_pass(mode_costs, log_belief0)[0]
        centred, _, log_pred, value0, out = self._prepare(mode_costs, log_belief0)
        return self._forward_tempered(log_pred, self.log_transition(), centred, value0).to(out)

    def filter_states(
        self,
        ensemble: ModeCostModel,
        states: torch.Tensor,
        log_belief0: torch.Tensor | None = None,
        *,
        dynamics: PassiveDynamics | None = None,
    ) -> torch.Tensor:
        """Filter a state sequence, scoring it with ``ensemble.mode_costs``.

        With ``dynamics`` the evidence of every state after the first is the transition
        likelihood of the step that reached it, :func:`transition_mode_costs`
        ``J_s(x_t) + log Z_s(x_{t-1})``; the first state (no step observed) is scored by
        ``J_s(x_0)`` as in eq. (13) — the evidence of ``EIOCPolicy(evidence="transition")``.

        Args:
            ensemble: A model with ``n_modes == S`` and ``mode_costs(x (..., D)) -> (..., S)``
                (a :class:`~torch_eioc.ensemble.CostToGoEnsemble` with ``dynamics``).
            states: Observed states ``(..., L, D)``.
            log_belief0: As in :meth:`filter`, ``(..., S)`` or ``None``.
            dynamics: Passive dynamics over the ``D`` states for the transition evidence, or
                ``None`` for the state evidence of eq. (13).

        Returns:
            Normalised log-beliefs after each state ``(..., L, S)``.

        Raises:
            TypeError: If ``ensemble`` has no ``n_modes`` and ``mode_costs`` or ``states`` is
                not a real tensor (with ``dynamics``: if ``ensemble`` is not a
                ``CostToGoEnsemble`` or ``dynamics`` not a ``PassiveDynamics``).
            ValueError: If ``ensemble.n_modes`` differs from ``S``, ``states`` has no time axis
                or is not finite, or the costs are invalid (see :meth:`filter`).
        """
        if not callable(getattr(ensemble, "mode_costs", None)) or not isinstance(
            getattr(ensemble, "n_modes", None), int
        ):
            raise TypeError(
                "ensemble must have n_modes and mode_costs (e.g. a CostToGoEnsemble), got "
                f"{type(ensemble).__name__}"
            )
        if ensemble.n_modes != self.n_modes:
            raise ValueError(
                f"ensemble must have n_modes={self.n_modes}, got n_modes={ensemble.n_modes}"
            )
        float_data("states", states)
        if states.ndim < 2:
            raise ValueError(f"states must have shape (..., L, D), got {tuple(states.shape)}")
        costs = ensemble.mode_costs(states)
        if dynamics is not None:
            log_z = mode_log_partition(
                _check_model(ensemble, dynamics), dynamics, states[..., :-1, :]
            )
            costs = torch.cat([costs[..., :1, :], costs[..., 1:, :] + log_z.to(costs.dtype)], -2)
        return self.filter(costs, log_belief0)

    def log_marginal_likelihood(self, mode_costs: torch.Tensor) -> torch.Tensor:
        """Log marginal likelihood of sequences by the forward algorithm (differentiable).

        With emissions ``log p(x_t | s) = -J_s(x_t)``, the mode chain started from the prior and
        moved by ``T`` between observations, returns
        ``log Σ_{s_0..s_{L-1}} p(s_0) Π_t T_{s_{t-1} s_t} Π_t exp(-J_{s_t}(x_t))``; its gradient
        w.r.t. ``transition_logits`` fits ``T`` by gradient ascent.

        Args:
            mode_costs: Per-mode costs ``(..., L, S)``.

        Returns:
            Log marginal likelihood per sequence ``(...)``.

        Raises:
            ValueError: If the last dimension is not ``S``, there is no time axis, or the costs
                are NaN, ``-inf`` or all ``+inf`` for some state.
        """
        return self._forward_pass(mode_costs, None)[1].sum(-1)

    # ---- learning T -------------------------------------------------------------------------
    def _e_step(
        self, costs: torch.Tensor, log_T: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward–backward on centred costs ``(N, L, S)``.

        Returns the summed log likelihood of the shifted costs ``()`` and the log expected
        transition counts ``(S, S)``.
        """
        L = costs.shape[-2]
        log_alpha, log_c = _forward(torch.log_softmax(self.prior_logits, dim=-1), log_T, costs)
        betas = [torch.zeros_like(costs[:, 0])]  # scaled backward messages, (N, S)
        for t in range(L - 2, -1, -1):
            msg = log_T + (betas[-1] - costs[:, t + 1]).unsqueeze(-2)  # (N, S, S)
            betas.append(torch.logsumexp(msg, dim=-1) - log_c[:, t + 1].unsqueeze(-1))
        log_beta = torch.stack(betas[::-1], dim=1)  # (N, L, S)
        log_xi = (
            log_alpha[:, :-1, :, None]
            + log_T
            + (log_beta[:, 1:] - costs[:, 1:]).unsqueeze(-2)
            - log_c[:, 1:, None, None]
        )  # (N, L-1, S, S), posterior of (s_t = i, s_{t+1} = j)
        return log_c.sum(), torch.logsumexp(log_xi.flatten(0, 1), dim=0)

    def fit_transition(
        self,
        mode_costs: torch.Tensor,
        *,
        iters: int = 50,
        tol: float = 1e-8,
        pseudocount: float = 0.0,
    ) -> TransitionFitReport:
        """Fit ``T`` to mode-cost sequences by Baum–Welch EM, in log space.

        The emissions ``log p(x_t | s) = -J_s(x_t)`` and the prior are fixed; only the transition
        matrix is re-estimated: the E-step runs the (scaled, log-space) forward–backward
        recursions batched over the sequences, the M-step sets
        ``T_ij ∝ pseudocount + Σ_{n,t} P(s_t = i, s_{t+1} = j | x^n)``. A positive
        ``pseudocount`` is a Dirichlet prior (MAP-EM); then ``objective`` rather than the bare
        log likelihood is monotone. Rows of never-visited modes keep their previous values.
        Iteration stops after ``iters`` updates or when the objective improves by at most
        ``tol * max(1, |objective|)``. The module's ``transition_logits`` are overwritten in
        place (under ``no_grad``) with the fitted ``log T``.

        Args:
            mode_costs: Per-mode costs of demonstrations ``(N, L, S)`` (or ``(..., L, S)``,
                flattened to sequences), ``L >= 2``.
            iters: Maximum number of EM updates (``>= 0``).
            tol: Relative convergence tolerance on the objective (``>= 0``).
            pseudocount: Dirichlet pseudocount added to every expected count (``>= 0``).

        Returns:
            A :class:`TransitionFitReport` with the log-likelihood history ``(iterations + 1,)``.

        Raises:
            ValueError: If ``mode_costs`` has the wrong shape or invalid values, or an option is
                out of range.
        """
        _centred_costs(mode_costs, self.n_modes, 2, f"(N, L, {self.n_modes})", self._dtype)
        if mode_costs.shape[-2] < 2:
            raise ValueError(
                f"mode_costs must have at least L=2 steps, got shape {tuple(mode_costs.shape)}"
            )
        check_int("iters", iters, 0)
        check_float("tol", tol, low=0.0)
        check_float("pseudocount", pseudocount, low=0.0)
        with torch.no_grad():
            costs = float_data("mode_costs", mode_costs, finite=False)[0].detach()
            costs = costs.to(self.transition_logits)  # module dtype/device
            costs = costs.reshape(-1, *costs.shape[-2:])  # (N, L, S)
            costs, shift, _ = _centred_costs(costs, self.n_modes, 2, "(N, L, S)", self._dtype)
            offset = shift.sum().to(costs.dtype)
            log_tiny = _log_tiny(costs.dtype)
            log_T = self.log_transition().clamp_min(log_tiny)

            def penalty(lt: torch.Tensor) -> torch.Tensor:
                return pseudocount * lt.sum() if pseudocount > 0 else lt.new_zeros(())

            lls: list[torch.Tensor] = []
            objs: list[torch.Tensor] = []
            converged = False
            n_updates = 0
            ll, log_counts = self._e_step(costs, log_T)
            lls.append(ll - offset)
            objs.append(lls[-1] + penalty(log_T))
            for _ in range(iters):
                if pseudocount > 0:
                    log_counts = torch.logaddexp(
                        log_counts, log_counts.new_full((), math.log(pseudocount))
                    )
                row = torch.logsumexp(log_counts, dim=-1, keepdim=True)  # (S, 1)
                new = torch.where(torch.isfinite(row), log_counts - row, log_T)
                log_T = torch.log_softmax(new.clamp_min(log_tiny), dim=-1)
                n_updates += 1
                ll, log_counts = self._e_step(costs, log_T)
                lls.append(ll - offset)
                objs.append(lls[-1] + penalty(log_T))
                gain = float(objs[-1] - objs[-2])
                if gain <= tol * max(1.0, abs(float(objs[-2]))):
                    converged = True
                    break
            self.transition_logits.copy_(log_T)
        return TransitionFitReport(
            log_likelihood=torch.stack(lls),
            objective=torch.stack(objs),
            iterations=n_updates,
            converged=converged,
            transition=log_T.exp(),
        )

    # ---- state dict -------------------------------------------------------------------------
    def _check_state(self, state_dict: Mapping[str, object], prefix: str) -> None:
        """Validate the entries of a state dict this filter will load (see ``load_state_dict``).

        Raises:
            TypeError: If an entry is not a floating tensor.
            ValueError: If ``transition_logits`` is not a finite ``(S, S)`` matrix or
                ``prior_logits`` is not ``(S,)`` log-probabilities (finite or ``-inf``, one
                finite); the message names the key.
        """
        s = self.n_modes
        check_loaded_tensor(state_dict, prefix + "transition_logits", shape=(s, s))
        prior = check_loaded_tensor(state_dict, prefix + "prior_logits", shape=(s,), finite=False)
        if prior is not None and (
            bool(torch.isnan(prior).any())
            or bool((prior == math.inf).any())
            or not bool(torch.isfinite(prior).any())
        ):
            raise ValueError(
                f"state_dict[{prefix + 'prior_logits'!r}] must hold log-probabilities (finite or "
                "-inf, at least one finite)"
            )
