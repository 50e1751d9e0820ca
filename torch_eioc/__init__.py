"""torch_eioc: ensemble inverse optimal control in PyTorch.

Learns multi-mode cost-to-go functions from demonstrations (Yin, Melo, Paiva & Billard, "An
ensemble inverse optimal control approach for robotic task learning and adaptation") and turns
them into adaptive controllers. ``import torch_eioc`` loads only torch and numpy; LeRobot,
pytorch-kinematics and matplotlib are imported by the submodules that need them.
"""

from __future__ import annotations

from torch_eioc.cost import QuadraticCostToGo, weighted_moments
from torch_eioc.data import Demonstrations, align_to_phase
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

__version__ = "0.1.0"

__all__ = [
    "CostToGoEnsemble",
    "Demonstrations",
    "LinearDynamics",
    "PassiveDynamics",
    "QuadraticCostToGo",
    "__version__",
    "align_to_phase",
    "log_partition",
    "maxent_log_likelihood",
    "maxent_lower_bound",
    "transition_log_likelihood",
    "transition_moments",
    "weighted_moments",
]
