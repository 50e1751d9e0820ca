from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import call_with_params, random_components, random_ensemble
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.mixture import GaussianMixture

from torch_eioc import CostToGoEnsemble, QuadraticCostToGo

BATCH_SHAPES = [(), (1,), (3, 4)]


def _sklearn_gmm(comps: QuadraticCostToGo) -> GaussianMixture:
    k = comps.mean.shape[0]
    gmm = GaussianMixture(n_components=k, covariance_type="full")
    cov = comps.covariance().detach().numpy()
    gmm.weights_ = comps.log_weights().exp().detach().numpy()
    gmm.means_ = comps.mean.detach().numpy()
    gmm.covariances_ = cov
    gmm.precisions_cholesky_ = np.linalg.cholesky(np.linalg.inv(cov))
    return gmm


@pytest.mark.parametrize("seed", range(5))
def test_single_member_is_sklearn_gmm(seed):
    gen = torch.Generator().manual_seed(seed)
    ens = random_ensemble(4, 3, gen)
    x = 3 * torch.randn(100, 3, generator=gen, dtype=torch.float64)
    ref = _sklearn_gmm(ens.components).score_samples(x.numpy())
    np.testing.assert_allclose((-ens.cost(x)).detach().numpy(), ref, rtol=0, atol=1e-10)


def test_mode_costs_are_within_mode_mixtures(gen):
    ens = random_ensemble(6, 2, gen, n_modes=2, n_members=3)
    x = torch.randn(20, 2, generator=gen, dtype=torch.float64)
    comps = ens.components
    for s in range(2):
        sel = comps.mode_index == s
        sub = QuadraticCostToGo(
            comps.mean[sel].detach(),
            comps.scale_tril()[sel].detach(),
            log_weights=comps.log_weights()[sel].detach(),
        )
        ref = _sklearn_gmm(sub).score_samples(x.numpy())
        np.testing.assert_allclose(-ens.mode_costs(x)[:, s].detach().numpy(), ref, atol=1e-10)


def test_responsibilities_normalised_per_group(gen):
    ens = random_ensemble(9, 2, gen, n_modes=3, n_members=3)
    x = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    for within, index in (
        ("member", ens.components.member_index),
        ("mode", ens.components.mode_index),
    ):
        resp = ens.responsibilities(x, within=within)
        sums = torch.zeros(5, 3, dtype=torch.float64).index_add(-1, index, resp)
        torch.testing.assert_close(sums, torch.ones(5, 3, dtype=torch.float64))
    resp = ens.responsibilities(x)
    # brute force: softmax of log w - J
    ref = torch.softmax(ens.components.log_weights() - ens.component_costs(x), -1)
    torch.testing.assert_close(resp, ref)


def test_member_responsibilities_brute_force(gen):
    ens = random_ensemble(6, 2, gen, n_members=2)
    x = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    comps = ens.components
    resp = ens.responsibilities(x, within="member")
    for m in range(2):
        sel = comps.member_index == m
        logits = comps.log_weights()[sel] - comps(x)[:, sel]
        torch.testing.assert_close(resp[:, sel], torch.softmax(logits, -1))


