"""Fuzz suite of the public API (issue 12) and the package's dtype rule (issue 13, item 2).

Four parts, all table-driven:

1. **Bad calls.** Every public entry point of ``torch_eioc``, ``torch_eioc.data``,
   ``torch_eioc.sim`` and the LeRobot integration is fed bad types, bad shapes, non-finite
   values, out-of-range values and empty inputs; every case asserts the exact error class and
   that the message *starts with* the argument (or field, or state-dict key) as the user wrote
   it. Configuration dataclasses are fuzzed field by field from their own validation tables.
2. **Corrupted checkpoints.** State dicts with NaN, out-of-range indices, wrong shapes or
   missing keys, and truncated / deleted ``model.safetensors`` files: the error names the key or
   the file, and the module is left exactly as it was (bitwise).
3. **Valid but extreme inputs**, checked against float64 oracles computed independently (scipy
   densities, closed-form LQ control, the discrete algebraic Riccati equation): far states,
   integer inputs, tiny covariances, huge cost offsets, mixed dtypes.
4. **Hypothesis** where the input space is large: any non-int for an int field, any finite
   state for the ensemble and the policy.

``test_case_count`` checks that parts 1 and 2 hold at least 150 cases.
"""

from __future__ import annotations

import copy
import re
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import random_ensemble
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are
from scipy.special import logsumexp as np_logsumexp
from scipy.stats import multivariate_normal

from torch_eioc import (
    CostToGoEnsemble,
    Demonstrations,
    EIOCConfig,
    EIOCPolicy,
    EnsembleIOC,
    FiniteHorizonLQR,
    LinearDynamics,
    ModeBeliefFilter,
    PassiveDynamics,
    QuadraticCostToGo,
    RandomSubspaceForest,
    adjusted_rand_index,
    align_to_phase,
    append_phase,
    kmeans,
    log_partition,
    lq_control,
    maxent_log_likelihood,
    maxent_lower_bound,
    next_state_target,
    phase_augmented_dynamics,
    phase_lqr_costs,
    quadratic_at_phase,
    soft_min_control,
    solve_lqr,
    spectral_clustering,
    transition_log_likelihood,
    transition_moments,
    weighted_moments,
)
from torch_eioc.data import load_demonstrations, save_demonstrations
from torch_eioc.learn import CONFIG_SPECS
from torch_eioc.sim import (
    PendulumParams,
    ValueIterationConfig,
    angle_difference,
    pearson,
    pendulum_cost,
    pendulum_dynamics,
    pendulum_passive,
    pendulum_step,
    rollout,
    trajectory_error,
    wrap_angle,
)
from torch_eioc.sim.point_mass import PointMassConfig, point_mass_demonstrations

F64, F32 = torch.float64, torch.float32
D, K, S = 2, 6, 2
NAN, INF = float("nan"), float("inf")


# ---------------------------------------------------------------------- builders
@cache
def _ens() -> CostToGoEnsemble:
    return random_ensemble(K, D, torch.Generator().manual_seed(0), n_modes=S, n_members=2)


@cache
def _ens32() -> CostToGoEnsemble:
    return copy.deepcopy(_ens()).to(F32)


@cache
def _phase_ens() -> CostToGoEnsemble:
    return random_ensemble(K, D + 1, torch.Generator().manual_seed(1), n_modes=S)


@cache
def _dyn() -> LinearDynamics:
    eye = torch.eye(D, dtype=F64)
    return LinearDynamics(eye, 0.1 * eye, eye)


def _policy(**kw: Any) -> EIOCPolicy:
    return EIOCPolicy(_ens(), _dyn(), **kw)


def _x(*batch: int, scale: float = 1.0, dtype: torch.dtype = F64) -> torch.Tensor:
    gen = torch.Generator().manual_seed(7)
    return scale * torch.randn(*batch, D, generator=gen, dtype=F64).to(dtype)


@cache
def _demos() -> Demonstrations:
    states = torch.randn(8, 7, D, generator=torch.Generator().manual_seed(2), dtype=F64)
    return Demonstrations(states.cumsum(1) * 0.1)


def _small_cfg(**kw: Any) -> EIOCConfig:
    base: dict[str, Any] = dict(state_trees=2, min_leaf=3, max_depth=2, em_iters=1)
    return EIOCConfig(**{**base, **kw})


@cache
def _forest() -> RandomSubspaceForest:
    z = torch.randn(60, 3, generator=torch.Generator().manual_seed(3), dtype=F64)
    gen = torch.Generator().manual_seed(4)
    return RandomSubspaceForest(n_trees=3, max_depth=2, generator=gen).fit(z)


@cache
def _arm() -> Any:
    from torch_eioc.sim import KinematicArm

    return KinematicArm.from_asset("iiwa7")


def _nan_f(x: torch.Tensor) -> torch.Tensor:
    return x * NAN


