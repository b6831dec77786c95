"""Regularisation and constraints on the design (MODEL.md section 6).

Every constraint is ``lower <= g(x) <= upper`` with ``value(x)`` a float and
``jacobian(x)`` its dense ``(n_var,)`` gradient, so an optimiser needs nothing
else. Volume and SRV act on the existence field ``xi`` of the *designed*
entities (sites), not on ``x``: under mirror symmetry one variable stands for
two sites, and ``n_max`` counts sites. Without a map, ``xi = x``.
"""
from __future__ import annotations

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.design.maps import X_MIN, DesignMap

SRV_ETA = 0.001


class Penalty:
    """Objective term ``w * sum_i (x_i (1 - x_i))^2``, zero at 0/1 designs."""

    def __init__(self, w: float):
        if not (np.isfinite(w) and w >= 0):
            raise InputError(f"penalty weight w={w} must be finite and >= 0")
        self.w = float(w)

    def value(self, x) -> float:
        x = np.asarray(x, dtype=float)
        return self.w * float(np.sum((x * (1.0 - x)) ** 2))

    def gradient(self, x) -> np.ndarray:
        """``2 w x (1 - x)(1 - 2 x)``, ``(n_var,)``."""
        x = np.asarray(x, dtype=float)
        return 2.0 * self.w * x * (1.0 - x) * (1.0 - 2.0 * x)


class Constraint:
    """``lower <= value(x) <= upper``; subclasses define ``_g(xi)`` and ``_dg(xi)``
    on the designed entities' field values."""

    name = "constraint"
    lower = -np.inf
    upper = np.inf

    def __init__(self, map: DesignMap | None = None, field: str = "xi"):
        self.map, self.field = map, field
        if map is not None:
            if field not in map.fields:
                raise InputError(f"constraint {self.name!r} needs field {field!r}; the map has {map.fields}")
            self._on = map.designed(field)

    @property
    def is_equality(self) -> bool:
        return self.lower == self.upper

    def _xi(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return x if self.map is None else self.map(x)[self.field][self._on]

    def value(self, x) -> float:
        return float(self._g(self._xi(x)))

    def jacobian(self, x) -> np.ndarray:
        """Dense ``(n_var,)`` gradient: ``P^T dg/dxi`` through the map."""
        d = self._dg(self._xi(x))
        if self.map is None:
            return d
        g = np.zeros(self.map.n_entities)
        g[self._on] = d
        return self.map.transpose({self.field: g})

    def violation(self, x) -> float:
        """How far ``value(x)`` lies outside ``[lower, upper]`` (0 if feasible)."""
        v = self.value(x)
        return max(self.lower - v, v - self.upper, 0.0)

    def _g(self, xi):
        raise NotImplementedError

    def _dg(self, xi):
        raise NotImplementedError


def _count(map, field, N):
    if N is not None:
        return int(N)
    return int(map.designed(field).sum()) if map is not None else None


def _sites(what: str, map, field: str, N: int | None, n_max: int) -> int:
    """The number of designed sites of a ``what`` constraint (from the map, or given), checked
    against ``n_max``."""
    N = _count(map, field, N)
    if N is None:
        raise InputError(f"{what} constraint: give the map or the number of sites N")
    _check_n(n_max, N)
    return N


class Volume(Constraint):
    """Number of intruders: ``g1 = sum_i xi_i <= n_max + (N - n_max) x_min``.

    ``N`` is the number of designed sites (taken from the map, or given).
    ``equality=True`` makes it ``g1 = bound`` (the companion of SRV).
    """

    name = "volume"

    def __init__(self, n_max: int, map: DesignMap | None = None, N: int | None = None,
                 equality: bool = False, x_min: float = X_MIN, field: str = "xi"):
        super().__init__(map, field)
        N = _sites("Volume", map, field, N, n_max)
        self.n_max, self.N = n_max, N
        self.upper = n_max + (N - n_max) * x_min
        self.lower = self.upper if equality else -np.inf

    def _g(self, xi):
        return np.sum(xi)

    def _dg(self, xi):
        return np.ones_like(xi)


class SRV(Constraint):
    """Sum of reciprocal values: ``g2 = sum_i 1/xi_i >= (1 - eta)(n_max + (N - n_max)/x_min)``.

    With ``sum xi`` fixed (``Volume(equality=True)``), ``g2`` is convex and is
    largest exactly at 0/1 designs, where it equals ``n_max + (N - n_max)/x_min``;
    the bound thus leaves only near-0/1 designs feasible.
    """

    name = "srv"

    def __init__(self, n_max: int, map: DesignMap | None = None, N: int | None = None,
                 eta: float = SRV_ETA, x_min: float = X_MIN, field: str = "xi"):
        super().__init__(map, field)
        N = _sites("SRV", map, field, N, n_max)
        self.n_max, self.N, self.eta = n_max, N, float(eta)
        self.lower = (1.0 - eta) * (n_max + (N - n_max) / x_min)
        self.upper = np.inf

    def _g(self, xi):
        return np.sum(1.0 / xi)

    def _dg(self, xi):
        return -1.0 / xi**2


def _check_n(n_max, N):
    if not (0 <= n_max <= N):
        raise InputError(f"n_max={n_max} intruders must lie in 0..N={N} (the number of design sites)")


def srv_constraints(n_max: int, map: DesignMap | None = None, N: int | None = None,
                    eta: float = SRV_ETA, x_min: float = X_MIN) -> list[Constraint]:
    """The volume equality plus the SRV inequality (MODEL.md 6)."""
    return [Volume(n_max, map, N, equality=True, x_min=x_min), SRV(n_max, map, N, eta=eta, x_min=x_min)]