def test_grad_equals_autograd(gen):
    ens = random_ensemble(7, 3, gen, n_modes=2)
    x = torch.randn(6, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    (auto,) = torch.autograd.grad(ens.cost(x).sum(), x)
    torch.testing.assert_close(ens.grad(x), auto)
    mode_grad = ens.mode_grad(x)
    for s in range(2):
        (auto_s,) = torch.autograd.grad(ens.mode_costs(x)[:, s].sum(), x)
        torch.testing.assert_close(mode_grad[:, s], auto_s)


@pytest.mark.parametrize("method", ["cost", "mode_costs", "responsibilities", "grad"])
def test_gradcheck_wrt_inputs_and_raw_params(method, gen):
    ens = random_ensemble(4, 2, gen, n_modes=2, n_members=2)

    def fn(x, mean, raw, logits):
        params = {
            "components.mean": mean,
            "components.raw_scale_tril": raw,
            "components.weight_logits": logits,
        }
        return call_with_params(ens, method, params, x)

    x = torch.randn(3, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    params = [
        p.detach().clone().requires_grad_(True)
        for p in (ens.components.mean, ens.components.raw_scale_tril, ens.components.weight_logits)
    ]
    assert torch.autograd.gradcheck(fn, (x, *params))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_batched_equals_looped(shape, gen):
    ens = random_ensemble(6, 2, gen, n_modes=2, n_members=3)
    x = torch.randn(*shape, 2, generator=gen, dtype=torch.float64)
    flat = x.reshape(-1, 2)
    for method, tail in (
        ("cost", ()),
        ("mode_costs", (2,)),
        ("responsibilities", (6,)),
        ("grad", (2,)),
        ("mode_grad", (2, 2)),
    ):
        out = getattr(ens, method)(x)
        assert out.shape == (*shape, *tail)
        looped = torch.stack([getattr(ens, method)(flat[i]) for i in range(flat.shape[0])])
        torch.testing.assert_close(out, looped.reshape((*shape, *tail)), rtol=0, atol=1e-12)


@given(seed=st.integers(0, 2**31 - 1), k=st.integers(2, 8))
@settings(max_examples=25, deadline=None)
def test_permuting_components_leaves_costs_unchanged(seed, k):
    gen = torch.Generator().manual_seed(seed)
    comps = random_components(k, 2, gen, n_modes=2 if k > 1 else 1, n_members=2)
    perm = torch.randperm(k, generator=gen)
    permuted = QuadraticCostToGo(
        comps.mean[perm].detach(),
        comps.scale_tril()[perm].detach(),
        log_weights=comps.log_weights()[perm].detach(),
        mode_index=comps.mode_index[perm],
        member_index=comps.member_index[perm],
    )
    a, b = CostToGoEnsemble(comps), CostToGoEnsemble(permuted)
    x = torch.randn(10, 2, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(a.cost(x), b.cost(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(a.mode_costs(x), b.mode_costs(x), rtol=0, atol=1e-12)
    torch.testing.assert_close(a.responsibilities(x)[:, perm], b.responsibilities(x))


def test_unknown_grouping_rejected(gen):
    ens = random_ensemble(2, 2, gen)
    with pytest.raises(ValueError, match="within must be one of"):
        ens.responsibilities(torch.zeros(2, dtype=torch.float64), within="tree")
    with pytest.raises(TypeError, match="components must be a QuadraticCostToGo"):
        CostToGoEnsemble(torch.nn.Linear(2, 2))  # type: ignore[arg-type]


def test_segment_logsumexp_and_fast_logsumexp_match_torch(gen):
    from torch_eioc._validation import logsumexp, segment_logsumexp

    v = 30 * torch.randn(7, 11, generator=gen, dtype=torch.float64)
    v[0, 3] = float("-inf")
    v[1] = float("-inf")
    torch.testing.assert_close(logsumexp(v, -1), torch.logsumexp(v, -1), rtol=0, atol=1e-12)
    index = torch.tensor([2, 0, 0, 1, 2, 2, 0, 1, 1, 0, 2])
    out = segment_logsumexp(v, index, 3)
    for g in range(3):
        torch.testing.assert_close(out[:, g], torch.logsumexp(v[:, index == g], -1))
    index.copy_(torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2]))  # in place: cache must refresh
    out = segment_logsumexp(v, index, 3)
    torch.testing.assert_close(out[:, 0], torch.logsumexp(v[:, :4], -1))
    sorted_index = torch.arange(12) // 4  # contiguous groups of one size: the view path
    w = 30 * torch.randn(5, 12, generator=gen, dtype=torch.float64)
    w_copy = w.clone()
    out = segment_logsumexp(w, sorted_index, 3)
    torch.testing.assert_close(out, torch.logsumexp(w.view(5, 3, 4), -1))
    assert torch.equal(w, w_copy)  # the caller's tensor is never overwritten
    out = segment_logsumexp(v, index, 3)  # padded groups (4, 4, 3) gathered and filled in place
    torch.testing.assert_close(out[:, 2], torch.logsumexp(v[:, 8:], -1))
    x = v[2:].clone().requires_grad_(True)
    (g_seg,) = torch.autograd.grad(segment_logsumexp(x, index, 3).sum(), x)
    ref = torch.stack([torch.logsumexp(x[:, index == g], -1) for g in range(3)], -1)
    (g_seg_ref,) = torch.autograd.grad(ref.sum(), x)
    torch.testing.assert_close(g_seg, g_seg_ref)
    (g_fast,) = torch.autograd.grad(logsumexp(x, -1).sum(), x)
    (g_ref,) = torch.autograd.grad(torch.logsumexp(x, -1).sum(), x)
    torch.testing.assert_close(g_fast, g_ref)
