"""Estimator ablation on the pendulum (issue: passive dynamics that matter; Fig. 10's claim).

For every estimator of the learner — MEIOC (MaxEnt, no dynamics), ``"passive_weighted"`` (the
original study's estimator, the default with dynamics) and ``"exact"`` (passive-weighted, then
L-BFGS on the exact eq. (7) likelihood) — with and without EM, and every ensemble size ``M``,
the cost map's Pearson and Spearman correlations with the value-iteration cost-to-go (discounts
0.999 and 0.99, quadratic cost ``θ̃² + 0.1 θ̇² + 0.01 u²`` of
:func:`~torch_eioc.sim.pendulum.pendulum_cost`), the mean exact log-likelihood per pair and the
fit time, on three data sets:

- ``generated``: the recipe's own demonstrations (``recipes/pendulum.py``'s data);
- ``yin2016``: the original authors' demonstrations (first 150 trajectories, 100 pairs each,
  state noise 0.02 from ``numpy.random.default_rng(0)``);
- ``yin2016-sampler``: the same with the original's pair sampler (40 random pairs per
  trajectory; pairs with a state outside ``θ ∈ [0, 2π], θ̇ ∈ [−10, 10]`` dropped).

Totally random trees (``n_candidates = 1``), ``max_depth = 3``, ``min_leaf = 5`` as the original.
A ``σ²`` sweep of ``Σ0 = σ² B Bᵀ + floor·I`` at the largest ``M`` shows how sharp the passive
weights should be. Run ``python -m recipes.pendulum_ablation`` (results in
``results/pendulum/ablation.md``) or ``--quick`` for a CI-sized run.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from recipes.pendulum import periodic_ensemble, wrapped_states
from torch_eioc import Demonstrations, EIOCConfig, EnsembleIOC, PassiveDynamics
from torch_eioc.dynamics import transition_log_likelihood
from torch_eioc.sim import pendulum as pend

__all__ = ["AblationConfig", "AblationRow", "main", "quick_config", "render"]

_REPO = Path(__file__).resolve().parents[1]
_DATASETS = ("generated", "yin2016", "yin2016-sampler")
_VARIANTS = ("MEIOC", "passive_weighted", "exact")


@dataclass(frozen=True)
class AblationConfig:
    """Settings of the ablation.

    Attributes:
        out_dir: Directory of ``ablation.md`` and ``ablation.json``.
        members: Ensemble sizes ``M``.
        em_iters: EM iteration counts compared (``0`` and ``5`` in the issue).
        variants: Estimators: ``"MEIOC"``, ``"passive_weighted"``, ``"exact"``.
        datasets: Data sets, see the module docs.
        sigma2: ``σ²`` of ``Σ0`` of the main rows.
        floor: Ridge of ``Σ0``.
        sweep: ``σ²`` values of the sweep (passive-weighted, no EM, largest ``M``).
        exact_steps: L-BFGS iterations of the ``"exact"`` estimator.
        n_train: Training trajectories; ``horizon`` pairs each.
        horizon: Pairs per trajectory.
        noise_std: State noise of the training data.
        vi_n: Value-iteration grid nodes per axis (the test states of the maps).
        seed: Seed of everything.
        threads: ``torch.set_num_threads`` (``None``: leave as is).
    """

    out_dir: str = "results/pendulum"
    members: tuple[int, ...] = (5, 10, 20, 30, 50, 75)
    em_iters: tuple[int, ...] = (0, 5)
    variants: tuple[str, ...] = _VARIANTS
    datasets: tuple[str, ...] = _DATASETS
    sigma2: float = 0.1
    floor: float = 3e-4
    sweep: tuple[float, ...] = (3.0, 1.0, 0.3, 0.1, 0.03)
    exact_steps: int = 10
    n_train: int = 150
    horizon: int = 100
    noise_std: float = 0.02
    vi_n: int = 51
    seed: int = 0
    threads: int | None = 1

    def __post_init__(self) -> None:
        """Validate the fields.

        Raises:
            ValueError: Naming the first invalid field.
        """
        if not self.members or any(m < 1 for m in self.members):
            raise ValueError(f"members must be ints >= 1, got {self.members}")
        if not self.em_iters or any(e < 0 for e in self.em_iters):
            raise ValueError(f"em_iters must be ints >= 0, got {self.em_iters}")
        if not set(self.variants) <= set(_VARIANTS) or not self.variants:
            raise ValueError(f"variants must be a subset of {_VARIANTS}, got {self.variants}")
        if not set(self.datasets) <= set(_DATASETS) or not self.datasets:
            raise ValueError(f"datasets must be a subset of {_DATASETS}, got {self.datasets}")
        for name in ("sigma2", "floor", "noise_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if any(not s > 0 for s in self.sweep):
            raise ValueError(f"sweep must hold positive values, got {self.sweep}")
        if self.n_train < 2 or self.horizon < 1 or self.vi_n < 3 or self.exact_steps < 0:
            raise ValueError(
                "n_train >= 2, horizon >= 1, vi_n >= 3 and exact_steps >= 0 are required, got "
                f"{self.n_train}, {self.horizon}, {self.vi_n}, {self.exact_steps}"
            )


def quick_config(**overrides: object) -> AblationConfig:
    """A CI-sized configuration (a few seconds)."""
    base = AblationConfig(
        out_dir="results/pendulum-ablation-quick",
        members=(3,),
        em_iters=(0, 1),
        sweep=(1.0,),
        exact_steps=3,
        n_train=20,
        horizon=40,
        vi_n=15,
    )
    return replace(base, **overrides)  # type: ignore[arg-type]


@dataclass
class AblationRow:
    """One fit and its scores."""

    dataset: str
    variant: str
    members: int
    em_iters: int
    sigma2: float | None
    pearson: float
    pearson_99: float
    spearman: float
    log_likelihood: float
    fit_seconds: float


def _datasets(cfg: AblationConfig, params: pend.PendulumParams) -> dict[str, Demonstrations]:
    out: dict[str, Demonstrations] = {}
    if "generated" in cfg.datasets:
        vi = pend.value_iteration(
            params, pend.ValueIterationConfig(n_theta=cfg.vi_n, n_omega=cfg.vi_n, progress=False)
        )
        train, _ = pend.generate_demonstrations(
            params, vi, n_trajectories=cfg.n_train + 1, horizon=cfg.horizon,
            noise_std=cfg.noise_std, n_train=cfg.n_train,
            generator=torch.Generator().manual_seed(cfg.seed),
        )  # fmt: skip
        out["generated"] = train
    if {"yin2016", "yin2016-sampler"} & set(cfg.datasets):
        states = pend.load_yin2016_demonstrations(_REPO / "tests/fixtures/pendulum-yin2016")
        states = states[: cfg.n_train, : cfg.horizon + 1]
        rng = np.random.default_rng(cfg.seed)
        states = states + torch.from_numpy(cfg.noise_std * rng.standard_normal(states.shape))
        if "yin2016" in cfg.datasets:
            out["yin2016"] = Demonstrations(states=states)
        if "yin2016-sampler" in cfg.datasets:
            n_pick = min(40, cfg.horizon)
            pick = torch.from_numpy(
                np.stack([rng.choice(cfg.horizon, n_pick, replace=False) for _ in states])
            )  # (N, 40)
            index = pick[..., None].expand(-1, -1, 2)
            x = torch.gather(states[:, :-1], 1, index).reshape(-1, 2)
            x_next = torch.gather(states[:, 1:], 1, index).reshape(-1, 2)

            def inside(z: torch.Tensor) -> torch.Tensor:
                return (z[:, 0] >= 0) & (z[:, 0] <= 2 * math.pi) & (z[:, 1].abs() <= 10)

            keep = inside(x) & inside(x_next)
            out["yin2016-sampler"] = Demonstrations(
                states=torch.stack([x[keep], x_next[keep]], dim=1)
            )  # single pairs as one-step trajectories
    return out


def main(cfg: AblationConfig) -> list[AblationRow]:
    """Run the ablation; writes ``ablation.md`` and ``ablation.json`` to ``cfg.out_dir``."""
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    params = pend.PendulumParams()
    truths = {
        g: pend.value_iteration(
            params,
            pend.ValueIterationConfig(
                n_theta=cfg.vi_n, n_omega=cfg.vi_n, discount=g, progress=False
            ),
        )
        for g in (0.999, 0.99)
    }
    vi = truths[0.999]
    theta, omega = torch.meshgrid(vi.theta_grid, vi.omega_grid, indexing="ij")
    grid = wrapped_states(torch.stack([theta, omega], dim=-1).reshape(-1, 2))  # (G, 2)
    rows: list[AblationRow] = []

    def fit(
        name: str, demos: Demonstrations, variant: str, members: int, em: int,
        dyn: PassiveDynamics, sigma2: float | None,
    ) -> None:  # fmt: skip
        eioc = EIOCConfig(
            state_trees=members, n_candidates=1, max_depth=3, min_leaf=5, em_iters=em,
            seed=cfg.seed, exact_steps=cfg.exact_steps,
            estimator="maxent" if variant == "MEIOC" else variant,
        )  # fmt: skip
        start = time.perf_counter()
        ens, _ = EnsembleIOC(eioc).fit(demos, None if variant == "MEIOC" else dyn)
        seconds = time.perf_counter() - start
        with torch.no_grad():
            cost = periodic_ensemble(ens).cost(grid.to(ens.components.mean.dtype)).double()
            x, x_next = demos.state_pairs()
            dtype = ens.components.mean.dtype
            ll = transition_log_likelihood(ens, dyn.to(dtype=dtype), x.to(dtype), x_next.to(dtype))
        rows.append(
            AblationRow(
                dataset=name,
                variant=variant,
                members=members,
                em_iters=em,
                sigma2=sigma2,
                pearson=float(pend.pearson(cost, truths[0.999].value.reshape(-1))),
                pearson_99=float(pend.pearson(cost, truths[0.99].value.reshape(-1))),
                spearman=float(pend.spearman(cost, truths[0.999].value.reshape(-1))),
                log_likelihood=float(ll.mean()),
                fit_seconds=seconds,
            )
        )

    dyn = pend.pendulum_dynamics(params, sigma2=cfg.sigma2, floor=cfg.floor)
    for name, demos in _datasets(cfg, params).items():
        for members in cfg.members:
            for variant in cfg.variants:
                for em in cfg.em_iters:
                    if variant == "exact" and em > 0:
                        continue  # the exact M-step follows the passive-weighted EM
                    fit(name, demos, variant, members, em, dyn,
                        None if variant == "MEIOC" else cfg.sigma2)  # fmt: skip
        for sigma2 in cfg.sweep:
            sweep_dyn = pend.pendulum_dynamics(params, sigma2=sigma2, floor=cfg.floor)
            fit(name, demos, "passive_weighted", max(cfg.members), 0, sweep_dyn, sigma2)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.md").write_text(render(rows, cfg))
    (out / "ablation.json").write_text(
        json.dumps({"config": asdict(cfg), "rows": [asdict(r) for r in rows]}, indent=1)
    )
    return rows


def render(rows: Sequence[AblationRow], cfg: AblationConfig) -> str:
    """Markdown tables: Pearson (γ = 0.999 / 0.99) per dataset x variant x M, then the sweep."""
    lines = [
        f"Pearson of the {cfg.vi_n}x{cfg.vi_n} cost map with value iteration (discount 0.999 / "
        f"0.99), Spearman (0.999), exact log-likelihood per pair, fit seconds. Σ0 = σ² B Bᵀ + "
        f"{cfg.floor:g} I with σ² = {cfg.sigma2:g}; totally random trees, depth 3, min_leaf 5.",
        "",
        "| data | estimator | EM | " + " | ".join(f"M={m}" for m in cfg.members) + " |",
        "|---|---|---|" + "---|" * len(cfg.members),
    ]
    main_rows = [r for r in rows if r.sigma2 in (None, cfg.sigma2)]
    keys = dict.fromkeys((r.dataset, r.variant, r.em_iters) for r in main_rows)
    for data, variant, em in keys:
        cells = []
        for m in cfg.members:
            key = (data, variant, em, m)
            hit = [r for r in main_rows if (r.dataset, r.variant, r.em_iters, r.members) == key]
            cells.append(
                "-" if not hit else
                f"{hit[0].pearson:.3f} / {hit[0].pearson_99:.3f} "
                f"(rho {hit[0].spearman:.2f}, ll {hit[0].log_likelihood:.2f}, "
                f"{hit[0].fit_seconds:.1f} s)"
            )  # fmt: skip
        lines.append(f"| {data} | {variant} | {em} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"σ² sweep (passive-weighted, no EM, M = {max(cfg.members)}): Pearson 0.999 / 0.99.",
        "",
        "| data | " + " | ".join(f"σ²={s:g}" for s in cfg.sweep) + " |",
        "|---|" + "---|" * len(cfg.sweep),
    ]
    for data in dict.fromkeys(r.dataset for r in rows):
        cells = []
        for s in cfg.sweep:
            hit = [r for r in rows if r.dataset == data and r.sigma2 == s
                   and r.variant == "passive_weighted" and r.em_iters == 0
                   and r.members == max(cfg.members)]  # fmt: skip
            cells.append("-" if not hit else f"{hit[-1].pearson:.3f} / {hit[-1].pearson_99:.3f}")
        lines.append(f"| {data} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _parse(argv: Sequence[str] | None = None) -> AblationConfig:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized run")
    parser.add_argument("--out-dir", default=None)
    args = parser.parse_args(argv)
    cfg = quick_config() if args.quick else AblationConfig()
    return cfg if args.out_dir is None else replace(cfg, out_dir=args.out_dir)


if __name__ == "__main__":
    rows = main(_parse())
    print(render(rows, _parse()))
