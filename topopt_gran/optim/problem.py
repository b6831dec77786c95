"""What an optimiser sees of a problem: protocols, an analytic wrapper, checks.

:class:`OptimizationProblem` is the whole contract between a design problem
(physics, adjoint, interpolation: not known here) and an optimiser.
:class:`CountingProblem` turns two analytic functions into such a problem
and counts "analyses" the way a transient problem should.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from topopt_gran.errors import InputError

#: Maximum constraint violation below which an iterate counts as feasible (best design).
FEAS_TOL = 1e-6


# ------------------------------------------------------------------ problem
@runtime_checkable
class ConstraintLike(Protocol):
    """One scalar constraint ``lower <= value(x) <= upper``.

    Use ``-inf``/``inf`` for a one-sided constraint; ``lower == upper`` is an
    equality.  ``jacobian(x)`` returns the gradient, shape ``(n,)``.
    """

    name: str
    lower: float
    upper: float

    def value(self, x: np.ndarray) -> float: ...

    def jacobian(self, x: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class FunctionConstraint:
    """A constraint built from two functions (satisfies :class:`ConstraintLike`).

    (Not :class:`topopt_gran.design.Constraint`, a design-side constraint on the parametrisation.)
    """

    value: Callable[[np.ndarray], float]
    jacobian: Callable[[np.ndarray], np.ndarray]
    lower: float = -np.inf
    upper: float = np.inf
    name: str = "g"


@runtime_checkable
class OptimizationProblem(Protocol):
    """What an optimiser sees of a (reduced) design problem.

    Required: ``n``, ``lower``, ``upper``, ``x0`` (arrays of shape ``(n,)``),
    ``f(x) -> float``, ``grad(x) -> (n,)``, ``constraints`` (a sequence of
    :class:`ConstraintLike`).

    Optional, looked up with ``getattr``:

    - ``f_many(X) -> (m,)``: objective of each row of ``X`` (one call per GA
      population so it can run in parallel; a non-finite entry marks a design
      whose evaluation failed).  Default: a loop over ``f``.
    - ``discrete_values``: the two values a discrete design takes (GA);
      default ``(lower, upper)``.
    - ``n_forward``, ``n_adjoint``: cumulative transient / adjoint analyses.
      Without them the optimiser counts its own distinct evaluations.
    - ``screen``, ``screen_cost``: a cheaper model of the same design problem (this
      interface again) and the cost of one of its analyses in analyses of this one
      (the multi-fidelity GA, ``screened_bga``).
    - ``fingerprint``: a string identifying problem and settings (resume check).
    - ``name``: used in messages.
    """

    n: int
    lower: np.ndarray
    upper: np.ndarray
    x0: np.ndarray
    constraints: Sequence[ConstraintLike]

    def f(self, x: np.ndarray) -> float: ...

    def grad(self, x: np.ndarray) -> np.ndarray: ...


class CountingProblem:
    """An analytic problem that counts like a transient one.

    ``f`` and ``grad`` are plain functions.  A "forward analysis" is counted
    each time ``f`` or ``grad`` is asked at an ``x`` other than the last one
    solved, an "adjoint analysis" each time a gradient is computed; values are
    cached for the last ``x``, so ``f(x)`` then ``grad(x)`` (what cyipopt does)
    costs one forward and one adjoint.  This is the caching contract a real
    problem should follow: keep the transient of the last ``x``.
    """

    def __init__(self, f: Callable, grad: Callable, lower, upper, x0,
                 constraints: Sequence[ConstraintLike] = (), *, discrete_values=None,
                 fingerprint: str | None = None, name: str = "analytic"):
        self._f, self._grad = f, grad
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.x0 = np.asarray(x0, dtype=float)
        self.n = int(self.x0.size)
        self.constraints = list(constraints)
        self.name = name
        if discrete_values is not None:
            self.discrete_values = tuple(discrete_values)
        if fingerprint is not None:
            self.fingerprint = fingerprint
        self.n_forward = 0
        self.n_adjoint = 0
        self._key: bytes | None = None
        self._fval: float | None = None
        self._gval: np.ndarray | None = None

    def _solve(self, x: np.ndarray) -> None:
        """Make ``x`` the current design, counting one forward analysis if it is new."""
        key = np.asarray(x, dtype=float).tobytes()
        if key != self._key:
            self._key, self._fval, self._gval = key, None, None
            self.n_forward += 1

    def f(self, x: np.ndarray) -> float:
        """Objective at ``x`` (cached for the last ``x``)."""
        self._solve(x)
        if self._fval is None:
            self._fval = float(self._f(np.asarray(x, dtype=float)))
        return self._fval

    def grad(self, x: np.ndarray) -> np.ndarray:
        """Gradient at ``x``; one adjoint analysis per new ``x``."""
        self._solve(x)
        if self._gval is None:
            self._gval = np.asarray(self._grad(np.asarray(x, dtype=float)), dtype=float)
            self.n_adjoint += 1
        return self._gval.copy()


# ------------------------------------------------------------- small helpers
def violations(values: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Per-constraint violation ``max(0, lower - g, g - upper)``."""
    values = np.asarray(values, dtype=float)
    return np.maximum(0.0, np.maximum(lower - values, values - upper))


