"""The intent-gated belief (:class:`torch_eioc.IntentGate`): observer, goals, gate, policy."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import optimize

from torch_eioc import EIOCPolicy, IntentGate, ModeBeliefFilter
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import LinearDynamics
from torch_eioc.ensemble import CostToGoEnsemble

F64 = torch.float64
# a 2-D, three-mode ensemble: mode 0 two components, modes 1 and 2 one each
MEANS = [[-2.0, 0.0], [-1.0, 1.5], [2.0, 0.5], [0.0, -2.5]]
STDS = [[0.5, 0.8], [0.3, 0.4], [0.6, 0.5], [0.7, 0.3]]
CORR = [0.3, -0.2, 0.0, 0.4]  # the Cholesky factor's off-diagonal
WEIGHTS = [0.3, 0.2, 0.3, 0.2]
MODES = [0, 0, 1, 2]
# mode 0 is absorbing, 1 and 2 switch between each other (the mail-delivery pattern)
T = [[1.0, 0.0, 0.0], [0.0, 0.8, 0.2], [0.0, 0.2, 0.8]]


def _ensemble(dtype: torch.dtype = F64) -> CostToGoEnsemble:
    tril = torch.diag_embed(torch.tensor(STDS, dtype=F64))
    tril[:, 1, 0] = torch.tensor(CORR, dtype=F64)
    comps = QuadraticCostToGo(
        torch.tensor(MEANS, dtype=F64),
        tril,
        log_weights=torch.tensor(WEIGHTS, dtype=F64).log(),
        mode_index=torch.tensor(MODES),
    )
    return CostToGoEnsemble(comps).to(dtype)


def _dynamics(dtype: torch.dtype = F64, du: int = 2) -> LinearDynamics:
    a = torch.tensor([[1.0, 0.1], [0.0, 0.9]], dtype=F64)
    b = torch.tensor([[0.2, 0.05], [0.0, 0.3]], dtype=F64)[:, :du]
    r = torch.tensor([[1.5, 0.2], [0.2, 0.8]], dtype=F64)[:du, :du]
    noise = torch.tensor([[0.02, 0.005], [0.005, 0.03]], dtype=F64)
    return LinearDynamics(a, b, r, c=torch.tensor([0.1, -0.05], dtype=F64), noise_cov=noise).to(
        dtype
    )


def _filter(dtype: torch.dtype = F64, prior: int = 1) -> ModeBeliefFilter:
    p = torch.zeros(3, dtype=dtype)
    p[prior] = 1.0
    return ModeBeliefFilter(
        3, transition=torch.tensor(T, dtype=dtype), prior=p, learnable=False
    ).to(dtype)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(F64).numpy()


def test_disturbance_is_the_weighted_least_squares_input() -> None:
    """``d`` minimises ``‖x' - f(x) - B (u + d)‖²_{Σ0⁻¹}`` (scipy), ``w`` with ``u = 0``."""
    dyn = _dynamics(du=1)  # B has fewer columns than rows: a real projection
    gate = IntentGate(threshold=1.0)
    gen = torch.Generator().manual_seed(0)
    x, x_next = torch.randn(2, 5, 2, generator=gen, dtype=F64)
    u = torch.randn(5, 1, generator=gen, dtype=F64)
    d, w = gate.disturbance(dyn, x, u, x_next)
    a, c = _np(dyn.A), _np(dyn.c)
    b, inv = _np(dyn.B), np.linalg.inv(_np(dyn.noise_cov))
    for i in range(5):
        res = _np(x_next[i]) - a @ _np(x[i]) - c

        def loss(v: np.ndarray, res: np.ndarray = res) -> float:
            e = res - b @ v
            return float(e @ inv @ e)

        want_w = optimize.minimize(loss, np.zeros(1), tol=1e-12).x
        ui = _np(u[i])
        want_d = optimize.minimize(lambda v, ui=ui: loss(v + ui), np.zeros(1), tol=1e-12).x
        np.testing.assert_allclose(_np(w[i]), want_w, atol=1e-6)
        np.testing.assert_allclose(_np(d[i]), want_d, atol=1e-6)
    r = _np(dyn.R)
    np.testing.assert_allclose(
        _np(gate.norm(dyn, d)), np.sqrt(np.einsum("ni,ij,nj->n", _np(d), r, _np(d)))
    )


