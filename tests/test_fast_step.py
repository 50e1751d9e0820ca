"""The fused policy step: evidence, belief update and eq. (6) against the reference path."""

from __future__ import annotations

import math
import os
import warnings

import pytest
import torch
from conftest import random_components, random_spd

import torch_eioc.control.solver as solver_module
from torch_eioc.belief import ModeBeliefFilter, filter_update
from torch_eioc.control import MixtureSolver
from torch_eioc.dynamics import LinearDynamics
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.policy import EIOCPolicy

F64 = torch.float64
DIM, DU, S = 3, 2, 3
TOL = {torch.float32: 1e-4, F64: 1e-10}


def _problem(seed: int, dtype: torch.dtype, *, n: int = 7, k: int = 9, identity: bool = True):
    gen = torch.Generator().manual_seed(seed)
    ens = CostToGoEnsemble(
        random_components(k, DIM, gen, n_modes=S, n_members=2, spread=1.5, dtype=F64)
    )
    A = torch.eye(DIM, dtype=F64) if identity else torch.eye(DIM, dtype=F64) + 0.1
    B = 1.2 * torch.randn(DIM, DU, generator=gen, dtype=F64)
    dyn = LinearDynamics(A, B, random_spd(1, DU, gen)[0])
    x = 1.5 * torch.randn(n, DIM, generator=gen, dtype=F64)
    log_belief = torch.log_softmax(torch.randn(n, S, generator=gen, dtype=F64), -1)
    filt = ModeBeliefFilter.sticky(S, 0.9, tempering=1.0)
    return ens.to(dtype), dyn.to(dtype), filt.to(dtype), x.to(dtype), log_belief.to(dtype)


def _reference(ens, dyn, filt, x, log_belief, **kw):
    """Independent path: the ensemble's mode costs, the checked filter step, the exact solver."""
    costs = ens.mode_costs(x)
    belief = filt.step(log_belief, costs)
    exact = MixtureSolver(ens, dyn, expanded=False)
    u = exact.solve(x, mode=belief.argmax(-1), **kw).u
    return costs, belief, u


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("n", [1, 7])
@pytest.mark.parametrize("iters", [solver_module._FUSED_ITERS, 1])  # 1: most re-solved
def test_belief_step_matches_reference(dtype, n, iters, monkeypatch):
    monkeypatch.setattr(solver_module, "_FUSED_ITERS", iters)
    ens, dyn, filt, x, log_belief = _problem(1, dtype, n=n)
    kw = {"max_iter": 50, "tol": 1e-10 if dtype == F64 else None}
    with torch.no_grad():
        step = MixtureSolver(ens, dyn).belief_step(
            x, log_belief, filt.log_transition(), tempering=filt.tempering, **kw
        )
        costs, belief, u = _reference(ens, dyn, filt, x, log_belief, **kw)
    assert step is not None
    tol = TOL[dtype]
    torch.testing.assert_close(step.costs, costs, rtol=tol, atol=tol)
    torch.testing.assert_close(step.log_belief, belief, rtol=tol, atol=tol)
    torch.testing.assert_close(step.u, u, rtol=10 * tol, atol=10 * tol)
    # the same modes as the float64 exact path (the benchmark's float32 case included)
    ref64 = _reference(ens.double(), dyn.double(), filt.double(), x.double(), log_belief.double())
    torch.testing.assert_close(step.u.double(), ref64[2], rtol=1e-3, atol=1e-3)


def test_belief_step_batched_equals_looped():
    ens, dyn, filt, x, log_belief = _problem(2, F64, n=6)
    solver = MixtureSolver(ens, dyn)
    args = (filt.log_transition(),)
    with torch.no_grad():
        full = solver.belief_step(x, log_belief, *args, tempering=1.0)
        rows = [
            solver.belief_step(x[i : i + 1], log_belief[i : i + 1], *args, tempering=1.0)
            for i in range(6)
        ]
    assert full is not None and all(r is not None for r in rows)
    torch.testing.assert_close(torch.cat([r.u for r in rows if r is not None]), full.u)