# ---------------------------------------------------------------------- 1. bad calls
def _bad(kind: str, good: torch.Tensor) -> object:
    """A bad variant of a valid tensor argument."""
    if kind == "list":
        return good.tolist()
    if kind == "complex":
        return good.to(torch.complex128)
    if kind == "wrong_dim":
        return torch.zeros(*good.shape[:-1], good.shape[-1] + 1, dtype=good.dtype)
    if kind == "scalar":
        return torch.tensor(1.0, dtype=good.dtype)
    bad = good.clone()
    bad.view(-1)[bad.numel() // 2] = {"nan": NAN, "inf": INF, "-inf": -INF}[kind]
    return bad


_ERROR = {
    "list": TypeError,
    "complex": TypeError,
    "wrong_dim": ValueError,
    "scalar": ValueError,
    "nan": ValueError,
    "inf": ValueError,
    "-inf": ValueError,
}
_ALL = ("list", "complex", "wrong_dim", "scalar", "nan", "inf")
_VALUES = ("list", "complex", "nan", "inf")  # no shape constraint on the last axis


def _lqr_args() -> dict[str, torch.Tensor]:
    eye = torch.eye(D, dtype=F64)
    return dict(A=eye, B=0.1 * eye, Q=eye, R=eye, x0=torch.ones(D, dtype=F64))


def _solve(**override: object) -> object:
    return solve_lqr(**{**_lqr_args(), **override}, horizon=3)  # type: ignore[arg-type]


# (id, call taking the bad value, valid value, name the message must start with, kinds)
TensorEntry = tuple[str, Callable[[Any], object], Callable[[], torch.Tensor], str, tuple[str, ...]]
TENSOR_ENTRIES: list[TensorEntry] = [
    ("cost", lambda v: _ens().cost(v), lambda: _x(4), "x", _ALL),
    ("mode_costs", lambda v: _ens().mode_costs(v), lambda: _x(4), "x", _ALL),
    ("responsibilities", lambda v: _ens().responsibilities(v), lambda: _x(4), "x", _ALL),
    ("grad", lambda v: _ens().grad(v), lambda: _x(4), "x", _ALL),
    ("mode_grad", lambda v: _ens().mode_grad(v), lambda: _x(4), "x", _ALL),
    ("components", lambda v: _ens().components(v), lambda: _x(4), "x", _ALL),
    ("components.grad", lambda v: _ens().components.grad(v), lambda: _x(4), "x", _ALL),
    ("maxent_ll", lambda v: maxent_log_likelihood(_ens(), v), lambda: _x(4), "x_next", _ALL),
    (
        "transition_ll.x",
        lambda v: transition_log_likelihood(_ens(), _dyn(), v, _x(4)),
        lambda: _x(4),
        "x",
        _ALL,
    ),
    (
        "transition_ll.x_next",
        lambda v: transition_log_likelihood(_ens(), _dyn(), _x(4), v),
        lambda: _x(4),
        "x_next",
        _ALL,
    ),
    ("log_partition", lambda v: log_partition(_ens(), _dyn(), v), lambda: _x(4), "x", _ALL),
    ("moments", lambda v: transition_moments(_ens(), _dyn(), v), lambda: _x(4), "x", _ALL),
    (
        "lower_bound",
        lambda v: maxent_lower_bound(_ens(), _dyn(), _x(4), v),
        lambda: _x(4),
        "x_next",
        _ALL,
    ),
    ("soft_min", lambda v: soft_min_control(_ens(), _dyn(), v), lambda: _x(4), "x", _ALL),
    ("lq_control", lambda v: lq_control(_ens(), _dyn(), v), lambda: _x(4), "x", _ALL),
    ("next_state", lambda v: next_state_target(_ens(), _dyn(), v), lambda: _x(4), "x", _ALL),
    ("select_action", lambda v: _policy().select_action(v), lambda: _x(4), "obs", _ALL),
    ("policy.forward", lambda v: _policy()(v), lambda: _x(4), "obs", _ALL),
    ("passive", lambda v: _dyn().passive(v), lambda: _x(4), "x", _ALL),
    ("step.x", lambda v: _dyn().step(v, _x(4)), lambda: _x(4), "x", _ALL),
    ("step.u", lambda v: _dyn().step(_x(4), v), lambda: _x(4), "u", _ALL),
    (
        "passive_log_prob",
        lambda v: _dyn().passive_log_prob(_x(4), v),
        lambda: _x(4),
        "x_next",
        _ALL,
    ),
    (
        "filter.step.log_belief",
        lambda v: ModeBeliefFilter(S).step(v, torch.zeros(3, S)),
        lambda: torch.zeros(3, S),
        "log_belief",
        ("list", "complex", "wrong_dim", "nan", "inf"),
    ),
    (
        "filter.step.mode_costs",
        lambda v: ModeBeliefFilter(S).step(torch.zeros(3, S), v),
        lambda: torch.zeros(3, S),
        "mode_costs",
        ("list", "complex", "wrong_dim", "nan", "-inf"),
    ),
    (
        "filter.filter",
        lambda v: ModeBeliefFilter(S).filter(v),
        lambda: torch.zeros(4, 3, S),
        "mode_costs",
        ("list", "complex", "wrong_dim", "nan", "-inf"),
    ),
    (
        "filter_states",
        lambda v: ModeBeliefFilter(S).filter_states(_ens(), v),
        lambda: _x(3, 4),
        "states",
        ("list", "complex", "nan", "inf"),
    ),
    ("kmeans", lambda v: kmeans(v, 2), lambda: _x(10), "x", _VALUES),
    (
        "weighted_moments.x",
        lambda v: weighted_moments(v, torch.ones(4, 2, dtype=F64)),
        lambda: _x(4),
        "x",
        _VALUES,
    ),
    (
        "weighted_moments.weight",
        lambda v: weighted_moments(_x(4), v),
        lambda: torch.ones(4, 2, dtype=F64),
        "weight",
        _VALUES,
    ),
    ("forest.fit", lambda v: RandomSubspaceForest(n_trees=2).fit(v), lambda: _x(20), "z", _VALUES),
    (
        "forest.apply",
        lambda v: _forest().apply(v),
        lambda: _x(5, scale=1.0)[:, :1].expand(5, 3),
        "z",
        _VALUES,
    ),
    (
        "append_phase.states",
        lambda v: append_phase(v, torch.linspace(0, 1, 4, dtype=F64)),
        lambda: _x(3, 4),
        "states",
        _VALUES,
    ),
    ("demonstrations", lambda v: Demonstrations(v), lambda: _x(3, 4), "states", _VALUES),
    (
        "align_to_phase",
        lambda v: align_to_phase([_x(5), v], 4),
        lambda: _x(5),
        r"episodes\[1\]",
        ("complex", "nan", "inf"),
    ),
    ("pendulum_passive", lambda v: pendulum_passive(v, PendulumParams()), lambda: _x(3), "x", _ALL),
    (
        "pendulum_step.u",
        lambda v: pendulum_step(_x(3), v, PendulumParams()),
        lambda: torch.zeros(3, 1, dtype=F64),
        "u",
        ("list", "complex", "nan", "inf"),
    ),
    (
        "pendulum_cost",
        lambda v: pendulum_cost(v, torch.zeros(3), PendulumParams()),
        lambda: _x(3),
        "x",
        _ALL,
    ),
    ("wrap_angle", wrap_angle, lambda: torch.zeros(3, dtype=F64), "theta", _VALUES),
    (
        "angle_difference",
        lambda v: angle_difference(torch.zeros(3), v),
        lambda: torch.zeros(3),
        "b",
        _VALUES,
    ),
    ("pearson", lambda v: pearson(v, _x(3)), lambda: _x(3), "a", _VALUES),
    (
        "trajectory_error",
        lambda v: trajectory_error(v, _x(3, 4)),
        lambda: _x(3, 4),
        "trajectory",
        _VALUES,
    ),
    ("arm.fk", lambda v: _arm().fk(v), lambda: torch.zeros(2, 7, dtype=F64), "q", _ALL),
    ("arm.jacobian", lambda v: _arm().jacobian(v), lambda: torch.zeros(2, 7, dtype=F64), "q", _ALL),
    ("solve_lqr.A", lambda v: _solve(A=v), lambda: torch.eye(D, dtype=F64), "A", _VALUES),
    ("solve_lqr.B", lambda v: _solve(B=v), lambda: torch.eye(D, dtype=F64), "B", _VALUES),
    ("solve_lqr.Q", lambda v: _solve(Q=v), lambda: torch.eye(D, dtype=F64), "Q", _VALUES),
    ("solve_lqr.R", lambda v: _solve(R=v), lambda: torch.eye(D, dtype=F64), "R", _VALUES),
    ("solve_lqr.x0", lambda v: _solve(x0=v), lambda: torch.ones(D, dtype=F64), "x0", _ALL),
    (
        "quadratic_at_phase",
        lambda v: quadratic_at_phase(_phase_ens(), v),
        lambda: torch.linspace(0, 1, 3, dtype=F64),
        "phase",
        _VALUES,
    ),
    (
        "phase_lqr_costs",
        lambda v: phase_lqr_costs(_phase_ens(), v),
        lambda: torch.linspace(0, 1, 3, dtype=F64),
        "phases",
        _VALUES,
    ),
]

TENSOR_CASES = [
    pytest.param(call, good, name, kind, id=f"{eid}-{kind}")
    for eid, call, good, name, kinds in TENSOR_ENTRIES
    for kind in kinds
]


@pytest.mark.parametrize(("call", "good", "name", "kind"), TENSOR_CASES)
def test_bad_tensor_argument(call, good, name, kind):
    call(good())  # the valid call works
    with pytest.raises(_ERROR[kind], match=rf"^{name}(?!\w)") as info:
        call(_bad(kind, good()))
    assert type(info.value) is _ERROR[kind]


# Fields of the configuration dataclasses, fuzzed from their own validation tables: every int
# field rejects 2.5 and "2" (TypeError) and a value below its range (ValueError); every bool
# field rejects "false" and 1; every float field rejects "1e-3" and NaN; every choice field
# rejects an unknown name and a non-string.
def _field_cases(factory: Callable[..., object], specs: dict[str, Any], owner: str) -> list:
    cases = []
    for name, spec in specs.items():
        prefix = rf"^{re.escape(owner)}{re.escape(name)}\b"
        bad: list[tuple[object, type[Exception]]] = []
        if spec.kind == "int":
            bad = [(2.5, TypeError), ("2", TypeError), (True, TypeError)]
            if spec.low is not None:
                bad.append((int(spec.low) - 1, ValueError))
        elif spec.kind == "bool":
            bad = [("false", TypeError), (1, TypeError)]
        elif spec.kind == "float":
            bad = [("1e-3", TypeError), (NAN, ValueError)]
            if spec.low is not None:
                bad.append((spec.low - 1.0, ValueError))
        elif spec.kind == "choice":
            bad = [("no-such-choice", ValueError), (3, TypeError)]
        elif spec.kind == "str":
            bad = [(3, TypeError)]
        for value, error in bad:
            cases.append(
                pytest.param(factory, name, value, error, prefix, id=f"{owner}{name}={value!r}")
            )
    return cases


def _pendulum_specs() -> dict[str, Any]:
    from torch_eioc.sim.pendulum import _PARAMS_SPECS

    return _PARAMS_SPECS


def _vi_specs() -> dict[str, Any]:
    from torch_eioc.sim.pendulum import _VI_SPECS

    return _VI_SPECS


def _point_mass_specs() -> dict[str, Any]:
    from torch_eioc.sim.point_mass import _SPECS

    return _SPECS


FIELD_CASES = (
    _field_cases(EIOCConfig, CONFIG_SPECS, "")
    + _field_cases(PendulumParams, _pendulum_specs(), "PendulumParams.")
    + _field_cases(ValueIterationConfig, _vi_specs(), "ValueIterationConfig.")
    + _field_cases(PointMassConfig, _point_mass_specs(), "")
)


@pytest.mark.parametrize(("factory", "field", "value", "error", "prefix"), FIELD_CASES)
def test_bad_config_field(factory, field, value, error, prefix):
    with pytest.raises(error, match=prefix) as info:
        factory(**{field: value})
    assert type(info.value) is error


def test_config_fields_all_have_specs():
    # A new EIOCConfig field without a row in the table fails at construction.
    import dataclasses

    assert {f.name for f in dataclasses.fields(EIOCConfig)} == set(CONFIG_SPECS)
    assert EIOCConfig(reg=1).reg == 1.0 and isinstance(EIOCConfig(reg=1).reg, float)


# Other bad calls: constructors, options, modules and data that do not fit together.
def _fit(demos: object, dynamics: object = None, **cfg: Any) -> object:
    return EnsembleIOC(_small_cfg(**cfg)).fit(demos, dynamics)  # type: ignore[arg-type]


def _eye(n: int = D) -> torch.Tensor:
    return torch.eye(n, dtype=F64)


OTHER_CASES: list[tuple[str, Callable[[], object], type[Exception], str]] = [
    # learner
    ("fit.demos", lambda: _fit(_demos().states), TypeError, "demos"),
    ("fit.dynamics-type", lambda: _fit(_demos(), _ens()), TypeError, "dynamics"),
    (
        "fit.dynamics-dim",
        lambda: _fit(_demos(), LinearDynamics(_eye(3), _eye(3), _eye(3))),
        ValueError,
        r"dynamics\.state_dim",
    ),
    ("fit.n_modes>N", lambda: _fit(_demos(), n_modes=9), ValueError, r"n_modes"),
    ("fit.min_leaf", lambda: _fit(_demos(), min_leaf=500), ValueError, "demos|every mode"),
    (
        "fit.nan-dynamics",
        lambda: _fit(_demos(), PassiveDynamics(_nan_f, 0.1 * _eye(), _eye())),
        ValueError,
        "the dynamics' f",
    ),
    ("config.type", lambda: EnsembleIOC({"n_modes": 2}), TypeError, "config"),  # type: ignore[arg-type]
    ("config.device", lambda: EIOCConfig(device="cuda:x"), ValueError, "device"),
    (
        "finetune.steps",
        lambda: EnsembleIOC(_small_cfg()).finetune(_ens(), _demos(), steps=2.5),  # type: ignore[arg-type]
        TypeError,
        "steps",
    ),
    (
        "finetune.lr",
        lambda: EnsembleIOC(_small_cfg()).finetune(_ens(), _demos(), lr=-1.0),
        ValueError,
        "lr",
    ),
    (
        "finetune.loss",
        lambda: EnsembleIOC(_small_cfg()).finetune(_ens(), _demos(), loss="mse"),
        ValueError,
        "loss",
    ),
    (
        "finetune.ensemble",
        lambda: EnsembleIOC(_small_cfg()).finetune(_ens().components, _demos()),  # type: ignore[arg-type]
        TypeError,
        "ensemble",
    ),
    # demonstrations
    (
        "demos.phase-range",
        lambda: Demonstrations(_x(3, 4), phase=torch.tensor([0.0, 0.5, 1.0, 2.0], dtype=F64)),
        ValueError,
        "phase",
    ),
    (
        "demos.phase-order",
        lambda: Demonstrations(_x(3, 4), phase=torch.tensor([0.0, 0.6, 0.5, 1.0], dtype=F64)),
        ValueError,
        "phase",
    ),
    ("demos.empty", lambda: Demonstrations(torch.zeros(0, 4, D)), ValueError, "states"),
    ("demos.one-frame", lambda: Demonstrations(torch.zeros(3, 1, D)), ValueError, "states"),
    ("demos.no-features", lambda: Demonstrations(torch.zeros(3, 4, 0)), ValueError, "states"),
    ("demos.fps", lambda: Demonstrations(_x(3, 4), fps=0.0), ValueError, "fps"),
    ("demos.fps-str", lambda: Demonstrations(_x(3, 4), fps="20"), TypeError, "fps"),  # type: ignore[arg-type]
    (
        "demos.actions-nan",
        lambda: Demonstrations(_x(3, 4), actions=torch.full((3, 3, 1), NAN)),
        ValueError,
        "actions",
    ),
    ("from_episodes.empty", lambda: Demonstrations.from_episodes([]), ValueError, "states"),
    ("from_episodes.tensor", lambda: Demonstrations.from_episodes(_x(3, 4)), TypeError, "states"),
    (
        "from_episodes.short",
        lambda: Demonstrations.from_episodes([_x(3), _x(1)]),
        ValueError,
        r"states\[1\]",
    ),
    (
        "from_episodes.horizon",
        lambda: Demonstrations.from_episodes([_x(3)], horizon=0),
        ValueError,
        "horizon",
    ),
    ("align.n_points", lambda: align_to_phase([_x(3)], 1), ValueError, "n_points"),
    ("align.n_points-float", lambda: align_to_phase([_x(3)], 2.0), TypeError, "n_points"),  # type: ignore[arg-type]
    (
        "append_phase.range",
        lambda: append_phase(_x(2, 3), torch.tensor([0.0, 0.5, 1.5], dtype=F64)),
        ValueError,
        "phase",
    ),
    (
        "quadratic_at_phase.range",
        lambda: quadratic_at_phase(_phase_ens(), torch.tensor([-0.1], dtype=F64)),
        ValueError,
        "phase",
    ),
    # components, ensemble, dynamics
    (
        "components.mean-nan",
        lambda: QuadraticCostToGo(torch.full((2, D), NAN), _eye().expand(2, D, D)),
        ValueError,
        "mean",
    ),
    (
        "components.mean-list",
        lambda: QuadraticCostToGo([[0.0, 0.0]], _eye()[None]),  # type: ignore[arg-type]
        TypeError,
        "mean",
    ),
    (
        "components.scale_tril-shape",
        lambda: QuadraticCostToGo(torch.zeros(2, D, dtype=F64), _eye()),
        ValueError,
        "scale_tril",
    ),
    (
        "components.scale_tril-diag",
        lambda: QuadraticCostToGo(torch.zeros(1, D, dtype=F64), -_eye()[None]),
        ValueError,
        "scale_tril",
    ),
    (
        "components.mode_index-float",
        lambda: QuadraticCostToGo(
            torch.zeros(2, D, dtype=F64), _eye().expand(2, D, D), mode_index=torch.zeros(2)
        ),
        TypeError,
        "mode_index",
    ),
    (
        "components.mode_index-gap",
        lambda: QuadraticCostToGo(
            torch.zeros(2, D, dtype=F64), _eye().expand(2, D, D), mode_index=torch.tensor([0, 2])
        ),
        ValueError,
        "mode_index",
    ),
    (
        "components.member_index-negative",
        lambda: QuadraticCostToGo(
            torch.zeros(2, D, dtype=F64), _eye().expand(2, D, D), member_index=torch.tensor([0, -1])
        ),
        ValueError,
        "member_index",
    ),
    (
        "components.log_weights-nan",
        lambda: QuadraticCostToGo(
            torch.zeros(2, D, dtype=F64), _eye().expand(2, D, D), log_weights=torch.tensor([0, NAN])
        ),
        ValueError,
        "log_weights",
    ),
    (
        "components.scale_floor",
        lambda: QuadraticCostToGo(torch.zeros(1, D), torch.eye(D)[None], scale_floor=-1.0),
        ValueError,
        "scale_floor",
    ),
    (
        "from_moments.cov-nan",
        lambda: QuadraticCostToGo.from_moments(torch.zeros(1, D), torch.full((1, D, D), NAN)),
        ValueError,
        "cov",
    ),
    (
        "from_moments.reg",
        lambda: QuadraticCostToGo.from_moments(torch.zeros(1, D), torch.eye(D)[None], reg=-1.0),
        ValueError,
        "reg",
    ),
    (
        "from_moments.weights",
        lambda: QuadraticCostToGo.from_moments(
            torch.zeros(1, D), torch.eye(D)[None], torch.tensor([-1.0])
        ),
        ValueError,
        "weights",
    ),
    ("ensemble.components", lambda: CostToGoEnsemble(_dyn()), TypeError, "components"),  # type: ignore[arg-type]
    ("ensemble.within", lambda: _ens().log_weights("tree"), ValueError, "within"),
    ("dynamics.f", lambda: PassiveDynamics(3, _eye(), _eye()), TypeError, "f"),  # type: ignore[arg-type]
    ("dynamics.R-pd", lambda: LinearDynamics(_eye(), _eye(), -_eye()), ValueError, "R"),
    ("dynamics.B-nan", lambda: LinearDynamics(_eye(), _eye() * NAN, _eye()), ValueError, "B"),
    ("dynamics.A-shape", lambda: LinearDynamics(_eye(3), _eye(), _eye()), ValueError, "A"),
    (
        "dynamics.sigma2",
        lambda: LinearDynamics(_eye(), _eye(), _eye(), sigma2=0.0),
        ValueError,
        "sigma2",
    ),
    (
        "dynamics.floor-str",
        lambda: LinearDynamics(_eye(), _eye(), _eye(), floor="1"),
        TypeError,
        "floor",
    ),  # type: ignore[arg-type]
    (
        "dynamics.noise_cov",
        lambda: LinearDynamics(_eye(), _eye(), _eye(), noise_cov=-_eye()),
        ValueError,
        "noise_cov",
    ),
    (
        "dynamics.f-shape",
        lambda: PassiveDynamics(lambda x: x[..., :1], _eye(), _eye()).passive(_x(2)),
        ValueError,
        "f",
    ),
    (
        "dynamics.f-nan",
        lambda: PassiveDynamics(_nan_f, _eye(), _eye()).passive(_x(2)),
        ValueError,
        "the dynamics' f",
    ),
    ("phase_dynamics.horizon", lambda: phase_augmented_dynamics(_dyn(), 0), ValueError, "horizon"),
    (
        "phase_dynamics.noise",
        lambda: phase_augmented_dynamics(_dyn(), 5, phase_noise=0.0),
        ValueError,
        "phase_noise",
    ),
    ("phase_dynamics.type", lambda: phase_augmented_dynamics(_ens(), 5), TypeError, "dynamics"),  # type: ignore[arg-type]
    (
        "likelihood.dtype",
        lambda: transition_log_likelihood(_ens32(), _dyn(), _x(2), _x(2)),
        TypeError,
        "dynamics",
    ),
    (
        "likelihood.reduction",
        lambda: transition_log_likelihood(_ens(), _dyn(), _x(2), _x(2), reduction="sum"),
        ValueError,
        "reduction",
    ),
    # controllers
    ("lq_control.mode", lambda: lq_control(_ens(), _dyn(), _x(2), mode=S), ValueError, "mode"),
    (
        "lq_control.mode-float",
        lambda: lq_control(_ens(), _dyn(), _x(2), mode=torch.zeros(2)),
        TypeError,
        "mode",
    ),
    (
        "lq_control.belief-nan",
        lambda: lq_control(_ens(), _dyn(), _x(2), belief=torch.full((2, S), NAN)),
        ValueError,
        "belief",
    ),
    (
        "lq_control.belief_weighted",
        lambda: lq_control(_ens(), _dyn(), _x(2), belief_weighted="yes"),  # type: ignore[arg-type]
        TypeError,
        "belief_weighted",
    ),
    (
        "lq_control.max_iter",
        lambda: lq_control(_ens(), _dyn(), _x(2), max_iter=0),
        ValueError,
        "max_iter",
    ),
    ("lq_control.tol", lambda: lq_control(_ens(), _dyn(), _x(2), tol=NAN), ValueError, "tol"),
    (
        "lq_control.n_starts",
        lambda: lq_control(_ens(), _dyn(), _x(2), n_starts=1.5),
        TypeError,
        "n_starts",
    ),  # type: ignore[arg-type]
    (
        "lq_control.dynamics-dtype",
        lambda: lq_control(_ens32(), _dyn(), _x(2)),
        TypeError,
        "dynamics",
    ),
    (
        "soft_min.iterations",
        lambda: soft_min_control(_ens(), _dyn(), _x(2), iterations=-1),
        ValueError,
        "iterations",
    ),
    (
        "next_state.method",
        lambda: next_state_target(_ens(), _dyn(), _x(2), method="bfgs"),
        ValueError,
        "method",
    ),
    (
        "next_state.covariance",
        lambda: next_state_target(_ens(), _dyn(), _x(2), covariance=_eye() * NAN),
        ValueError,
        "covariance",
    ),
    # policy and filter
    ("policy.controller", lambda: _policy(controller="greedy"), ValueError, "controller"),
    ("policy.dtype", lambda: EIOCPolicy(_ens32(), _dyn()), TypeError, "dynamics"),
    ("policy.mode", lambda: _policy(controller="fixed", mode=S), ValueError, "mode"),
    (
        "policy.belief_weighted",
        lambda: _policy(belief_weighted="false"),
        TypeError,
        "belief_weighted",
    ),
    ("policy.max_iter", lambda: _policy(max_iter=0), ValueError, "max_iter"),
    (
        "policy.filter",
        lambda: _policy(belief_filter=ModeBeliefFilter(S + 1)),
        ValueError,
        "belief_filter",
    ),
    ("policy.feature_map", lambda: _policy(feature_map=3), TypeError, "feature_map"),  # type: ignore[arg-type]
    ("policy.reset", lambda: _policy().reset(batch_size=0), ValueError, "batch_size"),
    ("policy.reset-float", lambda: _policy().reset(batch_size=2.0), TypeError, "batch_size"),  # type: ignore[arg-type]
    (
        "policy.feature_map-nan",
        lambda: _policy(feature_map=_nan_f).select_action(_x(2)),
        ValueError,
        r"feature_map\(obs\)",
    ),
    ("filter.n_modes", lambda: ModeBeliefFilter(0), ValueError, "n_modes"),
    ("filter.n_modes-str", lambda: ModeBeliefFilter("2"), TypeError, "n_modes"),  # type: ignore[arg-type]
    ("filter.stickiness", lambda: ModeBeliefFilter.sticky(2, 1.5), ValueError, "stickiness"),
    ("filter.learnable", lambda: ModeBeliefFilter(2, learnable="no"), TypeError, "learnable"),  # type: ignore[arg-type]
    (
        "filter.transition",
        lambda: ModeBeliefFilter(2, transition="sticcky"),
        ValueError,
        "transition",
    ),
    (
        "filter.prior",
        lambda: ModeBeliefFilter(2, prior=torch.tensor([0.5, 0.6])),
        ValueError,
        "prior",
    ),
    (
        "filter.log_belief-all-inf",
        lambda: ModeBeliefFilter(2).step(torch.full((2,), -INF), torch.zeros(2)),
        ValueError,
        "log_belief",
    ),
    (
        "filter.fit.iters",
        lambda: ModeBeliefFilter(2).fit_transition(torch.zeros(2, 3, 2), iters=-1),
        ValueError,
        "iters",
    ),
    (
        "filter.fit.pseudocount",
        lambda: ModeBeliefFilter(2).fit_transition(torch.zeros(2, 3, 2), pseudocount=NAN),
        ValueError,
        "pseudocount",
    ),
    (
        "filter_states.ensemble",
        lambda: ModeBeliefFilter(2).filter_states(3, _x(2, 3)),
        TypeError,
        "ensemble",
    ),  # type: ignore[arg-type]
    # clustering and forests
    ("kmeans.n_clusters", lambda: kmeans(_x(5), 6), ValueError, "n_clusters"),
    ("kmeans.n_clusters-float", lambda: kmeans(_x(5), 2.0), TypeError, "n_clusters"),  # type: ignore[arg-type]
    ("kmeans.tol", lambda: kmeans(_x(5), 2, tol=-1.0), ValueError, "tol"),
    ("kmeans.generator", lambda: kmeans(_x(5), 2, generator=0), TypeError, "generator"),  # type: ignore[arg-type]
    ("kmeans.empty", lambda: kmeans(torch.zeros(0, 2), 1), ValueError, "x"),
    (
        "spectral.asym",
        lambda: spectral_clustering(torch.tensor([[1.0, 0.5], [0.0, 1.0]]), 2),
        ValueError,
        "affinity",
    ),
    (
        "spectral.nan",
        lambda: spectral_clustering(torch.full((2, 2), NAN), 2),
        ValueError,
        "affinity",
    ),
    (
        "spectral.n_init",
        lambda: spectral_clustering(torch.eye(3), 2, n_init=0),
        ValueError,
        "n_init",
    ),
    (
        "ari.float",
        lambda: adjusted_rand_index(torch.zeros(3), torch.zeros(3, dtype=torch.long)),
        TypeError,
        "labels_a",
    ),
    (
        "ari.empty",
        lambda: adjusted_rand_index(
            torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
        ),
        ValueError,
        "labels_a",
    ),
    ("forest.n_trees", lambda: RandomSubspaceForest(n_trees=0), ValueError, "n_trees"),
    ("forest.n_trees-str", lambda: RandomSubspaceForest(n_trees="3"), TypeError, "n_trees"),  # type: ignore[arg-type]
    (
        "forest.max_depth",
        lambda: RandomSubspaceForest(n_trees=1, max_depth=21),
        ValueError,
        "max_depth",
    ),
    ("forest.reg", lambda: RandomSubspaceForest(n_trees=1, reg=0.0), ValueError, "reg"),
    (
        "forest.sample_weight",
        lambda: RandomSubspaceForest(n_trees=1).fit(_x(9), torch.full((9,), -1.0)),
        ValueError,
        "sample_weight",
    ),
    (
        "forest.unfitted",
        lambda: RandomSubspaceForest(n_trees=1).apply(_x(3)),
        RuntimeError,
        "RandomSubspaceForest",
    ),
    # LQR
    (
        "lqr.horizon",
        lambda: solve_lqr(_eye(), _eye(), _eye(), _eye(), horizon=0),
        ValueError,
        "horizon",
    ),
    (
        "lqr.no-horizon",
        lambda: solve_lqr(_eye(), _eye(), _eye(), _eye()),
        ValueError,
        "cannot infer the horizon",
    ),
    ("lqr.backward", lambda: _solve(backward="numeric"), ValueError, "backward"),
    ("lqr.R-pd", lambda: _solve(R=-_eye()), ValueError, "R"),
    ("lqr.layer-horizon", lambda: FiniteHorizonLQR(horizon=-1), ValueError, "horizon"),
    # pendulum and point mass
    ("pendulum.params", lambda: pendulum_dynamics("pendulum"), TypeError, "params"),  # type: ignore[arg-type]
    (
        "pendulum.sigma2",
        lambda: pendulum_dynamics(PendulumParams(), sigma2=-1.0),
        ValueError,
        "sigma2",
    ),
    (
        "pendulum.cost",
        lambda: pendulum_cost(_x(2), torch.zeros(2), PendulumParams(), cost="l1"),
        ValueError,
        "cost",
    ),  # type: ignore[arg-type]
    (
        "pendulum.u-shape",
        lambda: pendulum_step(_x(2), torch.zeros(3, 2), PendulumParams()),
        ValueError,
        "u",
    ),
    (
        "pendulum.rollout-horizon",
        lambda: rollout(None, _x(1), -1, PendulumParams()),
        ValueError,
        "horizon",
    ),  # type: ignore[arg-type]
    ("point_mass.cfg", lambda: point_mass_demonstrations({"n_per_mode": 2}), TypeError, "cfg"),  # type: ignore[arg-type]
    (
        "point_mass.generator",
        lambda: point_mass_demonstrations(PointMassConfig(), generator=1),
        TypeError,
        "generator",
    ),  # type: ignore[arg-type]
]


@pytest.mark.parametrize(
    ("call", "error", "name"), [pytest.param(c, e, n, id=i) for i, c, e, n in OTHER_CASES]
)
def test_bad_call(call, error, name):
    with pytest.raises(error, match=rf"^({name})") as info:
        call()
    assert type(info.value) is error


def test_bad_env_arguments():
    pytest.importorskip("gymnasium")
    from torch_eioc.sim.point_mass_env import PointMassEnv

    with pytest.raises(ValueError, match=r"^dt"):
        PointMassEnv(dt=0.0)
    with pytest.raises(TypeError, match=r"^require_via"):
        PointMassEnv(require_via="false")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"^render_size"):
        PointMassEnv(render_size=96.0)  # type: ignore[arg-type]
    env = PointMassEnv()
    env.reset(seed=0)
    for action in (np.array([NAN, 0.0]), np.zeros(3), "left"):
        with pytest.raises(ValueError, match=r"^action"):
            env.step(action)  # type: ignore[arg-type]


