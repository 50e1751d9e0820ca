from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_eioc import Demonstrations, align_to_phase

F64 = torch.float64


def test_align_matches_numpy_interp(gen):
    eps = [torch.randn(n, 2, generator=gen, dtype=F64) for n in (5, 9, 13)]
    aligned, phase = align_to_phase(eps, 11)
    assert aligned.shape == (3, 11, 2)
    for i, ep in enumerate(eps):
        src = np.linspace(0, 1, ep.shape[0])
        for d in range(2):
            ref = np.interp(phase.numpy(), src, ep[:, d].numpy())
            np.testing.assert_allclose(aligned[i, :, d].numpy(), ref, atol=1e-12)
        torch.testing.assert_close(aligned[i, 0], ep[0], rtol=0, atol=0)
        torch.testing.assert_close(aligned[i, -1], ep[-1], rtol=0, atol=1e-15)


def test_equal_lengths_are_unchanged(gen):
    eps = [torch.randn(6, 3, generator=gen, dtype=F64) for _ in range(4)]
    demos = Demonstrations.from_episodes(eps, [torch.randn(5, 1, generator=gen, dtype=F64)] * 4)
    torch.testing.assert_close(demos.states, torch.stack(eps), rtol=0, atol=1e-15)
    assert demos.horizon == 5 and demos.actions is not None and demos.actions.shape == (4, 5, 1)
    assert demos.lengths.tolist() == [6, 6, 6, 6]


def test_state_pairs(gen):
    states = torch.randn(3, 5, 2, generator=gen, dtype=F64)
    demos = Demonstrations(states)
    x, x_next = demos.state_pairs()
    assert x.shape == (12, 2)
    torch.testing.assert_close(x[4], states[1, 0])
    torch.testing.assert_close(x_next[4], states[1, 1])
    torch.testing.assert_close(demos.phase, torch.linspace(0, 1, 5, dtype=F64))


def test_subset_and_to(gen):
    demos = Demonstrations(
        torch.randn(4, 3, 2, generator=gen, dtype=F64),
        actions=torch.randn(4, 2, 1, generator=gen, dtype=F64),
        extras={"layout": torch.arange(8.0).reshape(4, 2)},
    )
    sub = demos.subset([0, 2])
    assert sub.n_trajectories == 2
    torch.testing.assert_close(sub.extras["layout"], torch.tensor([[0.0, 1.0], [4.0, 5.0]]))
    f32 = demos.to(dtype=torch.float32)
    assert f32.states.dtype == torch.float32 and f32.actions.dtype == torch.float32


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"states must have shape \(N, T\+1, D\)"):
        Demonstrations(torch.zeros(3, 2))
    bad = torch.zeros(2, 4, 2)
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"states must be finite.*index \(1, 2, 0\)"):
        Demonstrations(bad)
    with pytest.raises(ValueError, match=r"actions must have shape \(N, T, Du\) = \(2, 3, Du\)"):
        Demonstrations(torch.zeros(2, 4, 2), actions=torch.zeros(2, 4, 1))
    with pytest.raises(ValueError, match="state_names must have D = 2 names"):
        Demonstrations(torch.zeros(2, 4, 2), state_names=("a",))
    with pytest.raises(ValueError, match=r"states\[1\] must have shape \(L, D\) with L >= 2"):
        Demonstrations.from_episodes([torch.zeros(3, 2), torch.zeros(1, 2)])
    with pytest.raises(ValueError, match="at least one episode"):
        Demonstrations.from_episodes([])
