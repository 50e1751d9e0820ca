from __future__ import annotations

import io

import pytest
import torch
from conftest import random_components, random_spd
from torch import nn

from torch_eioc.belief import ModeBeliefFilter
from torch_eioc.control import _fast_accurate, _fast_features, lq_control, soft_min_control
from torch_eioc.dynamics import PassiveDynamics
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.policy import EIOCPolicy

F64 = torch.float64
DIM, DU, S = 4, 2, 3


def _nonlinear(x: torch.Tensor) -> torch.Tensor:
    return x + 0.1 * torch.sin(x).flip(-1)


def _parts(seed: int, *, k: int = 9, dtype=F64):
    gen = torch.Generator().manual_seed(seed)
    ens = CostToGoEnsemble(
        random_components(k, DIM, gen, n_modes=S, n_members=2, spread=1.5, dtype=dtype)
    )
    B = torch.randn(DIM, DU, generator=gen, dtype=dtype)
    R = random_spd(1, DU, gen, dtype=dtype)[0]
    dyn = PassiveDynamics(_nonlinear, B, R)
    return ens, dyn, gen


def _rollout(policy: EIOCPolicy, obs: torch.Tensor, *, grad: bool = False) -> torch.Tensor:
    """Actions ``(T, ..., Du)`` for observations ``(T, ..., D_obs)`` from a fresh episode."""
    policy.reset()
    step = policy.forward if grad else policy.select_action
    return torch.stack([step(o) for o in obs])


@pytest.mark.parametrize(
    ("controller", "belief_weighted"),
    [("belief", False), ("belief", True), ("mixture", False), ("fixed", False)],
)
def test_batch_of_environments_equals_single_calls(controller, belief_weighted):
    ens, dyn, gen = _parts(0)
    policy = EIOCPolicy(
        ens,
        dyn,
        controller=controller,
        mode=1 if controller == "fixed" else None,
        belief_weighted=belief_weighted,
    )
    obs = 1.5 * torch.randn(4, 16, DIM, generator=gen, dtype=F64)
    batched = _rollout(policy, obs)
    beliefs = policy.belief.clone()
    assert len(set(beliefs.argmax(-1).tolist())) > 1  # the environments disagree on the mode
    assert batched.shape == (4, 16, DU) and beliefs.shape == (16, S)
    for i in range(16):
        single = _rollout(policy, obs[:, i : i + 1])
        torch.testing.assert_close(single[:, 0], batched[:, i], rtol=0, atol=1e-12)
        torch.testing.assert_close(policy.belief[0], beliefs[i], rtol=0, atol=1e-12)
        unbatched = _rollout(policy, obs[:, i])
        torch.testing.assert_close(unbatched, batched[:, i], rtol=0, atol=1e-12)
        assert policy.belief.shape == (S,)


def test_actions_are_the_documented_controllers():
    ens, dyn, gen = _parts(1)
    filt = ModeBeliefFilter.sticky(S, 0.8, prior=torch.full((S,), 1 / S, dtype=F64))
    obs = torch.randn(3, 5, DIM, generator=gen, dtype=F64)
    # belief: argmax mode of the filtered belief, whose evidence is ensemble.mode_costs
    policy = EIOCPolicy(ens, dyn, belief_filter=filt)
    policy.reset()
    log_b = None
    for t in range(3):
        u = policy.select_action(obs[t])
        costs = ens.mode_costs(obs[t]).detach()
        if log_b is None:
            log_b = filt.correct(filt.initial_log_belief((5,)), costs)
        else:
            log_b = filt.step(log_b, costs)
        torch.testing.assert_close(policy.belief, log_b.exp().detach(), rtol=0, atol=1e-12)
        ref = lq_control(ens, dyn, obs[t], mode=log_b.argmax(-1)).detach()
        torch.testing.assert_close(u, ref, rtol=0, atol=1e-12)
    # belief-weighted
    policy = EIOCPolicy(ens, dyn, belief_filter=filt, belief_weighted=True)
    policy.reset()
    u = policy.select_action(obs[0])
    ref = lq_control(ens, dyn, obs[0], belief=policy.belief, belief_weighted=True).detach()
    torch.testing.assert_close(u, ref, rtol=0, atol=1e-12)
    # mixture: eq. (11)
    policy = EIOCPolicy(ens, dyn, controller="mixture")
    u = policy.select_action(obs[0])
    torch.testing.assert_close(u, soft_min_control(ens, dyn, obs[0]).detach())


