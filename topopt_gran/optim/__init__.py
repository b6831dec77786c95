"""Optimisers behind one interface (see docs/optimisers.md).

``get_optimizer(name, **options)`` returns an :class:`Optimizer`; its
``run(problem, max_iter, out_dir, resume, progress, seed)`` returns an
:class:`OptimResult`.  The registry maps a name to ``"module:Class"`` and
imports lazily, so a missing optional solver (cyipopt, nlopt) only matters
when it is asked for.  Adding an optimiser: one file with an
:class:`Optimizer` subclass, plus one line below.
"""

from __future__ import annotations

import importlib
from typing import Any

from topopt_gran.errors import InputError
from topopt_gran.optim.base import (ConstraintLike, CountingProblem, EvaluationFailed, FunctionConstraint,
                   OptimizationProblem, OptimResult, Optimizer, greyness)

OPTIMIZERS: dict[str, str] = {
    "ipopt": "topopt_gran.optim.ipopt:IpoptOptimizer",
    "mma": "topopt_gran.optim.nlopt_opt:MMA",
    "ccsaq": "topopt_gran.optim.nlopt_opt:CCSAQ",
    "slsqp": "topopt_gran.optim.nlopt_opt:SLSQP",
    "bga": "topopt_gran.optim.bga:BreederGA",
    "screened_bga": "topopt_gran.optim.screened_bga:ScreenedGA",
    "discrete": "topopt_gran.optim.discrete:DiscreteSearch",
    "greedy_search": "topopt_gran.optim.greedy_search:GreedySearch",
    "flip_search": "topopt_gran.optim.flip_search:FlipSearch",
}


def optimizer_names() -> list[str]:
    """Registered optimiser names."""
    return list(OPTIMIZERS)


def optimizer_class(name: str) -> type[Optimizer]:
    """The class registered under ``name`` (InputError listing the known names)."""
    try:
        target = OPTIMIZERS[name]
    except KeyError:
        raise InputError(f"unknown optimiser {name!r}; known: {', '.join(OPTIMIZERS)}") from None
    module, _, cls = target.partition(":")
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as exc:
        raise InputError(f"optimiser {name!r} needs a package that is not installed "
                         f"({exc.name}); install it or choose another of "
                         f"{', '.join(OPTIMIZERS)}") from exc


def get_optimizer(name: str, **options: Any) -> Optimizer:
    """An optimiser instance: ``get_optimizer("bga", population=20)``."""
    return optimizer_class(name)(**options)


__all__ = ["OPTIMIZERS", "ConstraintLike", "CountingProblem", "EvaluationFailed", "FunctionConstraint",
           "OptimizationProblem", "OptimResult", "Optimizer", "get_optimizer", "greyness",
           "optimizer_class", "optimizer_names"]
