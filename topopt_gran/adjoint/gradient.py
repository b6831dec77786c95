"""The transient gradient: a forward run recording the adjoint's history, the integrator's backward sweep, df/dprops.

:class:`ForwardWithHistory` is the one orchestration of it, used by
:func:`transient_gradient` (one call, one gradient) and by the reduced problem
(``topopt_gran.reduced``: the forward run for ``f``, the sweep only when an optimiser asks
for ``grad f``). The backward sweeps are the integrators' own (``Integrator.adjoint``, see
``topopt_gran.solve.integrators`` for why they live there); the history is ``history.py``.
The result is the gradient with respect to the particle properties (E, nu, rho, R), which
a design parametrisation maps on to ``x``. A precompressed scene (``scene.precompression``) is solved
again at the run's properties (``solve.static.at_design``) and its gradient includes the static
problem's adjoint (``static.py``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from topopt_gran.adjoint.history import make_history, plan_history
from topopt_gran.adjoint.static import StaticGradient, require_linear, static_gradient
from topopt_gran.solve import integrators
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators.sensitivity import Sensitivity
from topopt_gran.solve.simulate import simulate, step_count
from topopt_gran.solve.static import at_design


class ForwardWithHistory:
    """A forward run of ``response`` (and ``extra_observers``) that recorded the adjoint's history.

    ``history``: ``"store"``, ``"checkpoint"`` (every ``every`` steps) or ``"auto"``, within
    ``memory_mb`` MB (``history.plan_history``: ``"auto"`` stores all states if they fit, else
    checkpoints at the interval of least memory; ``None``: the default budget,
    ``history.DEFAULT_MEMORY_MB``, as a target; a budget given that cannot be met is an ``InputError``);
    ``pool``: a list through which store-all history lends its buffers on to the next run.
    ``sweep()`` runs the integrator's backward sweep once and frees the history. A precompressed
    scene starts from its static state at ``props`` (``static``); its gradient adds the static term
    (``static_gradient``, kept after ``props_gradient``). ``preflight``: ``simulate``'s (the run's time
    and memory, the Hertz validity warning); a reduced problem did it once for all its evaluations.
    """

    def __init__(self, scene, response, t_end, integrator: str, dt: float, props=None, history: str = "auto",
                 every: int | None = None, pool: list | None = None, extra_observers=(),
                 integrator_options: dict | None = None, memory_mb=None, preflight: bool = True):
        self.static = at_design(scene, props)
        if self.static is not None:
            require_linear(self.static)  # before the run: its gradient would not be exact otherwise
            scene = self.static.scene
        self.static_gradient: StaticGradient | None = None
        self.system = System(scene, props)
        self.response, self.dt = response, dt
        n_steps = step_count(t_end, dt)
        self.integ = integrators.make_integrator(integrator, **(integrator_options or {}))
        self.history_kind, every = plan_history(history, self.system.ndof, n_steps, memory_mb, every,
                                                self.integ.steps_back())
        self.hist = make_history(self.history_kind, every, pool=pool)
        self.hist.bind(self.system, self.integ, dt, n_steps)
        t0 = time.perf_counter()
        self.run = simulate(scene, t_end, integrator, dt, observers=[response, *extra_observers], system=self.system,
                            recorder=self.hist, energy_drift=False, integrator_instance=self.integ,
                            preflight=preflight)
        self.forward_time_s = time.perf_counter() - t0
        self.value = response.value()
        self.adjoint_time_s = None
        self.n_stored_states = None

    def sweep(self) -> Sensitivity:
        """The integrator's backward sweep over the history (which it consumes)."""
        t0 = time.perf_counter()
        self.response.prepare_adjoint()
        sens = self.integ.adjoint(self.system, self.hist, self.response, self.dt)
        self.adjoint_time_s = time.perf_counter() - t0
        self.n_stored_states = self.hist.n_stored
        self.hist = None  # free the history
        return sens

    def props_gradient(self, sens: Sensitivity) -> dict:
        """``df/d(E, nu, rho, R)`` per particle from the sweep's ``sens``, through the static state
        too for a precompressed scene."""
        g = self.system.props_gradient(sens.g_mass, sens.g_params)
        if self.static is None:
            return g
        self.static_gradient = static_gradient(self.static, self.system, sens, self.response)
        return {prop: g[prop] + self.static_gradient.props[prop] for prop in g}

    def gradient(self) -> dict:
        """``df/d(E, nu, rho, R)`` per particle (one sweep)."""
        return self.props_gradient(self.sweep())


@dataclass
class GradientResult:
    value: float
    grad_props: dict  # prop -> (n,)
    sensitivity: Sensitivity
    forward_time_s: float
    adjoint_time_s: float
    run: object
    n_stored_states: int
    static: StaticGradient | None = None  # a precompressed scene's static term (included in grad_props)


def transient_gradient(scene, response, t_end, integrator="newmark", dt=None, props=None,
                       history="auto", checkpoint_every=None, extra_observers=(),
                       integrator_options=None, memory_mb=None) -> GradientResult:
    """Forward run recording the response and a history (within ``memory_mb`` MB, see
    ``ForwardWithHistory``), then the adjoint sweep."""
    dt = integrators.default_dt(integrator) if dt is None else dt
    fwd = ForwardWithHistory(scene, response, t_end, integrator, dt, props, history, checkpoint_every,
                             extra_observers=extra_observers, integrator_options=integrator_options,
                             memory_mb=memory_mb)
    sens = fwd.sweep()
    return GradientResult(response.value(), fwd.props_gradient(sens), sens,
                          fwd.forward_time_s, fwd.adjoint_time_s, fwd.run, fwd.n_stored_states,
                          fwd.static_gradient)


__all__ = ["ForwardWithHistory", "GradientResult", "Sensitivity", "StaticGradient", "transient_gradient"]