def test_fixed_mode_ignores_the_belief():
    ens, dyn, gen = _parts(2)
    obs = torch.randn(4, 3, DIM, generator=gen, dtype=F64)
    prior_a = torch.tensor([0.98, 0.01, 0.01], dtype=F64)
    prior_b = torch.tensor([0.01, 0.01, 0.98], dtype=F64)
    pa = EIOCPolicy(
        ens,
        dyn,
        controller="fixed",
        mode=1,
        belief_filter=ModeBeliefFilter.identity(S, prior=prior_a),
    )
    pb = EIOCPolicy(
        ens,
        dyn,
        controller="fixed",
        mode=1,
        belief_filter=ModeBeliefFilter.uniform(S, prior=prior_b),
    )
    ua, ub = _rollout(pa, obs), _rollout(pb, obs)
    assert not torch.allclose(pa.belief, pb.belief)
    torch.testing.assert_close(ua, ub, rtol=0, atol=0)
    ref = torch.stack([lq_control(ens, dyn, o, mode=1) for o in obs]).detach()
    torch.testing.assert_close(ua, ref, rtol=0, atol=1e-12)


def test_state_dict_round_trip_is_bit_exact():
    ens, dyn, gen = _parts(3)
    policy = EIOCPolicy(ens, dyn, feature_map=nn.Linear(DIM, DIM, dtype=F64))
    with torch.no_grad():
        policy.belief_filter.transition_logits.add_(torch.randn(S, S, generator=gen, dtype=F64))
    obs = torch.randn(5, 7, DIM, generator=gen, dtype=F64)
    before = _rollout(policy, obs)
    buf = io.BytesIO()
    torch.save(policy.state_dict(), buf)
    buf.seek(0)
    assert "log_belief" not in policy.state_dict()
    ens2, dyn2, _ = _parts(99)  # same structure, different values
    fresh = EIOCPolicy(ens2, dyn2, feature_map=nn.Linear(DIM, DIM, dtype=F64))
    assert not torch.equal(_rollout(fresh, obs), before)
    fresh.load_state_dict(torch.load(buf))
    assert torch.equal(_rollout(fresh, obs), before)
    assert torch.equal(fresh.belief, policy.belief)


def test_cache_follows_parameter_updates_and_to():
    ens, dyn, gen = _parts(4)
    policy = EIOCPolicy(ens, dyn, controller="fixed", mode=0)
    obs = torch.randn(2, DIM, generator=gen, dtype=F64)
    u0 = policy.select_action(obs)
    with torch.no_grad():
        ens.components.mean.add_(0.3)  # an optimiser step is an in-place update
    u1 = policy.select_action(obs)
    assert not torch.allclose(u0, u1)
    torch.testing.assert_close(u1, lq_control(ens, dyn, obs, mode=0).detach(), rtol=0, atol=1e-12)
    policy.to(torch.float32)
    u2 = policy.select_action(obs)  # computed in the model's dtype, returned in obs's
    assert u2.dtype == torch.float64
    torch.testing.assert_close(u2.double(), u1, rtol=1e-4, atol=1e-4)
    assert policy.log_belief.dtype == torch.float32


def test_action_loss_gradients_reach_ensemble_and_transition():
    ens, dyn, gen = _parts(5)
    policy = EIOCPolicy(ens, dyn, belief_weighted=True)
    obs = torch.randn(3, 4, DIM, generator=gen, dtype=F64)
    target = torch.randn(3, 4, DU, generator=gen, dtype=F64)
    actions = _rollout(policy, obs, grad=True)
    ((actions - target) ** 2).sum().backward()
    comps = ens.components
    named = {
        "mean": comps.mean,
        "raw_scale_tril": comps.raw_scale_tril,
        "weight_logits": comps.weight_logits,
        "transition_logits": policy.belief_filter.transition_logits,
    }
    for name, param in named.items():
        assert param.grad is not None, name
        assert float(param.grad.abs().sum()) > 0, name
    # the hard (argmax) controller still trains the ensemble
    ens.zero_grad()
    hard = EIOCPolicy(ens, dyn)
    ((_rollout(hard, obs, grad=True) - target) ** 2).sum().backward()
    assert comps.mean.grad is not None and float(comps.mean.grad.abs().sum()) > 0


def test_forward_gradient_matches_finite_differences():
    ens, dyn, gen = _parts(6, k=6)
    policy = EIOCPolicy(ens, dyn, belief_weighted=True)
    obs = torch.randn(2, 3, DIM, generator=gen, dtype=F64)
    logits = policy.belief_filter.transition_logits

    def loss() -> torch.Tensor:
        return _rollout(policy, obs, grad=True).square().sum()

    value = loss()
    (grad,) = torch.autograd.grad(value, logits)
    direction = torch.randn(S, S, generator=gen, dtype=F64)
    eps = 1e-6
    with torch.no_grad():
        logits.add_(eps * direction)
        plus = loss()
        logits.sub_(2 * eps * direction)
        minus = loss()
        logits.add_(eps * direction)
    fd = (plus - minus) / (2 * eps)
    torch.testing.assert_close((grad * direction).sum(), fd, rtol=1e-5, atol=1e-8)