@pytest.mark.parametrize("du", [1, 2])
def test_goal_controls_minimise_each_modes_best_component(du: int) -> None:
    """``v_s`` is the minimiser over ``v`` of ``min_{k ∈ s} J_k(x + B v) - log w_k`` (scipy)."""
    ens, dyn = _ensemble(), _dynamics(du=du)
    gate = IntentGate(threshold=1.0, goal_phase=None)
    x = torch.tensor([[0.5, 0.2], [-1.5, -1.0], [3.0, 2.0]], dtype=F64)
    got = gate.goal_controls(ens, dyn, x)
    assert got.shape == (3, 3, du)
    b = _np(dyn.B)
    log_w = np.log(WEIGHTS)
    for i, s in itertools.product(range(3), range(3)):
        best, best_v = math.inf, None
        for k in (k for k in range(4) if MODES[k] == s):

            def cost(v: np.ndarray, k: int = k, i: int = i) -> float:
                y = torch.as_tensor(_np(x[i]) + b @ v).unsqueeze(0)
                with torch.no_grad():
                    return float(ens.components(y)[0, k]) - log_w[k]

            sol = optimize.minimize(cost, np.zeros(du), tol=1e-12)
            if sol.fun < best:
                best, best_v = sol.fun, sol.x
        np.testing.assert_allclose(_np(got[i, s]), best_v, atol=1e-5)


def test_goal_phase_replaces_the_last_feature() -> None:
    """With ``goal_phase`` the goals are those of the state whose last feature is replaced."""
    ens, dyn = _ensemble(), _dynamics()
    x = torch.tensor([[0.5, 0.2], [-1.5, -1.0]], dtype=F64)
    moved = x.clone()
    moved[:, -1] = 0.7
    want = IntentGate(threshold=1.0, goal_phase=None).goal_controls(ens, dyn, moved)
    got = IntentGate(threshold=1.0, goal_phase=0.7).goal_controls(ens, dyn, x)
    torch.testing.assert_close(got, want)


