"""The registry of time integrators: name -> :class:`Integrator`, the one place an integrator is named.

An integrator is an object that carries its facts (``name``, ``default_dt``,
``stability_constant``, ``cost_per_particle_step_s``, ``implicit``), its stepping
(``init``, ``step``, compiled ``step_block`` where available) and its adjoint (the
backward sweep of its own recursion). Everything else asks the registry: ``simulate``
(default step), the stability check, the cost estimate, the reduced problem (adjoint
dispatch), the command line (``--integrator`` choices) and the problem parameter
``integrator`` (its choices, published into ``topopt_gran.model.parameters.SHARED``:
model is an earlier stage and may not import this one, so the registry tells it).

A new integrator is one file (a subclass of :class:`Integrator`) and one ``register``
line below (or a ``register`` call of the user's, e.g. in a test).

Why the adjoint sweeps live here, next to their integrators, and not in
``topopt_gran.adjoint``: an integrator owns its adjoint (as a pyadjoint block does), and the
solve stage may not import the adjoint stage above it; so each integrator's ``adjoint``
method runs its own recursion (``newmark.py``, ``rk4.py``, compiled: ``explicit_adjoint.py``)
into a :class:`~topopt_gran.solve.integrators.sensitivity.Sensitivity`. The adjoint stage
keeps what is not an integrator's: the history the forward run records and the
orchestration forward run -> sweep -> ``df/dprops`` (``topopt_gran.adjoint.gradient``).
"""
from __future__ import annotations

from dataclasses import replace

from topopt_gran.errors import InputError
from topopt_gran.model import parameters
from topopt_gran.solve.integrators.base import Integrator, State
from topopt_gran.solve.integrators.newmark import NEWMARK, VERLET, NewmarkFamily
from topopt_gran.solve.integrators.rk4 import RK4

_REGISTRY: dict[str, Integrator] = {}


def _publish() -> None:
    """The problem parameter ``integrator`` takes the registered names (``topopt-gran list``)."""
    shared = parameters.SHARED
    shared["integrator"] = replace(shared["integrator"], choices=names())


def register(integrator: Integrator) -> Integrator:
    """Add ``integrator`` under its ``name`` (InputError if the name is taken); returns it."""
    if not isinstance(integrator, Integrator) or not integrator.name:
        raise InputError(f"register({integrator!r}): give an Integrator instance with a name")
    if integrator.name in _REGISTRY:
        raise InputError(f"integrator {integrator.name!r} is already registered")
    _REGISTRY[integrator.name] = integrator
    _publish()
    return integrator


def unregister(name: str) -> None:
    """Remove a registered integrator (e.g. a test's)."""
    _REGISTRY.pop(name, None)
    _publish()


def registered(where=None) -> tuple:
    """The registered integrators, in registration order; ``where(integrator)`` filters them."""
    return tuple(integ for integ in _REGISTRY.values() if where is None or where(integ))


def names(where=None) -> tuple:
    """The names of ``registered(where)``."""
    return tuple(integ.name for integ in registered(where))


def find(name) -> Integrator | None:
    """The registered integrator ``name``, or None."""
    return _REGISTRY.get(name) if isinstance(name, str) else None


def get(name: str) -> Integrator:
    """The registered integrator ``name`` (InputError naming the choices if there is none)."""
    integ = find(name)
    if integ is None:
        raise InputError(f"unknown integrator {name!r}; choose one of {', '.join(_REGISTRY)}")
    return integ


def default_dt(name: str, fallback: float = 1e-6) -> float:
    """The default step of integrator ``name``; ``fallback`` for a name not registered (the run
    then fails where it asks for the integrator)."""
    integ = find(name)
    return fallback if integ is None else integ.default_dt


def cost_per_particle_step(name: str) -> float:
    """The measured wall time per particle and step of integrator ``name`` (its
    ``cost_per_particle_step_s``: docs/solvers.md, the 20 x 20 packing with 361 TC intruders, 762
    bodies, compiled explicit loops), for the estimate of ``topopt_gran.model.limits``; the costliest
    known for an integrator without one. A rough scale, not a promise: other scenes and machines
    differ by a few times."""
    integ = find(name)
    if integ is not None and integ.cost_per_particle_step_s is not None:
        return integ.cost_per_particle_step_s
    return max(i.cost_per_particle_step_s for i in registered(lambda i: i.cost_per_particle_step_s is not None))


def make_integrator(name: str, **options) -> Integrator:
    """A fresh integrator ``name`` for one run, with ``options`` (e.g. ``newton="full"``)."""
    integ = get(name)
    try:
        return integ.configured(**options)
    except TypeError as exc:
        raise InputError(f"integrator {name!r}: bad option ({exc})") from None


class _DuckTyped(Integrator):
    """An object with ``init``/``step`` (and optionally ``name``, ``implicit``) that does not
    derive from :class:`Integrator`, as ``simulate(integrator_instance=...)`` accepted before
    the base class: it has no compiled stepping and no adjoint."""

    def __init__(self, obj, name: str):
        self.obj = obj
        self.name = getattr(obj, "name", name)
        self.implicit = bool(getattr(obj, "implicit", False))

    def init(self, system, u0, v0) -> State:
        return self.obj.init(system, u0, v0)

    def step(self, system, s: State, dt: float) -> State:
        return self.obj.step(system, s, dt)


def as_integrator(obj, name: str = "") -> Integrator:
    """``obj`` as an :class:`Integrator` (a duck-typed one wrapped, see :class:`_DuckTyped`)."""
    return obj if isinstance(obj, Integrator) else _DuckTyped(obj, name)


# --- the registered integrators: one line each ------------------------------------------
register(NEWMARK)
register(VERLET)
register(RK4())

__all__ = ["Integrator", "State", "NewmarkFamily", "RK4", "register", "unregister", "registered", "names", "find", "get",
           "default_dt", "cost_per_particle_step", "make_integrator", "as_integrator"]
