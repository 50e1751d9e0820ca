"""Numerical constants shared by the package's modules."""

from __future__ import annotations

import math

__all__ = ["LOG_2PI"]

LOG_2PI = math.log(2.0 * math.pi)
"""``log 2π``, the constant of the Gaussian log-density (``½ D log 2π`` for ``D`` dimensions)."""