def _push(dyn: LinearDynamics, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    return dyn.step(x, u + d)


def _towards(ens: CostToGoEnsemble, dyn: LinearDynamics, x: torch.Tensor, s: int) -> torch.Tensor:
    """A control-space disturbance along mode ``s``'s goal direction (2 units of ‖·‖_R)."""
    gate = IntentGate(threshold=1.0, goal_phase=None)
    v = gate.goal_controls(ens, dyn, x)[..., s, :]
    return 2.0 * v / gate.norm(dyn, v).unsqueeze(-1)


@pytest.mark.parametrize(
    "compatible, own", [("evidence", "evidence"), ("follow", "evidence"), ("follow", "predict")]
)
def test_gate_step_against_a_brute_force_decision(compatible: str, own: str) -> None:
    """Per environment: detected or not, intent by the largest cosine, ``T`` compatibility,
    then prediction only / eq. 13 / the intent, computed independently with the filter."""
    ens, dyn, bf = _ensemble(), _dynamics(), _filter()
    gate = IntentGate(threshold=0.5, hold=0, goal_phase=None, compatible=compatible, own=own)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(6, 2, generator=gen, dtype=F64)
    u = 0.3 * torch.randn(6, 2, generator=gen, dtype=F64)
    # envs 0-2 pushed towards modes 0, 1, 2; env 3 a tiny disturbance; 4, 5 towards 0 and 2
    d = torch.stack([_towards(ens, dyn, x[i], s) for i, s in enumerate([0, 1, 2, 0, 0, 2])])
    d[3] *= 0.01
    x_next = _push(dyn, x, u, d)
    prior = torch.log(torch.tensor([[1e-9, 1 - 2e-9, 1e-9]] * 4 + [[1e-9, 1e-9, 1 - 2e-9]] * 2))
    prior = torch.log_softmax(prior.to(F64), -1)
    state = gate.initial_state(x, 2, 3)._replace(u=u)
    costs = ens.mode_costs(x_next)
    updated = bf.step(prior, costs)
    out, new, decision = gate.step(ens, dyn, bf.log_transition(), state, x_next, prior, updated)
    t = np.array(T)
    for i in range(6):
        dist = _np(x_next[i]) - _np(dyn.A) @ _np(x[i]) - _np(dyn.c) - _np(dyn.B) @ _np(u[i])
        g = np.linalg.solve(_np(dyn.B), dist)  # square B: the disturbance itself
        pushed = math.sqrt(g @ _np(dyn.R) @ g) > 0.5
        if not pushed:
            assert int(decision[i]) == 0
            torch.testing.assert_close(out[i], updated[i])
            continue
        motion = np.linalg.solve(_np(dyn.B), _np(x_next[i]) - _np(dyn.A) @ _np(x[i]) - _np(dyn.c))
        goals = _np(gate.goal_controls(ens, dyn, x[i]))
        rm = _np(dyn.R)
        cos = [motion @ rm @ v / math.sqrt((motion @ rm @ motion) * (v @ rm @ v)) for v in goals]
        intent = int(np.argmax(cos))
        current = int(prior[i].argmax())
        if t[current, intent] == 0 or (own == "predict" and intent == current):
            assert int(decision[i]) == 2
            torch.testing.assert_close(out[i], bf.predict(prior[i]))
        else:
            assert int(decision[i]) == 1
            if compatible == "evidence":
                torch.testing.assert_close(out[i], updated[i])
            else:
                want = torch.full((3,), -math.inf, dtype=F64)
                want[intent] = 0.0
                torch.testing.assert_close(out[i].exp(), want.exp(), atol=1e-300, rtol=0)
        np.testing.assert_allclose(_np(new.score[i]), cos, atol=1e-12)
    # the pushes: towards 0 from mode 1 (incompatible), 1 and 2 (compatible), none, ...
    assert decision.tolist() == ([2, 2, 1, 0, 2, 2] if own == "predict" else [2, 1, 1, 0, 2, 1])


def test_window_holds_and_accumulates_then_closes() -> None:
    """The window stays ``hold`` steps after the last push; scores add over pushed steps and
    restart with a new window."""
    ens, dyn, bf = _ensemble(), _dynamics(), _filter()
    gate = IntentGate(threshold=0.5, hold=2, goal_phase=None)
    x = torch.tensor([[0.5, 0.2]], dtype=F64)
    u = torch.zeros(1, 2, dtype=F64)
    log_b = torch.log_softmax(torch.tensor([[-30.0, 0.0, -30.0]], dtype=F64), -1)
    state = gate.initial_state(x, 2, 3)
    decisions, scores = [], []
    pushes = [True, True, False, False, False, True]
    for pushed in pushes:
        d = _towards(ens, dyn, state.x, 0) if pushed else torch.zeros(1, 2, dtype=F64)
        x_next = _push(dyn, state.x, u, d)
        updated = bf.step(log_b, ens.mode_costs(x_next))
        out, state, decision = gate.step(
            ens, dyn, bf.log_transition(), state, x_next, log_b, updated
        )
        decisions.append(int(decision[0]))
        scores.append(state.score[0].clone())
        log_b = out
    assert decisions == [2, 2, 2, 2, 0, 2]
    # pushed steps add their cosines; unpushed steps in the window keep the score; a new window
    # starts from zero
    assert float(scores[1][0]) > float(scores[0][0]) > 0
    torch.testing.assert_close(scores[2], scores[1])
    assert float(scores[5][0]) <= 1.0 + 1e-12


def _policy(gate: IntentGate | None, dtype: torch.dtype = F64) -> EIOCPolicy:
    return EIOCPolicy(
        _ensemble(dtype), _dynamics(dtype), belief_filter=_filter(dtype), intent_gate=gate
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_policy_incompatible_push_is_prediction_only_compatible_is_eq13(
    dtype: torch.dtype,
) -> None:
    """In the policy: unpushed steps are eq. 13 exactly; a push towards a mode ``T`` forbids
    leaves the belief at the prediction of the previous one; a compatible push is eq. 13."""
    gate = IntentGate(threshold=0.5, hold=1, goal_phase=None)
    ens, dyn = _ensemble(dtype), _dynamics(dtype)
    gated, plain = _policy(gate, dtype), _policy(None, dtype)
    gated.reset(2)
    plain.reset(2)
    x = torch.tensor([[0.5, 0.2], [1.5, 0.4]], dtype=dtype)
    u_g, u_p = gated.select_action(x), plain.select_action(x)
    torch.testing.assert_close(u_g, u_p)
    x1 = dyn.step(x, u_g)  # exactly the commanded step: no push
    u_g, u_p = gated.select_action(x1), plain.select_action(x1)
    torch.testing.assert_close(gated.log_belief, plain.log_belief)
    assert gated.gate_decision is not None and gated.gate_decision.tolist() == [0, 0]
    before = gated.log_belief.clone()
    d = torch.stack([_towards(ens, dyn, x1[0], 0), _towards(ens, dyn, x1[1], 2)])
    x2 = dyn.step(x1, u_g + d)
    gated.select_action(x2)
    assert gated.gate_decision.tolist() == [2, 1]
    bf = gated.belief_filter
    torch.testing.assert_close(gated.log_belief[0], bf.predict(before[0]))
    torch.testing.assert_close(gated.log_belief[1], bf.step(before[1], ens.mode_costs(x2[1])))


def test_policy_leading_batch_dims_and_episode_state() -> None:
    """``(2, 3, D)`` observations; an episode state saved and restored replays a step."""
    gate = IntentGate(threshold=0.5, hold=1, goal_phase=None)
    pol = _policy(gate)
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(2, 3, 2, generator=gen, dtype=F64)
    u = pol.select_action(x)
    assert u.shape == (2, 3, 2)
    x1 = _dynamics().step(x, u + 3.0 * torch.randn(2, 3, 2, generator=gen, dtype=F64))
    saved = pol.episode_state()
    pol.select_action(x1)
    first, decision = pol.log_belief.clone(), pol.gate_decision
    assert decision is not None and decision.shape == (2, 3)
    pol.set_episode_state(saved)
    pol.select_action(x1)
    torch.testing.assert_close(pol.log_belief, first)


def test_compile_step_falls_back_to_the_eager_step() -> None:
    """With a gate the fused step is not used (the gate needs the eager step)."""
    gate = IntentGate(threshold=0.5, goal_phase=None)
    pol = EIOCPolicy(
        _ensemble(), _dynamics(), belief_filter=_filter(), intent_gate=gate, compile_step=True
    )
    pol.reset(1)
    pol.select_action(torch.tensor([[0.5, 0.2]], dtype=F64))
    assert not pol._fusable()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"threshold": 0.0}, "threshold"),
        ({"threshold": -1.0}, "threshold"),
        ({"threshold": math.nan}, "threshold"),
        ({"threshold": 1.0, "hold": -1}, "hold"),
        ({"threshold": 1.0, "goal_phase": math.inf}, "goal_phase"),
        ({"threshold": 1.0, "compatible": "copy"}, "compatible"),
        ({"threshold": 1.0, "own": "follow"}, "own"),
    ],
)
def test_bad_arguments(kwargs: dict[str, object], match: str) -> None:
    """Out-of-range settings raise ``ValueError`` naming the argument."""
    with pytest.raises(ValueError, match=match):
        IntentGate(**kwargs)  # type: ignore[arg-type]


