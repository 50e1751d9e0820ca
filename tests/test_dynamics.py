from __future__ import annotations

import io
import itertools

import numpy as np
import pytest
import torch
from conftest import call_with_params, random_components, random_spd
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy.stats import multivariate_normal

from torch_eioc import (
    CostToGoEnsemble,
    LinearDynamics,
    PassiveDynamics,
    maxent_log_likelihood,
    maxent_lower_bound,
    transition_log_likelihood,
    transition_moments,
)

F64 = torch.float64


def _nonlinear(x: torch.Tensor) -> torch.Tensor:
    return x + 0.1 * torch.sin(x).flip(-1)


def _dynamics(dim: int, gen: torch.Generator, *, noise_scale: float = 0.5, du: int | None = None):
    du = dim if du is None else du
    B = torch.randn(dim, du, generator=gen, dtype=F64)
    R = random_spd(1, du, gen)[0]
    noise = random_spd(1, dim, gen, scale=noise_scale)[0]
    return PassiveDynamics(_nonlinear, B, R, noise_cov=noise)


def _gauss_legendre_2d(fn, lo, hi, n=300):
    """Tensor-product Gauss-Legendre quadrature of fn over the box [lo, hi] (numpy)."""
    nodes, weights = np.polynomial.legendre.leggauss(n)
    ax = [0.5 * (h - lo_) * nodes + 0.5 * (h + lo_) for lo_, h in zip(lo, hi, strict=True)]
    wx = [0.5 * (h - lo_) * weights for lo_, h in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 2)
    w = np.outer(*wx).reshape(-1)
    return float((fn(grid) * w).sum())


def _quadrature_log_density(comps, dyn, x, x_next, k):
    """log of eq. (3) for component k, with the integral done numerically (scipy)."""
    f = dyn.passive(x).detach().numpy()
    sigma0 = dyn.noise_cov.numpy()
    mu = comps.mean[k].detach().numpy()
    cov = comps.covariance()[k].detach().numpy()
    p0 = multivariate_normal(f, sigma0)
    ek = multivariate_normal(mu, cov)  # exp(-J_k) is this density

    def integrand(*xs):
        pt = np.array(xs[::-1])  # scipy passes inner variable first
        return p0.pdf(pt) * ek.pdf(pt)

    dim = f.shape[0]
    lo = np.minimum(f, mu) - 12 * np.sqrt(np.maximum(np.diag(sigma0), np.diag(cov)).max())
    hi = np.maximum(f, mu) + 12 * np.sqrt(np.maximum(np.diag(sigma0), np.diag(cov)).max())
    if dim == 1:
        z, _ = integrate.quad(integrand, lo[0], hi[0], epsabs=0, epsrel=1e-11, limit=200)
    else:
        z = _gauss_legendre_2d(lambda pts: p0.pdf(pts) * ek.pdf(pts), lo, hi)
    num = p0.pdf(x_next.numpy()) * ek.pdf(x_next.numpy())
    return np.log(num / z)


@pytest.mark.parametrize("dim", [1, 2])
def test_closed_form_matches_quadrature_of_eq3(dim):
    gen = torch.Generator().manual_seed(10 + dim)
    comps = random_components(3, dim, gen, spread=1.0)
    dyn = _dynamics(dim, gen)
    x = torch.randn(dim, generator=gen, dtype=F64)
    x_next = torch.randn(dim, generator=gen, dtype=F64)
    closed = transition_log_likelihood(comps, dyn, x, x_next, reduction="components")
    for k in range(3):
        ref = _quadrature_log_density(comps, dyn, x, x_next, k)
        assert closed[k].item() == pytest.approx(ref, rel=1e-6)


def test_eq7_moments_form_agrees(gen):
    comps = random_components(4, 3, gen)
    dyn = _dynamics(3, gen)
    x = torch.randn(5, 3, generator=gen, dtype=F64)
    x_next = torch.randn(5, 3, generator=gen, dtype=F64)
    y, z = transition_moments(comps, dyn, x)
    ref = torch.distributions.MultivariateNormal(y, z).log_prob(x_next.unsqueeze(-2))  # (5, K)
    out = transition_log_likelihood(comps, dyn, x, x_next, reduction="components")
    torch.testing.assert_close(out, ref.detach(), rtol=1e-10, atol=1e-10)
    # information form of eq. (7): Z = (Σ0⁻¹ + Λ)⁻¹, y = Z (Σ0⁻¹ f + Λ μ)
    lam = comps.precision()
    s0inv = torch.linalg.inv(dyn.noise_cov)
    z_info = torch.linalg.inv(s0inv + lam)
    f = dyn.passive(x)
    y_info = z_info @ (f @ s0inv.T)[:, None, :, None] + (z_info @ (lam @ comps.mean[..., None]))
    torch.testing.assert_close(z.detach(), z_info.detach())
    torch.testing.assert_close(y.detach(), y_info.squeeze(-1).detach())


