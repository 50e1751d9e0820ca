"""LeRobot plugin for torch_eioc: importing it registers the ``eioc`` policy and env types.

LeRobot's command-line tools (``lerobot-train``, ``lerobot-eval``, ``lerobot-record``, ...)
import every installed distribution named ``lerobot_policy_*`` before parsing their arguments,
so once this distribution is installed ``--policy.type=eioc`` and ``--env.type=eioc_point_mass``
work without further flags. The code lives in :mod:`torch_eioc.integrations.lerobot`; the
classes are re-exported here for LeRobot's conventions.
"""

from __future__ import annotations

from torch_eioc.integrations.lerobot import (
    EIOCPointMassEnvConfig,
    LeRobotEIOCConfig,
    LeRobotEIOCPolicy,
    make_eioc_pre_post_processors,
)

__all__ = [
    "EIOCPointMassEnvConfig",
    "LeRobotEIOCConfig",
    "LeRobotEIOCPolicy",
    "make_eioc_pre_post_processors",
]