def test_bad_dataset_arguments(tmp_path):
    pytest.importorskip("lerobot")
    with pytest.raises(FileNotFoundError, match=r"^root="):
        load_demonstrations("local/none", root=tmp_path / "missing")
    with pytest.raises(TypeError, match=r"^demos"):
        save_demonstrations(_demos().states, "local/x", root=tmp_path / "a")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^fps"):
        save_demonstrations(_demos(), "local/x", root=tmp_path / "b", fps=-1)
    with pytest.raises(ValueError, match=r"^last_action"):
        save_demonstrations(_demos(), "local/x", root=tmp_path / "c", fps=10, last_action="x")
    with pytest.raises(ValueError, match=r"^horizon"):
        load_demonstrations("local/none", root=tmp_path, horizon=0)
    with pytest.raises(TypeError, match=r"^dtype"):
        load_demonstrations("local/none", root=tmp_path, dtype="float32")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"^episodes\[1\]"):
        load_demonstrations("local/none", root=tmp_path, episodes=[0, 1.5])  # type: ignore[list-item]


# ---------------------------------------------------------------------- 2. corrupted checkpoints
def _snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _assert_unchanged(module: torch.nn.Module, before: dict[str, torch.Tensor]) -> None:
    after = module.state_dict()
    assert after.keys() == before.keys()
    for key, value in before.items():
        assert after[key].dtype == value.dtype and torch.equal(after[key], value), key


