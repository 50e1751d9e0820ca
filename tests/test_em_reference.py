"""The chunked EM of ``EnsembleIOC`` against a slow, dense reference written from its definition.

The reference forms the full ``(P, K)`` responsibilities of eq. (12) with the public
``CostToGoEnsemble.responsibilities`` (clamped below ``e^-80``, as the algorithm specifies), the
M-step with ``weighted_moments`` / ``passive_pair_weights`` and the generalised-EM acceptance
member by member in a Python loop, with the members' exact log-likelihoods from
``transition_log_likelihood`` / ``maxent_log_likelihood`` (``reduction="member"``); a member
whose full step is rejected is halved only if its likelihood increases along the step at
``α = 0``, which the reference decides by a central finite difference of that likelihood. The
fitted learner works in row chunks over a padded slot layout, never forms those tensors and
takes the slope from the posteriors and the derivatives of the quadratic forms.
"""

from __future__ import annotations

import copy
import itertools
import math

import pytest
import torch

from torch_eioc import (
    CostToGoEnsemble,
    EIOCConfig,
    EnsembleIOC,
    QuadraticCostToGo,
    maxent_log_likelihood,
    transition_log_likelihood,
    weighted_moments,
)
from torch_eioc.cost import quadratic_form_weights
from torch_eioc.learn import (
    _dense_untempered,
    _dense_untempered_shifted,
    _EMState,
    _exp_flushed,
    _form_tangent,
    _SlotLayout,
    passive_pair_weights,
)
from torch_eioc.sim.pendulum import (
    PendulumParams,
    ValueIterationConfig,
    generate_demonstrations,
    pendulum_dynamics,
    value_iteration,
)

F64 = torch.float64


@pytest.fixture(scope="module")
def pendulum():
    params = PendulumParams()
    vi = value_iteration(
        params, ValueIterationConfig(n_theta=21, n_omega=21, progress=False), dtype=F64
    )
    gen = torch.Generator().manual_seed(3)
    train, _ = generate_demonstrations(
        params, vi, n_trajectories=13, horizon=30, n_train=12, generator=gen
    )
    return train, pendulum_dynamics(params)


def _member_ll(comps, within, dyn, x, x_next, pair_member):
    """(M,) exact log-likelihood of every member over its pairs (reference, dense)."""
    model = QuadraticCostToGo(
        comps.mean,
        comps.scale_tril(),
        log_weights=within.log(),
        mode_index=comps.mode_index,
        member_index=comps.member_index,
    )
    if dyn is None:
        per_pair = maxent_log_likelihood(model, x_next, reduction="member")  # (P, M)
    else:
        per_pair = transition_log_likelihood(model, dyn, x, x_next, reduction="member")
    return torch.where(pair_member, per_pair, torch.zeros_like(per_pair)).sum(0)


