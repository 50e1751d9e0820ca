"""Quick start: fit a small two-mode cost-to-go ensemble on the point-mass toy set.

Run with ``make demo`` (or ``python -m recipes.quickstart``). Prints the mean exact transition
log-likelihood (eq. 7) and the MaxEnt one of the fitted ensemble on held-out demonstrations.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch

from torch_eioc import (
    CostToGoEnsemble,
    QuadraticCostToGo,
    maxent_log_likelihood,
    transition_log_likelihood,
    weighted_moments,
)
from torch_eioc.sim.point_mass import (
    PointMassConfig,
    point_mass_demonstrations,
    point_mass_dynamics,
)


@dataclass(frozen=True)
class QuickstartConfig:
    """Settings of the quick start.

    Attributes:
        n_per_mode: Training demonstrations per mode.
        n_segments: Components per mode (consecutive phase segments).
        reg: Covariance ridge of the MaxEnt fits.
        seed: Random seed.
    """

    n_per_mode: int = 20
    n_segments: int = 6
    reg: float = 1e-4
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate the fields."""
        if self.n_per_mode < 2 or self.n_segments < 1 or not self.reg > 0:
            raise ValueError(f"invalid QuickstartConfig: {self}")


def main(cfg: QuickstartConfig) -> dict[str, float]:
    """Fit the ensemble and return its held-out log-likelihoods.

    Args:
        cfg: Settings.

    Returns:
        ``{"exact": ..., "maxent": ..., "n_components": ...}`` mean per-transition values.
    """
    gen = torch.Generator().manual_seed(cfg.seed)
    task = PointMassConfig(n_per_mode=cfg.n_per_mode)
    train, modes = point_mass_demonstrations(task, generator=gen)
    test, _ = point_mass_demonstrations(task, generator=gen)
    dynamics = point_mass_dynamics(task)

    # One MaxEnt component per (mode, phase segment): weights are the data fractions (eq. 10).
    x, x_next = train.state_pairs()  # (N T, 2)
    horizon = train.horizon
    segment = (torch.arange(horizon) * cfg.n_segments // horizon).repeat(train.n_trajectories)
    mode = modes.repeat_interleave(horizon)
    group = mode * cfg.n_segments + segment  # (N T,)
    weight = torch.nn.functional.one_hot(group, 2 * cfg.n_segments).to(x.dtype)
    count, mean, cov = weighted_moments(x_next, weight)
    mode_index = torch.arange(2 * cfg.n_segments) // cfg.n_segments
    comps = QuadraticCostToGo.from_moments(
        mean, cov, count / count.sum(), reg=cfg.reg, mode_index=mode_index
    )
    ensemble = CostToGoEnsemble(comps)

    tx, tx_next = test.state_pairs()
    with torch.no_grad():
        exact = transition_log_likelihood(ensemble, dynamics, tx, tx_next).mean().item()
        maxent = maxent_log_likelihood(ensemble, tx_next).mean().item()
    return {"exact": exact, "maxent": maxent, "n_components": float(comps.n_components)}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    result = main(QuickstartConfig(seed=args.seed))
    print(
        f"point-mass toy set, {int(result['n_components'])} components in 2 modes: "
        f"held-out mean log-likelihood per transition: exact (eq. 7) {result['exact']:.3f}, "
        f"MaxEnt {result['maxent']:.3f}"
    )