def test_feature_map_and_reset_batch_size():
    ens, dyn, gen = _parts(7)
    d_obs = 6
    lin = nn.Linear(d_obs, DIM, dtype=F64)
    policy = EIOCPolicy(ens, dyn, feature_map=lin, controller="fixed", mode=2)
    assert any(k.startswith("feature_map_module") for k in policy.state_dict())
    obs = torch.randn(5, d_obs, generator=gen, dtype=F64)
    u = policy.select_action(obs)
    ref = lq_control(ens, dyn, lin(obs), mode=2).detach()
    torch.testing.assert_close(u, ref, rtol=0, atol=1e-12)
    fn_policy = EIOCPolicy(ens, dyn, feature_map=lambda o: o[..., :DIM])
    assert fn_policy.select_action(obs).shape == (5, DU)
    policy.reset(batch_size=3)
    assert policy.belief.shape == (3, S)
    with pytest.raises(ValueError, match="obs must have batch shape"):
        policy.select_action(obs)
    policy.select_action(obs[:3])
    with pytest.raises(ValueError, match="obs must have the batch shape"):
        policy.select_action(obs[:2])


@pytest.mark.parametrize("controller", ["belief", "fixed"])
def test_select_action_fast_path_equals_the_exact_forward(controller):
    ens, dyn, gen = _parts(9)
    policy = EIOCPolicy(ens, dyn, controller=controller, mode=2 if controller == "fixed" else None)
    obs = 1.5 * torch.randn(4, 12, DIM, generator=gen, dtype=F64)
    fast = _rollout(policy, obs)  # no autograd: the expanded (fast) solver
    assert policy._cache is not None and F64 in policy._cache.fast
    belief = policy.belief.clone()
    exact = _rollout(policy, obs, grad=True).detach()  # autograd: the exact solver
    torch.testing.assert_close(fast, exact, rtol=0, atol=1e-12)
    torch.testing.assert_close(policy.belief.detach(), belief, rtol=0, atol=1e-12)


def test_far_observations_fall_back_to_double_or_the_exact_solver():
    ens, dyn, gen = _parts(10)
    offset = torch.tensor([300.0, -200.0, 100.0, 0.0], dtype=F64)  # far from every component
    obs = offset + torch.randn(3, DIM, generator=gen, dtype=F64)
    ref = lq_control(ens, dyn, obs, mode=1).detach()
    # float32: the expanded costs would lose too many digits, float64 is used instead
    policy = EIOCPolicy(ens.to(torch.float32), dyn.to(torch.float32), controller="fixed", mode=1)
    u = policy.select_action(obs.float())
    assert u.dtype == torch.float32 and policy._cache is not None
    assert set(policy._cache.fast) == {torch.float32, F64}
    torch.testing.assert_close(u.double(), ref, rtol=1e-4, atol=1e-4)
    # too far even for float64: the exact solver
    ens64, dyn64, _ = _parts(10)
    far = 1e7 + obs
    policy = EIOCPolicy(ens64, dyn64, controller="fixed", mode=1)
    u = policy.select_action(far)
    assert policy._cache is not None
    fm = policy._cache.fast[F64]
    assert not _fast_accurate(fm, _fast_features(fm, far)[0])
    torch.testing.assert_close(u, lq_control(ens64, dyn64, far, mode=1).detach(), rtol=1e-9, atol=0)


def test_bad_inputs():
    ens, dyn, _ = _parts(8)
    with pytest.raises(ValueError, match="controller"):
        EIOCPolicy(ens, dyn, controller="greedy")
    with pytest.raises(ValueError, match="mode"):
        EIOCPolicy(ens, dyn, controller="fixed")
    with pytest.raises(ValueError, match="mode"):
        EIOCPolicy(ens, dyn, controller="fixed", mode=S)
    with pytest.raises(ValueError, match="mode"):
        EIOCPolicy(ens, dyn, controller="fixed", mode=-1)
    with pytest.raises(ValueError, match="belief_filter"):
        EIOCPolicy(ens, dyn, belief_filter=ModeBeliefFilter(S + 1))
    with pytest.raises(TypeError, match="ensemble"):
        EIOCPolicy(ens.components, dyn)  # type: ignore[arg-type]
    wrong_dyn = PassiveDynamics(_nonlinear, torch.ones(DIM + 1, DU, dtype=F64), dyn.R)
    with pytest.raises(ValueError, match="state_dim"):
        EIOCPolicy(ens, wrong_dyn)
    policy = EIOCPolicy(ens, dyn)
    with pytest.raises(ValueError, match="obs"):
        policy.select_action(torch.zeros(2, DIM + 1, dtype=F64))
    with pytest.raises(TypeError, match="obs"):
        policy.select_action(torch.zeros(2, DIM, dtype=torch.complex128))
    with pytest.raises(ValueError, match="batch_size"):
        policy.reset(batch_size=0)
