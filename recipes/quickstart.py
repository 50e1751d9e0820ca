"""Quick start: learn a two-mode cost-to-go ensemble from point-mass demonstrations.

Run with ``make demo`` (or ``python -m recipes.quickstart``). The demonstrations pass an
obstacle on the left or on the right (two latent modes). The learner clusters them into modes
with a random-subspace forest (Algorithm 1), fits local quadratic cost-to-go models per mode and
refines them by EM with the exact passive-dynamics likelihood (Algorithm 2, eq. 7). It prints
how well the modes are recovered and the held-out log-likelihoods.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch

from torch_eioc import (
    EIOCConfig,
    EnsembleIOC,
    adjusted_rand_index,
    append_phase,
    maxent_log_likelihood,
    transition_log_likelihood,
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
        state_trees: Ensemble members per mode (``M_x``).
        em_iters: EM iterations.
        seed: Random seed of the data and the learner.
    """

    n_per_mode: int = 20
    state_trees: int = 10
    em_iters: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate the fields."""
        if self.n_per_mode < 3 or self.state_trees < 1 or self.em_iters < 0:
            raise ValueError(f"invalid QuickstartConfig: {self}")


def main(cfg: QuickstartConfig) -> dict[str, float]:
    """Fit the ensemble and evaluate it on held-out demonstrations.

    Args:
        cfg: Settings.

    Returns:
        ``ari`` (mode recovery, adjusted Rand index), ``exact`` and ``maxent`` (held-out mean
        log-likelihood per transition), ``n_components``, ``seconds`` (fit time).
    """
    gen = torch.Generator().manual_seed(cfg.seed)
    task = PointMassConfig(n_per_mode=cfg.n_per_mode)
    train, modes = point_mass_demonstrations(task, generator=gen)
    test, _ = point_mass_demonstrations(task, generator=gen)
    dynamics = point_mass_dynamics(task)

    learner = EnsembleIOC(
        EIOCConfig(
            n_modes=2,
            state_trees=cfg.state_trees,
            em_iters=cfg.em_iters,
            phase_feature=True,
            dtype="float64",
            seed=cfg.seed,
        )
    )
    ensemble, report = learner.fit(train, dynamics)
    labels = report.mode_membership.long().argmax(1)

    assert test.phase is not None and report.dynamics is not None
    z = append_phase(test.states, test.phase)  # (N, T+1, 3): [x, y, phase]
    x, x_next = z[:, :-1].reshape(-1, 3), z[:, 1:].reshape(-1, 3)
    with torch.no_grad():
        exact = transition_log_likelihood(ensemble, report.dynamics, x, x_next).mean().item()
        maxent = maxent_log_likelihood(ensemble, x_next).mean().item()
    return {
        "ari": adjusted_rand_index(labels, modes),
        "exact": exact,
        "maxent": maxent,
        "n_components": float(ensemble.n_components),
        "seconds": report.timings["total"],
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    result = main(QuickstartConfig(seed=args.seed))
    print(
        f"point mass, 2 latent modes: recovered with ARI {result['ari']:.2f}; "
        f"{int(result['n_components'])} local models fitted in {result['seconds']:.2f} s; "
        f"held-out log-likelihood per transition: exact (eq. 7) {result['exact']:.3f}, "
        f"MaxEnt {result['maxent']:.3f}"
    )
