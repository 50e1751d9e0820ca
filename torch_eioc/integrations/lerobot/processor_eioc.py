"""Pre- and post-processors of the ``eioc`` LeRobot policy.

LeRobot's standard pipelines (rename, add a batch dimension, move to the policy device,
normalise; unnormalise, move to the CPU). With the policy's ``IDENTITY`` normalisation of
states and actions the (un)normalisation steps leave them unchanged, so the policy sees and
emits physical units.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import make_default_pre_post_processors

from torch_eioc.integrations.lerobot.configuration_eioc import LeRobotEIOCConfig

__all__ = ["make_eioc_pre_post_processors"]


def make_eioc_pre_post_processors(
    config: LeRobotEIOCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[Any, Any]:
    """Build the pre- and post-processing pipelines of the ``eioc`` policy.

    Args:
        config: The policy configuration.
        dataset_stats: Dataset statistics for the (identity) normalisation steps.

    Returns:
        ``(preprocessor, postprocessor)``: LeRobot ``PolicyProcessorPipeline`` objects.

    Raises:
        TypeError: If ``config`` is not a :class:`LeRobotEIOCConfig`.
    """
    if not isinstance(config, LeRobotEIOCConfig):
        raise TypeError(f"config must be a LeRobotEIOCConfig, got {type(config).__name__}")
    return make_default_pre_post_processors(config, dataset_stats)  # type: ignore[no-any-return]