def max_violation(values: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """Largest constraint violation (0 when there are no constraints)."""
    v = violations(values, lower, upper)
    return float(v.max()) if v.size else 0.0


def _problem_label(problem: Any) -> str:
    return str(getattr(problem, "name", type(problem).__name__))


def _as_vector(value: Any, n: int, what: str, label: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"problem {label}: {what} has shape {arr.shape}, expected ({n},); "
                         f"give one value per design variable")
    if np.isnan(arr).any():
        i = int(np.flatnonzero(np.isnan(arr))[0])
        raise InputError(f"problem {label}: {what}[{i}] is NaN; give a number")
    return arr


def validate_problem(problem: Any) -> None:
    """Check sizes, bounds, ``x0`` and constraint bounds before any evaluation."""
    label = _problem_label(problem)
    for attr in ("n", "lower", "upper", "x0", "f", "grad", "constraints"):
        if not hasattr(problem, attr):
            raise InputError(f"problem {label} has no attribute {attr!r}; an optimisation "
                             "problem needs n, lower, upper, x0, f, grad and constraints")
    n = problem.n
    if not isinstance(n, (int, np.integer)) or n <= 0:
        raise InputError(f"problem {label}: n = {n!r}; it must be a positive integer")
    lower = _as_vector(problem.lower, n, "lower", label)
    upper = _as_vector(problem.upper, n, "upper", label)
    bad = np.flatnonzero(lower > upper)
    if bad.size:
        i = int(bad[0])
        raise InputError(f"problem {label}: lower[{i}] = {lower[i]} > upper[{i}] = {upper[i]}; "
                         "swap or fix the bounds")
    x0 = _as_vector(problem.x0, n, "x0", label)
    if not np.isfinite(x0).all():
        i = int(np.flatnonzero(~np.isfinite(x0))[0])
        raise InputError(f"problem {label}: x0[{i}] = {x0[i]} is not finite; give a finite start")
    out = np.flatnonzero((x0 < lower) | (x0 > upper))
    if out.size:
        i = int(out[0])
        raise InputError(f"problem {label}: x0[{i}] = {x0[i]} is outside its bounds "
                         f"[{lower[i]}, {upper[i]}]; start inside the bounds")
    for k, con in enumerate(problem.constraints):
        cname = getattr(con, "name", f"#{k}")
        lo, hi = float(con.lower), float(con.upper)
        if np.isnan(lo) or np.isnan(hi) or lo > hi:
            raise InputError(f"problem {label}: constraint {cname!r} has bounds [{lo}, {hi}]; "
                             "need lower <= upper (use -inf/inf for a one-sided constraint)")
    dv = getattr(problem, "discrete_values", None)
    if dv is not None and len(dv) != 2:
        raise InputError(f"problem {label}: discrete_values = {dv!r}; give exactly two values")


def default_fingerprint(problem: Any) -> str:
    """Fingerprint of a problem without one: its name, size and a hash of its data.

    Problem modules should set ``fingerprint`` themselves (problem name plus
    settings); this fallback only catches resuming with a different size,
    bounds, start or constraint set.
    """
    h = hashlib.sha1()
    for arr in (problem.lower, problem.upper, problem.x0):
        h.update(np.ascontiguousarray(np.broadcast_to(np.asarray(arr, float), (problem.n,))).tobytes())
    for con in problem.constraints:
        h.update(f"{getattr(con, 'name', '')}:{float(con.lower)}:{float(con.upper)};".encode())
    return f"{_problem_label(problem)}(n={problem.n}, data={h.hexdigest()[:12]})"