def test_belief_step_declines_where_it_does_not_apply():
    ens, dyn, filt, x, log_belief = _problem(3, F64, identity=False)
    log_t = filt.log_transition()
    with torch.no_grad():  # f(x) != x: the evidence cannot be reused
        assert MixtureSolver(ens, dyn).belief_step(x, log_belief, log_t) is None
    ens, dyn, filt, x, log_belief = _problem(3, F64)
    solver = MixtureSolver(ens, dyn)
    assert solver.belief_step(x, log_belief, log_t) is None  # autograd: the exact path
    with torch.no_grad():
        assert solver.belief_step(x, log_belief, log_t, n_starts=0) is None
        assert solver.belief_step(x + 1e9, log_belief, log_t) is None  # expansion inaccurate
        with pytest.raises(ValueError, match="x must have shape"):
            solver.belief_step(x[0], log_belief, log_t)
        with pytest.raises(ValueError, match=r"log_belief must have shape \(N, S\) = \(7, 3\)"):
            solver.belief_step(x, log_belief[:, :2], log_t)
        with pytest.raises(ValueError, match=r"log_transition must have shape \(S, S\)"):
            solver.belief_step(x, log_belief, log_t[:2])


def test_unrolled_newton_is_the_cholesky_solve():
    gen = torch.Generator().manual_seed(4)
    hess = random_spd(5, 7, gen)
    grad = torch.randn(5, 7, generator=gen, dtype=F64)
    d, ok = solver_module._unrolled_newton(hess, grad)
    assert bool(ok.all())
    torch.testing.assert_close(d, -torch.linalg.solve(hess, grad), rtol=1e-10, atol=1e-12)
    indefinite = hess - 2.0 * torch.linalg.eigvalsh(hess)[:, -1:, None] * torch.eye(7, dtype=F64)
    assert not bool(solver_module._unrolled_newton(indefinite, grad)[1].any())


@pytest.mark.parametrize("tempering", [None, 0.5])
@pytest.mark.parametrize("predict", [True, False])
def test_filter_update_is_step_or_correct(tempering, predict):
    gen = torch.Generator().manual_seed(5)
    filt = ModeBeliefFilter.sticky(S, 0.8, tempering=tempering).to(F64)
    log_belief = torch.log_softmax(torch.randn(4, S, generator=gen, dtype=F64), -1)
    costs = 3.0 * torch.randn(4, S, generator=gen, dtype=F64)
    costs[0] = 1.0  # equal costs: the tempered update keeps the belief
    ref = filt.step(log_belief, costs) if predict else filt.correct(log_belief, costs)
    out = filt.update(log_belief, costs, predict=predict)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-14)
    log_t = filt.log_transition() if predict else None
    torch.testing.assert_close(filter_update(log_belief, costs, log_t, tempering=tempering), out)


@pytest.mark.parametrize("batch", [(), (1,), (3, 4)])
@pytest.mark.parametrize("identity", [True, False])
def test_solve_modes_is_solve(batch, identity):
    ens, dyn, _, x, _ = _problem(6, F64, n=12, identity=identity)
    x = x[: math.prod(batch)].reshape(*batch, DIM)
    gen = torch.Generator().manual_seed(6)
    mode = torch.randint(0, S, batch, generator=gen)
    solver = MixtureSolver(ens, dyn)
    with torch.no_grad():
        ev = solver.evidence(x)
        u = solver.solve_modes(ev, mode, tol=1e-12, max_iter=50)
        ref = MixtureSolver(ens, dyn, expanded=False).solve(x, mode=mode, tol=1e-12, max_iter=50)
    torch.testing.assert_close(ev.costs, ens.mode_costs(x), rtol=0, atol=1e-10)
    assert u.shape == (*batch, DU)
    torch.testing.assert_close(u, ref.u, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="mode must have the states' batch shape"):
        solver.solve_modes(ev, mode[..., None])


def _policy(seed: int, dtype: torch.dtype, **kw) -> tuple[EIOCPolicy, torch.Tensor]:
    ens, dyn, _, x, _ = _problem(seed, dtype, n=5)
    return EIOCPolicy(ens, dyn, **kw), x