@torch.no_grad()
def _reference_em(init, x, x_next, dyn, pair_member, cfg, estimator):
    """Dense generalised EM of the module docs of ``torch_eioc.learn`` (no chunks, no layout)."""
    comps = init.components
    member, n_members = comps.member_index, comps.n_members
    weights = comps.log_weights().exp()
    member_total = torch.zeros(n_members, dtype=F64).index_add(0, member, weights)
    within = weights / member_total[member]
    mean, cov = comps.mean.detach().clone(), comps.covariance().detach().clone()
    count = pair_member.sum(0).to(F64)  # (M,)
    log_p0 = None if dyn is None else dyn.passive_log_prob(x, x_next)

    def build(m, c):
        return QuadraticCostToGo.from_moments(
            m, c, mode_index=comps.mode_index, member_index=member
        )

    current = build(mean, cov)
    ll = _member_ll(current, within, dyn, x, x_next, pair_member)
    history, backtracks = [float(ll.sum() / count.sum())], []
    gated = 0  # members whose full step was rejected and which were not halved
    ess = tau = None  # the last iteration's passive weights' (K,) statistics
    for _ in range(cfg.em_iters):
        model = QuadraticCostToGo(
            mean, current.scale_tril(), log_weights=within.log(), member_index=member
        )
        resp = CostToGoEnsemble(model).responsibilities(x_next, within="member")  # (P, K)
        resp = resp.clamp_min(math.exp(-80.0)) * pair_member[:, member]
        if estimator == "maxent":
            total, mean_new, cov_new = weighted_moments(x_next, resp)
            within_new = total / count[member]
        else:
            pair_w, ess, tau = passive_pair_weights(
                log_p0, resp, min_ess=cfg.passive_ess, max_ess=float(cfg.min_leaf)
            )
            _, mean_new, cov_new = weighted_moments(x_next, pair_w)
            log_mass = torch.logsumexp(resp.log() + log_p0[:, None], 0)  # (K,)
            within_new = torch.empty_like(log_mass)
            for m in range(n_members):
                ks = member == m
                share = (log_mass[ks] - torch.logsumexp(log_mass[ks], 0)).clamp_min(math.log(1e-30))
                within_new[ks] = share.exp()
        cov_new = cov_new + cfg.reg * torch.eye(x.shape[1], dtype=F64)
        halved = 0
        for m in range(n_members):  # every member on its own: accept or halve
            ks = member == m

            old = (mean, cov, within)
            new = (mean_new, cov_new, within_new)

            def trial(alpha, ks=ks, old=old, new=new):
                t_mean, t_cov, t_within = (a.clone() for a in old)
                for t, a, b in zip((t_mean, t_cov, t_within), old, new, strict=True):
                    t[ks] = a[ks] + alpha * (b[ks] - a[ks])
                t_ll = _member_ll(build(t_mean, t_cov), t_within, dyn, x, x_next, pair_member)
                return t_mean, t_cov, t_within, t_ll

            alpha = 1.0
            for attempt in range(cfg.max_backtracks + 1):
                t_mean, t_cov, t_within, t_ll = trial(alpha)
                if bool(t_ll[m] >= ll[m] - 1e-12 * max(abs(float(ll[m])), 1.0)):
                    mean, cov, within = t_mean, t_cov, t_within
                    ll[m] = t_ll[m]
                    break
                if attempt == 0 and cfg.max_backtracks > 0:
                    h = 1e-6  # d ll_m / dα at α = 0 by a central difference
                    slope = (trial(h)[3][m] - trial(-h)[3][m]) / (2 * h)
                    if bool(slope <= 0):
                        gated += 1
                        break  # no ascent along the step: keep the old parameters
                if attempt == 0:
                    halved += 1
                alpha *= 0.5
        current = build(mean, cov)
        backtracks.append(halved)
        history.append(float(ll.sum() / count.sum()))
    return mean, cov, within, history, backtracks, gated, ess, tau