def _edit(state: dict[str, torch.Tensor], key: str, value: object) -> dict[str, Any]:
    out: dict[str, Any] = {k: v.clone() for k, v in state.items()}
    if value is None:
        del out[key]
    elif callable(value):
        out[key] = value(out[key])
    else:
        out[key] = value
    return out


def _put(index: tuple[int, ...], number: float) -> Callable[[torch.Tensor], torch.Tensor]:
    def edit(t: torch.Tensor) -> torch.Tensor:
        t = t.clone()
        t[index] = number
        return t

    return edit


_C = "components."
# (id, module factory, key, edit (value, callable or None to delete), error, message start)
STATE_CASES: list[tuple[str, Callable[[], torch.nn.Module], str, object, type[Exception], str]] = [
    (
        "ens.mean-nan",
        lambda: copy.deepcopy(_ens()),
        _C + "mean",
        _put((0, 0), NAN),
        ValueError,
        r"state_dict\['components.mean'\]",
    ),
    (
        "ens.mean-shape",
        lambda: copy.deepcopy(_ens()),
        _C + "mean",
        torch.zeros(K + 1, D, dtype=F64),
        ValueError,
        r"state_dict\['components.mean'\]",
    ),
    (
        "ens.mean-int",
        lambda: copy.deepcopy(_ens()),
        _C + "mean",
        torch.zeros(K, D, dtype=torch.long),
        TypeError,
        r"state_dict\['components.mean'\]",
    ),
    (
        "ens.tril-inf",
        lambda: copy.deepcopy(_ens()),
        _C + "raw_scale_tril",
        _put((0, 1, 0), INF),
        ValueError,
        r"state_dict\['components.raw_scale_tril'\]",
    ),
    (
        "ens.tril-huge",
        lambda: copy.deepcopy(_ens()),
        _C + "raw_scale_tril",
        _put((0, 0, 0), 1e300),
        ValueError,
        r"state_dict\['components.raw_scale_tril'\]",
    ),
    (
        "ens.logits-nan",
        lambda: copy.deepcopy(_ens()),
        _C + "weight_logits",
        _put((1,), NAN),
        ValueError,
        r"state_dict\['components.weight_logits'\]",
    ),
    (
        "ens.logits-all-inf",
        lambda: copy.deepcopy(_ens()),
        _C + "weight_logits",
        torch.full((K,), -INF, dtype=F64),
        ValueError,
        r"state_dict\['components.weight_logits'\]",
    ),
    (
        "ens.mode-oob",
        lambda: copy.deepcopy(_ens()),
        _C + "mode_index",
        torch.full((K,), 7),
        ValueError,
        r"state_dict\['components.mode_index'\]",
    ),
    (
        "ens.mode-negative",
        lambda: copy.deepcopy(_ens()),
        _C + "mode_index",
        torch.tensor([0, 1, -1, 0, 1, 0]),
        ValueError,
        r"state_dict\['components.mode_index'\]",
    ),
    (
        "ens.mode-gap",
        lambda: copy.deepcopy(_ens()),
        _C + "mode_index",
        torch.tensor([0, 2, 0, 2, 0, 2]),
        ValueError,
        r"state_dict\['components.mode_index'\]",
    ),
    (
        "ens.mode-float",
        lambda: copy.deepcopy(_ens()),
        _C + "mode_index",
        torch.zeros(K),
        TypeError,
        r"state_dict\['components.mode_index'\]",
    ),
    (
        "ens.member-oob",
        lambda: copy.deepcopy(_ens()),
        _C + "member_index",
        torch.tensor([0, 1, 9, 0, 1, 0]),
        ValueError,
        r"state_dict\['components.member_index'\]",
    ),
    (
        "ens.mask",
        lambda: copy.deepcopy(_ens()),
        _C + "tril_mask",
        torch.zeros(D, D, dtype=torch.bool),
        ValueError,
        r"state_dict\['components.tril_mask'\]",
    ),
    (
        "ens.missing",
        lambda: copy.deepcopy(_ens()),
        _C + "mean",
        None,
        ValueError,
        "state_dict does not fit",
    ),
    (
        "ens.extra",
        lambda: copy.deepcopy(_ens()),
        "bogus",
        torch.zeros(1),
        ValueError,
        "state_dict does not fit",
    ),
    (
        "ens.not-tensor",
        lambda: copy.deepcopy(_ens()),
        _C + "mean",
        [[0.0, 0.0]] * K,
        TypeError,
        r"state_dict\['components.mean'\]",
    ),
    (
        "dyn.R-pd",
        lambda: copy.deepcopy(_dyn()),
        "R",
        -torch.eye(D, dtype=F64),
        ValueError,
        r"state_dict\['R'\]",
    ),
    (
        "dyn.B-nan",
        lambda: copy.deepcopy(_dyn()),
        "B",
        _put((0, 0), NAN),
        ValueError,
        r"state_dict\['B'\]",
    ),
    (
        "dyn.A-inf",
        lambda: copy.deepcopy(_dyn()),
        "A",
        _put((1, 1), INF),
        ValueError,
        r"state_dict\['A'\]",
    ),
    (
        "dyn.noise-pd",
        lambda: copy.deepcopy(_dyn()),
        "noise_cov",
        torch.zeros(D, D, dtype=F64),
        ValueError,
        r"state_dict\['noise_cov'\]",
    ),
    (
        "filter.nan",
        lambda: ModeBeliefFilter(S),
        "transition_logits",
        _put((0, 1), NAN),
        ValueError,
        r"state_dict\['transition_logits'\]",
    ),
    (
        "filter.prior",
        lambda: ModeBeliefFilter(S),
        "prior_logits",
        torch.full((S,), INF),
        ValueError,
        r"state_dict\['prior_logits'\]",
    ),
    (
        "filter.shape",
        lambda: ModeBeliefFilter(S),
        "transition_logits",
        torch.zeros(S + 1, S + 1),
        ValueError,
        r"state_dict\['transition_logits'\]",
    ),
    (
        "policy.modes",
        lambda: _policy(),
        "ensemble." + _C + "mode_index",
        torch.zeros(K, dtype=torch.long),
        ValueError,
        r"state_dict\['ensemble.components.mode_index'\]",
    ),
    (
        "policy.mean-nan",
        lambda: _policy(),
        "ensemble." + _C + "mean",
        _put((2, 1), NAN),
        ValueError,
        r"state_dict\['ensemble.components.mean'\]",
    ),
    (
        "policy.dyn",
        lambda: _policy(),
        "dynamics.R",
        -torch.eye(D, dtype=F64),
        ValueError,
        r"state_dict\['dynamics.R'\]",
    ),
    (
        "policy.filter",
        lambda: _policy(),
        "belief_filter.transition_logits",
        _put((0, 0), NAN),
        ValueError,
        r"state_dict\['belief_filter.transition_logits'\]",
    ),
    (
        "forest.leaf",
        lambda: copy.deepcopy(_forest()),
        "train_leaves_",
        _put((0, 0), 99),
        ValueError,
        r"state_dict\['train_leaves_'\]",
    ),
    (
        "forest.feature",
        lambda: copy.deepcopy(_forest()),
        "feature",
        _put((0, 0), 5),
        ValueError,
        r"state_dict\['feature'\]",
    ),
    (
        "forest.threshold",
        lambda: copy.deepcopy(_forest()),
        "threshold",
        _put((0, 0), NAN),
        ValueError,
        r"state_dict\['threshold'\]",
    ),
]


