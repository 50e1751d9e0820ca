"""The transition likelihood as the belief filter's evidence (eq. 3 per mode)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from torch_eioc.belief import ModeBeliefFilter, mode_log_partition, transition_mode_costs
from torch_eioc.cost import QuadraticCostToGo
from torch_eioc.dynamics import LinearDynamics
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.policy import EIOCPolicy

F64 = torch.float64
# a 1-D two-mode ensemble: mode 0 two components, mode 1 one (unequal weights)
MEANS = [-1.0, 0.5, 2.0]
STDS = [0.4, 0.8, 0.6]
WEIGHTS = [0.2, 0.5, 0.3]
MODES = [0, 0, 1]


def _ensemble(dim: int = 1) -> CostToGoEnsemble:
    mean = torch.tensor(MEANS, dtype=F64).unsqueeze(-1).expand(3, dim).clone()
    tril = torch.diag_embed(torch.tensor(STDS, dtype=F64).unsqueeze(-1).expand(3, dim))
    comps = QuadraticCostToGo(
        mean,
        tril.clone(),
        log_weights=torch.tensor(WEIGHTS, dtype=F64).log(),
        mode_index=torch.tensor(MODES),
    )
    return CostToGoEnsemble(comps)


def _dynamics(a: float, b: float, sigma2: float, dim: int = 1) -> LinearDynamics:
    eye = torch.eye(dim, dtype=F64)
    return LinearDynamics(a * eye, b * eye, eye, sigma2=sigma2, floor=1e-9)


def _mode_density(m: int, y: float) -> float:
    """``e^{-J_m(y)}`` by scipy: the mode's mixture density (weights renormalised)."""
    ks = [k for k in range(3) if MODES[k] == m]
    total = sum(WEIGHTS[k] for k in ks)
    return sum(WEIGHTS[k] / total * stats.norm.pdf(y, MEANS[k], STDS[k]) for k in ks)


@pytest.mark.parametrize("x, x_next", [(0.3, 0.1), (-2.0, 1.5), (4.0, 3.0)])
def test_transition_costs_match_quadrature_of_eq3(x: float, x_next: float) -> None:
    """``J_m(x') + log Z_m(x)`` equals ``-log p(x'|x, m) + log P0(x'|x)`` by quadrature."""
    a, b, sigma2 = 0.9, 0.7, 1.0
    dyn = _dynamics(a, b, sigma2)
    var0 = sigma2 * b * b + 1e-9  # Σ0 = σ² B R⁻¹ Bᵀ + floor
    std0 = math.sqrt(var0)
    f = a * x
    got = transition_mode_costs(
        _ensemble(), dyn, torch.tensor([x], dtype=F64), torch.tensor([x_next], dtype=F64)
    ).detach()
    for m in range(2):
        z, _ = integrate.quad(
            lambda y, m=m: stats.norm.pdf(y, f, std0) * _mode_density(m, y),
            -20.0,
            20.0,
            points=[f, *MEANS],
            epsabs=1e-14,
            limit=200,
        )
        p = stats.norm.pdf(x_next, f, std0) * _mode_density(m, x_next) / z  # eq. (3)
        want = -math.log(p) + stats.norm.logpdf(x_next, f, std0)
        assert abs(float(got[m]) - want) < 1e-8
        log_z = mode_log_partition(_ensemble(), dyn, torch.tensor([x], dtype=F64)).detach()
        assert abs(float(log_z[m]) - math.log(z)) < 1e-8


