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
        ({"threshold": 1.0, "min_transition": 0.0}, "min_transition"),
        ({"threshold": 1.0, "min_transition": 1.0}, "min_transition"),
        ({"threshold": 1.0, "min_transition": math.nan}, "min_transition"),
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
    with pytest.raises(TypeError, match="compatible must be a str, got int"):
        IntentGate(threshold=1.0, compatible=3)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="own must be a str, got NoneType"):
        IntentGate(threshold=1.0, own=None)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="intent_gate"):
        EIOCPolicy(_ensemble(), _dynamics(), intent_gate="gate")  # type: ignore[arg-type]


def test_bad_tensors_name_the_argument() -> None:
    """Wrong shapes or non-finite values raise ``ValueError`` naming the argument."""
    ens, dyn = _ensemble(), _dynamics()
    gate = IntentGate(threshold=1.0, goal_phase=None)
    x = torch.zeros(2, 2, dtype=F64)
    with pytest.raises(ValueError, match=r"x_next must have shape \(\.\.\., 2\), got \(2, 3\)"):
        gate.disturbance(dyn, x, torch.zeros(2, 2, dtype=F64), torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"^u must have shape \(\.\.\., 2\), got \(2, 1\)"):
        gate.disturbance(dyn, x, torch.zeros(2, 1, dtype=F64), x)
    with pytest.raises(ValueError, match=r"^x must be finite, found nan"):
        gate.disturbance(dyn, torch.full((2, 2), math.nan, dtype=F64), x[:, :2], x)
    with pytest.raises(ValueError, match=r"^x must have shape \(\.\.\., 2\), got \(2, 3\)"):
        gate.goal_controls(ens, dyn, torch.zeros(2, 3, dtype=F64))
    state = gate.initial_state(x, 2, 3)
    log_b = torch.log_softmax(torch.zeros(2, 3, dtype=F64), -1)
    with pytest.raises(
        ValueError, match=r"log_transition must have shape \(S, S\) = \(3, 3\), got \(2, 2\)"
    ):
        gate.step(ens, dyn, torch.zeros(2, 2, dtype=F64), state, x, log_b, log_b)


def _floored_filter(floor: float) -> ModeBeliefFilter:
    """The test ``T`` with its zeros replaced by ``floor`` (a fitted or learnable ``T``)."""
    t = torch.tensor(T, dtype=F64)
    t = torch.where(t == 0, floor, t)
    return ModeBeliefFilter(3, transition=t / t.sum(-1, keepdim=True), learnable=False).to(F64)


@pytest.mark.parametrize("min_transition, want", [(1e-3, 2), (1e-8, 1)])
def test_min_transition_forbids_a_floored_transition(min_transition: float, want: int) -> None:
    """``T[1, 0] = 1e-6`` (no exact zero): below ``min_transition`` the push from mode 1
    towards mode 0 is forbidden (prediction only), above it it is compatible (eq. 13)."""
    ens, dyn, bf = _ensemble(), _dynamics(), _floored_filter(1e-6)
    gate = IntentGate(threshold=0.5, goal_phase=None, min_transition=min_transition)
    x = torch.tensor([[0.5, 0.2]], dtype=F64)
    u = torch.tensor([[0.3, -0.1]], dtype=F64)
    x_next = _push(dyn, x, u, _towards(ens, dyn, x[0], 0).unsqueeze(0))
    prior = torch.log_softmax(torch.tensor([[-30.0, 0.0, -30.0]], dtype=F64), -1)
    updated = bf.step(prior, ens.mode_costs(x_next))
    state = gate.initial_state(x, 2, 3)._replace(u=u)
    out, new, decision = gate.step(ens, dyn, bf.log_transition(), state, x_next, prior, updated)
    assert int(new.score.argmax()) == 0 and decision.tolist() == [want]
    torch.testing.assert_close(out, bf.predict(prior) if want == 2 else updated)


def test_a_window_without_intent_is_not_gated() -> None:
    """A person holding the agent still (``x' = f(x)`` while ``u != 0``): pushed, but no motion,
    all cosines ``0``: no intent, so the filter's update (decision ``3``), not mode 0's gate."""
    ens, dyn, bf = _ensemble(), _dynamics(), _filter()
    gate = IntentGate(threshold=0.5, goal_phase=None)
    x = torch.tensor([[0.5, 0.2], [0.5, 0.2]], dtype=F64)
    u = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)
    x_next = dyn.passive(x)
    x_next[1] = _push(dyn, x[1], u[1], _towards(ens, dyn, x[1], 0))  # a real push to mode 0
    d, motion = gate.disturbance(dyn, x, u, x_next)
    assert float(gate.norm(dyn, d)[0].detach()) > 0.5
    assert float(gate.norm(dyn, motion)[0].detach()) < 1e-12
    prior = torch.log_softmax(torch.tensor([[-30.0, 0.0, -30.0]] * 2, dtype=F64), -1)
    updated = bf.step(prior, ens.mode_costs(x_next))
    state = gate.initial_state(x, 2, 3)._replace(u=u)
    out, new, decision = gate.step(ens, dyn, bf.log_transition(), state, x_next, prior, updated)
    assert new.score[0].tolist() == [0.0, 0.0, 0.0] and new.left.tolist() == [1, 1]
    assert decision.tolist() == [3, 2]
    torch.testing.assert_close(out[0], updated[0], rtol=0, atol=0)
    torch.testing.assert_close(out[1], bf.predict(prior[1]))