@pytest.mark.parametrize(
    ("factory", "key", "edit", "error", "name"),
    [pytest.param(f, k, e, err, n, id=i) for i, f, k, e, err, n in STATE_CASES],
)
def test_corrupted_state_dict_is_refused_and_module_unchanged(factory, key, edit, error, name):
    module = factory()
    good = _snapshot(module)
    derived = {a: getattr(module, a) for a in ("n_modes", "n_members") if hasattr(module, a)}
    with pytest.raises(error, match=rf"^{name}") as info:
        module.load_state_dict(_edit(good, key, edit))
    assert type(info.value) is error
    _assert_unchanged(module, good)
    assert {a: getattr(module, a) for a in derived} == derived
    module.load_state_dict(good)  # a valid state dict still loads
    _assert_unchanged(module, good)


def test_loading_fewer_modes_recomputes_the_derived_sizes():
    ens = copy.deepcopy(_ens())
    state = _snapshot(ens)
    state[_C + "mode_index"] = torch.zeros(K, dtype=torch.long)  # every component in mode 0
    ens.load_state_dict(state)
    assert ens.n_modes == 1 and ens.components.n_modes == 1
    x = _x(5)
    torch.testing.assert_close(ens.mode_costs(x)[..., 0], ens.cost(x))  # one mode: J_0 = J*
    assert ens.mode_costs(x).shape == (5, 1)


