"""Time integrators. Each is an ``init``/``step`` pair over a small state.

Registry: name -> factory. A new integrator is one file plus one line here.
"""
from __future__ import annotations

from topopt_gran.errors import InputError
from topopt_gran.solve.integrators.base import State
from topopt_gran.solve.integrators.newmark import NewmarkFamily
from topopt_gran.solve.integrators.rk4 import RK4

INTEGRATORS = {
    "newmark": lambda **kw: NewmarkFamily(beta=0.25, gamma=0.5, name="newmark", **kw),
    "verlet": lambda **kw: NewmarkFamily(beta=0.0, gamma=0.5, name="verlet", **kw),
    "rk4": lambda **kw: RK4(**kw),
}


def make_integrator(name: str, **options):
    try:
        factory = INTEGRATORS[name]
    except KeyError:
        raise InputError(f"unknown integrator {name!r}; choose one of {', '.join(INTEGRATORS)}") from None
    try:
        return factory(**options)
    except TypeError as exc:
        raise InputError(f"integrator {name!r}: bad option ({exc})") from None


def steps_in_blocks(integ, system) -> bool:
    """Whether ``integ`` runs on ``system`` in compiled blocks (``step_block``): an integrator
    without ``blocked`` (e.g. a user's) always steps in Python."""
    blocked = getattr(integ, "blocked", None)
    return blocked is not None and blocked(system)


__all__ = ["State", "NewmarkFamily", "RK4", "INTEGRATORS", "make_integrator", "steps_in_blocks"]