def test_mixture_transition_density_integrates_to_one():
    gen = torch.Generator().manual_seed(3)
    ens = CostToGoEnsemble(random_components(4, 2, gen, n_modes=2, n_members=2, spread=1.0))
    dyn = _dynamics(2, gen)
    x = torch.randn(2, generator=gen, dtype=F64)

    def density(pts):
        pts = torch.from_numpy(pts)
        return transition_log_likelihood(ens, dyn, x.expand_as(pts), pts).exp().detach().numpy()

    total = _gauss_legendre_2d(density, [-15, -15], [15, 15], n=400)
    assert total == pytest.approx(1.0, rel=1e-6)


def test_mixture_is_mixture_of_experts(gen):
    """P(x'|x) = Σ_k π_k(x) P_k(x'|x) with π_k ∝ w_k N(f; μ_k, Σ0 + S_k)."""
    comps = random_components(5, 2, gen, n_members=2)
    dyn = _dynamics(2, gen)
    x = torch.randn(7, 2, generator=gen, dtype=F64)
    x_next = torch.randn(7, 2, generator=gen, dtype=F64)
    per = transition_log_likelihood(comps, dyn, x, x_next, reduction="components")
    f = dyn.passive(x)
    cov = dyn.noise_cov + comps.covariance()
    log_gate = comps.log_weights() + torch.distributions.MultivariateNormal(
        comps.mean, cov
    ).log_prob(f.unsqueeze(-2))
    ref = torch.logsumexp(torch.log_softmax(log_gate, -1) + per, -1)
    torch.testing.assert_close(transition_log_likelihood(comps, dyn, x, x_next), ref.detach())
    # per member: gates renormalised within the member
    member = transition_log_likelihood(comps, dyn, x, x_next, reduction="member")
    for m in range(2):
        sel = comps.member_index == m
        ref_m = torch.logsumexp(torch.log_softmax(log_gate[:, sel], -1) + per[:, sel], -1)
        torch.testing.assert_close(member[:, m], ref_m.detach())


@given(seed=st.integers(0, 2**31 - 1), dim=st.integers(1, 3), scale=st.floats(0.01, 10.0))
@settings(max_examples=40, deadline=None)
def test_proposition1_lower_bound(seed, dim, scale):
    gen = torch.Generator().manual_seed(seed)
    comps = random_components(3, dim, gen)
    dyn = _dynamics(dim, gen, noise_scale=scale)
    x = 2 * torch.randn(6, dim, generator=gen, dtype=F64)
    x_next = 2 * torch.randn(6, dim, generator=gen, dtype=F64)
    exact = transition_log_likelihood(comps, dyn, x, x_next, reduction="components")
    bound = maxent_lower_bound(comps, dyn, x, x_next)
    # independent computation of the bound's second term
    diff = (x_next - dyn.passive(x)).numpy()
    quad = 0.5 * np.einsum("ni,ij,nj->n", diff, np.linalg.inv(dyn.noise_cov.numpy()), diff)
    ref = (
        maxent_log_likelihood(comps, x_next, reduction="components")
        - torch.from_numpy(quad)[:, None]
    )
    torch.testing.assert_close(bound, ref, rtol=1e-10, atol=1e-10)
    assert bool((exact >= bound - 1e-9).all())


def test_proposition1_maxent_alone_is_not_a_bound():
    """The MaxEnt log-likelihood alone can exceed the exact one (why eq. 17 has the extra term)."""
    dim = 1
    comps = random_components(1, dim, torch.Generator().manual_seed(0))
    dyn = PassiveDynamics(
        lambda x: x,
        torch.ones(1, 1, dtype=F64),
        torch.eye(1, dtype=F64),
        noise_cov=torch.full((1, 1), 1e-2, dtype=F64),
    )
    x = torch.tensor([5.0], dtype=F64)
    x_next = comps.mean[0].detach()
    exact = transition_log_likelihood(comps, dyn, x, x_next, reduction="components")
    assert exact.item() < maxent_log_likelihood(comps, x_next, reduction="components").item()


def test_proposition1_gap_vanishes_as_noise_grows(gen):
    comps = random_components(3, 2, gen)
    x = torch.randn(10, 2, generator=gen, dtype=F64)
    x_next = torch.randn(10, 2, generator=gen, dtype=F64)
    gaps = []
    for s in (1.0, 1e2, 1e4, 1e6):
        dyn = PassiveDynamics(
            _nonlinear,
            torch.eye(2, dtype=F64),
            torch.eye(2, dtype=F64),
            noise_cov=s * torch.eye(2, dtype=F64),
        )
        exact = transition_log_likelihood(comps, dyn, x, x_next, reduction="components")
        gaps.append((exact - maxent_lower_bound(comps, dyn, x, x_next)).max().item())
    assert all(a > b for a, b in itertools.pairwise(gaps))
    assert gaps[-1] < 1e-4