def _rollout(policy: EIOCPolicy, x: torch.Tensor, steps: int = 3) -> torch.Tensor:
    policy.reset(batch_size=x.shape[0])
    return torch.stack([policy.select_action(x + 0.3 * t) for t in range(steps)])


def test_policy_compile_falls_back_to_the_eager_graph(monkeypatch):
    """A compiler failure warns once and runs the same graph eagerly (no compiling here)."""

    def broken() -> object:
        raise RuntimeError("no compiler")

    monkeypatch.setattr(solver_module, "_compiled_step", broken)
    monkeypatch.setattr(solver_module, "_COMPILE_FAILED", [])
    policy, x = _policy(7, F64)
    ref = _rollout(policy, x)
    policy.compile_step = True
    with pytest.warns(RuntimeWarning, match="no compiler"):
        out = _rollout(policy, x)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-9)
    torch.testing.assert_close(_rollout(policy, x), ref, rtol=0, atol=1e-9)  # warned once


def test_policy_compile_keeps_gradients():
    """Under autograd the compiled policy takes the differentiable path (nothing compiles)."""
    ens, dyn, _, x, _ = _problem(8, F64, n=2, k=6)
    mean = ens.components.mean
    assert mean.requires_grad

    def loss(policy: EIOCPolicy) -> torch.Tensor:
        policy.reset(batch_size=2)
        policy(x)
        return policy(x + 0.2).square().sum()

    compiled, eager = EIOCPolicy(ens, dyn, compile_step=True), EIOCPolicy(ens, dyn)
    (g_compiled,) = torch.autograd.grad(loss(compiled), mean)
    (g_eager,) = torch.autograd.grad(loss(eager), mean)
    torch.testing.assert_close(g_compiled, g_eager, rtol=0, atol=0)
    direction = torch.randn(mean.shape, generator=torch.Generator().manual_seed(8), dtype=F64)
    eps = 1e-6
    with torch.no_grad():
        mean.add_(eps * direction)
        plus = loss(eager)
        mean.sub_(2 * eps * direction)
        minus = loss(eager)
        mean.add_(eps * direction)
    fd = (plus - minus) / (2 * eps)
    assert float(g_eager.abs().max()) > 0
    torch.testing.assert_close((g_eager * direction).sum(), fd, rtol=1e-5, atol=1e-8)


@pytest.mark.skipif(
    os.environ.get("TORCH_EIOC_TEST_COMPILE") != "1",
    reason="torch.compile takes 20-70 s on the project's 2-core machines; "
    "set TORCH_EIOC_TEST_COMPILE=1",
)
@pytest.mark.parametrize("dtype", [torch.float32])
def test_policy_compiled_step_equals_eager(dtype):
    policy, x = _policy(9, dtype)
    ref = _rollout(policy, x)
    policy.compile_step = True
    with torch.no_grad():
        out = _rollout(policy, x)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_fast_core_one_start_is_solves_start(dtype, monkeypatch):
    """``n_starts=1``: the graph starts where solve() starts (the best-bounded optimum alone,
    not ``v = 0``), on states where ``v = 0`` and the best of several optima are lower."""
    ens, dyn, _, x, _ = _problem(15, dtype, n=16)
    solver = MixtureSolver(ens, dyn)
    c = solver._compile()
    e, sd = solver._expansion(c, dtype), solver._step_data(c, dtype)
    x1 = torch.nn.functional.pad(x - e.center, (0, 1), value=1.0)
    phi = x1[:, e.tri[0]] * x1[:, e.tri[1]]
    logits = e.bias_ev + phi @ e.w_ev  # lw_k - J_k(x), every mode's block
    problems: list[tuple[object, object]] = []
    real_start = solver_module._start

    def capture(g, t, n_starts, v0):
        problems.append((g, t))
        return real_start(g, t, n_starts, v0)

    monkeypatch.setattr(solver_module, "_start", capture)
    zero_lower = several_lower = 0
    tol = TOL[dtype]
    for s in range(S):
        mode = torch.full((x.shape[0],), s)
        start, redo = solver_module._fast_core(
            x1, logits, mode, sd.ga, sd.mp, sd.h_inv, width=sd.width, n_starts=1, tol=1e-8,
            iters=0,
        )  # fmt: skip
        assert bool(redo.all())  # no step taken: every state still to be solved
        problems.clear()
        with torch.no_grad():
            solver.solve(x, mode=s, n_starts=1, max_iter=1)  # one problem: every state in mode s
        assert len(problems) == 1
        g, t = problems[0]
        v1, ev1 = real_start(g, t, 1, None)
        torch.testing.assert_close(start, v1.to(dtype), rtol=tol, atol=tol)
        zero_lower += int((real_start(g, t, 0, None)[1].value < ev1.value).sum())
        several_lower += int((real_start(g, t, 4, None)[1].value < ev1.value).sum())
    assert zero_lower > 0 and several_lower > 0  # the one start is not the best candidate


