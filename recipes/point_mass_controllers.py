"""The policy's controllers side by side on the two-mode point mass: ``"belief"`` vs ``"lqr"``.

Run with ``python -m recipes.point_mass_controllers [--quick]``. One ensemble (two modes, the
phase feature) is fitted on point-mass demonstrations (Algorithm 2); then every controller drives
a batch of simulated episodes ``x' = x + dt·u`` (controls clipped to ``±max_speed``, optional
process noise) from random starts near the origin, for the task's horizon plus a few steps.

Reported per controller: the success rate (at the goal within ``goal_tolerance`` at the end,
having passed a via point), the final distance to the goal, the smoothness of the controls (mean
squared change ``‖u_{t+1} - u_t‖²``) and the latency of one ``select_action`` for the batch
(median, also in dispatch floors measured in the same run, with the thread count).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass
from typing import Any

import torch

from recipes._report import dispatch_floor
from torch_eioc import EIOCConfig, EIOCPolicy, EnsembleIOC
from torch_eioc.sim.point_mass import (
    PointMassConfig,
    point_mass_demonstrations,
    point_mass_dynamics,
)

CONTROLLERS = ("belief", "lqr")


@dataclass(frozen=True)
class ControllersConfig:
    """Settings of the comparison.

    Attributes:
        n_per_mode: Training demonstrations per mode.
        n_episodes: Simulated episodes (one batch).
        extra_steps: Steps after the horizon.
        noise_std: Process noise per step.
        max_speed: Control bound (clipping in the simulation, bounds of the LQR).
        goal_tolerance: Success radius around the goal.
        via_tolerance: Radius around a via point that counts as passing it.
        threads: ``torch.set_num_threads`` value of the timing.
        seed: Random seed.
    """

    n_per_mode: int = 20
    n_episodes: int = 50
    extra_steps: int = 10
    noise_std: float = 0.005
    max_speed: float = 5.0
    goal_tolerance: float = 0.05
    via_tolerance: float = 0.15
    threads: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        """Validate the fields."""
        if self.n_per_mode < 3 or self.n_episodes < 1 or self.extra_steps < 0:
            raise ValueError(f"invalid ControllersConfig: {self}")
        if not (self.noise_std >= 0 and self.max_speed > 0 and self.goal_tolerance > 0):
            raise ValueError(f"invalid ControllersConfig: {self}")
        if self.threads < 1:
            raise ValueError(f"threads must be positive, got {self.threads}")


def main(cfg: ControllersConfig) -> dict[str, dict[str, float]]:
    """Fit once, then run every controller on the same episodes.

    Args:
        cfg: Settings.

    Returns:
        ``{controller: {"success", "final_distance", "smoothness", "latency_s",
        "latency_floors", "threads"}}``.
    """
    torch.set_num_threads(cfg.threads)
    task = PointMassConfig(n_per_mode=cfg.n_per_mode)
    gen = torch.Generator().manual_seed(cfg.seed)
    demos, _ = point_mass_demonstrations(task, generator=gen)
    learner = EnsembleIOC(
        EIOCConfig(n_modes=2, phase_feature=True, dtype="float64", em_iters=3, seed=cfg.seed)
    )
    ensemble, report = learner.fit(demos, point_mass_dynamics(task))
    dynamics = report.dynamics
    assert dynamics is not None
    H, dt = task.horizon, task.dt
    goal = torch.tensor([1.0, 0.0], dtype=torch.float64)
    via = torch.tensor([[0.5, task.detour], [0.5, -task.detour]], dtype=torch.float64)
    bound = torch.full((2,), cfg.max_speed, dtype=torch.float64)
    start = 0.02 * torch.randn(cfg.n_episodes, 2, generator=gen, dtype=torch.float64)
    steps = H + cfg.extra_steps
    noise = cfg.noise_std * torch.randn(
        steps, cfg.n_episodes, 2, generator=gen, dtype=torch.float64
    )
    floor = dispatch_floor()
    results: dict[str, dict[str, float]] = {}
    for name in CONTROLLERS:
        extra: dict[str, Any] = {}
        if name == "lqr":
            extra = {"lqr_horizon": H, "u_lower": -bound, "u_upper": bound}
        policy = EIOCPolicy(ensemble, dynamics, controller=name, **extra)
        policy.reset(batch_size=cfg.n_episodes)
        x, passed, us, times = start.clone(), torch.zeros(cfg.n_episodes, dtype=torch.bool), [], []
        with torch.no_grad():
            for t in range(steps):
                phase = torch.full((cfg.n_episodes, 1), min(t / H, 1.0), dtype=torch.float64)
                obs = torch.cat([x, phase], -1)
                tic = time.perf_counter()
                u = policy.select_action(obs)
                times.append(time.perf_counter() - tic)
                u = u.clamp(-cfg.max_speed, cfg.max_speed)
                us.append(u)
                x = x + dt * u + noise[t]
                passed |= ((x.unsqueeze(1) - via).norm(dim=-1) <= cfg.via_tolerance).any(-1)
        controls = torch.stack(us)
        distance = (x - goal).norm(dim=-1)
        latency = statistics.median(times)
        results[name] = {
            "success": float(((distance <= cfg.goal_tolerance) & passed).double().mean()),
            "final_distance": float(distance.mean()),
            "smoothness": float((controls[1:] - controls[:-1]).square().sum(-1).mean()),
            "latency_s": latency,
            "latency_floors": latency / floor,
            "threads": float(torch.get_num_threads()),
        }
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    config = ControllersConfig(n_per_mode=5, n_episodes=8) if args.quick else ControllersConfig()
    print("| controller | success | final distance | smoothness | latency (floors) |")
    print("|---|---|---|---|---|")
    for key, row in main(config).items():
        print(
            f"| {key} | {row['success']:.2f} | {row['final_distance']:.3f} | "
            f"{row['smoothness']:.4f} | {row['latency_s'] * 1e3:.2f} ms "
            f"({row['latency_floors']:.0f}, {row['threads']:.0f} thread) |"
        )