def test_loading_recomputes_the_dynamics_derived_buffers():
    dyn = copy.deepcopy(_dyn())
    state = _snapshot(dyn)
    state["noise_cov"] = 2.0 * torch.eye(D, dtype=F64)
    state["noise_scale_tril"] = torch.eye(D, dtype=F64)  # stale: recomputed from noise_cov
    state["R"] = 4.0 * torch.eye(D, dtype=F64)
    dyn.load_state_dict(state)
    torch.testing.assert_close(dyn.noise_scale_tril @ dyn.noise_scale_tril.T, dyn.noise_cov)
    torch.testing.assert_close(dyn.control_cov, dyn.B @ torch.linalg.solve(dyn.R, dyn.B.T))


def test_state_dict_must_be_a_mapping():
    with pytest.raises(TypeError, match=r"^state_dict must be a mapping"):
        copy.deepcopy(_ens()).load_state_dict([("components.mean", torch.zeros(K, D))])  # type: ignore[arg-type]


# LeRobot: a policy built without a dataset (its ensemble set by hand), saved and corrupted.
@cache
def _lerobot_policy() -> Any:
    pytest.importorskip("lerobot.policies")
    from lerobot.configs.types import FeatureType, PolicyFeature

    from torch_eioc.integrations.lerobot import LeRobotEIOCConfig, LeRobotEIOCPolicy

    cfg = LeRobotEIOCConfig(device="cpu", push_to_hub=False, n_modes=S, dt=0.05, horizon=10)
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(D,))}
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(D,))}
    policy = LeRobotEIOCPolicy(cfg)
    policy._set_ensemble(copy.deepcopy(_phase_ens()))
    return policy


_M = "model.ensemble.components."
LEROBOT_CASES = [
    (
        "mean-nan",
        _M + "mean",
        _put((0, 0), NAN),
        ValueError,
        r"state_dict\['model.ensemble.components.mean'\]",
    ),
    (
        "mean-dim",
        _M + "mean",
        torch.zeros(K, D + 2),
        ValueError,
        r"state_dict\['model.ensemble.components.mean'\]",
    ),
    (
        "mode-oob",
        _M + "mode_index",
        torch.full((K,), 7),
        ValueError,
        r"state_dict\['model.ensemble.components.mode_index'\]",
    ),
    (
        "member-neg",
        _M + "member_index",
        torch.full((K,), -1),
        ValueError,
        r"state_dict\['model.ensemble.components.member_index'\]",
    ),
    ("missing-modes", _M + "mode_index", None, ValueError, "state_dict has no tensor"),
    (
        "tril-nan",
        _M + "raw_scale_tril",
        _put((0, 0, 0), NAN),
        ValueError,
        r"state_dict\['model.ensemble.components.raw_scale_tril'\]",
    ),
]


@pytest.mark.parametrize(
    ("key", "edit", "error", "name"), [pytest.param(*c[1:], id=c[0]) for c in LEROBOT_CASES]
)
def test_lerobot_corrupted_state_dict(key, edit, error, name):
    policy = copy.deepcopy(_lerobot_policy())
    good = _snapshot(policy)
    model = policy.model
    with pytest.raises(error, match=rf"^{name}"):
        policy.load_state_dict(_edit(good, key, edit))
    assert policy.model is model  # the old model stays (never half-loaded)
    _assert_unchanged(policy, good)


def _saved(tmp_path: Path) -> Path:
    path = tmp_path / "ckpt"
    _lerobot_policy().save_pretrained(path)
    return path


def test_lerobot_truncated_checkpoint_names_the_file(tmp_path):
    from torch_eioc.integrations.lerobot import LeRobotEIOCPolicy

    path = _saved(tmp_path)
    file = path / "model.safetensors"
    file.write_bytes(file.read_bytes()[:-20])
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}: cannot read"):
        LeRobotEIOCPolicy.from_pretrained(path)
    file.unlink()
    with pytest.raises(FileNotFoundError, match=rf"^{re.escape(str(file))}"):
        LeRobotEIOCPolicy.from_pretrained(path)


def test_lerobot_inconsistent_checkpoint_names_file_and_key(tmp_path):
    from safetensors.torch import load_file, save_file

    from torch_eioc.integrations.lerobot import LeRobotEIOCPolicy

    path = _saved(tmp_path)
    file = path / "model.safetensors"
    state = load_file(str(file))
    state[_M + "mean"][1, 0] = NAN
    save_file(state, str(file))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(file))}: state_dict\['{_M}mean'\]"):
        LeRobotEIOCPolicy.from_pretrained(path)


def test_lerobot_bad_observations_keep_the_belief():
    policy = copy.deepcopy(_lerobot_policy())
    policy.reset()
    good = {"observation.state": torch.zeros(2, D)}
    policy.select_action(good)
    belief, step = policy.model.belief.clone(), policy._step
    cases = [
        ({"observation.state": torch.full((2, D), NAN)}, ValueError),
        ({"observation.state": torch.zeros(2, D + 1)}, ValueError),  # the user's D, not D + 1
        ({"observation.state": [[0.0, 0.0]]}, TypeError),
        ({"state": torch.zeros(2, D)}, ValueError),
    ]
    for batch, error in cases:
        with pytest.raises(error, match=r"^batch"):
            policy.select_action(batch)
        assert torch.equal(policy.model.belief, belief) and policy._step == step
    with pytest.raises(ValueError, match=rf"shape \(\.\.\., {D}\)"):
        policy.select_action({"observation.state": torch.zeros(2, D + 1)})
    # the dtype rule: float64 observations give float64 actions
    assert policy.select_action({"observation.state": torch.zeros(2, D, dtype=F64)}).dtype == F64