def test_belief_step_takes_transition_logits_and_flags_non_finite_states():
    """The graph normalises the transition rows and checks the states itself."""
    ens, dyn, filt, x, log_belief = _problem(11, F64)
    solver = MixtureSolver(ens, dyn)
    with torch.no_grad():
        ref = solver.belief_step(x, log_belief, filt.log_transition(), tempering=1.0)
        # logits with a different shift per row: only row-normalised do they give log T
        logits = filt.transition_logits + 2.0 * torch.arange(S, dtype=F64)[:, None]
        raw = solver.belief_step(x, log_belief, logits, tempering=1.0)
        assert ref is not None and raw is not None
        torch.testing.assert_close(raw.log_belief, ref.log_belief, rtol=0, atol=1e-14)
        torch.testing.assert_close(raw.u, ref.u, rtol=0, atol=1e-12)
        for bad in (float("nan"), float("inf")):
            x_bad = x.clone()
            x_bad[3, 1] = bad
            assert solver.belief_step(x_bad, log_belief, filt.log_transition()) is None


def test_policy_compiled_path_checks_in_the_graph(monkeypatch):
    """The compiled policy step (here its graph run eagerly) keeps the policy's NaN policy."""
    calls = []

    def graph(*args, **kwargs):
        calls.append(args[0].shape)
        return solver_module._fused_step(*args, **kwargs)

    monkeypatch.setattr(solver_module, "_compiled_step", lambda: graph)
    monkeypatch.setattr(solver_module, "_COMPILE_FAILED", [])
    policy, x = _policy(12, F64)
    ref = _rollout(policy, x)
    policy.compile_step = True
    torch.testing.assert_close(_rollout(policy, x), ref, rtol=0, atol=1e-9)
    assert calls == [x.shape, x.shape]  # every started step ran the graph
    before = policy.log_belief.clone()
    bad = x.clone()
    bad[2, 0] = float("nan")
    with pytest.raises(ValueError, match="obs"):
        policy.select_action(bad)
    torch.testing.assert_close(policy.log_belief, before, rtol=0, atol=0)  # unchanged
    # one unbatched environment: the same actions as the eager policy
    eager = EIOCPolicy(policy.ensemble, policy.dynamics)
    for p in (policy, eager):
        p.reset()
    calls.clear()
    outs = [
        torch.stack([p.select_action(x[0] + 0.2 * t) for t in range(3)]) for p in (policy, eager)
    ]
    assert outs[0].shape == (3, DU) and calls == [(1, DIM), (1, DIM)]
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_policy_step_traced_by_dynamo_one_graph(dtype, monkeypatch):
    """The graph as dynamo traces it (no inductor): the eager policy's actions, its checks,
    and one graph for every step (flagged, non-contiguous and learnable-filter steps too)."""
    graphs: list[object] = []

    def backend(gm: torch.fx.GraphModule, example_inputs: object) -> object:
        graphs.append(gm)
        return gm.forward

    torch._dynamo.reset()
    fn = torch.compile(solver_module._fused_step, backend=backend, fullgraph=True, dynamic=False)
    calls = []

    def graph(*args, **kwargs):
        calls.append(args[0].shape)
        return fn(*args, **kwargs)

    monkeypatch.setattr(solver_module, "_compiled_step", lambda: graph)
    monkeypatch.setattr(solver_module, "_COMPILE_FAILED", [])
    try:
        policy, x = _policy(13, dtype)
        assert isinstance(policy.belief_filter.transition_logits, torch.nn.Parameter)
        eager = EIOCPolicy(policy.ensemble, policy.dynamics)
        policy.compile_step = True
        tol = TOL[dtype]
        with torch.no_grad():
            out, ref = _rollout(policy, x), _rollout(eager, x)
            torch.testing.assert_close(out, ref, rtol=10 * tol, atol=10 * tol)
            assert len(calls) == 2 and len(graphs) == 1
            # a state just outside the expansion's radius: flagged, the general path acts
            solver = policy.solver
            e = solver._expansion(solver._compile(), dtype)
            far = x + 0.9  # the step after the rollout's last
            direction = torch.tensor([0.6, 0.0, 0.8], dtype=dtype)
            far[1] = e.center + 1.01 * math.sqrt(e.radius2 - 1.0) * direction
            calls.clear()
            torch.testing.assert_close(
                policy.select_action(far), eager.select_action(far), rtol=10 * tol, atol=1e-3
            )
            assert len(calls) == 1 and len(graphs) == 1  # the graph ran once, not recompiled
            torch.testing.assert_close(policy.log_belief, eager.log_belief, rtol=tol, atol=tol)
            # a non-finite observation: ValueError naming obs, the belief unchanged
            before = policy.log_belief.clone()
            bad = x.clone()
            bad[2, 1] = float("inf")
            with pytest.raises(ValueError, match="obs"):
                policy.select_action(bad)
            torch.testing.assert_close(policy.log_belief, before, rtol=0, atol=0)
            # a non-contiguous observation (a transposed layout): the same graph
            obs_t = (x + 1.2).mT.contiguous().mT
            assert not obs_t.is_contiguous()
            calls.clear()
            torch.testing.assert_close(
                policy.select_action(obs_t),
                eager.select_action(x + 1.2),
                rtol=10 * tol,
                atol=10 * tol,
            )
            assert len(calls) == 1 and len(graphs) == 1
    finally:
        torch._dynamo.reset()


