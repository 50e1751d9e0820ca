"""LeRobot integration: the ``eioc`` policy and the ``eioc_*`` environments.

Importing this package imports LeRobot and registers, with LeRobot's config registries,

* the policy type ``"eioc"``: :class:`LeRobotEIOCConfig` (``configuration_eioc``),
  :class:`LeRobotEIOCPolicy` (``modeling_eioc``) and :func:`make_eioc_pre_post_processors`
  (``processor_eioc``), laid out as LeRobot resolves policies (``<X>Config`` in
  ``configuration_*``, ``<X>Policy`` in the sibling ``modeling_*``, ``make_<type>_pre_post_
  processors`` in ``processor_*``);
* the environment types ``"eioc_point_mass"`` (:class:`EIOCPointMassEnvConfig`) and
  ``"eioc_arm_reach"`` (:class:`EIOCArmReachEnvConfig`, on the arm tasks' base
  :class:`EIOCArmEnvConfig`), in ``env_eioc``, and ``"eioc_mail_delivery"``
  (:class:`EIOCMailDeliveryEnvConfig`, ``env_mail_delivery``).

LeRobot's command-line tools find them through the plugin distribution ``lerobot_policy_eioc``
(``plugins/lerobot_policy_eioc``; every ``lerobot-*`` script imports installed distributions
named ``lerobot_policy_*``), or without it through
``--env.discover_packages_path=torch_eioc.integrations.lerobot``.
"""

from __future__ import annotations

from torch_eioc.integrations.lerobot.configuration_eioc import LeRobotEIOCConfig
from torch_eioc.integrations.lerobot.env_eioc import (
    EIOCArmEnvConfig,
    EIOCArmReachEnvConfig,
    EIOCPointMassEnvConfig,
)
from torch_eioc.integrations.lerobot.env_mail_delivery import EIOCMailDeliveryEnvConfig
from torch_eioc.integrations.lerobot.modeling_eioc import LeRobotEIOCPolicy
from torch_eioc.integrations.lerobot.processor_eioc import make_eioc_pre_post_processors

__all__ = [
    "EIOCArmEnvConfig",
    "EIOCArmReachEnvConfig",
    "EIOCMailDeliveryEnvConfig",
    "EIOCPointMassEnvConfig",
    "LeRobotEIOCConfig",
    "LeRobotEIOCPolicy",
    "make_eioc_pre_post_processors",
]