def test_lerobot_config_fields_are_type_checked():
    pytest.importorskip("lerobot.policies")
    from torch_eioc.integrations.lerobot import LeRobotEIOCConfig

    base = dict(device="cpu", push_to_hub=False)
    bad: list[tuple[dict[str, Any], type[Exception], str]] = [
        ({"phase_feature": "false"}, TypeError, "phase_feature"),
        ({"state_trees": 2.5}, TypeError, "state_trees"),
        ({"fit_seed": "0"}, TypeError, "fit_seed"),
        ({"fit_dtype": "float16"}, ValueError, "fit_dtype"),
        ({"control_cost": 0.0}, ValueError, "control_cost"),
        ({"stickiness": 2.0}, ValueError, "stickiness"),
        ({"mode": -1}, ValueError, "mode"),
        ({"horizon": 0}, ValueError, "horizon"),
        ({"fit_episodes": [0, "1"]}, TypeError, r"fit_episodes\[1\]"),
        ({"fit_episodes": "0,1"}, TypeError, "fit_episodes"),
        ({"belief_weighted": 1}, TypeError, "belief_weighted"),
        ({"n_obs_steps": 2}, ValueError, "n_obs_steps"),
    ]
    for kwargs, error, name in bad:
        with pytest.raises(error, match=rf"^{name}"):
            LeRobotEIOCConfig(**{**base, **kwargs})


def test_select_action_nan_policy_keeps_the_belief():
    policy = _policy()
    policy.reset(batch_size=3)
    obs = _x(3)
    policy.select_action(obs)
    belief = policy.belief.clone()
    bad = obs.clone()
    bad[1, 0] = NAN
    with pytest.raises(ValueError, match=r"^obs must be finite"):
        policy.select_action(bad)
    assert torch.equal(policy.belief, belief)  # the previous belief is kept
    u = policy.select_action(obs)  # and the episode continues
    assert bool(torch.isfinite(u).all())


# ------------------------------------------------------------------ 3. extreme inputs vs oracles
def _oracle_parts(ens: CostToGoEnsemble) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    comps = ens.components
    with torch.no_grad():  # the parameters, widened before any arithmetic
        mean = comps.mean.double().numpy()
        chol = comps.scale_tril().double()
        cov = (chol @ chol.mT).numpy()
        log_w = torch.log_softmax(comps.weight_logits.double(), -1).numpy()
    return mean, cov, log_w, comps.mode_index.numpy()


def _oracle_log_terms(ens: CostToGoEnsemble, x: torch.Tensor) -> np.ndarray:
    """``log w_k + log N(x; μ_k, S_k)`` ``(N, K)`` in float64 (scipy)."""
    mean, cov, log_w, _ = _oracle_parts(ens)
    pts = x.double().reshape(-1, ens.dim).numpy()
    logpdf = [multivariate_normal(mean[k], cov[k]).logpdf(pts) for k in range(len(mean))]
    return np.stack([np.atleast_1d(v) for v in logpdf], -1) + log_w


def _oracle_cost(ens: CostToGoEnsemble, x: torch.Tensor) -> torch.Tensor:
    return torch.from_numpy(-np_logsumexp(_oracle_log_terms(ens, x), axis=-1))


def _oracle_mode_costs(ens: CostToGoEnsemble, x: torch.Tensor) -> torch.Tensor:
    terms = _oracle_log_terms(ens, x)
    _, _, log_w, mode = _oracle_parts(ens)
    out = []
    for s in range(ens.n_modes):
        sel = mode == s
        out.append(-(np_logsumexp(terms[:, sel], axis=-1) - np_logsumexp(log_w[sel])))
    return torch.from_numpy(np.stack(out, -1))


@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6])
def test_float32_far_states_match_the_float64_oracle(scale):
    ens = _ens32()
    x = _x(16, scale=scale, dtype=F32)
    cost = ens.cost(x)
    assert cost.dtype == F32
    torch.testing.assert_close(cost.double(), _oracle_cost(ens, x), rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(
        ens.mode_costs(x).double(), _oracle_mode_costs(ens, x), rtol=1e-6, atol=1e-5
    )


def test_responsibilities_far_from_every_component_are_not_nan():
    # |x| = 1e15: every float32 component cost overflows float32 taken alone (~1e30 · λ), but
    # the aggregation runs in float64, so the posterior is exact.
    ens = _ens32()
    x = _x(8, scale=1e15, dtype=F32)
    resp = ens.responsibilities(x)
    terms = _oracle_log_terms(ens, x)
    oracle = np.exp(terms - np_logsumexp(terms, axis=-1, keepdims=True))
    assert resp.dtype == F32 and bool(torch.isfinite(resp).all())
    torch.testing.assert_close(resp.double(), torch.from_numpy(oracle), rtol=0, atol=1e-6)
    assert bool(torch.isfinite(ens.grad(x)).all())


def test_overflowing_costs_raise_instead_of_inf():
    ens = _ens32()
    x = _x(4, scale=1e20, dtype=F32)  # J ~ 1e40 > float32 max
    with pytest.raises(ValueError, match=r"^x is too far from the model for torch\.float32"):
        ens.cost(x)
    with pytest.raises(ValueError, match=r"^x is too far"):
        ens.components(x)
    exact = ens.cost(x.double())  # the same states in float64: finite and exact
    torch.testing.assert_close(exact, _oracle_cost(ens, x), rtol=1e-9, atol=0)
    with pytest.raises(ValueError, match=r"^x is too far from the model for torch\.float64"):
        _ens().cost(_x(4, scale=1e200))


def test_tiny_covariances_match_the_oracle_within_the_expansion_bound():
    # Costs are an expanded quadratic form about the centre c of the means (one matrix product
    # for all components); its documented rounding is eps · λ_max · |x - c|², which tiny
    # covariances (λ = 1e10) make visible: the test checks that bound, not a loosened one.
    gen = torch.Generator().manual_seed(5)
    mean = torch.randn(3, D, generator=gen, dtype=F64)
    cov = 1e-10 * torch.eye(D, dtype=F64).expand(3, D, D)
    comps = QuadraticCostToGo.from_moments(mean, cov, torch.ones(3, dtype=F64), scale_floor=1e-12)
    ens = CostToGoEnsemble(comps)
    x = mean[:, None, :] + 1e-5 * torch.randn(3, 4, D, generator=gen, dtype=F64)
    bound = 4 * torch.finfo(F64).eps * 1e10 * float((x - mean.mean(0)).square().sum(-1).max())
    torch.testing.assert_close(ens.cost(x).reshape(-1), _oracle_cost(ens, x), rtol=0, atol=bound)
    assert bound < 1e-4  # still a tight check of a cost of about -21


def test_integer_inputs_are_promoted_not_truncated():
    ens, dyn = _ens(), _dyn()
    xi = torch.tensor([[1, -2], [0, 3]])
    xf = xi.to(F64)
    for fn in (
        ens.cost,
        ens.mode_costs,
        ens.grad,
        ens.components,
        lambda v: soft_min_control(ens, dyn, v),
        lambda v: lq_control(ens, dyn, v, mode=1),
        lambda v: transition_log_likelihood(ens, dyn, v, v),
        lambda v: _policy().select_action(v),
        lambda v: pendulum_passive(v, PendulumParams()),
    ):
        out_i, out_f = fn(xi), fn(xf)
        assert out_i.is_floating_point()
        torch.testing.assert_close(out_i.double(), out_f.double(), rtol=1e-6, atol=1e-7)
    assert ens.cost(xi).dtype == F64  # promoted to the module's dtype
    assert Demonstrations(torch.ones(2, 3, D, dtype=torch.long)).states.dtype == torch.float32


@pytest.mark.parametrize(("dtype", "rtol"), [(F64, 1e-12), (F32, 1e-6)])
def test_belief_filter_with_huge_and_infinite_costs(dtype, rtol):
    # float64 costs J ≈ 1e12 differ by 3 nats: a float32 filter must centre them before it
    # converts them (1e12 and 1e12 + 3 are the same float32 number).
    prior = torch.full((3,), 1 / 3, dtype=dtype)
    filt = ModeBeliefFilter(3, transition="uniform", prior=prior)
    costs = torch.tensor([[1e12, 1e12 + 3.0, INF]], dtype=F64)
    log_b = filt.step(filt.initial_log_belief((1,)), costs)
    expected = torch.softmax(torch.tensor([[0.0, -3.0, -INF]], dtype=F64), -1)
    assert log_b.dtype == F64  # the promoted dtype of the data
    torch.testing.assert_close(log_b.exp(), expected, rtol=rtol, atol=0)


def _single_component_modes(dtype: torch.dtype) -> CostToGoEnsemble:
    gen = torch.Generator().manual_seed(11)
    mean = torch.randn(S, D, generator=gen, dtype=F64)
    a = torch.randn(S, D, D, generator=gen, dtype=F64)
    cov = a @ a.mT + 0.5 * torch.eye(D, dtype=F64)
    comps = QuadraticCostToGo.from_moments(mean, cov, mode_index=torch.arange(S))
    return CostToGoEnsemble(comps).to(dtype)


@pytest.mark.parametrize(("dtype", "rtol"), [(F64, 1e-9), (F32, 2e-4)])
@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6])
def test_lq_control_far_states_match_eq6(dtype, rtol, scale):
    ens = _single_component_modes(dtype)
    dyn = copy.deepcopy(_dyn()).to(dtype)
    x = _x(5, scale=scale, dtype=dtype)
    mean, cov, _, _ = _oracle_parts(ens)
    a_mat, b_mat, r_mat = (t.double().numpy() for t in (dyn.A, dyn.B, dyn.R))
    f = x.double().numpy() @ a_mat.T
    for s in range(S):
        lam = np.linalg.inv(cov[s])
        u_eq6 = -np.linalg.solve(r_mat + b_mat.T @ lam @ b_mat, b_mat.T @ lam @ (f - mean[s]).T).T
        u = lq_control(ens, dyn, x, mode=s)
        assert u.dtype == dtype and bool(torch.isfinite(u).all())
        torch.testing.assert_close(u.double(), torch.from_numpy(u_eq6), rtol=rtol, atol=rtol)
        policy = EIOCPolicy(ens, dyn, controller="fixed", mode=s)
        torch.testing.assert_close(
            policy.select_action(x).double(), torch.from_numpy(u_eq6), rtol=rtol, atol=rtol
        )


