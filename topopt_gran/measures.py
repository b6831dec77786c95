"""Greyness, the one measure of a design vector that both the design stage and the optimisers report.

It lives in the base stage because ``design`` (the parametrisation's
``greyness(x)``) and ``optim`` (every optimiser's result and history) both
report it and neither may import the other.
"""
from __future__ import annotations

import numpy as np

#: Distance from a bound below which a variable counts as "at the bound" (not grey).
GREY_TOL = 0.01


def greyness(x, lower, upper, tol: float = GREY_TOL) -> float:
    """Fraction of variables farther than ``tol`` from both of their bounds."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return 0.0
    grey = (np.abs(x - lower) > tol) & (np.abs(upper - x) > tol)
    return float(np.mean(grey))
