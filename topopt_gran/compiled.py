"""A system's element kernels fused into two numba functions, for compiled time loops.

The assembly knows no physics, and numba cannot loop over a list of
different functions; so the system-level functions are generated from the
groups' :class:`~topopt_gran.element.CompiledKernels`, one call per group:

    force(U, datas, out) -> pe            # out += S(U), all groups
    adjoint(U, datas, lam, out, gs)       # out += K(U) lam, gs[i] -= lam . dS/dp_i

Both are compiled once per combination of element kernels (cached here for
the process), and the time loops that call them (``integrators/explicit.py``,
``adjoint.py``) are generated around them the same way, with ``loop_factory``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

_FUSED: dict = {}


def _generate(name: str, args: str, call: str, kernels: tuple, returns: bool):
    """``name(args)`` calling ``kernel_i(<call with {i}>)`` for every group."""
    key = (name, kernels)
    if key not in _FUSED:
        ns = {f"kernel_{i}": k for i, k in enumerate(kernels)}
        lines = [f"def {name}({args}):", "    total = 0.0"]
        for i in range(len(kernels)):
            expr = f"kernel_{i}({call.format(i=i)})"
            lines.append(f"    total += {expr}" if returns else f"    {expr}")
        lines.append("    return total")
        exec("\n".join(lines), ns)  # noqa: S102  (source built above from fixed templates)
        _FUSED[key] = njit(ns[name])
    return _FUSED[key]


def loop_factory(make):
    """Memoise ``make(*fused_functions) -> jitted loop`` per set of fused functions."""
    cache: dict = {}

    def get(*functions):
        if functions not in cache:
            cache[functions] = make(*functions)
        return cache[functions]

    return get


@dataclass
class CompiledSystem:
    """The fused kernels of a system and the arrays they read.

    ``gs_shapes``: the shape ``(n_el, n_par)`` of each group's parameter
    sensitivity (the ``gs`` tuple of ``adjoint``).
    """

    force: object
    adjoint: object  # None if some group has no compiled adjoint kernel
    datas: tuple
    gs_shapes: tuple

    def new_gs(self) -> tuple:
        return tuple(np.zeros(s) for s in self.gs_shapes)


def compile_system(system) -> CompiledSystem | None:
    """Fuse the kernels of ``system``'s groups, or None if a group has none."""
    parts = [bg.etype.compiled(bg.group, bg.params, system.X) for bg in system.groups]
    if not parts or any(p is None for p in parts):
        return None
    forces = tuple(p.force for p in parts)
    force = _generate("fused_force", "U, datas, out", "U, *datas[{i}], out", forces, True)
    adjoint = None
    if all(p.adjoint is not None for p in parts):
        adjoints = tuple(p.adjoint for p in parts)
        adjoint = _generate("fused_adjoint", "U, datas, lam, out, gs",
                            "U, *datas[{i}], lam, out, gs[{i}]", adjoints, False)
    return CompiledSystem(force, adjoint, tuple(p.data for p in parts),
                          tuple(bg.params.shape for bg in system.groups))
