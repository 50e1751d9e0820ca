from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from conftest import random_components, random_spd
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_eioc import CostToGoEnsemble, QuadraticCostToGo, weighted_moments

BATCH_SHAPES = [(), (1,), (3, 4)]


def test_cost_matches_gaussian_log_density(gen):
    comps = random_components(5, 3, gen)
    x = torch.randn(7, 3, generator=gen, dtype=torch.float64)
    cov = comps.covariance()
    ref = torch.stack(
        [
            -torch.distributions.MultivariateNormal(comps.mean[k], cov[k]).log_prob(x)
            for k in range(5)
        ],
        -1,
    )
    torch.testing.assert_close(comps(x), ref, rtol=0, atol=1e-12)


def test_from_moments_reproduces_moments(gen):
    mean = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    cov = random_spd(4, 3, gen)
    comps = QuadraticCostToGo.from_moments(mean, cov, reg=0.25)
    torch.testing.assert_close(comps.mean.detach(), mean, rtol=0, atol=0)
    torch.testing.assert_close(
        comps.covariance().detach(), cov + 0.25 * torch.eye(3, dtype=cov.dtype), rtol=0, atol=1e-12
    )
    torch.testing.assert_close(
        comps.precision().detach(), torch.linalg.inv(cov + 0.25 * torch.eye(3, dtype=cov.dtype))
    )


def test_weighted_moments_match_numpy(gen):
    x = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    w = torch.rand(50, 4, generator=gen, dtype=torch.float64)
    total, mean, cov = weighted_moments(x, w)
    for k in range(4):
        wk = w[:, k].numpy()
        assert total[k].item() == pytest.approx(wk.sum(), rel=1e-12)
        np.testing.assert_allclose(mean[k].numpy(), np.average(x.numpy(), 0, wk), atol=1e-12)
        np.testing.assert_allclose(
            cov[k].numpy(), np.cov(x.numpy().T, aweights=wk, bias=True), atol=1e-12
        )


def test_weighted_moments_empty_group_offset_data_and_bad_input(gen):
    # far from the origin: the centring keeps the one-pass moments exact to float64 rounding
    x = 1e6 + torch.randn(30, 2, generator=gen, dtype=torch.float64)
    w = torch.zeros(30, 2, dtype=torch.float64)
    w[:, 0] = 1.0
    total, mean, cov = weighted_moments(x, w)
    assert total[1] == 0 and torch.all(mean[1] == 0) and torch.all(cov[1] == 0)
    torch.testing.assert_close(mean[0], x.mean(0), rtol=0, atol=1e-8)
    torch.testing.assert_close(cov[0], torch.cov(x.T, correction=0), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match=r"weight must be non-negative"):
        weighted_moments(x, -w)
    with pytest.raises(ValueError, match=r"x must be \(N, D\) and weight \(N, K\)"):
        weighted_moments(x, w[:5])


def test_blocks_give_block_diagonal_precision(gen):
    comps = random_components(3, 5, gen, blocks=(2, 3))
    prec = comps.precision().detach()
    assert torch.all(prec[:, :2, 2:] == 0) and torch.all(prec[:, 2:, :2] == 0)
    # Gradient steps keep the structure: the mask is applied in scale_tril.
    with torch.no_grad():
        comps.raw_scale_tril.add_(
            torch.randn(comps.raw_scale_tril.shape, generator=gen, dtype=torch.float64)
        )
    cov = comps.covariance().detach()
    assert torch.all(cov[:, :2, 2:] == 0)


def test_blocks_fit_is_block_diagonal_mle(gen):
    x = torch.randn(200, 4, generator=gen, dtype=torch.float64) @ random_spd(1, 4, gen)[0]
    _, mean, cov = weighted_moments(x, torch.ones(200, 1, dtype=torch.float64))
    comps = QuadraticCostToGo.from_moments(mean, cov, blocks=(1, 3))
    expected = cov.clone()
    expected[:, :1, 1:] = 0
    expected[:, 1:, :1] = 0
    torch.testing.assert_close(comps.covariance().detach(), expected)