@pytest.mark.parametrize("reduction", ["components", "global", "member", "mode"])
def test_gradcheck_transition_log_likelihood(reduction, gen):
    comps = random_components(4, 2, gen, n_modes=2, n_members=2)
    dyn = _dynamics(2, gen)
    x = torch.randn(3, 2, generator=gen, dtype=F64, requires_grad=True)
    x_next = torch.randn(3, 2, generator=gen, dtype=F64, requires_grad=True)
    params = [
        p.detach().clone().requires_grad_(True)
        for p in (comps.mean, comps.raw_scale_tril, comps.weight_logits)
    ]

    def fn(x, x_next, mean, raw, logits):
        ps = {"mean": mean, "raw_scale_tril": raw, "weight_logits": logits}

        class Wrap(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.c = comps

            def forward(self, a, b):
                return transition_log_likelihood(self.c, dyn, a, b, reduction=reduction)

        return call_with_params(Wrap(), "forward", {f"c.{k}": v for k, v in ps.items()}, x, x_next)

    assert torch.autograd.gradcheck(fn, (x, x_next, *params))


@pytest.mark.parametrize("shape", [(), (1,), (3, 4)])
def test_batched_equals_looped(shape, gen):
    comps = random_components(4, 2, gen, n_modes=2, n_members=2)
    dyn = _dynamics(2, gen)
    x = torch.randn(*shape, 2, generator=gen, dtype=F64)
    x_next = torch.randn(*shape, 2, generator=gen, dtype=F64)
    for reduction, tail in (("components", (4,)), ("global", ()), ("mode", (2,))):
        out = transition_log_likelihood(comps, dyn, x, x_next, reduction=reduction)
        assert out.shape == (*shape, *tail)
        fx, fn_ = x.reshape(-1, 2), x_next.reshape(-1, 2)
        looped = torch.stack(
            [
                transition_log_likelihood(comps, dyn, fx[i], fn_[i], reduction=reduction)
                for i in range(fx.shape[0])
            ]
        )
        torch.testing.assert_close(out, looped.reshape((*shape, *tail)), rtol=0, atol=1e-12)


def test_default_noise_is_rank_deficient_plus_floor(gen):
    B = torch.tensor([[0.0], [0.5]], dtype=F64)
    R = torch.tensor([[2.0]], dtype=F64)
    dyn = PassiveDynamics(lambda x: x, B, R, sigma2=3.0, floor=1e-6)
    expected = 3.0 * B @ B.T / 2.0 + 1e-6 * torch.eye(2, dtype=F64)
    torch.testing.assert_close(dyn.noise_cov, expected, rtol=0, atol=1e-15)
    comps = random_components(2, 2, gen)
    x = torch.randn(4, 2, generator=gen, dtype=F64)
    x_next = dyn.step(x, torch.randn(4, 1, generator=gen, dtype=F64))
    out = transition_log_likelihood(comps, dyn, x, x_next)
    assert torch.isfinite(out).all()


def test_linear_dynamics_and_round_trip(gen):
    A = torch.randn(2, 2, generator=gen, dtype=F64)
    B = torch.randn(2, 1, generator=gen, dtype=F64)
    c = torch.randn(2, generator=gen, dtype=F64)
    dyn = LinearDynamics(A, B, torch.eye(1, dtype=F64), c=c)
    x = torch.randn(5, 2, generator=gen, dtype=F64)
    u = torch.randn(5, 1, generator=gen, dtype=F64)
    torch.testing.assert_close(dyn.step(x, u), x @ A.T + c + u @ B.T)
    buf = io.BytesIO()
    torch.save(dyn.state_dict(), buf)
    buf.seek(0)
    other = LinearDynamics(torch.zeros(2, 2, dtype=F64), B, torch.eye(1, dtype=F64))
    other.load_state_dict(torch.load(buf))
    assert torch.equal(other.step(x, u), dyn.step(x, u))


def test_bad_inputs(gen):
    B = torch.ones(2, 1, dtype=F64)
    with pytest.raises(ValueError, match="R must be positive definite"):
        PassiveDynamics(lambda x: x, B, -torch.eye(1, dtype=F64))
    with pytest.raises(ValueError, match=r"R must have shape \(Du, Du\) = \(1, 1\), got \(2, 2\)"):
        PassiveDynamics(lambda x: x, B, torch.eye(2, dtype=F64))
    with pytest.raises(ValueError, match="noise_cov must be positive definite"):
        PassiveDynamics(
            lambda x: x, B, torch.eye(1, dtype=F64), noise_cov=torch.zeros(2, 2, dtype=F64)
        )
    comps = random_components(2, 3, gen)
    dyn = PassiveDynamics(lambda x: x, B, torch.eye(1, dtype=F64))
    with pytest.raises(
        ValueError, match=r"dynamics.state_dim \(2\) must equal the cost dimension \(3\)"
    ):
        transition_log_likelihood(comps, dyn, torch.zeros(3, dtype=F64), torch.zeros(3, dtype=F64))
    comps2 = random_components(2, 2, gen)
    with pytest.raises(ValueError, match="reduction must be one of"):
        transition_log_likelihood(
            comps2, dyn, torch.zeros(2, dtype=F64), torch.zeros(2, dtype=F64), reduction="sum"
        )
    with pytest.raises(ValueError, match=r"x_next must have shape \(\.\.\., 2\)"):
        transition_log_likelihood(comps2, dyn, torch.zeros(2, dtype=F64), torch.zeros(3, dtype=F64))