def test_belief_step_input_error_does_not_disable_compiling(monkeypatch):
    """An error the eager graph raises too (inputs on another device) propagates, with no
    warning, and compiling stays enabled; a compiler failure alone falls back (warned)."""
    monkeypatch.setattr(solver_module, "_compiled_step", lambda: solver_module._fused_step)
    monkeypatch.setattr(solver_module, "_COMPILE_FAILED", [])
    ens, dyn, filt, x, log_belief = _problem(14, F64)
    solver = MixtureSolver(ens, dyn)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RuntimeError):
            solver.belief_step(x, log_belief.to("meta"), filt.log_transition(), compile=True)
        assert solver_module._COMPILE_FAILED == []
        ref = solver.belief_step(x, log_belief, filt.log_transition())

    def broken(*args: object, **kwargs: object) -> object:
        raise RuntimeError("no compiler")

    monkeypatch.setattr(solver_module, "_compiled_step", lambda: broken)
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="no compiler"):
        out = solver.belief_step(x, log_belief, filt.log_transition(), compile=True)
    assert solver_module._COMPILE_FAILED == [True] and out is not None and ref is not None
    torch.testing.assert_close(out.u, ref.u, rtol=0, atol=0)


def test_compiled_step_calls_its_graphs_without_dynamo(monkeypatch):
    """After the first call per signature the compiled graph is called directly (dynamo's
    frame evaluation skipped), with the graph's inputs in its order, giving the eager graph's
    outputs; another batch size, option or layout gets its own graph, never another's."""
    compiled: list[torch.fx.GraphModule] = []
    runs: list[int] = []

    def compile_graph(gm: torch.fx.GraphModule, example_inputs: list[torch.Tensor]) -> object:
        compiled.append(gm)

        def run(*inputs: torch.Tensor) -> object:
            runs.append(len(inputs))
            return gm.forward(*inputs)

        return run

    dynamo_calls = _injected_step(monkeypatch, compile_graph)
    try:
        ens, dyn, filt, x, log_belief = _problem(16, F64)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        with torch.no_grad():
            for shift in (0.0, 0.4, 0.8):
                xs = x + shift
                out = solver.belief_step(xs, log_belief, log_t, tempering=1.0, compile=True)
                ref = solver.belief_step(xs, log_belief, log_t, tempering=1.0)
                assert out is not None and ref is not None
                for a, b in zip(out, ref, strict=True):
                    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
            assert len(compiled) == 1 and len(dynamo_calls) == 1  # one trace, then direct
            assert len(runs) == 3 and runs[0] == runs[-1] > 0
            # another batch size and another option: their own graphs
            solver.belief_step(x[:3], log_belief[:3], log_t, tempering=1.0, compile=True)
            solver.belief_step(x, log_belief, log_t, tempering=0.5, compile=True)
            assert len(compiled) == 3 and len(dynamo_calls) == 3
            x3, b3 = x[:3] + 0.1, log_belief[:3]
            out = solver.belief_step(x3, b3, log_t, tempering=1.0, compile=True)
            ref = solver.belief_step(x3, b3, log_t, tempering=1.0)
            assert out is not None and ref is not None and len(dynamo_calls) == 3
            torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-12)
            # a new layout of the same shape (a transposed x): not the graph of the old one
            x_t = (x + 0.2).mT.contiguous().mT
            out = solver.belief_step(x_t, log_belief, log_t, tempering=1.0, compile=True)
            ref = solver.belief_step(x + 0.2, log_belief, log_t, tempering=1.0)
            assert out is not None and ref is not None and len(dynamo_calls) == 4
            torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-12)
    finally:
        torch._dynamo.reset()


