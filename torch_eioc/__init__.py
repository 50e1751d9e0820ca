"""torch_eioc: ensemble inverse optimal control in PyTorch.

Learns multi-mode cost-to-go functions from demonstrations (Yin, Melo, Paiva & Billard, "An
ensemble inverse optimal control approach for robotic task learning and adaptation") and turns
them into adaptive controllers. ``import torch_eioc`` loads only torch and numpy; LeRobot,
pytorch-kinematics and matplotlib are imported by the submodules that need them.
"""

from __future__ import annotations

from torch_eioc.belief import ModeBeliefFilter
from torch_eioc.cluster import adjusted_rand_index, kmeans, spectral_clustering
from torch_eioc.control import (
    MixtureSolver,
    NextStateTarget,
    OneStepSolution,
    PhaseLQRCosts,
    PhaseQuadratic,
    lq_control,
    next_state_target,
    phase_lqr_costs,
    quadratic_at_phase,
    soft_min_control,
)
from torch_eioc.cost import QuadraticCostToGo, weighted_moments
from torch_eioc.data import (
    Demonstrations,
    align_to_phase,
    load_demonstrations,
    save_demonstrations,
)
from torch_eioc.dynamics import (
    LinearDynamics,
    PassiveDynamics,
    log_partition,
    maxent_log_likelihood,
    maxent_lower_bound,
    transition_log_likelihood,
    transition_moments,
)
from torch_eioc.ensemble import CostToGoEnsemble
from torch_eioc.features import (
    ArmTaskFeatures,
    FrameToJointAction,
    PhaseEstimator,
    TaskFrameFeatures,
    TaskToJointAction,
    append_phase,
    frame_coordinates,
    frame_dynamics,
    phase_augmented_dynamics,
    task_parameterised_ensemble,
)
from torch_eioc.ilqr import ILQRSolution, RecedingHorizonMPC, ilqr
from torch_eioc.intent import IntentGate
from torch_eioc.learn import EIOCConfig, EnsembleIOC, FinetuneReport, FitReport
from torch_eioc.lqr import BoxQPSolution, FiniteHorizonLQR, LQRSolution, box_qp, solve_lqr
from torch_eioc.partition import RandomSubspaceForest
from torch_eioc.policy import EIOCPolicy

__version__ = "0.1.0"

__all__ = [
    "ArmTaskFeatures",
    "BoxQPSolution",
    "CostToGoEnsemble",
    "Demonstrations",
    "EIOCConfig",
    "EIOCPolicy",
    "EnsembleIOC",
    "FinetuneReport",
    "FiniteHorizonLQR",
    "FitReport",
    "FrameToJointAction",
    "ILQRSolution",
    "IntentGate",
    "LQRSolution",
    "LinearDynamics",
    "MixtureSolver",
    "ModeBeliefFilter",
    "NextStateTarget",
    "OneStepSolution",
    "PassiveDynamics",
    "PhaseEstimator",
    "PhaseLQRCosts",
    "PhaseQuadratic",
    "QuadraticCostToGo",
    "RandomSubspaceForest",
    "RecedingHorizonMPC",
    "TaskFrameFeatures",
    "TaskToJointAction",
    "__version__",
    "adjusted_rand_index",
    "align_to_phase",
    "append_phase",
    "box_qp",
    "frame_coordinates",
    "frame_dynamics",
    "ilqr",
    "kmeans",
    "load_demonstrations",
    "log_partition",
    "lq_control",
    "maxent_log_likelihood",
    "maxent_lower_bound",
    "next_state_target",
    "phase_augmented_dynamics",
    "phase_lqr_costs",
    "quadratic_at_phase",
    "save_demonstrations",
    "soft_min_control",
    "solve_lqr",
    "spectral_clustering",
    "task_parameterised_ensemble",
    "transition_log_likelihood",
    "transition_moments",
    "weighted_moments",
]