def test_grad_closed_form_equals_autograd(gen):
    comps = random_components(6, 3, gen)
    x = torch.randn(4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    analytic = comps.grad(x)
    for k in range(6):
        (auto,) = torch.autograd.grad(comps(x)[:, k].sum(), x, retain_graph=True)
        torch.testing.assert_close(analytic[:, k], auto)


def test_gradcheck_forward_wrt_input_and_raw_params(gen):
    comps = random_components(3, 2, gen, n_modes=1)
    x = torch.randn(4, 2, generator=gen, dtype=torch.float64, requires_grad=True)

    def fn(x, mean, raw, logits):
        return torch.func.functional_call(
            comps, {"mean": mean, "raw_scale_tril": raw, "weight_logits": logits}, (x,)
        )

    params = [p.detach().clone().requires_grad_(True) for p in (comps.mean, comps.raw_scale_tril)]
    logits = comps.weight_logits.detach().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(fn, (x, *params, logits))


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_batched_equals_looped(shape, gen):
    comps = random_components(4, 3, gen)
    x = torch.randn(*shape, 3, generator=gen, dtype=torch.float64)
    out = comps(x)
    assert out.shape == (*shape, 4)
    flat = x.reshape(-1, 3)
    looped = torch.stack([comps(flat[i]) for i in range(flat.shape[0])]).reshape(*shape, 4)
    torch.testing.assert_close(out, looped, rtol=0, atol=1e-12)
    g = comps.grad(x)
    assert g.shape == (*shape, 4, 3)


def test_state_dict_round_trip_bit_exact(gen):
    comps = random_components(5, 3, gen, n_modes=2, n_members=3, blocks=(1, 2))
    buf = io.BytesIO()
    torch.save(comps.state_dict(), buf)
    buf.seek(0)
    fresh = random_components(
        5, 3, torch.Generator().manual_seed(9), n_modes=2, n_members=3, blocks=(1, 2)
    )
    fresh.load_state_dict(torch.load(buf))
    x = torch.randn(10, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(comps(x), fresh(x))
    for key, value in comps.state_dict().items():
        assert torch.equal(value, fresh.state_dict()[key])


def test_float32_extreme_states_finite(gen):
    comps = random_components(240, 18, gen, dtype=torch.float32, n_modes=3, n_members=12)
    ens = CostToGoEnsemble(comps)
    x = (torch.rand(64, 18, generator=gen) * 2 - 1) * 1e4
    x[0] = 1e4
    x.requires_grad_(True)
    for value in (comps(x), ens.cost(x), ens.mode_costs(x), ens.grad(x), ens.responsibilities(x)):
        assert torch.isfinite(value).all()
    resp = ens.responsibilities(x)
    torch.testing.assert_close(resp.sum(-1), torch.ones(64), rtol=0, atol=1e-5)
    (g,) = torch.autograd.grad(ens.cost(x).sum(), x)
    assert torch.isfinite(g).all()


@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 6), dim=st.integers(1, 4))
@settings(max_examples=25, deadline=None)
def test_from_moments_round_trip_hypothesis(seed, k, dim):
    gen = torch.Generator().manual_seed(seed)
    mean = torch.randn(k, dim, generator=gen, dtype=torch.float64)
    cov = random_spd(k, dim, gen)
    comps = QuadraticCostToGo.from_moments(mean, cov)
    torch.testing.assert_close(comps.covariance().detach(), cov, rtol=1e-10, atol=1e-10)
    # log-normaliser is ½ log det(2π S)
    ref = 0.5 * torch.logdet(2 * math.pi * cov)
    torch.testing.assert_close(comps.log_normalizer().detach(), ref)


# ---------------------------------------------------------------------- bad input
def test_wrong_last_dimension_names_argument(gen):
    comps = random_components(2, 3, gen)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 3\), got \(4, 2\)"):
        comps(torch.zeros(4, 2, dtype=torch.float64))


