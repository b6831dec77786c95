"""State shared by the integrators."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class State:
    """Flat ``(n d,)`` displacement, velocity and acceleration at time ``t``."""

    t: float
    u: np.ndarray
    v: np.ndarray
    a: np.ndarray


def acceleration(system, u: np.ndarray) -> np.ndarray:
    """``a = -M^{-1} S(u)`` (zero on constrained dofs, since S is)."""
    return -system.internal_force(u) / system.M