def test_goal_phase_defaults_to_none() -> None:
    """Without ``goal_phase`` the last feature is the state's own (no silent phase)."""
    ens, dyn = _ensemble(), _dynamics()
    x = torch.tensor([[0.5, 0.2]], dtype=F64)
    gate = IntentGate(threshold=1.0)
    assert gate.goal_phase is None
    want = IntentGate(threshold=1.0, goal_phase=None).goal_controls(ens, dyn, x)
    torch.testing.assert_close(gate.goal_controls(ens, dyn, x), want, rtol=0, atol=0)
    assert not torch.equal(
        IntentGate(threshold=1.0, goal_phase=1.0).goal_controls(ens, dyn, x), want
    )


@pytest.mark.parametrize("old_tuple", [False, True])
def test_restored_without_a_gate_state_skips_one_step(old_tuple: bool) -> None:
    """An episode state without the gate's (``None``, or the older 4-tuple): the next step is
    the filter's (decision ``3``, no push faked from ``x - f(x)``), then the gate restarts."""
    gate = IntentGate(threshold=0.05, goal_phase=None)
    dyn = _dynamics()
    pol, plain = _policy(gate), _policy(None)
    x = torch.tensor([[0.5, 0.2]], dtype=F64)
    pol.select_action(x)
    plain.select_action(x)
    saved = pol.episode_state()
    assert len(saved) == 5 and saved[4] is not None
    pol.set_episode_state(saved[:4] if old_tuple else (*saved[:4], None))
    x1 = dyn.passive(x)  # with u = 0 unpushed; with the real u it is a push
    u1 = pol.select_action(x1)
    torch.testing.assert_close(u1, plain.select_action(x1))
    assert pol.gate_decision is not None and pol.gate_decision.tolist() == [3]
    torch.testing.assert_close(pol.log_belief, plain.log_belief)
    pol.select_action(dyn.step(x1, u1))  # exactly the commanded step from x1
    assert pol.gate_decision.tolist() == [0]
    with pytest.raises(ValueError, match="4-tuple"):
        pol.set_episode_state(saved[:3])  # type: ignore[arg-type]


def test_gate_state_is_detached() -> None:
    """The gate is not differentiable: its state carries no autograd history."""
    gate = IntentGate(threshold=0.5, hold=2, goal_phase=None)
    ens, dyn = _ensemble(), _dynamics()
    pol = _policy(gate)
    x = torch.tensor([[0.5, 0.2]], dtype=F64, requires_grad=True)
    u = pol(x)
    pol(_push(dyn, x, u, _towards(ens, dyn, x[0].detach(), 0).unsqueeze(0)))
    state = pol._gate
    assert state is not None and pol.gate_decision is not None
    assert pol.gate_decision.tolist() == [2]
    assert not any(t.requires_grad for t in (state.x, state.u, state.score))


def test_the_gate_records_the_speed_limited_control() -> None:
    """With ``FrameToJointAction(max_speed=...)`` the gate's ``u`` is the commanded, speed-limited
    tool velocity, not the controller's (so unexecuted motion counts as a disturbance)."""
    pytest.importorskip("pytorch_kinematics")
    from torch_eioc.features import FrameToJointAction, TaskFrameFeatures, frame_dynamics
    from torch_eioc.sim.arm import KinematicArm

    arm = KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.1)
    features = TaskFrameFeatures(arm, 1, frames_at=7)
    action = FrameToJointAction(features, ik_iters=2, max_speed=0.05)
    tril = 0.2 * torch.eye(3, dtype=F64).expand(3, 3, 3)
    means = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    ens = CostToGoEnsemble(QuadraticCostToGo(means, tril, mode_index=torch.arange(3))).to(F64)
    dyn = frame_dynamics(1, 0.1)
    gate = IntentGate(threshold=1.0, goal_phase=None)
    kwargs = {"belief_filter": _filter(), "feature_map": features}
    pol = EIOCPolicy(ens, dyn, action_map=action, intent_gate=gate, **kwargs)  # type: ignore[arg-type]
    raw = EIOCPolicy(ens, dyn, intent_gate=IntentGate(threshold=1.0), **kwargs)  # type: ignore[arg-type]
    obs = torch.cat([arm.q_home, torch.zeros(3, dtype=F64)]).unsqueeze(0)
    pol.select_action(obs)
    u = raw.select_action(obs)
    assert float(u.norm()) > 0.05  # the limit binds
    assert pol._gate is not None and raw._gate is not None
    torch.testing.assert_close(raw._gate.u, u)
    want = u * (0.05 / u.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(pol._gate.u, want)


def test_projector_cache_follows_the_dynamics() -> None:
    """The cached ``(Bᵀ Σ0⁻¹ B)⁻¹ Bᵀ Σ0⁻¹`` is the closed form, and is recomputed after ``B`` is
    edited in place or the dynamics are moved to another dtype."""
    dyn = _dynamics(du=1)
    gate = IntentGate(threshold=1.0)

    def closed_form() -> np.ndarray:
        b, s_inv = _np(dyn.B), np.linalg.inv(_np(dyn.noise_cov))
        return np.linalg.solve(b.T @ s_inv @ b, b.T @ s_inv)

    np.testing.assert_allclose(_np(gate._projector(dyn)), closed_form(), rtol=1e-12)
    assert gate._projector(dyn) is gate._projector(dyn)
    with torch.no_grad():
        dyn.B[0, 0] = 0.7
    np.testing.assert_allclose(_np(gate._projector(dyn)), closed_form(), rtol=1e-12)
    assert gate._projector(dyn.to(torch.float32)).dtype == torch.float32
