from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import random_components, random_spd

import torch_eioc.control as control_module
from torch_eioc import lqr
from torch_eioc.control import (
    _FAST_ERROR,
    FiniteHorizonLQR,
    LQRSolution,
    NextStateTarget,
    _fast_accurate,
    _fast_decrease,
    _fast_eval,
    _fast_features,
    _fast_lq_model,
    _fast_lq_solve,
    _fast_mode_costs,
    _FastSub,
    _lq_model,
    _lq_solve,
    lq_control,
    next_state_target,
    phase_lqr_costs,
    quadratic_at_phase,
    soft_min_control,
    solve_lqr,
)
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import LinearDynamics, PassiveDynamics, transition_moments
from torch_eioc.ensemble import CostToGoEnsemble

F64 = torch.float64
BATCH_SHAPES = [(), (1,), (3, 4)]


def _nonlinear(x: torch.Tensor) -> torch.Tensor:
    return x + 0.1 * torch.sin(x).flip(-1)


def _dynamics(
    dim: int, du: int, gen: torch.Generator, *, noise: bool = True, scale: float = 0.7
) -> PassiveDynamics:
    B = scale * torch.randn(dim, du, generator=gen, dtype=F64)
    R = random_spd(1, du, gen)[0]
    noise_cov = random_spd(1, dim, gen, scale=0.5)[0] if noise else None
    return PassiveDynamics(_nonlinear, B, R, noise_cov=noise_cov)


def _ensemble(k: int, dim: int, gen: torch.Generator, *, n_modes: int = 1, spread: float = 1.0):
    return CostToGoEnsemble(
        random_components(k, dim, gen, n_modes=n_modes, n_members=2, spread=spread)
    )


def _lbfgs_min(objective, dim: int, gen: torch.Generator, n_starts: int = 6) -> torch.Tensor:
    """Brute-force minimiser: LBFGS from zero and random starts, the lowest objective wins."""
    best, best_val = None, float("inf")
    starts = [torch.zeros(dim, dtype=F64)] + [
        2.0 * torch.randn(dim, generator=gen, dtype=F64) for _ in range(n_starts)
    ]
    for start in starts:
        u = start.clone().requires_grad_(True)
        opt = torch.optim.LBFGS(
            [u],
            max_iter=200,
            tolerance_grad=1e-13,
            tolerance_change=1e-16,
            history_size=20,
            line_search_fn="strong_wolfe",
        )

        def closure(u=u, opt=opt):
            opt.zero_grad()
            val = objective(u)
            val.backward()
            return val

        opt.step(closure)
        val = float(objective(u.detach()).detach())
        if val < best_val:
            best, best_val = u.detach().clone(), val
    assert best is not None
    return best


def _one_step_objective(ens, dyn, x, *, mode=None, belief=None):
    """½ uᵀRu + J(f(x) + Bu) with J the mode cost, a belief mixture of mode costs or J*."""

    def objective(u):
        xn = dyn.step(x, u)
        if mode is not None:
            j = ens.mode_costs(xn)[..., mode]
        elif belief is not None:
            j = (belief * ens.mode_costs(xn)).sum(-1)
        else:
            j = ens.cost(xn)
        return 0.5 * u @ dyn.R @ u + j

    return objective


# ---------------------------------------------------------------------- lq_control (eq. 6)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_lq_control_single_component_is_eq6(batch):
    gen = torch.Generator().manual_seed(0)
    dim, du = 4, 2
    ens = _ensemble(3, dim, gen, n_modes=3)  # one component per mode
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(*batch, dim, generator=gen, dtype=F64)
    comps = ens.components
    f = dyn.passive(x)
    for s in range(3):
        u = lq_control(ens, dyn, x, mode=s)
        k = int((comps.mode_index == s).nonzero())
        lam = torch.linalg.inv(comps.covariance()[k]).detach()
        B, R = dyn.B, dyn.R
        ref = -torch.linalg.solve(R + B.T @ lam @ B, B.T @ lam @ (f - comps.mean[k]).unsqueeze(-1))
        torch.testing.assert_close(u, ref.squeeze(-1).detach(), rtol=0, atol=1e-10)


