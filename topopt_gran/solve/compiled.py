"""A system's element kernels fused into two numba functions, for compiled time loops.

The assembly knows no physics, and numba cannot loop over a list of
different functions; so the system-level functions are generated from the
groups' :class:`~topopt_gran.model.element.CompiledKernels`, one call per group:

    force(U, datas, out) -> pe            # out += S(U), all groups
    adjoint(U, datas, lam, out, gs)       # out += K(U) lam, gs[i] -= lam . dS/dp_i

Both are compiled once per combination of element kernels (cached here for
the process), and the time loops that call them (``integrators/explicit.py``,
``integrators/explicit_adjoint.py``) are built around them as closures, memoised by
``loop_factory``.
"""
from __future__ import annotations

from dataclasses import dataclass

from numba import njit
from numba.core.errors import NumbaError

from topopt_gran.errors import TopoptGranError


class ElementKernelError(TopoptGranError, TypeError):
    """An element type's compiled kernels do not fit the contract of the compiled loops."""


_FUSED: dict = {}
_KERNELS: dict = {}  # fused function -> the element kernels it calls (for error messages)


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
        _KERNELS[_FUSED[key]] = kernels
    return _FUSED[key]


def loop_factory(make):
    """Memoise ``make(*fused_functions) -> jitted loop`` per set of fused functions; the
    loop is guarded so that kernels that do not fit the contract are named, not traced."""
    cache: dict = {}

    def get(*functions):
        if functions not in cache:
            cache[functions] = _guarded(make(*functions), functions)
        return cache[functions]

    return get


def _guarded(loop, functions):
    def call(*args):
        try:
            return loop(*args)
        except NumbaError as exc:
            names = sorted({f"{k.__module__}.{getattr(k, '__name__', k)}"
                            for fn in functions for k in _KERNELS.get(fn, ())})
            first = _gist(str(exc))
            raise ElementKernelError(
                f"the compiled element kernels {', '.join(names)} do not fit the compiled-loop contract "
                f"(force(U, *data, out) -> float, adjoint(U, *data, lam, out, g); see "
                f"topopt_gran.model.element.CompiledKernels): numba says: {first}. Fix the element type's "
                f"compiled(), or let it return None (its scenes then step in Python)"
            ) from None

    return call


def _gist(message: str) -> str:
    """The lines of a numba typing error that say what is wrong (not which pass failed)."""
    skip = ("Failed in", "During:", "File ", "<source", "^", "-")
    lines = [ln.strip() for ln in message.splitlines()]
    useful = [ln for ln in lines if ln and not ln.startswith(skip)]
    return " / ".join(useful[:2]) if useful else lines[0]


@dataclass
class CompiledSystem:
    """The fused kernels of a system and the arrays they read (one tuple per group)."""

    force: object
    adjoint: object  # None if some group has no compiled adjoint kernel
    datas: tuple


def compile_system(system) -> CompiledSystem | None:
    """Fuse the kernels of ``system``'s groups, or None if a group has none."""
    if system.velocity_dependent:  # the compiled loops have no velocity argument
        return None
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
    return CompiledSystem(force, adjoint, tuple(p.data for p in parts))
