"""Handwriting style adaptation under a human push (section 6.2.1, Fig. 14) on a 7-DoF arm.

Run ``python -m recipes.handwriting`` (full run, results in ``results/handwriting/``) or
``python -m recipes.handwriting --quick --out-dir DIR`` (a CI-sized run of well under a minute,
without the LeRobot peers).

Pipeline (everything seeded by ``cfg.seed``):

1. **Data.** For every letter of ``cfg.letters`` (the first one, "D", is the task),
   ``n_writers x demos_per_writer`` training and ``held_out_writers x demos_per_writer``
   held-out demonstrations from :func:`~torch_eioc.sim.handwriting.letter_demonstrations`,
   written by the simulated arm (:func:`~torch_eioc.sim.handwriting.record_on_arm`: IK to the
   pen path, joint servo) and saved as LeRobot datasets (``observation.state`` = joints,
   ``observation.environment_state`` = tool tip and pen ``(u, v)`` on the canvas, ``action`` =
   joint targets) under ``out_dir/work/datasets``. Everything below trains from those datasets,
   read back from disk.
2. **Style discovery.** Algorithm 2 with ``S`` modes on the pen's canvas coordinates (computed
   from the recorded joints by forward kinematics) plus the phase; the adjusted Rand index of
   the learner's trajectory modes against the generator's style labels, with k-means on the
   flattened trajectories as the baseline; plus a stress case with strong writer size
   variation.
3. **Reproduction.** For each style, the arm starts at the style's start with the belief on
   that style and writes without a push: DTW to the style's mean demonstration, legibility and
   style of the result, and the end-effector tracking error of the commanded task-space path.
4. **Adaptation (Fig. 14).** The arm starts in style A ("stem-first"); early in the stroke a
   push (randomised magnitude, start, direction) guides the pen the way style B would go
   (right, along the top of the bowl). Success: the finished letter is legible and of style B
   (:class:`~torch_eioc.sim.handwriting.LegibilityCheck`, threshold calibrated on held-out
   demonstrations). The same trials without the push measure whether a policy keeps its
   style when nobody intervenes. Conditions: the EIOC belief policy with a sticky transition
   prior, the spring-like fixed-mode tracker (Fig. 5 left), the uniform-``T`` multi-mode
   behaviour cloner, and LeRobot's ACT (and Diffusion) trained by ``lerobot-train`` on the same
   dataset and run by ``lerobot-eval`` on the ``eioc_handwriting`` env.
5. **Figures.** Fig. 14-style snapshots (reference paths with lightness = mode belief, the
   executed path, the push window) and the belief over time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from recipes._report import jsonable, save_figure
from torch_eioc import (
    Demonstrations,
    EIOCConfig,
    EnsembleIOC,
    ModeBeliefFilter,
    adjusted_rand_index,
    kmeans,
)
from torch_eioc.data.lerobot import load_demonstrations
from torch_eioc.dynamics import LinearDynamics
from torch_eioc.features import ArmTaskFeatures, PhaseEstimator, TaskToJointAction
from torch_eioc.policy import EIOCPolicy
from torch_eioc.sim import handwriting as hw
from torch_eioc.sim.arm import KinematicArm
from torch_eioc.sim.handwriting_env import HandwritingEnv
from torch_eioc.sim.metrics import SuccessRate, dtw_distance, success_rate

__all__ = [
    "HandwritingRecipeConfig",
    "HandwritingReport",
    "main",
    "quick_config",
    "render_table",
]

_REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class HandwritingRecipeConfig:
    """Settings of the handwriting recipe (defaults: the full run).

    Attributes:
        out_dir: Directory of the figures, ``table.md`` and ``metrics.json`` (relative paths
            are taken from the current directory); the LeRobot datasets and the peers'
            checkpoints and logs go to its ``work/`` folder (not versioned).
        arm: Shipped arm, ``"iiwa7"`` or ``"panda"``.
        letters: Letters written and used for style discovery; the first is the adaptation
            task (its styles 0 and 1 are A and B).
        n_writers: Simulated writers of the training set.
        demos_per_writer: Demonstrations per writer.
        held_out_writers: Writers of the held-out set (legibility calibration).
        horizon: Transitions ``T`` per demonstration.
        fps: Control frequency (the arm's ``dt = 1 / fps``).
        episode_steps: Steps of a reproduction / adaptation episode (``>= horizon``).
        n_repro: Reproduction episodes per style.
        n_trials: Randomised adaptation trials per condition.
        push_magnitude: Range (m) of the push magnitude, uniform.
        push_start: Range of the push's first step, uniform over the integers.
        push_duration: Steps of the push.
        push_angle: Half-range (degrees) of the push direction around ``+u``, uniform.
        start_std: Standard deviation (m) of the initial pen offset on the canvas.
        legibility_margin: Margin of the legibility threshold over the held-out demonstrations.
        stickiness: Diagonal of the sticky transition prior.
        prior_a: Initial belief in style A (the rest spread over the other styles).
        state_trees: State-level trees per mode ``M_x``.
        min_leaf: Minimum state pairs per leaf.
        max_depth: Depth of the state-level trees.
        em_iters: EM iterations.
        reg: Covariance ridge.
        noise_scale: ``σ²`` of the passive noise of the pen integrator.
        ik_iters: DLS steps per action of the EIOC policy's action map.
        ik_damping: DLS damping (m) of the action map.
        phase: Phase feature of the EIOC policies: ``"clock"`` (``min(t / T, 1)``) or
            ``"progress"`` (the library's ``PhaseEstimator`` along the mean paths).
        progress_row: Also run the EIOC belief policy with the other phase (a table row).
        reuse_peers: Read the peers' results from an earlier run's ``work/peers`` (same
            configuration) instead of training and evaluating them again.
        size_stress: Writer log-scale std of the style-discovery stress case (0: skip it).
        peers: LeRobot peers trained with ``lerobot-train``: ``"act"`` and/or ``"diffusion"``.
        act_steps: Training steps of ACT.
        diffusion_steps: Training steps of Diffusion.
        peer_batch: Batch size of the peers' training.
        peer_eval_batch: ``--eval.batch_size`` of ``lerobot-eval``.
        seed: Seed of the data, the fits and the trials.
        threads: ``torch.set_num_threads`` for the run (``None``: leave as is).
    """

    out_dir: str = "results/handwriting"
    arm: str = "iiwa7"
    letters: tuple[str, ...] = ("D", "O", "U")
    n_writers: int = 60
    demos_per_writer: int = 2
    held_out_writers: int = 20
    horizon: int = 100
    fps: int = 20
    episode_steps: int = 130
    n_repro: int = 20
    n_trials: int = 50
    push_magnitude: tuple[float, float] = (0.015, 0.03)
    push_start: tuple[int, int] = (6, 12)
    push_duration: int = 10
    push_angle: float = 15.0
    start_std: float = 0.001
    legibility_margin: float = 1.5
    stickiness: float = 0.9
    prior_a: float = 0.98
    state_trees: int = 5
    min_leaf: int = 20
    max_depth: int = 4
    em_iters: int = 3
    reg: float = 1e-6
    noise_scale: float = 1.0
    ik_iters: int = 2
    ik_damping: float = 0.01
    phase: str = "clock"
    progress_row: bool = True
    reuse_peers: bool = False
    size_stress: float = 0.3
    peers: tuple[str, ...] = ("act", "diffusion")
    act_steps: int = 3000
    diffusion_steps: int = 2000
    peer_batch: int = 32
    peer_eval_batch: int = 10
    seed: int = 0
    threads: int | None = 1

    def __post_init__(self) -> None:
        """Validate the fields; the message names the bad one."""
        if not self.letters or any(letter not in hw.LETTERS for letter in self.letters):
            raise ValueError(
                f"letters must be keys of LETTERS {sorted(hw.LETTERS)}, got {self.letters}"
            )
        if self.arm not in ("iiwa7", "panda"):
            raise ValueError(f"arm must be 'iiwa7' or 'panda', got {self.arm!r}")
        for name in ("n_writers", "demos_per_writer", "held_out_writers", "n_repro", "n_trials",
                     "push_duration", "state_trees", "min_leaf", "fps", "peer_batch",
                     "peer_eval_batch"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.horizon < 2 or self.episode_steps < self.horizon:
            raise ValueError(
                f"horizon must be >= 2 and episode_steps >= horizon, got {self.horizon} and "
                f"{self.episode_steps}"
            )
        lo, hi = self.push_magnitude
        if not 0 < lo <= hi:
            raise ValueError(
                f"push_magnitude must be a range 0 < lo <= hi, got {self.push_magnitude}"
            )
        s0, s1 = self.push_start
        if not 0 <= s0 <= s1 or s1 + self.push_duration >= self.horizon:
            raise ValueError(f"push_start must be a range inside the stroke, got {self.push_start}")
        if not 0.0 < self.prior_a < 1.0 or not 0.0 <= self.stickiness <= 1.0:
            raise ValueError(f"prior_a must be in (0, 1) and stickiness in [0, 1], got {self}")
        if self.phase not in ("clock", "progress"):
            raise ValueError(f"phase must be 'clock' or 'progress', got {self.phase!r}")
        unknown = sorted(set(self.peers) - {"act", "diffusion"})
        if unknown:
            raise ValueError(f"peers must be among ('act', 'diffusion'), got {unknown}")


def quick_config(**overrides: Any) -> HandwritingRecipeConfig:
    """A CI-sized configuration (well under a minute, no LeRobot peers).

    Args:
        **overrides: Fields to change.

    Returns:
        The configuration.
    """
    base = HandwritingRecipeConfig(
        out_dir="results/handwriting-quick",
        letters=("D",),
        n_writers=6,
        held_out_writers=3,
        horizon=30,
        episode_steps=36,
        n_repro=2,
        n_trials=4,
        push_start=(3, 5),
        push_duration=5,
        push_magnitude=(0.02, 0.03),
        state_trees=2,
        min_leaf=10,
        em_iters=1,
        progress_row=False,
        size_stress=0.0,
        peers=(),
    )
    return replace(base, **overrides)


# ---------------------------------------------------------------------------- results
@dataclass
class DiscoveryRow:
    """Style discovery on one data set.

    Attributes:
        name: Data set name (the letter, or the stress case).
        n_demos: Number of demonstrations.
        n_styles: Number of styles.
        ari_eioc: ARI of the learner's trajectory modes.
        ari_kmeans: ARI of k-means on the flattened trajectories.
        seconds: Fit time of the learner.
    """

    name: str
    n_demos: int
    n_styles: int
    ari_eioc: float
    ari_kmeans: float
    seconds: float


@dataclass
class ReproductionRow:
    """Reproduction of one style without a push.

    Attributes:
        style: Style name.
        episodes: Number of episodes.
        dtw_mean: Mean DTW (m) of the written path to the style's mean demonstration.
        dtw_demos: The same for the held-out demonstrations of that style (reference).
        correct: Rate of legible letters of this style, with its Wilson interval.
        tracking_mean: Mean end-effector error (m) to the commanded task-space target.
        tracking_max: Largest such error (m).
    """

    style: str
    episodes: int
    dtw_mean: float
    dtw_demos: float
    correct: SuccessRate
    tracking_mean: float
    tracking_max: float


@dataclass
class AdaptationRow:
    """One condition of the adaptation experiment.

    Attributes:
        name: Condition name.
        adapted: Pushed trials ending in a legible style-B letter.
        kept: The same trials without the push ending in a legible style-A letter.
        legible_push: Pushed trials ending in any legible letter.
        via: How the trials ran (``"env loop"`` or ``"lerobot-eval"``).
        seconds: Wall time of the trials (and training, for the peers).
        notes: Settings.
    """

    name: str
    adapted: SuccessRate
    kept: SuccessRate | None
    legible_push: SuccessRate | None
    via: str
    seconds: float
    notes: str = ""


@dataclass
class HandwritingReport:
    """Everything the recipe measured.

    Attributes:
        config: The configuration.
        discovery: Style discovery rows.
        reproduction: Reproduction rows (one per style of the task letter).
        adaptation: Adaptation rows (one per condition).
        threshold: The calibrated legibility threshold (m).
        files: Written files.
        timings: Seconds per stage.
    """

    config: HandwritingRecipeConfig
    discovery: list[DiscoveryRow] = field(default_factory=list)
    reproduction: list[ReproductionRow] = field(default_factory=list)
    adaptation: list[AdaptationRow] = field(default_factory=list)
    threshold: float = math.nan
    files: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------- data
@dataclass
class _LetterData:
    letter: str
    root: Path
    repo_id: str
    pen: torch.Tensor  # (N, T+1, 2) canvas, from FK of the joints read back from the dataset
    style: torch.Tensor  # (N,)
    held_pen: torch.Tensor  # (M, T+1, 2) held-out, executed by the arm
    held_style: torch.Tensor  # (M,)


def _arm(cfg: HandwritingRecipeConfig) -> KinematicArm:
    return KinematicArm.from_asset(cfg.arm, dtype=F64, dt=1.0 / cfg.fps, tool_offset=(0, 0, 0.1))


def _letters(
    cfg: HandwritingRecipeConfig, letter: str, writers: int, gen: torch.Generator, **kw: Any
) -> hw.LetterDemos:
    task = hw.HandwritingConfig(
        letter=letter,
        n_writers=writers,
        demos_per_writer=cfg.demos_per_writer,
        horizon=cfg.horizon,
        fps=cfg.fps,
        **kw,
    )
    return hw.letter_demonstrations(task, generator=gen)


def _data(
    cfg: HandwritingRecipeConfig, arm: KinematicArm, canvas: hw.Canvas, out: Path
) -> list[_LetterData]:
    """Write every letter's training set as a LeRobot dataset and read it back."""
    gen = torch.Generator().manual_seed(cfg.seed)
    root_dir = out / "work" / "datasets"
    if root_dir.exists():
        shutil.rmtree(root_dir)
    root_dir.mkdir(parents=True)
    result = []
    for letter in cfg.letters:
        train = hw.record_on_arm(arm, _letters(cfg, letter, cfg.n_writers, gen), canvas=canvas)
        held = hw.record_on_arm(
            arm, _letters(cfg, letter, cfg.held_out_writers, gen), canvas=canvas
        )
        repo_id = f"local/handwriting_{letter}"
        root = root_dir / f"handwriting_{letter}"
        hw.save_handwriting_dataset(train, arm, root, repo_id=repo_id)
        back = load_demonstrations(repo_id, root=root, extra_keys=("style",), dtype=F64)
        with torch.no_grad():  # the learner sees the pen by FK of the stored joints
            pen = _features(arm, canvas, None)(back.states)
        result.append(
            _LetterData(
                letter,
                root,
                repo_id,
                pen,
                back.extras["style"],
                held.pen[..., :2],
                held.letters.style,
            )
        )
    return result


# ---------------------------------------------------------------------------- learner
def _dynamics(cfg: HandwritingRecipeConfig) -> LinearDynamics:
    """The pen as a velocity-controlled integrator on the canvas, ``x' = x + dt·u``."""
    eye = torch.eye(2, dtype=F64)
    return LinearDynamics(eye, eye / cfg.fps, eye, sigma2=cfg.noise_scale, floor=1e-8)


def _fit(cfg: HandwritingRecipeConfig, pen: torch.Tensor, n_modes: int) -> tuple[Any, Any, float]:
    learner = EnsembleIOC(
        EIOCConfig(
            n_modes=n_modes,
            phase_feature=True,
            dtype="float64",
            state_trees=cfg.state_trees,
            min_leaf=cfg.min_leaf,
            max_depth=cfg.max_depth,
            em_iters=cfg.em_iters,
            reg=cfg.reg,
            seed=cfg.seed,
        )
    )
    t0 = time.perf_counter()
    ensemble, report = learner.fit(Demonstrations(states=pen, fps=float(cfg.fps)), _dynamics(cfg))
    return ensemble, report, time.perf_counter() - t0


def _discovery_row(
    cfg: HandwritingRecipeConfig, name: str, pen: torch.Tensor, style: torch.Tensor
) -> tuple[DiscoveryRow, Any, Any]:
    n_styles = int(style.max()) + 1
    ensemble, report, seconds = _fit(cfg, pen, n_styles)
    labels = report.mode_membership.long().argmax(1)
    km = kmeans(
        pen.reshape(pen.shape[0], -1), n_styles, generator=torch.Generator().manual_seed(cfg.seed)
    )
    row = DiscoveryRow(
        name,
        int(pen.shape[0]),
        n_styles,
        adjusted_rand_index(labels, style),
        adjusted_rand_index(km.labels, style),
        seconds,
    )
    return row, ensemble, report


# ---------------------------------------------------------------------------- rollouts
@dataclass
class _Rollout:
    pen: torch.Tensor  # (B, L+1, 2) canvas
    error: torch.Tensor  # (B, L) distance (m) of the reached tool tip to the commanded target
    phase: torch.Tensor  # (B, L) the policy's phase feature
    belief: torch.Tensor  # (B, L, S)
    active: torch.Tensor  # (B, L) push active at the step
    pushes: list[dict[str, Any]]  # the episode's push of every trial
    legible: torch.Tensor  # (B,) bool, judged by the env
    style: torch.Tensor  # (B,) long, nearest style, judged by the env
    success: torch.Tensor  # (B,) bool, the env's is_success


@dataclass
class _Task:
    """The learned task: ensemble, dynamics, mode -> style map and reference paths."""

    arm: KinematicArm
    canvas: hw.Canvas
    ensemble: Any
    dynamics: Any  # phase-augmented
    mode_style: torch.Tensor  # (S,) style of every learned mode
    style_mode: torch.Tensor  # (S,) learned mode of every style
    mean_paths: torch.Tensor  # (S, T+1, 2) mean demonstration of every style


class _Recorder(nn.Module):
    """The action map, keeping the last task features and tool target (for the metrics)."""

    def __init__(self, inner: TaskToJointAction) -> None:
        super().__init__()
        self.inner = inner
        self.features: torch.Tensor | None = None
        self.target: torch.Tensor | None = None

    def forward(
        self, obs: torch.Tensor, features: torch.Tensor, control: torch.Tensor
    ) -> torch.Tensor:
        self.features = features.detach()
        self.target = self.inner.tool_target(obs, features, control).detach()
        action: torch.Tensor = self.inner(obs, features, control)
        return action


class _ClockPhase(nn.Module):
    """Features whose phase is the observation's last entry (``min(t / T, 1)``, the step clock)."""

    def __init__(self, features: ArmTaskFeatures) -> None:
        super().__init__()
        self.features = features

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.features(obs[..., :-1], phase=obs[..., -1])
        return out


def _features(arm: KinematicArm, canvas: hw.Canvas, paths: torch.Tensor | None) -> ArmTaskFeatures:
    """Joints -> pen ``(u, v)`` on the canvas (FK), plus the progress phase along ``paths``."""
    origin, rot = canvas.frame()
    phase = None if paths is None else PhaseEstimator(paths)
    return ArmTaskFeatures(arm, origin=origin, rotation=rot, dims=(0, 1), phase=phase)


def _policy(
    cfg: HandwritingRecipeConfig,
    task: _Task,
    controller: str,
    transition: str,
    start_style: int,
    phase: str = "clock",
) -> EIOCPolicy:
    """EIOC policy on joints: ArmTaskFeatures -> belief + eq. (6) -> TaskToJointAction.

    ``phase="clock"``: the phase feature is ``min(t / T, 1)`` (the observation carries it after
    the joints); ``"progress"``: the library's :class:`PhaseEstimator` along the styles' mean
    paths (the observation is the joints only).
    """
    n_modes = task.ensemble.n_modes
    mode_a = int(task.style_mode[start_style])
    prior = torch.full((n_modes,), (1 - cfg.prior_a) / max(n_modes - 1, 1), dtype=F64)
    prior[mode_a] = cfg.prior_a
    belief = ModeBeliefFilter(
        n_modes, transition=transition, stickiness=cfg.stickiness, prior=prior, learnable=False
    )
    features = _features(task.arm, task.canvas, task.mean_paths)
    action = TaskToJointAction(features, hold=0.0, ik_iters=cfg.ik_iters, damping=cfg.ik_damping)
    policy = EIOCPolicy(
        task.ensemble,
        task.dynamics,
        belief_filter=belief,
        controller=controller,
        mode=mode_a if controller == "fixed" else None,
        feature_map=_ClockPhase(features) if phase == "clock" else features,
        action_map=_Recorder(action),
    )
    policy.clock_phase = phase == "clock"  # type: ignore[assignment]
    return policy


def _env_kwargs(
    cfg: HandwritingRecipeConfig, threshold: float, *, success_style: str | None, pushed: bool
) -> dict[str, Any]:
    """Arguments of :class:`HandwritingEnv` (and, by name, of the ``eioc_handwriting`` config)."""
    return {
        "arm": cfg.arm,
        "letter": cfg.letters[0],
        "success_style": success_style,
        "legibility_threshold": threshold,
        "episode_steps": cfg.episode_steps,
        "pen_start_std": cfg.start_std,
        "push_magnitude": cfg.push_magnitude if pushed else (0.0, 0.0),
        "push_start": cfg.push_start,
        "push_duration": cfg.push_duration,
        "push_direction": (1.0, 0.0),
        "push_angle": cfg.push_angle,
        "dt": 1.0 / cfg.fps,
        "tool_offset": (0.0, 0.0, 0.1),
        "render_mode": None,
    }


_ENV_POOL: dict[str, list[HandwritingEnv]] = {}


def _envs(env_kwargs: dict[str, Any], n: int) -> list[HandwritingEnv]:
    """``n`` environments with these arguments, built once and reused (``reset`` re-seeds)."""
    key = json.dumps(env_kwargs, sort_keys=True, default=str)
    pool = _ENV_POOL.setdefault(key, [])
    while len(pool) < n:
        pool.append(HandwritingEnv(**env_kwargs))
    return pool[:n]


def _rollout(
    cfg: HandwritingRecipeConfig,
    policy: EIOCPolicy,
    env_kwargs: dict[str, Any],
    seeds: Sequence[int],
) -> _Rollout:
    """Run the EIOC policy in one :class:`HandwritingEnv` per seed, batched across them.

    The policy reads the joints (``agent_pos``) and returns joint targets (the env's action):
    features by FK + progress phase, mode belief (eq. 13), pen velocity of eq. (6), DLS IK.
    """
    envs = _envs(env_kwargs, len(seeds))
    recorder = policy.action_map
    assert isinstance(recorder, _Recorder)
    arm = recorder.inner.features.arm
    joints, pushes = [], []
    for env, seed in zip(envs, seeds, strict=True):
        obs, info = env.reset(seed=int(seed))
        joints.append(obs["agent_pos"])
        pushes.append(info["intervention"])
    q = torch.as_tensor(np.stack(joints), dtype=F64)  # (B, n)
    policy.reset(q.shape[0])
    pens = [torch.as_tensor(np.stack([e.pen_path[-1] for e in envs]))]
    targets, errors, phases, beliefs, actives = [], [], [], [], []
    infos: list[dict[str, Any]] = []
    clock = bool(getattr(policy, "clock_phase", False))
    for t in range(cfg.episode_steps):
        if clock:
            phase = torch.full((q.shape[0], 1), min(t / cfg.horizon, 1.0), dtype=F64)
            command = policy.select_action(torch.cat([q, phase], -1))  # (B, n) joint targets
        else:
            command = policy.select_action(q)
        assert recorder.target is not None and recorder.features is not None
        joints, infos = [], []
        for env, action in zip(envs, command.numpy(), strict=True):
            obs, _, _, _, info = env.step(action)
            joints.append(obs["agent_pos"])
            infos.append(info)
        q = torch.as_tensor(np.stack(joints), dtype=F64)
        pens.append(torch.as_tensor(np.stack([e.pen_path[-1] for e in envs])))
        targets.append(recorder.target)
        errors.append((arm.fk(q) - recorder.target).norm(dim=-1))
        phases.append(recorder.features[:, -1])
        beliefs.append(policy.belief)
        actives.append(torch.tensor([bool(i["intervention_active"]) for i in infos]))
    styles = list(envs[0].style_names)
    return _Rollout(
        torch.stack(pens, 1),
        torch.stack(errors, 1),
        torch.stack(phases, 1),
        torch.stack(beliefs, 1),
        torch.stack(actives, 1),
        pushes,
        torch.tensor([bool(i["letter_legible"]) for i in infos]),
        torch.tensor([styles.index(i["letter_style"]) for i in infos]),
        torch.tensor([bool(i["is_success"]) for i in infos]),
    )


# ---------------------------------------------------------------------------- experiments
def _task(cfg: HandwritingRecipeConfig, data: _LetterData, ensemble: Any, report: Any) -> _Task:
    labels = report.mode_membership.long().argmax(1)  # (N,)
    n_styles = int(data.style.max()) + 1
    # every style's mode: the mode most of its demonstrations got (and the inverse map)
    counts = torch.zeros(n_styles, ensemble.n_modes, dtype=torch.long)
    counts.index_put_((data.style, labels), torch.ones_like(labels), accumulate=True)
    style_mode = counts.argmax(1)
    mode_style = counts.argmax(0)
    means = torch.stack([data.pen[data.style == s].mean(0) for s in range(n_styles)])
    return _Task(_arm(cfg), hw.Canvas(), ensemble, report.dynamics, mode_style, style_mode, means)


def _reproduction(
    cfg: HandwritingRecipeConfig, task: _Task, data: _LetterData, threshold: float
) -> tuple[list[ReproductionRow], dict[int, _Rollout]]:
    rows, rollouts = [], {}
    names = hw.LETTERS[data.letter]
    seeds = range(cfg.seed + 10_000, cfg.seed + 10_000 + cfg.n_repro)
    for s, name in enumerate(names):
        kwargs = _env_kwargs(cfg, threshold, success_style=name, pushed=False)
        roll = _rollout(cfg, _policy(cfg, task, "belief", "sticky", s, cfg.phase), kwargs, seeds)
        dtw = dtw_distance(roll.pen, task.mean_paths[s])
        held = data.held_pen[data.held_style == s]
        err = roll.error  # (B, L) commanded vs reached, no push here
        rows.append(
            ReproductionRow(
                name,
                cfg.n_repro,
                float(dtw.mean()),
                float(dtw_distance(held, task.mean_paths[s]).mean()),
                success_rate(roll.success),
                float(err.mean()),
                float(err.max()),
            )
        )
        rollouts[s] = roll
    return rows, rollouts


_EIOC_CONDITIONS = (
    ("EIOC, sticky T (belief policy)", "belief", "sticky", None),
    ("fixed-mode tracker (spring, Fig. 5 left)", "fixed", "sticky", None),
    ("uniform T (multi-mode behaviour cloner)", "belief", "uniform", None),
    ("EIOC, sticky T, progress phase (PhaseEstimator)", "belief", "sticky", "progress"),
)


def _adaptation(
    cfg: HandwritingRecipeConfig, task: _Task, threshold: float
) -> tuple[list[AdaptationRow], dict[str, _Rollout]]:
    """Style A start, push towards B; the same trials (same seeds) with and without the push."""
    names = hw.LETTERS[cfg.letters[0]]
    seeds = range(cfg.seed, cfg.seed + cfg.n_trials)
    rows, logs = [], {}
    for name, controller, transition, phase_kind in _EIOC_CONDITIONS:
        phase = cfg.phase if phase_kind is None else phase_kind
        if phase_kind is not None and (phase_kind == cfg.phase or not cfg.progress_row):
            continue
        t0 = time.perf_counter()
        pushed = _rollout(
            cfg,
            _policy(cfg, task, controller, transition, 0, phase),
            _env_kwargs(cfg, threshold, success_style=names[1], pushed=True),
            seeds,
        )
        alone = _rollout(
            cfg,
            _policy(cfg, task, controller, transition, 0, phase),
            _env_kwargs(cfg, threshold, success_style=names[0], pushed=False),
            seeds,
        )
        rows.append(
            AdaptationRow(
                name,
                success_rate(pushed.success),
                success_rate(alone.success),
                success_rate(pushed.legible),
                "env loop",
                time.perf_counter() - t0,
                f"stickiness {cfg.stickiness}, prior {cfg.prior_a} on A"
                if transition == "sticky" and controller == "belief"
                else "",
            )
        )
        if phase_kind is None:
            logs[name] = pushed
    return rows, logs


def main(cfg: HandwritingRecipeConfig) -> HandwritingReport:
    """Run the recipe (see the module docs).

    Args:
        cfg: Settings.

    Returns:
        The :class:`HandwritingReport`; ``table.md``, ``metrics.json`` and the figures are
        written to ``cfg.out_dir``.
    """
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = HandwritingReport(cfg)
    arm, canvas = _arm(cfg), hw.Canvas()
    t0 = time.perf_counter()
    data = _data(cfg, arm, canvas, out)
    report.timings["data"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    fits = {}
    for d in data:
        row, ensemble, fit = _discovery_row(cfg, d.letter, d.pen, d.style)
        report.discovery.append(row)
        fits[d.letter] = (ensemble, fit)
    if cfg.size_stress > 0:
        gen = torch.Generator().manual_seed(cfg.seed + 3)
        letter = cfg.letters[0]
        stress = hw.record_on_arm(
            arm,
            _letters(cfg, letter, cfg.n_writers, gen, scale_std=cfg.size_stress, offset_std=0.02),
            canvas=canvas,
        )
        row, _, _ = _discovery_row(
            cfg,
            f"{letter}, writer size std {cfg.size_stress}",
            stress.pen[..., :2],
            stress.letters.style,
        )
        report.discovery.append(row)
    report.timings["discovery"] = time.perf_counter() - t0

    main_data = data[0]
    task = _task(cfg, main_data, *fits[main_data.letter])
    templates = hw.style_templates(main_data.letter)
    check = hw.LegibilityCheck.calibrate(
        templates, main_data.held_pen, main_data.held_style, margin=cfg.legibility_margin
    )
    report.threshold = check.threshold

    t0 = time.perf_counter()
    report.reproduction, repro = _reproduction(cfg, task, main_data, check.threshold)
    report.timings["reproduction"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    report.adaptation, logs = _adaptation(cfg, task, check.threshold)
    report.timings["adaptation"] = time.perf_counter() - t0
    for peer in cfg.peers:
        t0 = time.perf_counter()
        report.adaptation.append(_peer(cfg, peer, main_data, check.threshold, out))
        report.timings[peer] = time.perf_counter() - t0

    _ENV_POOL.clear()
    report.files += _plots(cfg, task, main_data, data, fits, logs, repro, out)
    (out / "table.md").write_text(render_table(report))
    (out / "metrics.json").write_text(json.dumps(_jsonable(report), indent=2))
    report.files += [str(out / "table.md"), str(out / "metrics.json")]
    return report


# ---------------------------------------------------------------------------- LeRobot peers
_PEER_FLAGS: dict[str, list[str]] = {
    # ACT and Diffusion at the sizes that train on two CPU cores in minutes (shared/notes/peers.md)
    "act": [
        "--policy.type=act",
        "--policy.chunk_size=10",
        "--policy.n_action_steps=10",
        "--policy.dim_model=64",
        "--policy.dim_feedforward=256",
        "--policy.n_heads=4",
        "--policy.n_encoder_layers=2",
        "--policy.n_vae_encoder_layers=2",
        "--policy.optimizer_lr=1e-3",
    ],
    "diffusion": [
        "--policy.type=diffusion",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
        "--policy.n_obs_steps=2",
        "--policy.down_dims=[64,128]",
        "--policy.num_inference_steps=10",
        "--policy.scheduler_warmup_steps=20",
    ],
}
_PEER_NAMES = {"act": "LeRobot ACT", "diffusion": "LeRobot Diffusion"}


def _cli(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"{name} is not installed next to {sys.executable}")
    return found


def _run_cli(args: list[str], log: Path) -> None:
    """Run a LeRobot command line offline on CPU, with this checkout on the import path."""
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
        "PYTHONPATH": os.pathsep.join([str(_REPO), os.environ.get("PYTHONPATH", "")]),
    }
    with log.open("w") as fh:
        proc = subprocess.run(args, env=env, stdout=fh, stderr=subprocess.STDOUT, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{args[0]} failed (exit {proc.returncode}); see {log}")


def _eval_flags(
    cfg: HandwritingRecipeConfig, threshold: float, *, success: str, pushed: bool
) -> list[str]:
    kw = _env_kwargs(cfg, threshold, success_style=success, pushed=pushed)
    lo, hi = kw["push_magnitude"]
    return [
        "--env.type=eioc_handwriting",
        f"--env.arm={cfg.arm}",
        f"--env.fps={cfg.fps}",
        f"--env.episode_length={cfg.episode_steps}",
        f"--env.letter={kw['letter']}",
        f"--env.success_style={success}",
        f"--env.legibility_threshold={threshold!r}",
        f"--env.pen_start_std={cfg.start_std!r}",
        f"--env.push_magnitude=[{lo!r},{hi!r}]",
        f"--env.push_start=[{cfg.push_start[0]},{cfg.push_start[1]}]",
        f"--env.push_duration={cfg.push_duration}",
        f"--env.push_angle={cfg.push_angle!r}",
        "--env.discover_packages_path=torch_eioc.integrations.lerobot",
    ]


def _peer(
    cfg: HandwritingRecipeConfig, peer: str, data: _LetterData, threshold: float, out: Path
) -> AdaptationRow:
    """Train a LeRobot policy with ``lerobot-train`` and run the trials with ``lerobot-eval``."""
    t0 = time.perf_counter()
    work = out / "work" / "peers" / peer
    steps = cfg.act_steps if peer == "act" else cfg.diffusion_steps
    names = hw.LETTERS[data.letter]
    size = " ".join(f.removeprefix("--policy.") for f in _PEER_FLAGS[peer][1:])
    done = all((work / key / "eval_info.json").is_file() for key in ("pushed", "alone"))
    if cfg.reuse_peers and done:
        return AdaptationRow(
            _PEER_NAMES[peer],
            success_rate(_episode_successes(work / "pushed" / "eval_info.json", cfg.n_trials)),
            success_rate(_episode_successes(work / "alone" / "eval_info.json", cfg.n_trials)),
            None,
            "lerobot-train + lerobot-eval",
            json.loads((work / "seconds.json").read_text())
            if (work / "seconds.json").is_file()
            else 0.0,
            f"{steps} steps, batch {cfg.peer_batch}, {size}",
        )
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    _run_cli(
        [
            _cli("lerobot-train"),
            *_PEER_FLAGS[peer],
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={data.repo_id}",
            f"--dataset.root={data.root}",
            f"--output_dir={work / 'train'}",
            f"--steps={steps}",
            f"--batch_size={cfg.peer_batch}",
            f"--save_freq={steps}",
            f"--log_freq={max(steps // 10, 1)}",
            "--num_workers=0",
            f"--seed={cfg.seed}",
            "--wandb.enable=false",
        ],
        work / "train.log",
    )
    model = work / "train" / "checkpoints" / "last" / "pretrained_model"
    flags = {}
    for key, success, pushed in (("pushed", names[1], True), ("alone", names[0], False)):
        _run_cli(
            [
                _cli("lerobot-eval"),
                f"--policy.path={model}",
                "--policy.device=cpu",
                *_eval_flags(cfg, threshold, success=success, pushed=pushed),
                f"--eval.n_episodes={cfg.n_trials}",
                f"--eval.batch_size={min(cfg.peer_eval_batch, cfg.n_trials)}",
                "--eval.use_async_envs=false",
                f"--seed={cfg.seed}",
                f"--output_dir={work / key}",
            ],
            work / f"eval_{key}.log",
        )
        flags[key] = _episode_successes(work / key / "eval_info.json", cfg.n_trials)
    seconds = time.perf_counter() - t0
    (work / "seconds.json").write_text(json.dumps(seconds))
    return AdaptationRow(
        _PEER_NAMES[peer],
        success_rate(flags["pushed"]),
        success_rate(flags["alone"]),
        None,
        "lerobot-train + lerobot-eval",
        seconds,
        f"{steps} steps, batch {cfg.peer_batch}, {size}",
    )


def _episode_successes(path: Path, n: int) -> torch.Tensor:
    """Per-episode successes ``(n,)`` (episode order = seed order) from ``eval_info.json``."""
    info = json.loads(path.read_text())
    successes = [bool(v) for task in info["per_task"] for v in task["metrics"]["successes"]]
    if len(successes) != n:
        raise RuntimeError(f"{path} holds {len(successes)} episodes, expected {n}")
    return torch.tensor(successes)


# ---------------------------------------------------------------------------- output
def _rate(rate: SuccessRate | None) -> str:
    if rate is None:
        return "—"
    ci = f"[{100 * rate.low:.0f}, {100 * rate.high:.0f}]"
    return f"{100 * rate.rate:.0f}% {ci} ({rate.successes}/{rate.trials})"


def render_table(report: HandwritingReport) -> str:
    """The report as markdown tables (style discovery, reproduction, adaptation).

    Args:
        report: A report of :func:`main`.

    Returns:
        Markdown text.
    """
    cfg = report.config
    lines = [
        f"## Handwriting on the simulated {cfg.arm} ({cfg.n_writers} writers x "
        f"{cfg.demos_per_writer}, T = {cfg.horizon} at {cfg.fps} Hz)",
        "",
        "### Style discovery (adjusted Rand index vs the generator's labels)",
        "",
        "| data | demos | styles | EIOC trajectory modes | k-means (flattened) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in report.discovery:
        lines.append(
            f"| {r.name} | {r.n_demos} | {r.n_styles} | {r.ari_eioc:.3f} | {r.ari_kmeans:.3f} |"
        )
    lines += [
        "",
        f"### Reproduction without a push ({report.config.letters[0]}, belief policy started in "
        "the style)",
        "",
        "| style | DTW to mean demo (mm) | held-out demos' DTW (mm) | legible, right style | "
        "tracking error mean / max (mm) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for rp in report.reproduction:
        lines.append(
            f"| {rp.style} | {1e3 * rp.dtw_mean:.2f} | {1e3 * rp.dtw_demos:.2f} | "
            f"{_rate(rp.correct)} | "
            f"{1e3 * rp.tracking_mean:.4f} / {1e3 * rp.tracking_max:.4f} |"
        )
    lo, hi = cfg.push_magnitude
    lines += [
        "",
        "### Adaptation (Fig. 14): start in style A, push towards B "
        f"({1e3 * lo:.0f}-{1e3 * hi:.0f} mm "
        f"over {cfg.push_duration} steps from step {cfg.push_start[0]}-{cfg.push_start[1]}, "
        f"±{cfg.push_angle:.0f}°); {cfg.n_trials} trials, 95% Wilson intervals; legibility "
        f"threshold {1e3 * report.threshold:.1f} mm DTW",
        "",
        "| condition | pushed: legible style B (success) | not pushed: legible style A | "
        "pushed: legible at all | run by |",
        "| --- | --- | --- | --- | --- |",
    ]
    for ra in report.adaptation:
        lines.append(
            f"| {ra.name} | {_rate(ra.adapted)} | {_rate(ra.kept)} | {_rate(ra.legible_push)} | "
            f"{ra.via} |"
        )
    notes = [f"- {ra.name}: {ra.notes}" for ra in report.adaptation if ra.notes]
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def _jsonable(report: HandwritingReport) -> dict[str, Any]:
    return {
        "config": jsonable(asdict(report.config)),
        "discovery": [jsonable(asdict(r)) for r in report.discovery],
        "reproduction": [jsonable(asdict(r)) for r in report.reproduction],
        "adaptation": [jsonable(asdict(r)) for r in report.adaptation],
        "threshold": report.threshold,
        "timings": report.timings,
    }


def _plots(
    cfg: HandwritingRecipeConfig,
    task: _Task,
    main_data: _LetterData,
    data: list[_LetterData],
    fits: dict[str, Any],
    logs: dict[str, _Rollout],
    repro: dict[int, _Rollout],
    out: Path,
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    mm = 1e3
    # 1. demonstrations coloured by the learner's modes
    fig, axes = plt.subplots(1, len(data), figsize=(3.6 * len(data), 3.8), squeeze=False)
    for ax, d in zip(axes[0], data, strict=True):
        labels = fits[d.letter][1].mode_membership.long().argmax(1)
        for path, lab in zip(d.pen, labels, strict=True):
            ax.plot(mm * path[:, 0], mm * path[:, 1], color=f"C{int(lab)}", lw=0.5, alpha=0.6)
        for name in hw.LETTERS[d.letter]:
            t = hw.letter_template(d.letter, name)
            ax.annotate("", xy=(mm * t[6, 0], mm * t[6, 1]), xytext=(mm * t[0, 0], mm * t[0, 1]),
                        arrowprops={"arrowstyle": "->", "color": "k"})  # fmt: skip
        ax.set_aspect("equal")
        ax.set_title(f'"{d.letter}": {d.pen.shape[0]} demos, colour = learned mode', fontsize=9)
        ax.set_xlabel("u (mm)")
    axes[0, 0].set_ylabel("v (mm)")
    fig.tight_layout()
    files.append(save_figure(fig, out / "styles.png"))

    # 2. Fig. 14: snapshots of one pushed EIOC trial and of the fixed-mode tracker
    names = hw.LETTERS[main_data.letter]
    rows = [n for n in logs if not n.startswith("uniform")]
    fig, axes = plt.subplots(len(rows), 4, figsize=(13, 3.5 * len(rows)), squeeze=False)
    for r, name in enumerate(rows):
        roll = logs[name]
        i = 0
        push = roll.pushes[i]
        start, end = push["start_step"], push["start_step"] + push["duration"]
        steps = [
            max(start - 1, 0),
            (start + end) // 2,
            min(end + 8, cfg.episode_steps),
            cfg.episode_steps,
        ]
        for c, t in enumerate(steps):
            ax = axes[r, c]
            b = roll.belief[i, max(t - 1, 0)]  # (S,)
            k = round(float(roll.phase[i, max(t - 1, 0)]) * cfg.horizon)  # the policy's phase
            for s in range(len(names)):
                weight = float(b[int(task.style_mode[s])])
                ref = task.mean_paths[s]
                ax.plot(mm * ref[:, 0], mm * ref[:, 1], color=f"C{s}", lw=2.5,
                        alpha=0.12 + 0.88 * weight, label=f"{names[s]} ({weight:.2f})")  # fmt: skip
                ax.plot(mm * ref[k, 0], mm * ref[k, 1], "*", color=f"C{s}", ms=12,
                        alpha=0.12 + 0.88 * weight)  # fmt: skip
            pen = roll.pen[i, : t + 1]
            ax.plot(mm * pen[:, 0], mm * pen[:, 1], "k-", lw=1.3)
            window = roll.pen[i, start : min(end, t) + 1]
            if t >= start and window.shape[0] > 1:
                ax.plot(
                    mm * window[:, 0], mm * window[:, 1], "-", color="crimson", lw=3, label="push"
                )
            ax.set_aspect("equal")
            ax.set_title(f"{name.split(' (')[0]}, step {t}", fontsize=9)
            ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig14_adaptation.png"))

    # 3. belief in style B over time
    fig, ax = plt.subplots(figsize=(7, 3.5))
    mode_b = int(task.style_mode[1])
    for c, (name, roll) in enumerate(logs.items()):
        pb = roll.belief[..., mode_b]  # (B, L)
        x_steps = torch.arange(1, pb.shape[1] + 1)
        ax.plot(x_steps, pb.mean(0), color=f"C{c}", lw=2, label=name)
        for i in range(min(5, pb.shape[0])):
            ax.plot(x_steps, pb[i], color=f"C{c}", lw=0.5, alpha=0.4)
    ax.axvspan(cfg.push_start[0], cfg.push_start[1] + cfg.push_duration, color="crimson", alpha=0.1,
               label="push windows")  # fmt: skip
    ax.set_xlabel("step")
    ax.set_ylabel("belief in style B")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("mode belief under the push (thin: single trials, thick: mean)", fontsize=9)
    fig.tight_layout()
    files.append(save_figure(fig, out / "belief.png"))

    # 4. reproduction of each style
    fig, axes = plt.subplots(1, len(repro), figsize=(3.6 * len(repro), 3.8), squeeze=False)
    for ax, (s, roll) in zip(axes[0], repro.items(), strict=True):
        ax.plot(mm * task.mean_paths[s][:, 0], mm * task.mean_paths[s][:, 1], color=f"C{s}", lw=4,
                alpha=0.3, label="mean demonstration")  # fmt: skip
        for path in roll.pen:
            ax.plot(mm * path[:, 0], mm * path[:, 1], "k-", lw=0.6)
        ax.set_aspect("equal")
        ax.set_title(f"reproduction: {names[s]}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.append(save_figure(fig, out / "reproduction.png"))
    return files


def _parse(argv: Sequence[str] | None = None) -> HandwritingRecipeConfig:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized run (< 60 s, no peers)")
    parser.add_argument("--out-dir", default=None, help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--arm", default=None, choices=["iiwa7", "panda"])
    parser.add_argument("--peers", default=None, help="comma-separated: act,diffusion (or none)")
    parser.add_argument("--trials", type=int, default=None, help="adaptation trials per condition")
    parser.add_argument("--reuse-peers", action="store_true", help="reuse work/peers results")
    args = parser.parse_args(argv)
    cfg = quick_config() if args.quick else HandwritingRecipeConfig()
    changes: dict[str, Any] = {"seed": args.seed, "threads": args.threads}
    if args.out_dir is not None:
        changes["out_dir"] = args.out_dir
    if args.arm is not None:
        changes["arm"] = args.arm
    if args.peers is not None:
        changes["peers"] = tuple(p for p in args.peers.split(",") if p and p != "none")
    if args.trials is not None:
        changes["n_trials"] = args.trials
    if args.reuse_peers:
        changes["reuse_peers"] = True
    return replace(cfg, **changes)


if __name__ == "__main__":
    result = main(_parse())
    print(render_table(result))
