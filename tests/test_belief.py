from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from torch import nn

from torch_eioc.belief import ModeBeliefFilter, TransitionFitReport

DT = torch.float64


def _random_transition(gen: torch.Generator, S: int) -> torch.Tensor:
    return torch.softmax(torch.randn(S, S, generator=gen, dtype=DT), dim=-1)


def _brute_force(
    log_prior: np.ndarray, T: np.ndarray, costs: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Enumerate every mode path of one sequence ``costs (L, S)``.

    Returns the log marginal likelihood, the filtered posterior of the last step (S,) and the
    expected transition counts (S, S).
    """
    L, S = costs.shape
    weights, counts, last = [], [], []
    for path in itertools.product(range(S), repeat=L):
        logw = log_prior[path[0]] - sum(costs[t, path[t]] for t in range(L))
        logw += sum(math.log(T[path[t - 1], path[t]]) for t in range(1, L))
        c = np.zeros((S, S))
        for t in range(1, L):
            c[path[t - 1], path[t]] += 1
        weights.append(logw)
        counts.append(c)
        last.append(path[-1])
    w = np.array(weights)
    lz = float(np.logaddexp.reduce(w))
    post = np.exp(w - lz)
    last_post = np.zeros(S)
    np.add.at(last_post, np.array(last), post)
    return lz, last_post, np.tensordot(post, np.array(counts), axes=1)


@pytest.mark.parametrize("batch", [(), (1,), (3, 4)])
def test_uniform_transition_gives_instantaneous_likelihood(batch: tuple[int, ...]) -> None:
    gen = torch.Generator().manual_seed(0)
    S, L = 3, 6
    costs = 3.0 * torch.randn(*batch, L, S, generator=gen, dtype=DT)
    filt = ModeBeliefFilter.uniform(S).double()
    out = filt.filter(costs)
    assert out.shape == (*batch, L, S)
    torch.testing.assert_close(out, torch.log_softmax(-costs, dim=-1), atol=1e-12, rtol=0)
    # from any belief, one step forgets it
    log_b = torch.log_softmax(torch.randn(*batch, S, generator=gen, dtype=DT), dim=-1)
    torch.testing.assert_close(
        filt.step(log_b, costs[..., 0, :]),
        torch.log_softmax(-costs[..., 0, :], dim=-1),
        atol=1e-12,
        rtol=0,
    )


@pytest.mark.parametrize("batch", [(), (1,), (3, 4)])
def test_identity_transition_gives_static_posterior(batch: tuple[int, ...]) -> None:
    gen = torch.Generator().manual_seed(1)
    S, L = 4, 8
    prior = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=DT)
    costs = torch.randn(*batch, L, S, generator=gen, dtype=DT)
    filt = ModeBeliefFilter.identity(S, prior=prior).double()
    expected = torch.log_softmax(prior.log() - costs.cumsum(dim=-2), dim=-1)
    torch.testing.assert_close(filt.filter(costs).exp(), expected.exp(), atol=1e-12, rtol=0)
    # starting from the prior as the belief of the previous step: the prediction is a no-op
    start = filt.initial_log_belief(batch)
    torch.testing.assert_close(filt.filter(costs, start).exp(), expected.exp(), atol=1e-12, rtol=0)


def test_filter_with_initial_belief_equals_repeated_steps() -> None:
    gen = torch.Generator().manual_seed(2)
    S, L = 3, 5
    filt = ModeBeliefFilter.from_matrix(_random_transition(gen, S))
    costs = torch.randn(2, L, S, generator=gen, dtype=DT)
    log_b0 = torch.log_softmax(torch.randn(2, S, generator=gen, dtype=DT), dim=-1)
    out = filt.filter(costs, log_b0)
    log_b = log_b0
    for t in range(L):
        log_b = filt(log_b, costs[:, t])
        torch.testing.assert_close(out[:, t], log_b, atol=1e-12, rtol=0)
    # without an initial belief the prior is the first prediction (HMM convention)
    first = filt.filter(costs)[:, 0]
    torch.testing.assert_close(
        first, filt.correct(filt.initial_log_belief((2,)), costs[:, 0]), atol=1e-12, rtol=0
    )


def test_filter_and_likelihood_match_brute_force() -> None:
    gen = torch.Generator().manual_seed(3)
    S, L = 3, 5
    T = _random_transition(gen, S)
    prior = torch.softmax(torch.randn(S, generator=gen, dtype=DT), dim=-1)
    filt = ModeBeliefFilter.from_matrix(T, prior=prior)
    costs = 2.0 * torch.randn(2, L, S, generator=gen, dtype=DT)
    lml = filt.log_marginal_likelihood(costs)
    last = filt.filter(costs)[:, -1].exp()
    for n in range(2):
        lz, post, _ = _brute_force(prior.log().numpy(), T.numpy(), costs[n].numpy())
        torch.testing.assert_close(lml[n], torch.tensor(lz, dtype=DT), atol=1e-10, rtol=0)
        torch.testing.assert_close(last[n], torch.from_numpy(post), atol=1e-12, rtol=0)


def test_one_em_step_matches_brute_force_counts() -> None:
    gen = torch.Generator().manual_seed(4)
    S, L, N = 3, 4, 3
    T = _random_transition(gen, S)
    costs = torch.randn(N, L, S, generator=gen, dtype=DT)
    filt = ModeBeliefFilter.from_matrix(T)
    ll0 = filt.log_marginal_likelihood(costs).sum()
    report = filt.fit_transition(costs, iters=1, tol=0.0)
    counts = np.zeros((S, S))
    lz_total = 0.0
    for n in range(N):
        lz, _, c = _brute_force(np.full(S, -math.log(S)), T.numpy(), costs[n].numpy())
        counts += c
        lz_total += lz
    expected = torch.from_numpy(counts / counts.sum(-1, keepdims=True))
    torch.testing.assert_close(report.transition, expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(filt.transition_matrix(), expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(report.log_likelihood[0], ll0, atol=1e-10, rtol=0)
    torch.testing.assert_close(
        report.log_likelihood[0], torch.tensor(lz_total, dtype=DT), atol=1e-10, rtol=0
    )
    torch.testing.assert_close(
        report.log_likelihood[1], filt.log_marginal_likelihood(costs).sum(), atol=1e-10, rtol=0
    )
    assert report.iterations == 1 and report.log_likelihood.shape == (2,)


def _sample_switching(
    gen: torch.Generator, T: torch.Tensor, means: torch.Tensor, sigma: float, N: int, L: int
) -> tuple[torch.Tensor, torch.Tensor]:
    S = T.shape[0]
    modes = torch.empty(N, L, dtype=torch.long)
    modes[:, 0] = torch.randint(S, (N,), generator=gen)
    for t in range(1, L):
        modes[:, t] = torch.multinomial(T[modes[:, t - 1]], 1, generator=gen).squeeze(-1)
    obs = means[modes] + sigma * torch.randn(N, L, generator=gen, dtype=DT)
    # J_s = -log N(obs; mean_s, sigma)
    costs = (
        0.5 * ((obs.unsqueeze(-1) - means) / sigma) ** 2
        + math.log(sigma)
        + 0.5 * math.log(2 * math.pi)
    )
    return modes, costs


def test_fit_transition_recovers_switching_model() -> None:
    gen = torch.Generator().manual_seed(5)
    T_true = torch.tensor([[0.8, 0.15, 0.05], [0.1, 0.7, 0.2], [0.25, 0.05, 0.7]], dtype=DT)
    means = torch.tensor([-3.0, 0.0, 3.0], dtype=DT)
    _, costs = _sample_switching(gen, T_true, means, 0.7, N=200, L=100)
    filt = ModeBeliefFilter.uniform(3).double()
    report = filt.fit_transition(costs, iters=50)
    assert isinstance(report, TransitionFitReport)
    assert (report.transition - T_true).abs().max() <= 0.05
    torch.testing.assert_close(filt.transition_matrix(), report.transition, atol=1e-12, rtol=0)
    hist = report.log_likelihood
    assert hist.shape == (report.iterations + 1,)
    assert bool((hist.diff() >= -1e-9 * hist[:-1].abs()).all())
    assert hist[-1] > hist[0]
    assert isinstance(filt.transition_logits, nn.Parameter)
    assert filt.transition_logits.grad is None


def test_fit_transition_with_pseudocount_objective_monotone() -> None:
    gen = torch.Generator().manual_seed(6)
    T_true = torch.tensor([[0.9, 0.1], [0.3, 0.7]], dtype=DT)
    _, costs = _sample_switching(gen, T_true, torch.tensor([-1.0, 1.0], dtype=DT), 1.0, 20, 30)
    filt = ModeBeliefFilter.sticky(2, 0.5, learnable=False).double()
    report = filt.fit_transition(costs, iters=30, pseudocount=2.0)
    obj = report.objective
    assert bool((obj.diff() >= -1e-9 * obj[:-1].abs()).all())
    torch.testing.assert_close(report.transition.sum(-1), torch.ones(2, dtype=DT))
    assert "transition_logits" in dict(filt.named_buffers())


def test_gradcheck_filter() -> None:
    gen = torch.Generator().manual_seed(7)
    S, L = 3, 10
    filt = ModeBeliefFilter.sticky(S, 0.8).double()

    class Wrapper(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.filt = filt

        def forward(self, costs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return self.filt.filter(costs), self.filt.log_marginal_likelihood(costs)

    wrapper = Wrapper()
    costs = torch.randn(L, S, generator=gen, dtype=DT, requires_grad=True)
    logits = torch.randn(S, S, generator=gen, dtype=DT, requires_grad=True)

    def fn(c: torch.Tensor, lg: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = torch.func.functional_call(wrapper, {"filt.transition_logits": lg}, (c,))
        assert isinstance(out, tuple)
        return out

    assert torch.autograd.gradcheck(fn, (costs, logits), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_far_away_and_infinite_costs_stay_finite() -> None:
    gen = torch.Generator().manual_seed(8)
    S = 3
    filt = ModeBeliefFilter.sticky(S, 0.9).double()
    huge = 1e6 + torch.randn(5, S, generator=gen, dtype=DT)
    out = filt.filter(huge)
    assert bool(torch.isfinite(out).all())
    torch.testing.assert_close(out.exp().sum(-1), torch.ones(5, dtype=DT), atol=1e-12, rtol=0)
    lml = filt.log_marginal_likelihood(huge)
    assert bool(torch.isfinite(lml))
    # +inf for some (not all) modes: probability exactly zero there, finite elsewhere, and
    # gradients finite
    costs = torch.tensor([[math.inf, 1.0, 2.0], [0.5, math.inf, math.inf]], dtype=DT)
    costs.requires_grad_(True)
    log_b = filt.step(filt.initial_log_belief((2,)), costs)
    assert log_b[0, 0] == -math.inf and bool(torch.isfinite(log_b[0, 1:]).all())
    torch.testing.assert_close(log_b.exp().sum(-1), torch.ones(2, dtype=DT), atol=1e-12, rtol=0)
    nxt = filt.step(log_b, torch.zeros(2, S, dtype=DT))
    assert bool(torch.isfinite(nxt).all())
    nxt.sum().backward()
    assert costs.grad is not None and bool(torch.isfinite(costs.grad).all())
    assert filt.transition_logits.grad is not None
    assert bool(torch.isfinite(filt.transition_logits.grad).all())
    # fitting on huge costs stays finite too
    report = filt.fit_transition(huge.unsqueeze(0), iters=3)
    assert bool(torch.isfinite(report.log_likelihood).all())


def test_float32_identity_is_finite() -> None:
    filt = ModeBeliefFilter.identity(3)
    assert filt.transition_logits.dtype == torch.get_default_dtype()
    assert bool(torch.isfinite(filt.transition_logits).all())
    costs = torch.tensor([[0.0, 50.0, 100.0]] * 4)
    out = filt.filter(costs)
    assert bool(torch.isfinite(out).all())


def test_constructors() -> None:
    T = ModeBeliefFilter.sticky(4, 0.7).transition_matrix()
    expected = torch.full((4, 4), 0.1) + 0.6 * torch.eye(4)
    torch.testing.assert_close(T, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(
        ModeBeliefFilter.uniform(3).transition_matrix(), torch.full((3, 3), 1 / 3)
    )
    torch.testing.assert_close(
        ModeBeliefFilter.identity(3).transition_matrix(), torch.eye(3), atol=1e-30, rtol=0
    )
    M = torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=DT)
    filt = ModeBeliefFilter.from_matrix(M, learnable=False)
    assert filt.transition_logits.dtype == DT and not list(filt.parameters())
    torch.testing.assert_close(filt.transition_matrix(), M, atol=1e-300, rtol=1e-12)
    b0 = ModeBeliefFilter(2, prior=torch.tensor([0.25, 0.75])).initial_log_belief((3,))
    torch.testing.assert_close(b0.exp(), torch.tensor([[0.25, 0.75]] * 3))


class _DummyEnsemble:
    n_modes = 2

    def __init__(self, means: torch.Tensor) -> None:
        self.means = means  # (S, D)

    def mode_costs(self, x: torch.Tensor) -> torch.Tensor:
        return 0.5 * ((x.unsqueeze(-2) - self.means) ** 2).sum(-1)


def test_filter_states_uses_ensemble() -> None:
    gen = torch.Generator().manual_seed(9)
    ens = _DummyEnsemble(torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DT))
    states = torch.randn(3, 7, 2, generator=gen, dtype=DT)
    filt = ModeBeliefFilter.sticky(2, 0.8).double()
    torch.testing.assert_close(
        filt.filter_states(ens, states), filt.filter(ens.mode_costs(states)), atol=0, rtol=0
    )
    with pytest.raises(ValueError, match="ensemble must have n_modes=3"):
        ModeBeliefFilter(3).filter_states(ens, states)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match=r"transition must be a square matrix"):
        ModeBeliefFilter.from_matrix(torch.ones(2, 3) / 3)
    with pytest.raises(ValueError, match=r"transition must be finite and non-negative"):
        ModeBeliefFilter.from_matrix(torch.tensor([[1.5, -0.5], [0.5, 0.5]]))
    with pytest.raises(ValueError, match=r"transition must be row-stochastic.*row sums"):
        ModeBeliefFilter.from_matrix(torch.tensor([[0.5, 0.4], [0.5, 0.5]]))
    with pytest.raises(ValueError, match=r"transition must be one of"):
        ModeBeliefFilter(2, transition="sticcky")
    with pytest.raises(ValueError, match=r"transition must have shape \(3, 3\)"):
        ModeBeliefFilter(3, transition=torch.eye(2))
    with pytest.raises(ValueError, match=r"stickiness must lie in \[0, 1\]"):
        ModeBeliefFilter.sticky(3, 1.5)
    with pytest.raises(ValueError, match=r"prior must sum to 1"):
        ModeBeliefFilter(2, prior=torch.tensor([0.5, 0.6]))
    with pytest.raises(ValueError, match=r"prior must have shape \(2,\)"):
        ModeBeliefFilter(2, prior=torch.ones(3) / 3)
    with pytest.raises(ValueError, match=r"n_modes must be >= 1"):
        ModeBeliefFilter(0)
    filt = ModeBeliefFilter(3)
    b = filt.initial_log_belief((2,))
    with pytest.raises(ValueError, match=r"mode_costs must have shape \(\.\.\., 3\)"):
        filt.step(b, torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"mode_costs must have shape \(\.\.\., L, 3\)"):
        filt.filter(torch.zeros(5, 2))
    with pytest.raises(ValueError, match=r"mode_costs must have shape \(\.\.\., L, 3\)"):
        filt.filter(torch.zeros(3))
    with pytest.raises(ValueError, match=r"mode_costs must have shape \(N, L, 3\)"):
        filt.fit_transition(torch.zeros(4, 5, 2))
    with pytest.raises(ValueError, match=r"mode_costs must have at least L=2"):
        filt.fit_transition(torch.zeros(4, 1, 3))
    with pytest.raises(ValueError, match=r"log_belief must have shape \(\.\.\., 3\)"):
        filt.step(torch.zeros(2, 2), torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"mode_costs must be finite or \+inf"):
        filt.step(b, torch.full((2, 3), math.inf))
    with pytest.raises(ValueError, match=r"mode_costs must be finite or \+inf"):
        filt.step(b, torch.tensor([[0.0, math.nan, 1.0], [0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"mode_costs must be finite or \+inf"):
        filt.step(b, torch.tensor([[0.0, -math.inf, 1.0], [0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"pseudocount must be non-negative"):
        filt.fit_transition(torch.zeros(2, 3, 3), pseudocount=-1.0)


def test_state_dict_round_trip() -> None:
    gen = torch.Generator().manual_seed(10)
    prior = torch.tensor([0.2, 0.3, 0.5], dtype=DT)
    src = ModeBeliefFilter.from_matrix(_random_transition(gen, 3), prior=prior)
    dst = ModeBeliefFilter(3).double()
    dst.load_state_dict(src.state_dict())
    costs = torch.randn(4, 3, generator=gen, dtype=DT)
    assert torch.equal(dst.filter(costs), src.filter(costs))
    assert set(src.state_dict()) == {"transition_logits", "prior_logits"}


# ---- tempered evidence ------------------------------------------------------------------------
def _tempered_reference(
    s: np.ndarray, T: np.ndarray | None, costs: np.ndarray, tau: float
) -> np.ndarray:
    """``(1 − β) s + β · normalise((s T) ⊙ exp(−J))``, ``β = 1 − exp(−(max J − min J) / τ)``.

    ``T=None``: no prediction (the correction of the first observation). Probabilities, numpy.
    """
    pred = s if T is None else s @ T
    post = pred * np.exp(-(costs - costs.min(-1, keepdims=True)))
    post = post / post.sum(-1, keepdims=True)
    beta = 1.0 - np.exp(-(costs.max(-1, keepdims=True) - costs.min(-1, keepdims=True)) / tau)
    return (1.0 - beta) * s + beta * post


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [(), (3, 4)])
def test_tempered_step_equals_the_hand_computed_formula(
    dtype: torch.dtype, batch: tuple[int, ...]
) -> None:
    gen = torch.Generator().manual_seed(3)
    S, L, tau = 3, 5, 1.5
    T = _random_transition(gen, S)
    s = torch.softmax(torch.randn(*batch, S, generator=gen, dtype=DT), -1)
    costs = 2.0 * torch.rand(*batch, L, S, generator=gen, dtype=DT)  # spreads around τ
    filt = ModeBeliefFilter.from_matrix(T.to(dtype), tempering=tau)
    tol = {"atol": 1e-12, "rtol": 1e-10} if dtype == torch.float64 else {"atol": 2e-6, "rtol": 1e-5}
    s_np, T_np, c_np = s.numpy(), T.numpy(), costs.numpy()
    step = filt.step(s.log().to(dtype), costs[..., 0, :].to(dtype))
    assert step.dtype == dtype and step.shape == (*batch, S)
    expected = _tempered_reference(s_np, T_np, c_np[..., 0, :], tau)
    torch.testing.assert_close(step.exp().double(), torch.from_numpy(expected), **tol)
    corrected = filt.correct(s.log().to(dtype), costs[..., 0, :].to(dtype))
    expected = _tempered_reference(s_np, None, c_np[..., 0, :], tau)
    torch.testing.assert_close(corrected.exp().double(), torch.from_numpy(expected), **tol)
    # the sequence: L steps from s (log_belief0), and from the prior (first one a correction)
    seq = filt.filter(costs.to(dtype), s.log().to(dtype))
    prior = np.full(S, 1.0 / S)
    seq0 = filt.filter(costs.to(dtype))
    b, b0 = s_np, np.broadcast_to(prior, s_np.shape)
    for t in range(L):
        b = _tempered_reference(b, T_np, c_np[..., t, :], tau)
        b0 = _tempered_reference(b0, None if t == 0 else T_np, c_np[..., t, :], tau)
        torch.testing.assert_close(seq[..., t, :].exp().double(), torch.from_numpy(b), **tol)
        torch.testing.assert_close(seq0[..., t, :].exp().double(), torch.from_numpy(b0), **tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identical_costs_move_the_belief_only_by_the_transition_or_not_at_all(
    dtype: torch.dtype,
) -> None:
    gen = torch.Generator().manual_seed(4)
    S = 4
    T = _random_transition(gen, S).to(dtype)
    log_b = torch.log_softmax(torch.randn(2, 3, S, generator=gen, dtype=dtype), -1)
    costs = (1e3 * torch.randn(2, 3, 1, generator=gen, dtype=dtype)).expand(2, 3, S)  # J_s equal
    plain = ModeBeliefFilter.from_matrix(T)
    tempered = ModeBeliefFilter.from_matrix(T, tempering=0.5)
    predicted = torch.log(log_b.exp() @ T)  # the transition alone, computed by hand
    tol = {"atol": 1e-6, "rtol": 1e-6} if dtype == torch.float32 else {}
    torch.testing.assert_close(plain.step(log_b, costs), predicted, **tol)
    torch.testing.assert_close(tempered.step(log_b, costs), log_b, **tol)
    # ... over a whole sequence of coinciding costs as well
    seq = tempered.filter(costs.unsqueeze(-2).expand(2, 3, 6, S), log_b)
    torch.testing.assert_close(seq, log_b.unsqueeze(-2).expand(2, 3, 6, S), **tol)


def test_tempering_keeps_eq13_where_the_modes_disagree_and_the_likelihood_exact() -> None:
    gen = torch.Generator().manual_seed(5)
    S = 3
    T = _random_transition(gen, S)
    log_b = torch.log_softmax(torch.randn(5, S, generator=gen, dtype=DT), -1)
    costs = torch.randn(5, S, generator=gen, dtype=DT)
    costs[:, 0] = math.inf  # a mode ruled out: Δ = inf, β = 1
    plain = ModeBeliefFilter.from_matrix(T)
    tempered = ModeBeliefFilter.from_matrix(T, tempering=3.0)
    torch.testing.assert_close(tempered.step(log_b, costs), plain.step(log_b, costs))
    far = torch.rand(4, 7, S, generator=gen, dtype=DT) + 150.0 * torch.randperm(S, generator=gen)
    # spreads >= 100 τ: 1 − β = exp(−100) (probabilities agree to 1e-40)
    torch.testing.assert_close(
        tempered.filter(far).exp(), plain.filter(far).exp(), atol=1e-40, rtol=1e-12
    )
    seqs = torch.randn(4, 7, S, generator=gen, dtype=DT)
    torch.testing.assert_close(
        tempered.log_marginal_likelihood(seqs), plain.log_marginal_likelihood(seqs)
    )


def test_tempered_step_gradcheck() -> None:
    gen = torch.Generator().manual_seed(6)
    S = 3
    filt = ModeBeliefFilter.sticky(S, 0.8, tempering=0.7).double()
    log_b = torch.log_softmax(torch.randn(2, S, generator=gen, dtype=DT), -1).requires_grad_()
    costs = torch.rand(2, S, generator=gen, dtype=DT).requires_grad_()
    logits = filt.transition_logits.detach().clone().requires_grad_()

    def step(lb: torch.Tensor, c: torch.Tensor, lg: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(filt, {"transition_logits": lg}, (lb, c))

    assert torch.autograd.gradcheck(step, (log_b, costs, logits))


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_tempering_must_be_positive(bad: float) -> None:
    with pytest.raises(ValueError, match="tempering"):
        ModeBeliefFilter(2, tempering=bad)
    with pytest.raises(TypeError, match="tempering"):
        ModeBeliefFilter.sticky(2, tempering="1")  # type: ignore[arg-type]


def test_tempered_gradients_stay_finite_where_the_modes_agree() -> None:
    """Δ = 0 (β = 0) and zero-probability modes: finite gradients, not NaN."""
    filt = ModeBeliefFilter.sticky(3, 0.8, tempering=1.0).double()
    costs = torch.tensor([[0.5, 0.5, 0.5], [0.1, 0.7, 0.3]], dtype=DT, requires_grad=True)
    log_b = torch.tensor([[0.0, -math.inf, -math.inf], [-0.5, -1.0, -math.inf]], dtype=DT)
    log_b = log_b.requires_grad_()
    out = filt.step(log_b, costs)
    torch.testing.assert_close(out[0].exp(), torch.tensor([1.0, 0.0, 0.0], dtype=DT))
    out.exp().sum().backward()
    assert torch.isfinite(costs.grad).all() and torch.isfinite(log_b.grad).all()
    assert torch.isfinite(filt.transition_logits.grad).all()
    one = ModeBeliefFilter.sticky(1, tempering=1.0).double()  # a single mode: Δ = 0 always
    c1 = torch.rand(4, 1, dtype=DT, requires_grad=True)
    one.filter(c1.unsqueeze(0)).sum().backward()
    assert torch.isfinite(c1.grad).all()
