"""Demonstration containers and dataset I/O.

LeRobot readers and writers live in :mod:`torch_eioc.data.lerobot` and import LeRobot lazily.
"""

from __future__ import annotations

from torch_eioc.data.demonstrations import Demonstrations, align_to_phase
from torch_eioc.data.lerobot import load_demonstrations, save_demonstrations

__all__ = ["Demonstrations", "align_to_phase", "load_demonstrations", "save_demonstrations"]
