from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
import torch
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from torch_eioc import (
    Demonstrations,
    EIOCConfig,
    EnsembleIOC,
    PassiveDynamics,
    adjusted_rand_index,
    maxent_lower_bound,
    transition_log_likelihood,
)
from torch_eioc.features import phase_augmented_dynamics
from torch_eioc.sim.pendulum import (
    PendulumParams,
    ValueIterationConfig,
    generate_demonstrations,
    pendulum_dynamics,
    value_iteration,
)
from torch_eioc.sim.point_mass import (
    PointMassConfig,
    point_mass_demonstrations,
    point_mass_dynamics,
)

F64 = torch.float64


@pytest.fixture(scope="module")
def pendulum_sets():
    params = PendulumParams()
    vi = value_iteration(
        params, ValueIterationConfig(n_theta=31, n_omega=31, progress=False), dtype=F64
    )
    gen = torch.Generator().manual_seed(0)
    train, test = generate_demonstrations(
        params, vi, n_trajectories=40, horizon=40, n_train=30, generator=gen
    )
    return train, test, pendulum_dynamics(params)


def _cfg(**kw):
    base = dict(state_trees=4, n_candidates=3, min_leaf=10, max_depth=2, dtype="float64")
    base.update(kw)
    return EIOCConfig(**base)


@pytest.mark.parametrize("with_dynamics", [False, True])
def test_em_log_likelihood_never_decreases(pendulum_sets, with_dynamics):
    train, _, dyn = pendulum_sets
    ens, report = EnsembleIOC(_cfg(em_iters=8, tol=0.0)).fit(train, dyn if with_dynamics else None)
    hist = np.array(report.log_likelihood)
    assert len(hist) == report.n_iter + 1 and report.n_iter >= 2
    assert np.all(np.diff(hist) >= -1e-9), np.diff(hist)
    assert hist[-1] > hist[0]
    # The reported values are the exact mean log-likelihood of the members' mixtures.
    x, x_next = train.state_pairs()
    if with_dynamics:
        member_ll = transition_log_likelihood(ens, dyn, x, x_next, reduction="member")
    else:
        from torch_eioc import maxent_log_likelihood

        member_ll = maxent_log_likelihood(ens, x_next, reduction="member")
    assert member_ll.mean().item() == pytest.approx(hist[-1], rel=1e-10)


def test_maxent_em_matches_sklearn_gaussian_mixture(pendulum_sets):
    train, _, _ = pendulum_sets
    reg, n_iter = 1e-3, 4
    cfg0 = _cfg(state_trees=1, em_iters=0, reg=reg)
    init, _ = EnsembleIOC(cfg0).fit(train)
    ens, report = EnsembleIOC(_cfg(state_trees=1, em_iters=n_iter, tol=0.0, reg=reg)).fit(train)
    assert report.n_iter == n_iter and report.backtracks == [0] * n_iter
    comps0 = init.components
    gmm = GaussianMixture(
        n_components=comps0.n_components,
        covariance_type="full",
        reg_covar=reg,
        max_iter=n_iter,
        tol=0.0,
        weights_init=comps0.log_weights().exp().detach().numpy(),
        means_init=comps0.mean.detach().numpy(),
        precisions_init=comps0.precision().detach().numpy(),
    )
    _, x_next = train.state_pairs()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm.fit(x_next.numpy())
    comps = ens.components
    np.testing.assert_allclose(comps.mean.detach().numpy(), gmm.means_, atol=1e-6)
    np.testing.assert_allclose(comps.covariance().detach().numpy(), gmm.covariances_, atol=1e-6)
    np.testing.assert_allclose(comps.log_weights().exp().detach().numpy(), gmm.weights_, atol=1e-6)


def test_tree_initialisation_weights_and_moments(pendulum_sets):
    train, _, _ = pendulum_sets
    cfg = _cfg(state_trees=3, em_iters=0, reg=1e-3)
    ens, report = EnsembleIOC(cfg).fit(train)
    comps = ens.components
    _, x_next = train.state_pairs()
    leaves = torch.cat(
        [f.train_leaves_ + f.leaf_offsets for f in report.state_forests], dim=1
    )  # (P, M)
    for k in range(comps.n_components):
        member = comps.member_index[k]
        rows = x_next[leaves[:, member] == k]
        w = rows.shape[0] / (x_next.shape[0] * cfg.state_trees)  # |D_k| / (|D| M)
        assert comps.log_weights()[k].exp().item() == pytest.approx(w, rel=1e-12)
        torch.testing.assert_close(comps.mean[k].detach(), rows.mean(0))
        cov = torch.cov(rows.T, correction=0) + cfg.reg * torch.eye(2, dtype=F64)
        torch.testing.assert_close(comps.covariance()[k].detach(), cov)
    assert sum(report.components_per_mode) == comps.n_components