def _injected_step(monkeypatch, compile_graph):
    """A fresh :class:`_CompiledStep` with an injected graph compiler, used by belief_step;
    returns the list its dynamo calls are counted in."""
    torch._dynamo.reset()
    step = solver_module._CompiledStep(compile_graph)
    dynamo_calls: list[int] = []
    dynamo_fn = step._fn

    def counting(*args: object, **kwargs: object) -> object:
        dynamo_calls.append(1)
        return dynamo_fn(*args, **kwargs)

    step._fn = counting
    monkeypatch.setattr(solver_module, "_compiled_step", lambda: step)
    monkeypatch.setattr(solver_module, "_COMPILE_FAILED", [])
    return dynamo_calls


def _eager_graph(runs: list[int]):
    def compile_graph(gm: torch.fx.GraphModule, example_inputs: list[torch.Tensor]) -> object:
        def run(*inputs: torch.Tensor) -> object:
            runs.append(len(inputs))
            return gm.forward(*inputs)

        return run

    return compile_graph


def test_compiled_step_aliased_arguments_never_run_a_merged_graph(monkeypatch):
    """Dynamo merges arguments that are the same tensor into one graph input: a first call
    with log_belief and log_transition the same tensor (N = S) must not give a graph that a
    later call with distinct tensors runs with the wrong inputs (and the other way round)."""
    runs: list[int] = []
    dynamo_calls = _injected_step(monkeypatch, _eager_graph(runs))
    try:
        ens, dyn, filt, x, log_belief = _problem(17, F64, n=S)  # N = S: (N, S) == (S, S)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        with torch.no_grad():
            shared = log_t.clone()
            out = solver.belief_step(x, shared, shared, tempering=1.0, compile=True)
            ref = solver.belief_step(x, shared, shared.clone(), tempering=1.0)
            assert out is not None and ref is not None
            torch.testing.assert_close(out.log_belief, ref.log_belief, rtol=0, atol=1e-12)
            for shift in (0.0, 0.3):  # distinct tensors: their own graph, called directly
                xs = x + shift
                out = solver.belief_step(xs, log_belief, log_t, tempering=1.0, compile=True)
                ref = solver.belief_step(xs, log_belief, log_t, tempering=1.0)
                assert out is not None and ref is not None
                for a, b in zip(out, ref, strict=True):
                    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
            assert runs and runs[-1] == 12  # every argument its own graph input
            n_runs = len(runs)
            out = solver.belief_step(x, shared, shared, tempering=1.0, compile=True)
            assert len(dynamo_calls) == 3 and runs[n_runs:] == [11]  # dynamo's merged graph
            ref = solver.belief_step(x, shared, shared.clone(), tempering=1.0)
            assert out is not None and ref is not None
            torch.testing.assert_close(out.log_belief, ref.log_belief, rtol=0, atol=1e-12)
    finally:
        torch._dynamo.reset()