@pytest.mark.parametrize(("dtype", "rtol"), [(F64, 1e-8), (F32, 1e-4)])
def test_long_horizon_lqr_gain_matches_the_dare(dtype, rtol):
    a_mat = torch.tensor([[1.0, 0.1], [0.0, 1.0]], dtype=dtype)
    b_mat = torch.tensor([[0.0], [0.1]], dtype=dtype)
    q_mat, r_mat = torch.eye(2, dtype=dtype), 0.01 * torch.eye(1, dtype=dtype)
    sol = solve_lqr(a_mat, b_mat, q_mat, r_mat, Q_T=q_mat, horizon=400)
    p_inf = solve_discrete_are(*(t.double().numpy() for t in (a_mat, b_mat, q_mat, r_mat)))
    bt_p = b_mat.double().numpy().T @ p_inf
    gain = -np.linalg.solve(
        r_mat.double().numpy() + bt_p @ b_mat.double().numpy(), bt_p @ a_mat.double().numpy()
    )
    assert sol.K.dtype == dtype and bool(torch.isfinite(sol.K).all())
    torch.testing.assert_close(sol.K[0].double(), torch.from_numpy(gain), rtol=rtol, atol=rtol)


# Every entry point, at finite states ever further away: a finite result or a ValueError naming
# x, never a silent NaN or infinity (log-beliefs may be -inf: a zero probability).
FAR_ENTRIES: list[tuple[str, Callable[[Any, Any, torch.Tensor], torch.Tensor]]] = [
    ("cost", lambda e, d, x: e.cost(x)),
    ("mode_costs", lambda e, d, x: e.mode_costs(x)),
    ("responsibilities", lambda e, d, x: e.responsibilities(x)),
    ("grad", lambda e, d, x: e.grad(x)),
    ("mode_grad", lambda e, d, x: e.mode_grad(x)),
    ("components", lambda e, d, x: e.components(x)),
    ("transition_ll", lambda e, d, x: transition_log_likelihood(e, d, x, x)),
    ("transition_ll.mode", lambda e, d, x: transition_log_likelihood(e, d, x, x, reduction="mode")),
    ("maxent_ll", lambda e, d, x: maxent_log_likelihood(e, x)),
    ("log_partition", lambda e, d, x: log_partition(e, d, x)),
    ("moments", lambda e, d, x: transition_moments(e, d, x)[0]),
    ("lower_bound", lambda e, d, x: maxent_lower_bound(e, d, x, x)),
    ("soft_min", lambda e, d, x: soft_min_control(e, d, x)),
    ("lq_control", lambda e, d, x: lq_control(e, d, x)),
    ("lq_control.mode", lambda e, d, x: lq_control(e, d, x, mode=1)),
    ("next_state", lambda e, d, x: next_state_target(e, d, x).u),
    ("select_action", lambda e, d, x: EIOCPolicy(e, d).select_action(x)),
    ("select_action.mixture", lambda e, d, x: EIOCPolicy(e, d, controller="mixture")(x)),
    ("filter_states", lambda e, d, x: ModeBeliefFilter(S).filter_states(e, x[None]).exp()),
]
FAR_SCALES = [(F32, 1e6), (F32, 1e15), (F32, 1e20), (F64, 1e6), (F64, 1e100), (F64, 1e200)]


@pytest.mark.parametrize(("dtype", "scale"), FAR_SCALES)
@pytest.mark.parametrize("call", [pytest.param(c, id=i) for i, c in FAR_ENTRIES])
def test_far_states_give_a_finite_result_or_a_named_error(call, dtype, scale):
    ens = _ens32() if dtype == F32 else _ens()
    dyn = copy.deepcopy(_dyn()).to(dtype)
    try:
        out = call(ens, dyn, _x(3, scale=scale, dtype=dtype))
    except ValueError as err:
        assert re.match(r"(x|x_next|obs) is too far from the model", str(err)), err
    except FloatingPointError as err:  # the policy's guard: never a NaN action
        assert "non-finite action" in str(err)
    else:
        assert bool(torch.isfinite(out).all())


# ---------------------------------------------------------------------- the dtype rule
def test_dtype_rule_fit():
    demos64 = _demos()
    ens64, _ = EnsembleIOC(_small_cfg()).fit(demos64, _dyn())
    assert ens64.components.mean.dtype == F64  # float64 data give a float64 ensemble
    ens32, _ = EnsembleIOC(_small_cfg(dtype="float32")).fit(demos64, _dyn())
    assert ens32.components.mean.dtype == F32  # unless the config says otherwise
    demos32 = demos64.to(dtype=F32)
    assert EnsembleIOC(_small_cfg()).fit(demos32)[0].components.mean.dtype == F32


def test_dtype_rule_modules_and_controllers():
    ens32, dyn32 = _ens32(), copy.deepcopy(_dyn()).to(F32)
    x64 = _x(3)
    # a float32 module computes in float32 and returns the data's float64
    for out in (
        ens32.cost(x64),
        ens32.mode_costs(x64),
        soft_min_control(ens32, dyn32, x64),
        lq_control(ens32, dyn32, x64, mode=0),
        next_state_target(ens32, dyn32, x64).u,
        EIOCPolicy(ens32, dyn32).select_action(x64),
        transition_log_likelihood(ens32, dyn32, x64, x64),
    ):
        assert out.dtype == F64
    torch.testing.assert_close(
        lq_control(ens32, dyn32, x64, mode=0),
        lq_control(ens32, dyn32, x64.float(), mode=0).double(),
    )
    # a float64 module with float32 data returns float32 (computed in float64)
    x32 = x64.float()
    for out in (_ens().cost(x32), lq_control(_ens(), _dyn(), x32), _policy().select_action(x32)):
        assert out.dtype == F32
    torch.testing.assert_close(_ens().cost(x32), _ens().cost(x32.double()).float())
    # several data arguments: their promoted dtype
    assert transition_log_likelihood(_ens(), _dyn(), x32, x64).dtype == F64
    assert solve_lqr(*(_eye().float(),) * 2, _eye(), _eye().float(), horizon=2).K.dtype == F64
    # belief state stays in the module's dtype
    policy = EIOCPolicy(ens32, dyn32)
    policy.select_action(x64)
    assert policy.belief.dtype == F32


# ---------------------------------------------------------------------- 4. hypothesis
_INT_FIELDS = [name for name, spec in CONFIG_SPECS.items() if spec.kind == "int"]
_NOT_INT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4),
    st.booleans(),
    st.lists(st.integers(), max_size=2),
)


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(_INT_FIELDS), value=_NOT_INT)
def test_any_non_int_is_a_type_error_naming_the_field(field, value):
    with pytest.raises(TypeError, match=rf"^{field} must be an int"):
        EIOCConfig(**{field: value})


_FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(coords=st.lists(_FINITE, min_size=D, max_size=D))
def test_cost_at_any_finite_state_matches_the_oracle(coords):
    x = torch.tensor([coords], dtype=F64)
    torch.testing.assert_close(_ens().cost(x), _oracle_cost(_ens(), x), rtol=1e-9, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(coords=st.lists(_FINITE, min_size=2 * D, max_size=2 * D))
def test_select_action_at_any_finite_state_is_finite(coords):
    obs = torch.tensor(coords, dtype=F64).reshape(2, D)
    policy = _policy()
    for _ in range(2):
        u = policy.select_action(obs)
        assert u.shape == (2, D) and bool(torch.isfinite(u).all())
        assert bool(torch.isfinite(policy.belief).all())


def test_case_count():
    cases = len(TENSOR_CASES) + len(FIELD_CASES) + len(OTHER_CASES) + len(STATE_CASES)
    assert cases + len(LEROBOT_CASES) >= 150