@pytest.mark.parametrize("seed", range(2))
def test_lq_control_mode_mixture_matches_lbfgs(seed):
    gen = torch.Generator().manual_seed(seed)
    dim, du = 3, 2
    ens = _ensemble(8, dim, gen, n_modes=2)
    dyn = _dynamics(dim, du, gen, scale=1.2)
    x = torch.randn(3, dim, generator=gen, dtype=F64)
    for s in range(2):
        u = lq_control(ens, dyn, x, mode=s).detach()
        for i in range(x.shape[0]):
            obj = _one_step_objective(ens, dyn, x[i], mode=s)
            ref = _lbfgs_min(obj, du, gen)
            assert float(obj(u[i]).detach()) <= float(obj(ref).detach()) + 1e-10
            torch.testing.assert_close(u[i], ref, rtol=0, atol=1e-6)


def test_lq_control_belief_weighted_and_global_match_lbfgs():
    gen = torch.Generator().manual_seed(3)
    dim, du = 3, 2
    ens = _ensemble(9, dim, gen, n_modes=3)
    dyn = _dynamics(dim, du, gen, scale=1.2)
    x = torch.randn(3, dim, generator=gen, dtype=F64)
    belief = torch.softmax(torch.randn(3, 3, generator=gen, dtype=F64), -1)
    u_b = lq_control(ens, dyn, x, belief=belief, belief_weighted=True).detach()
    u_g = lq_control(ens, dyn, x).detach()
    for i in range(3):
        obj = _one_step_objective(ens, dyn, x[i], belief=belief[i])
        torch.testing.assert_close(u_b[i], _lbfgs_min(obj, du, gen), rtol=0, atol=1e-6)
        obj = _one_step_objective(ens, dyn, x[i])
        torch.testing.assert_close(u_g[i], _lbfgs_min(obj, du, gen), rtol=0, atol=1e-6)