def test_maxent_limit_recovers_eq13() -> None:
    """``Σ0 → ∞``: the transition evidence tends to ``J_s(x')`` up to a mode-independent term."""
    gen = torch.Generator().manual_seed(0)
    ens = _ensemble(dim=2)
    x = torch.randn(5, 2, generator=gen, dtype=F64)
    x_next = torch.randn(5, 2, generator=gen, dtype=F64)
    state = ens.mode_costs(x_next)
    gaps = []
    for sigma2 in (1e2, 1e4, 1e6):
        costs = transition_mode_costs(ens, _dynamics(1.0, 1.0, sigma2, dim=2), x, x_next)
        diff = (costs - state) - (costs - state).mean(-1, keepdim=True)  # mode-dependent part
        gaps.append(float(diff.detach().abs().max()))
    assert gaps[0] > 1e-3  # not the same evidence at finite noise
    assert gaps[2] < 1e-5 and gaps[2] < gaps[1] < gaps[0]
    # and the filter's beliefs agree in the limit
    filt = ModeBeliefFilter.sticky(2, 0.8).double()
    b0 = filt.initial_log_belief((5,))
    limit = transition_mode_costs(ens, _dynamics(1.0, 1.0, 1e8, dim=2), x, x_next)
    torch.testing.assert_close(filt.step(b0, limit), filt.step(b0, state), atol=1e-6, rtol=0)


def test_transition_costs_batched_and_float32() -> None:
    gen = torch.Generator().manual_seed(1)
    ens, dyn = _ensemble(dim=2), _dynamics(0.8, 0.5, 1.0, dim=2)
    x = torch.randn(3, 4, 2, generator=gen, dtype=F64)
    x_next = torch.randn(3, 4, 2, generator=gen, dtype=F64)
    out = transition_mode_costs(ens, dyn, x, x_next)
    assert out.shape == (3, 4, 2)
    for i in range(3):
        for j in range(4):
            torch.testing.assert_close(
                out[i, j], transition_mode_costs(ens, dyn, x[i, j], x_next[i, j])
            )
    out32 = transition_mode_costs(ens, dyn, x.float(), x_next.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out, atol=1e-4, rtol=1e-5)


def test_transition_costs_bad_inputs() -> None:
    ens, dyn = _ensemble(), _dynamics(1.0, 1.0, 1.0)
    x = torch.zeros(2, 1, dtype=F64)
    with pytest.raises(TypeError, match="ensemble"):
        transition_mode_costs(object(), dyn, x, x)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="dynamics"):
        transition_mode_costs(ens, object(), x, x)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="x"):
        transition_mode_costs(ens, dyn, torch.full((2, 1), math.nan, dtype=F64), x)
    with pytest.raises(ValueError):
        transition_mode_costs(ens, dyn, x, torch.zeros(2, 3, dtype=F64))


def test_policy_transition_evidence_is_the_filter_on_transition_costs() -> None:
    """``EIOCPolicy(evidence="transition")``: eq. (13) on ``J_s(x)`` first, then eq. (3)."""
    gen = torch.Generator().manual_seed(2)
    ens, dyn = _ensemble(dim=2), _dynamics(1.0, 0.3, 1.0, dim=2)
    filt = ModeBeliefFilter.sticky(2, 0.9, tempering=None).double()
    policy = EIOCPolicy(ens, dyn, belief_filter=filt, evidence="transition")
    plain = EIOCPolicy(ens, dyn, belief_filter=filt, evidence="state")
    xs = torch.randn(4, 3, 2, generator=gen, dtype=F64)  # (L, B, D)
    policy.reset(3)
    plain.reset(3)
    want = filt.correct(filt.initial_log_belief((3,)), ens.mode_costs(xs[0]))
    for t in range(4):
        policy.select_action(xs[t])
        plain.select_action(xs[t])
        if t > 0:
            want = filt.step(want, transition_mode_costs(ens, dyn, xs[t - 1], xs[t]))
        torch.testing.assert_close(policy.log_belief, want)
    assert not torch.allclose(policy.log_belief, plain.log_belief)  # a different evidence
    # the episode state carries the previous log Z; restoring it replays the step
    saved = policy.episode_state()
    a = policy.select_action(xs[0])
    b_after = policy.log_belief.clone()
    policy.set_episode_state(saved)
    torch.testing.assert_close(policy.select_action(xs[0]), a)
    torch.testing.assert_close(policy.log_belief, b_after)
    policy.reset(3)  # forgets the previous state: the first call corrects with J_s(x)
    policy.select_action(xs[1])
    first = filt.correct(filt.initial_log_belief((3,)), ens.mode_costs(xs[1]))
    torch.testing.assert_close(policy.log_belief, first)
    with pytest.raises(ValueError, match="evidence"):
        EIOCPolicy(ens, dyn, evidence="cost")


