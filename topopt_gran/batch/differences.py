"""Finite differences of a function of a design vector: the one stencil of gradcheck, batches and tests.

A derivative ``df/dx_i`` is ``sum_k w_k f(x + s_k e_i) / 2h`` over a second-order
stencil ``(s_k, w_k)``: central ``(f(x+h) - f(x-h)) / 2h`` where ``x_i +- h``
stays in the bounds, one-sided ``(-3 f(x) + 4 f(x+h) - f(x+2h)) / 2h`` (or its
mirror) at a bound. ``f`` may return an array (a force vector): the same sum is
taken entry by entry.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def stencil(x, i: int, h: float, lower=None, upper=None) -> tuple[str | None, tuple, tuple]:
    """``(scheme, steps, weights)`` of ``df/dx_i`` that stays in ``[lower, upper]`` (no bounds: central);
    ``(None, (), ())`` if not even ``2h`` fits between the bounds."""
    if lower is None or (x[i] - h >= lower[i] and x[i] + h <= upper[i]):
        return "central", (h, -h), (1, -1)
    if x[i] + 2 * h <= upper[i]:
        return "forward", (0.0, h, 2 * h), (-3, 4, -1)
    if x[i] - 2 * h >= lower[i]:
        return "backward", (0.0, -h, -2 * h), (3, -4, 1)
    return None, (), ()


def stencil_points(x, i: int, steps) -> list[np.ndarray]:
    """The designs ``x + s e_i`` of each step ``s`` (``x`` itself for ``s = 0``)."""
    points = []
    for s in steps:
        xs = np.array(x, dtype=float)
        if s:
            xs[i] += s
        points.append(xs)
    return points


def combine(values, weights, h: float):
    """``sum_k w_k values_k / 2h`` (the stencil's derivative from its function values)."""
    total = weights[0] * values[0]
    for w, v in zip(weights[1:], values[1:]):
        total = total + w * v
    return total / (2 * h)


def fd_derivative(f: Callable, x, i: int, h: float, lower=None, upper=None):
    """``(scheme, df/dx_i)`` by the second-order stencil that stays in the bounds
    (:func:`stencil`; no bounds: central); ``(None, nan)`` if not even ``2h`` fits."""
    scheme, steps, weights = stencil(x, i, h, lower, upper)
    if scheme is None:
        return None, float("nan")
    return scheme, combine([f(p) for p in stencil_points(x, i, steps)], weights, h)


def central_difference(f: Callable, x, i: int, h: float):
    """``(f(x + h e_i) - f(x - h e_i)) / 2h``."""
    return fd_derivative(f, x, i, h)[1]


def central_differences(f_many: Callable, x, indices: Sequence[int], h: float = 1e-5) -> np.ndarray:
    """Central differences for ``i`` in ``indices`` with every point in one ``f_many(X)`` call.

    ``f_many`` is e.g. ``ReducedProblem.f_many``: with a batch evaluator attached
    (:func:`~topopt_gran.batch.evaluator.attach_batch`) the ``2 len(indices)``
    transients run in parallel.
    """
    idx = [int(i) for i in indices]
    _, steps, weights = stencil(x, 0, h)
    X = np.array([p for i in idx for p in stencil_points(x, i, steps)]).reshape(2 * len(idx), np.size(x))
    f = np.asarray(f_many(X), dtype=float)
    return np.array([combine(f[2 * k:2 * k + 2], weights, h) for k in range(len(idx))])