def test_non_finite_mean_rejected():
    with pytest.raises(ValueError, match="mean must be finite"):
        QuadraticCostToGo(torch.tensor([[float("nan")]]), torch.ones(1, 1, 1))


def test_non_pd_covariance_without_reg_rejected():
    cov = torch.tensor([[[1.0, 2.0], [2.0, 1.0]]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"cov \+ reg\*I must be positive definite \(reg=0.0\)"):
        QuadraticCostToGo.from_moments(torch.zeros(1, 2, dtype=torch.float64), cov, reg=0.0)


def test_bad_weights_rejected():
    cov = torch.eye(2, dtype=torch.float64).expand(2, 2, 2)
    mean = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="weights must be non-negative with a positive sum"):
        QuadraticCostToGo.from_moments(mean, cov, torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights must be non-negative"):
        QuadraticCostToGo.from_moments(mean, cov, torch.tensor([1.0, -1.0], dtype=torch.float64))


def test_mismatched_index_length_rejected():
    cov = torch.eye(2, dtype=torch.float64).expand(3, 2, 2)
    with pytest.raises(ValueError, match=r"mode_index must have shape \(K,\) = \(3,\), got \(2,\)"):
        QuadraticCostToGo.from_moments(
            torch.zeros(3, 2, dtype=torch.float64), cov, mode_index=torch.tensor([0, 1])
        )
    with pytest.raises(ValueError, match="member_index values must be contiguous"):
        QuadraticCostToGo.from_moments(
            torch.zeros(3, 2, dtype=torch.float64), cov, member_index=torch.tensor([0, 2, 2])
        )


def test_bad_shapes_rejected():
    with pytest.raises(ValueError, match=r"scale_tril must have shape \(K, D, D\)"):
        QuadraticCostToGo(torch.zeros(2, 3), torch.ones(2, 3, 2))
    with pytest.raises(ValueError, match="blocks must be positive sizes summing"):
        QuadraticCostToGo(torch.zeros(1, 3), torch.eye(3)[None], blocks=(1, 1))
    with pytest.raises(TypeError, match=r"mean must be a torch\.Tensor"):
        QuadraticCostToGo([[0.0]], torch.ones(1, 1, 1))  # type: ignore[arg-type]


def test_cached_form_follows_parameter_updates(gen):
    comps = random_components(4, 3, gen)
    x = torch.randn(6, 3, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        first = comps(x)
        assert torch.equal(comps(x), first)  # cached
        comps.mean.add_(1.0)  # in-place update: the cache must not be used
        moved = comps(x)
        comps.raw_scale_tril.mul_(0.5)
        shrunk = comps(x)
    fresh = QuadraticCostToGo(
        comps.mean.detach(), comps.scale_tril().detach(), log_weights=comps.log_weights().detach()
    )
    torch.testing.assert_close(shrunk, fresh(x), rtol=0, atol=1e-12)
    assert not torch.allclose(moved, first) and not torch.allclose(shrunk, moved)
    other = random_components(4, 3, torch.Generator().manual_seed(7))
    with torch.no_grad():
        other(x)
        other.load_state_dict(comps.state_dict())
        torch.testing.assert_close(other(x), shrunk, rtol=0, atol=1e-12)


def test_non_contiguous_inputs_give_contiguous_parameters(gen):
    """A transposed mean is stored contiguously, so L-BFGS (which flattens by ``view``) works."""
    mean = torch.randn(3, 4, generator=gen, dtype=torch.float64).T  # (K=4, D=3), strided
    assert not mean.is_contiguous()
    tril = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    comps = QuadraticCostToGo(mean, tril)
    assert comps.mean.is_contiguous() and comps.raw_scale_tril.is_contiguous()
    torch.testing.assert_close(comps.mean.detach(), mean, rtol=0, atol=0)
    x = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    opt = torch.optim.LBFGS([comps.mean], max_iter=3)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = comps(x).sum()
        loss.backward()
        return loss

    with torch.no_grad():
        before = float(comps(x).sum())
    opt.step(closure)
    with torch.no_grad():
        assert float(comps(x).sum()) < before