def test_transition_costs_far_from_every_component_match_quadrature() -> None:
    """At a state far from every component (``J ≈ 70``) the closed form keeps its precision."""
    ens, dyn = _ensemble(), _dynamics(1.0, 1.0, 1.0)
    x = torch.tensor([[-8.0]], dtype=F64)
    trans = transition_mode_costs(ens, dyn, x, x).detach()
    want = []
    for m in range(2):
        z, _ = integrate.quad(
            lambda y, m=m: stats.norm.pdf(y, -8.0, 1.0) * _mode_density(m, y),
            -30.0,
            30.0,
            points=[-8.0, *MEANS],
            epsabs=1e-300,
            epsrel=1e-12,
            limit=400,
        )
        want.append(-math.log(_mode_density(m, -8.0)) + math.log(z))
    assert float(ens.mode_costs(x).detach().min()) > 20.0
    np.testing.assert_allclose(trans.squeeze(0).numpy(), np.array(want), rtol=1e-9)


def test_filter_states_with_dynamics_is_the_transition_filter() -> None:
    gen = torch.Generator().manual_seed(3)
    ens, dyn = _ensemble(dim=2), _dynamics(0.9, 0.4, 1.0, dim=2)
    filt = ModeBeliefFilter.sticky(2, 0.8, tempering=0.5).double()
    states = torch.randn(3, 5, 2, generator=gen, dtype=F64)  # (B, L, D)
    out = filt.filter_states(ens, states, dynamics=dyn)
    want = filt.correct(filt.initial_log_belief((3,)), ens.mode_costs(states[:, 0]))
    torch.testing.assert_close(out[:, 0], want)
    for t in range(1, 5):
        want = filt.step(want, transition_mode_costs(ens, dyn, states[:, t - 1], states[:, t]))
        torch.testing.assert_close(out[:, t], want)
    # without dynamics: eq. (13) on J_s(x_t)
    torch.testing.assert_close(filt.filter_states(ens, states), filt.filter(ens.mode_costs(states)))
    with pytest.raises(TypeError, match="dynamics"):
        filt.filter_states(ens, states, dynamics=object())  # type: ignore[arg-type]


def test_policy_transition_evidence_backpropagates_per_truncation() -> None:
    """Truncated back-propagation with the transition evidence.

    ``log Z_s(x_prev)`` is a function of the parameters and a past observation (no recurrent
    state), so it keeps its graph across ``detach_belief``: each step's loss reaches the
    parameters through it, and no graph is traversed twice.
    """
    gen = torch.Generator().manual_seed(4)
    ens, dyn = _ensemble(dim=2), _dynamics(1.0, 0.3, 1.0, dim=2)
    filt = ModeBeliefFilter.sticky(2, 0.9, tempering=None).double()
    policy = EIOCPolicy(ens, dyn, belief_filter=filt, evidence="transition", belief_weighted=True)
    xs = torch.randn(3, 2, 2, generator=gen, dtype=F64)
    policy.reset(2)
    policy(xs[0]).sum().backward()
    policy.detach_belief()
    policy(xs[1]).sum().backward()  # no second pass through the first step's graph
    policy.detach_belief()
    prev = policy.episode_state()[3]
    assert prev is not None and prev.requires_grad
    grads = torch.autograd.grad(policy(xs[2]).sum(), ens.components.mean)
    assert bool(torch.isfinite(grads[0]).all()) and float(grads[0].abs().sum()) > 0