def test_proposition1_on_fitted_models(pendulum_sets):
    train, _, dyn = pendulum_sets
    ens, _ = EnsembleIOC(_cfg(em_iters=2)).fit(train, dyn)
    x, x_next = train.state_pairs()
    gaps = []
    for scale in (1.0, 1e2, 1e4, 1e6, 1e8):
        noisy = PassiveDynamics(
            dyn.passive, dyn.B, dyn.R, noise_cov=scale * torch.eye(2, dtype=F64) * 1e-2
        )
        exact = transition_log_likelihood(ens, noisy, x, x_next, reduction="components")
        bound = maxent_lower_bound(ens, noisy, x, x_next)
        assert bool((exact >= bound - 1e-9).all())
        gaps.append((exact - bound).mean().item())
    assert all(a > b for a, b in itertools.pairwise(gaps)) and gaps[-1] < 1e-3


def test_finetune_improves_held_out_nll_and_reaches_all_parameters(pendulum_sets):
    train, test, dyn = pendulum_sets
    learner = EnsembleIOC(_cfg(em_iters=3))
    ens, _ = learner.fit(train, dyn)
    tx, tx_next = test.state_pairs()

    def held_out() -> float:
        with torch.no_grad():
            return -transition_log_likelihood(ens, dyn, tx, tx_next).mean().item()

    before = held_out()
    report = learner.finetune(ens, train, dyn, steps=30, lr=3e-3)
    assert len(report.loss) == 31 and report.loss[-1] < report.loss[0]
    assert held_out() <= before
    x, x_next = train.state_pairs()
    ens.zero_grad()
    (-transition_log_likelihood(ens, dyn, x, x_next).mean()).backward()
    for name, p in ens.named_parameters():
        assert p.grad is not None and bool((p.grad != 0).any()), name


def test_finetune_custom_loss(pendulum_sets):
    train, _, _ = pendulum_sets
    learner = EnsembleIOC(_cfg(em_iters=0))
    ens, _ = learner.fit(train)
    target = torch.tensor([3.0, 0.0], dtype=F64)
    report = learner.finetune(ens, train, loss=lambda e: e.cost(target), steps=10, lr=1e-2)
    assert report.loss[-1] < report.loss[0]


def test_modes_recovered_with_trajectory_forest():
    cfg = PointMassConfig(n_per_mode=12, horizon=20)
    demos, modes = point_mass_demonstrations(cfg, generator=torch.Generator().manual_seed(1))
    learner = EnsembleIOC(
        EIOCConfig(
            n_modes=2,
            trajectory_trees=30,
            state_trees=3,
            min_leaf=5,
            em_iters=2,
            phase_feature=True,
            dtype="float64",
        )
    )
    ens, report = learner.fit(demos, point_mass_dynamics(cfg))
    labels = report.mode_membership.long().argmax(1)
    assert adjusted_rand_index(labels, modes) == pytest.approx(1.0)
    assert ens.n_modes == 2 and ens.dim == 3  # [x, y, phase]
    assert report.dynamics is not None and report.dynamics.state_dim == 3
    # the mode of the trajectory explains its states better than the other mode
    z = torch.cat([demos.states, demos.phase.expand(demos.n_trajectories, -1)[..., None]], -1)
    costs = ens.mode_costs(z).sum(1)  # (N, S)
    assert adjusted_rand_index(costs.argmin(-1), modes) == pytest.approx(1.0)


