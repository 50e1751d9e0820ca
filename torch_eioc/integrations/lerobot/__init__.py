"""LeRobot integration: the ``eioc`` policy and the ``eioc_*`` environments.

Importing this package imports LeRobot and registers, with LeRobot's config registries,

* the policy type ``"eioc"``: :class:`LeRobotEIOCConfig` (``configuration_eioc``),
  :class:`LeRobotEIOCPolicy` (``modeling_eioc``) and :func:`make_eioc_pre_post_processors`
  (``processor_eioc``), laid out as LeRobot resolves policies (``<X>Config`` in
  ``configuration_*``, ``<X>Policy`` in the sibling ``modeling_*``, ``make_<type>_pre_post_
  processors`` in ``processor_*``);
* the environment types ``"eioc_point_mass"`` (:class:`EIOCPointMassEnvConfig`) and
  ``"eioc_arm_reach"`` (:class:`EIOCArmReachEnvConfig`, on the arm tasks' base
  :class:`EIOCArmEnvConfig`), in ``env_eioc``, ``"eioc_handwriting"``
  (:class:`EIOCHandwritingEnvConfig`, ``env_handwriting``) and ``"eioc_mail_delivery"``
  (:class:`EIOCMailDeliveryEnvConfig`, ``env_mail_delivery``).

LeRobot's command-line tools find them through the plugin distribution ``lerobot_policy_eioc``
(``plugins/lerobot_policy_eioc``; every ``lerobot-*`` script imports installed distributions
named ``lerobot_policy_*``), or without it through
``--env.discover_packages_path=torch_eioc.integrations.lerobot``.

Importing this package also condenses one LeRobot warning: on a machine without FFmpeg's
shared libraries, ``torchcodec`` (installed with LeRobot) cannot load, and every
``lerobot-train`` run logged ~100 lines of ``OSError`` tracebacks while LeRobot fell back to
the ``pyav`` video backend (which works). The filter :class:`TorchcodecNotice` turns that
warning into one line, once per process; nothing else changes. Installing FFmpeg 4–8 (for
example ``apt-get install ffmpeg``) makes ``torchcodec`` load and removes the warning
altogether.
"""

from __future__ import annotations

import logging

from torch_eioc.integrations.lerobot.configuration_eioc import LeRobotEIOCConfig
from torch_eioc.integrations.lerobot.env_eioc import (
    EIOCArmEnvConfig,
    EIOCArmReachEnvConfig,
    EIOCPointMassEnvConfig,
)
from torch_eioc.integrations.lerobot.env_handwriting import EIOCHandwritingEnvConfig
from torch_eioc.integrations.lerobot.env_mail_delivery import EIOCMailDeliveryEnvConfig
from torch_eioc.integrations.lerobot.modeling_eioc import LeRobotEIOCPolicy
from torch_eioc.integrations.lerobot.processor_eioc import make_eioc_pre_post_processors

__all__ = [
    "EIOCArmEnvConfig",
    "EIOCArmReachEnvConfig",
    "EIOCHandwritingEnvConfig",
    "EIOCMailDeliveryEnvConfig",
    "EIOCPointMassEnvConfig",
    "LeRobotEIOCConfig",
    "LeRobotEIOCPolicy",
    "TorchcodecNotice",
    "make_eioc_pre_post_processors",
]


class TorchcodecNotice(logging.Filter):
    """Condense LeRobot's "torchcodec cannot be loaded" warning to one line, once per process.

    Installed on the logger ``lerobot.utils.import_utils`` when this package is imported.
    """

    _MARK = "'torchcodec' is installed but cannot be loaded"
    MESSAGE = (
        "torchcodec cannot load FFmpeg's shared libraries (FFmpeg 4-8 not installed); LeRobot "
        "uses the pyav video backend instead (install FFmpeg, e.g. apt-get install ffmpeg, to "
        "use torchcodec)"
    )

    def __init__(self) -> None:
        super().__init__()
        self.seen = False

    def filter(self, record: logging.LogRecord) -> bool:
        """Rewrite the first torchcodec warning to :attr:`MESSAGE`, drop repeats, pass others.

        Args:
            record: A log record of ``lerobot.utils.import_utils``.

        Returns:
            Whether to emit the record.
        """
        if self._MARK not in str(record.msg):
            return True
        if self.seen:
            return False
        self.seen = True
        record.msg, record.args, record.exc_info, record.exc_text = self.MESSAGE, (), None, None
        return True


def _install_torchcodec_notice() -> None:
    logger = logging.getLogger("lerobot.utils.import_utils")
    if not any(isinstance(f, TorchcodecNotice) for f in logger.filters):
        logger.addFilter(TorchcodecNotice())


_install_torchcodec_notice()
