"""The passive-weighted and exact-likelihood estimators of the learner (issue: passive dynamics)."""

from __future__ import annotations

import math

import pytest
import torch

from torch_eioc import Demonstrations, EIOCConfig, EnsembleIOC, LinearDynamics
from torch_eioc.dynamics import transition_log_likelihood
from torch_eioc.learn import passive_pair_weights
from torch_eioc.sim.pendulum import (
    PendulumParams,
    ValueIterationConfig,
    generate_demonstrations,
    pendulum_dynamics,
    value_iteration,
)

F64 = torch.float64


def _brute_force(log_p0, member, tau):
    """Per-pair loop: weights r p0^τ normalised within each component, then moments."""
    n, k = member.shape
    means, covs = [], []
    for j in range(k):
        w = [member[i, j] * math.exp(tau[j] * log_p0[i]) for i in range(n)]
        total = sum(w)
        mu = sum(w[i] * x[i] for i in range(n)) / total
        cov = sum(w[i] * torch.outer(x[i] - mu, x[i] - mu) for i in range(n)) / total
        means.append(mu)
        covs.append(cov)
    return torch.stack(means), torch.stack(covs)


gen = torch.Generator().manual_seed(3)
x = torch.randn(40, 2, dtype=F64, generator=gen)


@pytest.mark.parametrize("layout", ["dense", "sparse"])
def test_passive_weighted_moments_equal_brute_force(layout):
    from torch_eioc.cost import weighted_moments

    g = torch.Generator().manual_seed(0)
    log_p0 = -20.0 * torch.rand(40, dtype=F64, generator=g)  # spans 20 nats
    hard = torch.zeros(40, 3, dtype=F64)
    hard[torch.arange(40), torch.randint(0, 3, (40,), generator=g)] = 1.0
    member = hard if layout == "sparse" else torch.rand(40, 3, dtype=F64, generator=g)
    arg = member.to_sparse() if layout == "sparse" else member
    weights, ess, tau = passive_pair_weights(log_p0, arg, min_ess=0.0)
    assert torch.equal(tau, torch.ones(3, dtype=F64))
    _, mean, cov = weighted_moments(x, weights if layout == "dense" else weights.coalesce())
    ref_mean, ref_cov = _brute_force(log_p0.tolist(), member, tau.tolist())
    torch.testing.assert_close(mean, ref_mean, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(cov, ref_cov, rtol=1e-10, atol=1e-12)
    # ESS of the untempered weights, by its definition.
    a = member * (log_p0[:, None] - log_p0.max()).exp()
    torch.testing.assert_close(ess, a.sum(0) ** 2 / (a**2).sum(0), rtol=1e-10, atol=0)


def test_tempering_meets_the_effective_sample_size():
    g = torch.Generator().manual_seed(1)
    log_p0 = -300.0 * torch.rand(200, dtype=F64, generator=g)  # hundreds of nats
    member = torch.ones(200, 2, dtype=F64)
    member[100:, 0] = 0.0
    weights, ess, tau = passive_pair_weights(log_p0, member, min_ess=1.0, max_ess=20.0)
    assert bool(torch.isfinite(weights).all())
    assert bool((ess >= 20.0 - 1e-9).all()) and bool((tau < 1).all()) and bool((tau > 0).all())
    # The largest such τ: a little more would break the bound.
    _, ess_up, _ = passive_pair_weights(log_p0 * (tau[0] + 2e-3) / tau[0], member[:, :1],
                                        min_ess=0.0)  # fmt: skip
    assert float(ess_up[0]) < 20.0
    # min_ess=0 never tempers; the untempered ESS then falls far below the cap.
    _, ess0, tau0 = passive_pair_weights(log_p0, member, min_ess=0.0)
    assert torch.equal(tau0, torch.ones(2, dtype=F64)) and bool((ess0 < 5).all())


def test_tempered_weights_match_their_formula_in_both_layouts():
    g = torch.Generator().manual_seed(2)
    log_p0 = -300.0 * torch.rand(120, dtype=F64, generator=g)
    hard = torch.zeros(120, 4, dtype=F64)
    hard[torch.arange(120), torch.randint(0, 4, (120,), generator=g)] = 1.0
    in_0 = hard[:, 0] > 0
    log_p0[in_0] = -torch.rand(int(in_0.sum()), dtype=F64, generator=g)  # spans 1 nat: no tempering
    dense_w, dense_ess, dense_tau = passive_pair_weights(log_p0, hard, min_ess=1.0, max_ess=8.0)
    sparse_w, sparse_ess, sparse_tau = passive_pair_weights(
        log_p0, hard.to_sparse(), min_ess=1.0, max_ess=8.0
    )
    assert bool((dense_tau < 1).any()) and bool((dense_tau == 1).any())  # both kinds present
    torch.testing.assert_close(sparse_tau, dense_tau, rtol=0, atol=0)
    torch.testing.assert_close(sparse_w.to_dense(), dense_w, rtol=1e-12, atol=0)
    torch.testing.assert_close(sparse_ess, dense_ess, rtol=1e-12, atol=0)
    # a_nk = r_nk p0_n^τ_k / max_n(r_nk p0_n^τ_k), and its ESS, computed directly
    log_a = hard.log() + dense_tau * log_p0[:, None]
    ref = (log_a - log_a.amax(0)).exp()
    torch.testing.assert_close(dense_w, ref, rtol=1e-12, atol=0)
    torch.testing.assert_close(dense_ess, ref.sum(0) ** 2 / (ref**2).sum(0), rtol=1e-12, atol=0)


@pytest.mark.parametrize("layout", ["dense", "sparse"])
@pytest.mark.parametrize("p0_dtype", [torch.float32, F64])
def test_passive_weights_of_mixed_dtypes_are_the_promoted_dtype_ones(layout, p0_dtype):
    """float32 with float64 computes in float64 (README "Dtypes"): the float64 result of the
    float32 tensor's values, tempered columns included."""
    g = torch.Generator().manual_seed(3)
    log_p0 = -300.0 * torch.rand(120, dtype=F64, generator=g)
    hard = torch.zeros(120, 4, dtype=F64)
    hard[torch.arange(120), torch.randint(0, 4, (120,), generator=g)] = 1.0
    member_dtype = torch.float32 if p0_dtype == F64 else F64
    log_p0, member = log_p0.to(p0_dtype), hard.to(member_dtype)
    arg = member.to_sparse() if layout == "sparse" else member
    weights, ess, tau = passive_pair_weights(log_p0, arg, min_ess=1.0, max_ess=8.0)
    ref_arg = member.double().to_sparse() if layout == "sparse" else member.double()
    ref = passive_pair_weights(log_p0.double(), ref_arg, min_ess=1.0, max_ess=8.0)
    assert bool((ref[2] < 1).any())  # tempered columns
    for got, expected in zip((weights, ess, tau), ref, strict=True):
        assert got.dtype == F64
        got = got.to_dense() if got.layout != torch.strided else got
        expected = expected.to_dense() if expected.layout != torch.strided else expected
        torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_passive_weights_reject_bad_input():
    with pytest.raises(ValueError, match="log_p0"):
        passive_pair_weights(torch.tensor([0.0, math.nan]), torch.ones(2, 1))
    with pytest.raises(ValueError, match="membership"):
        passive_pair_weights(torch.zeros(3), torch.ones(2, 1))
    with pytest.raises(ValueError, match="min_ess"):
        passive_pair_weights(torch.zeros(2), torch.ones(2, 1), min_ess=2.0)
    with pytest.raises(ValueError, match="estimator"):
        EIOCConfig(estimator="gmm")
    with pytest.raises(ValueError, match="needs passive dynamics"):
        EnsembleIOC(EIOCConfig(estimator="exact")).fit(
            Demonstrations(states=torch.randn(8, 5, 1, generator=gen))
        )


@pytest.fixture(scope="module")
def pendulum_train():
    params = PendulumParams()
    vi = value_iteration(
        params, ValueIterationConfig(n_theta=21, n_omega=21, progress=False), dtype=F64
    )
    train, _ = generate_demonstrations(
        params, vi, n_trajectories=25, horizon=30, n_train=20,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    return train, params


def _cfg(**kw):
    base = dict(state_trees=3, n_candidates=1, min_leaf=8, max_depth=2, em_iters=0, dtype="float64")
    base.update(kw)
    return EIOCConfig(**base)


def test_passive_weighted_tends_to_maxent_as_noise_grows(pendulum_train):
    train, params = pendulum_train
    maxent, _ = EnsembleIOC(_cfg()).fit(train)
    for scale, tol in ((1e4, 5e-3), (1e8, 5e-7)):
        dyn = pendulum_dynamics(params, sigma2=scale, floor=scale)
        pw, report = EnsembleIOC(_cfg(estimator="passive_weighted")).fit(train, dyn)
        assert report.estimator == "passive_weighted"
        a, b = pw.components, maxent.components
        torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=tol)
        torch.testing.assert_close(a.covariance(), b.covariance(), rtol=tol, atol=tol)
        torch.testing.assert_close(a.log_weights(), b.log_weights(), rtol=0, atol=tol)
    # ... and differs from it with a realistic Σ0 (saturated-torque pairs are discounted).
    pw, report = EnsembleIOC(_cfg()).fit(train, pendulum_dynamics(params, sigma2=0.1))
    assert report.estimator == "passive_weighted"
    assert float((pw.components.mean - maxent.components.mean).abs().max().detach()) > 0.05
    assert report.effective_sample_size is not None and report.passive_temperature is not None
    assert bool((report.effective_sample_size >= 8 - 1e-6).all())


@pytest.mark.parametrize("two_modes", [False, True])
def test_passive_weighted_initialisation_equals_per_leaf_brute_force(pendulum_train, two_modes):
    """Every leaf: moments of its pairs weighted by p0^τ, weight = its passive mass share."""
    train, params = pendulum_train
    dyn = pendulum_dynamics(params, sigma2=0.1)
    n_modes = 2 if two_modes else 1
    labels = torch.arange(train.n_trajectories) % 2 if two_modes else None
    cfg = _cfg(estimator="passive_weighted", n_modes=n_modes, reg=1e-3)
    ens, report = EnsembleIOC(cfg).fit(train, dyn, mode_labels=labels)
    comps = ens.components
    assert report.passive_temperature is not None and report.effective_sample_size is not None
    tau, ess = report.passive_temperature, report.effective_sample_size
    assert bool((tau < 1).any())  # the tempered path is exercised
    x, x_next = train.state_pairs()
    log_p0 = dyn.passive_log_prob(x, x_next)
    pair_mode = (
        (labels.repeat_interleave(train.horizon) if two_modes else torch.zeros(x.shape[0]))
        .long()
        .tolist()
    )
    leaf, mass, offset = {}, {}, 0
    for s, forest in enumerate(report.state_forests):
        idx = [i for i in range(x.shape[0]) if pair_mode[i] == s]
        leaves = (forest.train_leaves_ + forest.leaf_offsets + offset).tolist()
        for row, i in zip(leaves, idx, strict=True):
            for k in row:
                leaf.setdefault(k, []).append(i)
        offset += forest.total_leaves
    member = comps.member_index.tolist()
    total_pairs = x.shape[0] * cfg.state_trees
    for k, pairs in leaf.items():
        lp = log_p0[pairs]
        w = torch.exp(float(tau[k]) * (lp - lp.max()))
        mu = (w[:, None] * x_next[pairs]).sum(0) / w.sum()
        d = x_next[pairs] - mu
        cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w.sum()
        torch.testing.assert_close(comps.mean[k].detach(), mu, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(
            comps.covariance()[k].detach(), cov + 1e-3 * torch.eye(2, dtype=F64)
        )
        assert float(ess[k]) == pytest.approx(float(w.sum() ** 2 / (w * w).sum()), rel=1e-10)
        mass[k] = float(torch.logsumexp(lp, 0))  # untempered passive mass
    for k in leaf:
        share = [j for j in leaf if member[j] == member[k]]
        norm = torch.logsumexp(torch.tensor([mass[j] for j in share], dtype=F64), 0)
        within = math.exp(mass[k] - float(norm))
        n_mode = sum(1 for i in range(x.shape[0]) if pair_mode[i] == pair_mode[leaf[k][0]])
        expected = within * n_mode / total_pairs
        assert float(comps.log_weights()[k].detach().exp()) == pytest.approx(expected, rel=1e-10)


def test_entry_moments_equal_weighted_moments():
    from torch_eioc import weighted_moments
    from torch_eioc.learn import _entry_moments

    g = torch.Generator().manual_seed(2)
    data = torch.randn(30, 3, generator=g, dtype=F64) + 5.0
    rows = torch.randint(0, 30, (80,), generator=g)
    cols = torch.randint(0, 6, (80,), generator=g)
    cols[cols == 4] = 3  # component 4 stays empty
    values = torch.rand(80, generator=g, dtype=F64)
    dense = torch.zeros(30, 6, dtype=F64).index_put_((rows, cols), values, accumulate=True)
    for a, b in zip(
        _entry_moments(data, rows, cols, values, 6), weighted_moments(data, dense), strict=True
    ):
        torch.testing.assert_close(a, b)


def test_exact_mstep_is_monotone_per_member(pendulum_train):
    train, params = pendulum_train
    dyn = pendulum_dynamics(params, sigma2=0.3, floor=1e-3)
    x, x_next = train.state_pairs()
    pw, _ = EnsembleIOC(_cfg(estimator="passive_weighted")).fit(train, dyn)
    ex, report = EnsembleIOC(_cfg(estimator="exact", exact_steps=15)).fit(train, dyn)
    with torch.no_grad():
        before = transition_log_likelihood(pw, dyn, x, x_next, reduction="member").sum(0)
        after = transition_log_likelihood(ex, dyn, x, x_next, reduction="member").sum(0)
    assert bool((after >= before - 1e-8).all()) and float((after - before).max()) > 1.0
    assert report.log_likelihood[-1] > report.log_likelihood[0]
    torch.testing.assert_close(  # member weights are unchanged
        torch.stack([ex.components.log_weights()[ex.components.member_index == m].logsumexp(0)
                     for m in range(3)]),
        torch.stack([pw.components.log_weights()[pw.components.member_index == m].logsumexp(0)
                     for m in range(3)]),
    )  # fmt: skip


def _linear_gaussian_pairs(n, mu, lam, s0, a, seed):
    """Pairs drawn from eq. (7) itself: x ~ N(0, 1), x' ~ N(y, Z), Z = (1/s0 + Λ)^-1."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 1, 1, dtype=F64, generator=g)
    z = 1.0 / (1.0 / s0 + lam)
    y = z * (a * x / s0 + lam * mu)
    x_next = y + math.sqrt(z) * torch.randn(n, 1, 1, dtype=F64, generator=g)
    return Demonstrations(states=torch.cat([x, x_next], dim=1))  # (n, 2, 1)


def test_exact_estimator_recovers_a_known_cost_to_go():
    mu, lam, s0, a = 1.5, 4.0, 0.5, 0.8
    demos = _linear_gaussian_pairs(20_000, mu, lam, s0, a, seed=0)
    dyn = LinearDynamics(
        torch.tensor([[a]], dtype=F64), torch.ones(1, 1, dtype=F64), torch.eye(1, dtype=F64),
        noise_cov=torch.tensor([[s0]], dtype=F64),
    )  # fmt: skip
    one = dict(state_trees=1, max_depth=0, min_leaf=2, n_modes=1, em_iters=0, dtype="float64")

    def estimate(**kw):
        ens, _ = EnsembleIOC(EIOCConfig(**one, **kw)).fit(demos, dyn)
        comps = ens.components
        return float(comps.mean[0, 0].detach()), float(comps.precision()[0, 0, 0].detach())

    mu_ex, lam_ex = estimate(estimator="exact", exact_steps=100, reg=1e-9)
    # Sampling error of 20k pairs: about 0.01 on μ and 0.08 on Λ; 4 standard errors allowed.
    assert abs(mu_ex - mu) < 0.04 and abs(lam_ex - lam) < 0.35
    # MaxEnt fits the marginal of x' instead: mean E[y] = Z Λ μ = 1.0 (Z = 1/6), precision
    # 1 / (Z + (Z a / s0)²) = 4.2 (close to Λ here by coincidence).
    mu_me, lam_me = estimate(estimator="maxent", reg=1e-9)
    assert abs(mu_me - 1.0) < 0.02 and abs(lam_me - 4.2) < 0.3
    # The passive-weighted estimator is a reweighted MaxEnt fit: on data drawn from eq. (7)
    # the weights p0(x'|x) carry no information about μ, and it lands near MaxEnt (μ ≈ 0.97,
    # Λ ≈ 4.16 with this seed): its gain is on data the model does not explain (saturation).
    mu_pw, lam_pw = estimate(estimator="passive_weighted", reg=1e-9, passive_ess=0.0)
    assert abs(mu_pw - mu) > 0.4 and abs(mu_pw - mu_me) < 0.1 and abs(lam_pw - lam_me) < 0.3


def test_exact_mstep_optimum_is_stationary():
    mu, lam, s0, a = -0.5, 2.0, 1.0, 0.5
    demos = _linear_gaussian_pairs(500, mu, lam, s0, a, seed=1)
    dyn = LinearDynamics(
        torch.tensor([[a]], dtype=F64), torch.ones(1, 1, dtype=F64), torch.eye(1, dtype=F64),
        noise_cov=torch.tensor([[s0]], dtype=F64),
    )  # fmt: skip
    cfg = EIOCConfig(state_trees=1, max_depth=1, min_leaf=100, n_modes=1, em_iters=0,
                     dtype="float64", estimator="exact", exact_steps=200)  # fmt: skip
    ens, _ = EnsembleIOC(cfg).fit(demos, dyn)
    x, x_next = demos.state_pairs()
    loss = -transition_log_likelihood(ens, dyn, x, x_next).mean()
    grads = torch.autograd.grad(loss, [ens.components.mean, ens.components.raw_scale_tril])
    assert max(float(g.abs().max()) for g in grads) < 1e-5
