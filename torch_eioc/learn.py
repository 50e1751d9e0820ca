"""The EnsembleIOC learner: Algorithm 2 (tree initialisation, EM) and fine-tuning by gradients.

Algorithm 2, as implemented here:

1. **Modes.** A random-subspace forest (Algorithm 1) over whole trajectories — a trajectory's
   features are its states at every phase, and the entropy of a node is the sum over phases of
   per-phase Gaussian entropies — partitions the demonstrations. With ``n_modes`` given, the
   random-trees-embedding affinity (the fraction of trees in which two trajectories share a
   leaf) is clustered spectrally into that many modes; with ``n_modes=None`` every leaf of every
   trajectory tree is a mode (the paper's ``D_m``, possibly overlapping); ``n_modes=1`` skips
   the trajectory level.
2. **Local models.** Per mode, ``M_x`` random-subspace trees over the next states of the mode's
   state pairs (optionally with the phase feature) give leaves. Every leaf of every tree gets a
   MaxEnt fit — weighted mean and covariance plus ``reg·I``, applied once — in one batched,
   sparse computation, and the weight ``|leaf| / (M_x Σ_s |D_s|)`` (eq. 10's
   ``card(D_k) / (card(D) M)``; for one mode it is ``|leaf| / (|D| M_x)``).
3. **EM refinement (eq. 12)** *from that initialisation* (it never re-initialises). Each ensemble
   member — one tree of one mode — is a mixture over its leaves, fitted to the pairs of its mode.
   With passive dynamics the exact likelihood of eq. (3) with the member's cost ``-log Σ_k w_k
   e^{-J_k}`` is a mixture of experts, ``Σ_k π_k(x) P_k(x'|x)`` with gates ``π_k(x) ∝ w_k N(f(x);
   μ_k, Σ0 + S_k)`` and experts ``P_k`` of eq. (7). The membership of eq. (12) including the gates
   is the posterior ``I_k ∝ π_k(x) P_k(x'|x) ∝ w_k e^{-J_k(x')}`` (the passive term cancels),
   normalised within the member. Because the gates depend on ``x``, the M-step has no closed form:
   the weighted MaxEnt fit the paper uses (means, covariances + ``reg·I`` **and** weights) is the
   *proposal*, and the step is a *generalised* EM step — it is accepted for a member only if that
   member's exact log-likelihood does not decrease; otherwise, if that likelihood increases along
   the step at ``α = 0`` (its directional derivative is positive), the step is halved towards the
   old parameters (convex combinations of means, covariances and weights) up to ``max_backtracks``
   times, and the member keeps its old parameters if no step is accepted (at once if the derivative
   is not positive: a step that is not an ascent direction is not searched). The mean exact
   log-likelihood is therefore non-decreasing. A member that keeps its old parameters is *frozen*:
   its proposal depends only on its own responsibilities, which it keeps, so every later iteration
   would propose and reject the same step; it is not evaluated again (the fit is the one that
   re-evaluates it, and its halvings still count in ``FitReport.backtracks``). Without dynamics (the
   MaxEnt, "MEIOC", variant) the proposal is the exact GMM EM step and is always accepted. EM stops
   when the mean log-likelihood improves by less than ``tol``. *Implementation*: no ``(P, K)`` cost
   or log-partition matrix is formed. The components sit in a padded slot table, member ``m`` in
   column ``m``, so that every per-pair quantity is a ``(rows, L, M)`` block reduced over the ``L``
   slots of each member; the exact log-likelihoods of the trial steps (only of the members still
   pending) run in row chunks of a few MiB on the quadratic features of the points, formed once, and
   the same pass writes the E-step of the trial parameters (the next iteration's responsibilities:
   no separate E-step pass); the derivatives along the step come from the posterior-weighted feature
   sums and the derivatives of the quadratic forms. The only ``(P, L M)`` tensors are the
   responsibilities (current and trial), buffers kept for all iterations, over the columns of the
   members not frozen (compacted when members freeze); the passive pair weights live in the trial
   buffer until the evaluation of the trial steps overwrites it. The result equals the dense
   computation up to rounding (see ``tests/test_em_reference.py``).
**Estimators** (:attr:`EIOCConfig.estimator`). ``"maxent"`` is the weighted Gaussian fit above.
``"passive_weighted"`` (the default when ``fit`` is given dynamics) is the original study's
estimator: the leaf fits and every M-step weight each pair by its passive likelihood,
``a_nk ∝ r_nk p0(x'_n | x_n)``, **normalised over the pairs of the component** (not over
components, where ``p0`` would cancel), so pairs the passive dynamics explain dominate and pairs
they cannot (saturated controls) hardly count (:func:`passive_pair_weights`; tempered to
``p0^τ`` where a component's effective sample size would drop below ``min_leaf``). It departs
from the original in the mixture weights: they are the leaves' passive mass within the member,
``Σ_{n∈k} p0_n / Σ_{n∈m} p0_n`` (the maximiser of the ``p0``-weighted likelihood; the original
keeps ``|leaf| / |D|``), times the member's share of eq. (10). Neither is in the paper's text,
which fits eq. (7) "by an iterative optimization" started from the MaxEnt fit: that is
``"exact"`` — the passive-weighted fit (and its EM), then L-BFGS on the exact eq. (7)
likelihood of every member, monotone per member. On the pendulum the exact likelihood and the
cost map disagree (the demonstrations come from a deterministic, saturating policy, not from
``P0 e^{-J}``): ``"exact"`` raises the likelihood and lowers the map's correlation (see the
README), so ``"passive_weighted"`` is the default.

4. **Fine-tuning by gradients** (:meth:`EnsembleIOC.finetune`): Adam on the raw parameters of
   the ensemble, on the exact negative log-likelihood of the whole ensemble or on any
   differentiable loss (e.g. action error through a policy head).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch

from torch_eioc._math import LOG_2PI as _LOG_2PI
from torch_eioc._validation import (
    Spec,
    check_finite,
    check_float,
    check_int,
    check_tensor,
    segment_logsumexp,
    validate_fields,
)
from torch_eioc.cluster import spectral_clustering
from torch_eioc.cost import (
    QuadraticCostToGo,
    quadratic_form_weights,
    shrink_covariance,
    weighted_moments,
)
from torch_eioc.data import Demonstrations
from torch_eioc.dynamics import (
    PassiveDynamics,
    log_partition,
    maxent_log_likelihood,
    transition_log_likelihood,
)
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.features import append_phase, phase_augmented_dynamics
from torch_eioc.partition import RandomSubspaceForest

__all__ = [
    "ESTIMATORS",
    "EIOCConfig",
    "EnsembleIOC",
    "FinetuneReport",
    "FitReport",
    "passive_pair_weights",
]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
#: Entries of the float64 ``(rows, L M)`` block one chunk of the EM evaluations computes at a
#: time: small enough (4 MiB) for the allocator to reuse it rather than map fresh pages.
_CHUNK_ELEMS = 2**19
#: ``log2 e`` and ``ln 2``: the chunked evaluations exponentiate in base 2 (``exp2`` is about
#: twice as fast as ``exp`` on CPU); their logits are in bits, ``x / ln 2``.
_LOG2E = 1.0 / math.log(2.0)
_LN2 = math.log(2.0)
#: The local-model estimators of :attr:`EIOCConfig.estimator`.
ESTIMATORS = ("maxent", "passive_weighted", "exact")


@dataclass(frozen=True)
class EIOCConfig:
    """Hyper-parameters of :class:`EnsembleIOC` (Algorithm 2).

    Attributes:
        n_modes: Number of modes; ``1`` skips trajectory clustering, ``None`` takes every leaf
            of every trajectory tree as a mode.
        trajectory_trees: Trajectory-level trees ``M_ζ``.
        trajectory_candidates: Candidate tests per trajectory-level node ``N_ζ``.
        trajectory_min_leaf: Minimum trajectories per trajectory-level leaf.
        trajectory_max_depth: Maximum depth of the trajectory trees.
        state_trees: State-level trees per mode ``M_x`` (the ensemble members).
        n_candidates: Candidate tests per state-level node ``N_x``.
        min_leaf: Minimum state pairs per leaf ``N_D^min``.
        max_depth: Maximum depth of the state-level trees.
        reg: Ridge added to every covariance (positive).
        em_iters: Maximum EM iterations (0: tree initialisation only).
        tol: EM stops when the mean log-likelihood improves by less than this.
        max_backtracks: Step halvings of the generalised EM step (only of members whose
            likelihood increases along the step).
        estimator: How the local models are estimated from their pairs (see the module docs):
            ``"maxent"`` (the weighted Gaussian fit; with dynamics, EM steps are accepted by the
            exact likelihood), ``"passive_weighted"`` (every pair weighted by its passive
            likelihood ``p0(x'|x)``, normalised over the pairs of each component — the original
            study's estimator) or ``"exact"`` (``"passive_weighted"``, then a maximisation of
            the exact eq. (7) likelihood of every member). ``None`` picks
            ``"passive_weighted"`` when ``fit`` is given dynamics and ``"maxent"`` otherwise.
        passive_ess: Minimum effective sample size of a component under the passive weights,
            as a fraction of its (soft) pair count, capped at ``min_leaf`` pairs; weights are
            tempered (``p0^τ``, ``τ ∈ [0, 1]`` per component) until it is met. ``0`` never
            tempers.
        exact_steps: L-BFGS iterations of the ``"exact"`` M-step.
        phase_feature: Append the phase to the state (finite-horizon tasks).
        phase_noise: Passive noise variance of the phase when ``phase_feature``.
        scale_floor: Floor of the covariance Cholesky diagonal (see ``QuadraticCostToGo``).
        shrinkage: Shrinkage ``α ∈ [0, 1]`` of every (block of every) MaxEnt covariance towards
            its mean variance before ``reg`` (see ``QuadraticCostToGo.from_moments``), in the
            tree fits and every EM step; for few demonstrations per mode.
        blocks: Sizes of consecutive blocks of the (phase-augmented) state; every covariance
            and precision is block-diagonal over them through the tree fits, EM, the exact
            M-step and fine-tuning (e.g. ``(3,) * F + (1,)`` for the task-parameterised
            features of eq. 15 with a phase). ``None``: full covariances.
        split_dims: State dimensions (of the phase-augmented state) the state-level trees may
            test; the local models still fit all dimensions. E.g. ``(D,)``, the phase alone,
            partitions every mode into phase intervals that pool all its demonstrations (the
            time-varying parameters of eq. 15). ``None``: every dimension.
        seed: Seed of every random choice.
        device: Device of the fit (``None``: the demonstrations' device).
        dtype: ``"float32"``, ``"float64"`` or ``None`` (the demonstrations' floating dtype:
            float64 demonstrations give a float64 ensemble).
        progress: Show a ``tqdm`` bar over EM iterations.
    """

    n_modes: int | None = 1
    trajectory_trees: int = 50
    trajectory_candidates: int = 5
    trajectory_min_leaf: int = 3
    trajectory_max_depth: int = 4
    state_trees: int = 10
    n_candidates: int = 5
    min_leaf: int = 5
    max_depth: int = 3
    reg: float = 1e-3
    em_iters: int = 5
    tol: float = 1e-6
    max_backtracks: int = 5
    estimator: str | None = None
    passive_ess: float = 1.0
    exact_steps: int = 50
    phase_feature: bool = False
    phase_noise: float = 1e-6
    scale_floor: float = 1e-6
    blocks: tuple[int, ...] | None = None
    split_dims: tuple[int, ...] | None = None
    shrinkage: float = 0.0
    seed: int = 0
    device: str | None = None
    dtype: str | None = None
    progress: bool = False

    def __post_init__(self) -> None:
        """Validate every field against :data:`CONFIG_SPECS`; the message names the bad one.

        Raises:
            TypeError: On a field of the wrong type (``state_trees=2.5``, ``"2"``,
                ``phase_feature="false"``).
            ValueError: On a field out of range.
        """
        validate_fields(self, CONFIG_SPECS)
        for name in ("blocks", "split_dims"):  # stored as tuples (hashable, frozen)
            if getattr(self, name) is not None:
                object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.device is not None:
            try:
                torch.device(self.device)
            except RuntimeError as err:
                raise ValueError(f"device must name a torch device, got {self.device!r}") from err

    @property
    def torch_dtype(self) -> torch.dtype | None:
        """The ``torch.dtype`` named by :attr:`dtype` (``None``: the demonstrations')."""
        return None if self.dtype is None else _DTYPES[self.dtype]


#: Validation table of :class:`EIOCConfig`: one row per field (type, range, choices).
CONFIG_SPECS: dict[str, Spec] = {
    "n_modes": Spec("int", low=1, optional=True),
    "trajectory_trees": Spec("int", low=1),
    "trajectory_candidates": Spec("int", low=1),
    "trajectory_min_leaf": Spec("int", low=1),
    "trajectory_max_depth": Spec("int", low=0, high=20),
    "state_trees": Spec("int", low=1),
    "n_candidates": Spec("int", low=1),
    "min_leaf": Spec("int", low=1),
    "max_depth": Spec("int", low=0, high=20),
    "reg": Spec("float", low=0, low_open=True),
    "em_iters": Spec("int", low=0),
    "tol": Spec("float", low=0),
    "max_backtracks": Spec("int", low=0),
    "estimator": Spec("choice", choices=ESTIMATORS, optional=True),
    "passive_ess": Spec("float", low=0, high=1),
    "exact_steps": Spec("int", low=0),
    "phase_feature": Spec("bool"),
    "phase_noise": Spec("float", low=0, low_open=True),
    "scale_floor": Spec("float", low=0, low_open=True),
    "shrinkage": Spec("float", low=0, high=1),
    "blocks": Spec("ints", low=1, optional=True),
    "split_dims": Spec("ints", low=0, optional=True),
    "seed": Spec("int", low=0),
    "device": Spec("str", optional=True),
    "dtype": Spec("choice", choices=tuple(_DTYPES), optional=True),
    "progress": Spec("bool"),
}


@dataclass
class FitReport:
    """What :meth:`EnsembleIOC.fit` did.

    Attributes:
        log_likelihood: Mean exact (or MaxEnt, without dynamics) log-likelihood per state pair
            after the initialisation and after every EM iteration.
        n_iter: EM iterations run.
        converged: Whether EM stopped on ``tol`` (rather than ``em_iters``).
        backtracks: Per EM iteration, the number of members whose step was halved at least once
            (full step rejected, likelihood increasing along it; with ``max_backtracks = 0``,
            every member whose full step was rejected); a member frozen after its halvings
            failed counts in every later iteration too (its step would be halved again).
        components_per_mode: Number of local models of every mode.
        mode_membership: ``(N, S)`` bool, which modes each demonstration belongs to.
        timings: Seconds spent in ``"modes"``, ``"trees"``, ``"init"``, ``"em"``, ``"total"``.
        trajectory_forest: The trajectory-level forest (``None`` if ``n_modes == 1``).
        state_forests: The state-level forest of every mode.
        dynamics: The dynamics the likelihood used (phase-augmented if ``phase_feature``).
        estimator: The estimator used (see :attr:`EIOCConfig.estimator`).
        effective_sample_size: ``(K,)`` effective number of pairs of every component under the
            final passive weights (its pair count, or soft count, for ``"maxent"``).
        passive_temperature: ``(K,)`` exponent ``τ`` of the final passive weights ``p0^τ``
            (``1`` untempered; zeros for ``"maxent"``).
    """

    log_likelihood: list[float]
    n_iter: int
    converged: bool
    backtracks: list[int]
    components_per_mode: list[int]
    mode_membership: torch.Tensor
    timings: dict[str, float]
    trajectory_forest: RandomSubspaceForest | None
    state_forests: list[RandomSubspaceForest]
    dynamics: PassiveDynamics | None
    estimator: str = "maxent"
    effective_sample_size: torch.Tensor | None = None
    passive_temperature: torch.Tensor | None = None


@dataclass
class FinetuneReport:
    """What :meth:`EnsembleIOC.finetune` did.

    Attributes:
        loss: Loss before every step and after the last one (``steps + 1`` values).
        steps: Gradient steps taken.
        seconds: Wall time.
    """

    loss: list[float] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0


def _progress(iterable: range, enabled: bool, desc: str) -> Iterator[int]:
    if enabled:
        try:
            from tqdm.auto import tqdm
        except ImportError:  # pragma: no cover - tqdm is optional
            return iter(iterable)
        return iter(tqdm(iterable, desc=desc, leave=False))
    return iter(iterable)


class _LogPairWeights:
    """``log a_nk = log r_nk + τ_k log p0_n`` over the stored entries of a membership matrix.

    Dense memberships hold the logs in bits (``log2``, exponentiated by ``exp2``), entries in
    nats; :meth:`weights` is the same in both.

    Dense memberships are held transposed, ``(K, P)`` (the weights come back as ``(P, K)``
    views); sparse ones as entries ``(row, col, value)``. :meth:`restrict` gives the same object
    over a subset of columns, so that the bisection of :func:`passive_pair_weights` touches only
    the components it tempers (for entries, :attr:`entries` are the ones kept).
    """

    entries: torch.Tensor
    _buf: torch.Tensor | None = None  # the dense weights' buffer of :meth:`ess`

    def __init__(self, log_p0: torch.Tensor, membership: torch.Tensor) -> None:
        self.n_comp = int(membership.shape[1])
        self.shape = membership.shape
        self.dense = membership.layout == torch.strided
        if self.dense:
            # held transposed, (K, P): the per-component reductions run along memory (on CPU
            # ~10x faster than over the rows of a (P, K) block with few columns)
            r = membership.T.clamp_min(0).contiguous()  # (K, P)
            self.ess0 = _ess(r.sum(1), r.square().sum(1))  # ESS at τ = 0 (scale-free)
            # dense: in bits, for exp2 (see _LOG2E)
            self.log_r = r.log2_()  # -inf off the component
            self.log_p0 = (log_p0 * _LOG2E)[None, :]  # (1, P)
        else:
            coo = (
                membership.coalesce()
                if membership.layout == torch.sparse_coo
                else membership.to_sparse(layout=torch.sparse_coo).coalesce()
            )
            self.indices = coo.indices()  # (2, E)
            self.col = self.indices[1]  # (E,)
            r = coo.values().clamp_min(0)  # (E,)
            zeros = torch.zeros(self.n_comp, dtype=r.dtype, device=r.device)
            first, second = zeros.index_add(0, self.col, r), zeros.index_add(0, self.col, r * r)
            self.ess0 = _ess(first, second)
            self.log_r = r.log()
            self.log_p0 = log_p0[self.indices[0]]  # (E,)

    @classmethod
    def one_hot(
        cls, log_p0: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, n_comp: int
    ) -> _LogPairWeights:
        """The weights of one-hot memberships (``r = 1`` on the entries ``(rows, cols)``).

        As ``_LogPairWeights(log_p0, sparse one-hot)`` without forming the sparse tensor: the
        entries need not be sorted and :attr:`indices` is not set.
        """
        pairs = object.__new__(cls)
        pairs.n_comp, pairs.dense = n_comp, False
        pairs.shape = torch.Size((log_p0.shape[0], n_comp))
        pairs.col = cols
        pairs.ess0 = torch.zeros(n_comp, dtype=log_p0.dtype, device=log_p0.device).index_add_(
            0, cols, torch.ones_like(cols, dtype=log_p0.dtype)
        )  # (Σ 1)² / Σ 1² = the count
        pairs.log_p0 = log_p0[rows]  # (E,)
        pairs.log_r = torch.zeros_like(pairs.log_p0)
        return pairs

    def untempered(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Sparse layout: the weights at ``τ = 1`` and the per-component maxima of ``log a``."""
        assert not self.dense
        log_a = self.log_r + self.log_p0  # (E,)
        top = torch.full((self.n_comp,), -torch.inf, dtype=log_a.dtype, device=log_a.device)
        top = top.scatter_reduce(0, self.col, log_a, "amax")
        shift = top.clamp_min(torch.finfo(log_a.dtype).min)[self.col]
        return _exp_flushed(log_a.sub_(shift)), top

    def remap(self, cols: torch.Tensor) -> torch.Tensor:
        """``(K,)`` new number of every component in ``cols`` (``-1`` for the others)."""
        remap = torch.full((self.n_comp,), -1, dtype=torch.long, device=cols.device)
        remap[cols] = torch.arange(cols.numel(), device=cols.device)
        return remap

    def restrict(self, cols: torch.Tensor) -> _LogPairWeights:
        """The same weights over the components ``cols`` (renumbered ``0..len(cols)-1``)."""
        sub = object.__new__(_LogPairWeights)
        sub.n_comp, sub.dense = int(cols.numel()), self.dense
        if self.dense:
            sub.log_r, sub.log_p0 = self.log_r[cols], self.log_p0
        else:
            remap = self.remap(cols)
            col = remap[self.col]  # (E,) new number, -1 off the columns
            sub.entries = (col >= 0).nonzero().squeeze(-1)  # (E',) entries kept, in order
            sub.col = col[sub.entries]
            sub.log_r, sub.log_p0 = self.log_r[sub.entries], self.log_p0[sub.entries]
        return sub

    def weights(self, tau: torch.Tensor) -> torch.Tensor:
        """Weights ``a`` scaled to a maximum of one per component (layout of the entries)."""
        if self.dense:
            # one (K, P) allocation, updated in place (fresh large tensors cost a pass each)
            log_a = torch.addcmul(self.log_r, tau[:, None], self.log_p0)  # (K, P), bits
            top = log_a.amax(1, keepdim=True)
            shifted = log_a.sub_(top.clamp_min(torch.finfo(log_a.dtype).min))
            return _exp_flushed(shifted, base2=True).T
        else:
            log_a = self.log_r + tau[self.col] * self.log_p0  # (E,)
            top = torch.full((self.n_comp,), -torch.inf, dtype=log_a.dtype, device=log_a.device)
            top = top.scatter_reduce(0, self.col, log_a, "amax")[self.col]
        return _exp_flushed(log_a.sub_(top.clamp_min(torch.finfo(log_a.dtype).min)))

    def ess(self, tau: torch.Tensor) -> torch.Tensor:
        """Effective sample sizes ``(Σ_n a_nk)² / Σ_n a_nk²`` of shape ``(K,)``."""
        grad = torch.is_grad_enabled() and (self.log_r.requires_grad or self.log_p0.requires_grad)
        if not self.dense or grad:
            return self.ess_of(self.weights(tau))
        # the weights of :meth:`weights` in one (K, P) buffer reused by every call (the
        # bisection evaluates a dozen temperatures; fresh MiB-sized tensors cost page faults)
        if self._buf is None:
            self._buf = torch.empty_like(self.log_r)
        log_a = torch.addcmul(self.log_r, tau[:, None], self.log_p0, out=self._buf)  # bits
        top = log_a.amax(1, keepdim=True)
        a = _exp_flushed(log_a.sub_(top.clamp_min(torch.finfo(log_a.dtype).min)), base2=True)
        first = a.sum(1)
        return _ess(first, a.square_().sum(1))

    def ess_of(self, a: torch.Tensor) -> torch.Tensor:
        """Effective sample sizes ``(K,)`` of weights ``a`` in the layout of the entries."""
        if self.dense:
            first, second = a.sum(0), a.square().sum(0)
        else:
            zeros = torch.zeros(self.n_comp, dtype=a.dtype, device=a.device)
            first, second = zeros.index_add(0, self.col, a), zeros.index_add(0, self.col, a * a)
        return _ess(first, second)


def _exp_flushed(x: torch.Tensor, *, base2: bool = False) -> torch.Tensor:
    """``exp(x)`` (``2^x`` with ``base2``) in place, results below the smallest normal zeroed.

    The weights ``exp(log a - top)`` span hundreds of nats, and on CPU the exponential of an
    argument whose result is subnormal or zero is ~10x slower than a normal one; clamping the
    argument and zeroing afterwards changes no entry by more than ``2 finfo.tiny`` (``2e-38``
    in float32, on a scale where the largest weight is one).
    """
    floor = math.log(torch.finfo(x.dtype).tiny) + 0.5
    # clamped entries come out at e^floor (<= 2 tiny); one in-place pass zeroes them
    if base2:
        x = x.clamp_(min=floor * _LOG2E).exp2_()
    else:
        x = x.clamp_(min=floor).exp_()
    return torch.threshold_(x, 1.001 * math.exp(floor), 0.0)


def _ess(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """``(Σ a)² / Σ a²`` from the two sums (``0`` for an empty column)."""
    return first.square() / second.clamp_min(torch.finfo(first.dtype).tiny)


def passive_pair_weights(
    log_p0: torch.Tensor,
    membership: torch.Tensor,
    *,
    min_ess: float = 1.0,
    max_ess: float = float("inf"),
    iters: int = 12,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-pair weights ``a_nk ∝ r_nk p0(x'_n | x_n)^τ_k`` of the passive-weighted estimator.

    The original study re-estimates every local model with its pairs weighted by their passive
    likelihood, **normalised over the pairs of the component** (so ``p0`` survives as a data
    weight: pairs the passive dynamics explain count, pairs they cannot explain — saturated
    controls, say — hardly do). ``p0`` spans hundreds of nats, so the weights are formed in log
    space and scaled to a maximum of one per component. A component whose effective sample size
    ``ESS_k = (Σ_n a_nk)² / Σ_n a_nk²`` would fall below ``min(min_ess · ESS_k(τ=0), max_ess)``
    is tempered, ``p0^τ_k``, with the largest such ``τ_k ∈ [0, 1]`` found by bisection to
    ``2^-iters`` (from below, so the bound holds; ``τ = 0`` is the MaxEnt weighting ``r_nk``).

    Args:
        log_p0: ``log p0(x'_n | x_n)`` of shape ``(P,)``, finite.
        membership: Non-negative memberships ``r_nk`` of shape ``(P, K)``, dense or sparse COO
            (e.g. one-hot leaf memberships or EM responsibilities).
        min_ess: Required fraction of the untempered ESS, in ``[0, 1]`` (``0``: never temper).
        max_ess: Cap of the required ESS (e.g. ``min_leaf``), positive.
        iters: Bisection steps for tempered components (non-negative).

    Returns:
        ``(weights, ess, tau)``: weights in the layout of ``membership`` (the normalisation
        within a component is left to the moments), the effective sample sizes ``(K,)`` and the
        temperatures ``(K,)``, in the promoted floating dtype of ``log_p0`` and ``membership``
        (``torch.get_default_dtype()`` if neither is floating).

    Raises:
        ValueError: On mismatched shapes, non-finite ``log_p0`` or a bad ``min_ess``.
    """
    check_tensor("log_p0", log_p0)
    check_tensor("membership", membership)
    if log_p0.dim() != 1 or membership.dim() != 2 or membership.shape[0] != log_p0.shape[0]:
        raise ValueError(
            f"log_p0 must be (P,) and membership (P, K), got {tuple(log_p0.shape)} and "
            f"{tuple(membership.shape)}"
        )
    check_finite("log_p0", log_p0)
    if not 0.0 <= min_ess <= 1.0 or not max_ess > 0:
        raise ValueError(f"min_ess must be in [0, 1] and max_ess > 0, got {min_ess}, {max_ess}")
    # no module: computed in the promoted floating dtype of the two (README, "Dtypes")
    dtype = torch.promote_types(log_p0.dtype, membership.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    log_p0, membership = log_p0.to(dtype), membership.to(dtype)
    weights, ess, tau, _ = _passive_pair_weights(log_p0, membership, min_ess, max_ess, iters)
    if weights.layout == torch.strided:  # a dense block comes back flattenable (L-BFGS)
        weights = weights.contiguous()
    return weights, ess, tau


def _dense_untempered(
    log_p0: torch.Tensor, membership: torch.Tensor, out: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Untempered passive weights of a dense membership, in row chunks.

    The dense ``_LogPairWeights(...).weights(1)`` with its ESS and the ESS at ``τ = 0`` in
    two passes over one ``(P, K)`` result (no other ``(P, K)`` temporary): pass 1 stores
    ``log a = log r + log p0`` and the column maxima, pass 2 scales and exponentiates in place.

    Returns:
        ``(values, ess, ess0, top, first)``: weights ``exp(log a - top)`` ``(P, K)``, their
        ESS, the ESS of ``r``, the column maxima ``top`` of ``log a`` and ``Σ_n values``.
    """
    n, k = membership.shape
    values = torch.empty_like(membership) if out is None else out
    first0, second0 = membership.new_zeros(k), membership.new_zeros(k)
    top = membership.new_full((k,), -math.inf)
    step = max(64, _CHUNK_ELEMS // max(k, 1))
    chunks = [slice(i, i + step) for i in range(0, n, step)]
    for rows in chunks:
        block = values[rows]
        torch.clamp_min(membership[rows], 0, out=block)
        first0 += block.sum(0)
        second0 += block.square().sum(0)
        top = torch.maximum(top, block.log_().add_(log_p0[rows, None]).amax(0))
    shift = top.clamp_min(torch.finfo(top.dtype).min)
    first, second = membership.new_zeros(k), membership.new_zeros(k)
    for rows in chunks:
        block = _exp_flushed(values[rows].sub_(shift))
        first += block.sum(0)
        second += block.square().sum(0)
    return values, _ess(first, second), _ess(first0, second0), top, first


def _dense_untempered_shifted(
    log_p0: torch.Tensor, membership: torch.Tensor, shift: torch.Tensor, out: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_dense_untempered` in one pass, given per-component shifts (EM's E-step).

    ``a = r · exp(log p0 - shift)`` for a ``shift`` ``(K,)`` with ``log r_nk + log p0_n <=
    shift_k`` and ``log r_nk >= floor`` where ``r_nk > 0`` (the responsibilities' clamp); the
    shift differs from the column maxima ``top`` by a few nats at most, so the weights equal
    those of :func:`_dense_untempered` times ``exp(top - shift)`` per component (the moments,
    ESS and ``shift + log Σ_n a`` do not depend on it) and no ``log`` is taken.

    Returns:
        ``(values, ess, ess0, shift, first)`` as :func:`_dense_untempered` (``shift`` in place
        of ``top``).
    """
    n, k = membership.shape
    floor = math.log(torch.finfo(out.dtype).tiny) + 0.5  # that of _exp_flushed
    first0, second0 = membership.new_zeros(k), membership.new_zeros(k)
    first, second = membership.new_zeros(k), membership.new_zeros(k)
    step = max(64, _CHUNK_ELEMS // max(k, 1))
    # in bits, for exp2 (see _LOG2E)
    lp0_bits, shift_bits, floor_bits = log_p0 * _LOG2E, shift * _LOG2E, floor * _LOG2E
    for i in range(0, n, step):
        rows = slice(i, i + step)
        r = membership[rows]
        first0 += r.sum(0)
        second0 += r.square().sum(0)
        # log p0 - shift <= -log r <= -floor on the entries with r > 0
        block = torch.sub(lp0_bits[rows, None], shift_bits, out=out[rows])
        block.clamp_(floor_bits, -floor_bits).exp2_().mul_(r)
        torch.threshold_(block, 1.001 * math.exp(floor), 0.0)
        first += block.sum(0)
        second += block.square().sum(0)
    return out, _ess(first, second), _ess(first0, second0), shift, first


def _passive_pair_weights(
    log_p0: torch.Tensor,
    membership: torch.Tensor,
    min_ess: float,
    max_ess: float,
    iters: int,
    out: torch.Tensor | None = None,
    shift: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """:func:`passive_pair_weights` (validated input), with the untempered log passive mass.

    Args:
        log_p0: ``(P,)`` passive log-likelihoods.
        membership: ``(P, K)`` memberships, dense or sparse COO.
        min_ess: Required fraction of the untempered ESS.
        max_ess: Cap of the required ESS.
        iters: Bisection steps.
        out: ``(P, K)`` buffer for the dense weights (``None``: a new tensor).
        shift: ``(K,)`` upper bounds of ``log r + log p0`` per component, within a few nats
            (dense memberships with ``out``; see :func:`_dense_untempered_shifted`).

    Returns:
        ``(weights, ess, tau, log_mass)``; ``log_mass`` ``(K,)`` is ``log Σ_n r_nk p0_n``
        (dense memberships only, else ``None``).
    """
    ones = torch.ones(membership.shape[1], dtype=log_p0.dtype, device=log_p0.device)
    log_mass: torch.Tensor | None = None
    grad = torch.is_grad_enabled() and (membership.requires_grad or log_p0.requires_grad)
    if membership.layout == torch.strided and not grad:
        pairs: _LogPairWeights | None = None
        if shift is not None and out is not None:
            values, ess, ess0, top, first = _dense_untempered_shifted(
                log_p0, membership, shift, out
            )
        else:
            values, ess, ess0, top, first = _dense_untempered(log_p0, membership, out)
        log_mass = top + first.log()
    else:
        pairs = _LogPairWeights(log_p0, membership)
        ess0 = pairs.ess0
        values = pairs.weights(ones)  # the untempered weights, kept for the result
        ess = pairs.ess_of(values)
    tau, ess = _temper(pairs, log_p0, membership, values, ess, ess0, min_ess, max_ess, iters)
    if pairs is None or pairs.dense:
        return values, ess, tau, log_mass
    with torch.sparse.check_sparse_tensor_invariants(enable=False):  # type: ignore[no-untyped-call]
        # The entries are those of the coalesced input, so the checks are skipped explicitly.
        weights = torch.sparse_coo_tensor(pairs.indices, values, pairs.shape, is_coalesced=True)
    return weights, ess, tau, None


def _one_hot_pair_weights(
    pairs: _LogPairWeights, min_ess: float, max_ess: float, iters: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`passive_pair_weights` of one-hot memberships given by their entries.

    Args:
        pairs: :meth:`_LogPairWeights.one_hot` of the memberships.
        min_ess: Required fraction of the untempered ESS.
        max_ess: Cap of the required ESS.
        iters: Bisection steps.

    Returns:
        ``(weights (E,), ess (K,), tau (K,), log_mass (K,))`` with ``log_mass`` the untempered
        ``log Σ_{n ∈ k} p0_n``.
    """
    values, top = pairs.untempered()
    first = torch.zeros_like(top).index_add_(0, pairs.col, values)
    log_mass = top + first.log()
    ess = pairs.ess_of(values)
    tau, ess = _temper(pairs, None, None, values, ess, pairs.ess0, min_ess, max_ess, iters)
    return values, ess, tau, log_mass


def _temper(
    pairs: _LogPairWeights | None,
    log_p0: torch.Tensor | None,
    membership: torch.Tensor | None,
    values: torch.Tensor,
    ess: torch.Tensor,
    ess0: torch.Tensor,
    min_ess: float,
    max_ess: float,
    iters: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Temper the components whose ESS is below target, updating ``values`` in place.

    Args:
        pairs: The weights' entries, or ``None`` for dense weights (then ``log_p0`` and the
            dense ``membership`` give those of the tempered columns).
        log_p0: ``(P,)`` passive log-likelihoods (dense case).
        membership: ``(P, K)`` dense memberships (dense case).
        values: Untempered weights, in the layout of the entries (``(P, K)`` if dense).
        ess: ``(K,)`` their effective sample sizes.
        ess0: ``(K,)`` effective sample sizes at ``τ = 0``.
        min_ess: Required fraction of ``ess0``.
        max_ess: Cap of the required ESS.
        iters: Bisection steps.

    Returns:
        ``(tau, ess)`` of every component.
    """
    ones = torch.ones_like(ess)
    target = (min_ess * ess0).clamp_max(max_ess)  # (K,)
    tau = ones
    cols = (ess < target).nonzero().squeeze(-1)  # (K',) components to temper
    if cols.numel() > 0:
        if pairs is None:
            assert log_p0 is not None and membership is not None
            sub = _LogPairWeights(log_p0, membership[:, cols])
        else:
            sub = pairs.restrict(cols)
        sub_target = target[cols]
        lo, hi = torch.zeros_like(sub_target), torch.ones_like(sub_target)
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            ok = sub.ess(mid) >= sub_target
            lo, hi = torch.where(ok, mid, lo), torch.where(ok, hi, mid)
        tau = ones.index_copy(0, cols, lo)
        tempered = sub.weights(lo)  # weights are normalised per component: only these change
        ess = ess.index_copy(0, cols, sub.ess_of(tempered))
        if pairs is None or pairs.dense:
            values[:, cols] = tempered
        else:
            values[sub.entries] = tempered
    return tau, ess


def _entry_moments(
    x: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, values: torch.Tensor, n_comp: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``weighted_moments(x, W)`` of sparse weights ``W[rows, cols] = values`` (no sparse tensor).

    The entries are added into a dense ``(P, K)`` block (duplicates add up, any order), whose
    moments are one dense product: several times faster on CPU than a sparse product or a
    per-entry scatter of the statistics.

    Args:
        x: ``(P, D)`` data.
        rows: ``(E,)`` row of every entry.
        cols: ``(E,)`` component of every entry.
        values: ``(E,)`` non-negative weights.
        n_comp: Number of components ``K``.

    Returns:
        ``(total (K,), mean (K, D), cov (K, D, D))``; empty components get zeros.
    """
    dense = x.new_zeros(x.shape[0], n_comp)
    dense.view(-1).index_add_(0, rows * n_comp + cols, values.to(x.dtype))
    total, mean, cov = weighted_moments(x, dense, check=False)
    # the dense product leaves them transposed in memory: parameters must be contiguous
    return total.contiguous(), mean.contiguous(), cov.contiguous()


def _within_from_mass(
    log_mass: torch.Tensor, member_index: torch.Tensor, n_members: int
) -> torch.Tensor:
    """``(K,)`` weights ``mass_k / Σ_{k' ∈ m} mass_k'`` from log masses, floored at ``1e-30``."""
    log_norm = segment_logsumexp(log_mass, member_index, n_members)  # (M,)
    log_within = (log_mass - log_norm[member_index]).clamp_min(math.log(1e-30))
    return log_within.exp()


def _slot_floor(dtype: torch.dtype) -> float:
    """Clamp of the log-terms below the peak, in bits: 80 nats (float32) or 700 (float64)."""
    return (-80.0 if torch.finfo(dtype).bits <= 32 else -700.0) * _LOG2E


def _slot_logsumexp2(values: torch.Tensor) -> torch.Tensor:
    """``log2 Σ 2^v`` of ``(c, L, M)`` bits over the slots, in place, for finite peaks.

    ``torch_eioc._validation.logsumexp(values · ln 2, 1, overwrite=True) / ln 2`` (terms more
    than 80 nats, float32, or 700, float64, below the peak clamped there) without its guards
    for all-``-inf`` rows: every member has a component of finite weight, and a non-finite cost
    gives a non-finite member log-likelihood, which the callers reject or report.
    """
    peak = values.amax(1, keepdim=True)
    total = values.sub_(peak).clamp_(min=_slot_floor(values.dtype)).exp2_().sum(1)
    return total.log2_().add_(peak.squeeze(1))


def _quadratic_features(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre ``(D,)`` (the points' mean) and features ``[vec(c cᵀ), c, 1]`` ``(P, D² + D + 1)``.

    ``c = x - centre`` in float64 (or wider), as in :func:`apply_quadratic_form`, so that
    ``features @ [weights, bias].T`` evaluates the forms of ``quadratic_form_weights(...,
    centre=centre)`` in one product (no bias broadcast).
    """
    wide = torch.promote_types(points.dtype, torch.float64)
    centre = points.mean(0)
    xc = (points - centre).to(wide)
    dim = points.shape[-1]
    outer = (xc.unsqueeze(-1) * xc.unsqueeze(-2)).reshape(-1, dim * dim)
    return centre, torch.cat([outer, xc, xc.new_ones(xc.shape[0], 1)], dim=-1)


def _form_tangent(
    mean: torch.Tensor,
    prec: torch.Tensor,
    d_mean: torch.Tensor,
    d_cov: torch.Tensor,
    centre: torch.Tensor,
    scale: float,
    logdet: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Derivative of the forms of ``quadratic_form_weights`` along a step of the moments.

    The form ``scale (x - μ)ᵀ Λ (x - μ) + logdet · log det S`` (``Λ = S⁻¹``) in the features
    ``[vec(c cᵀ), c]`` of ``c = x - centre`` has weights ``scale [vec Λ, -2 Λ (μ - centre)]``
    and bias ``scale (μ - centre)ᵀ Λ (μ - centre) + logdet · log det S``; with ``dΛ = -Λ dS Λ``
    their derivatives along ``(dμ, dS)`` are linear in the step.

    Args:
        mean: ``(K, D)`` means.
        prec: ``(K, D, D)`` precisions ``Λ`` (of the covariance whose log-determinant counts).
        d_mean: ``(K, D)`` direction of the means.
        d_cov: ``(K, D, D)`` direction of the covariances (symmetric).
        centre: ``(D,)`` expansion point.
        scale: Factor of the squared distance.
        logdet: Factor of ``log det S`` in the bias.

    Returns:
        ``(d_weights (K, D² + D), d_bias (K,))`` in float64 (or wider).
    """
    wide = torch.promote_types(prec.dtype, torch.float64)
    prec = prec.to(wide)
    mc, dm, ds = (mean - centre).to(wide), d_mean.to(wide), d_cov.to(wide)
    d_prec = -(prec @ ds @ prec)  # (K, D, D)
    pm = (prec @ mc.unsqueeze(-1)).squeeze(-1)  # (K, D)
    d_pm = (d_prec @ mc.unsqueeze(-1)).squeeze(-1) + (prec @ dm.unsqueeze(-1)).squeeze(-1)
    dim = mean.shape[-1]
    d_weights = scale * torch.cat([d_prec.reshape(-1, dim * dim), -2.0 * d_pm], dim=-1)
    quad = (mc.unsqueeze(-2) @ d_prec @ mc.unsqueeze(-1)).reshape(-1)  # (K,)
    trace = (prec * ds).sum((-2, -1))  # tr(Λ dS), both symmetric
    d_bias = scale * (2.0 * (pm * dm).sum(-1) + quad) + logdet * trace
    return d_weights, d_bias


class _SlotLayout:
    """The components of every member in a padded ``(L, M)`` slot table (member ``m``: column m).

    Slot-major, a per-pair quantity of all components is a ``(P, L, M)`` tensor whose reduction
    over a member's components runs over the middle axis, vectorised over the members (several
    times faster on CPU than gathering every member's components into a contiguous last axis).

    A layout may hold only some of the members (:meth:`subset`): its columns are then the
    members :attr:`members`, and the methods of :class:`_EMState` take *column* numbers as
    member ids (``members[ids]`` are the global ones).

    Attributes:
        table: ``(L, M)`` component in every slot (``K`` marks padding).
        position: ``(K,)`` flat position ``l M + m`` of every component in the table (``0``
            for the components of members the layout does not hold).
        members: ``(M,)`` global member of every column.
    """

    def __init__(self, member_index: torch.Tensor, n_members: int) -> None:
        k = int(member_index.numel())
        order = torch.argsort(member_index, stable=True)  # (K,)
        counts = torch.bincount(member_index, minlength=n_members)  # (M,)
        starts = counts.cumsum(0) - counts
        member = member_index[order]
        slot = torch.arange(k, device=member_index.device) - starts[member]  # (K,)
        width = max(int(counts.max()), 1) if k > 0 else 1
        self.n_members, self.width, self.n_comp = n_members, width, k
        self.table = torch.full((width, n_members), k, dtype=torch.long, device=member_index.device)
        self.table[slot, member] = order
        self.position = torch.empty_like(order)
        self.position[order] = slot * n_members + member
        self.members = torch.arange(n_members, device=member_index.device)

    def subset(self, members: torch.Tensor) -> _SlotLayout:
        """The layout of the columns ``members`` ``(M',)`` of this layout (sorted) only.

        On the full layout the columns are the global member ids; on a subset they are that
        subset's columns (``self.members`` maps them back to global ids).

        The columns are those members in order, the width is kept; the components of the
        other members get position ``0`` (a valid column, whose values are not theirs).
        """
        sub = object.__new__(_SlotLayout)
        sub.width, sub.n_comp, sub.n_members = self.width, self.n_comp, int(members.numel())
        sub.members = self.members[members]
        sub.table = self.table[:, members]  # (L, M')
        slots = torch.arange(self.width, device=members.device)[:, None] * sub.n_members
        flat = (slots + torch.arange(sub.n_members, device=members.device)).reshape(-1)
        held = sub.table.reshape(-1) < self.n_comp
        sub.position = torch.zeros_like(self.position)
        sub.position[sub.table.reshape(-1)[held]] = flat[held]
        return sub

    def padded(
        self, values: torch.Tensor, fill: float, ids: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Per-slot copy ``(L M', ...)`` of per-component ``values`` ``(K, ...)``.

        Args:
            values: Per-component values, ``(K, ...)``.
            fill: Value of the padding slots.
            ids: Members to lay out (``M'`` columns); ``None``: all.

        Returns:
            The values of ``table[:, ids]`` flattened slot-major, ``fill`` on padding.
        """
        table = self.table if ids is None else self.table[:, ids]
        ext = torch.cat([values, values.new_full((1, *values.shape[1:]), fill)])
        return ext[table.reshape(-1)]


_Form = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
_Tangent = tuple[torch.Tensor, torch.Tensor]


def _merge_forms(
    take: torch.Tensor, new: tuple[_Form, _Form | None], old: tuple[_Form, _Form | None]
) -> tuple[_Form, _Form | None]:
    """The forms of ``new`` on the components ``take`` ``(K,)`` and of ``old`` elsewhere."""

    def merge(a: _Form, b: _Form) -> _Form:
        return a[0], torch.where(take[:, None], a[1], b[1]), torch.where(take, a[2], b[2])

    cost = merge(new[0], old[0])
    if new[1] is None or old[1] is None:
        return cost, None
    return cost, merge(new[1], old[1])


class _EMState:
    """Pairs, memberships and cached per-component terms shared by the EM iterations."""

    def __init__(
        self,
        x: torch.Tensor,
        x_next: torch.Tensor,
        pair_member: torch.Tensor,
        dynamics: PassiveDynamics | None,
    ) -> None:
        self.x, self.x_next = x, x_next  # (P, D)
        self.pair_member = pair_member  # (P, M) bool
        self.everywhere = bool(pair_member.all())  # one mode: every member sees every pair
        self.count = pair_member.sum(0).to(x.dtype)  # (M,)
        self.dynamics = dynamics
        # Σ_n log P0(x'_n | x_n) over each member's pairs: free of the parameters.
        self.log_p0: torch.Tensor | None = None
        if dynamics is None:
            self.passive = torch.zeros_like(self.count)
        else:
            self.log_p0 = dynamics.passive_log_prob(x, x_next)  # (P,)
            if not bool(torch.isfinite(self.log_p0).all()):
                raise ValueError(
                    "dynamics gives a non-finite passive log-likelihood log p0(x'|x) on some "
                    "demonstrated pairs (check f and Σ0)"
                )
            self.passive = (pair_member * self.log_p0[:, None]).sum(0)  # (M,)
        f_x = None if dynamics is None else dynamics.passive(x)  # (P, D), fixed
        self.layout: _SlotLayout | None = None
        # The quadratic forms of the chunked evaluations are expanded about fixed centres
        # (the points' means), so the points' features [vec(c cᵀ), c] are formed once.
        self.centre_next, self.feats_next = _quadratic_features(x_next)
        self.work_dtype = x.dtype  # of the per-pair log-sum-exps and responsibilities
        self.centre_f: torch.Tensor | None = None
        self.feats_f: torch.Tensor | None = None
        if f_x is not None:
            self.centre_f, self.feats_f = _quadratic_features(f_x)
        # transposed copies for the feature sums over the pairs (the faster product on CPU)
        self.feats_next_t = self.feats_next.T.contiguous()  # (F + 1, P)
        self.feats_f_t = None if self.feats_f is None else self.feats_f.T.contiguous()
        self._flat: tuple[torch.Tensor, torch.Tensor] | None = None  # see _buffers
        self._flat_spare: torch.Tensor | None = None  # see _spare

    def terms(self, comps: QuadraticCostToGo) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``J_k(x'_n)`` and ``log Z_k(x_n)`` (``None`` without dynamics), each ``(P, K)``."""
        cost = comps(self.x_next)
        if self.dynamics is None:
            return cost, None
        return cost, log_partition(comps, self.dynamics, self.x)

    def member_log_likelihood(
        self,
        cost: torch.Tensor,
        log_z: torch.Tensor | None,
        log_within: torch.Tensor,
        member: torch.Tensor,
    ) -> torch.Tensor:
        """Exact log-likelihood summed over each member's pairs.

        Args:
            cost: ``(P, K')`` costs of a subset of components.
            log_z: ``(P, K')`` log-partitions, or ``None`` for the MaxEnt likelihood.
            log_within: ``(K',)`` log-weights normalised within each member.
            member: ``(K',)`` member of each component (global member ids).

        Returns:
            ``(M',)`` log-likelihoods of the members present in ``member`` (sorted ids).
        """
        ids, local = torch.unique(member, sorted=True, return_inverse=True)
        ll = segment_logsumexp(log_within - cost, local, ids.numel())  # (P, M')
        if log_z is not None:
            ll = ll - segment_logsumexp(log_within + log_z, local, ids.numel())
        if not self.everywhere:
            ll = torch.where(self.pair_member[:, ids], ll, torch.zeros_like(ll))
        return ll.sum(0) + self.passive[ids]

    def mean(self, member_ll: torch.Tensor) -> float:
        return float(member_ll.sum() / self.count.sum())

    # -------------------------------------------------------- chunked EM evaluations
    def forms(self, mean: torch.Tensor, chol: torch.Tensor) -> tuple[_Form, _Form | None]:
        """Expanded quadratic forms of ``J_k`` (at ``x'``) and of ``log Z_k`` (at ``f(x)``).

        The same expansions as ``QuadraticCostToGo.forward`` and :func:`log_partition`.

        Args:
            mean: ``(K, D)`` means.
            chol: ``(K, D, D)`` Cholesky factors of the covariances.

        Returns:
            ``(centre, weights, bias)`` of the costs and of the log-partitions (``None``
            without dynamics).
        """
        dim = mean.shape[-1]
        log_norm = torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1) + 0.5 * dim * _LOG_2PI
        cost = quadratic_form_weights(
            mean, chol, scale=0.5, offset=log_norm, centre=self.centre_next
        )
        if self.dynamics is None:
            return cost, None
        total = self.dynamics.noise_cov + chol @ chol.transpose(-1, -2)  # Σ0 + S_k
        chol_t = torch.linalg.cholesky(total)
        half_logdet = torch.diagonal(chol_t, dim1=-2, dim2=-1).log().sum(-1)
        log_z = quadratic_form_weights(
            mean,
            chol_t,
            scale=-0.5,
            offset=-half_logdet - 0.5 * dim * _LOG_2PI,
            centre=self.centre_f,
        )
        return cost, log_z

    def tangents(
        self, mean: torch.Tensor, chol: torch.Tensor, d_mean: torch.Tensor, d_cov: torch.Tensor
    ) -> tuple[_Tangent, _Tangent | None]:
        """Derivatives of the :meth:`forms` along a step ``(d_mean, d_cov)`` of the moments.

        Args:
            mean: ``(K, D)`` means.
            chol: ``(K, D, D)`` Cholesky factors of the covariances ``S_k``.
            d_mean: ``(K, D)`` direction of the means.
            d_cov: ``(K, D, D)`` direction of the covariances (symmetric).

        Returns:
            ``(d_weights, d_bias)`` of the costs and of the log-partitions (``None`` without
            dynamics), float64.
        """
        wide = torch.promote_types(chol.dtype, torch.float64)
        prec = torch.cholesky_inverse(chol.to(wide))
        cost = _form_tangent(mean, prec, d_mean, d_cov, self.centre_next, 0.5, 0.5)
        if self.dynamics is None:
            return cost, None
        assert self.centre_f is not None
        total = self.dynamics.noise_cov.to(wide) + chol.to(wide) @ chol.to(wide).mT
        prec_t = torch.cholesky_inverse(torch.linalg.cholesky(total))
        return cost, _form_tangent(mean, prec_t, d_mean, d_cov, self.centre_f, -0.5, -0.5)

    def member_slopes(
        self,
        forms: tuple[_Form, _Form | None],
        log_within: torch.Tensor,
        resp: torch.Tensor,
        tangents: tuple[_Tangent, _Tangent | None],
        d_log_within: torch.Tensor,
        ids: torch.Tensor,
    ) -> torch.Tensor:
        """Derivative of the members' exact log-likelihoods along a step, in row chunks.

        Per pair, ``d/dα [LSE_k(log w_k - J_k(x')) - LSE_k(log w_k + log Z_k(x))]`` is
        ``Σ_k r_k (d log w_k - dJ_k(x')) - Σ_k g_k (d log w_k + d log Z_k(x))`` with the
        posteriors ``r`` of the costs (the E-step's responsibilities) and ``g`` of the gates
        within the member. ``dJ`` and ``d log Z`` are linear in the points' features (the
        :meth:`tangents` forms), so only the posterior-weighted sums of the features are
        accumulated over the pairs.

        Args:
            forms: :meth:`forms` of every component at the current parameters.
            log_within: ``(K,)`` current log-weights normalised within each member.
            resp: ``(P, L M)`` responsibilities at the current parameters (slot layout).
            tangents: :meth:`tangents` of the step.
            d_log_within: ``(K,)`` derivative of ``log_within`` along the step.
            ids: ``(M',)`` members to evaluate (columns of :attr:`layout`).

        Returns:
            ``(M',)`` float64 slopes, summed over each member's pairs.
        """
        assert self.layout is not None
        layout = self.layout
        width, m, n_members = layout.width, int(ids.numel()), layout.n_members
        wide = self.feats_next.dtype
        # Σ_n p_nk [features_n, 1] of the cost (r) and gate (g) posteriors of the members ids
        sums_r = self.feats_next.new_zeros(self.feats_next.shape[1], width * m)
        sums_g = self.feats_next.new_zeros(self.feats_next.shape[1], width * m)
        log_w = layout.padded(log_within, -math.inf, ids)  # (L M',)
        gate = None if forms[1] is None else self._logit_weights(forms[1], log_w, 1.0, ids)
        mask = None if self.everywhere else self.pair_member[:, layout.members[ids]]
        # only the members' columns l M + m of the responsibilities, gathered chunk by chunk
        # into a float64 buffer (a few members: far less than a product over all columns)
        cols = (torch.arange(width, device=ids.device)[:, None] * n_members + ids[None, :]).reshape(
            -1
        )  # (L M',)
        gathered = self.feats_next.new_empty(self._step(width * m), width * m)
        for rows in self._rows(width * m):
            block = resp[rows]
            c = block.shape[0]
            if block.dtype == wide:
                torch.index_select(block, 1, cols, out=gathered[:c])
            else:
                gathered[:c].copy_(block.index_select(1, cols))
            sums_r.addmm_(self.feats_next_t[:, rows], gathered[:c])
        buf, work = self._buffers(width * m)
        floor = _slot_floor(self.work_dtype)
        for rows in self._rows(width * m) if gate is not None else ():
            assert gate is not None and self.feats_f is not None and self.feats_f_t is not None
            c = self.feats_f[rows].shape[0]
            logits = self._logits(self.feats_f[rows], gate, buf, work).view(c, width, m)
            # clamped as in _slot_logsumexp2: no subnormal exponentials (slow on CPU); bits
            post = logits.sub_(logits.amax(1, keepdim=True)).clamp_(min=floor).exp2_()
            post.div_(post.sum(1, keepdim=True))
            if mask is not None:
                post.mul_(mask[rows, None, :])
            g = post.view(c, -1)
            if g.dtype != wide:
                g = buf[:c].copy_(g)
            sums_g.addmm_(self.feats_f_t[:, rows], g)
        sums_r, sums_g = sums_r.T, sums_g.T  # (L M', F + 1), the count last
        d_cost_w, d_cost_b = (layout.padded(t, 0.0, ids) for t in tangents[0])
        d_log_w = layout.padded(d_log_within.to(wide), 0.0, ids)
        slope = (sums_r[:, -1] - sums_g[:, -1]) * d_log_w
        slope -= (sums_r[:, :-1] * d_cost_w).sum(-1) + sums_r[:, -1] * d_cost_b
        if tangents[1] is not None:
            d_z_w, d_z_b = (layout.padded(t, 0.0, ids) for t in tangents[1])
            slope -= (sums_g[:, :-1] * d_z_w).sum(-1) + sums_g[:, -1] * d_z_b
        return slope.view(width, m).sum(0).to(torch.float64)

    @staticmethod
    def _step(width: int) -> int:
        return max(64, _CHUNK_ELEMS // max(width, 1))

    def _rows(self, width: int) -> Iterator[slice]:
        step = self._step(width)
        for start in range(0, self.x.shape[0], step):
            yield slice(start, start + step)

    def _logit_weights(
        self, form: _Form, log_w: torch.Tensor, sign: float, ids: torch.Tensor
    ) -> torch.Tensor:
        """``(L M', F + 1)`` weights of ``(log w_k + sign · form_k) / ln 2`` in the features.

        The logits come out in bits, for ``exp2`` (see ``_LOG2E``).

        Args:
            form: A form of :meth:`forms` (``K`` rows).
            log_w: ``(L M',)`` padded log-weights (``-inf`` on padding).
            sign: ``-1`` for the costs' logits, ``+1`` for the gates'.
            ids: ``(M',)`` members (columns of :attr:`layout`).
        """
        assert self.layout is not None
        _, weights, bias = form
        w = self.layout.padded(weights, 0.0, ids).mul_(sign)
        b = self.layout.padded(bias, 0.0, ids).mul_(sign).add_(log_w.to(bias.dtype))
        return torch.cat([w, b.unsqueeze(-1)], dim=-1).mul_(_LOG2E)

    def _buffers(self, cols: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Chunk buffers ``(rows, cols)``: the products (float64) and the working dtype's.

        Views of two flat buffers kept for the whole fit (fresh MiB-sized tensors cost a page
        fault per page on CPU, each evaluation would pay it again).
        """
        size = self._step(cols) * cols
        if self._flat is None or self._flat[0].numel() < size:
            wide = self.feats_next.new_empty(size)
            same = wide.dtype == self.work_dtype
            self._flat = (wide, wide if same else torch.empty_like(wide, dtype=self.work_dtype))
        flat_wide, flat_work = self._flat
        shape = (self._step(cols), cols)
        return flat_wide[:size].view(shape), flat_work[:size].view(shape)

    def _spare(self, cols: int) -> torch.Tensor:
        """A third chunk buffer ``(rows, cols)`` of the working dtype, kept for the fit."""
        size = self._step(cols) * cols
        if self._flat_spare is None or self._flat_spare.numel() < size:
            self._flat_spare = self.x.new_empty(size, dtype=self.work_dtype)
        return self._flat_spare[:size].view(self._step(cols), cols)

    @staticmethod
    def _logits(
        feats: torch.Tensor, weights: torch.Tensor, wide: torch.Tensor, out: torch.Tensor
    ) -> torch.Tensor:
        """``feats @ weights.T`` computed in ``wide``'s dtype, returned in ``out`` ``(c, cols)``.

        ``out`` may be ``wide`` (same dtype) or any contiguous ``(≥ c, cols)`` buffer.
        """
        c = feats.shape[0]
        if out.dtype == wide.dtype:
            return torch.mm(feats, weights.T, out=out[:c])
        return out[:c].copy_(torch.mm(feats, weights.T, out=wide[:c]))

    def member_sums(
        self,
        forms: tuple[_Form, _Form | None],
        log_within: torch.Tensor,
        ids: torch.Tensor,
        resp: torch.Tensor | None = None,
        shift: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Exact log-likelihood of the members ``ids`` summed over their pairs, in row chunks.

        The value of :meth:`member_log_likelihood` (``LSE_k(log w_k - J_k(x')) -
        LSE_k(log w_k + log Z_k(x))`` per pair, plus ``log P0``) without any ``(P, K)`` tensor:
        the members' components are laid out ``(rows, L, M')`` and reduced over the slots.
        With ``resp`` the same pass also writes the E-step of eq. (12) at these parameters,
        ``I_k ∝ w_k e^{-J_k(x')}`` within each member, as the dense computation
        ``exp(max(logits - LSE_member(logits), -80))`` (zero on pairs outside the member's
        mode), from the exponentials of the log-sum-exp: ``max(exp(logits - peak) /
        Σ exp(logits - peak), e^-80)``.

        Args:
            forms: :meth:`forms` of every component (``K`` rows).
            log_within: ``(K,)`` log-weights normalised within each member.
            ids: ``(M',)`` members to evaluate (columns of :attr:`layout`).
            resp: ``(P, L M)`` buffer of responsibilities in slot layout (padding: 0); the
                columns of the members ``ids`` are overwritten. ``None``: not computed.
            shift: With ``resp``, an ``(L M,)`` buffer for upper bounds of
                ``max_n log r_nk + log p0_n`` (at most ``log L`` above it), the shifts of
                :func:`_dense_untempered_shifted`; the members ``ids`` are overwritten.

        Returns:
            ``(M',)`` float64 log-likelihoods.
        """
        assert self.layout is not None
        width, m = self.layout.width, int(ids.numel())
        full = m == self.layout.n_members
        log_w = self.layout.padded(log_within, -math.inf, ids)  # (L M',)
        cost = self._logit_weights(forms[0], log_w, -1.0, ids)  # log w_k - J_k(x')
        gate = None if forms[1] is None else self._logit_weights(forms[1], log_w, 1.0, ids)
        members = self.layout.members[ids]  # global ids
        mask = None if self.everywhere else self.pair_member[:, members]
        total = torch.zeros(m, dtype=torch.float64, device=self.x.device)
        wide, work = self._buffers(width * m)
        floor = _slot_floor(self.work_dtype)  # bits, as _slot_logsumexp2
        # log r >= -80 nats (the clamp of the responsibilities), in bits
        r_floor = -80.0 * _LOG2E
        lp0_bits = None if self.log_p0 is None else self.log_p0.to(self.work_dtype) * _LOG2E
        spare = self._spare(width * m) if shift is not None else work
        valid = self.layout.table[:, ids] < self.layout.n_comp  # (L, M')
        padding = not bool(valid.all())
        valid = valid.to(self.work_dtype)
        top: torch.Tensor | None = None  # (L, M') running bound of the shifts
        for rows in self._rows(width * m):
            feats = self.feats_next[rows]
            c = feats.shape[0]
            # all members: the responsibilities are computed in place in their rows of resp
            out = resp[rows] if resp is not None and full else work
            logits = self._logits(feats, cost, wide, out).view(c, width, m)
            # logits and log-sum-exps in bits (exp2), the likelihood back in nats at the end
            if resp is None:
                ll = _slot_logsumexp2(logits)  # (c, M')
            else:
                peak = logits.amax(1, keepdim=True)
                terms = logits.sub_(peak).clamp_(min=floor)  # log2 of the terms, <= 0
                if shift is not None:
                    # log r <= max(log term, -80 nats) (the sum is >= 1; r's clamp): a bound
                    assert lp0_bits is not None
                    # (float32: the terms' clamp is r's, one pass)
                    bound = (
                        torch.add(terms, lp0_bits[rows, None, None], out=spare[:c].view_as(terms))
                        if floor >= r_floor
                        else torch.clamp(terms, min=r_floor).add_(lp0_bits[rows, None, None])
                    )
                    if mask is not None:
                        bound.masked_fill_(~mask[rows, None, :], -math.inf)
                    top = torch.maximum(top, bound.amax(0)) if top is not None else bound.amax(0)
                terms.exp2_()
                sums = terms.sum(1)  # (c, M')
                ll = sums.log2().add_(peak.squeeze(1))
                terms.div_(sums.unsqueeze(1)).clamp_min_(math.exp(-80.0))
                if padding:
                    terms.mul_(valid)
                if mask is not None:
                    terms.mul_(mask[rows, None, :])
                if not full:
                    resp[rows].view(c, width, self.layout.n_members).index_copy_(2, ids, terms)
            if gate is not None:
                assert self.feats_f is not None
                gates = self._logits(self.feats_f[rows], gate, wide, work).view(c, width, m)
                ll = ll - _slot_logsumexp2(gates)  # minus LSE_k(log w_k + log Z_k(x))
            if mask is not None:
                ll = torch.where(mask[rows], ll, torch.zeros_like(ll))
            total += ll.sum(0, dtype=torch.float64)
        if shift is not None and top is not None:
            shift.view(width, self.layout.n_members)[:, ids] = top * _LN2  # nats
        return total * _LN2 + self.passive[members].to(torch.float64)


class EnsembleIOC:
    """Learn a :class:`CostToGoEnsemble` from demonstrations (Algorithm 2, see module docs)."""

    def __init__(self, config: EIOCConfig | None = None) -> None:
        """Create a learner.

        Args:
            config: Hyper-parameters; defaults to ``EIOCConfig()``.

        Raises:
            TypeError: If ``config`` is not an :class:`EIOCConfig`.
        """
        config = EIOCConfig() if config is None else config
        if not isinstance(config, EIOCConfig):
            raise TypeError(f"config must be an EIOCConfig, got {type(config).__name__}")
        self.config = config

    # ------------------------------------------------------------------ helpers
    def _prepare(
        self, demos: Demonstrations, dynamics: PassiveDynamics | None
    ) -> tuple[torch.Tensor, PassiveDynamics | None]:
        cfg = self.config
        if not isinstance(demos, Demonstrations):
            raise TypeError(f"demos must be Demonstrations, got {type(demos).__name__}")
        device = demos.states.device if cfg.device is None else torch.device(cfg.device)
        dtype = demos.states.dtype if cfg.torch_dtype is None else cfg.torch_dtype
        states = demos.states.to(device=device, dtype=dtype)  # (N, T+1, D)
        if dynamics is not None:
            if not isinstance(dynamics, PassiveDynamics):
                raise TypeError(
                    f"dynamics must be a PassiveDynamics or None, got {type(dynamics).__name__}"
                )
            if dynamics.state_dim != demos.state_dim:
                raise ValueError(
                    f"dynamics.state_dim ({dynamics.state_dim}) must equal the demonstrations' "
                    f"state dimension ({demos.state_dim})"
                )
            if dynamics.dtype != dtype or dynamics.B.device != device:
                # nn.Module.to works in place: convert a copy, never the caller's module
                dynamics = copy.deepcopy(dynamics).to(device=device, dtype=dtype)
        if cfg.phase_feature:
            assert demos.phase is not None
            states = append_phase(states, demos.phase.to(states))
            if dynamics is not None:
                dynamics = phase_augmented_dynamics(
                    dynamics, demos.horizon, phase_noise=cfg.phase_noise
                )
        return states, dynamics

    def _modes(
        self, states: torch.Tensor, gen: torch.Generator
    ) -> tuple[torch.Tensor, RandomSubspaceForest | None]:
        """``(N, S)`` bool membership of every trajectory in every mode."""
        cfg = self.config
        n, t1, dim = states.shape
        if cfg.n_modes == 1:
            return torch.ones(n, 1, dtype=torch.bool, device=states.device), None
        z = states.reshape(n, t1 * dim)  # (N, (T+1) D)
        groups = torch.arange(t1, device=states.device).repeat_interleave(dim)
        forest = RandomSubspaceForest(
            n_trees=cfg.trajectory_trees,
            n_candidates=cfg.trajectory_candidates,
            min_leaf=cfg.trajectory_min_leaf,
            max_depth=cfg.trajectory_max_depth,
            reg=cfg.reg,
            feature_groups=groups,
            generator=gen,
        ).fit(z)
        if cfg.n_modes is None:
            leaves = forest.train_leaves_ + forest.leaf_offsets  # (N, M_ζ)
            member = torch.zeros(n, forest.total_leaves, dtype=torch.bool, device=states.device)
            member.scatter_(1, leaves, True)
            return member, forest
        labels = spectral_clustering(forest.affinity(z), cfg.n_modes, generator=gen)
        onehot = torch.nn.functional.one_hot(labels, cfg.n_modes).bool()
        if bool((onehot.sum(0) == 0).any()):
            raise ValueError(f"spectral clustering left a mode empty (n_modes={cfg.n_modes})")
        return onehot, forest

    def _given_modes(self, labels: torch.Tensor, n: int, device: torch.device) -> torch.Tensor:
        """``(N, S)`` one-hot membership of known mode labels (validated)."""
        check_tensor("mode_labels", labels)
        n_modes = self.config.n_modes
        if n_modes is None or labels.shape != (n,) or labels.is_floating_point():
            raise ValueError(
                f"mode_labels must be integers of shape (N,) = ({n},) with n_modes set, got "
                f"{tuple(labels.shape)} {labels.dtype} and n_modes={n_modes}"
            )
        labels = labels.to(device).long()
        counts = torch.bincount(labels.clamp(0, n_modes - 1), minlength=n_modes)
        if bool(((labels < 0) | (labels >= n_modes)).any()) or bool((counts == 0).any()):
            raise ValueError(
                f"mode_labels must cover every mode in [0, {n_modes}) and nothing else, "
                f"got {labels.tolist()}"
            )
        return torch.nn.functional.one_hot(labels, n_modes).bool()

    def _estimator(self, dynamics: PassiveDynamics | None) -> str:
        estimator = self.config.estimator
        if estimator is None:
            return "maxent" if dynamics is None else "passive_weighted"
        if estimator != "maxent" and dynamics is None:
            raise ValueError(
                f"estimator={estimator!r} needs passive dynamics: pass fit(demos, dynamics) or "
                "use estimator='maxent'"
            )
        return estimator

    # ------------------------------------------------------------------ fit
    def fit(
        self,
        demos: Demonstrations,
        dynamics: PassiveDynamics | None = None,
        *,
        mode_labels: torch.Tensor | None = None,
    ) -> tuple[CostToGoEnsemble, FitReport]:
        """Run Algorithm 2 on the demonstrations.

        Args:
            demos: ``N`` phase-aligned demonstrations with states ``(N, T+1, D)``.
            dynamics: Passive dynamics on the ``D``-dimensional state for the exact likelihood
                of eq. (7); ``None`` fits the MaxEnt ("MEIOC") variant.
            mode_labels: Known mode of every demonstration ``(N,)`` (integers in ``[0, S)``,
                every mode present, ``S = n_modes``): skips the trajectory clustering (e.g.
                perfectly clustered data, or a clustering of other features).

        Returns:
            ``(ensemble, report)``; the ensemble lives on the configured device and dtype, on
            ``D`` (or ``D + 1`` with ``phase_feature``) dimensions.

        Raises:
            TypeError: If an argument has the wrong type.
            ValueError: If there are fewer trajectories than ``trajectory_min_leaf`` (with
                trajectory clustering) or fewer state pairs than ``min_leaf`` in a mode, more
                modes than trajectories, or mismatched dimensions.
        """
        cfg = self.config
        t_start = time.perf_counter()
        estimator = self._estimator(dynamics)
        states, dyn = self._prepare(demos, dynamics)
        n, t1, dim = states.shape
        if cfg.blocks is not None and sum(cfg.blocks) != dim:
            raise ValueError(
                f"blocks must sum to the state dimension {dim} (with the phase if "
                f"phase_feature), got {cfg.blocks} (sum {sum(cfg.blocks)})"
            )
        if cfg.n_modes is not None and cfg.n_modes > n:
            raise ValueError(
                f"n_modes ({cfg.n_modes}) must not exceed the number of trajectories ({n})"
            )
        if cfg.n_modes != 1 and mode_labels is None and n < cfg.trajectory_min_leaf:
            raise ValueError(
                f"demos must hold at least trajectory_min_leaf={cfg.trajectory_min_leaf} "
                f"trajectories, got {n}"
            )
        gen = torch.Generator(device=states.device).manual_seed(cfg.seed)
        if mode_labels is None:
            membership, traj_forest = self._modes(states, gen)  # (N, S)
        else:
            membership, traj_forest = self._given_modes(mode_labels, n, states.device), None
        t_modes = time.perf_counter()

        horizon = t1 - 1
        x = states[:, :-1].reshape(-1, dim)  # (P, D), P = N T
        x_next = states[:, 1:].reshape(-1, dim)
        pair_mode = membership.repeat_interleave(horizon, dim=0)  # (P, S)
        n_modes = membership.shape[1]
        pairs_per_mode = pair_mode.sum(0)  # (S,)
        if bool((pairs_per_mode < cfg.min_leaf).any()):
            raise ValueError(
                f"every mode needs at least min_leaf={cfg.min_leaf} state pairs, got "
                f"{pairs_per_mode.tolist()}"
            )

        # State-level forests, one per mode; leaves -> one-hot memberships as entries
        # (pair, leaf): one per pair of the mode and tree.
        forests: list[RandomSubspaceForest] = []
        rows, cols, mode_of, member_of = [], [], [], []
        # The MaxEnt fit on all dimensions takes the leaf moments from the trees' own sums; the
        # other fits weight the pairs within the leaves through the memberships' entries.
        need_entries = estimator != "maxent" or cfg.split_dims is not None
        offset = 0
        for s in range(n_modes):
            idx = pair_mode[:, s].nonzero().squeeze(-1)  # (P_s,)
            forest = RandomSubspaceForest(
                n_trees=cfg.state_trees,
                n_candidates=cfg.n_candidates,
                min_leaf=cfg.min_leaf,
                max_depth=cfg.max_depth,
                reg=cfg.reg,
                generator=gen,
            ).fit(x_next[idx] if cfg.split_dims is None else x_next[idx][:, list(cfg.split_dims)])
            forests.append(forest)
            if need_entries:
                leaves = forest.train_leaves_ + forest.leaf_offsets + offset  # (P_s, M_x)
                rows.append(idx[:, None].expand_as(leaves).reshape(-1))
                cols.append(leaves.reshape(-1))
            tree_of_leaf = torch.repeat_interleave(
                torch.arange(cfg.state_trees, device=x.device), forest.n_leaves
            )
            member_of.append(tree_of_leaf + s * cfg.state_trees)
            mode_of.append(torch.full_like(tree_of_leaf, s))
            offset += forest.total_leaves
        t_trees = time.perf_counter()
        n_comp = offset
        mode_index, member_index = torch.cat(mode_of), torch.cat(member_of)
        pair_member = pair_mode[
            :, mode_index.new_tensor(range(n_modes)).repeat_interleave(cfg.state_trees)
        ]  # (P, M)
        em = _EMState(x, x_next, pair_member, dyn)
        entry_rows = torch.cat(rows) if need_entries else None
        entry_cols = torch.cat(cols) if need_entries else None
        if cfg.split_dims is None and estimator == "maxent":
            # the leaves' moments from the trees' sums (same pairs)
            leaf_moments = [forest.train_leaf_moments() for forest in forests]
            count, mean, cov = (torch.cat(parts) for parts in zip(*leaf_moments, strict=True))
        elif estimator == "maxent":
            assert entry_rows is not None and entry_cols is not None
            ones = torch.ones(entry_rows.shape[0], dtype=x.dtype, device=x.device)
            count, mean, cov = _entry_moments(x_next, entry_rows, entry_cols, ones, n_comp)
        if estimator == "maxent":
            ess, tau = count, torch.zeros_like(count)
            weights = count / (cfg.state_trees * pairs_per_mode.sum().to(x.dtype))
        else:
            # Passive-weighted fit of the leaves; weighted-likelihood weights: the passive mass
            # of each leaf within its member, times the member's share |D_s| / (|D| M) of
            # eq. (10).
            assert em.log_p0 is not None and entry_rows is not None and entry_cols is not None
            pairs = _LogPairWeights.one_hot(em.log_p0, entry_rows, entry_cols, n_comp)
            values, ess, tau, log_mass = _one_hot_pair_weights(
                pairs, cfg.passive_ess, float(cfg.min_leaf), 12
            )
            _, mean, cov = _entry_moments(x_next, entry_rows, entry_cols, values, n_comp)
            within = _within_from_mass(log_mass, member_index, cfg.state_trees * n_modes)
            weights = (
                within
                * pairs_per_mode[mode_index].to(x.dtype)
                / (cfg.state_trees * pairs_per_mode.sum().to(x.dtype))
            )
        comps = QuadraticCostToGo.from_moments(
            mean,
            cov,
            weights,
            reg=cfg.reg,
            mode_index=mode_index,
            member_index=member_index,
            blocks=cfg.blocks,
            scale_floor=cfg.scale_floor,
            shrinkage=cfg.shrinkage,
        )
        t_init = time.perf_counter()

        comps, history, n_iter, converged, backtracks, em_stats = self._em(comps, em, estimator)
        if em_stats is not None:
            ess, tau = em_stats
        if estimator == "exact" and cfg.exact_steps > 0:
            comps, exact_ll = self._exact_mstep(comps, em)
            history.append(exact_ll)
        t_end = time.perf_counter()
        if not all(math.isfinite(v) for v in history):
            raise ValueError(
                f"the fit's log-likelihood is not finite ({history}); check the demonstrations' "
                "scale against the dynamics (noise floor) and reg"
            )

        report = FitReport(
            log_likelihood=history,
            n_iter=n_iter,
            converged=converged,
            backtracks=backtracks,
            components_per_mode=torch.bincount(mode_index, minlength=n_modes).tolist(),
            mode_membership=membership,
            timings={
                "modes": t_modes - t_start,
                "trees": t_trees - t_modes,
                "init": t_init - t_trees,
                "em": t_end - t_init,
                "total": t_end - t_start,
            },
            trajectory_forest=traj_forest,
            state_forests=forests,
            dynamics=dyn,
            estimator=estimator,
            effective_sample_size=ess,
            passive_temperature=tau,
        )
        return CostToGoEnsemble(comps), report

    # ------------------------------------------------------------------ EM
    @torch.no_grad()
    def _em(
        self, comps: QuadraticCostToGo, em: _EMState, estimator: str
    ) -> tuple[
        QuadraticCostToGo,
        list[float],
        int,
        bool,
        list[int],
        tuple[torch.Tensor, torch.Tensor] | None,
    ]:
        cfg = self.config
        em_stats: tuple[torch.Tensor, torch.Tensor] | None = None
        member_index, n_members = comps.member_index, comps.n_members
        eye = torch.eye(comps.dim, dtype=comps.mean.dtype, device=comps.mean.device)
        # Member weights stay fixed; the weights within each member are updated by EM.
        log_member = segment_logsumexp(comps.log_weights(), member_index, n_members)  # (M,)
        mean, cov = comps.mean.detach(), comps.covariance().detach()
        chol = comps.scale_tril().detach()
        within = (comps.log_weights() - log_member[member_index]).exp().detach()  # (K,)
        cov_mask = comps.tril_mask | comps.tril_mask.T  # (D, D) the covariances' free entries
        # Every evaluation below runs in row chunks over the members' components laid out
        # (rows, L, M): no (P, K) tensor is formed but the responsibilities (two buffers:
        # the current ones and those of the trial steps).
        em.layout = layout = full_layout = _SlotLayout(member_index, n_members)
        everyone = torch.arange(n_members, device=member_index.device)
        width, n_pairs = layout.width, em.x.shape[0]
        # A member that keeps its parameters in an iteration is frozen: its proposal depends
        # only on its own responsibilities (and shifts), which it keeps, so every later
        # iteration would propose, evaluate and reject the same step. Frozen members are not
        # evaluated again: the layout, the responsibilities and the shifts hold the members
        # still active only (compacted when some freeze, in place of merging back the kept
        # members' columns). A frozen member that was halved counts in every later iteration's
        # backtracks, as its re-evaluation would.
        frozen = torch.zeros(n_members, dtype=torch.bool, device=member_index.device)
        halved_frozen = torch.zeros_like(frozen)
        # two flat buffers each for the responsibilities (current, trial) and the shifts; the
        # current ones live in flats[cur] (viewed at the active width)
        flats: list[torch.Tensor] = []
        shift_flats: list[torch.Tensor] = []
        cur = 0
        resp: torch.Tensor | None = None
        resp_trial: torch.Tensor | None = None
        # with the passive weights, the E-step also bounds log r + log p0 per component
        shift: torch.Tensor | None = None
        shift_trial: torch.Tensor | None = None
        if cfg.em_iters > 0:
            cols = width * n_members
            flats = [em.x.new_empty(n_pairs * cols) for _ in range(2)]
            resp, resp_trial = (flat.view(n_pairs, cols) for flat in flats)
            if estimator != "maxent":
                shift_flats = [resp.new_empty(cols) for _ in range(2)]
                shift, shift_trial = shift_flats
        forms = em.forms(mean, chol)
        # The evaluation of the current parameters also gives their E-step: I_k ∝ w_k e^{-J_k(x')}
        # within each member, on the member's pairs (eq. 12), (P, L M) in slot layout.
        ll = em.member_sums(forms, within.log(), everyone, resp, shift)  # (M,)
        history, backtracks = [em.mean(ll)], []
        converged, n_iter = False, 0
        for _ in _progress(range(cfg.em_iters), cfg.progress, "EM"):
            n_iter += 1
            assert resp is not None and resp_trial is not None
            m_active = layout.n_members
            if m_active == 0:  # every member frozen: nothing changes any more
                backtracks.append(int(halved_frozen.sum()))
                history.append(em.mean(ll))
                if history[-1] - history[-2] < cfg.tol:
                    converged = True
                    break
                continue
            # The trial steps write their E-steps (for the next iteration) into resp_trial.
            out = resp_trial if n_iter < cfg.em_iters else None
            out_shift = shift_trial if out is not None else None
            pos = layout.position  # (K,) slot of every component (of the active members)
            slot_member = torch.arange(m_active, device=pos.device).repeat(width)  # (L M',)
            # column of every active member in the layout (-1: frozen)
            column = torch.full_like(everyone, -1)
            column[layout.members] = torch.arange(m_active, device=pos.device)
            # M-step proposal: weighted MaxEnt fit of means, covariances (+ reg I) and weights;
            # the passive-weighted estimator weights the pairs of every component by p0^τ.
            if estimator == "maxent":
                total, mean_new, cov_new = weighted_moments(em.x_next, resp, check=False)
                total, mean_new, cov_new = total[pos], mean_new[pos], cov_new[pos]
                within_new = total / em.count[member_index]  # (K,)
            else:
                assert em.log_p0 is not None
                # the weights live in the trial buffer until the trial steps overwrite it
                pair_weights, ess, tau, log_mass = _passive_pair_weights(
                    em.log_p0, resp, cfg.passive_ess, float(cfg.min_leaf), 12, resp_trial, shift
                )
                _, mean_new, cov_new = weighted_moments(em.x_next, pair_weights, check=False)
                mean_new, cov_new = mean_new[pos], cov_new[pos]
                assert log_mass is not None  # dense responsibilities
                within_new = _within_from_mass(log_mass, slot_member, m_active)[pos]
                if em_stats is None:
                    em_stats = (ess[pos], tau[pos])
                else:  # the frozen members' components keep theirs
                    live = (~frozen)[member_index]
                    em_stats = (
                        torch.where(live, ess[pos], em_stats[0]),
                        torch.where(live, tau[pos], em_stats[1]),
                    )
            if cfg.shrinkage > 0:
                cov_new = shrink_covariance(cov_new, cfg.shrinkage, blocks=comps.blocks)
            cov_new = cov_new + cfg.reg * eye
            # Generalised EM: accept per member if its exact log-likelihood does not decrease,
            # otherwise halve the step towards the old parameters (only pending members are
            # re-evaluated).
            pending = ~frozen
            accepted = torch.zeros_like(pending)
            halving = torch.zeros_like(pending)  # members halved in this iteration
            alpha = 1.0
            sym = torch.where(cov_mask, 0.5 * (cov_new + cov_new.mT), torch.zeros_like(cov_new))
            for attempt in range(cfg.max_backtracks + 1):
                ids = pending.nonzero().squeeze(-1)  # (M',) global ids
                sel = pending[member_index]  # (K,)
                trial_mean = torch.where(sel[:, None], mean + alpha * (mean_new - mean), mean)
                trial_cov = torch.where(sel[:, None, None], cov + alpha * (cov_new - cov), cov)
                trial_within = torch.where(sel, within + alpha * (within_new - within), within)
                trial_chol = QuadraticCostToGo.from_moments(
                    trial_mean, trial_cov, blocks=comps.blocks, scale_floor=comps.scale_floor
                ).scale_tril()
                t_forms = em.forms(trial_mean, trial_chol)
                t_ll = em.member_sums(t_forms, trial_within.log(), column[ids], out, out_shift)
                slack = 1e-12 * ll[ids].abs().clamp_min(1.0)
                ok = (t_ll >= ll[ids] - slack) & torch.isfinite(t_ll)
                if bool(ok.any()):
                    won = torch.zeros_like(pending)
                    won[ids[ok]] = True
                    take = won[member_index]  # (K,)
                    mean = torch.where(take[:, None], trial_mean, mean)
                    cov = torch.where(take[:, None, None], trial_cov, cov)
                    chol = torch.where(take[:, None, None], trial_chol, chol)
                    within = torch.where(take, trial_within, within)
                    forms = _merge_forms(take, t_forms, forms)
                    ll[ids[ok]] = t_ll[ok]
                    pending[ids[ok]] = False
                    accepted[ids[ok]] = True
                if not bool(pending.any()):
                    break
                if attempt == 0 and cfg.max_backtracks > 0:
                    # Any schedule keeps the step a GEM step (a member is only ever replaced by
                    # a trial that does not lower its likelihood): a member whose likelihood
                    # does not increase along the step at α = 0 is not halved at all.
                    ids = pending.nonzero().squeeze(-1)
                    tangents = em.tangents(mean, chol, mean_new - mean, sym - cov)
                    slope = em.member_slopes(
                        forms,
                        within.log(),
                        resp,
                        tangents,
                        (within_new - within) / within,
                        column[ids],
                    )
                    pending[ids[slope <= 0]] = False
                    if not bool(pending.any()):
                        break
                if attempt == 0:
                    halving = pending.clone()
                alpha *= 0.5
            newly = ~frozen & ~accepted  # kept their parameters: frozen from now on
            halved = int(halving.sum()) + int(halved_frozen.sum())
            halved_frozen |= newly & halving
            frozen |= newly
            if out is not None:
                live_cols = (~frozen)[layout.members]  # (M',) columns that stay active
                if bool(live_cols.all()):
                    resp, resp_trial = out, resp
                    shift, shift_trial = out_shift, shift
                    cur = 1 - cur
                else:
                    # the next iteration's E-step: the trial's columns of the members still
                    # active, compacted into the free buffer (the kept members' are not needed)
                    keep = live_cols.nonzero().squeeze(-1)  # (M'',)
                    cols = width * int(keep.numel())
                    kept = (
                        torch.arange(width, device=keep.device)[:, None] * m_active + keep
                    ).reshape(-1)  # (L M'',) columns of the trial buffers
                    resp = torch.index_select(
                        out, 1, kept, out=flats[cur][: n_pairs * cols].view(n_pairs, cols)
                    )
                    resp_trial = flats[1 - cur][: n_pairs * cols].view(n_pairs, cols)
                    if out_shift is not None:
                        shift = torch.index_select(out_shift, 0, kept, out=shift_flats[cur][:cols])
                        shift_trial = shift_flats[1 - cur][:cols]
                    em.layout = layout = full_layout.subset((~frozen).nonzero().squeeze(-1))
            backtracks.append(halved)
            history.append(em.mean(ll))
            if history[-1] - history[-2] < cfg.tol:
                converged = True
                break
        log_w = within.log() + log_member[member_index]
        result = QuadraticCostToGo.from_moments(
            mean,
            cov,
            log_w.exp(),
            mode_index=comps.mode_index,
            member_index=member_index,
            blocks=comps.blocks,
            scale_floor=comps.scale_floor,
        )
        return result, history, n_iter, converged, backtracks, em_stats

    def _exact_mstep(
        self, comps: QuadraticCostToGo, em: _EMState
    ) -> tuple[QuadraticCostToGo, float]:
        """The ``"exact"`` M-step: maximise every member's exact eq. (7) log-likelihood.

        L-BFGS (strong Wolfe line search) on the raw parameters of all components at once —
        means, Cholesky factors of the covariances and the weights within each member — on
        the sum of the members' exact mixture-of-experts log-likelihoods (the members do not
        share parameters, so its optimum is every member's optimum). A member keeps its old
        parameters if its own likelihood did not improve, so the step is monotone per member.
        The members' total weights are unchanged.

        Returns:
            The refined components and the mean exact log-likelihood per pair.
        """
        assert em.dynamics is not None
        member_index, n_members = comps.member_index, comps.n_members
        work = QuadraticCostToGo(
            comps.mean.detach(),
            comps.scale_tril().detach(),
            log_weights=comps.log_weights().detach(),
            mode_index=comps.mode_index,
            member_index=member_index,
            blocks=comps.blocks,
            scale_floor=comps.scale_floor,
        )

        def member_ll(c: QuadraticCostToGo) -> torch.Tensor:
            cost, log_z = em.terms(c)  # (P, K) each
            log_w = c.log_weights()
            log_within = log_w - segment_logsumexp(log_w, member_index, n_members)[member_index]
            return em.member_log_likelihood(cost, log_z, log_within, member_index)  # (M,)

        with torch.no_grad():
            before = member_ll(work)  # (M,)
        total = em.count.sum()
        optim = torch.optim.LBFGS(
            work.parameters(),
            lr=1.0,
            max_iter=self.config.exact_steps,
            history_size=20,
            tolerance_grad=1e-10,
            tolerance_change=1e-14,
            line_search_fn="strong_wolfe",
        )

        def closure() -> torch.Tensor:
            optim.zero_grad()
            loss = -member_ll(work).sum() / total
            if not bool(torch.isfinite(loss)):
                raise FloatingPointError("non-finite exact log-likelihood in the exact M-step")
            loss.backward()  # type: ignore[no-untyped-call]
            return loss

        try:
            optim.step(closure)  # type: ignore[no-untyped-call]
        except FloatingPointError:
            pass  # keep the last finite iterate; the per-member check below guards the result
        with torch.no_grad():
            after = member_ll(work)
            better = torch.isfinite(after) & (after >= before)  # (M,)
            keep = better[member_index]  # (K,)
            mean = torch.where(keep[:, None], work.mean, comps.mean)
            chol = torch.where(keep[:, None, None], work.scale_tril(), comps.scale_tril())
            log_w_old, log_w_new = comps.log_weights(), work.log_weights()
            log_member = segment_logsumexp(log_w_old, member_index, n_members)  # (M,)
            within_new = (
                log_w_new - segment_logsumexp(log_w_new, member_index, n_members)[member_index]
            )
            log_w = torch.where(keep, within_new + log_member[member_index], log_w_old)
            result = QuadraticCostToGo(
                mean,
                chol,
                log_weights=log_w,
                mode_index=comps.mode_index,
                member_index=member_index,
                blocks=comps.blocks,
                scale_floor=comps.scale_floor,
            )
            ll = torch.where(better, after, before)
        return result, em.mean(ll)

    # ------------------------------------------------------------------ fine-tuning
    def finetune(
        self,
        ensemble: CostToGoEnsemble,
        demos: Demonstrations,
        dynamics: PassiveDynamics | None = None,
        *,
        loss: str | Callable[[CostToGoEnsemble], torch.Tensor] = "nll",
        steps: int = 100,
        lr: float = 1e-2,
    ) -> FinetuneReport:
        """Fine-tune the raw parameters of the ensemble in place by Adam.

        Args:
            ensemble: The ensemble to tune (e.g. from :meth:`fit`).
            demos: Demonstrations of the fit (the phase is appended if ``phase_feature``).
            dynamics: Passive dynamics on the ``D``-dimensional state; ``None`` uses the MaxEnt
                likelihood.
            loss: ``"nll"`` — the exact negative mean log-likelihood of the whole ensemble
                (eq. 3/7) — or a callable mapping the ensemble to a scalar loss (e.g. action
                error through a policy head).
            steps: Number of Adam steps (non-negative).
            lr: Learning rate (positive).

        Returns:
            The loss curve.

        Raises:
            ValueError: On a bad ``loss``, ``steps`` or ``lr``.
        """
        if not isinstance(ensemble, CostToGoEnsemble):
            raise TypeError(f"ensemble must be a CostToGoEnsemble, got {type(ensemble).__name__}")
        check_int("steps", steps, 0)
        lr = check_float("lr", lr, low=0, low_open=True)
        if not isinstance(loss, str) and not callable(loss):
            raise TypeError(f"loss must be 'nll' or a callable, got {type(loss).__name__}")
        if isinstance(loss, str) and loss != "nll":
            raise ValueError(f"loss must be 'nll' or a callable, got {loss!r}")
        start = time.perf_counter()
        param = next(ensemble.parameters())
        cfg = self.config
        states, dyn = self._prepare(demos, dynamics)
        states = states.to(device=param.device, dtype=param.dtype)
        x = states[:, :-1].reshape(-1, states.shape[-1])
        x_next = states[:, 1:].reshape(-1, states.shape[-1])
        if dyn is not None and (dyn.dtype != param.dtype or dyn.B.device != param.device):
            dyn = copy.deepcopy(dyn).to(device=param.device, dtype=param.dtype)

        def objective() -> torch.Tensor:
            if callable(loss):
                return loss(ensemble)
            if dyn is None:
                return -maxent_log_likelihood(ensemble, x_next).mean()
            return -transition_log_likelihood(ensemble, dyn, x, x_next).mean()

        optim = torch.optim.Adam(ensemble.parameters(), lr=lr)
        report = FinetuneReport()
        for _ in _progress(range(steps), cfg.progress, "fine-tune"):
            optim.zero_grad()
            value = objective()
            if not bool(torch.isfinite(value)):
                raise ValueError(f"the fine-tuning loss is not finite ({value.item()})")
            value.backward()  # type: ignore[no-untyped-call]
            optim.step()
            report.loss.append(float(value.detach()))
        with torch.no_grad():
            report.loss.append(float(objective()))
        report.steps = steps
        report.seconds = time.perf_counter() - start
        return report
