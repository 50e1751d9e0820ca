"""Shared fixtures and builders for the torch_eioc tests."""

from __future__ import annotations

import os

import pytest
import torch

from torch_eioc import CostToGoEnsemble, QuadraticCostToGo

os.environ.setdefault("HF_HUB_OFFLINE", "1")
torch.set_num_threads(1)


def random_spd(n: int, dim: int, gen: torch.Generator, dtype=torch.float64, scale=1.0):
    a = torch.randn(n, dim, dim, generator=gen, dtype=dtype)
    return scale * (a @ a.transpose(-1, -2) / dim + 0.3 * torch.eye(dim, dtype=dtype))


def random_components(
    k: int,
    dim: int,
    gen: torch.Generator,
    *,
    dtype=torch.float64,
    n_modes: int = 1,
    n_members: int = 1,
    blocks=None,
    spread: float = 2.0,
) -> QuadraticCostToGo:
    mean = spread * torch.randn(k, dim, generator=gen, dtype=dtype)
    cov = random_spd(k, dim, gen, dtype)
    weights = torch.rand(k, generator=gen, dtype=dtype) + 0.1
    mode_index = torch.arange(k) % n_modes
    member_index = torch.arange(k) % n_members
    return QuadraticCostToGo.from_moments(
        mean,
        cov,
        weights,
        mode_index=mode_index,
        member_index=member_index,
        blocks=blocks,
    )


def random_ensemble(k, dim, gen, **kw) -> CostToGoEnsemble:
    return CostToGoEnsemble(random_components(k, dim, gen, **kw))


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


class _MethodCall(torch.nn.Module):
    def __init__(self, module: torch.nn.Module, method: str) -> None:
        super().__init__()
        self.module = module
        self.method = method

    def forward(self, *args):
        return getattr(self.module, self.method)(*args)


def call_with_params(module: torch.nn.Module, method: str, params: dict, *args):
    """Call ``module.method(*args)`` with some parameters replaced (for gradcheck)."""
    wrapper = _MethodCall(module, method)
    return torch.func.functional_call(
        wrapper, {f"module.{k}": v for k, v in params.items()}, args, strict=False
    )
