"""Mail delivery on the simulated 7-DoF arm (section 6.2.2: Tables 2 and 3, Figs. 18, 20-24).

Run ``python -m recipes.mail_delivery`` (full run, results in ``results/mail_delivery/``) or
``python -m recipes.mail_delivery --quick --out-dir DIR`` (a CI-sized smoke run, no LeRobot
peers).

Pipeline (everything seeded by ``cfg.seed``):

1. **Data.** ``n_per_mode`` demonstrations per mode (12 in all, as in the paper) and a larger
   set of ``large_per_mode`` per mode, each in its own random layout
   (:func:`~torch_eioc.sim.mail_delivery.sample_layouts`), by the scripted demonstrator
   executed on the arm, written as LeRobot datasets (``observation.state`` = joints,
   ``observation.environment_state`` = tool, layout, phase, commanded mode, ``action`` = joint
   targets) and read back from disk. The learner's features are the tool (forward kinematics
   of the stored joints) in the six landmark frames (:func:`~torch_eioc.features.frame_coordinates`)
   plus the phase.
2. **Clustering (Fig. 18).** k-means on the flattened features (best of ``kmeans_inits``
   k-means++ restarts) and spectral clustering of the random-trees embedding
   (:class:`~torch_eioc.partition.RandomSubspaceForest`), scored by the adjusted Rand index
   against the demonstrated modes. The trees split on the tool's distance to every landmark at
   every ``cluster_stride``-th phase (the norm of its frame coordinates) and score a test by
   the entropy gain of the tested feature alone (``subspace_gain``; ``cluster_features`` and
   ``cluster_subspace_gain`` select the positions per (phase, frame) and the gain summed over
   all of them instead). ``--cluster-panel`` repeats the clustering on datasets recorded with
   other seeds (``cluster_panel.md``).
3. **Methods.** *EIOC* (the proposed policy): per mode an ensemble of ``members`` local
   models (random-subspace trees over the phase, passive-weighted estimator, block-diagonal
   per-frame precisions shrunk towards isotropy), task-parameterised inference
   (:func:`~torch_eioc.features.task_parameterised_ensemble`), the belief filter with the
   paper's ``T`` and the LQ control of the believed mode, in
   :class:`~torch_eioc.policy.EIOCPolicy` with the arm feature and action maps
   (:class:`~torch_eioc.features.TaskFrameFeatures`,
   :class:`~torch_eioc.features.FrameToJointAction`). *Baseline*: the paper's multi-mode
   behaviour cloner, a task-parameterised GMM per mode (one tree's phase partition refined by
   EM, same features and inference) on the perfectly clustered data, following the most likely
   mode at every step (uniform ``T``). Both are fitted on the demonstrated modes (the paper's
   baseline is given perfect clusters; EIOC's own clustering is scored in step 2 and, in the
   full run, used for an extra row). LeRobot's *ACT* and *Diffusion* are trained by
   ``lerobot-train`` on the same datasets (normalisation :data:`PEER_NORMALIZATION`: the
   joints unchanged, the environment state normalised) and run by ``lerobot-eval``; the
   optional ``"act_long"`` peer (``--peers act,diffusion,act_long``) is the same ACT trained
   for ``act_long_steps`` on the larger dataset, to show what ACT needs, and the optional
   ``"diffusion_long"`` peer is Diffusion trained for ``diffusion_long_steps`` at a higher
   learning rate on the larger dataset.
4. **Table 2.** Unseen random layouts, the arm's motor noise, the target mailbox moved on the
   fly; success (the mail, then the mode's via area only, then its mailbox) per commanded mode.
   **Table 3.** Every (robot mode, human mode) pair: after the via area a simulated human
   guides the tool towards the human's mailbox for a window; success is the human's route
   when compatible (equal modes, or 1 and 2, which share the orange area) and the robot's own
   otherwise. Both tables are run in :class:`~torch_eioc.sim.mail_delivery_env.MailDeliveryEnv`
   with the same seeds for every method (paired trials), 95% Wilson intervals.
   :func:`diagnose_failures` summarises the failed Table 3 trials of every env-loop row per cell
   (the believed mode when the push begins and ends, the delivery, where the push passed);
   ``table.md`` lists it for the EIOC rows.
   The push (horizontal, at the tool's height, ``push_fraction`` of the distance over
   ``push_duration`` steps from ``push_phase``) is our reading of the paper's "impulsive
   correction" (section 6.2.2 gives neither its size and timing nor the mailboxes'
   arrangement); the variants tried on development seeds are listed in the README.

Partial stages on an existing report (``--out-dir``): ``--clustering-only``, ``--peers-only``,
``--tempered-only`` (add a tempered-belief row), ``--intent-only`` (add the intent-gated row,
:func:`add_intent`: :class:`~torch_eioc.IntentGate` with the constants chosen on the
development seeds) and ``--eioc-only`` (redo the EIOC and
tempered rows, e.g. to record their diagnosis; seeded, so the counts are reproduced).
``--evidence-variants`` (:func:`evidence_variants`, needs no report; ``--variants KEYS`` runs
only some, keeping the others' rows in the file) runs the belief-evidence
variants (:class:`EvidenceVariant`, the intent gates) and a second trial protocol, a
corrective human
(``MailDeliveryEnv(human_protocol="correct")``: impulses towards the human's mailbox while
the robot does not head there), on *development* seeds disjoint from the report's, and writes
``evidence_variants.md`` / ``.json`` with where the pushes to mailbox 0 were aimed
(:func:`push_aim`).

The transition ``T = [[1, 0, 0], [0, .8, .2], [0, .2, .8]]`` needs a time base, which the paper
does not give: ``transition_period`` is the time (s) over which ``T`` applies, and the filter
uses ``T^(dt / period)`` per control step (the full run also reports ``T`` per 0.1 s step).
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
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from recipes._report import jsonable, save_figure
from torch_eioc import (
    Demonstrations,
    EIOCConfig,
    EIOCPolicy,
    EnsembleIOC,
    IntentGate,
    ModeBeliefFilter,
    PassiveDynamics,
    adjusted_rand_index,
    kmeans,
    spectral_clustering,
)
from torch_eioc.belief import mode_log_partition
from torch_eioc.data.lerobot import load_demonstrations
from torch_eioc.features import (
    FrameToJointAction,
    TaskFrameFeatures,
    frame_coordinates,
    frame_dynamics,
    task_parameterised_ensemble,
)
from torch_eioc.partition import RandomSubspaceForest
from torch_eioc.sim import mail_delivery as md
from torch_eioc.sim.arm import KinematicArm
from torch_eioc.sim.mail_delivery_env import MailDeliveryEnv
from torch_eioc.sim.metrics import SuccessRate, success_rate

__all__ = [
    "DEV_SEEDS",
    "PEER_NORMALIZATION",
    "VARIANTS",
    "EvidenceVariant",
    "MailRecipeConfig",
    "MailReport",
    "VariantRow",
    "add_intent",
    "add_peers",
    "cluster_panel",
    "demo_cost_ceiling",
    "evidence_variants",
    "load_report",
    "main",
    "push_aim",
    "quick_config",
    "render_panel",
    "render_table",
    "render_variants",
    "rerun_clustering",
    "rerun_eioc",
    "train_peer",
]

F64 = torch.float64
ENV_STATE = "observation.environment_state"
N_FRAMES = md.N_LANDMARKS
#: The paper's latent transition (section 6.2.2).
PAPER_T = ((1.0, 0.0, 0.0), (0.0, 0.8, 0.2), (0.0, 0.2, 0.8))
_PEERS = ("act", "diffusion")
#: Peers that may be asked for (``peers``): the default ones and ``"act_long"``, ACT with the
#: same settings trained for ``act_long_steps`` instead of ``act_steps``, on the larger dataset
#: only (it shows what ACT needs; the ``"act"`` rows stay those of ``act_steps``), and
#: ``"diffusion_long"``, Diffusion with the same network trained for ``diffusion_long_steps``
#: at a higher learning rate (:data:`DIFFUSION_LONG_LR`, warm-up
#: :data:`DIFFUSION_LONG_WARMUP`) with one data-loading worker, on the larger dataset only.
_PEER_VARIANTS = (*_PEERS, "act_long", "diffusion_long")
#: Peers trained on the larger dataset only.
_LARGE_ONLY = ("act_long", "diffusion_long")
#: ``--policy.optimizer_lr`` of ``"diffusion_long"`` (LeRobot's Diffusion default: 1e-4, whose
#: cosine schedule left the 1,000-step run at loss 0.115 with the loss still falling).
DIFFUSION_LONG_LR = 5e-4
#: ``--policy.scheduler_warmup_steps`` of ``"diffusion_long"``.
DIFFUSION_LONG_WARMUP = 100
_CLUSTER_FEATURES = ("distance", "position")
#: Trees of the clustering forest fitted at once (the affinity is averaged over the chunks).
_TREE_CHUNK = 50


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class MailRecipeConfig:
    """Settings of the mail-delivery recipe (defaults: the full run).

    Attributes:
        out_dir: Directory of the datasets, figures, ``table.md`` and ``metrics.json``.
        arm: Shipped arm.
        n_per_mode: Demonstrations per mode of the main dataset (4: the paper's 12).
        large_per_mode: Demonstrations per mode of the larger dataset (``0``: none).
        horizon: Transitions ``T`` of a demonstration.
        fps: Control frequency.
        episode_steps: Step limit of a trial.
        table2_layouts: Trials per commanded mode of Table 2 (at least).
        table3_trials: Trials per (robot, human) cell of Table 3 (at least).
        motor_noise: Motor noise of the trials (rad per step).
        move_magnitude: Range (m) of the mailbox move of Table 2.
        push_fraction: Range of the human's push as a share of the distance to the mailbox.
        push_phase: Range of the push's first step (fraction of ``horizon``).
        push_duration: Steps of the push.
        members: Ensemble members per mode (trees) of EIOC.
        min_leaf: Minimum pairs per local model.
        max_depth: Depth of the state-level trees.
        em_iters: EM iterations.
        reg: Covariance ridge.
        shrinkage: Shrinkage of the per-frame covariance blocks towards isotropy.
        control_weight: Scale of the control cost ``R``.
        normalised_costs: Score with the task-parameterised product densities (``True``)
            or with the paper's unnormalised quadratic cost-to-go of eq. (15) (``False``, see
            :func:`~torch_eioc.features.task_parameterised_ensemble`).
        max_speed: Largest tool speed (m/s) of a command.
        ik_iters: DLS iterations per command.
        transition: The belief transition ``T`` (EIOC).
        transition_period: Seconds over which ``T`` applies.
        per_step_row: Also run EIOC with ``T`` per control step (full run).
        own_clustering_row: Also run EIOC fitted on its own clustering (Table 2).
        cluster_trees: Trees of the random-trees embedding (main dataset).
        cluster_trees_large: Trees of the embedding of the larger dataset.
        cluster_candidates: Candidate tests per node.
        cluster_min_leaf: Minimum demonstrations per leaf.
        cluster_depth: Depth of the clustering trees.
        cluster_stride: Phase subsampling of the clustering features.
        cluster_features: Features of the clustering trees: ``"distance"`` (the tool's
            distance to each landmark per phase, one entropy group each) or ``"position"``
            (its coordinates in each landmark frame, one 3-d group per (phase, frame)).
        cluster_subspace_gain: Score a clustering split by the entropy gain of the tested
            feature's group only (``True``) or of all groups (``False``, eq. (9) summed).
        kmeans_inits: k-means restarts.
        peers: LeRobot peers (``"act"``, ``"diffusion"``, ``"act_long"``: ACT trained
            for ``act_long_steps`` on the larger dataset only, and ``"diffusion_long"``:
            Diffusion trained for ``diffusion_long_steps`` at :data:`DIFFUSION_LONG_LR` on
            the larger dataset only; the last two not in the default).
        act_steps: Training steps of ACT.
        act_long_steps: Training steps of ``"act_long"``.
        diffusion_steps: Training steps of Diffusion.
        diffusion_long_steps: Training steps of ``"diffusion_long"``.
        peer_batch: Training batch size of the peers.
        peer_eval_batch: ``--eval.batch_size`` of ``lerobot-eval``.
        contiguous_seeds: Trial seeds as one contiguous range (what ``lerobot-eval`` runs);
            ``None``: only with peers (else exactly the first seeds of every cell).
        reuse_peers: Use a peer checkpoint already trained with the same settings under
            ``out_dir/work/peers`` (e.g. by ``--train-peer`` in another process; waits while
            one is training) instead of training again.
        seed: Seed of the data, the fits and the trials.
        threads: ``torch.set_num_threads`` for the run (``None``: leave as is).
    """

    out_dir: str = "results/mail_delivery"
    arm: str = "iiwa7"
    n_per_mode: int = 4
    large_per_mode: int = 20
    horizon: int = 80
    fps: int = 10
    episode_steps: int = 130
    table2_layouts: int = 50
    table3_trials: int = 30
    motor_noise: float = 0.003
    move_magnitude: tuple[float, float] = (0.05, 0.08)
    push_fraction: tuple[float, float] = (0.6, 0.8)
    push_phase: tuple[float, float] = (0.74, 0.8)
    push_duration: int = 8
    members: int = 10
    min_leaf: int = 10
    max_depth: int = 4
    em_iters: int = 3
    reg: float = 1e-5
    shrinkage: float = 1.0
    control_weight: float = 1.0
    normalised_costs: bool = False
    max_speed: float = 0.6
    ik_iters: int = 4
    transition: tuple[tuple[float, ...], ...] = PAPER_T
    transition_period: float = 1.0
    per_step_row: bool = True
    tempered_row: float | None = 1.0
    intent_row: bool = True
    own_clustering_row: bool = True
    cluster_trees: int = 1000
    cluster_trees_large: int = 1000
    cluster_candidates: int = 100
    cluster_min_leaf: int = 4
    cluster_depth: int = 3
    cluster_stride: int = 4
    cluster_features: str = "distance"
    cluster_subspace_gain: bool = True
    kmeans_inits: int = 500
    peers: tuple[str, ...] = _PEERS
    act_steps: int = 2000
    act_long_steps: int = 6000
    diffusion_steps: int = 1000
    diffusion_long_steps: int = 2500
    peer_batch: int = 32
    peer_eval_batch: int = 10
    contiguous_seeds: bool | None = None
    reuse_peers: bool = False
    seed: int = 0
    threads: int | None = 1

    def __post_init__(self) -> None:
        """Validate the fields; the message names the bad one."""
        for name in ("n_per_mode", "fps", "ik_iters", "table2_layouts", "table3_trials",
                     "push_duration", "members", "min_leaf", "cluster_trees", "cluster_candidates",
                     "cluster_min_leaf", "cluster_stride", "kmeans_inits", "peer_batch",
                     "peer_eval_batch", "act_steps", "act_long_steps",
                     "diffusion_steps", "diffusion_long_steps"):  # fmt: skip
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.large_per_mode < 0:
            raise ValueError(f"large_per_mode must be >= 0, got {self.large_per_mode}")
        if self.horizon < 12 or self.episode_steps < self.horizon:
            raise ValueError(
                f"horizon must be >= 12 and episode_steps >= horizon, got {self.horizon} and "
                f"{self.episode_steps}"
            )
        if self.cluster_features not in _CLUSTER_FEATURES:
            raise ValueError(
                f"cluster_features must be one of {_CLUSTER_FEATURES}, got "
                f"{self.cluster_features!r}"
            )
        unknown = sorted(set(self.peers) - set(_PEER_VARIANTS))
        if unknown:
            raise ValueError(f"peers must be among {_PEER_VARIANTS}, got {unknown}")
        if not self.transition_period > 0:
            raise ValueError(f"transition_period must be positive, got {self.transition_period}")
        t = torch.tensor(self.transition, dtype=F64)
        if t.shape != (md.N_MODES, md.N_MODES) or bool((t < 0).any()):
            raise ValueError(f"transition must be a non-negative 3 x 3 matrix, got {t.tolist()}")
        if not torch.allclose(t.sum(-1), torch.ones(md.N_MODES, dtype=F64)):
            raise ValueError(f"transition must be row-stochastic, got {t.tolist()}")

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.fps


def quick_config(**overrides: Any) -> MailRecipeConfig:
    """A CI-sized configuration (no LeRobot peers, one trial per cell).

    Args:
        **overrides: Fields to change.

    Returns:
        The configuration.
    """
    base = MailRecipeConfig(
        out_dir="results/mail_delivery-quick",
        large_per_mode=0,
        episode_steps=110,
        ik_iters=2,
        table2_layouts=1,
        table3_trials=1,
        members=4,
        per_step_row=False,
        own_clustering_row=False,
        intent_row=False,
        cluster_trees=20,
        cluster_trees_large=20,
        kmeans_inits=20,
        peers=(),
    )
    return replace(base, **overrides)


# ---------------------------------------------------------------------------- results
@dataclass
class ClusterRow:
    """Trajectory clustering of one dataset (Fig. 18).

    Attributes:
        n_demos: Demonstrations.
        ari_forest: ARI of the random-trees embedding (spectral clustering).
        ari_kmeans: ARI of k-means on the flattened features.
        trees: Trees of the embedding.
        seconds: Time of the embedding and its clustering.
        ari_kmeans_trees: ARI of k-means on the trees' features (``None``: not measured).
        seed: Seed of the recorded dataset (``None``: not recorded).
    """

    n_demos: int
    ari_forest: float
    ari_kmeans: float
    trees: int
    seconds: float
    ari_kmeans_trees: float | None = None
    seed: int | None = None


@dataclass
class TableRow:
    """One method on Table 2 or 3.

    Attributes:
        name: Method.
        cells: Success per commanded mode (Table 2, 3 entries) or per (robot, human) pair
            (Table 3, 3 x 3 entries, row-major: robot mode, then human mode).
        overall: Success over all trials.
        via: How the trials ran (``"env loop"`` or ``"lerobot-eval"``).
        seconds: Time of the trials (and training, for the peers).
        notes: Settings.
        failures: Table 3 env-loop rows: per (robot, human) cell with a failure, what the
            failed trials did (:func:`diagnose_failures`); empty otherwise.
    """

    name: str
    cells: list[SuccessRate]
    overall: SuccessRate
    via: str
    seconds: float
    notes: str = ""
    failures: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class MailReport:
    """Everything the recipe measured.

    Attributes:
        config: The configuration.
        clustering: Clustering rows (one per dataset).
        table2: Table 2 rows.
        table3: Table 3 rows.
        notes: Problems met (e.g. a peer that failed to train).
        files: Written files.
        timings: Seconds per stage.
    """

    config: MailRecipeConfig
    clustering: list[ClusterRow] = field(default_factory=list)
    table2: list[TableRow] = field(default_factory=list)
    table3: list[TableRow] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------- data
@dataclass
class _Data:
    name: str
    root: Path
    repo_id: str
    joints: torch.Tensor  # (N, T+1, n) read back from the dataset
    modes: torch.Tensor  # (N,)
    layouts: torch.Tensor  # (N, 6, 3)
    tool: torch.Tensor  # (N, T+1, 3) FK of the stored joints
    features: torch.Tensor  # (N, T+1, 18)


def _arm(cfg: MailRecipeConfig) -> KinematicArm:
    return KinematicArm.from_asset(cfg.arm, dtype=F64, dt=cfg.dt)


def _demonstrator(cfg: MailRecipeConfig) -> md.DemonstratorConfig:
    return md.DemonstratorConfig(horizon=cfg.horizon, fps=cfg.fps)


def _record(cfg: MailRecipeConfig, arm: KinematicArm, per_mode: int, seed: int) -> md.MailRecording:
    """``3 * per_mode`` demonstrations (modes ``0, 1, 2, 0, ...``), each in its own layout."""
    gen = torch.Generator().manual_seed(seed)
    n = md.N_MODES * per_mode
    layouts = md.sample_layouts(n, generator=gen)
    modes = torch.arange(n) % md.N_MODES
    return md.record_demonstrations(arm, layouts, modes, config=_demonstrator(cfg), generator=gen)


def _dataset(
    cfg: MailRecipeConfig, arm: KinematicArm, per_mode: int, seed: int, out: Path, name: str
) -> _Data:
    """Record ``3 * per_mode`` demonstrations, write them, and read them back from disk.

    A dataset already at the root that holds exactly these recordings (same modes, joints
    equal to float32 storage precision) is kept, so that a peer training on it in another
    process (``--train-peer``) is not disturbed.
    """
    n = md.N_MODES * per_mode
    rec = _record(cfg, arm, per_mode, seed)
    root = out / "work" / "datasets" / name
    repo_id = f"local/{name}"

    def read() -> Demonstrations:
        return load_demonstrations(
            repo_id, root=root, frame_keys=(ENV_STATE,), extra_keys=("mode",), dtype=F64
        )

    back = None
    if (root / "meta" / "info.json").exists():
        try:
            back = read()
        except (OSError, ValueError, KeyError, RuntimeError):
            back = None
        same = (
            back is not None
            and back.states.shape == rec.joints.shape
            and bool((back.extras["mode"].long() == rec.modes).all())
            and bool(torch.allclose(back.states, rec.joints, atol=1e-5, rtol=0.0))
        )
        if not same:
            back = None
    if back is None:
        if root.exists():
            shutil.rmtree(root)
        root.parent.mkdir(parents=True, exist_ok=True)
        md.save_mail_dataset(rec, root, repo_id=repo_id, robot_type=cfg.arm)
        back = read()
    env_state = back.extras[ENV_STATE]  # (N, T+1, 25)
    back_layouts = env_state[:, 0, 3:21].reshape(n, N_FRAMES, 3)
    tool = arm.fk(back.states)
    return _Data(
        name,
        root,
        repo_id,
        back.states,
        back.extras["mode"].long(),
        back_layouts,
        tool,
        frame_coordinates(tool, back_layouts.unsqueeze(1)),
    )


# ---------------------------------------------------------------------------- clustering
def _cluster_features(
    cfg: MailRecipeConfig, features: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The clustering trees' features ``(N, F)`` and their entropy groups ``(F,)``."""
    x = features[:, :: cfg.cluster_stride]  # (N, P, 18)
    n, phases, dim = x.shape
    if cfg.cluster_features == "distance":  # distance to every landmark, one group each
        z = x.reshape(n, phases, N_FRAMES, 3).norm(dim=-1).reshape(n, -1)
        return z, torch.arange(z.shape[1])
    # one entropy group per (phase, frame): the block-diagonal structure of eq. (15)
    groups = (torch.arange(phases)[:, None] * N_FRAMES + torch.arange(dim)[None] // 3).reshape(-1)
    return x.reshape(n, -1), groups


def _cluster(
    cfg: MailRecipeConfig, features: torch.Tensor, modes: torch.Tensor, trees: int
) -> tuple[ClusterRow, torch.Tensor, torch.Tensor]:
    """ARIs of the random-trees embedding and of k-means of ``features (N, T+1, 18)``."""
    n = features.shape[0]
    z, groups = _cluster_features(cfg, features)
    t0 = time.perf_counter()
    # the trees in chunks (memory), one generator: the affinity is the mean over all trees
    gen = torch.Generator().manual_seed(cfg.seed)
    affinity = torch.zeros(n, n, dtype=z.dtype)
    for start in range(0, trees, _TREE_CHUNK):
        chunk = min(_TREE_CHUNK, trees - start)
        forest = RandomSubspaceForest(
            n_trees=chunk,
            n_candidates=cfg.cluster_candidates,
            min_leaf=cfg.cluster_min_leaf,
            max_depth=cfg.cluster_depth,
            reg=1e-6,
            feature_groups=groups,
            subspace_gain=cfg.cluster_subspace_gain,
            generator=gen,
        ).fit(z)
        affinity += forest.affinity(z).to(z.dtype) * (chunk / trees)
    forest_labels = spectral_clustering(
        affinity, md.N_MODES, generator=torch.Generator().manual_seed(cfg.seed)
    )
    seconds = time.perf_counter() - t0

    def kmeans_ari(x: torch.Tensor) -> tuple[float, torch.Tensor]:
        km = kmeans(
            x,
            md.N_MODES,
            n_init=cfg.kmeans_inits,
            generator=torch.Generator().manual_seed(cfg.seed),
        )
        return adjusted_rand_index(km.labels, modes), km.labels

    ari_km, km_labels = kmeans_ari(features.reshape(n, -1))
    row = ClusterRow(
        n,
        adjusted_rand_index(forest_labels, modes),
        ari_km,
        trees,
        seconds,
        ari_kmeans_trees=kmeans_ari(z)[0],
    )
    return row, forest_labels, km_labels


def _clustering(
    cfg: MailRecipeConfig, data: _Data, trees: int, seed: int
) -> tuple[ClusterRow, torch.Tensor, torch.Tensor]:
    """ARIs of the random-trees embedding and of k-means on ``data``; their labels."""
    row, forest_labels, km_labels = _cluster(cfg, data.features, data.modes, trees)
    row.seed = seed
    return row, forest_labels, km_labels


def _match_labels(labels: torch.Tensor, modes: torch.Tensor) -> torch.Tensor:
    """Relabel clusters to the task modes by the permutation with the largest agreement."""
    import itertools

    best, best_perm = -1, tuple(range(md.N_MODES))
    for perm in itertools.permutations(range(md.N_MODES)):
        agree = int((torch.tensor(perm)[labels] == modes).sum())
        if agree > best:
            best, best_perm = agree, perm
    return torch.tensor(best_perm)[labels]


# ---------------------------------------------------------------------------- methods
@dataclass
class _Method:
    name: str
    ensemble: Any  # task-parameterised ensemble (19 features)
    raw: Any  # the fitted, block-diagonal ensemble
    dynamics: Any  # phase-augmented frame dynamics
    transition: torch.Tensor | None  # per-step T, or None for uniform
    notes: str = ""
    tempering: float | None = None  # the belief filter's tempered evidence (None: eq. 13)
    evidence: str = "state"  # the filter's evidence: "state" (eq. 13) or "transition"
    variant: EvidenceVariant | None = None  # a development-seed evidence variant (None: none)
    gate: IntentGate | None = None  # EIOCPolicy's intent gate (None: none)


def transition_per_step(transition: torch.Tensor, dt: float, period: float) -> torch.Tensor:
    """``T^(dt / period)``: the per-step transition of a ``T`` that applies over ``period``.

    Computed by eigendecomposition (``T`` diagonalisable with positive eigenvalues, e.g. the
    paper's symmetric one); entries below ``1e-12`` are set to zero and the rows renormalised.

    Args:
        transition: Row-stochastic ``(S, S)``.
        dt: Control period (s).
        period: Time (s) over which ``transition`` applies.

    Returns:
        Row-stochastic ``(S, S)``.

    Raises:
        ValueError: If the power is not a real stochastic matrix.
    """
    values, vectors = torch.linalg.eig(transition.to(F64))
    if bool((values.imag.abs() > 1e-12).any()) or bool((values.real <= 0).any()):
        raise ValueError(f"transition needs real positive eigenvalues, got {values.tolist()}")
    power = vectors @ torch.diag(values ** (dt / period)) @ torch.linalg.inv(vectors)
    if bool((power.imag.abs() > 1e-9).any()):
        raise ValueError("transition ** (dt / period) is not real")
    out = power.real.clamp_min(0.0)
    out = torch.where(out < 1e-12, torch.zeros_like(out), out)
    return out / out.sum(-1, keepdim=True)


def _fit(
    cfg: MailRecipeConfig,
    data: _Data,
    labels: torch.Tensor,
    *,
    members: int,
    gmm: bool,
) -> tuple[Any, Any, Any]:
    """Fit per-mode local models on the frame features; the TP and raw ensembles."""
    learner = EnsembleIOC(
        EIOCConfig(
            n_modes=md.N_MODES,
            state_trees=members,
            min_leaf=cfg.min_leaf,
            max_depth=cfg.max_depth,
            em_iters=cfg.em_iters if not gmm else max(cfg.em_iters, 10),
            reg=cfg.reg,
            phase_feature=True,
            blocks=(3,) * N_FRAMES + (1,),
            split_dims=(3 * N_FRAMES,),
            shrinkage=cfg.shrinkage,
            estimator="maxent" if gmm else None,
            dtype="float64",
            seed=cfg.seed,
        )
    )
    dyn = frame_dynamics(N_FRAMES, cfg.dt, control_weight=cfg.control_weight)
    demos = Demonstrations(states=data.features, fps=float(cfg.fps))
    ensemble, report = learner.fit(demos, None if gmm else dyn, mode_labels=labels)
    augmented = report.dynamics
    if augmented is None:  # the GMM is fitted without dynamics; control uses the same ones
        from torch_eioc.features import phase_augmented_dynamics

        augmented = phase_augmented_dynamics(dyn, cfg.horizon, phase_noise=1e-6)
    tp = task_parameterised_ensemble(ensemble, N_FRAMES, normalised=cfg.normalised_costs)
    return tp, ensemble, augmented


def _methods(cfg: MailRecipeConfig, data: _Data, own: torch.Tensor | None) -> list[_Method]:
    t_paper = torch.tensor(cfg.transition, dtype=F64)
    proposed = _proposed(cfg, data)
    eioc, raw, dyn, t_step = proposed.ensemble, proposed.raw, proposed.dynamics, proposed.transition
    methods = [proposed]
    gmm, gmm_raw, gmm_dyn = _fit(cfg, data, data.modes, members=1, gmm=True)
    methods.append(
        _Method(
            "baseline: multi-mode behaviour cloner (TP-GMM, most likely mode)",
            gmm,
            gmm_raw,
            gmm_dyn,
            None,
            "one GMM per mode on the true clusters, uniform T",
        )
    )
    if cfg.per_step_row:
        methods.append(
            _Method(
                "EIOC, paper's T per 0.1 s step",
                eioc,
                raw,
                dyn,
                t_paper,
                "the same ensembles; T applied at every control step",
            )
        )
    if cfg.tempered_row is not None:
        methods.append(_tempered(cfg, methods[0]))
    if cfg.intent_row:
        methods.append(_report_gated(methods[0]))
    if own is not None:
        own_eioc, own_raw, own_dyn = _fit(cfg, data, own, members=cfg.members, gmm=False)
        methods.append(
            _Method(
                "EIOC on its own clustering",
                own_eioc,
                own_raw,
                own_dyn,
                t_step,
                "modes from the random-trees embedding (matched to the task modes)",
            )
        )
    return methods


def _proposed(cfg: MailRecipeConfig, data: _Data) -> _Method:
    """The proposed policy: per-mode ensembles on the true modes, the paper's ``T`` per step."""
    t_step = transition_per_step(
        torch.tensor(cfg.transition, dtype=F64), cfg.dt, cfg.transition_period
    )
    eioc, raw, dyn = _fit(cfg, data, data.modes, members=cfg.members, gmm=False)
    return _Method(
        "EIOC (proposed)",
        eioc,
        raw,
        dyn,
        t_step,
        f"{cfg.members} members per mode, paper's T per {cfg.transition_period:g} s "
        f"(per step: switch {float(t_step[1, 2]):.3f})",
    )


def _tempered(cfg: MailRecipeConfig, eioc: _Method) -> _Method:
    """The proposed policy with the belief filter's tempered evidence (``cfg.tempered_row``)."""
    tau = cfg.tempered_row
    return replace(
        eioc,
        name=f"EIOC, tempered belief (tau = {tau:g})",
        notes=f"the same ensembles and T; evidence tempered by the modes' cost spread, "
        f"tau = {tau:g}",
        tempering=tau,
    )


# ---------------------------------------------------------------------------- intent gate
#: Push detection level of the intent gate (m/s of unexplained tool velocity), chosen on the
#: development seeds: the largest unpushed disturbance there was 0.11 m/s (1 step of 17,132
#: above 0.1), 96% of the pushed steps are above it.
INTENT_THRESHOLD = 0.1
#: Steps the gate's window stays open after the last pushed step (development seeds).
INTENT_HOLD = 5
#: What a compatible push does to the belief (``IntentGate(compatible=...)``, development seeds).
INTENT_COMPATIBLE = "evidence"
#: What a push towards the believed mode does (``IntentGate(own=...)``, development seeds).
INTENT_OWN = "evidence"
#: The tempering of the belief the report's intent-gated row gates (development seeds).
INTENT_TEMPERING: float | None = 1.0


def _report_gated(eioc: _Method) -> _Method:
    """The report's intent-gated row: the constants above on the proposed policy's fit."""
    return _gated(replace(eioc, tempering=INTENT_TEMPERING), INTENT_HOLD, INTENT_COMPATIBLE,
                  INTENT_OWN)  # fmt: skip


def _gated(eioc: _Method, hold: int, compatible: str, own: str = "evidence") -> _Method:
    """The proposed policy with an intent-gated belief (:class:`~torch_eioc.IntentGate`).

    The name says the belief it gates (``eioc.tempering``: the tempered one).
    """
    gate = IntentGate(
        threshold=INTENT_THRESHOLD, hold=hold, goal_phase=1.0, compatible=compatible, own=own
    )
    tau = eioc.tempering
    belief = "belief" if tau is None else f"tempered belief (tau = {tau:g})"
    own_text = ", towards its own mode too" if own == "predict" else ""
    follow = "moves the belief to it" if compatible == "follow" else "is evidence (eq. 13)"
    return replace(
        eioc,
        name=f"EIOC, intent-gated {belief}",
        notes=f"the same ensembles and T; inside a detected push (unexplained tool velocity > "
        f"{INTENT_THRESHOLD:g} m/s, + {hold} steps) towards a mode's goal that T forbids"
        f"{own_text}: prediction only; towards another allowed mode: {follow}",
        gate=gate,
    )


# ---------------------------------------------------------------------------- evidence variants
@dataclass(frozen=True)
class EvidenceVariant:
    """A change of the belief filter's evidence, tried on development seeds.

    The filter sees per-mode costs ``c_s`` (eq. 13's ``J_s(x')`` of the observed state) and
    uses instead:

    * ``"outlier"``: ``-log(e^{-c_s} + e^{-θ})`` (``param = θ``: a state no mode explains has
      the same likelihood ``e^{-θ}`` under every mode);
    * ``"mixture"``: ``-log((1 - ε) e^{-c_s} + ε / S Σ_s' e^{-c_s'})`` (``param = ε``: with
      probability ``ε`` the state comes from a human pushing towards some mode);
    * ``"transition"``: ``c_s + log Z_s(x)`` of the previous state ``x`` (the transition
      likelihood of eq. 3, :func:`~torch_eioc.belief.transition_mode_costs`) with the passive
      noise ``Σ0`` of ``σ² = param`` for the evidence only (the control keeps the fit's);
    * ``"oracle"``: eq. 13, but the belief is left as it was at the observations produced by
      a pushed step and ``param`` steps after (the env's push step: a perfect push detector).

    Attributes:
        kind: ``"outlier"``, ``"mixture"``, ``"transition"`` or ``"oracle"``.
        param: ``θ``, ``ε``, ``σ²`` or the extra frozen steps.
    """

    kind: str
    param: float

    def __post_init__(self) -> None:
        """Check ``kind`` and the range of ``param`` for it.

        Raises:
            ValueError: If ``kind`` is unknown or ``param`` is not a finite number in its
                range (``outlier``: any; ``mixture``: ``(0, 1]``; ``transition``: ``> 0``;
                ``oracle``: an integer ``>= 0``).
        """
        if self.kind not in _VARIANT_KINDS:
            raise ValueError(f"kind must be one of {_VARIANT_KINDS}, got {self.kind!r}")
        p = self.param
        if isinstance(p, bool) or not isinstance(p, int | float) or not math.isfinite(p):
            raise ValueError(f"param must be a finite number, got {p!r}")
        if self.kind == "mixture" and not 0 < p <= 1:
            raise ValueError(f"param (the mixture's ε) must be in (0, 1], got {p!r}")
        if self.kind == "transition" and not p > 0:
            raise ValueError(f"param (the transition's σ²) must be > 0, got {p!r}")
        if self.kind == "oracle" and not (p >= 0 and float(p).is_integer()):
            raise ValueError(
                f"param (the oracle's extra frozen steps) must be an int >= 0, got {p!r}"
            )


_VARIANT_KINDS = ("outlier", "mixture", "transition", "oracle")


class _VariantFilter(ModeBeliefFilter):
    """:class:`ModeBeliefFilter` with an :class:`EvidenceVariant`'s evidence.

    The rollout sets :attr:`x` (the features of the observation) before every step for
    ``"transition"`` and :attr:`frozen` (``(B,)`` bool) for ``"oracle"``.
    """

    def __init__(
        self, n_modes: int, variant: EvidenceVariant, model: tuple[Any, Any], **kw: Any
    ) -> None:
        super().__init__(n_modes, **kw)
        if not isinstance(variant, EvidenceVariant):
            raise TypeError(f"variant must be an EvidenceVariant, got {type(variant).__name__}")
        self.variant = variant
        self.model = model  # (ensemble, evidence dynamics)
        self.x: torch.Tensor | None = None
        self.frozen: torch.Tensor | None = None
        self._log_z: torch.Tensor | None = None

    def _evidence(self, costs: torch.Tensor) -> torch.Tensor:
        kind, param = self.variant.kind, self.variant.param
        if kind == "outlier":
            return -torch.logaddexp(-costs, torch.full_like(costs, -param))
        if kind == "mixture":
            any_mode = torch.logsumexp(-costs, -1, keepdim=True) + math.log(param / self.n_modes)
            return -torch.logaddexp(math.log1p(-param) - costs, any_mode)
        if kind == "transition":
            if self.x is None:
                raise RuntimeError("the transition variant needs the rollout to set x")
            out = costs if self._log_z is None else costs + self._log_z.to(costs)
            self._log_z = mode_log_partition(self.model[0], self.model[1], self.x)
            return out
        return costs

    def _hold(self, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        if self.variant.kind != "oracle" or self.frozen is None:
            return after
        return torch.where(self.frozen.unsqueeze(-1), before.to(after), after)

    def update(
        self, log_belief: torch.Tensor, mode_costs: torch.Tensor, *, predict: bool = True
    ) -> torch.Tensor:
        """:meth:`ModeBeliefFilter.update` with the variant's evidence."""
        out = super().update(log_belief, self._evidence(mode_costs), predict=predict)
        return self._hold(log_belief, out) if predict else out

    def step(self, log_belief: torch.Tensor, mode_costs: torch.Tensor) -> torch.Tensor:
        """:meth:`ModeBeliefFilter.step` with the variant's evidence."""
        return self._hold(log_belief, super().step(log_belief, self._evidence(mode_costs)))

    def correct(self, log_predicted: torch.Tensor, mode_costs: torch.Tensor) -> torch.Tensor:
        """:meth:`ModeBeliefFilter.correct` with the variant's evidence."""
        return super().correct(log_predicted, self._evidence(mode_costs))


#: ``σ²`` of the fit's ``Σ0`` (:func:`_fit`'s :func:`~torch_eioc.features.frame_dynamics`).
_FIT_SIGMA2 = 1.0


def _evidence_dynamics(dynamics: PassiveDynamics, sigma2: float) -> PassiveDynamics:
    """The fit's dynamics with the ``σ² B R⁻¹ Bᵀ`` part of ``Σ0`` at ``σ² = sigma2``.

    ``f``, ``B``, ``R``, the floor and the phase noise are the fit's: ``Σ0' = Σ0 + (σ² -
    σ²_fit) B R⁻¹ Bᵀ`` (``B``'s phase row is zero, so the phase block is unchanged).

    Args:
        dynamics: The fit's phase-augmented frame dynamics (``Σ0`` of ``σ² = 1``).
        sigma2: The evidence's ``σ²`` (positive).

    Returns:
        The dynamics with the swapped noise.
    """
    f = dynamics.f_module if dynamics.f_module is not None else dynamics.passive
    noise = dynamics.noise_cov + (sigma2 - _FIT_SIGMA2) * dynamics.control_cov
    return PassiveDynamics(f, dynamics.B, dynamics.R, noise_cov=noise)


def demo_cost_ceiling(method: Any, data: Any) -> float:
    """The largest cost of a demonstration state under its own mode (eq. 13's ``J_s``).

    Args:
        method: The EIOC method (its task-parameterised ensemble scores 19 features).
        data: The dataset it was fitted on.

    Returns:
        ``max_{n, t} J_{mode(n)}(x_{n, t})``.
    """
    phase = torch.linspace(0.0, 1.0, data.features.shape[1], dtype=F64)
    x = torch.cat([data.features, phase.expand(data.features.shape[0], -1).unsqueeze(-1)], -1)
    with torch.no_grad():
        costs = method.ensemble.mode_costs(x)  # (N, T+1, S)
    own = costs.gather(-1, data.modes.view(-1, 1, 1).expand(-1, costs.shape[1], 1))
    return float(own.max())


# ---------------------------------------------------------------------------- trials
def _env_kwargs(cfg: MailRecipeConfig, table: int) -> dict[str, Any]:
    """Arguments of :class:`MailDeliveryEnv` for Table 2 or 3 (and, by name, of the config)."""
    kwargs: dict[str, Any] = {
        "arm": cfg.arm,
        "horizon": cfg.horizon,
        "dt": cfg.dt,
        "motor_noise": cfg.motor_noise,
        "robot_mode": None,
        "push_fraction": cfg.push_fraction,
        "push_phase": cfg.push_phase,
        "push_duration": cfg.push_duration,
        "render_mode": None,
    }
    if table == 2:
        kwargs["move_magnitude"] = cfg.move_magnitude
    else:
        kwargs["random_human"] = True
    return kwargs


def _trial_seeds(
    cfg: MailRecipeConfig, table: int, start: int, per_cell: int
) -> tuple[list[int], list[tuple[int, int]]]:
    """Trial seeds with at least ``per_cell`` trials in every cell, and each seed's cell.

    With LeRobot peers (or ``contiguous_seeds``) the seeds are contiguous from ``start``
    (``lerobot-eval`` runs ``start, start + 1, ...``), a multiple of the eval batch; without,
    exactly the first ``per_cell`` seeds of every cell. A cell is ``(robot mode, human mode)``
    (``-1``: no human).
    """
    env = MailDeliveryEnv(**_env_kwargs(cfg, table))
    cells: list[tuple[int, int]] = []
    seed = start
    need = md.N_MODES if table == 2 else md.N_MODES**2

    def draw() -> None:
        nonlocal seed
        _, info = env.reset(seed=seed)
        cells.append((int(info["robot_mode"]), int(info["human_mode"])))
        seed += 1

    while True:
        draw()
        counts = {c: cells.count(c) for c in set(cells)}
        if len(counts) == need and min(counts.values()) >= per_cell:
            break
    contiguous = bool(cfg.peers) if cfg.contiguous_seeds is None else cfg.contiguous_seeds
    if not contiguous:
        taken: dict[tuple[int, int], int] = {}
        keep = []
        for i, cell in enumerate(cells):
            if taken.get(cell, 0) < per_cell:
                taken[cell] = taken.get(cell, 0) + 1
                keep.append(i)
        return [start + i for i in keep], [cells[i] for i in keep]
    batch = min(cfg.peer_eval_batch, len(cells))
    while len(cells) % batch:
        draw()
    return list(range(start, seed)), cells


@dataclass
class _Rollout:
    success: torch.Tensor  # (B,) bool
    delivered: torch.Tensor  # (B,) long
    robot: torch.Tensor  # (B,)
    human: torch.Tensor  # (B,) (-1: none)
    tool: list[NDArray[Any]]  # per trial (L+1, 3)
    belief: list[NDArray[Any]]  # per trial (L, S)
    costs: list[NDArray[Any]]  # per trial (L, S) mode costs of the observed states
    layouts: list[NDArray[Any]]  # per trial (L+1, 6, 3)
    push_step: torch.Tensor  # (B,)
    moved_step: torch.Tensor  # (B,)


def _policy(cfg: MailRecipeConfig, method: _Method, arm: KinematicArm, mode: int) -> EIOCPolicy:
    prior = torch.zeros(md.N_MODES, dtype=F64)
    prior[mode] = 1.0
    transition: torch.Tensor | str = "uniform" if method.transition is None else method.transition
    kw: dict[str, Any] = {
        "transition": transition,
        "prior": prior,
        "learnable": False,
        "tempering": method.tempering,
    }
    belief = (
        ModeBeliefFilter(md.N_MODES, **kw)
        if method.variant is None
        else _VariantFilter(md.N_MODES, method.variant, _variant_model(cfg, method), **kw)
    )
    n = arm.n_joints
    features = TaskFrameFeatures(arm, N_FRAMES, frames_at=n + 3, phase_at=n + 3 + 3 * N_FRAMES)
    action = FrameToJointAction(features, ik_iters=cfg.ik_iters, max_speed=cfg.max_speed)
    return EIOCPolicy(
        method.ensemble,
        method.dynamics,
        belief_filter=belief,
        controller="belief",
        feature_map=features,
        action_map=action,
        evidence=method.evidence,
        intent_gate=method.gate,
    )


def _variant_model(cfg: MailRecipeConfig, method: _Method) -> tuple[Any, Any]:
    variant = method.variant
    if variant is not None and variant.kind == "transition":
        return method.ensemble, _evidence_dynamics(method.dynamics, variant.param)
    return method.ensemble, method.dynamics


def _rollout(
    cfg: MailRecipeConfig, method: _Method, env_kwargs: dict[str, Any], seeds: Sequence[int]
) -> _Rollout:
    """Run the method's policy in one env per seed, batched over the trials of each mode."""
    envs = [MailDeliveryEnv(**env_kwargs) for _ in seeds]
    first = [env.reset(seed=int(seed)) for env, seed in zip(envs, seeds, strict=True)]
    obs = [o for o, _ in first]
    infos = [info for _, info in first]  # each env's latest info
    robot = torch.tensor([info["robot_mode"] for _, info in first])
    human = torch.tensor([info["human_mode"] for _, info in first])
    arm = envs[0].arm
    b = len(seeds)
    done = np.zeros(b, dtype=bool)
    success = np.zeros(b, dtype=bool)
    beliefs: list[list[NDArray[Any]]] = [[] for _ in range(b)]
    costs: list[list[NDArray[Any]]] = [[] for _ in range(b)]
    layouts: list[list[NDArray[Any]]] = [[env.layout.copy()] for env in envs]
    tools: list[list[NDArray[Any]]] = [[env.tool_position.copy()] for env in envs]
    for mode in range(md.N_MODES):
        idx = (robot == mode).nonzero().flatten().tolist()
        if not idx:
            continue
        policy = _policy(cfg, method, arm, mode)
        policy.reset(len(idx))
        for _ in range(cfg.episode_steps):
            active = [i for i in idx if not done[i]]
            if not active:
                break
            o = torch.as_tensor(
                np.stack(
                    [
                        np.concatenate([obs[i]["agent_pos"], obs[i]["environment_state"]])
                        for i in idx
                    ]
                )
            )
            bf = policy.belief_filter
            if isinstance(bf, _VariantFilter):
                bf.x = policy.features(o)
                bf.frozen = torch.tensor(
                    [_in_push(infos[i], envs[i].step_count, bf.variant) for i in idx]
                )
            action = policy.select_action(o).numpy()
            belief = policy.belief.numpy()
            with torch.no_grad():
                mode_costs = method.ensemble.mode_costs(policy.features(o)).numpy()
            for row, i in enumerate(idx):
                if done[i]:
                    continue
                beliefs[i].append(belief[row])
                costs[i].append(mode_costs[row])
                obs[i], _, terminated, _, info = envs[i].step(action[row].astype(np.float32))
                infos[i] = info
                layouts[i].append(envs[i].layout.copy())
                tools[i].append(envs[i].tool_position.copy())
                if terminated:
                    done[i], success[i] = True, bool(info["is_success"])
    return _Rollout(
        torch.from_numpy(success),
        torch.tensor([env.delivered for env in envs]),
        robot,
        human,
        [np.stack(v) for v in tools],
        [np.stack(v) for v in beliefs],
        [np.stack(v) for v in costs],
        [np.stack(v) for v in layouts],
        torch.tensor([info["push_step"] for info in infos]),
        torch.tensor([info["moved_step"] for info in infos]),
    )


def _in_push(info: Mapping[str, Any], step: int, variant: EvidenceVariant) -> bool:
    """The observation after ``step`` steps comes from a pushed step (or ``param`` after).

    ``info`` is the env's latest (its ``push_step`` and ``push_end`` so far).
    """
    p = int(info["push_step"])
    if variant.kind != "oracle" or p < 0:
        return False
    return p + 1 <= step <= int(info["push_end"]) + int(variant.param)


def _cells(
    success: torch.Tensor, robot: torch.Tensor, human: torch.Tensor | None
) -> list[SuccessRate]:
    """Success per commanded mode (``human`` None: Table 2) or per (robot, human) pair."""
    if human is None:
        return [success_rate(success[robot == m]) for m in range(md.N_MODES)]
    return [
        success_rate(success[(robot == r) & (human == h)])
        for r in range(md.N_MODES)
        for h in range(md.N_MODES)
    ]


def _table_row(
    name: str,
    success: torch.Tensor,
    robot: torch.Tensor,
    human: torch.Tensor | None = None,
    **kw: Any,
) -> TableRow:
    """A Table 2 row (``human`` None) or a Table 3 row from per-trial successes."""
    return TableRow(name, _cells(success, robot, human), success_rate(success), **kw)


def diagnose_failures(roll: _Rollout, push_duration: int) -> list[dict[str, Any]]:
    """What the failed Table 3 trials did, per (robot, human) cell with a failure.

    For every failed trial: the mode the robot believed (argmax of the belief) at the push's
    first step and after its last pushed step, the mailbox it delivered to (``-1``: none), and,
    for a robot in an orange mode, whether the pushed tool passed closer to the *other* orange
    mailbox than to the robot's own (the closest approach over the push window, horizontally).

    Args:
        roll: Table 3 rollouts (with a push in every trial).
        push_duration: Steps of the push.

    Returns:
        One dict per cell with a failure: ``robot``, ``human``, ``failures``,
        ``lost_before_push`` (believed another mode when the push began), ``switched_in_push``
        (believed its own mode when the push began, another one at its end), ``kept_mode``
        (believed its own mode at the end of the push), ``delivered`` (counts per mailbox,
        ``"none"`` for no delivery) and ``push_nearer_other`` (orange modes only: failures whose
        push passed closer to the other orange mailbox than to the robot's own); the cells
        ``(1, 0)`` and ``(2, 0)`` add :func:`push_aim`'s ``pushed`` (all pushed trials of the
        cell), ``aimed_other`` (of them, aimed nearer the other orange mailbox) and
        ``failed_aimed_other``.
    """
    out: dict[tuple[int, int], dict[str, Any]] = {}
    for i in (~roll.success).nonzero().flatten().tolist():
        r, h = int(roll.robot[i]), int(roll.human[i])
        p = int(roll.push_step[i])
        belief, tool, layout = roll.belief[i], roll.tool[i], roll.layouts[i]
        if p < 0 or h < 0:
            continue
        before = int(np.argmax(belief[min(p, len(belief) - 1)]))
        after = int(np.argmax(belief[min(p + push_duration, len(belief) - 1)]))
        cell = out.setdefault(
            (r, h),
            {"robot": r, "human": h, "failures": 0, "lost_before_push": 0, "switched_in_push": 0,
             "kept_mode": 0, "delivered": {}, "push_nearer_other": 0},
        )  # fmt: skip
        cell["failures"] += 1
        if before != r:
            cell["lost_before_push"] += 1
        elif after != r:
            cell["switched_in_push"] += 1
        if after == r:
            cell["kept_mode"] += 1
        key = str(int(roll.delivered[i])) if int(roll.delivered[i]) >= 0 else "none"
        cell["delivered"][key] = cell["delivered"].get(key, 0) + 1
        if r in (1, 2):
            seg = tool[p : p + push_duration + 1, :2]
            boxes = layout[min(p, len(layout) - 1), 3:, :2]  # (3, 2) where they are at the push
            approach = np.linalg.norm(seg[:, None] - boxes[None], axis=-1).min(0)  # (3,)
            cell["push_nearer_other"] += int(approach[3 - r] < approach[r])
    for aim in push_aim(roll):
        at = (aim["robot"], aim["human"])
        if at in out:
            out[at]["aimed_other"] = aim["aimed_other"]
            out[at]["failed_aimed_other"] = aim["failed_aimed_other"]
            out[at]["pushed"] = aim["trials"]
    return [out[k] for k in sorted(out)]


def push_aim(roll: _Rollout) -> list[dict[str, Any]]:
    """Where the pushes to mailbox 0 of an orange-mode robot were aimed, per cell.

    At the push's first step the human's direction (tool to the human's mailbox,
    horizontally) makes an angle with the direction to every mailbox; a push is *aimed nearer
    the other* orange mailbox when that angle is smaller for the other orange mailbox than for
    the robot's own, i.e. the push looks more like "go to the other orange mailbox" (a
    compatible switch) than like "keep going" (a push to mailbox 0 after the orange area
    is one the demonstrations never show).

    Args:
        roll: Table 3 rollouts.

    Returns:
        One dict per cell ``(1, 0)``, ``(2, 0)`` with a pushed trial: ``robot``,
        ``human``, ``trials`` (pushed), ``aimed_other``, ``failed_aimed_other`` and
        ``failed_rest`` (failures among the others).
    """
    out: dict[tuple[int, int], dict[str, Any]] = {}
    for i in range(len(roll.success)):
        r, h, p = int(roll.robot[i]), int(roll.human[i]), int(roll.push_step[i])
        if r not in (1, 2) or h != 0 or p < 0:
            continue
        tool = roll.tool[i][p, :2]
        boxes = roll.layouts[i][min(p, len(roll.layouts[i]) - 1), 3:, :2] - tool  # (3, 2)
        unit = boxes / np.linalg.norm(boxes, axis=-1, keepdims=True).clip(1e-12)
        cos = unit @ unit[h]  # (3,) cosine of the angle to the human's direction
        aimed = bool(cos[3 - r] > cos[r])
        cell = out.setdefault(
            (r, h),
            {"robot": r, "human": h, "trials": 0, "aimed_other": 0, "failed_aimed_other": 0,
             "failed_rest": 0},
        )  # fmt: skip
        cell["trials"] += 1
        cell["aimed_other"] += int(aimed)
        failed = not bool(roll.success[i])
        cell["failed_aimed_other"] += int(failed and aimed)
        cell["failed_rest"] += int(failed and not aimed)
    return [out[k] for k in sorted(out)]


def _table_rows(
    cfg: MailRecipeConfig,
    method: _Method,
    seeds2: Sequence[int],
    seeds3: Sequence[int] | None,
) -> tuple[TableRow, TableRow | None, dict[int, _Rollout]]:
    """Run a method on the Table 2 (and 3) seeds in the env loop; its rows and rollouts."""
    rows: list[TableRow] = []
    logs: dict[int, _Rollout] = {}
    for table, seeds in ((2, seeds2), (3, seeds3)):
        if seeds is None:
            continue
        t0 = time.perf_counter()
        roll = _rollout(cfg, method, _env_kwargs(cfg, table), seeds)
        human = roll.human if table == 3 else None
        failures = diagnose_failures(roll, cfg.push_duration) if table == 3 else []
        rows.append(
            _table_row(
                method.name,
                roll.success,
                roll.robot,
                human,
                via="env loop",
                seconds=time.perf_counter() - t0,
                notes=method.notes,
                failures=failures,
            )
        )
        logs[table] = roll
    return rows[0], rows[1] if len(rows) > 1 else None, logs


# ---------------------------------------------------------------------------- LeRobot peers
def _cli(name: str) -> str:
    path = Path(sys.executable).parent / name
    found = str(path) if path.exists() else shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"{name} is not installed next to {sys.executable}")
    return found


def _run_cli(args: list[str], log: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "OMP_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
        "PYTHONPATH": os.pathsep.join(
            [
                str(root),
                str(root / "plugins" / "lerobot_policy_eioc"),
                os.environ.get("PYTHONPATH", ""),
            ]
        ),
    }
    with log.open("w") as handle:
        proc = subprocess.run(
            [*args, "--env.discover_packages_path=torch_eioc.integrations.lerobot"]
            if "lerobot-eval" in args[0]
            else args,
            env=env,
            stdout=handle,
            stderr=subprocess.STDOUT,
            text=True,
        )
    if proc.returncode != 0:
        raise RuntimeError(f"{args[0]} failed ({proc.returncode}); see {log}")


#: ``--policy.normalization_mapping`` of the peers. LeRobot's defaults normalise
#: ``observation.state`` by the dataset's ``std + eps`` (ACT, ``MEAN_STD``, ``eps = 1e-8``) or
#: by its range ``max - min`` (Diffusion, ``MIN_MAX``, which substitutes ``eps`` only for a
#: range of exactly 0), and the demonstrations never turn the iiwa's last joint (std ~5e-18,
#: range ~6e-17: round-off, not 0), so under the trials' motor noise that joint reached ~2.5e5
#: (ACT) and ~9e13 (Diffusion) after normalisation and both peers failed every trial; and they
#: leave ``observation.environment_state`` (the layout) unnormalised. Here the joints
#: (radians, O(1)) pass unchanged and the environment state is normalised like the action.
PEER_NORMALIZATION: dict[str, dict[str, str]] = {
    "act": {"VISUAL": "MEAN_STD", "STATE": "IDENTITY", "ENV": "MEAN_STD", "ACTION": "MEAN_STD"},
    "diffusion": {"VISUAL": "MEAN_STD", "STATE": "IDENTITY", "ENV": "MIN_MAX", "ACTION": "MIN_MAX"},
}


def _peer_steps(cfg: MailRecipeConfig, peer: str) -> int:
    """Training steps of a peer (``peer`` in :data:`_PEER_VARIANTS`)."""
    if peer == "act_long":
        return cfg.act_long_steps
    if peer == "diffusion_long":
        return cfg.diffusion_long_steps
    return cfg.act_steps if peer == "act" else cfg.diffusion_steps


def _peer_policy(peer: str) -> str:
    """LeRobot policy type of a peer (``"act_long"`` is ACT, ``"diffusion_long"`` Diffusion)."""
    return peer.removesuffix("_long")


def _peer_workers(peer: str) -> int:
    """``--num_workers`` of a peer's training (Diffusion's batches are data-loading bound)."""
    return 1 if peer == "diffusion_long" else 0


def _peer_args(cfg: MailRecipeConfig, peer: str) -> list[str]:
    norm = f"--policy.normalization_mapping={json.dumps(PEER_NORMALIZATION[_peer_policy(peer)])}"
    if _peer_policy(peer) == "act":
        return [
            "--policy.type=act",
            "--policy.chunk_size=10",
            "--policy.n_action_steps=5",
            "--policy.dim_model=64",
            "--policy.dim_feedforward=256",
            "--policy.n_heads=4",
            "--policy.n_encoder_layers=2",
            "--policy.n_vae_encoder_layers=2",
            "--policy.optimizer_lr=1e-3",
            norm,
            f"--steps={_peer_steps(cfg, peer)}",
        ]
    return [
        "--policy.type=diffusion",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
        "--policy.n_obs_steps=2",
        "--policy.down_dims=[64,128]",
        "--policy.num_inference_steps=10",
        *(
            [
                f"--policy.optimizer_lr={DIFFUSION_LONG_LR}",
                f"--policy.scheduler_warmup_steps={DIFFUSION_LONG_WARMUP}",
            ]
            if peer == "diffusion_long"
            else ["--policy.scheduler_warmup_steps=20"]
        ),
        norm,
        f"--steps={_peer_steps(cfg, peer)}",
    ]


def _train_peer(cfg: MailRecipeConfig, peer: str, data: _Data, out: Path) -> tuple[Path, float]:
    """Train a peer with ``lerobot-train``; its checkpoint and the training time (s).

    With ``cfg.reuse_peers``, a checkpoint trained with the same arguments is reused (after
    waiting for a training in progress, marked by ``RUNNING``) and its recorded time returned.
    """
    run = out / "work" / "peers" / f"{peer}_{data.name}"
    checkpoint = run / "checkpoints" / "last" / "pretrained_model"
    info_path = run.parent / f"{peer}_{data.name}_train.json"
    marker = run.parent / f"{peer}_{data.name}.RUNNING"
    steps = _peer_steps(cfg, peer)
    settings: dict[str, Any] = {
        "args": _peer_args(cfg, peer),
        "batch": cfg.peer_batch,
        "seed": cfg.seed,
    }
    if _peer_workers(peer):
        settings["workers"] = _peer_workers(peer)
    if cfg.reuse_peers:
        while marker.exists():
            time.sleep(30)
        if info_path.exists() and checkpoint.exists():
            info = json.loads(info_path.read_text())
            if info.get("settings") == settings:
                return checkpoint, float(info["seconds"])
    if run.exists():
        shutil.rmtree(run)
    run.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(str(os.getpid()))
    t0 = time.perf_counter()
    try:
        _train_cli(cfg, peer, data, run, steps)
    finally:
        marker.unlink(missing_ok=True)
    seconds = time.perf_counter() - t0
    info_path.write_text(json.dumps({"settings": settings, "steps": steps, "seconds": seconds}))
    return checkpoint, seconds


def _train_cli(cfg: MailRecipeConfig, peer: str, data: _Data, run: Path, steps: int) -> None:
    _run_cli(
        [
            _cli("lerobot-train"),
            *_peer_args(cfg, peer),
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--dataset.repo_id={data.repo_id}",
            f"--dataset.root={data.root}",
            f"--output_dir={run}",
            f"--batch_size={cfg.peer_batch}",
            f"--save_freq={steps}",
            f"--log_freq={max(steps // 10, 1)}",
            f"--num_workers={_peer_workers(peer)}",
            "--wandb.enable=false",
            f"--seed={cfg.seed}",
        ],
        run.parent / f"{peer}_{data.name}_train.log",
    )


def _eval_peer(
    cfg: MailRecipeConfig, checkpoint: Path, table: int, seeds: list[int], out: Path, tag: str
) -> torch.Tensor:
    """``lerobot-eval`` on the table's env over the seeds; per-trial success ``(B,)``.

    With ``cfg.reuse_peers``, the successes of an earlier evaluation with exactly the same
    arguments (recorded beside its log) are reused.
    """
    run = out / "work" / "peers" / f"eval_{tag}_table{table}"
    record = run.parent / f"eval_{tag}_table{table}.json"
    kw = _env_kwargs(cfg, table)
    flags = [
        "--env.type=eioc_mail_delivery",
        f"--env.arm={cfg.arm}",
        f"--env.horizon={cfg.horizon}",
        f"--env.fps={cfg.fps}",
        f"--env.episode_length={cfg.episode_steps}",
        f"--env.motor_noise={cfg.motor_noise}",
        f"--env.push_fraction=[{cfg.push_fraction[0]},{cfg.push_fraction[1]}]",
        f"--env.push_phase=[{cfg.push_phase[0]},{cfg.push_phase[1]}]",
        f"--env.push_duration={cfg.push_duration}",
    ]
    if table == 2:
        lo, hi = kw["move_magnitude"]
        flags.append(f"--env.move_magnitude=[{lo},{hi}]")
    else:
        flags.append("--env.random_human=true")
    args = [
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *flags,
        f"--eval.n_episodes={len(seeds)}",
        f"--eval.batch_size={min(cfg.peer_eval_batch, len(seeds))}",
        "--eval.use_async_envs=false",
        f"--seed={seeds[0]}",
        f"--output_dir={run}",
    ]
    if cfg.reuse_peers and record.exists():
        saved = json.loads(record.read_text())
        if saved.get("args") == args:
            return torch.tensor([bool(v) for v in saved["successes"]])
    if run.exists():
        shutil.rmtree(run)
    run.parent.mkdir(parents=True, exist_ok=True)
    _run_cli([_cli("lerobot-eval"), *args], run.parent / f"eval_{tag}_table{table}.log")
    info = json.loads((run / "eval_info.json").read_text())
    successes = [bool(v) for v in info["per_task"][0]["metrics"]["successes"]]
    record.write_text(json.dumps({"args": args, "successes": successes}))
    return torch.tensor(successes)


def _peer_rows(
    cfg: MailRecipeConfig,
    report: MailReport,
    peer: str,
    data: _Data,
    small: _Data,
    out: Path,
    trials2: tuple[list[int], torch.Tensor],
    trials3: tuple[list[int], torch.Tensor, torch.Tensor],
) -> None:
    """Train a peer on a dataset and add its Table 2 and 3 rows.

    Table 3 is run on the main dataset, and for ACT (``"act"``, ``"act_long"``) and
    ``"diffusion_long"`` also on the larger one (the 2,000- and 6,000-step ACT on the same data
    and seeds).
    """
    checkpoint, trained = _train_peer(cfg, peer, data, out)
    label = "ACT" if _peer_policy(peer) == "act" else "Diffusion"
    steps = _peer_steps(cfg, peer)
    if peer == "act_long":
        label += f", {steps} steps"
    elif peer == "diffusion_long":
        label += f", {steps} steps, lr {DIFFUSION_LONG_LR:g}"
    name = f"LeRobot {label} ({data.joints.shape[0]} demonstrations)"
    t0 = time.perf_counter()
    s2 = _eval_peer(cfg, checkpoint, 2, trials2[0], out, f"{peer}_{data.name}")
    report.table2.append(
        _table_row(
            name,
            s2,
            trials2[1],
            via="lerobot-eval",
            seconds=trained + time.perf_counter() - t0,
            notes=f"{steps} training steps in {trained:.0f} s; normalisation "
            + ", ".join(
                f"{k} {v}"
                for k, v in PEER_NORMALIZATION[_peer_policy(peer)].items()
                if k != "VISUAL"
            ),
        )
    )
    _write(report, out)  # the Table 2 row is kept should the Table 3 evaluation be stopped
    if data is small or _peer_policy(peer) == "act" or peer in _LARGE_ONLY:
        t0 = time.perf_counter()
        s3 = _eval_peer(cfg, checkpoint, 3, trials3[0], out, f"{peer}_{data.name}")
        report.table3.append(
            _table_row(
                name,
                s3,
                trials3[1],
                trials3[2],
                via="lerobot-eval",
                seconds=time.perf_counter() - t0,
            )
        )


# ---------------------------------------------------------------------------- main
def main(cfg: MailRecipeConfig) -> MailReport:
    """Run the recipe (see the module docs).

    Args:
        cfg: Settings.

    Returns:
        The :class:`MailReport`; ``table.md``, ``metrics.json`` and the figures are written to
        ``cfg.out_dir``.
    """
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = MailReport(cfg)
    arm = _arm(cfg)

    t0 = time.perf_counter()
    small = _dataset(cfg, arm, cfg.n_per_mode, cfg.seed, out, f"mail_{md.N_MODES * cfg.n_per_mode}")
    datasets = [small]
    if cfg.large_per_mode > 0:
        datasets.append(
            _dataset(
                cfg,
                arm,
                cfg.large_per_mode,
                cfg.seed + 1,
                out,
                f"mail_{md.N_MODES * cfg.large_per_mode}",
            )
        )
    report.timings["data"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    labels: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    for data in datasets:
        trees = cfg.cluster_trees if data is small else cfg.cluster_trees_large
        seed = cfg.seed if data is small else cfg.seed + 1
        row, forest_labels, km_labels = _clustering(cfg, data, trees, seed)
        report.clustering.append(row)
        labels[data.name] = (forest_labels, km_labels)
    report.timings["clustering"] = time.perf_counter() - t0
    _write(report, out)

    t0 = time.perf_counter()
    own = _match_labels(labels[small.name][0], small.modes) if cfg.own_clustering_row else None
    if own is not None and bool((torch.bincount(own, minlength=md.N_MODES) == 0).any()):
        own = None
    methods = _methods(cfg, small, own)
    if len(datasets) > 1:
        big, big_raw, big_dyn = _fit(
            cfg, datasets[1], datasets[1].modes, members=cfg.members, gmm=False
        )
        methods.append(
            _Method(
                f"EIOC ({datasets[1].joints.shape[0]} demonstrations)",
                big,
                big_raw,
                big_dyn,
                methods[0].transition,
                "as EIOC (proposed), on the larger dataset",
            )
        )
    report.timings["fit"] = time.perf_counter() - t0

    seeds2, cells2 = _trial_seeds(cfg, 2, cfg.seed + 20_000, cfg.table2_layouts)
    seeds3, cells3 = _trial_seeds(cfg, 3, cfg.seed + 30_000, cfg.table3_trials)
    robot2 = torch.tensor([c[0] for c in cells2])
    robot3 = torch.tensor([c[0] for c in cells3])
    human3 = torch.tensor([c[1] for c in cells3])
    logs: dict[str, dict[int, _Rollout]] = {}
    for method in methods:
        skip3 = method.name.startswith("EIOC on its own")
        row2, row3, logs[method.name] = _table_rows(cfg, method, seeds2, None if skip3 else seeds3)
        report.table2.append(row2)
        if row3 is not None:
            report.table3.append(row3)
        _write(report, out)
    report.timings["trials"] = sum(r.seconds for r in report.table2 + report.table3)
    report.files += _plots(cfg, small, labels[small.name], methods, logs, out)

    for peer in cfg.peers:
        for data in datasets:
            if peer in _LARGE_ONLY and data is small:
                continue
            try:
                _peer_rows(
                    cfg, report, peer, data, small, out, (seeds2, robot2), (seeds3, robot3, human3)
                )
            except (RuntimeError, FileNotFoundError, KeyError, ValueError) as err:
                report.notes.append(f"{peer} on {data.name} failed: {err}")
            _write(report, out)
    _write(report, out)
    report.files += [str(out / "table.md"), str(out / "metrics.json")]
    return report


def _write(report: MailReport, out: Path) -> None:
    """Write ``table.md`` and ``metrics.json`` (after every stage, so a long run keeps them)."""
    (out / "table.md").write_text(render_table(report))
    (out / "metrics.json").write_text(json.dumps(_jsonable(report), indent=2))


# ---------------------------------------------------------------------------- output
def _rate(rate: SuccessRate) -> str:
    return (
        f"{100 * rate.rate:.0f}% [{100 * rate.low:.0f}, {100 * rate.high:.0f}] "
        f"({rate.successes}/{rate.trials})"
    )


#: The paper's Table 2 (successes of 5 per mode) and Table 3 (``[human][robot]``, of 5).
_PAPER_TABLE2 = (("baseline", (1, 0, 0)), ("proposed", (5, 5, 4)))
_PAPER_TABLE3 = ((5, 5, 5), (5, 5, 4), (4, 5, 4))


def _counts_rate(successes: int, trials: int) -> SuccessRate:
    return success_rate(torch.arange(trials) < successes)


def render_table(report: MailReport) -> str:
    """The report as markdown (clustering, Table 2, Table 3).

    Args:
        report: A report of :func:`main`.

    Returns:
        Markdown text.
    """
    cfg = report.config
    lines = [
        f"## Mail delivery on the simulated {cfg.arm} (T = {cfg.horizon} at {cfg.fps} Hz, "
        f"motor noise {cfg.motor_noise} rad/step)",
        "",
        "### Trajectory clustering (Fig. 18; adjusted Rand index vs the demonstrated modes)",
        "",
        "| demonstrations | random-trees embedding | k-means (flattened, best of "
        f"{cfg.kmeans_inits}) | k-means (trees' features) | trees |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c in report.clustering:
        km = "-" if c.ari_kmeans_trees is None else f"{c.ari_kmeans_trees:.3f}"
        lines.append(
            f"| {c.n_demos} | {c.ari_forest:.3f} | {c.ari_kmeans:.3f} | {km} | {c.trees} |"
        )
    lo, hi = cfg.move_magnitude
    lines += [
        "",
        f"### Table 2: unseen random layouts, motor noise, target mailbox moved {100 * lo:.0f}-"
        f"{100 * hi:.0f} cm on the fly (paper: baseline 1/5, 0/5, 0/5; proposed 5/5, 5/5, 4/5)",
        "",
        "| method | mode 0 | mode 1 | mode 2 | all | run by |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in report.table2:
        cells = " | ".join(_rate(c) for c in r.cells)
        lines.append(f"| {r.name} | {cells} | {_rate(r.overall)} | {r.via} |")
    for name, counts in _PAPER_TABLE2:
        rates = [_counts_rate(k, 5) for k in counts]
        cells = " | ".join(_rate(c) for c in rates)
        total = _counts_rate(sum(counts), 5 * len(counts))
        lines.append(f"| paper: {name} (Baxter, 5 layouts per mode) | {cells} | {_rate(total)} | "
                     "paper's Table 2 |")  # fmt: skip
    f0, f1 = cfg.push_fraction
    lines += [
        "",
        f"### Table 3: a human guides the tool {100 * f0:.0f}-{100 * f1:.0f}% of the way to the "
        "human's mailbox after the via area (R = robot's mode, H = human's; success = the "
        "human's route if compatible, else the robot's). Paper: 42/45.",
        "",
        "| robot, human | " + " | ".join(r.name for r in report.table3) + " | paper (proposed) |",
        "| --- " * (len(report.table3) + 2) + "|",
    ]
    for rm in range(md.N_MODES):
        for hm in range(md.N_MODES):
            kind = "follow" if md.compatible_modes(rm, hm) and rm != hm else (
                "keep" if rm == hm else "reject")  # fmt: skip
            cells = " | ".join(_rate(row.cells[3 * rm + hm]) for row in report.table3)
            paper = _rate(_counts_rate(_PAPER_TABLE3[hm][rm], 5))
            lines.append(f"| R{rm} H{hm} ({kind}) | {cells} | {paper} |")
    overall = " | ".join(_rate(row.overall) for row in report.table3)
    lines.append(f"| all | {overall} | {_rate(_counts_rate(42, 45))} |")
    diagnosed = [r for r in report.table3 if r.failures and r.name.startswith("EIOC")]
    if diagnosed:
        lines += [
            "",
            "Table 3 failures of the EIOC rows, by what the belief (its argmax) did around the "
            "push; `pushed nearer the other`: orange modes only, pushes that passed nearer the "
            "other orange mailbox than the robot's own; `aimed nearer the other`: pushes to "
            "mailbox 0 whose direction at their start was nearer in angle to the other orange "
            "mailbox than to the robot's own (`push_aim`), failed of all such trials in the cell:",
            "",
            "| method | cell | failed | lost its mode before | switched during | kept its mode "
            "| delivered to | pushed nearer the other | aimed nearer the other: failed of |",
            "| --- " * 9 + "|",
        ]
        lines += [_failure_row(row.name, cell) for row in diagnosed for cell in row.failures]
    notes = [f"- {r.name}: {r.notes}" for r in report.table2 if r.notes]
    notes += [f"- {note}" for note in report.notes]
    if notes:
        lines += ["", "Notes:", *notes]
    lines += ["", "95% Wilson intervals in brackets; every method ran the same seeds (paired)."]
    return "\n".join(lines) + "\n"


def _failure_row(method: str, cell: dict[str, Any]) -> str:
    """One table row of :func:`diagnose_failures`'s summary of a cell."""
    delivered = ", ".join(
        f"{'none' if k == 'none' else 'mailbox ' + k}: {v}"
        for k, v in sorted(cell["delivered"].items())
    )
    nearer = str(cell["push_nearer_other"]) if cell["robot"] in (1, 2) else "-"
    aimed = (
        f"{cell['failed_aimed_other']} of {cell['aimed_other']} ({cell['pushed']} pushed)"
        if "aimed_other" in cell
        else "-"
    )
    return (
        f"| {method} | R{cell['robot']} H{cell['human']} | {cell['failures']} "
        f"| {cell['lost_before_push']} | {cell['switched_in_push']} | {cell['kept_mode']} "
        f"| {delivered} | {nearer} | {aimed} |"
    )


def _jsonable(report: MailReport) -> dict[str, Any]:
    return {
        "config": jsonable(asdict(report.config)),
        "clustering": [jsonable(asdict(r)) for r in report.clustering],
        "table2": [jsonable(asdict(r)) for r in report.table2],
        "table3": [jsonable(asdict(r)) for r in report.table3],
        "notes": report.notes,
        "timings": report.timings,
    }


_LANDMARK_STYLE = (
    ("mail", "saddlebrown", "s"),
    ("cyan", "c", "o"),
    ("orange", "orange", "o"),
    ("mailbox 0", "navy", "^"),
    ("mailbox 1", "purple", "^"),
    ("mailbox 2", "green", "^"),
)


def _draw_layout(ax: Any, layout: NDArray[Any], *, legend: bool = False) -> None:
    for (name, colour, marker), point in zip(_LANDMARK_STYLE, layout, strict=True):
        ax.plot(
            point[0], point[1], marker, color=colour, ms=11, mec="k", label=name if legend else None
        )


def _plot_clustering(data: _Data, labels: tuple[torch.Tensor, torch.Tensor], out: Path) -> str:
    """Fig. 18: the demonstrations in the mailbox-0 frame (x-y), coloured by the clusterings."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4))
    rel = data.features[..., 9:11].numpy()  # the tool in the mailbox-0 frame, x-y
    forest_labels, km_labels = labels
    for ax, lab, title in (
        (axes[0], km_labels, "k-means"),
        (axes[1], forest_labels, "random embedding"),
    ):
        for i in range(rel.shape[0]):
            ax.plot(rel[i, :, 0], rel[i, :, 1], ":", color=f"C{int(lab[i])}", lw=1.5)
            ax.plot(rel[i, -1, 0], rel[i, -1, 1], "o", color=f"C{int(data.modes[i])}", ms=5)
        ax.set_title(f"{title} (dots: the true mode's colour at the end)", fontsize=9)
        ax.set_xlabel("x in the mailbox-0 frame (m)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y in the mailbox-0 frame (m)")
    fig.tight_layout()
    return save_figure(fig, out / "fig18_clustering.png")


def _plots(
    cfg: MailRecipeConfig,
    data: _Data,
    labels: tuple[torch.Tensor, torch.Tensor],
    methods: list[_Method],
    logs: dict[str, dict[int, _Rollout]],
    out: Path,
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = [_plot_clustering(data, labels, out)]

    eioc, base = methods[0].name, methods[1].name

    def belief_plot(ax: Any, roll: _Rollout, i: int, title: str) -> None:
        bel = roll.belief[i]
        for s in range(md.N_MODES):
            ax.plot(bel[:, s], color=f"C{s}", lw=2, label=f"mode {s}")
        marks = (
            (int(roll.push_step[i]), "push", "crimson"),
            (int(roll.moved_step[i]), "mailbox moves", "grey"),
        )
        for step, label, colour in marks:  # fmt: skip
            if step >= 0:
                ax.axvline(step, color=colour, ls="--", lw=1, label=label)
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel("step")
        ax.set_ylabel("belief")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)

    def path_plot(ax: Any, roll: _Rollout, i: int, title: str) -> None:
        lay = roll.layouts[i]
        _draw_layout(ax, lay[0], legend=True)
        if int(roll.moved_step[i]) >= 0:
            ax.plot(lay[-1][:, 0], lay[-1][:, 1], "x", color="k", ms=8)
        tool = roll.tool[i]
        ax.plot(tool[:, 0], tool[:, 1], "k-", lw=1.2)
        if int(roll.push_step[i]) >= 0:
            p = int(roll.push_step[i])
            seg = tool[p : p + cfg.push_duration + 1]
            ax.plot(seg[:, 0], seg[:, 1], "-", color="crimson", lw=3, label="push")
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=6, loc="lower left")

    def pick(roll: _Rollout, robot: int, human: int | None = None) -> int:
        mask = roll.robot == robot
        if human is not None:
            mask &= roll.human == human
        idx = mask.nonzero().flatten()
        return int(idx[0]) if idx.numel() else 0

    # Figs. 19/20: the baseline's path and mode history; Fig. 21: EIOC's
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    for row, name in enumerate((base, eioc)):
        roll = logs[name][2]
        i = pick(roll, 1)
        ok = "success" if bool(roll.success[i]) else "failure"
        path_plot(axes[row, 0], roll, i, f"{name.split(':')[0]}: mode 1 commanded ({ok})")
        belief_plot(axes[row, 1], roll, i, "mode belief (Fig. 20 / 21)")
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig20_21_belief.png"))

    # Figs. 22/23: rejection (R1 -> H0) and yielding (R1 -> H2) with EIOC
    roll3 = logs[eioc].get(3)
    if roll3 is not None:
        fig, axes = plt.subplots(2, 3, figsize=(14, 8))
        for row, (human, label) in enumerate(((0, "reject: H wants mailbox 0"),
                                               (2, "yield: H wants mailbox 2"))):  # fmt: skip
            i = pick(roll3, 1, human)
            ok = "success" if bool(roll3.success[i]) else "failure"
            path_plot(axes[row, 0], roll3, i, f"{label} ({ok})")
            belief_plot(axes[row, 1], roll3, i, "estimated mode belief")
            cost = roll3.costs[i]
            ax = axes[row, 2]
            for s in range(md.N_MODES):
                ax.plot(-cost[:, s] + cost.min(-1), color=f"C{s}", lw=1.5, label=f"mode {s}")
            if int(roll3.push_step[i]) >= 0:
                ax.axvline(int(roll3.push_step[i]), color="crimson", ls="--", lw=1)
            ax.set_ylim(-40, 2)
            ax.set_xlabel("step")
            ax.set_ylabel("log-likelihood - best")
            ax.set_title("observation likelihood -J_s (Fig. 22d / 23d)", fontsize=9)
            ax.legend(fontsize=7)
        fig.tight_layout()
        files.append(save_figure(fig, out / "fig22_23_intervention.png"))

    # Fig. 24: the cost-to-go with mode, time and z collapsed, on the first Table 2 layout
    roll2 = logs[eioc][2]
    layout = roll2.layouts[0][0]
    xs = np.linspace(0.3, 0.8, 50)
    ys = np.linspace(-0.55, 0.55, 100)
    zs = np.linspace(0.14, 0.26, 3)
    phases = np.linspace(0.0, 1.0, 11)
    gx, gy = np.meshgrid(xs, ys)
    ens = methods[0].ensemble
    pts = torch.from_numpy(np.stack(np.meshgrid(xs, ys, zs, indexing="xy"), -1).reshape(-1, 3))
    feats = frame_coordinates(pts, torch.from_numpy(layout))  # (P, 18)
    with torch.no_grad():
        logp = torch.stack(
            [
                -ens.mode_costs(torch.cat([feats, torch.full_like(feats[:, :1], float(ph))], -1))
                for ph in phases
            ]
        )  # (phases, P, S)
        logp = torch.logsumexp(logp, dim=(0, 2)).reshape(len(ys), len(xs), len(zs))
        collapsed = -torch.logsumexp(logp, dim=-1).numpy()  # (ny, nx)
    fig, ax = plt.subplots(figsize=(5.5, 8))
    cs = ax.contour(
        gx,
        gy,
        collapsed,
        levels=np.linspace(collapsed.min(), np.percentile(collapsed, 60), 25),
        cmap="viridis",
    )
    fig.colorbar(cs, ax=ax, label="cost-to-go (mode, phase, z collapsed)")
    _draw_layout(ax, layout, legend=True)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Fig. 24: learned cost-to-go of EIOC on an unseen layout", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    files.append(save_figure(fig, out / "fig24_cost.png"))
    return files


def load_report(path: str | Path) -> MailReport:
    """A :class:`MailReport` read back from a ``metrics.json`` that :func:`main` wrote.

    Args:
        path: The ``metrics.json``.

    Returns:
        The report (``files`` empty).
    """
    raw = json.loads(Path(path).read_text())

    def tuples(value: Any) -> Any:
        return tuple(tuples(v) for v in value) if isinstance(value, list) else value

    cfg = MailRecipeConfig(**{k: tuples(v) for k, v in raw["config"].items()})

    def row(r: dict[str, Any]) -> TableRow:
        cells = [SuccessRate(**c) for c in r["cells"]]
        return TableRow(**{**r, "cells": cells, "overall": SuccessRate(**r["overall"])})

    return MailReport(
        cfg,
        clustering=[ClusterRow(**c) for c in raw["clustering"]],
        table2=[row(r) for r in raw["table2"]],
        table3=[row(r) for r in raw["table3"]],
        notes=list(raw["notes"]),
        timings=dict(raw["timings"]),
    )


def _open_report(cfg: MailRecipeConfig) -> tuple[Path, MailReport]:
    """Set ``cfg.threads`` and read the report in ``cfg.out_dir`` (for the partial stages)."""
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    return out, load_report(out / "metrics.json")


def rerun_clustering(cfg: MailRecipeConfig) -> MailReport:
    """Redo only the clustering rows (and Fig. 18) of the report in ``cfg.out_dir``.

    The datasets are recorded again (kept on disk if unchanged) and clustered with ``cfg``'s
    clustering settings; the tables are kept and ``config`` records the new settings.

    Args:
        cfg: Settings (the clustering fields are the ones that matter).

    Returns:
        The updated report, also written to ``table.md`` and ``metrics.json``.
    """
    out, report = _open_report(cfg)
    old = report.config
    changed = {k: getattr(cfg, k) for k in asdict(cfg) if k.startswith(("cluster", "kmeans"))}
    report.config = replace(old, **changed)
    arm = _arm(cfg)
    t0 = time.perf_counter()
    report.clustering = []
    per_modes = [(old.n_per_mode, old.seed)]
    if old.large_per_mode > 0:
        per_modes.append((old.large_per_mode, old.seed + 1))
    for i, (per_mode, seed) in enumerate(per_modes):
        data = _dataset(old, arm, per_mode, seed, out, f"mail_{md.N_MODES * per_mode}")
        trees = cfg.cluster_trees if i == 0 else cfg.cluster_trees_large
        row, forest_labels, km_labels = _clustering(report.config, data, trees, seed)
        report.clustering.append(row)
        if i == 0:
            _plot_clustering(data, (forest_labels, km_labels), out)
    report.timings["clustering"] = time.perf_counter() - t0
    redone = "clustering rows redone by --clustering-only with "
    report.notes = [note for note in report.notes if not note.startswith(redone)]  # the last
    report.notes.append(redone + ", ".join(f"{k}={v}" for k, v in changed.items()))
    _write(report, out)
    return report


def cluster_panel(
    cfg: MailRecipeConfig, small_seeds: Sequence[int], large_seeds: Sequence[int]
) -> list[ClusterRow]:
    """The clustering of Fig. 18 on datasets recorded with other seeds (robustness).

    Every seed records ``3 * n_per_mode`` (``small_seeds``) or ``3 * large_per_mode``
    (``large_seeds``) demonstrations as :func:`main` does (seed ``cfg.seed`` and
    ``cfg.seed + 1`` are the report's datasets), in memory: the joints and the layout are
    rounded to float32 as the LeRobot dataset stores them, not written. The rows go to
    ``cluster_panel.json`` and ``cluster_panel.md`` in ``cfg.out_dir``.

    Args:
        cfg: Settings (the clustering fields, ``n_per_mode``, ``large_per_mode``).
        small_seeds: Seeds of the main-size datasets.
        large_seeds: Seeds of the large datasets (ignored if ``large_per_mode`` is 0).

    Returns:
        One :class:`ClusterRow` per dataset.
    """
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arm = _arm(cfg)
    sets = [(cfg.n_per_mode, list(small_seeds), cfg.cluster_trees)]
    if cfg.large_per_mode > 0:
        sets.append((cfg.large_per_mode, list(large_seeds), cfg.cluster_trees_large))
    rows: list[ClusterRow] = []
    for per_mode, seeds, trees in sets:
        for seed in seeds:
            rec = _record(cfg, arm, per_mode, seed)
            layouts = rec.layouts.to(torch.float32).to(F64)
            tool = arm.fk(rec.joints.to(torch.float32).to(F64))
            features = frame_coordinates(tool, layouts.unsqueeze(1))
            row, _, _ = _cluster(cfg, features, rec.modes, trees)
            row.seed = seed
            rows.append(row)
    # the whole configuration and the seeds: the panel is reproducible from the file alone
    saved = {
        "config": jsonable(asdict(cfg)),
        "small_seeds": list(small_seeds),
        "large_seeds": list(large_seeds) if cfg.large_per_mode > 0 else [],
        "rows": [asdict(r) for r in rows],
    }
    (out / "cluster_panel.json").write_text(json.dumps(saved, indent=1) + "\n")
    (out / "cluster_panel.md").write_text(render_panel(rows, cfg))
    return rows


def render_panel(rows: Sequence[ClusterRow], cfg: MailRecipeConfig) -> str:
    """The panel of :func:`cluster_panel` as markdown: every dataset, then mean and min ARI.

    Args:
        rows: Rows of :func:`cluster_panel`.
        cfg: Its settings.

    Returns:
        Markdown text.
    """
    lines = [
        "### Trajectory clustering on datasets of other seeds (adjusted Rand index)",
        "",
        f"Trees on the {cfg.cluster_features} features (stride {cfg.cluster_stride}), "
        f"subspace gain {cfg.cluster_subspace_gain}, {cfg.cluster_candidates} candidates, "
        f"min leaf {cfg.cluster_min_leaf}, depth {cfg.cluster_depth}; k-means best of "
        f"{cfg.kmeans_inits}.",
        "",
        "| demonstrations | seed | random-trees embedding | k-means (flattened) | "
        "k-means (trees' features) | trees | seconds |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        km = "-" if r.ari_kmeans_trees is None else f"{r.ari_kmeans_trees:.3f}"
        lines.append(
            f"| {r.n_demos} | {r.seed} | {r.ari_forest:.3f} | {r.ari_kmeans:.3f} | {km} | "
            f"{r.trees} | {r.seconds:.0f} |"
        )
    lines += [
        "",
        "| demonstrations | datasets | embedding mean (min) | k-means (flattened) mean (max) | "
        "k-means (trees' features) mean (max) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for n in sorted({r.n_demos for r in rows}):
        sel = [r for r in rows if r.n_demos == n]
        forest = [r.ari_forest for r in sel]
        flat = [r.ari_kmeans for r in sel]
        same = [r.ari_kmeans_trees for r in sel if r.ari_kmeans_trees is not None]
        same_text = f"{sum(same) / len(same):.3f} ({max(same):.3f})" if same else "-"
        lines.append(
            f"| {n} | {len(sel)} | {sum(forest) / len(sel):.3f} ({min(forest):.3f}) | "
            f"{sum(flat) / len(sel):.3f} ({max(flat):.3f}) | {same_text} |"
        )
    return "\n".join(lines) + "\n"


def add_tempered(cfg: MailRecipeConfig) -> MailReport:
    """Add (or redo) only the tempered-belief EIOC rows of the report in ``cfg.out_dir``.

    The data and the EIOC fit are redone with the report's settings (seeded, so they are the
    EIOC row's), then the tempered policy runs the same Table 2 and 3 seeds.

    Args:
        cfg: Settings (only ``tempered_row`` is used; the rest come from the report).

    Returns:
        The updated report, also written to ``table.md`` and ``metrics.json``.
    """
    return _redo_eioc_rows(cfg, proposed=False)


def rerun_eioc(cfg: MailRecipeConfig) -> MailReport:
    """Redo only the EIOC (proposed) and tempered-belief rows of the report in ``cfg.out_dir``.

    As :func:`add_tempered`, for both rows (e.g. to record their Table 3 failure diagnosis);
    the other rows are kept. The rows replace those of the same name, in place.

    Args:
        cfg: Settings (only ``tempered_row`` is used; the rest come from the report).

    Returns:
        The updated report, also written to ``table.md`` and ``metrics.json``.
    """
    return _redo_eioc_rows(cfg, proposed=True)


def add_intent(cfg: MailRecipeConfig) -> MailReport:
    """Add (or redo) only the intent-gated EIOC rows of the report in ``cfg.out_dir``.

    As :func:`add_tempered`, for the policy with :data:`INTENT_THRESHOLD`,
    :data:`INTENT_HOLD`, :data:`INTENT_COMPATIBLE`, :data:`INTENT_OWN` and
    :data:`INTENT_TEMPERING` (chosen on the development seeds of :func:`evidence_variants`);
    the report's other rows are kept.

    Args:
        cfg: Settings (the report's are used).

    Returns:
        The updated report, also written to ``table.md`` and ``metrics.json``.
    """
    return _redo_eioc_rows(cfg, proposed=False, tempered=False, intent=True)


def _redo_eioc_rows(
    cfg: MailRecipeConfig, *, proposed: bool, tempered: bool = True, intent: bool = False
) -> MailReport:
    out, report = _open_report(cfg)
    cfg = replace(report.config, tempered_row=cfg.tempered_row)
    if intent:
        cfg = replace(cfg, intent_row=True)
    report.config = cfg
    arm = _arm(cfg)
    small = _dataset(cfg, arm, cfg.n_per_mode, cfg.seed, out, f"mail_{md.N_MODES * cfg.n_per_mode}")
    base = _proposed(cfg, small)
    methods = [base] if proposed else []
    if tempered and cfg.tempered_row is not None:
        methods.append(_tempered(cfg, base))
    if intent:
        methods.append(_report_gated(base))
    seeds2, _ = _trial_seeds(cfg, 2, cfg.seed + 20_000, cfg.table2_layouts)
    seeds3, _ = _trial_seeds(cfg, 3, cfg.seed + 30_000, cfg.table3_trials)
    for method in methods:
        row2, row3, _ = _table_rows(cfg, method, seeds2, seeds3)
        if row3 is None:  # not reached: the Table 3 seeds are given
            raise RuntimeError(f"{method.name}: no Table 3 row")
        for rows, row in ((report.table2, row2), (report.table3, row3)):
            same = [i for i, r in enumerate(rows) if r.name == row.name]
            if same:
                rows[same[0]] = row
            else:
                at = next((i for i, r in enumerate(rows) if r.via == "lerobot-eval"), len(rows))
                rows.insert(at, row)
        _write(report, out)
    return report


def add_peers(cfg: MailRecipeConfig) -> MailReport:
    """Add (or redo) only the LeRobot peer rows of the report in ``cfg.out_dir``.

    The EIOC and baseline rows are kept; the peers are trained and evaluated as in
    :func:`main` (on the same seeds), reusing checkpoints and evaluations made with the same
    arguments when ``cfg.reuse_peers`` is set.

    Args:
        cfg: Settings (only ``peers``, their fields and ``reuse_peers`` are used; the rest
            come from the report).

    Returns:
        The updated report, also written to ``table.md`` and ``metrics.json``.
    """
    out, report = _open_report(cfg)
    peer_fields = (
        "peers",
        "act_steps",
        "act_long_steps",
        "diffusion_steps",
        "diffusion_long_steps",
        "peer_batch",
        "peer_eval_batch",
    )
    cfg = replace(
        report.config, reuse_peers=cfg.reuse_peers, **{k: getattr(cfg, k) for k in peer_fields}
    )
    report.config = cfg
    report.table2 = [r for r in report.table2 if r.via != "lerobot-eval"]
    report.table3 = [r for r in report.table3 if r.via != "lerobot-eval"]
    report.notes = [n for n in report.notes if not n.startswith(_PEERS)]
    arm = _arm(cfg)
    small = _dataset(cfg, arm, cfg.n_per_mode, cfg.seed, out, f"mail_{md.N_MODES * cfg.n_per_mode}")
    datasets = [small]
    if cfg.large_per_mode > 0:
        name = f"mail_{md.N_MODES * cfg.large_per_mode}"
        datasets.append(_dataset(cfg, arm, cfg.large_per_mode, cfg.seed + 1, out, name))
    seeds2, cells2 = _trial_seeds(cfg, 2, cfg.seed + 20_000, cfg.table2_layouts)
    seeds3, cells3 = _trial_seeds(cfg, 3, cfg.seed + 30_000, cfg.table3_trials)
    trials2 = (seeds2, torch.tensor([c[0] for c in cells2]))
    trials3 = (seeds3, torch.tensor([c[0] for c in cells3]), torch.tensor([c[1] for c in cells3]))
    for peer in cfg.peers:
        for data in datasets:
            if peer in _LARGE_ONLY and data is small:
                continue
            try:
                _peer_rows(cfg, report, peer, data, small, out, trials2, trials3)
            except (RuntimeError, FileNotFoundError, KeyError, ValueError) as err:
                report.notes.append(f"{peer} on {data.name} failed: {err}")
            _write(report, out)
    return report


def train_peer(cfg: MailRecipeConfig, peer: str, large: bool) -> tuple[Path, float]:
    """Only record the dataset (main or larger) and train one LeRobot peer on it.

    Meant to run in its own process before (or beside) :func:`main` with
    ``reuse_peers=True``, which then evaluates the checkpoint instead of training again.

    Args:
        cfg: Settings (the same as the main run's).
        peer: ``"act"``, ``"diffusion"``, ``"act_long"`` or ``"diffusion_long"`` (the last
            two on the larger dataset only).
        large: Train on the larger dataset (``large_per_mode`` per mode).

    Returns:
        The checkpoint and the training time (s).

    Raises:
        ValueError: If ``peer`` is unknown, ``large`` is set without a larger dataset, or
            ``peer`` is ``"act_long"`` or ``"diffusion_long"`` without ``large``.
    """
    if peer not in _PEER_VARIANTS:
        raise ValueError(f"peer must be one of {_PEER_VARIANTS}, got {peer!r}")
    if peer in _LARGE_ONLY and not large:
        raise ValueError(f"{peer} is trained on the larger dataset only: use {peer}:large")
    if large and cfg.large_per_mode < 1:
        raise ValueError(f"large needs large_per_mode >= 1, got {cfg.large_per_mode}")
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out_dir)
    per_mode = cfg.large_per_mode if large else cfg.n_per_mode
    data = _dataset(
        cfg, _arm(cfg), per_mode, cfg.seed + int(large), out, f"mail_{md.N_MODES * per_mode}"
    )
    return _train_peer(replace(cfg, reuse_peers=False), peer, data, out)


# ------------------------------------------------------------------------ evidence-variant stage
#: Seeds of the development trials of :func:`evidence_variants` (offsets from ``cfg.seed``),
#: disjoint from the report's (Table 2 from ``+20_000``, Table 3 from ``+30_000``).
DEV_SEEDS = {2: 92_000, 3: 93_000}
#: The variants of :func:`evidence_variants`, in order (see :func:`_variant_rows`).
VARIANTS = (
    "eq13",
    "eq13-tempered",
    "transition",
    "transition-tempered",
    "transition-0.03",
    "transition-0.003",
    "outlier",
    "outlier-61",
    "mixture-0.01",
    "mixture-0.1",
    "oracle",
    "oracle-10",
    "corrective",
    "corrective-tempered",
    "corrective-0.08",
    "intent",
    "intent-follow",
    "intent-tempered",
    "intent-switch",
    "intent-switch-tempered",
)


@dataclass
class VariantRow:
    """One variant of :func:`evidence_variants` on the development seeds.

    Attributes:
        key: Its key in :data:`VARIANTS`.
        name: What it changes.
        table3: Table 3 on the development seeds.
        table2: Table 2 on the development seeds (``None``: not run, e.g. the same as eq. 13
            without a push).
        aim: :func:`push_aim` of its Table 3 trials.
    """

    key: str
    name: str
    table3: TableRow
    table2: TableRow | None
    aim: list[dict[str, Any]] = field(default_factory=list)


def _variant_rows(
    cfg: MailRecipeConfig, base: _Method, ceiling: float
) -> dict[str, tuple[str, _Method, bool, dict[str, Any]]]:
    """Every variant: (name, method, run Table 2, Table 3 env overrides)."""
    tr = replace(base, evidence="transition")
    correct = {"human_protocol": "correct"}

    def var(kind: str, param: float) -> _Method:
        return replace(base, variant=EvidenceVariant(kind, param))

    return {
        "eq13": ("eq. 13, `J_s(x')` (recipe as is)", base, True, {}),
        "eq13-tempered": ("eq. 13 tempered, tau = 1 (the tempered row)",
                          replace(base, tempering=1.0), True, {}),
        "transition": ("transition likelihood `p(x' | x, s)` of eq. 3 "
                       "(`EIOCPolicy(evidence=\"transition\")`), the fit's `Σ0` (`σ² = 1`)",
                       tr, True, {}),
        "transition-tempered": ("the same, tempered, tau = 1", replace(tr, tempering=1.0),
                                True, {}),
        "transition-0.03": ("the transition likelihood with `Σ0` of `σ² = 0.03` for the "
                            "evidence only", var("transition", 0.03), True, {}),
        "transition-0.003": ("the same, `σ² = 0.003` (towards the cost change "
                             "`J_s(x') - J_s(x)`)", var("transition", 0.003), True, {}),
        "outlier": (f"outlier level, `p(x | s) ∝ e^{{-J_s(x)}} + e^{{-θ}}`, `θ = {ceiling:.1f}` "
                    "(the largest demonstration-state cost of its own mode)",
                    var("outlier", ceiling), True, {}),
        "outlier-61": ("the same, `θ = 61`", var("outlier", 61.0), False, {}),
        "mixture-0.01": ("intervention towards any mode, `p(x | s) = (1 - ε) e^{-J_s} + "
                         "ε/3 Σ_s' e^{-J_s'}`, `ε = 0.01`", var("mixture", 0.01), True, {}),
        "mixture-0.1": ("the same, `ε = 0.1`", var("mixture", 0.1), False, {}),
        "oracle": ("diagnostic: an oracle push detector (the env's push step) freezes the "
                   "belief during the push", var("oracle", 0.0), False, {}),
        "oracle-10": ("the same, frozen for 10 more steps", var("oracle", 10.0), False, {}),
        "corrective": ("trial protocol: a corrective human (impulses while the robot does not "
                       "head to the human's mailbox; `human_protocol=\"correct\"`), eq. 13",
                       base, False, correct),
        "corrective-tempered": ("the same protocol, tempered, tau = 1",
                                replace(base, tempering=1.0), False, correct),
        "corrective-0.08": ("the same protocol with 8 cm impulses (5 cm above), eq. 13", base,
                            False, {**correct, "impulse_size": 0.08}),
        "intent": (f"intent-gated belief (`EIOCPolicy(intent_gate=IntentGate(...))`), "
                   f"threshold {INTENT_THRESHOLD:g} m/s, hold 5, compatible pushes as eq. 13",
                   _gated(base, 5, "evidence"), True, {}),
        "intent-follow": ("the same as `intent`, a compatible push moves the belief to the "
                          "intent (`compatible=\"follow\"`)",
                          _gated(base, 5, "follow"), True, {}),
        "intent-tempered": ("the same as `intent` on the tempered belief (tau = 1)",
                            _gated(replace(base, tempering=1.0), 5, "evidence"),
                            True, {}),
        "intent-switch": ("the same as `intent`, but a push towards another allowed mode moves "
                          "the belief to it and one towards the believed mode is prediction "
                          "only (`own=\"predict\", compatible=\"follow\"`)",
                          _gated(base, 5, "follow", "predict"), False, {}),
        "intent-switch-tempered": ("the same as `intent-switch` on the tempered belief "
                                   "(tau = 1)",
                                   _gated(replace(base, tempering=1.0), 5, "follow", "predict"),
                                   True, {}),
    }  # fmt: skip


def evidence_variants(cfg: MailRecipeConfig, keys: Sequence[str] = VARIANTS) -> list[VariantRow]:
    """Run the belief-evidence and trial-protocol variants on development seeds.

    The EIOC (proposed) fit of :func:`main` (the same data, settings and seed), then every
    variant on ``cfg.table3_trials`` Table 3 trials per cell from seed ``cfg.seed + 93_000``
    and, where it differs from eq. 13 without a push, ``cfg.table2_layouts`` Table 2 layouts
    per mode from ``cfg.seed + 92_000`` (exactly the first seeds of every cell; disjoint from
    the report's). Writes ``evidence_variants.md`` and ``evidence_variants.json`` to
    ``cfg.out_dir``; the rows of other variants already in its ``evidence_variants.json``
    (run with the same settings) are kept, so a variant can be added without rerunning the rest.

    Args:
        cfg: Settings.
        keys: Variants to run, among :data:`VARIANTS`.

    Returns:
        One row per variant, in the order of ``keys``.

    Raises:
        ValueError: If a key is unknown, or ``cfg.contiguous_seeds`` is true or
            ``cfg.reuse_peers`` set (the stage runs no peers; ``cfg.peers`` is ignored).
    """
    unknown = sorted(set(keys) - set(VARIANTS))
    if unknown:
        raise ValueError(f"keys must be among {VARIANTS}, got {unknown}")
    if cfg.contiguous_seeds or cfg.reuse_peers:
        raise ValueError(
            "evidence_variants runs no peers and takes exactly the first seeds of every cell: "
            f"cfg.contiguous_seeds must not be True (got {cfg.contiguous_seeds!r}) and "
            f"cfg.reuse_peers must be False (got {cfg.reuse_peers!r})"
        )
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    cfg = replace(cfg, contiguous_seeds=False)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arm = _arm(cfg)
    small = _dataset(cfg, arm, cfg.n_per_mode, cfg.seed, out, f"mail_{md.N_MODES * cfg.n_per_mode}")
    base = _proposed(cfg, small)
    table = _variant_rows(cfg, base, demo_cost_ceiling(base, small))
    seeds2, _ = _trial_seeds(cfg, 2, cfg.seed + DEV_SEEDS[2], cfg.table2_layouts)
    seeds3, _ = _trial_seeds(cfg, 3, cfg.seed + DEV_SEEDS[3], cfg.table3_trials)
    kept = _kept_variant_rows(out / "evidence_variants.json", cfg, keys)
    rows: list[VariantRow] = []
    for key in keys:
        name, method, with2, env3 = table[key]
        t0 = time.perf_counter()
        roll = _rollout(cfg, method, {**_env_kwargs(cfg, 3), **env3}, seeds3)
        row3 = _table_row(name, roll.success, roll.robot, roll.human, via="env loop",
                          seconds=time.perf_counter() - t0)  # fmt: skip
        row2 = None
        if with2:
            t0 = time.perf_counter()
            roll2 = _rollout(cfg, method, _env_kwargs(cfg, 2), seeds2)
            row2 = _table_row(name, roll2.success, roll2.robot, via="env loop",
                              seconds=time.perf_counter() - t0)  # fmt: skip
        rows.append(VariantRow(key, name, row3, row2, push_aim(roll)))
        every = {**kept, **{r.key: r for r in rows}}
        ordered = [every[k] for k in VARIANTS if k in every]
        (out / "evidence_variants.md").write_text(render_variants(ordered, cfg))
        (out / "evidence_variants.json").write_text(
            json.dumps(
                {"config": jsonable(asdict(cfg)), "dev_seeds": DEV_SEEDS,
                 "rows": [jsonable(asdict(r)) for r in ordered]},
                indent=2,
            )
        )  # fmt: skip
    return rows


#: Settings :func:`evidence_variants` does not use (a file's rows are kept whatever they were).
_UNUSED_BY_VARIANTS = (
    "out_dir", "threads", "intent_row", "peers", "act_steps", "act_long_steps", "diffusion_steps",
    "peer_batch", "peer_eval_batch", "reuse_peers", "contiguous_seeds",
)  # fmt: skip


def _kept_variant_rows(
    path: Path, cfg: MailRecipeConfig, keys: Sequence[str]
) -> dict[str, VariantRow]:
    """The rows of ``evidence_variants.json`` at ``path`` that ``keys`` do not redo.

    Only rows of a file written with the same settings (those of ``cfg`` both files have,
    but for the output, threads and the peers' settings, which the stage does not use) and the
    same development seeds are kept.
    """
    if not path.exists():
        return {}
    raw = json.loads(path.read_text())
    theirs = raw.get("config", {})
    mine = {
        k: v
        for k, v in jsonable(asdict(cfg)).items()
        if k in theirs and k not in _UNUSED_BY_VARIANTS
    }
    theirs = {k: v for k, v in theirs.items() if k in mine}
    if mine != theirs or raw.get("dev_seeds") != {str(k): v for k, v in DEV_SEEDS.items()}:
        return {}

    def row(r: dict[str, Any] | None) -> TableRow | None:
        if r is None:
            return None
        cells = [SuccessRate(**c) for c in r["cells"]]
        return TableRow(**{**r, "cells": cells, "overall": SuccessRate(**r["overall"])})

    out: dict[str, VariantRow] = {}
    for r in raw.get("rows", []):
        if r["key"] in VARIANTS and r["key"] not in keys:
            t3 = row(r["table3"])
            assert t3 is not None
            out[r["key"]] = VariantRow(r["key"], r["name"], t3, row(r["table2"]), r["aim"])
    return out


def render_variants(rows: Sequence[VariantRow], cfg: MailRecipeConfig) -> str:
    """The rows of :func:`evidence_variants` as a markdown table.

    Args:
        rows: Rows of :func:`evidence_variants`.
        cfg: Its settings.

    Returns:
        Markdown text.
    """
    cells = [(r, h) for r in range(md.N_MODES) for h in range(md.N_MODES)]
    shown = ((1, 0), (2, 0), (2, 1), (1, 2))
    lines = [
        "### Belief evidence and trial protocol variants on development seeds",
        "",
        f"Table 3: the first {cfg.table3_trials} trials per cell from seed "
        f"{cfg.seed + DEV_SEEDS[3]}; Table 2: the first {cfg.table2_layouts} layouts per mode "
        f"from seed {cfg.seed + DEV_SEEDS[2]} (the report's are from {cfg.seed + 30_000} and "
        f"{cfg.seed + 20_000}). The same EIOC fit, `T` per {cfg.transition_period:g} s.",
        "",
        "| variant (development seeds) | Table 3 all | "
        + " | ".join(f"R{r} H{h}" for r, h in shown)
        + " | other cells below all | Table 2 (modes 0, 1, 2) |",
        "| --- | --- | " + " | ".join("---" for _ in shown) + " | --- | --- |",
    ]
    for row in rows:
        t3 = row.table3
        by = dict(zip(cells, t3.cells, strict=True))
        other = [
            f"R{r} H{h} {by[(r, h)].successes}"
            for r, h in cells
            if (r, h) not in shown and by[(r, h)].successes < by[(r, h)].trials
        ]
        t2 = row.table2
        t2_text = (
            "not run"
            if t2 is None
            else f"{t2.overall.successes}/{t2.overall.trials} ("
            + ", ".join(str(c.successes) for c in t2.cells)
            + ")"
        )
        name = row.name.replace("|", "\\|")  # a table cell
        lines.append(
            f"| {name} | {t3.overall.successes}/{t3.overall.trials} | "
            + " | ".join(f"{by[c].successes}/{by[c].trials}" for c in shown)
            + f" | {', '.join(other) or '-'} | {t2_text} |"
        )
    lines += [
        "",
        "Where the pushes of an orange-mode robot towards mailbox 0 were aimed "
        "(`push_aim`: at the push's first step, the human's direction makes a smaller angle "
        "with the other orange mailbox than with the robot's own):",
        "",
        "| variant | cell | pushed | aimed nearer the other | failed, of those | "
        "failed, of the rest |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        for c in row.aim:
            rest = c["trials"] - c["aimed_other"]
            lines.append(
                f"| {row.key} | R{c['robot']} H{c['human']} | {c['trials']} | "
                f"{c['aimed_other']} | {c['failed_aimed_other']}/{c['aimed_other']} | "
                f"{c['failed_rest']}/{rest} |"
            )
    return "\n".join(lines) + "\n"


def _panel_sizes(text: str) -> str:
    """``--cluster-panel``'s ``SMALL[:LARGE]``: non-negative dataset counts."""
    small, _, large = text.partition(":")
    try:
        counts = [int(small), int(large or 0)]
    except ValueError:
        counts = [-1]
    if min(counts) < 0:
        raise argparse.ArgumentTypeError(
            f"must be SMALL:LARGE, two non-negative integers (e.g. 20:5), got {text!r}"
        )
    return f"{counts[0]}:{counts[1]}"


def _parse(argv: Sequence[str] | None = None) -> tuple[MailRecipeConfig, str | None]:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n", 1)[0])
    parser.add_argument("--quick", action="store_true", help="CI-sized run (no peers)")
    parser.add_argument("--out-dir", default=None, help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--peers",
        default=None,
        help="comma-separated: act,diffusion,act_long,diffusion_long (or none)",
    )
    parser.add_argument("--table2-layouts", type=int, default=None)
    parser.add_argument("--table3-trials", type=int, default=None)
    parser.add_argument("--act-steps", type=int, default=None)
    parser.add_argument("--act-long-steps", type=int, default=None, help="steps of act_long")
    parser.add_argument("--diffusion-steps", type=int, default=None)
    parser.add_argument(
        "--diffusion-long-steps", type=int, default=None, help="steps of diffusion_long"
    )
    parser.add_argument(
        "--reuse-peers", action="store_true", help="use peer checkpoints trained with --train-peer"
    )
    parser.add_argument(
        "--contiguous-seeds", action="store_true", help="the seeds lerobot-eval runs (no peers)"
    )
    parser.add_argument(
        "--peers-only",
        action="store_true",
        help="add only the LeRobot peer rows to the report in --out-dir",
    )
    parser.add_argument(
        "--tempered-only",
        action="store_true",
        help="add only the tempered-belief EIOC rows to the report in --out-dir",
    )
    parser.add_argument(
        "--eioc-only",
        action="store_true",
        help="redo only the EIOC (proposed) and tempered-belief rows of the report in --out-dir",
    )
    parser.add_argument(
        "--intent-only",
        action="store_true",
        help="add (or redo) only the intent-gated EIOC rows of the report in --out-dir",
    )
    parser.add_argument(
        "--variants",
        default=None,
        help="with --evidence-variants: comma-separated keys to run (the file keeps the others)",
    )
    parser.add_argument(
        "--clustering-only",
        action="store_true",
        help="redo only the clustering rows of the report in --out-dir",
    )
    parser.add_argument(
        "--evidence-variants",
        action="store_true",
        help="only run the belief-evidence and trial-protocol variants on development seeds "
        "(evidence_variants.md in --out-dir)",
    )
    parser.add_argument("--cluster-trees", type=int, default=None, help="trees, both datasets")
    parser.add_argument("--cluster-candidates", type=int, default=None)
    parser.add_argument("--cluster-features", choices=_CLUSTER_FEATURES, default=None)
    parser.add_argument(
        "--cluster-gain",
        choices=("subspace", "summed"),
        default=None,
        help="score a clustering split by the tested group's gain or the sum over all groups",
    )
    parser.add_argument(
        "--cluster-panel",
        default=None,
        type=_panel_sizes,
        metavar="SMALL:LARGE",
        help="only cluster datasets of SMALL seeds (seed, seed + 1, ...) of the main size and "
        "LARGE seeds (seed + 1, ...) of the large size; writes cluster_panel.md to --out-dir",
    )
    parser.add_argument(
        "--train-peer",
        default=None,
        metavar="PEER[:large]",
        help="only train a peer (act, diffusion, act_long:large or diffusion_long:large) on the "
        "main (or :large) "
        "dataset, then exit",
    )
    args = parser.parse_args(argv)
    stages = [
        args.clustering_only,
        args.peers_only,
        args.tempered_only,
        args.eioc_only,
        args.intent_only,
        args.evidence_variants,
        args.cluster_panel is not None,
        args.train_peer is not None,
    ]
    if sum(stages) > 1:
        parser.error(
            "choose at most one of --clustering-only, --peers-only, --tempered-only, "
            "--eioc-only, --intent-only, --evidence-variants, --cluster-panel, --train-peer"
        )
    if args.variants is not None:
        if not args.evidence_variants:
            parser.error("--variants needs --evidence-variants")
        bad = sorted(set(args.variants.split(",")) - set(VARIANTS))
        if bad:
            parser.error(f"--variants must be among {', '.join(VARIANTS)}; got {bad}")
    if args.evidence_variants:
        ignored = [
            flag
            for flag, given in (
                ("--contiguous-seeds", args.contiguous_seeds),
                ("--reuse-peers", args.reuse_peers),
                ("--peers", args.peers is not None),
            )
            if given
        ]
        if ignored:
            parser.error(
                f"--evidence-variants runs no peers on its own (non-contiguous) development "
                f"seeds; drop {', '.join(ignored)}"
            )
    cfg = quick_config() if args.quick else MailRecipeConfig()
    changes: dict[str, Any] = {"seed": args.seed, "threads": args.threads}
    if args.out_dir is not None:
        changes["out_dir"] = args.out_dir
    if args.peers is not None:
        changes["peers"] = tuple(p for p in args.peers.split(",") if p and p != "none")
    for key in (
        "table2_layouts",
        "table3_trials",
        "act_steps",
        "act_long_steps",
        "diffusion_steps",
        "diffusion_long_steps",
    ):
        value = getattr(args, key)
        if value is not None:
            changes[key] = value
    if args.cluster_trees is not None:
        changes["cluster_trees"] = changes["cluster_trees_large"] = args.cluster_trees
    if args.cluster_candidates is not None:
        changes["cluster_candidates"] = args.cluster_candidates
    if args.cluster_features is not None:
        changes["cluster_features"] = args.cluster_features
    if args.cluster_gain is not None:
        changes["cluster_subspace_gain"] = args.cluster_gain == "subspace"
    if args.reuse_peers:
        changes["reuse_peers"] = True
    if args.contiguous_seeds:
        changes["contiguous_seeds"] = True
    only = (
        f"panel:{args.cluster_panel}"
        if args.cluster_panel is not None
        else "clustering"
        if args.clustering_only
        else "peers"
        if args.peers_only
        else "tempered"
        if args.tempered_only
        else "eioc"
        if args.eioc_only
        else "intent"
        if args.intent_only
        else f"variants:{args.variants or ''}"
        if args.evidence_variants
        else None
    )
    return replace(cfg, **changes), only or args.train_peer


if __name__ == "__main__":
    config, only_peer = _parse()
    if only_peer is not None and only_peer.startswith("panel:"):
        small, _, large = only_peer.removeprefix("panel:").partition(":")
        panel = cluster_panel(
            config,
            range(config.seed, config.seed + int(small)),
            range(config.seed + 1, config.seed + 1 + int(large or 0)),
        )
        print(render_panel(panel, config))
    elif only_peer == "clustering":
        print(render_table(rerun_clustering(config)))
    elif only_peer == "peers":
        print(render_table(add_peers(config)))
    elif only_peer == "tempered":
        print(render_table(add_tempered(config)))
    elif only_peer == "eioc":
        print(render_table(rerun_eioc(config)))
    elif only_peer == "intent":
        print(render_table(add_intent(config)))
    elif only_peer is not None and only_peer.startswith("variants:"):
        chosen = [k for k in only_peer.removeprefix("variants:").split(",") if k] or VARIANTS
        evidence_variants(config, chosen)
        print((Path(config.out_dir) / "evidence_variants.md").read_text())
    elif only_peer is not None:
        name, _, which = only_peer.partition(":")
        ckpt, secs = train_peer(config, name, which == "large")
        print(f"{name} trained in {secs:.0f} s: {ckpt}")
    else:
        print(render_table(main(config)))
