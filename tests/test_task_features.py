"""Task-parameterised frame features (eq. 15): features, dynamics, TP inference, block fits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_eioc import CostToGoEnsemble, Demonstrations, EIOCConfig, EnsembleIOC, QuadraticCostToGo
from torch_eioc.cost import shrink_covariance
from torch_eioc.features import (
    frame_coordinates,
    frame_dynamics,
    task_parameterised_ensemble,
)

F64 = torch.float64


def _yaw(angle: float) -> list[list[float]]:
    c, s = math.cos(angle), math.sin(angle)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def test_frame_coordinates_by_hand() -> None:
    p = torch.tensor([0.926, 0.0, 0.34], dtype=F64)
    origins = torch.tensor([[0.5, -0.2, 0.1], [1.0, 0.0, 0.34]], dtype=F64)
    # axis-aligned: p - o
    got = frame_coordinates(p, origins)
    want = [0.426, 0.2, 0.24, -0.074, 0.0, 0.0]
    torch.testing.assert_close(got, torch.tensor(want, dtype=F64), rtol=0, atol=1e-12)
    # frame 2 turned by +90 degrees about z: its x axis is the base's y, its y axis -x
    rot = torch.tensor([_yaw(0.0), _yaw(math.pi / 2)], dtype=F64)
    got = frame_coordinates(p, origins, rot)
    want = [0.426, 0.2, 0.24, 0.0, 0.074, 0.0]
    torch.testing.assert_close(got, torch.tensor(want, dtype=F64), rtol=0, atol=1e-12)
    # batched: (2, 3) points with (2, 2, 3) origins
    batch = frame_coordinates(p.expand(2, 3), origins.expand(2, 2, 3), rot)
    torch.testing.assert_close(batch, got.expand(2, 6))
    with pytest.raises(ValueError, match="orthonormal"):
        frame_coordinates(p, origins, 2 * rot)
    with pytest.raises(ValueError, match="origins"):
        frame_coordinates(p, origins[0])


def test_task_frame_features_of_a_known_pose() -> None:
    pytest.importorskip("pytorch_kinematics")
    from torch_eioc.features import TaskFrameFeatures
    from torch_eioc.sim.arm import KinematicArm

    arm = KinematicArm.from_asset("iiwa7", dtype=F64)
    q = torch.zeros(7, dtype=F64)
    q[1] = math.pi / 2  # the arm horizontal along +x: the tool at (0.926, 0, 0.34) by hand
    origins = [0.5, -0.2, 0.1, 1.0, 0.0, 0.34]
    obs = torch.tensor([*q.tolist(), 9.0, *origins, 0.25], dtype=F64)  # joints, junk, frames, φ
    features = TaskFrameFeatures(arm, 2, frames_at=8, phase_at=14)
    assert features.dim == 7 and features.blocks == (3, 3, 1) and features.obs_dim == 15
    want = torch.tensor([0.426, 0.2, 0.24, -0.074, 0.0, 0.0, 0.25], dtype=F64)
    # (pytorch-kinematics rounds the joint rotation to ~1e-8 m; the frame maths is exact)
    torch.testing.assert_close(features(obs), want, rtol=0, atol=5e-8)
    torch.testing.assert_close(
        features(obs.expand(3, 2, 15)), want.expand(3, 2, 7), atol=5e-8, rtol=0
    )
    no_phase = TaskFrameFeatures(arm, 2, frames_at=8)
    torch.testing.assert_close(no_phase(obs), want[:6], rtol=0, atol=5e-8)
    with pytest.raises(ValueError, match="D_obs >= 15"):
        features(obs[:14])
    with pytest.raises(TypeError, match="KinematicArm"):
        TaskFrameFeatures(object(), 2, frames_at=8)  # type: ignore[arg-type]


def test_frame_dynamics_move_every_frame_with_the_tool() -> None:
    rot = torch.tensor([_yaw(0.3), _yaw(-1.1), _yaw(2.0)], dtype=F64)
    dyn = frame_dynamics(3, 0.1, rotations=rot, control_weight=2.0)
    assert dyn.B.shape == (9, 3) and torch.equal(dyn.R, 2.0 * torch.eye(3, dtype=F64))
    gen = torch.Generator().manual_seed(0)
    p = torch.rand(5, 3, generator=gen, dtype=F64)
    u = torch.randn(5, 3, generator=gen, dtype=F64)
    origins = torch.rand(3, 3, generator=gen, dtype=F64)
    x = frame_coordinates(p, origins, rot)
    x_next = frame_coordinates(p + 0.1 * u, origins, rot)  # independent: move the tool
    torch.testing.assert_close(dyn.step(x, u), x_next)


def test_frame_to_joint_action_reaches_the_tool_target() -> None:
    pytest.importorskip("pytorch_kinematics")
    from torch_eioc.features import FrameToJointAction, TaskFrameFeatures
    from torch_eioc.sim.arm import KinematicArm

    arm = KinematicArm.from_asset("iiwa7", dtype=F64, dt=0.1)
    features = TaskFrameFeatures(arm, 1, frames_at=7)
    action = FrameToJointAction(features, ik_iters=8, max_speed=0.5)
    obs = torch.cat([arm.q_home, torch.zeros(3, dtype=F64)]).expand(2, 10)
    u = torch.tensor([[0.2, -0.1, 0.05], [3.0, 0.0, 0.0]], dtype=F64)
    q = action(obs, features(obs), u)
    reached = arm.fk(q) - arm.fk(arm.q_home)
    torch.testing.assert_close(reached[0], 0.1 * u[0], rtol=0, atol=1e-5)
    torch.testing.assert_close(
        reached[1], torch.tensor([0.05, 0.0, 0.0], dtype=F64), rtol=0, atol=1e-5
    )


def _random_blocks(n_comp: int, n_frames: int, gen: torch.Generator) -> QuadraticCostToGo:
    dim = 3 * n_frames + 1
    blocks = (3,) * n_frames + (1,)
    mean = 0.3 * torch.randn(n_comp, dim, generator=gen, dtype=F64)
    mean[:, -1] = torch.rand(n_comp, generator=gen, dtype=F64)
    a = torch.randn(n_comp, dim, dim, generator=gen, dtype=F64)
    cov = 0.08 * (a @ a.transpose(-1, -2)) / dim + 0.04 * torch.eye(dim, dtype=F64)
    weights = torch.rand(n_comp, generator=gen, dtype=F64) + 0.1
    return QuadraticCostToGo.from_moments(
        mean, cov, weights, mode_index=torch.tensor([0, 0, 1, 1])[:n_comp], blocks=blocks
    )


def test_task_parameterised_ensemble_is_the_product_of_frame_gaussians() -> None:
    from scipy.stats import multivariate_normal

    gen = torch.Generator().manual_seed(1)
    comps = _random_blocks(4, 3, gen)
    tp = task_parameterised_ensemble(CostToGoEnsemble(comps), 3, null_precision=1e-7)
    assert tp.n_modes == 2 and torch.equal(tp.components.mode_index, comps.mode_index)
    torch.testing.assert_close(tp.components.log_weights(), comps.log_weights())
    origins = torch.tensor([[0.2, -0.1, 0.0], [-0.3, 0.2, 0.1], [0.1, 0.4, -0.2]], dtype=F64)
    p = 0.4 * torch.randn(6, 3, generator=gen, dtype=F64)
    phase = torch.rand(6, 1, generator=gen, dtype=F64)
    x = torch.cat([frame_coordinates(p, origins), phase], -1)  # (6, 10)
    got = tp.component_costs(x).detach().numpy()  # (6, K)
    # independent oracle: Σ_j log N(p; o_j + μ_j, S_j), normalised over p on a 3-D grid
    cov = comps.covariance().detach().numpy()
    mean = comps.mean.detach().numpy()
    axis = np.linspace(-3.0, 3.0, 121)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    cell = (axis[1] - axis[0]) ** 3
    want = np.zeros_like(got)
    for k in range(4):
        frames = [
            multivariate_normal(origins[j].numpy() + mean[k, 3 * j : 3 * j + 3],
                                cov[k, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3])
            for j in range(3)
        ]  # fmt: skip
        log_grid = sum(f.logpdf(grid) for f in frames)
        log_z = np.log(np.exp(log_grid - log_grid.max()).sum() * cell) + log_grid.max()
        log_p = sum(f.logpdf(p.numpy()) for f in frames) - log_z
        log_phase = multivariate_normal(mean[k, 9], cov[k, 9, 9]).logpdf(phase.numpy()[:, 0])
        want[:, k] = -(log_p + log_phase)
    offset = got - want  # one constant for every component and point
    np.testing.assert_allclose(offset, np.full_like(offset, offset.mean()), atol=1e-6)


def test_task_parameterised_ensemble_needs_frame_blocks() -> None:
    gen = torch.Generator().manual_seed(2)
    full = QuadraticCostToGo.from_moments(
        torch.zeros(1, 7, dtype=F64), torch.eye(7, dtype=F64)[None] + 0.1
    )
    with pytest.raises(ValueError, match="block-diagonal"):
        task_parameterised_ensemble(CostToGoEnsemble(full), 2)
    with pytest.raises(ValueError, match="n_frames"):
        task_parameterised_ensemble(CostToGoEnsemble(_random_blocks(2, 2, gen)), 1)


def test_shrink_covariance_by_hand() -> None:
    cov = torch.tensor(
        [[4.0, 1.0, 0.5, 0.2], [1.0, 2.0, 0.3, 0.1], [0.5, 0.3, 1.0, 0.4], [0.2, 0.1, 0.4, 3.0]],
        dtype=F64,
    )
    got = shrink_covariance(cov, 0.25, blocks=(2, 2))
    want = 0.75 * cov + 0.25 * torch.diag(torch.tensor([3.0, 3.0, 2.0, 2.0], dtype=F64))
    torch.testing.assert_close(got, want)
    whole = shrink_covariance(cov, 1.0)
    torch.testing.assert_close(whole, 2.5 * torch.eye(4, dtype=F64))
    fitted = QuadraticCostToGo.from_moments(
        torch.zeros(1, 4, dtype=F64), cov[None], reg=0.1, blocks=(2, 2), shrinkage=0.25
    )
    masked = want.clone()
    masked[:2, 2:] = masked[2:, :2] = 0.0
    torch.testing.assert_close(
        fitted.covariance()[0].detach(), masked + 0.1 * torch.eye(4, dtype=F64)
    )
    with pytest.raises(ValueError, match="shrinkage"):
        shrink_covariance(cov, 1.5)


def _two_frame_demos(gen: torch.Generator) -> tuple[Demonstrations, torch.Tensor]:
    """Tool paths towards one of two landmarks, in two frames (6 features)."""
    n, steps = 8, 24
    mode = torch.arange(n) % 2
    origins = 0.3 * torch.randn(n, 2, 3, generator=gen, dtype=F64)
    s = torch.linspace(0, 1, steps + 1, dtype=F64)[None, :, None]
    start = 0.05 * torch.randn(n, 1, 3, generator=gen, dtype=F64)
    goal = origins[torch.arange(n), mode].unsqueeze(1)
    tool = (
        start + s * (goal - start) + 0.003 * torch.randn(n, steps + 1, 3, generator=gen, dtype=F64)
    )
    x = frame_coordinates(tool, origins.unsqueeze(1))
    return Demonstrations(states=x, fps=10.0), mode


def _off_block(precision: torch.Tensor, blocks: tuple[int, ...]) -> torch.Tensor:
    labels = torch.repeat_interleave(torch.arange(len(blocks)), torch.tensor(blocks))
    return precision[:, labels[:, None] != labels[None, :]]


@pytest.mark.parametrize("estimator", ["maxent", "passive_weighted", "exact"])
def test_precision_stays_block_diagonal_through_fit_em_and_finetuning(estimator) -> None:
    gen = torch.Generator().manual_seed(0)
    demos, mode = _two_frame_demos(gen)
    blocks = (3, 3, 1)
    cfg = EIOCConfig(
        n_modes=2,
        state_trees=3,
        min_leaf=8,
        max_depth=2,
        em_iters=3,
        reg=1e-5,
        phase_feature=True,
        blocks=blocks,
        split_dims=(6,),
        shrinkage=0.5,
        estimator=estimator,
        exact_steps=3,
        dtype="float64",
    )
    learner = EnsembleIOC(cfg)
    dyn = frame_dynamics(2, 0.1)
    ensemble, report = learner.fit(demos, None if estimator == "maxent" else dyn, mode_labels=mode)
    assert report.n_iter >= 1 and torch.equal(
        report.mode_membership, torch.nn.functional.one_hot(mode, 2).bool()
    )
    assert ensemble.components.blocks == blocks
    assert float(_off_block(ensemble.components.precision().detach(), blocks).abs().max()) == 0.0
    # the state-level trees split on the phase only (their own feature 0)
    for forest in report.state_forests:
        assert set(forest.feature.unique().tolist()) <= {-1, 0}
    before = ensemble.components.precision().detach().clone()
    tune = learner.finetune(ensemble, demos, None if estimator == "maxent" else dyn, steps=3)
    after = ensemble.components.precision().detach()
    assert tune.loss[-1] < tune.loss[0] and not torch.equal(before, after)
    assert float(_off_block(after, blocks).abs().max()) == 0.0


def test_learner_options_validate() -> None:
    with pytest.raises(ValueError, match=r"blocks\[1\]"):
        EIOCConfig(blocks=(3, 0))
    with pytest.raises(TypeError, match="split_dims"):
        EIOCConfig(split_dims=4)  # type: ignore[arg-type]
    assert EIOCConfig(blocks=[3, 1]).blocks == (3, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shrinkage"):
        EIOCConfig(shrinkage=-0.1)
    gen = torch.Generator().manual_seed(0)
    demos, mode = _two_frame_demos(gen)
    learner = EnsembleIOC(EIOCConfig(n_modes=2, phase_feature=True, blocks=(3, 3), min_leaf=8))
    with pytest.raises(ValueError, match="blocks must sum"):
        learner.fit(demos, mode_labels=mode)
    learner = EnsembleIOC(EIOCConfig(n_modes=2, min_leaf=8))
    with pytest.raises(ValueError, match="mode_labels"):
        learner.fit(demos, mode_labels=torch.zeros(8, dtype=torch.long))


def test_unnormalised_task_parameterised_costs_are_the_papers_quadratics() -> None:
    gen = torch.Generator().manual_seed(4)
    comps = _random_blocks(4, 3, gen)
    tp = task_parameterised_ensemble(
        CostToGoEnsemble(comps), 3, null_precision=1e-7, normalised=False
    )
    origins = torch.tensor([[0.2, -0.1, 0.0], [-0.3, 0.2, 0.1], [0.1, 0.4, -0.2]], dtype=F64)
    p = 0.4 * torch.randn(6, 3, generator=gen, dtype=F64)
    phase = torch.rand(6, 1, generator=gen, dtype=F64)
    x = torch.cat([frame_coordinates(p, origins), phase], -1)
    got = tp.component_costs(x).detach()  # (6, K)
    # oracle: ½ Σ_j ‖p - o_j - μ_j‖²_{Λ_j} minus its minimum over p (closed form by a
    # least-squares solve in p), plus the phase quadratic; no normaliser
    cov = comps.covariance().detach()
    mean = comps.mean.detach()
    want = torch.empty_like(got)
    for k in range(4):
        lam = [torch.linalg.inv(cov[k, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3]) for j in range(3)]
        centre = [origins[j] + mean[k, 3 * j : 3 * j + 3] for j in range(3)]
        chol = [torch.linalg.cholesky(m) for m in lam]  # Λ = C Cᵀ: ‖v‖²_Λ = ‖Cᵀ v‖²
        a = torch.cat([c.T for c in chol])  # (9, 3)
        b = torch.cat([c.T @ o for c, o in zip(chol, centre, strict=True)])  # (9,)
        best = torch.linalg.lstsq(a, b).solution
        floor = 0.5 * float(((a @ best - b) ** 2).sum())
        quad = sum(
            0.5 * (((c.T @ (p - o).T).T) ** 2).sum(-1) for c, o in zip(chol, centre, strict=True)
        )
        want[:, k] = quad - floor + 0.5 * (phase[:, 0] - mean[k, 9]) ** 2 / cov[k, 9, 9]
    offset = got - want
    torch.testing.assert_close(
        offset, torch.full_like(offset, float(offset.mean())), atol=1e-6, rtol=0
    )