def test_compiled_step_concurrent_first_calls_record_their_own_graphs(monkeypatch):
    """Two threads compiling at once (tempering 1.0 and 0.5): each signature records the
    graph compiled for it, never the other thread's."""
    import threading

    a_running, b_compiled = threading.Event(), threading.Event()
    n_compiled = [0]

    def compile_graph(gm: torch.fx.GraphModule, example_inputs: list[torch.Tensor]) -> object:
        n_compiled[0] += 1
        idx, first = n_compiled[0], [True]
        if idx == 2:
            b_compiled.set()

        def run(*inputs: torch.Tensor) -> object:
            if idx == 1 and first[0]:  # thread A's first run waits for B's compile
                first[0] = False
                a_running.set()
                b_compiled.wait(30)
            return gm.forward(*inputs)

        return run

    _injected_step(monkeypatch, compile_graph)
    try:
        ens, dyn, filt, x, log_belief = _problem(16, F64)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        errors: list[BaseException] = []

        def call(tempering: float) -> None:
            try:
                with torch.no_grad():
                    solver.belief_step(x, log_belief, log_t, tempering=tempering, compile=True)
            except BaseException as err:  # surfaced below
                errors.append(err)

        a = threading.Thread(target=call, args=(1.0,))
        a.start()
        assert a_running.wait(60)
        b = threading.Thread(target=call, args=(0.5,))
        b.start()
        a.join(60)
        b.join(60)
        assert not errors and b_compiled.is_set() and n_compiled[0] == 2
        with torch.no_grad():
            for tempering in (1.0, 0.5):
                xs = x + 0.1
                out = solver.belief_step(xs, log_belief, log_t, tempering=tempering, compile=True)
                ref = solver.belief_step(xs, log_belief, log_t, tempering=tempering)
                assert out is not None and ref is not None
                for u, v in zip(out, ref, strict=True):
                    torch.testing.assert_close(u, v, rtol=0, atol=1e-12)
    finally:
        torch._dynamo.reset()


def test_compiled_step_keeps_no_argument_alive(monkeypatch):
    """The process-wide step keeps no tensor of a call: deleting the solver, the ensemble and
    the states frees them (the recorded graphs hold their inputs' layouts only)."""
    import gc
    import weakref

    runs: list[int] = []
    dynamo_calls = _injected_step(monkeypatch, _eager_graph(runs))
    try:
        ens, dyn, filt, x, log_belief = _problem(16, F64)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        with torch.no_grad():
            for shift in (0.0, 0.2):
                assert solver.belief_step(x + shift, log_belief, log_t, compile=True) is not None
        assert len(runs) == 2 and len(dynamo_calls) == 1  # recorded, then called directly
        sd = solver._step_data(solver._compile(), F64)
        refs = [weakref.ref(t) for t in (sd.ga, sd.mp, x, log_belief, log_t)]
        del solver, ens, dyn, filt, x, log_belief, log_t, sd
        gc.collect()
        assert [r() is None for r in refs] == [True] * len(refs)
    finally:
        torch._dynamo.reset()