def test_leaf_modes_and_determinism():
    cfg = PointMassConfig(n_per_mode=10, horizon=15)
    demos, _ = point_mass_demonstrations(cfg, generator=torch.Generator().manual_seed(2))
    conf = EIOCConfig(
        n_modes=None,
        trajectory_trees=3,
        trajectory_max_depth=1,
        state_trees=2,
        min_leaf=5,
        em_iters=1,
        dtype="float64",
    )
    a, rep = EnsembleIOC(conf).fit(demos)
    b, _ = EnsembleIOC(conf).fit(demos)
    assert rep.mode_membership.sum(1).tolist() == [3] * demos.n_trajectories
    assert a.n_modes == rep.mode_membership.shape[1]
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)
    c, _ = EnsembleIOC(EIOCConfig(**{**conf.__dict__, "seed": 5})).fit(demos)
    assert c.n_components != a.n_components or not torch.equal(c.components.mean, a.components.mean)


def test_float32_fit_on_pendulum(pendulum_sets):
    train, _, dyn = pendulum_sets
    ens, report = EnsembleIOC(_cfg(dtype="float32", em_iters=2)).fit(train, dyn)
    assert ens.components.mean.dtype == torch.float32
    assert all(np.isfinite(report.log_likelihood))


def test_bad_inputs(pendulum_sets):
    train, _, _ = pendulum_sets
    with pytest.raises(ValueError, match="states must be finite"):
        Demonstrations(torch.full((3, 4, 2), float("nan")))
    with pytest.raises(ValueError, match=r"reg must be positive, got 0"):
        EIOCConfig(reg=0)
    with pytest.raises(ValueError, match="min_leaf must be at least 1"):
        EIOCConfig(min_leaf=0)
    with pytest.raises(ValueError, match=r"n_modes \(50\) must not exceed the number of traj"):
        EnsembleIOC(_cfg(n_modes=50)).fit(train)
    few = train.subset([0, 1])
    with pytest.raises(ValueError, match="at least trajectory_min_leaf=3 trajectories, got 2"):
        EnsembleIOC(_cfg(n_modes=2)).fit(few)
    with pytest.raises(ValueError, match="at least min_leaf=500 state pairs"):
        EnsembleIOC(_cfg(min_leaf=500)).fit(few)
    wrong = point_mass_dynamics(PointMassConfig())
    three = Demonstrations(torch.zeros(4, 5, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"dynamics.state_dim \(2\) must equal"):
        EnsembleIOC(_cfg()).fit(three, wrong)
    with pytest.raises(TypeError, match="demos must be Demonstrations"):
        EnsembleIOC(_cfg()).fit(train.states)  # type: ignore[arg-type]


def test_phase_augmented_dynamics():
    base = point_mass_dynamics(PointMassConfig())
    aug = phase_augmented_dynamics(base, 10, phase_noise=1e-4)
    z = torch.tensor([[0.5, -0.2, 0.3]], dtype=F64)
    u = torch.tensor([[1.0, 2.0]], dtype=F64)
    torch.testing.assert_close(
        aug.step(z, u), torch.cat([base.step(z[:, :2], u), z[:, 2:] + 0.1], -1)
    )
    assert aug.noise_cov[2, 2].item() == 1e-4 and aug.noise_cov[:2, 2].abs().sum() == 0


def test_passive_pair_weights_are_a_contiguous_normalised_block():
    """The public weights are a contiguous ``(P, K)`` tensor with a maximum of one per column."""
    from torch_eioc.learn import passive_pair_weights

    gen = torch.Generator().manual_seed(0)
    log_p0 = -50.0 * torch.rand(40, generator=gen, dtype=torch.float64)
    membership = torch.rand(40, 3, generator=gen, dtype=torch.float64)
    for grad in (False, True):  # the autograd path forms the block another way
        out = passive_pair_weights(log_p0.requires_grad_(grad), membership.requires_grad_(grad))
        assert out[0].shape == (40, 3) and out[0].is_contiguous()
    weights, ess, tau = (t.detach() for t in out)
    log_p0, membership = log_p0.detach(), membership.detach()
    assert ess.shape == (3,) and tau.shape == (3,)
    # untempered columns: a_nk = r_nk p0_n / max_n (r_nk p0_n), by hand
    raw = membership * (log_p0 - log_p0.max()).exp()[:, None] ** tau[None, :]
    torch.testing.assert_close(weights, raw / raw.max(0).values, rtol=1e-12, atol=1e-300)
    weights.view(-1)  # flattenable (L-BFGS's view), as the fit's own parameters
