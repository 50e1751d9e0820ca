"""Integrations with other frameworks, each imported lazily by its own subpackage.

* :mod:`torch_eioc.integrations.lerobot` — the ``eioc`` LeRobot policy (config, policy,
  processors) and the ``eioc_point_mass`` LeRobot environment. Importing it imports LeRobot.
"""

from __future__ import annotations

__all__: list[str] = []