def test_compiled_step_follows_autocast(monkeypatch):
    """Under autocast the compiled step gives what the eager step gives under autocast, and
    outside it what it gives outside: a graph is called directly only in the global state
    (autocast, grad mode, ...) it was compiled in. The injected compiler freezes the autocast
    state of its compile, as inductor's kernels do."""
    runs: list[int] = []

    def compile_graph(gm: torch.fx.GraphModule, example_inputs: list[torch.Tensor]) -> object:
        enabled = torch.is_autocast_enabled("cpu")

        def run(*inputs: torch.Tensor) -> object:
            runs.append(len(inputs))
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
                return gm.forward(*inputs)

        return run

    dynamo_calls = _injected_step(monkeypatch, compile_graph)
    try:
        ens, dyn, filt, x, log_belief = _problem(18, torch.float32)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()

        def both(xs: torch.Tensor, autocast: bool) -> tuple[object, object]:
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                out = solver.belief_step(xs, log_belief, log_t, tempering=1.0, compile=True)
                ref = solver.belief_step(xs, log_belief, log_t, tempering=1.0)
            assert out is not None and ref is not None
            return out, ref

        for autocast in (False, True, True, False):
            out, ref = both(x + 0.1 * len(runs), autocast)
            for a, b in zip(out, ref, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
        off, on = both(x, False)[1], both(x, True)[1]
        assert (off.costs - on.costs).abs().max() > 1e-3  # autocast changes the step
        assert len(dynamo_calls) == 2 and len(runs) == 6  # a graph per state, called directly
    finally:
        torch._dynamo.reset()


def test_compiled_step_checks_the_layout_of_the_same_tensor(monkeypatch):
    """A tensor given again after an in-place change of its layout (``set_``) is checked like
    any other: the graph of the old layout is not called with it."""
    runs: list[int] = []
    dynamo_calls = _injected_step(monkeypatch, _eager_graph(runs))
    try:
        ens, dyn, filt, x, log_belief = _problem(19, F64)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        with torch.no_grad():
            xs = x.clone()
            for _ in range(2):
                assert solver.belief_step(xs, log_belief, log_t, compile=True) is not None
            assert len(dynamo_calls) == 1 and len(runs) == 2  # recorded, then called directly
            xs.set_((x + 0.3).mT.contiguous().mT)  # the same object, transposed strides
            out = solver.belief_step(xs, log_belief, log_t, compile=True)
            ref = solver.belief_step(x + 0.3, log_belief, log_t)
        assert len(dynamo_calls) == 2  # a new layout: through dynamo, its own graph
        assert out is not None and ref is not None
        torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-12)
    finally:
        torch._dynamo.reset()


def test_compiled_step_under_a_torch_function_mode_goes_through_dynamo(monkeypatch):
    """An active torch function mode (which dynamo traces, the direct call could not see) is
    not skipped: the recorded graph is not called directly under it."""
    from torch.overrides import TorchFunctionMode

    class PassThrough(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            return func(*args, **(kwargs or {}))

    runs: list[int] = []
    dynamo_calls = _injected_step(monkeypatch, _eager_graph(runs))
    try:
        ens, dyn, filt, x, log_belief = _problem(20, F64)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        with torch.no_grad():
            for _ in range(2):
                assert solver.belief_step(x, log_belief, log_t, compile=True) is not None
            assert len(dynamo_calls) == 1 and len(runs) == 2
            with PassThrough():
                out = solver.belief_step(x + 0.1, log_belief, log_t, compile=True)
            ref = solver.belief_step(x + 0.1, log_belief, log_t)
        assert len(dynamo_calls) == 2 and not solver_module._COMPILE_FAILED
        assert len(runs) == 3  # dynamo's graph of the mode, not the direct one
        assert out is not None and ref is not None
        torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-12)
    finally:
        torch._dynamo.reset()


def test_compiled_step_without_dynamos_guard_objects_goes_through_dynamo(monkeypatch):
    """A torch without ``torch._C._dynamo.guards`` (private API): every call through dynamo,
    still the eager graph's outputs."""
    monkeypatch.setattr(solver_module, "_HAVE_GUARDS", False)
    dynamo_calls = _injected_step(monkeypatch, lambda gm, example_inputs: gm.forward)
    step = solver_module._compiled_step()
    try:
        ens, dyn, filt, x, log_belief = _problem(4, F64)
        solver = MixtureSolver(ens, dyn)
        log_t = filt.log_transition()
        with torch.no_grad():
            for shift in (0.0, 0.3):
                out = solver.belief_step(x + shift, log_belief, log_t, compile=True)
                ref = solver.belief_step(x + shift, log_belief, log_t)
                assert out is not None and ref is not None
                torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-12)
        assert len(dynamo_calls) == 2 and not step._direct
    finally:
        torch._dynamo.reset()
