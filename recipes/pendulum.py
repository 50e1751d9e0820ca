"""Inverted pendulum of section 6.1: Figs. 8, 10-13 and Table 1 of the paper.

Cost maps (Fig. 8), cost-map errors and training times (Fig. 10), closed-loop trajectories
(Figs. 11-13) and control under a perturbed damping (Table 1).

Run ``python -m recipes.pendulum`` (full run, results in ``results/pendulum/``) or
``python -m recipes.pendulum --quick --out-dir DIR`` (a CI-sized run of well under a minute).

Pipeline (everything seeded by ``cfg.seed``):

1. **Ground truth.** :func:`~torch_eioc.sim.pendulum.value_iteration` on the
   ``vi_n_theta x vi_n_omega`` grid; its nodes (2601 on the default 51 x 51 grid, the paper's
   "2600 test state samples") are the test states of every cost-map metric.
2. **Data.** ``n_trajectories`` greedy rollouts of the value-iteration policy of ``horizon``
   steps; the first ``n_train`` are the training set (states corrupted by noise of standard
   deviation ``noise_std``), the rest the test set. Angles are kept **unwrapped** (the
   dynamics ``f`` are then smooth along every demonstration).
3. **Learners**, all on the same training pairs: EIOC (``EnsembleIOC.fit(demos, dynamics)``,
   ``M`` state-level trees = ensemble members), MEIOC (``fit(demos, dynamics=None)``), a plain
   scikit-learn ``GaussianMixture`` over the next states with as many components ``K`` as the
   EIOC ensemble, and two behaviour-cloning SVR baselines (one ``SVR`` per output dimension, on
   the periodic features ``[sin θ, cos θ, θ̇]``): a policy ``x -> u`` run in closed loop on the
   plant, and the paper's next-state regressor ``x -> x' - x`` rolled out recursively.
4. **Periodic evaluation.** A learned cost is a (non-periodic) Gaussian mixture over unwrapped
   states, but the task is ``2π``-periodic in ``θ``. We evaluate the density of the *wrapped*
   angle: ``J_per(θ, θ̇) = -log Σ_{j∈{-1,0,1}} Σ_k w_k exp(-J_k(wrap(θ) + 2πj, θ̇))``, i.e. the
   ensemble with every component replicated at ``θ ± 2π`` (:func:`periodic_ensemble`),
   evaluated at ``wrap(θ) ∈ [0, 2π)``. The images cover the training range (unwrapped angles
   in about ``[-2π, 4π)``), the result is smooth and periodic, and with ``j = 0`` alone it would
   ignore the demonstrations that were unwrapped past ``0`` or ``2π``.
5. **Control** (Figs. 11-13, Table 1): the library's one-step controller
   :func:`torch_eioc.control.lq_control`, ``u = argmin_u ½ uᵀ (R/λ) u + J_per(f(x) + B u)``,
   clamped to ``±u_max`` by the plant, with the *nominal* model (``b = 0.1``) in ``f`` whatever
   the plant's damping. A learned ``J*`` is a log-density, known only up to its scale relative
   to the control cost, so the temperature ``λ`` is chosen per model from ``temperatures`` by
   closed-loop imitation of the first ``n_calibration`` *training* demonstrations (training data
   only; the test trajectories and the ground truth are never used for it).
6. **Metrics.** Cost maps: the paper's reconstruction error (sum of absolute errors after
   subtracting each map's minimum, :func:`~torch_eioc.sim.pendulum.reconstruction_error`; it is
   not scale-free, and a log-density is in other units than the true cost), Pearson and
   Spearman correlations and the affine-fit error (scale-free). Trajectories: the time-averaged
   state distance to the optimal trajectory from the same initial state
   (:func:`~torch_eioc.sim.pendulum.trajectory_error`) and the accumulated true cost
   (:func:`~torch_eioc.sim.pendulum.accumulated_cost`) over ``n_test_rollouts`` test initial
   states. In Table 1 the reference is the optimal trajectory *of the perturbed plant*
   (value iteration re-solved with damping ``b``).
7. **Original data.** The same EIOC fit on the original authors' demonstrations
   (``tests/fixtures/pendulum-yin2016``, first ``n_train`` trajectories, first ``horizon``
   steps, the same noise), evaluated against our ground truth.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import torch

from recipes._report import save_figure
from torch_eioc import (
    CostToGoEnsemble,
    Demonstrations,
    EIOCConfig,
    EnsembleIOC,
    PassiveDynamics,
    QuadraticCostToGo,
)
from torch_eioc.control import lq_control, next_state_target, soft_min_control
from torch_eioc.sim import pendulum as pend

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "CONTROLLERS",
    "PAPER_TABLE1",
    "DampingResult",
    "MethodResult",
    "PendulumRecipeConfig",
    "PendulumReport",
    "SVRBaseline",
    "closed_loop",
    "fit_gmm",
    "main",
    "periodic_ensemble",
    "quick_config",
    "render_tables",
    "swung_up",
]

_TWO_PI = 2.0 * math.pi
_REPO = Path(__file__).resolve().parents[1]
_LEARNERS = ("EIOC", "MEIOC", "GMM")
# EIOC and MEIOC can coincide (see the report): MEIOC is drawn with large hollow markers.
_STYLES: dict[str, dict[str, object]] = {
    "EIOC": {"color": "C0", "marker": "o", "ms": 7},
    "MEIOC": {"color": "C1", "marker": "s", "mfc": "none", "ms": 11},
    "GMM": {"color": "C2", "marker": "^"},
}

#: Table 1 of the paper: damping -> (EIOC-15, SVR) trajectory errors, mean and std.
PAPER_TABLE1: dict[float, tuple[tuple[float, float], tuple[float, float]]] = {
    0.01: ((0.6866, 0.2556), (1.8162, 0.5114)),
    0.02: ((0.6644, 0.2388), (1.8161, 0.5113)),
    0.05: ((0.6112, 0.2011), (1.8160, 0.5111)),
    0.2: ((0.5703, 0.1308), (1.8156, 0.5095)),
    0.5: ((0.8829, 0.2481), (1.8156, 0.5067)),
    1.0: ((1.4477, 0.5833), (1.8179, 0.5001)),
}


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class PendulumRecipeConfig:
    """Settings of the pendulum recipe (defaults: the full run of section 6.1).

    Attributes:
        out_dir: Directory of the figures, ``table.md`` and ``metrics.json`` (relative paths
            are taken from the current directory).
        members: Ensemble sizes ``M`` (state-level trees) of Figs. 8, 10 and 12.
        table_members: ``M`` of the Table 1 model (the paper's EIOC-15).
        dampings: Plant dampings ``b`` of Table 1.
        n_trajectories: Demonstrations generated (training plus test).
        n_train: Training demonstrations (the rest are test trajectories).
        horizon: Steps per demonstration and per closed-loop rollout.
        noise_std: Standard deviation of the training-state noise.
        n_test_rollouts: Test initial states of the closed-loop experiments.
        n_calibration: Training demonstrations imitated to choose the control temperature.
        temperatures: Candidate control temperatures ``λ`` (positive).
        vi_n_theta: Angle nodes of the value-iteration grid (test states of the cost maps).
        vi_n_omega: Velocity nodes of the value-iteration grid.
        sigma2: Passive-noise scale ``σ²`` of the dynamics given to EIOC,
            ``Σ0 = σ² B Bᵀ + noise_floor·I`` (the default is the best of the sweep in
            ``recipes/pendulum_ablation.py``; ``σ² = 1`` correlates worse).
        noise_floor: Ridge of ``Σ0``; ``None`` takes ``2·noise_std²`` (the variance the state
            noise adds to ``θ' - θ - dt θ̇``).
        em_iters: EM iterations of EIOC/MEIOC.
        max_depth: Depth of the state-level trees.
        min_leaf: Minimum state pairs per leaf.
        reg: Covariance ridge of every local model (and ``reg_covar`` of the GMM).
        dtype: Dtype of the fits, ``"float32"`` or ``"float64"``.
        gmm_max_iter: EM iterations of the scikit-learn GMM.
        svr_pairs: Training pairs (random subset) of the SVR baselines.
        svr_c: ``C`` of the SVRs (features and targets are standardised).
        yin_path: Directory of the original demonstrations (relative paths are taken from the
            repository root); ``None`` skips that row.
        seed: Seed of the data, the forests, the GMM and the SVR subset.
        threads: ``torch.set_num_threads`` for the run (``None``: leave as is).
        plots: Write the figures (matplotlib, Agg backend).
    """

    out_dir: str = "results/pendulum"
    members: tuple[int, ...] = (5, 10, 20, 30, 50, 75)
    table_members: int = 15
    dampings: tuple[float, ...] = (0.01, 0.02, 0.05, 0.2, 0.5, 1.0)
    n_trajectories: int = 200
    n_train: int = 150
    horizon: int = 100
    noise_std: float = 0.02
    n_test_rollouts: int = 10
    n_calibration: int = 40
    temperatures: tuple[float, ...] = (100.0, 300.0, 1000.0, 3000.0)
    vi_n_theta: int = 51
    vi_n_omega: int = 51
    sigma2: float = 0.1
    noise_floor: float | None = 3e-4
    em_iters: int = 0
    max_depth: int = 3
    min_leaf: int = 5
    reg: float = 1e-3
    dtype: str = "float32"
    gmm_max_iter: int = 20
    svr_pairs: int = 3000
    svr_c: float = 1.0
    yin_path: str | None = "tests/fixtures/pendulum-yin2016"
    seed: int = 0
    threads: int | None = None
    plots: bool = True

    def __post_init__(self) -> None:
        """Validate the fields.

        Raises:
            ValueError: Naming the first invalid field.
        """
        if not self.members or any(m < 1 for m in self.members):
            raise ValueError(f"members must be a non-empty tuple of ints >= 1, got {self.members}")
        if self.table_members < 1:
            raise ValueError(f"table_members must be >= 1, got {self.table_members}")
        if not self.dampings or any(not (math.isfinite(b) and b >= 0) for b in self.dampings):
            raise ValueError(f"dampings must be non-negative and finite, got {self.dampings}")
        if not 2 <= self.n_train < self.n_trajectories:
            raise ValueError(
                f"n_train must be in [2, n_trajectories - 1] = [2, {self.n_trajectories - 1}], "
                f"got {self.n_train}"
            )
        if self.em_iters < 0:
            raise ValueError(f"em_iters must be >= 0, got {self.em_iters}")
        if self.noise_floor is not None and not self.noise_floor > 0:
            raise ValueError(f"noise_floor must be positive or None, got {self.noise_floor}")
        for name in ("horizon", "n_test_rollouts", "n_calibration", "svr_pairs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_test_rollouts > self.n_trajectories - self.n_train:
            raise ValueError(
                f"n_test_rollouts must not exceed the {self.n_trajectories - self.n_train} test "
                f"trajectories, got {self.n_test_rollouts}"
            )
        if self.n_calibration > self.n_train:
            raise ValueError(
                f"n_calibration must not exceed n_train={self.n_train}, got {self.n_calibration}"
            )
        if not self.temperatures or any(not t > 0 for t in self.temperatures):
            raise ValueError(f"temperatures must be positive, got {self.temperatures}")
        if self.vi_n_theta < 3 or self.vi_n_omega < 2:
            raise ValueError(
                f"vi_n_theta must be >= 3 and vi_n_omega >= 2, got {self.vi_n_theta} and "
                f"{self.vi_n_omega}"
            )
        for name in ("noise_std", "sigma2", "reg", "svr_c"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0) or (name != "noise_std" and value == 0):
                raise ValueError(f"{name} must be positive (noise_std non-negative), got {value}")
        if self.max_depth < 1 or self.min_leaf < 1 or self.gmm_max_iter < 1:
            raise ValueError(
                f"max_depth, min_leaf and gmm_max_iter must be >= 1, got {self.max_depth}, "
                f"{self.min_leaf}, {self.gmm_max_iter}"
            )
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1 or None, got {self.threads}")


def quick_config(**overrides: object) -> PendulumRecipeConfig:
    """A CI-sized configuration (about 20 s on one CPU core).

    Args:
        **overrides: Fields to change, e.g. ``out_dir``.

    Returns:
        The configuration: ``M ∈ {2, 5}``, Table 1 with ``M = 2`` and two dampings, 40
        demonstrations of 60 steps, a 21 x 21 value-iteration grid.
    """
    base = PendulumRecipeConfig(
        out_dir="results/pendulum-quick",
        members=(2, 5),
        table_members=2,
        dampings=(0.05, 0.5),
        n_trajectories=40,
        n_train=30,
        horizon=60,
        n_test_rollouts=4,
        n_calibration=4,
        temperatures=(300.0, 1000.0),
        vi_n_theta=21,
        vi_n_omega=21,
        em_iters=1,
        gmm_max_iter=5,
        svr_pairs=400,
    )
    return replace(base, **overrides)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- results
@dataclass
class MethodResult:
    """Metrics of one learned cost-to-go (or baseline).

    Attributes:
        method: ``"EIOC"``, ``"MEIOC"``, ``"GMM"``, ``"EIOC (yin2016 data)"``, ``"SVR policy"``,
            ``"SVR next-state"`` or ``"optimal"``.
        members: Ensemble size ``M`` (``None`` for the baselines without one).
        n_components: Number of Gaussian components ``K``.
        train_seconds: Wall time of the fit.
        reconstruction_error: Paper's cost-map error (sum over the grid after subtracting minima).
        pearson: Pearson correlation of the cost map with the ground truth.
        spearman: Spearman correlation of the cost map with the ground truth.
        affine_fit_error: Mean absolute error after the best affine map onto the ground truth.
        temperature: Control temperature ``λ`` chosen on the training demonstrations.
        trajectory_error: Mean over the test rollouts of the trajectory error (nominal plant).
        trajectory_error_std: Its standard deviation over the test rollouts.
        trajectory_error_median: Its median over the test rollouts (robust to the few
            rollouts that fail to swing up).
        accumulated_cost: Mean accumulated true cost of the test rollouts.
        accumulated_cost_std: Its standard deviation.
        control_seconds: Wall time of the closed-loop rollouts.
    """

    method: str
    members: int | None = None
    n_components: int | None = None
    train_seconds: float | None = None
    reconstruction_error: float | None = None
    pearson: float | None = None
    spearman: float | None = None
    affine_fit_error: float | None = None
    temperature: float | None = None
    trajectory_error: float | None = None
    trajectory_error_std: float | None = None
    trajectory_error_median: float | None = None
    accumulated_cost: float | None = None
    accumulated_cost_std: float | None = None
    control_seconds: float | None = None


@dataclass
class DampingResult:
    """One row of Table 1: trajectory errors (mean, std) under a perturbed plant damping.

    Attributes:
        damping: Plant damping ``b``.
        eioc: EIOC (``table_members`` members) in closed loop.
        meioc: MEIOC with the same members.
        svr_policy: SVR behaviour-cloning policy in closed loop.
        svr_next_state: SVR next-state regressor rolled out recursively (plant-independent).
        paper_eioc: The paper's EIOC-15 entry, if ``damping`` is one of the paper's values.
        paper_svr: The paper's SVR entry.
    """

    damping: float
    eioc: tuple[float, float]
    meioc: tuple[float, float]
    svr_policy: tuple[float, float]
    svr_next_state: tuple[float, float]
    paper_eioc: tuple[float, float] | None
    paper_svr: tuple[float, float] | None


@dataclass
class PendulumReport:
    """Everything :func:`main` measured.

    Attributes:
        config: The configuration (as a dict).
        ground_truth: Value-iteration report (``iterations``, ``residual``, ``converged``,
            ``seconds``).
        methods: Learned cost-to-go models (EIOC, MEIOC, GMM for every ``M``, the Table 1
            models and the original-data row).
        baselines: ``optimal`` (the value-iteration policy), ``SVR policy``, ``SVR next-state``.
        table1: Table 1 rows.
        controllers: Per controller on the Table-1 EIOC model at the nominal damping: its
            calibrated temperature, swing-ups (of the test starts), trajectory error.
        timings: Wall time of the stages in seconds.
        files: Paths of the written files.
    """

    config: dict[str, object]
    ground_truth: dict[str, float | int | bool]
    methods: list[MethodResult] = field(default_factory=list)
    baselines: list[MethodResult] = field(default_factory=list)
    table1: list[DampingResult] = field(default_factory=list)
    controllers: list[dict[str, float | int | str]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)

    def find(self, method: str, members: int | None = None) -> MethodResult:
        """The first result of ``method`` (with ``members`` if given).

        Args:
            method: Method name, e.g. ``"EIOC"``.
            members: Ensemble size to match, or ``None`` for any.

        Returns:
            The matching result.

        Raises:
            KeyError: If there is none.
        """
        for row in [*self.methods, *self.baselines]:
            if row.method == method and (members is None or row.members == members):
                return row
        raise KeyError(f"no result for method={method!r}, members={members}")

    def to_json(self) -> str:
        """The report as JSON (``NaN``-free: missing values are ``null``).

        Returns:
            A JSON document.
        """
        return json.dumps(asdict(self), indent=2)


# ---------------------------------------------------------------------------- building blocks
def periodic_ensemble(
    ensemble: CostToGoEnsemble, *, period: float = _TWO_PI, dim: int = 0, images: int = 1
) -> CostToGoEnsemble:
    """Replicate every component at ``± period`` along one state dimension.

    ``exp(-J_per)`` is the learned density summed over the periodic images,
    ``Σ_{j=-n..n} exp(-J*(x + j·period·e_dim))`` (up to the constant ``log(2n + 1)`` that the
    weight normalisation adds), i.e. the density of the wrapped coordinate. Evaluate it at
    wrapped states (``wrap_angle``) whose images stay within the range of the components.

    Args:
        ensemble: A learned ensemble with ``K`` components.
        period: Period of the coordinate (positive).
        dim: The periodic state dimension.
        images: Number ``n`` of images on either side (non-negative).

    Returns:
        An ensemble of ``(2n + 1) K`` detached components with the original modes and members.

    Raises:
        ValueError: On a non-positive period, a negative ``images`` or a bad ``dim``.
    """
    comps = ensemble.components
    if not period > 0 or images < 0 or not 0 <= dim < comps.dim:
        raise ValueError(
            f"period must be positive, images >= 0 and dim in [0, {comps.dim}), got {period}, "
            f"{images}, {dim}"
        )
    n_img = 2 * images + 1
    mean = comps.mean.detach()  # (K, D)
    shifts = period * torch.arange(-images, images + 1, dtype=mean.dtype, device=mean.device)
    offset = torch.zeros(n_img, comps.dim, dtype=mean.dtype, device=mean.device)
    offset[:, dim] = shifts
    means = (mean.unsqueeze(0) + offset.unsqueeze(1)).reshape(-1, comps.dim)  # (n K, D)
    return CostToGoEnsemble(
        QuadraticCostToGo(
            means,
            comps.scale_tril().detach().repeat(n_img, 1, 1),
            log_weights=comps.log_weights().detach().repeat(n_img),
            mode_index=comps.mode_index.repeat(n_img),
            member_index=comps.member_index.repeat(n_img),
            blocks=comps.blocks,
            scale_floor=comps.scale_floor,
        )
    )


def wrapped_states(x: torch.Tensor) -> torch.Tensor:
    """States ``(..., 2)`` with the angle mapped to ``[0, 2π)``."""
    return torch.stack([pend.wrap_angle(x[..., 0]), x[..., 1]], dim=-1)


def _control_dynamics(
    params: pend.PendulumParams, temperature: float, dtype: torch.dtype
) -> PassiveDynamics:
    """Nominal pendulum model with control weight ``R / λ`` (the controller's temperature)."""
    dyn = pend.pendulum_dynamics(params, dtype=dtype)
    return PassiveDynamics(
        partial(pend.pendulum_passive, params=params),
        dyn.B,
        dyn.R / temperature,
        noise_cov=dyn.noise_cov,
    )


Controller = Callable[[torch.Tensor], torch.Tensor]


def _rollout(
    controller: Controller, x0: torch.Tensor, horizon: int, plant: pend.PendulumParams
) -> pend.PendulumRollout:
    """Closed-loop rollout ``x_{t+1} = step(x_t, clamp(controller(x_t)))`` (loop over time)."""
    states, actions = [x0], []
    x = x0
    for _ in range(horizon):
        u = controller(x).to(x.dtype).clamp(-plant.u_max, plant.u_max)  # (..., 1)
        x = pend.pendulum_step(x, u, plant)
        states.append(x)
        actions.append(u)
    return pend.PendulumRollout(torch.stack(states, dim=-2), torch.stack(actions, dim=-2))


@torch.no_grad()
def closed_loop(
    ensemble: CostToGoEnsemble,
    x0: torch.Tensor,
    *,
    horizon: int,
    temperature: float,
    model: pend.PendulumParams,
    plant: pend.PendulumParams | None = None,
    controller: str = "lq_control",
) -> pend.PendulumRollout:
    """Roll out a one-step controller of a periodic ensemble on the pendulum.

    ``controller`` (all at the wrapped state, with control weight ``R/λ``, applied to
    ``plant`` and clamped by it):

    * ``"lq_control"`` (the tables' controller): ``argmin_u ½ uᵀ (R/λ) u + J_per(f(x_t) + B u)``
      (:func:`torch_eioc.control.lq_control`, eq. 6 with the whole ensemble);
    * ``"soft_min"``: eq. (11), ``u = -(R/λ)⁻¹ Bᵀ ∇J_per(f(x))``
      (:func:`~torch_eioc.control.soft_min_control`, explicit);
    * ``"next_state"``: the control of the MAP next state of eq. (3)
      (:func:`~torch_eioc.control.next_state_target`).

    Args:
        ensemble: A periodic ensemble (see :func:`periodic_ensemble`) over ``[θ, θ̇]``.
        x0: Initial states ``(..., 2)``.
        horizon: Number of steps ``T``.
        temperature: Control temperature ``λ`` (positive).
        model: Parameters of the controller's passive model ``f``.
        plant: Parameters of the simulated plant (default: ``model``).
        controller: One of :data:`CONTROLLERS` (see above).

    Returns:
        States ``(..., T+1, 2)`` (dtype of ``x0``, angles unwrapped) and torques ``(..., T, 1)``.
    """
    plant = model if plant is None else plant
    dtype = ensemble.components.mean.dtype
    dyn = _control_dynamics(model, temperature, dtype)

    def policy(x: torch.Tensor) -> torch.Tensor:
        xw = wrapped_states(x).to(dtype)
        if controller == "lq_control":
            return lq_control(ensemble, dyn, xw)
        if controller == "soft_min":
            return soft_min_control(ensemble, dyn, xw)
        return next_state_target(ensemble, dyn, xw).u

    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    return _rollout(policy, x0, horizon, plant)


#: The controllers compared on the Table-1 model (see :func:`closed_loop`).
CONTROLLERS = ("lq_control", "soft_min", "next_state")


def swung_up(
    states: torch.Tensor, *, tol_angle: float = 0.3, tol_speed: float = 1.0
) -> torch.Tensor:
    """Whether a rollout ends upright.

    Upright: the last 10 states within ``tol_angle`` rad of ``θ = π`` and ``tol_speed`` rad/s
    of rest.

    Args:
        states: Rollouts ``(..., T+1, 2)``.
        tol_angle: Angle tolerance (rad).
        tol_speed: Speed tolerance (rad/s).

    Returns:
        Bool ``(...)``.
    """
    tail = states[..., -10:, :]
    angle = pend.angle_difference(tail[..., 0], torch.full_like(tail[..., 0], math.pi)).abs()
    return ((angle < tol_angle) & (tail[..., 1].abs() < tol_speed)).all(-1)


def fit_gmm(
    x_next: torch.Tensor, n_components: int, *, reg: float, max_iter: int, seed: int
) -> CostToGoEnsemble:
    """A plain scikit-learn ``GaussianMixture`` over next states, as a one-member ensemble.

    Args:
        x_next: Training next states ``(P, D)``.
        n_components: Number of components ``K``.
        reg: ``reg_covar`` of the mixture.
        max_iter: EM iterations.
        seed: ``random_state`` of the k-means++ initialisation.

    Returns:
        The mixture as a :class:`CostToGoEnsemble` (dtype and device of ``x_next``).
    """
    import warnings

    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    gmm = GaussianMixture(
        n_components,
        covariance_type="full",
        reg_covar=reg,
        max_iter=max_iter,
        init_params="k-means++",
        random_state=seed,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm.fit(x_next.detach().cpu().double().numpy())

    def conv(a: npt.NDArray[np.float64]) -> torch.Tensor:
        return torch.as_tensor(a, dtype=x_next.dtype, device=x_next.device)

    comps = QuadraticCostToGo.from_moments(
        conv(gmm.means_), conv(gmm.covariances_), conv(gmm.weights_)
    )
    return CostToGoEnsemble(comps)


def _features(x: torch.Tensor) -> npt.NDArray[np.float64]:
    """Periodic features ``[sin θ, cos θ, θ̇]`` ``(..., 3)`` of states ``(..., 2)``."""
    x = x.detach().cpu().double()
    return torch.stack([x[..., 0].sin(), x[..., 0].cos(), x[..., 1]], dim=-1).numpy()


class SVRBaseline:
    """Behaviour cloning by support vector regression (the paper's SVR baseline).

    One RBF ``SVR`` per output dimension on standardised features ``[sin θ, cos θ, θ̇]`` and
    standardised targets: a policy ``x -> u`` and a next-state regressor ``x -> x' - x``.
    """

    def __init__(self, c: float = 1.0) -> None:
        """Create an unfitted baseline.

        Args:
            c: ``C`` of every SVR.
        """
        self.c = c
        self._policy: object | None = None
        self._next: list[object] = []

    def _regressor(self) -> object:
        from sklearn.compose import TransformedTargetRegressor
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVR

        return TransformedTargetRegressor(
            make_pipeline(StandardScaler(), SVR(C=self.c)), transformer=StandardScaler()
        )

    def fit(self, x: torch.Tensor, x_next: torch.Tensor, u: torch.Tensor) -> SVRBaseline:
        """Fit both regressors.

        Args:
            x: States ``(P, 2)``.
            x_next: Next states ``(P, 2)``.
            u: Torques ``(P, 1)``.

        Returns:
            ``self``.
        """
        feats = _features(x)
        self._policy = self._regressor()
        self._policy.fit(feats, u[:, 0].detach().cpu().double().numpy())  # type: ignore[attr-defined]
        delta = (x_next - x).detach().cpu().double().numpy()
        self._next = []
        for d in range(delta.shape[1]):
            reg = self._regressor()
            reg.fit(feats, delta[:, d])  # type: ignore[attr-defined]
            self._next.append(reg)
        return self

    def policy(self, x: torch.Tensor) -> torch.Tensor:
        """Predicted torques.

        Args:
            x: States ``(..., 2)``.

        Returns:
            Torques ``(..., 1)`` (dtype and device of ``x``).

        Raises:
            RuntimeError: If the baseline is not fitted.
        """
        if self._policy is None:
            raise RuntimeError("SVRBaseline.policy called before fit")
        feats = _features(x)
        out = self._policy.predict(feats.reshape(-1, 3))  # type: ignore[attr-defined]
        return torch.as_tensor(out, dtype=x.dtype, device=x.device).reshape(*x.shape[:-1], 1)

    def predict_trajectory(self, x0: torch.Tensor, horizon: int) -> torch.Tensor:
        """Recursive next-state prediction ``x_{t+1} = x_t + SVR(x_t)`` (ignores the plant).

        Args:
            x0: Initial states ``(..., 2)``.
            horizon: Number of steps ``T``.

        Returns:
            States ``(..., T+1, 2)``.

        Raises:
            RuntimeError: If the baseline is not fitted.
        """
        if not self._next:
            raise RuntimeError("SVRBaseline.predict_trajectory called before fit")
        states = [x0]
        x = x0
        for _ in range(horizon):
            feats = _features(x).reshape(-1, 3)
            delta = np.stack([m.predict(feats) for m in self._next], axis=-1)  # type: ignore[attr-defined]
            x = x + torch.as_tensor(delta, dtype=x.dtype, device=x.device).reshape(x.shape)
            states.append(x)
        return torch.stack(states, dim=-2)


# ---------------------------------------------------------------------------- experiment parts
@dataclass
class _Setup:
    """Data and ground truth shared by all parts of the run."""

    cfg: PendulumRecipeConfig
    params: pend.PendulumParams
    vi: pend.ValueIterationResult
    grid: torch.Tensor  # (G, 2) test states (the VI nodes)
    truth: torch.Tensor  # (G,)
    train: Demonstrations
    test: Demonstrations
    dynamics: PassiveDynamics
    fit_dtype: torch.dtype


def _vi_config(cfg: PendulumRecipeConfig) -> pend.ValueIterationConfig:
    return pend.ValueIterationConfig(n_theta=cfg.vi_n_theta, n_omega=cfg.vi_n_omega, progress=False)


def _setup(cfg: PendulumRecipeConfig, timings: dict[str, float]) -> _Setup:
    start = time.perf_counter()
    params = pend.PendulumParams()
    vi = pend.value_iteration(params, _vi_config(cfg))
    timings["value_iteration"] = time.perf_counter() - start
    theta, omega = torch.meshgrid(vi.theta_grid, vi.omega_grid, indexing="ij")
    grid = torch.stack([theta, omega], dim=-1).reshape(-1, 2)  # (G, 2)
    gen = torch.Generator().manual_seed(cfg.seed)
    train, test = pend.generate_demonstrations(
        params,
        vi,
        n_trajectories=cfg.n_trajectories,
        horizon=cfg.horizon,
        noise_std=cfg.noise_std,
        n_train=cfg.n_train,
        generator=gen,
    )
    # Σ0 = σ² B Bᵀ + floor·I with the floor explaining the state noise (about 2 s² per pair).
    floor = max(2.0 * cfg.noise_std**2, 1e-6) if cfg.noise_floor is None else cfg.noise_floor
    dynamics = pend.pendulum_dynamics(params, sigma2=cfg.sigma2, floor=floor)
    fit_dtype = torch.float32 if cfg.dtype == "float32" else torch.float64
    return _Setup(cfg, params, vi, grid, vi.value.reshape(-1), train, test, dynamics, fit_dtype)


def _map_metrics(setup: _Setup, ensemble: CostToGoEnsemble, row: MethodResult) -> torch.Tensor:
    """Fill the cost-map metrics of ``row``; returns the map ``(n_theta, n_omega)``."""
    with torch.no_grad():
        learned = ensemble.cost(wrapped_states(setup.grid).to(setup.fit_dtype)).double()  # (G,)
    row.reconstruction_error = float(pend.reconstruction_error(learned, setup.truth))
    row.pearson = float(pend.pearson(learned, setup.truth))
    row.spearman = float(pend.spearman(learned, setup.truth))
    row.affine_fit_error = float(pend.affine_fit_error(learned, setup.truth))
    return learned.reshape(setup.vi.value.shape)


def _calibrate(setup: _Setup, ensemble: CostToGoEnsemble, controller: str = "lq_control") -> float:
    """Temperature with the smallest closed-loop imitation error on training demonstrations."""
    cfg = setup.cfg
    demos = setup.train.states[: cfg.n_calibration]  # (C, T+1, 2), noisy training states
    errors = []
    for temp in cfg.temperatures:
        roll = closed_loop(
            ensemble,
            demos[:, 0],
            horizon=cfg.horizon,
            temperature=temp,
            model=setup.params,
            controller=controller,
        )
        errors.append(float(pend.trajectory_error(roll.states, demos).mean()))
    return cfg.temperatures[int(np.argmin(errors))]


def _trajectory_metrics(
    row: MethodResult,
    roll: pend.PendulumRollout,
    reference: torch.Tensor,
    params: pend.PendulumParams,
    seconds: float,
) -> None:
    err = pend.trajectory_error(roll.states, reference)
    cost = pend.accumulated_cost(roll.states, roll.actions, params)
    row.trajectory_error, row.trajectory_error_std = float(err.mean()), float(err.std())
    row.trajectory_error_median = float(err.median())
    row.accumulated_cost, row.accumulated_cost_std = float(cost.mean()), float(cost.std())
    row.control_seconds = seconds


def _evaluate_model(
    setup: _Setup,
    ensemble: CostToGoEnsemble,
    row: MethodResult,
    x0: torch.Tensor,
    reference: torch.Tensor,
) -> tuple[CostToGoEnsemble, torch.Tensor, pend.PendulumRollout]:
    """Cost-map and closed-loop metrics of one model; returns (periodic ensemble, map, rollout)."""
    periodic = periodic_ensemble(ensemble)
    cost_map = _map_metrics(setup, periodic, row)
    row.temperature = _calibrate(setup, periodic)
    start = time.perf_counter()
    roll = closed_loop(
        periodic, x0, horizon=setup.cfg.horizon, temperature=row.temperature, model=setup.params
    )
    _trajectory_metrics(row, roll, reference, setup.params, time.perf_counter() - start)
    return periodic, cost_map, roll


def _fit(
    setup: _Setup,
    learner: str,
    members: int,
    demos: Demonstrations | None = None,
    n_components: int | None = None,
) -> tuple[CostToGoEnsemble, float]:
    """Fit one learner with ``members`` trees; returns the ensemble and the fit time.

    The GMM gets ``n_components`` components (those of the EIOC ensemble of the same ``M``).
    """
    cfg = setup.cfg
    demos = setup.train if demos is None else demos
    eioc_cfg = EIOCConfig(
        state_trees=members,
        max_depth=cfg.max_depth,
        min_leaf=cfg.min_leaf,
        reg=cfg.reg,
        em_iters=cfg.em_iters,
        seed=cfg.seed,
        dtype=cfg.dtype,
    )
    if learner == "GMM":
        import sklearn.mixture  # noqa: F401  (import time is not training time)
    start = time.perf_counter()
    if learner == "GMM":
        if n_components is None:
            raise ValueError("the GMM needs n_components (that of the EIOC ensemble)")
        _, x_next = demos.state_pairs()
        ens = fit_gmm(
            x_next.to(setup.fit_dtype),
            n_components,
            reg=cfg.reg,
            max_iter=cfg.gmm_max_iter,
            seed=cfg.seed,
        )
    else:
        dyn = setup.dynamics if learner == "EIOC" else None
        ens, _ = EnsembleIOC(eioc_cfg).fit(demos, dyn)
    return ens, time.perf_counter() - start


# ---------------------------------------------------------------------------- main
def main(cfg: PendulumRecipeConfig) -> PendulumReport:
    """Run the whole section-6.1 experiment and write figures, ``table.md`` and ``metrics.json``.

    Args:
        cfg: Settings.

    Returns:
        The report (also written to ``cfg.out_dir/metrics.json``).
    """
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    setup = _setup(cfg, timings)
    report = PendulumReport(
        config=asdict(cfg),
        ground_truth={
            "iterations": setup.vi.iterations,
            "residual": setup.vi.residual,
            "converged": setup.vi.converged,
            "seconds": timings["value_iteration"],
        },
    )
    n_test = cfg.n_test_rollouts
    x0 = setup.test.states[:n_test, 0]  # (n, 2)
    reference = setup.test.states[:n_test]  # (n, T+1, 2) optimal, nominal plant
    assert setup.test.actions is not None
    optimal = MethodResult("optimal")
    _trajectory_metrics(
        optimal,
        pend.PendulumRollout(reference, setup.test.actions[:n_test]),
        reference,
        setup.params,
        0.0,
    )
    report.baselines.append(optimal)

    # Learned cost-to-go models for every M (Figs. 8, 10, 12, 13).
    t0 = time.perf_counter()
    maps: dict[tuple[str, int], torch.Tensor] = {}
    periodic: dict[tuple[str, int], CostToGoEnsemble] = {}
    rollouts: dict[tuple[str, int], pend.PendulumRollout] = {}
    all_members = sorted({*cfg.members, cfg.table_members})
    for members in all_members:
        n_comp: int | None = None
        for learner in _LEARNERS:
            if learner == "GMM" and members not in cfg.members:
                continue
            ens, seconds = _fit(setup, learner, members, n_components=n_comp)
            n_comp = ens.n_components if learner == "EIOC" else n_comp
            row = MethodResult(
                learner, members=members, n_components=ens.n_components, train_seconds=seconds
            )
            key = (learner, members)
            periodic[key], maps[key], rollouts[key] = _evaluate_model(
                setup, ens, row, x0, reference
            )
            report.methods.append(row)
    timings["learned_models"] = time.perf_counter() - t0

    # SVR baselines.
    import sklearn.svm  # noqa: F401  (import time is not training time)

    t0 = time.perf_counter()
    x, x_next = setup.train.state_pairs()
    assert setup.train.actions is not None
    u = setup.train.actions.reshape(-1, 1)
    gen = torch.Generator().manual_seed(cfg.seed)
    subset = torch.randperm(x.shape[0], generator=gen)[: cfg.svr_pairs]
    svr = SVRBaseline(cfg.svr_c).fit(x[subset], x_next[subset], u[subset])
    svr_seconds = time.perf_counter() - t0
    row = MethodResult("SVR policy", train_seconds=svr_seconds)
    start = time.perf_counter()
    svr_roll = _rollout(svr.policy, x0, cfg.horizon, setup.params)
    _trajectory_metrics(row, svr_roll, reference, setup.params, time.perf_counter() - start)
    report.baselines.append(row)
    row = MethodResult("SVR next-state", train_seconds=svr_seconds)
    start = time.perf_counter()
    svr_states = svr.predict_trajectory(x0, cfg.horizon)
    err = pend.trajectory_error(svr_states, reference)
    row.trajectory_error, row.trajectory_error_std = float(err.mean()), float(err.std())
    row.trajectory_error_median = float(err.median())
    row.control_seconds = time.perf_counter() - start
    report.baselines.append(row)
    timings["svr"] = time.perf_counter() - t0

    # Table 1: perturbed plant damping.
    t0 = time.perf_counter()
    temps = {name: report.find(name, cfg.table_members).temperature for name in ("EIOC", "MEIOC")}
    report.table1 = _table1(setup, periodic, temps, svr, x0)
    timings["table1"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report.controllers = _controllers(setup, periodic[("EIOC", cfg.table_members)], x0, reference)
    timings["controllers"] = time.perf_counter() - t0

    # The original authors' demonstrations.
    if cfg.yin_path is not None:
        t0 = time.perf_counter()
        report.methods.append(_yin_row(setup))
        timings["yin2016"] = time.perf_counter() - t0

    timings["total"] = time.perf_counter() - t_start
    report.timings = timings
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.plots:
        report.files.extend(_plots(setup, report, maps, rollouts, svr_states, out))
    table = out / "table.md"
    table.write_text(render_tables(report))
    metrics = out / "metrics.json"
    report.files.extend([str(table), str(metrics)])
    metrics.write_text(report.to_json())
    return report


def _table1(
    setup: _Setup,
    periodic: dict[tuple[str, int], CostToGoEnsemble],
    temps: dict[str, float | None],
    svr: SVRBaseline,
    x0: torch.Tensor,
) -> list[DampingResult]:
    """Table 1 rows: the Table-1 models on plants with other dampings.

    The controllers keep the nominal model and their calibrated temperature; the reference is
    the optimal trajectory of each perturbed plant.
    """
    cfg = setup.cfg
    rows = []
    svr_states = svr.predict_trajectory(x0, cfg.horizon)
    for damping in cfg.dampings:
        plant = replace(setup.params, b=damping)
        vi_b = pend.value_iteration(plant, _vi_config(cfg))
        reference = pend.rollout(vi_b, x0, cfg.horizon, plant).states  # optimal for the plant

        def stats(states: torch.Tensor, ref: torch.Tensor = reference) -> tuple[float, float]:
            err = pend.trajectory_error(states, ref)
            return float(err.mean()), float(err.std())

        learned = {}
        for name in ("EIOC", "MEIOC"):
            roll = closed_loop(
                periodic[(name, cfg.table_members)],
                x0,
                horizon=cfg.horizon,
                temperature=float(temps[name] or cfg.temperatures[0]),
                model=setup.params,
                plant=plant,
            )
            learned[name] = stats(roll.states)
        svr_roll = _rollout(svr.policy, x0, cfg.horizon, plant)
        paper = PAPER_TABLE1.get(damping)
        rows.append(
            DampingResult(
                damping=damping,
                eioc=learned["EIOC"],
                meioc=learned["MEIOC"],
                svr_policy=stats(svr_roll.states),
                svr_next_state=stats(svr_states),
                paper_eioc=None if paper is None else paper[0],
                paper_svr=None if paper is None else paper[1],
            )
        )
    return rows


def _controllers(
    setup: _Setup, model: CostToGoEnsemble, x0: torch.Tensor, reference: torch.Tensor
) -> list[dict[str, float | int | str]]:
    """Every controller of :data:`CONTROLLERS` on one model, each with its own temperature."""
    rows: list[dict[str, float | int | str]] = [
        {
            "controller": "optimal (value iteration)",
            "temperature": float("nan"),
            "swung_up": int(swung_up(reference).sum()),
            "starts": int(x0.shape[0]),
            "trajectory_error": 0.0,
            "trajectory_error_std": 0.0,
        }
    ]
    for name in CONTROLLERS:
        temp = _calibrate(setup, model, name)
        roll = closed_loop(
            model, x0, horizon=setup.cfg.horizon, temperature=temp, model=setup.params,
            controller=name,
        )  # fmt: skip
        err = pend.trajectory_error(roll.states, reference)
        rows.append(
            {
                "controller": name,
                "temperature": temp,
                "swung_up": int(swung_up(roll.states).sum()),
                "starts": int(x0.shape[0]),
                "trajectory_error": float(err.mean()),
                "trajectory_error_std": float(err.std()),
            }
        )
    return rows


def _yin_row(setup: _Setup) -> MethodResult:
    """EIOC with ``max(members)`` trees on the original demonstrations."""
    cfg = setup.cfg
    assert cfg.yin_path is not None
    path = Path(cfg.yin_path)
    path = path if path.is_absolute() else _REPO / path
    states = pend.load_yin2016_demonstrations(path)  # (200, 201, 2)
    if states.shape[1] < cfg.horizon + 1 or states.shape[0] < cfg.n_train + cfg.n_test_rollouts:
        raise ValueError(
            f"the original demonstrations {tuple(states.shape)} are too short for horizon="
            f"{cfg.horizon} or too few for n_train + n_test_rollouts"
        )
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    train = states[: cfg.n_train, : cfg.horizon + 1]
    noise = torch.randn(train.shape, dtype=train.dtype, generator=gen)
    demos = Demonstrations(states=train + cfg.noise_std * noise)
    members = max(cfg.members)
    ens, seconds = _fit(setup, "EIOC", members, demos)
    row = MethodResult(
        "EIOC (yin2016 data)", members=members, n_components=ens.n_components,
        train_seconds=seconds,
    )  # fmt: skip
    x0 = states[cfg.n_train : cfg.n_train + cfg.n_test_rollouts, 0]
    reference = pend.rollout(setup.vi, x0, cfg.horizon, setup.params).states
    yin_setup = replace(setup, train=demos)
    _evaluate_model(yin_setup, ens, row, x0, reference)
    return row


# ---------------------------------------------------------------------------- reporting
def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _pm(pair: tuple[float, float] | None) -> str:
    return "-" if pair is None else f"{pair[0]:.4f} ± {pair[1]:.4f}"


def render_tables(report: PendulumReport) -> str:
    """Markdown tables of the report: Table 1 beside the paper's, then all models.

    Args:
        report: A report from :func:`main`.

    Returns:
        Markdown text.
    """
    cfg = report.config
    lines = [
        "# Inverted pendulum (section 6.1)",
        "",
        f"Table 1: trajectory error (mean ± std over {cfg['n_test_rollouts']} test initial "
        f"states, {cfg['horizon']} steps) under perturbed plant damping; the cost is learned "
        f"from b = 0.1 demonstrations, M = {cfg['table_members']}; reference: the optimal "
        "trajectory of the perturbed plant.",
        "",
        "| damping b | EIOC (ours) | MEIOC (ours) | SVR policy (ours) | SVR next-state (ours) "
        "| EIOC-15 (paper) | SVR (paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in report.table1:
        lines.append(
            f"| {r.damping:g} | {_pm(r.eioc)} | {_pm(r.meioc)} | {_pm(r.svr_policy)} | "
            f"{_pm(r.svr_next_state)} | {_pm(r.paper_eioc)} | {_pm(r.paper_svr)} |"
        )
    lines += [
        "",
        f"Controllers on the Table-1 EIOC model (M = {cfg['table_members']}), nominal plant; "
        "each with its own temperature λ calibrated on training demonstrations. Swing-up: the "
        "last 10 states within 0.3 rad of upright and 1 rad/s of rest.",
        "",
        "| controller | λ | swung up | traj. error |",
        "|---|---|---|---|",
    ]
    for c in report.controllers:
        lines.append(
            f"| {c['controller']} | {c['temperature']:g} | {c['swung_up']} / {c['starts']} | "
            f"{float(c['trajectory_error']):.3f} ± {float(c['trajectory_error_std']):.3f} |"
        )
    lines += [
        "",
        "Cost maps (on the value-iteration grid) and closed-loop control on the nominal plant "
        "(b = 0.1).",
        "",
        "| method | M | K | train s | rec. error | Pearson | Spearman | affine err | λ "
        "| traj. error | traj. median | acc. cost | control s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in [*report.methods, *report.baselines]:
        traj = (
            "-"
            if m.trajectory_error is None
            else f"{m.trajectory_error:.3f} ± {_fmt(m.trajectory_error_std)}"
        )
        cost = (
            "-"
            if m.accumulated_cost is None
            else f"{m.accumulated_cost:.2f} ± {_fmt(m.accumulated_cost_std, 2)}"
        )
        lines.append(
            f"| {m.method} | {m.members if m.members is not None else '-'} | "
            f"{m.n_components if m.n_components is not None else '-'} | "
            f"{_fmt(m.train_seconds, 2)} | {_fmt(m.reconstruction_error, 0)} | "
            f"{_fmt(m.pearson)} | {_fmt(m.spearman)} | {_fmt(m.affine_fit_error)} | "
            f"{_fmt(m.temperature, 0)} | {traj} | {_fmt(m.trajectory_error_median)} | {cost} | "
            f"{_fmt(m.control_seconds, 2)} |"
        )
    lines += [
        "",
        "Timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in report.timings.items()),
        "",
        "Notes: learned costs are evaluated at the wrapped angle with their images at θ ± 2π "
        "(`periodic_ensemble`); rec. error is the paper's metric (sum over the grid after "
        "subtracting minima, not scale-free: a learned J* is a log-density); λ is the control "
        "temperature chosen by closed-loop imitation of training demonstrations; traj. error is "
        "mean ± std over the test initial states against the optimal trajectory; the SVR "
        "next-state rollout ignores the plant. See the docstring of recipes/pendulum.py.",
    ]
    return "\n".join(lines) + "\n"


def _num(value: float | None) -> float:
    return math.nan if value is None else value


def _shift_to_goal(states: torch.Tensor) -> torch.Tensor:
    """Shift each trajectory ``(..., T+1, 2)`` by a multiple of ``2π`` so it ends near ``π``."""
    k = torch.round((states[..., -1:, 0] - math.pi) / _TWO_PI)  # (..., 1)
    return torch.stack([states[..., 0] - _TWO_PI * k, states[..., 1]], dim=-1)


def _plots(
    setup: _Setup,
    report: PendulumReport,
    maps: dict[tuple[str, int], torch.Tensor],
    rollouts: dict[tuple[str, int], pend.PendulumRollout],
    svr_states: torch.Tensor,
    out: Path,
) -> list[str]:
    """Write Figs. 8, 10, 11, 12 and 13; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = setup.cfg
    extent = (0.0, _TWO_PI, -float(setup.vi.omega_grid[-1]), float(setup.vi.omega_grid[-1]))
    files = []

    def show(ax: Axes, table: torch.Tensor, title: str) -> None:
        img = (table - table.min()).T.numpy()
        ax.imshow(img, origin="lower", extent=extent, aspect="auto", cmap="viridis")
        ax.set_title(title)
        ax.set_xlabel("θ (rad)")
        ax.set_ylabel("θ̇ (rad/s)")

    # Fig. 8: cost maps for every M (plus the ground truth, Fig. 7b).
    panels = [("ground truth (value iteration)", setup.vi.value)]
    for m in cfg.members:
        row = report.find("EIOC", m)
        panels.append((f"EIOC M = {m} (Pearson {row.pearson:.2f})", maps[("EIOC", m)]))
    ncol = min(4, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.5 * nrow), squeeze=False)
    for ax, (title, table) in zip(axes.flat, panels, strict=False):
        show(ax, table, title)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig08_cost_maps.png"))

    # Fig. 10: cost-map errors and training time vs M.
    fig, axes = plt.subplots(1, 4, figsize=(18, 3.8))
    for learner, style in _STYLES.items():
        rows = [report.find(learner, m) for m in cfg.members]
        ms = list(cfg.members)
        axes[0].plot(ms, [r.reconstruction_error for r in rows], **style, label=learner)
        axes[1].plot(ms, [r.pearson for r in rows], **style, label=f"{learner} Pearson")
        axes[1].plot(ms, [r.spearman for r in rows], **style, ls="--", label=f"{learner} Spearman")
        axes[2].plot(ms, [r.affine_fit_error for r in rows], **style, label=learner)
        axes[3].plot(ms, [r.train_seconds for r in rows], **style, label=learner)
    titles = (
        "reconstruction error (paper metric)",
        "correlation with ground truth",
        "affine-fit error",
        "training time (s)",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xlabel("M (ensemble members)")
        ax.set_title(title)
        ax.legend(fontsize=7)
    axes[3].set_yscale("log")
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig10_error_time.png"))

    # Fig. 11: closed-loop trajectories of EIOC (largest M) vs the optimal ones.
    m_best = max(cfg.members)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    table = maps[("EIOC", m_best)]
    theta = setup.vi.theta_grid.numpy()
    omega = setup.vi.omega_grid.numpy()
    ax.contour(theta, omega, (table - table.min()).T.numpy(), levels=15, cmap="viridis")
    learned = _shift_to_goal(rollouts[("EIOC", m_best)].states)
    optimal = _shift_to_goal(setup.test.states[: cfg.n_test_rollouts])
    svr_shift = _shift_to_goal(svr_states)
    for i in range(learned.shape[0]):
        ax.plot(optimal[i, :, 0], optimal[i, :, 1], "k-", lw=1, label="optimal" if i == 0 else None)
        ax.plot(
            learned[i, :, 0],
            learned[i, :, 1],
            "r-",
            lw=1,
            label=f"EIOC M={m_best}" if i == 0 else None,
        )
        ax.plot(learned[i, -1, 0], learned[i, -1, 1], "r*", ms=9)
        ax.plot(learned[i, 0, 0], learned[i, 0, 1], "ko", ms=4)
        ax.plot(
            svr_shift[i, :, 0], svr_shift[i, :, 1], ls="--", color="gray", lw=0.8,
            label="SVR next-state" if i == 0 else None,
        )  # fmt: skip
    ax.set_xlabel("θ (rad)")
    ax.set_ylabel("θ̇ (rad/s)")
    ax.set_title("closed-loop trajectories from test initial states")
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig11_trajectories.png"))

    # Fig. 12: trajectory error (and control time) vs M, with the SVR baselines.
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for learner, style in _STYLES.items():
        rows = [report.find(learner, m) for m in cfg.members]
        axes[0].errorbar(
            list(cfg.members),
            [r.trajectory_error for r in rows],
            yerr=[r.trajectory_error_std for r in rows],
            capsize=3,
            label=learner,
            **style,
        )
        axes[1].plot(list(cfg.members), [r.control_seconds for r in rows], **style, label=learner)
    for name, line in (("SVR policy", ":"), ("SVR next-state", "-.")):
        base = report.find(name)
        axes[0].axhline(_num(base.trajectory_error), ls=line, color="gray", label=name)
        axes[1].axhline(_num(base.control_seconds), ls=line, color="gray", label=name)
    axes[0].set_title("trajectory error vs optimal (nominal plant)")
    axes[1].set_title("closed-loop prediction time (s)")
    for ax in axes:
        ax.set_xlabel("M (ensemble members)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig12_trajectory_error.png"))

    # Fig. 13: accumulated true cost.
    rows = [report.find("optimal")]
    rows += [report.find("EIOC", m) for m in cfg.members]
    rows += [report.find("MEIOC", m_best), report.find("GMM", m_best), report.find("SVR policy")]
    labels = [r.method if r.members is None else f"{r.method} M={r.members}" for r in rows]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.8 * len(rows)), 4))
    ax.bar(
        range(len(rows)),
        [_num(r.accumulated_cost) for r in rows],
        yerr=[_num(r.accumulated_cost_std) for r in rows],
        capsize=3,
        color=["k"] + ["C0"] * len(cfg.members) + ["C1", "C2", "gray"],
    )
    ax.set_xticks(range(len(rows)), labels, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("accumulated true cost")
    ax.set_title("accumulated true cost of the test rollouts (nominal plant)")
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig13_accumulated_cost.png"))
    return files


def _parse(argv: Sequence[str] | None = None) -> PendulumRecipeConfig:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized run (< 60 s)")
    parser.add_argument("--out-dir", default=None, help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    cfg = quick_config() if args.quick else PendulumRecipeConfig()
    changes: dict[str, object] = {"seed": args.seed, "threads": args.threads}
    if args.out_dir is not None:
        changes["out_dir"] = args.out_dir
    return replace(cfg, **changes)  # type: ignore[arg-type]


if __name__ == "__main__":
    report = main(_parse())
    print(render_tables(report))