def test_lq_control_belief_argmax_and_mode_tensor():
    gen = torch.Generator().manual_seed(4)
    dim, du = 3, 2
    ens = _ensemble(9, dim, gen, n_modes=3)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(5, dim, generator=gen, dtype=F64)
    belief = torch.softmax(3 * torch.randn(5, 3, generator=gen, dtype=F64), -1)
    modes = belief.argmax(-1)
    u = lq_control(ens, dyn, x, belief=belief)
    torch.testing.assert_close(u, lq_control(ens, dyn, x, mode=modes), rtol=0, atol=0)
    for i in range(5):
        ref = lq_control(ens, dyn, x[i], mode=int(modes[i]))
        torch.testing.assert_close(u[i], ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_lq_control_batched_equals_looped(batch):
    gen = torch.Generator().manual_seed(5)
    dim, du = 3, 2
    ens = _ensemble(8, dim, gen, n_modes=2)
    dyn = _dynamics(dim, du, gen, scale=1.2)
    x = torch.randn(*batch, dim, generator=gen, dtype=F64)
    belief = torch.softmax(torch.randn(*batch, 2, generator=gen, dtype=F64), -1)
    with torch.no_grad():
        u = lq_control(ens, dyn, x, mode=1)
        ub = lq_control(ens, dyn, x, belief=belief, belief_weighted=True)
        flat_x, flat_b = x.reshape(-1, dim), belief.reshape(-1, 2)
        loop = torch.stack([lq_control(ens, dyn, xi, mode=1) for xi in flat_x])
        loop_b = torch.stack(
            [
                lq_control(ens, dyn, xi, belief=bi, belief_weighted=True)
                for xi, bi in zip(flat_x, flat_b, strict=True)
            ]
        )
    assert u.shape == (*batch, du)
    torch.testing.assert_close(u.reshape(-1, du), loop, rtol=0, atol=1e-12)
    torch.testing.assert_close(ub.reshape(-1, du), loop_b, rtol=0, atol=1e-12)


class _Call(torch.nn.Module):
    def __init__(self, ens, dyn, **kw):
        super().__init__()
        self.ens = ens
        self.dyn = dyn
        self.kw = kw

    def forward(self, x):
        return lq_control(self.ens, self.dyn, x, tol=1e-12, **self.kw)


@pytest.mark.parametrize("kw", [{}, {"mode": 1}])
def test_lq_control_implicit_gradient_gradcheck(kw):
    gen = torch.Generator().manual_seed(6)
    dim, du = 3, 2
    ens = _ensemble(6, dim, gen, n_modes=2, spread=0.5)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(2, dim, generator=gen, dtype=F64, requires_grad=True)
    comps = ens.components
    params = {
        name: getattr(comps, name).detach().clone().requires_grad_(True)
        for name in ("mean", "raw_scale_tril", "weight_logits")
    }
    wrapper = _Call(ens, dyn, **kw)

    def fn(x, mean, raw, logits):
        values = {"components.mean": mean, "components.raw_scale_tril": raw}
        values["components.weight_logits"] = logits
        return torch.func.functional_call(wrapper, {f"ens.{k}": v for k, v in values.items()}, (x,))

    inputs = (x, params["mean"], params["raw_scale_tril"], params["weight_logits"])
    assert torch.autograd.gradcheck(fn, inputs, atol=1e-6, rtol=1e-4)


def test_lq_control_belief_gradient_matches_finite_differences():
    gen = torch.Generator().manual_seed(7)
    dim, du = 3, 2
    ens = _ensemble(6, dim, gen, n_modes=2)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(dim, generator=gen, dtype=F64)
    logits = torch.randn(2, generator=gen, dtype=F64, requires_grad=True)

    def fn(logits):
        return lq_control(
            ens, dyn, x, belief=torch.softmax(logits, -1), belief_weighted=True, tol=1e-12
        )

    assert torch.autograd.gradcheck(fn, (logits,), atol=1e-6, rtol=1e-4)


def test_lq_control_float32_close_to_float64():
    gen = torch.Generator().manual_seed(8)
    dim, du = 4, 3
    ens = _ensemble(9, dim, gen, n_modes=3)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(6, dim, generator=gen, dtype=F64)
    with torch.no_grad():
        u64 = lq_control(ens, dyn, x, mode=2)
        u32 = lq_control(ens.to(torch.float32), dyn.to(torch.float32), x.float(), mode=2)
    assert u32.dtype == torch.float32
    torch.testing.assert_close(u32.double(), u64, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("n_starts", [0, 1, 4])
def test_lq_control_reaches_a_local_minimum_from_any_start(n_starts):
    gen = torch.Generator().manual_seed(20)
    dim, du = 3, 3
    ens = _ensemble(12, dim, gen, n_modes=2, spread=1.5)
    dyn = _dynamics(dim, du, gen, scale=2.0)
    x = 2 * torch.randn(16, dim, generator=gen, dtype=F64)
    u = lq_control(ens, dyn, x, mode=0, n_starts=n_starts, max_iter=50).detach()
    for i in range(16):
        obj = _one_step_objective(ens, dyn, x[i], mode=0)
        ui = u[i].clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(obj(ui), ui)
        assert float(grad.norm()) < 1e-8
        hess = torch.autograd.functional.hessian(lambda v, obj=obj: obj(v), u[i])
        assert float(torch.linalg.eigvalsh(hess).min()) > -1e-8


# ---------------------------------------------------------------------- the fast path of eq. (6)
def _fast_problem(seed: int, *, k: int = 9, n_modes: int = 3, n: int = 40):
    gen = torch.Generator().manual_seed(seed)
    dim, du = 3, 2
    ens = _ensemble(k, dim, gen, n_modes=n_modes, spread=1.5)
    dyn = _dynamics(dim, du, gen, scale=1.2)
    x = 1.5 * torch.randn(n, dim, generator=gen, dtype=F64)
    mode = torch.randint(0, n_modes, (n,), generator=gen)
    with torch.no_grad():
        model = _lq_model(ens, dyn)
        fm = _fast_lq_model(model, F64)
        x1, phi = _fast_features(fm, dyn.passive(x))
    return ens, dyn, x, mode, model, fm, x1, phi


def _fast_sub(fm, x1, phi, mode: int) -> _FastSub:
    kp = fm.lw[mode].shape[0]
    qs = phi @ fm.w_f[mode]
    return _FastSub(qs[:, :kp].unsqueeze(1), x1 @ fm.w_a[mode], mode, x1)


@pytest.mark.parametrize("n_starts", [0, 1, 4])
@pytest.mark.parametrize(("k", "n_modes"), [(9, 3), (5, 4)])  # modes of 3 and of 2, 1, 1, 1
@pytest.mark.parametrize("few_ops", [True, False])
def test_fast_lq_solve_matches_exact_path(n_starts, k, n_modes, few_ops, monkeypatch):
    _, dyn, x, mode, model, fm, x1, phi = _fast_problem(22 + k, k=k, n_modes=n_modes)
    monkeypatch.setattr(control_module, "_FAST_CHUNK", 8)  # several chunks per mode
    if not few_ops:
        monkeypatch.setattr(control_module, "_FAST_SMALL", 0)
    with torch.no_grad():
        kw = {"max_iter": 50, "tol": 1e-10, "n_starts": n_starts}
        ref = _lq_solve(model, dyn.passive(x), mode=mode, beta=None, **kw)
        u = _fast_lq_solve(fm, x1, phi, mode, **kw)
        single = torch.cat(
            [
                _fast_lq_solve(fm, x1[i : i + 1], phi[i : i + 1], mode[i : i + 1], **kw)
                for i in range(6)
            ]
        )
    torch.testing.assert_close(u, ref, rtol=0, atol=1e-10)
    torch.testing.assert_close(single, u[:6], rtol=0, atol=1e-12)  # batched equals looped


def test_fast_lq_solve_matches_lbfgs():
    gen = torch.Generator().manual_seed(30)
    ens, dyn, x, mode, _, fm, x1, phi = _fast_problem(30, k=8, n_modes=2, n=4)
    with torch.no_grad():
        u = _fast_lq_solve(fm, x1, phi, mode, max_iter=50, tol=1e-10, n_starts=4)
    for i in range(4):
        obj = _one_step_objective(ens, dyn, x[i], mode=int(mode[i]))
        ref = _lbfgs_min(obj, 2, gen)
        assert float(obj(u[i]).detach()) <= float(obj(ref).detach()) + 1e-10
        torch.testing.assert_close(u[i], ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize("few_ops", [True, False])
def test_fast_eval_is_the_objective_with_its_derivatives(few_ops, monkeypatch):
    if not few_ops:
        monkeypatch.setattr(control_module, "_FAST_SMALL", 0)
    ens, dyn, x, _, _, fm, x1, phi = _fast_problem(31, n=3)
    gen = torch.Generator().manual_seed(31)
    v = torch.randn(3, 2, generator=gen, dtype=F64)
    for s in range(3):
        with torch.no_grad():
            ev = _fast_eval(fm, _fast_sub(fm, x1, phi, s), v)
        for i in range(3):
            obj = _one_step_objective(ens, dyn, x[i], mode=s)
            vi = v[i].clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(obj(vi), vi)
            hess = torch.autograd.functional.hessian(lambda w, obj=obj: obj(w), v[i])
            torch.testing.assert_close(ev.value[i], obj(v[i]).detach(), rtol=0, atol=1e-10)
            torch.testing.assert_close(ev.grad[i], grad, rtol=0, atol=1e-10)
            torch.testing.assert_close(ev.hess[i], hess, rtol=0, atol=1e-10)


def test_fast_decrease_is_exact_for_tiny_steps():
    ens, dyn, x, _, _, fm, x1, phi = _fast_problem(32, n=3)
    gen = torch.Generator().manual_seed(32)
    v = torch.randn(3, 2, generator=gen, dtype=F64)
    sub = _fast_sub(fm, x1, phi, 1)
    with torch.no_grad():
        ev = _fast_eval(fm, sub, v)
    for scale in (1e-2, 1e-7):
        d = scale * torch.randn(3, 2, generator=gen, dtype=F64)
        with torch.no_grad():
            dec = _fast_decrease(fm, sub, v, ev, d)
        for i in range(3):
            obj = _one_step_objective(ens, dyn, x[i], mode=1)
            if scale > 1e-3:  # the difference of two objective values is accurate here
                ref = (obj(v[i] + d[i]) - obj(v[i])).detach()
                torch.testing.assert_close(dec[i], ref, rtol=1e-9, atol=0)
            else:  # second-order Taylor expansion, error O(‖d‖³) ~ 1e-21
                hess = torch.autograd.functional.hessian(lambda w, obj=obj: obj(w), v[i])
                ref = ev.grad[i] @ d[i] + 0.5 * d[i] @ hess @ d[i]
                torch.testing.assert_close(dec[i], ref, rtol=1e-6, atol=0)


@pytest.mark.parametrize("batch", [1, 7])
def test_fast_mode_costs_are_the_ensemble_mode_costs(batch):
    ens, _, x, _, _, fm, _, _ = _fast_problem(33, n=batch)
    with torch.no_grad():
        _, phi = _fast_features(fm, x)
        costs = _fast_mode_costs(fm, phi)
    torch.testing.assert_close(costs, ens.mode_costs(x).detach(), rtol=0, atol=1e-10)


def test_fast_accuracy_bound_holds_and_flags_far_states():
    gen = torch.Generator().manual_seed(34)
    dim = 3
    ens = _ensemble(9, dim, gen, n_modes=3, spread=1.5)
    dyn = _dynamics(dim, 2, gen)
    with torch.no_grad():
        model32 = _lq_model(ens.to(torch.float32), dyn.to(torch.float32))
        fm32 = _fast_lq_model(model32, torch.float32)
        fm64 = _fast_lq_model(model32, F64)
        for offset, accurate in ((0.0, True), (3e3, False)):
            x = offset + 2.0 * torch.randn(50, dim, generator=gen, dtype=F64)
            x1, phi = _fast_features(fm32, x.float())
            assert _fast_accurate(fm32, x1) is accurate
            assert _fast_accurate(fm64, _fast_features(fm64, x)[0])  # float64 always is here
            if accurate:  # the bound holds: the expanded float32 costs are this close
                ref = ens.to(F64).mode_costs(x.float().double())
                err = (_fast_mode_costs(fm32, phi).double() - ref).abs().max()
                assert float(err) <= _FAST_ERROR


def test_lq_control_bad_inputs():
    gen = torch.Generator().manual_seed(9)
    ens = _ensemble(4, 3, gen, n_modes=2)
    dyn = _dynamics(3, 2, gen)
    x = torch.randn(2, 3, generator=gen, dtype=F64)
    belief = torch.full((2, 2), 0.5, dtype=F64)
    with pytest.raises(ValueError, match="mode"):
        lq_control(ens, dyn, x, mode=2)
    with pytest.raises(ValueError, match="mode"):
        lq_control(ens, dyn, x, mode=torch.tensor([0, 5]))
    with pytest.raises(ValueError, match="mode"):
        lq_control(ens, dyn, x, mode=torch.tensor([0, 1, 1]))
    with pytest.raises(ValueError, match="at most one of mode and belief"):
        lq_control(ens, dyn, x, mode=0, belief=belief)
    with pytest.raises(ValueError, match="belief_weighted"):
        lq_control(ens, dyn, x, belief_weighted=True)
    with pytest.raises(ValueError, match="belief"):
        lq_control(ens, dyn, x, belief=belief[:, :1])
    with pytest.raises(ValueError, match="belief"):
        lq_control(ens, dyn, x, belief=-belief)
    with pytest.raises(ValueError, match="x must have shape"):
        lq_control(ens, dyn, x[:, :2])
    with pytest.raises(ValueError, match="max_iter"):
        lq_control(ens, dyn, x, max_iter=0)
    with pytest.raises(ValueError, match="state_dim"):
        lq_control(ens, _dynamics(4, 2, gen), x)
    with pytest.raises(ValueError, match="n_starts"):
        lq_control(ens, dyn, x, n_starts=-1)
    # the dtype rule: computed in the ensemble's dtype, returned in the dtype of x
    u32 = lq_control(ens, dyn, x.float())
    assert u32.dtype == torch.float32
    torch.testing.assert_close(u32, lq_control(ens, dyn, x).float())
    with pytest.raises(TypeError, match="dynamics must have the ensemble's dtype"):
        lq_control(ens, _dynamics(3, 2, gen).to(torch.float32), x)


# ---------------------------------------------------------------------- soft-min (eq. 11)
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_soft_min_control_is_autograd_gradient(batch):
    gen = torch.Generator().manual_seed(10)
    dim, du = 3, 2
    ens = _ensemble(6, dim, gen, n_modes=2)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(*batch, dim, generator=gen, dtype=F64)
    u = soft_min_control(ens, dyn, x)
    f = dyn.passive(x).detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(ens.cost(f).sum(), f)
    gain = torch.linalg.solve(dyn.R, dyn.B.T)  # R⁻¹ Bᵀ
    torch.testing.assert_close(u, -grad @ gain.T, rtol=0, atol=1e-12)
    # one fixed-point refinement: x⁺ = f + B u(f)
    u1 = soft_min_control(ens, dyn, x, iterations=1)
    xp = (f + u @ dyn.B.T).detach().requires_grad_(True)
    (grad1,) = torch.autograd.grad(ens.cost(xp).sum(), xp)
    torch.testing.assert_close(u1, -grad1 @ gain.T, rtol=0, atol=1e-12)


def test_soft_min_control_bad_inputs():
    gen = torch.Generator().manual_seed(11)
    ens = _ensemble(4, 3, gen)
    dyn = _dynamics(3, 2, gen)
    with pytest.raises(ValueError, match="iterations"):
        soft_min_control(ens, dyn, torch.zeros(3, dtype=F64), iterations=-1)
    with pytest.raises(ValueError, match="x must have shape"):
        soft_min_control(ens, dyn, torch.zeros(4, dtype=F64))
    with pytest.raises(TypeError, match="ensemble"):
        soft_min_control(ens.components, dyn, torch.zeros(3, dtype=F64))  # type: ignore[arg-type]


# ---------------------------------------------------------------------- next_state_target (eq. 3)
def _map_objective(cost, dyn, x, *, mode=None, cov=None):
    sigma = dyn.noise_cov if cov is None else cov
    w = torch.linalg.inv(sigma)
    f = dyn.passive(x).detach()

    def objective(xn):
        j = cost.mode_costs(xn)[..., mode] if mode is not None else cost.cost(xn)
        d = xn - f
        return 0.5 * ((d @ w) * d).sum(-1) + j

    return objective


@pytest.mark.parametrize("method", ["newton", "mean_shift"])
@pytest.mark.parametrize("mode", [None, 1])
def test_next_state_target_is_stationary(method, mode):
    gen = torch.Generator().manual_seed(12)
    dim, du = 3, 2
    ens = _ensemble(8, dim, gen, n_modes=2)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(5, dim, generator=gen, dtype=F64)
    out = next_state_target(ens, dyn, x, mode=mode, method=method, max_iter=200)
    assert isinstance(out, NextStateTarget)
    assert bool(out.converged.all())
    xn = out.x_next.detach().requires_grad_(True)
    obj = _map_objective(ens, dyn, x, mode=mode)
    (grad,) = torch.autograd.grad(obj(xn).sum(), xn)
    assert float(grad.norm(dim=-1).max()) < 1e-6
    torch.testing.assert_close(out.grad_norm, grad.norm(dim=-1), rtol=0, atol=1e-8)
    # a minimum: the objective does not decrease in random directions
    for _ in range(5):
        d = 1e-3 * torch.randn(5, dim, generator=gen, dtype=F64)
        assert bool((obj(xn.detach() + d) >= obj(xn.detach()) - 1e-12).all())


def test_next_state_target_newton_matches_brute_force():
    gen = torch.Generator().manual_seed(13)
    dim, du = 2, 2
    ens = _ensemble(6, dim, gen, n_modes=1, spread=1.5)
    dyn = _dynamics(dim, du, gen)
    x = torch.randn(4, dim, generator=gen, dtype=F64)
    out = next_state_target(ens, dyn, x)
    f = dyn.passive(x).detach()
    for i in range(4):
        obj = _map_objective(ens, dyn, x[i])
        ref = f[i] + _lbfgs_min(lambda v, i=i, obj=obj: obj(f[i] + v), dim, gen)
        torch.testing.assert_close(out.x_next[i].detach(), ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_next_state_target_single_component_is_eq7_mean(batch):
    gen = torch.Generator().manual_seed(14)
    dim, du = 4, 2
    comps = random_components(1, dim, gen)
    dyn = _dynamics(dim, du, gen, noise=False)  # Σ0 = B R⁻¹ Bᵀ + floor·I (rank-deficient part)
    x = torch.randn(*batch, dim, generator=gen, dtype=F64)
    out = next_state_target(comps, dyn, x)
    y, _ = transition_moments(comps, dyn, x)
    torch.testing.assert_close(out.x_next, y[..., 0, :], rtol=0, atol=1e-9)
    assert out.iterations == 0 and out.x_next.shape == (*batch, dim)
    # one component per mode: the mode's target is that component's eq. (7) mean
    ens = _ensemble(2, dim, gen, n_modes=2)
    dyn2 = _dynamics(dim, du, gen)
    y2, _ = transition_moments(ens, dyn2, x)
    for s in range(2):
        k = int((ens.components.mode_index == s).nonzero())
        out = next_state_target(ens, dyn2, x, mode=s)
        torch.testing.assert_close(out.x_next, y2[..., k, :], rtol=0, atol=1e-10)


def test_next_state_target_control_is_min_norm_least_squares():
    gen = torch.Generator().manual_seed(15)
    dim = 4
    ens = _ensemble(5, dim, gen)
    for du in (2, 6):  # tall B (exact in range) and wide B (redundant actuation)
        dyn = _dynamics(dim, du, gen)
        x = torch.randn(3, dim, generator=gen, dtype=F64)
        out = next_state_target(ens, dyn, x)
        delta = (out.x_next - dyn.passive(x)).detach().numpy()
        B, R = dyn.B.numpy(), dyn.R.numpy()
        r_inv = np.linalg.inv(R)
        ref = delta @ (r_inv @ B.T @ np.linalg.pinv(B @ r_inv @ B.T)).T
        np.testing.assert_allclose(out.u.detach().numpy(), ref, rtol=0, atol=1e-9)
    # a custom W⁻¹ changes the target
    cov = random_spd(1, dim, gen)[0]
    dyn = _dynamics(dim, 2, gen)
    x = torch.randn(2, dim, generator=gen, dtype=F64)
    out = next_state_target(ens, dyn, x, covariance=cov)
    xn = out.x_next.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(_map_objective(ens, dyn, x, cov=cov)(xn).sum(), xn)
    assert float(grad.norm(dim=-1).max()) < 1e-6


def test_next_state_target_bad_inputs():
    gen = torch.Generator().manual_seed(16)
    ens = _ensemble(4, 3, gen, n_modes=2)
    dyn = _dynamics(3, 2, gen)
    x = torch.zeros(3, dtype=F64)
    with pytest.raises(ValueError, match="method"):
        next_state_target(ens, dyn, x, method="bfgs")
    with pytest.raises(ValueError, match="mode"):
        next_state_target(ens, dyn, x, mode=3)
    with pytest.raises(ValueError, match="covariance"):
        next_state_target(ens, dyn, x, covariance=torch.eye(2, dtype=F64))
    with pytest.raises(ValueError, match="covariance"):
        next_state_target(ens, dyn, x, covariance=-torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="tol"):
        next_state_target(ens, dyn, x, tol=0.0)


# ---------------------------------------------------------------------- phase conditioning
@pytest.mark.parametrize("batch", BATCH_SHAPES)
def test_quadratic_at_phase_is_gaussian_conditioning(batch):
    gen = torch.Generator().manual_seed(17)
    dim = 4  # [x (3), φ]
    ens = _ensemble(5, dim, gen, n_modes=2)
    phase = torch.rand(batch, generator=gen, dtype=F64)
    x = torch.randn(*batch, dim - 1, generator=gen, dtype=F64)
    out = quadratic_at_phase(ens, phase)
    comps = ens.components
    mean, cov = comps.mean.detach(), comps.covariance().detach()
    assert out.mean.shape == (*batch, 5, dim - 1)
    assert out.precision.shape == (*batch, 5, dim - 1, dim - 1)
    # brute force: conditional density = joint / marginal, for every component
    joint = torch.distributions.MultivariateNormal(mean, covariance_matrix=cov)
    marg = torch.distributions.Normal(mean[:, -1], cov[:, -1, -1].sqrt())
    z = torch.cat([x, phase.unsqueeze(-1)], -1).unsqueeze(-2)  # (..., 1, D)
    log_cond = joint.log_prob(z) - marg.log_prob(phase.unsqueeze(-1))  # (..., K)
    cond = torch.distributions.MultivariateNormal(out.mean, precision_matrix=out.precision)
    torch.testing.assert_close(cond.log_prob(x.unsqueeze(-2)), log_cond, rtol=0, atol=1e-10)
    ref_w = comps.log_weights().detach() + marg.log_prob(phase.unsqueeze(-1))
    torch.testing.assert_close(out.log_weight, ref_w, rtol=0, atol=1e-12)
    # the conditioned mixture reproduces the joint cost-to-go
    torch.testing.assert_close(out.cost(x), ens.cost(z.squeeze(-2)), rtol=0, atol=1e-10)
    # a mode restricts to its components with weights renormalised within the mode
    sel = comps.mode_index == 1
    out1 = quadratic_at_phase(ens, phase, mode=1)
    torch.testing.assert_close(out1.mean, out.mean[..., sel, :])
    ref1 = (
        torch.log_softmax(comps.log_weights()[sel], -1)
        + marg.log_prob(phase.unsqueeze(-1))[..., sel]
    )
    torch.testing.assert_close(out1.log_weight, ref1, rtol=0, atol=1e-12)


def test_phase_lqr_costs_pick_most_responsible_component():
    gen = torch.Generator().manual_seed(18)
    dim = 3
    ens = _ensemble(4, dim, gen, n_modes=2)
    phases = torch.linspace(0, 1, 6, dtype=F64)
    costs = phase_lqr_costs(ens, phases, mode=0)
    quad = quadratic_at_phase(ens, phases, mode=0)
    best = quad.log_weight.argmax(-1)
    assert costs.Q.shape == (5, 2, 2) and costs.r.shape == (5, 2)
    torch.testing.assert_close(costs.component, best)
    for t in range(6):
        Q = costs.Q[t] if t < 5 else costs.Q_T
        r = costs.r[t] if t < 5 else costs.r_T
        torch.testing.assert_close(Q, quad.precision[t, best[t]])
        torch.testing.assert_close(r, quad.mean[t, best[t]])
    # usable by the Riccati layer
    A = torch.eye(2, dtype=F64)
    sol = solve_lqr(
        A,
        torch.eye(2, dtype=F64),
        costs.Q,
        torch.eye(2, dtype=F64),
        r=costs.r,
        Q_T=costs.Q_T,
        r_T=costs.r_T,
        x0=torch.zeros(2, dtype=F64),
    )
    assert sol.x is not None and sol.x.shape == (6, 2)
    with pytest.raises(ValueError, match="phases"):
        phase_lqr_costs(ens, phases[:1])


def test_lqr_reexported():
    assert FiniteHorizonLQR is lqr.FiniteHorizonLQR
    assert solve_lqr is lqr.solve_lqr
    assert LQRSolution is lqr.LQRSolution
    import torch_eioc.control as control

    assert {"FiniteHorizonLQR", "solve_lqr", "LQRSolution"} <= set(control.__all__)
    A = torch.eye(2, dtype=F64)
    sol = FiniteHorizonLQR(horizon=3)(A, A, A, A, x0=torch.ones(2, dtype=F64))
    assert isinstance(sol, LQRSolution)


def test_linear_dynamics_and_quadratic_cost_agree_with_lqr_one_step():
    """Eq. (6) is the last step of the Riccati recursion with terminal cost Λ, μ."""
    gen = torch.Generator().manual_seed(19)
    dim, du = 3, 2
    A = torch.eye(dim, dtype=F64) + 0.2 * torch.randn(dim, dim, generator=gen, dtype=F64)
    B = torch.randn(dim, du, generator=gen, dtype=F64)
    R = random_spd(1, du, gen)[0]
    dyn = LinearDynamics(A, B, R)
    comps = QuadraticCostToGo.from_moments(
        torch.randn(1, dim, generator=gen, dtype=F64), random_spd(1, dim, gen)
    )
    ens = CostToGoEnsemble(comps)
    x = torch.randn(dim, generator=gen, dtype=F64)
    u = lq_control(ens, dyn, x, mode=0)
    lam = comps.precision()[0].detach()
    sol = solve_lqr(
        A,
        B,
        torch.zeros(dim, dim, dtype=F64),
        R,
        Q_T=lam,
        r_T=comps.mean[0].detach(),
        x0=x,
        horizon=1,
    )
    assert sol.u is not None
    torch.testing.assert_close(u.detach(), sol.u[0], rtol=0, atol=1e-10)