@pytest.mark.parametrize(
    ("estimator", "with_dynamics", "two_modes"),
    [
        ("maxent", False, False),
        ("maxent", True, False),
        ("passive_weighted", True, False),
        ("passive_weighted", True, True),
    ],
)
def test_chunked_em_equals_dense_reference(
    pendulum, estimator, with_dynamics, two_modes, monkeypatch
):
    """The reference re-evaluates every member in every iteration; the learner freezes the
    members that kept their parameters (it evaluates only the others): the same fit."""
    train, dyn = pendulum
    dyn = dyn if with_dynamics else None
    base = dict(
        state_trees=4,
        n_candidates=2,
        min_leaf=5,
        max_depth=3,
        dtype="float64",
        tol=0.0,
        estimator=estimator,
        n_modes=2 if two_modes else 1,
    )
    labels = (torch.arange(train.n_trajectories) % 2) if two_modes else None
    cfg = EIOCConfig(**base, em_iters=4)  # type: ignore[arg-type]
    init, _ = EnsembleIOC(EIOCConfig(**{**base, "em_iters": 0})).fit(  # type: ignore[arg-type]
        train, dyn, mode_labels=labels
    )
    evaluated: list[tuple[int, list[int]]] = []  # (members the layout holds, members evaluated)
    member_sums = _EMState.member_sums

    def spy(self, forms, log_within, ids, *args, **kwargs):
        evaluated.append((self.layout.n_members, self.layout.members[ids].tolist()))
        return member_sums(self, forms, log_within, ids, *args, **kwargs)

    monkeypatch.setattr(_EMState, "member_sums", spy)
    fitted, report = EnsembleIOC(cfg).fit(train, dyn, mode_labels=labels)

    x, x_next = train.state_pairs()
    x, x_next = x.to(F64), x_next.to(F64)
    pair_mode = (
        torch.nn.functional.one_hot(labels, 2).bool().repeat_interleave(train.horizon, 0)
        if two_modes
        else torch.ones(x.shape[0], 1, dtype=torch.bool)
    )
    pair_member = pair_mode[:, init.components.member_index.unique() // cfg.state_trees]
    mean, cov, within, history, backtracks, gated, ess, tau = _reference_em(
        init, x, x_next, dyn, pair_member, cfg, estimator
    )
    comps = fitted.components
    assert report.backtracks == backtracks
    if estimator != "maxent":  # a frozen member keeps the statistics of its last proposal
        torch.testing.assert_close(report.effective_sample_size, ess, rtol=1e-8, atol=1e-9)
        torch.testing.assert_close(report.passive_temperature, tau, rtol=1e-8, atol=1e-9)
    assert report.log_likelihood == pytest.approx(history, rel=1e-10, abs=1e-10)
    torch.testing.assert_close(comps.mean, mean, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(comps.covariance(), cov, rtol=1e-8, atol=1e-9)
    member = comps.member_index
    log_w = comps.log_weights()
    fitted_within = (log_w - torch.logsumexp(log_w, 0)).exp()
    totals = torch.zeros(comps.n_members, dtype=F64).index_add(0, member, fitted_within)
    torch.testing.assert_close(fitted_within / totals[member], within, rtol=1e-8, atol=1e-12)
    # the full evaluations (the initial one and every iteration's first, none once every
    # member is frozen): the members still active, never one that was frozen
    full = [ids for held, ids in evaluated if len(ids) == held]
    assert 2 <= len(full) <= 1 + cfg.em_iters
    for before, after in itertools.pairwise(full):
        assert set(after) <= set(before)
    for i, (_, ids) in enumerate(evaluated):
        later = [m for _, idx in evaluated[i + 1 :] for m in idx]
        assert all(m in full[0] for m in ids) and set(later) <= set(full[0])
    if estimator == "passive_weighted":
        assert sum(backtracks) > 0 and gated > 0  # both paths after a rejection are exercised
        assert len(full[-1]) < len(full[0])  # some members were frozen and not re-evaluated


def test_form_tangent_equals_finite_differences_of_the_forms():
    gen = torch.Generator().manual_seed(4)
    k, d = 5, 3
    mean = torch.randn(k, d, generator=gen, dtype=F64)
    a = torch.randn(k, d, d, generator=gen, dtype=F64)
    cov = a @ a.mT + 0.5 * torch.eye(d, dtype=F64)
    d_mean = torch.randn(k, d, generator=gen, dtype=F64)
    b = torch.randn(k, d, d, generator=gen, dtype=F64)
    d_cov = b + b.mT
    centre = torch.randn(d, generator=gen, dtype=F64)

    def form(t):
        m, c = mean + t * d_mean, cov + t * d_cov
        chol = torch.linalg.cholesky(c)
        log_det = 2 * torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)
        return quadratic_form_weights(m, chol, scale=-0.5, offset=0.25 * log_det, centre=centre)

    h = 1e-6
    (_, w_hi, b_hi), (_, w_lo, b_lo) = form(h), form(-h)
    prec = torch.cholesky_inverse(torch.linalg.cholesky(cov))
    d_w, d_b = _form_tangent(mean, prec, d_mean, d_cov, centre, -0.5, 0.25)
    torch.testing.assert_close(d_w, (w_hi - w_lo) / (2 * h), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(d_b, (b_hi - b_lo) / (2 * h), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize(
    ("with_dynamics", "two_modes"), [(False, False), (True, False), (True, True)]
)
def test_member_slopes_equal_finite_differences_of_the_dense_likelihood(
    pendulum, with_dynamics, two_modes, dtype
):
    """Float64: the slopes to 1e-5; float32 (the fit's working dtype: responsibilities in
    float32, copied into the float64 sums; the single-pass shift bound) to 2e-4."""
    train, dyn = pendulum
    dyn = dyn if with_dynamics else None
    dyn_work = None if dyn is None else copy.deepcopy(dyn).to(dtype=dtype)
    cfg = EIOCConfig(state_trees=3, n_candidates=2, min_leaf=8, max_depth=2, em_iters=0)
    init, _ = EnsembleIOC(cfg).fit(train, dyn)
    comps = init.components
    member, n_members = comps.member_index, comps.n_members
    x, x_next = (t.to(F64) for t in train.state_pairs())
    pair_member = torch.ones(x.shape[0], n_members, dtype=torch.bool)
    if two_modes:
        pair_member[: x.shape[0] // 2, 0] = False
        pair_member[x.shape[0] // 3 :, 2] = False
    em = _EMState(x.to(dtype), x_next.to(dtype), pair_member, dyn_work)
    em.layout = _SlotLayout(member, n_members)
    gen = torch.Generator().manual_seed(5)
    mean, chol = comps.mean.detach(), comps.scale_tril().detach()
    cov = chol @ chol.mT
    d_mean = 0.1 * torch.randn(mean.shape, generator=gen, dtype=F64)
    b = 0.05 * torch.randn(cov.shape, generator=gen, dtype=F64)
    d_cov = b + b.mT
    log_w = comps.log_weights().detach()
    within = (log_w - torch.logsumexp(log_w, 0)).exp()
    within = within / torch.zeros(n_members, dtype=F64).index_add(0, member, within)[member]
    d_within = 0.3 * within * torch.randn(within.shape, generator=gen, dtype=F64)
    # an EM step keeps the weights normalised within every member (the dense likelihood
    # renormalises them): the direction sums to zero over each member
    d_within -= within * torch.zeros(n_members, dtype=F64).index_add(0, member, d_within)[member]
    ids = torch.tensor([2, 0]) if n_members > 2 else torch.arange(n_members)
    forms = em.forms(mean.to(dtype), chol.to(dtype))
    resp = em.x.new_empty(x.shape[0], em.layout.width * n_members)
    shift = None if dyn_work is None else em.x.new_empty(resp.shape[1])
    em.member_sums(forms, within.log().to(dtype), torch.arange(n_members), resp, shift)
    if dyn_work is not None and shift is not None:  # bounds of max_n log r_nk + log p0_n
        # (at most log L above)
        top = (resp.log() + dyn_work.passive_log_prob(em.x, em.x_next)[:, None]).amax(0)
        top, bound = top.to(F64), shift.to(F64)
        valid = (em.layout.table < member.numel()).reshape(-1)
        # float32: a few roundings of log r + log p0 (measured: 1 ulp below)
        tol = 1e-9 if dtype == F64 else 8 * torch.finfo(dtype).eps * (1.0 + top.abs())[valid]
        assert bool((bound[valid] >= top[valid] - tol).all())
        assert bool((bound[valid] <= top[valid] + math.log(em.layout.width) + tol).all())
    slopes = em.member_slopes(
        forms,
        within.log().to(dtype),
        resp,
        em.tangents(*(t.to(dtype) for t in (mean, chol, d_mean, d_cov))),
        (d_within / within).to(dtype),
        ids,
    )
    assert slopes.dtype == F64

    def ll(t):
        model = QuadraticCostToGo.from_moments(
            mean + t * d_mean, cov + t * d_cov, member_index=member
        )
        return _member_ll(model, within + t * d_within, dyn, x, x_next, pair_member)

    h = 1e-6
    expected = ((ll(h) - ll(-h)) / (2 * h))[ids]
    # float32: measured 1.2e-5 relative
    torch.testing.assert_close(slopes, expected, rtol=1e-5 if dtype == F64 else 2e-4, atol=1e-5)
    assert bool((expected.abs() > 1e-2).all())  # a non-trivial comparison


def test_slot_layout_places_every_component_once_in_its_member():
    member = torch.tensor([2, 0, 0, 1, 2, 2, 0, 1, 2])
    layout = _SlotLayout(member, 4)
    k = member.numel()
    table = layout.table  # (L, M)
    assert table.shape == (4, 4)
    seen = sorted(int(c) for c in table.flatten() if c < k)
    assert seen == list(range(k))
    for (slot, m), comp in zip(
        torch.cartesian_prod(torch.arange(4), torch.arange(4)).tolist(),
        table.flatten().tolist(),
        strict=True,
    ):
        if comp < k:
            assert int(member[comp]) == m
            assert int(layout.position[comp]) == slot * 4 + m
    values = torch.arange(k, dtype=F64) * 10
    padded = layout.padded(values, -1.0)
    expected = torch.tensor([float(values[c]) if c < k else -1.0 for c in table.flatten()])
    torch.testing.assert_close(padded, expected.to(F64))
    ids = torch.tensor([2, 3])
    sub = layout.padded(values, -1.0, ids).reshape(4, 2)
    torch.testing.assert_close(sub, padded.reshape(4, 4)[:, ids])


def test_slot_layout_subset_holds_the_members_in_order():
    """The layout of some members: their columns, in order, and positions into them."""
    member = torch.tensor([2, 0, 0, 1, 2, 2, 0, 1, 2, 3])
    layout = _SlotLayout(member, 4)
    members = torch.tensor([0, 2, 3])
    sub = layout.subset(members)
    assert sub.n_members == 3 and sub.width == layout.width and sub.n_comp == layout.n_comp
    assert sub.members.tolist() == [0, 2, 3]
    flat = sub.table.reshape(-1).tolist()
    for comp in range(member.numel()):
        if int(member[comp]) in (0, 2, 3):
            # exactly one slot holds it, in the column of its member
            assert flat.count(comp) == 1
            where = int(sub.position[comp])
            assert flat[where] == comp
            assert where % 3 == [0, 2, 3].index(int(member[comp]))
        else:
            assert comp not in flat and int(sub.position[comp]) == 0
    values = torch.arange(member.numel(), dtype=F64)
    torch.testing.assert_close(
        sub.padded(values, -1.0), layout.padded(values, -1.0, members), rtol=0, atol=0
    )
    # a subset of a subset: columns are numbered within the layout it is taken from
    subsub = sub.subset(torch.tensor([1, 2]))
    assert subsub.members.tolist() == [2, 3]
    torch.testing.assert_close(subsub.table, layout.table[:, [2, 3]], rtol=0, atol=0)


@pytest.mark.parametrize("base2", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_exp_flushed_is_exp_down_to_the_smallest_normal(dtype, base2):
    tiny = torch.finfo(dtype).tiny
    log_tiny = math.log2(tiny) if base2 else math.log(tiny)
    x = torch.cat(
        [
            torch.linspace(-2000.0, 5.0, 4001, dtype=dtype),
            torch.tensor([-math.inf, log_tiny + 0.4, log_tiny + 0.6], dtype=dtype),
        ]
    )
    out = _exp_flushed(x.clone(), base2=base2)
    if base2:  # reference in float64: 2^x = 2^floor(x) e^(frac(x) ln 2), exact scaling
        wide = x.to(F64).clamp_min(-1e4)  # (-inf: 2^-10000 = 0)
        whole = wide.floor()
        ref = torch.ldexp(torch.exp((wide - whole) * math.log(2.0)), whole.long())
    else:
        ref = torch.exp(x.to(F64))
    big = ref >= 2.1 * tiny
    assert bool(((out.to(F64) - ref)[~big].abs() <= 2 * tiny).all())  # flushed: within 2 tiny
    torch.testing.assert_close(
        out[big].to(F64), ref[big], rtol=4 * torch.finfo(dtype).eps, atol=0.0
    )
    assert bool((out[x < log_tiny] == 0).all())


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_tempering_finds_the_largest_grid_temperature_by_brute_force(dtype):
    """τ_k is the largest multiple of 2^-12 whose ESS of r p0^τ meets the target (a scan)."""
    gen = torch.Generator().manual_seed(8)
    log_p0 = -200.0 * torch.rand(300, generator=gen, dtype=F64)
    r = (torch.rand(300, 6, generator=gen, dtype=F64) ** 4).clamp_min(math.exp(-80.0))
    log_p0[:10] = -1.0
    r[10:, 5] = 0.0  # a component on pairs of equal p0: never tempered
    min_ess, max_ess = 0.5, 40.0
    _, ess, tau = passive_pair_weights(
        log_p0.to(dtype), r.to(dtype), min_ess=min_ess, max_ess=max_ess
    )
    grid = torch.arange(4097, dtype=F64) / 4096  # (G,)
    log_a = r.log().T[:, None, :] + grid[None, :, None] * log_p0[None, None, :]  # (K, G, P)
    a = (log_a - log_a.amax(-1, keepdim=True)).exp()
    scan = a.sum(-1) ** 2 / a.square().sum(-1)  # (K, G) ESS at every grid temperature
    ess0 = r.sum(0) ** 2 / r.square().sum(0)
    target = (min_ess * ess0).clamp_max(max_ess)
    tempered = scan[:, -1] < target
    assert 0 < int(tempered.sum()) < 6  # both kinds of column
    assert bool((tau[~tempered] == 1).all())
    # a tempered τ is a grid point that meets the target, the next one does not (bisection
    # to 2^-12 from below), and the reported ESS is the scan's there
    index = (tau.to(F64) * 4096).round().long()
    torch.testing.assert_close(tau.to(F64), index.to(F64) / 4096, rtol=0.0, atol=1e-9)
    cols = tempered.nonzero().squeeze(-1)
    at, after = scan[cols, index[cols]], scan[cols, index[cols] + 1]
    slack = 1e-4 if dtype == torch.float32 else 1e-9  # float32 ESS near the crossing
    assert bool((at >= target[cols] * (1 - slack)).all())
    assert bool((after < target[cols] * (1 + slack)).all())
    # measured 7e-8 (float32) and 5e-16 (float64); one grid step moves the ESS by ~0.7 %
    ess_rtol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(ess.to(F64)[cols], at, rtol=ess_rtol, atol=0.0)


@pytest.mark.parametrize(
    ("estimator", "with_dynamics"),
    [("maxent", False), ("maxent", True), ("passive_weighted", True)],
)
def test_float32_chunked_likelihood_equals_dense_float64_likelihood(
    pendulum, estimator, with_dynamics
):
    """The float32 fit (base-2 log-sum-exps in chunks) reports the dense float64 likelihood."""
    train, dyn = pendulum
    dyn = dyn if with_dynamics else None
    cfg = EIOCConfig(
        state_trees=4, n_candidates=2, min_leaf=5, max_depth=3, dtype="float32", tol=0.0,
        em_iters=3, estimator=estimator,
    )  # fmt: skip
    fitted, report = EnsembleIOC(cfg).fit(train, dyn)
    comps = fitted.components.double()
    member = comps.member_index
    weights = comps.log_weights().detach().exp()
    within = weights / torch.zeros(comps.n_members, dtype=F64).index_add(0, member, weights)[member]
    x, x_next = (t.to(F64) for t in train.state_pairs())
    pair_member = torch.ones(x.shape[0], comps.n_members, dtype=torch.bool)
    with torch.no_grad():
        dense = _member_ll(comps, within, dyn, x, x_next, pair_member).sum() / pair_member.sum()
    # float32 rounding of the per-pair terms (the passive part is ~ -350 nats per pair)
    assert report.log_likelihood[-1] == pytest.approx(float(dense), rel=1e-6, abs=1e-6)


def test_weighted_moments_unchecked_equals_checked():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(50, 3, generator=gen, dtype=F64)
    w = torch.rand(50, 4, generator=gen, dtype=F64)
    for a, b in zip(weighted_moments(x, w), weighted_moments(x, w, check=False), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # and the checked path, with its brute-force meaning
    _, mean, cov = weighted_moments(x, w)
    for k in range(4):
        wk = w[:, k]
        mu = (wk[:, None] * x).sum(0) / wk.sum()
        c = ((x - mu).T * wk) @ (x - mu) / wk.sum()
        torch.testing.assert_close(mean[k], mu)
        torch.testing.assert_close(cov[k], c)
    with pytest.raises(ValueError, match="non-negative"):
        weighted_moments(x, -w)


def test_single_mode_one_hot_needs_no_sort(pendulum):
    """The one-mode leaf memberships come out in coalesced order, so the fit skips the sort."""
    train, _ = pendulum
    cfg = EIOCConfig(state_trees=3, n_candidates=2, min_leaf=8, max_depth=2, em_iters=0)
    _, report = EnsembleIOC(cfg).fit(train)
    forest = report.state_forests[0]
    leaves = forest.train_leaves_ + forest.leaf_offsets  # (P, M)
    rows = torch.arange(leaves.shape[0])[:, None].expand_as(leaves).reshape(-1)
    linear = rows * forest.total_leaves + leaves.reshape(-1)
    assert bool((linear[1:] > linear[:-1]).all())


def test_dense_passive_weights_chunked_path_equals_autograd_path():
    """The chunked two-pass dense weights equal the autograd-capable in-memory path."""
    gen = torch.Generator().manual_seed(1)
    log_p0 = -300.0 * torch.rand(400, generator=gen, dtype=F64)  # spans hundreds of nats
    r = torch.rand(400, 7, generator=gen, dtype=F64) ** 8
    r[:, 3] = 0.0  # an empty column
    fast = passive_pair_weights(log_p0, r, min_ess=1.0, max_ess=20.0)
    slow = passive_pair_weights(log_p0, r.clone().requires_grad_(), min_ess=1.0, max_ess=20.0)
    assert bool((fast[2] < 1).any())  # some column is tempered
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b.detach(), rtol=1e-12, atol=1e-300)


def test_shifted_passive_weights_equal_the_two_pass_weights_up_to_scale():
    """One pass from shifts above the column maxima: the same weights up to a per-column scale."""
    gen = torch.Generator().manual_seed(6)
    log_p0 = -300.0 * torch.rand(500, generator=gen, dtype=F64)
    r = (torch.rand(500, 9, generator=gen, dtype=F64) ** 6).clamp_min(math.exp(-80.0))
    r[:40, 2] = 0.0  # pairs outside a component's mode
    values, ess, ess0, top, first = _dense_untempered(log_p0, r)
    values = values.clone()
    shift = top + 2.0 * torch.rand(9, generator=gen, dtype=F64)  # log r + log p0 <= shift
    out = torch.empty_like(r)
    s_values, s_ess, s_ess0, s_top, s_first = _dense_untempered_shifted(log_p0, r, shift, out)
    torch.testing.assert_close(s_values, values * torch.exp(top - shift), rtol=1e-12, atol=1e-300)
    torch.testing.assert_close(s_ess, ess, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(s_ess0, ess0, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(s_top + s_first.log(), top + first.log(), rtol=1e-12, atol=1e-12)