def test_bad_types() -> None:
    """A non-number setting or a non-gate ``intent_gate`` raises ``TypeError``."""
    with pytest.raises(TypeError, match="threshold"):
        IntentGate(threshold="1")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="hold"):
        IntentGate(threshold=1.0, hold=1.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="intent_gate"):
        EIOCPolicy(_ensemble(), _dynamics(), intent_gate="gate")  # type: ignore[arg-type]


def test_bad_tensors_name_the_argument() -> None:
    """Wrong shapes or non-finite values raise ``ValueError`` naming the argument."""
    ens, dyn = _ensemble(), _dynamics()
    gate = IntentGate(threshold=1.0, goal_phase=None)
    x = torch.zeros(2, 2, dtype=F64)
    with pytest.raises(ValueError, match="x_next"):
        gate.disturbance(dyn, x, torch.zeros(2, 2, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match="u"):
        gate.disturbance(dyn, x, torch.zeros(2, 1, dtype=F64), x)
    with pytest.raises(ValueError, match="x"):
        gate.disturbance(dyn, torch.full((2, 2), math.nan, dtype=F64), x[:, :2], x)
    with pytest.raises(ValueError, match="x"):
        gate.goal_controls(ens, dyn, torch.zeros(2, 3, dtype=F64))
    state = gate.initial_state(x, 2, 3)
    log_b = torch.log_softmax(torch.zeros(2, 3, dtype=F64), -1)
    with pytest.raises(ValueError, match="log_transition"):
        gate.step(ens, dyn, torch.zeros(2, 2, dtype=F64), state, x, log_b, log_b)
