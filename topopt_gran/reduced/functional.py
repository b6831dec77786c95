"""The reduced problem ``x -> f, grad f, g, jac g`` that optimisers see.

A problem module declares an :class:`OptimizationSpec` (parametrisation,
objective factory, constraints, penalty, start and benchmark designs); the
:class:`ReducedProblem` turns it into the plain interface of
``topopt_gran.optim``. The transient and its adjoint are cached for the last
``x``: an optimiser asking for ``f`` then ``grad f`` at the same point runs one
forward transient (recording the adjoint history) and one backward sweep.
Forward-only evaluations (``evaluate``, ``f_many``) keep no history.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass, field

import numpy as np

from topopt_gran.adjoint.gradient import ForwardWithHistory, transient_gradient
from topopt_gran.solve import integrators
from topopt_gran.solve.assembly import System
from topopt_gran.errors import InputError, TopoptGranWarning
from topopt_gran.adjoint.history import check_history, resolve_history, stored_bytes
from topopt_gran.model.limits import check_run
from topopt_gran.solve.stability import hertz_validity_warning
from topopt_gran.solve.simulate import check_time, simulate, step_count
from topopt_gran.responses.check import check_response


@dataclass
class OptimizationSpec:
    """What a problem module declares for optimisation.

    ``objective()`` returns a fresh response (e.g. ``NestedPNorm``) each call;
    ``peak()`` (optional) a fresh ``PeakValue`` of the plain quantity behind it.
    ``objective_scale`` multiplies the response value (keeps f ~ O(1) for the
    optimiser); the penalty is added after scaling.

    ``criterion``: the quantity the problem's goal is stated in, which the
    optimisers that judge designs by forward runs alone (the discrete search,
    the GA, the baseline searches) minimise by default: ``"objective"``, or
    ``"peak"``, the plain peak times ``objective_scale`` and ``peak_sign``
    (+1 minimised, -1 maximised), for problems whose goal is the plain peak
    and whose nested p-norm is its smooth stand-in for the adjoint. Gradient
    optimisers always minimise the objective. ``ReducedProblem(criterion=)``
    chooses; its default is the objective.
    """

    parametrisation: object
    objective: object  # () -> response
    constraints: list = field(default_factory=list)
    penalty: object = None
    x0: np.ndarray | None = None
    benchmarks: dict = field(default_factory=dict)  # name -> x
    peak: object = None  # () -> PeakValue
    integrator: str = "newmark"
    dt: float | None = None
    #: the integrator's options (``make_integrator``), e.g. ``{"guess": "extrapolated", "stop": "predicted"}``
    #: for Newmark (docs/solvers.md); every forward run and gradient of the problem steps with them
    integrator_options: dict = field(default_factory=dict)
    history: str = "auto"  # "store", "checkpoint", or "auto" (store while it fits in 58 MB: adjoint.history)
    objective_scale: float = 1.0
    discrete_values: tuple = (None, 1.0)  # GA: (x_min, 1) unless given
    criterion: str = "objective"
    peak_sign: float = 1.0
    peak_label: str = "target-bead energy, max over the targets"  # what ``peak()`` measures
    peak_unit: str = "J"
    #: the optimiser ``optimize`` runs when none is named, where this problem's measurements
    #: recommend another than the default (docs/optimisers.md); None: the default
    optimizer: str | None = None


def start_design(spec: OptimizationSpec) -> np.ndarray:
    """The problem's start design: ``spec.x0`` (default 0.5 everywhere) clipped to the bounds."""
    param = spec.parametrisation
    x0 = spec.x0 if spec.x0 is not None else np.full(param.n_var, 0.5)
    return np.clip(np.asarray(x0, dtype=float), param.lower, param.upper)


#: What ``ReducedProblem.f`` measures (see ``OptimizationSpec.criterion``).
CRITERIA = ("objective", "peak")


class ReducedProblem:
    """``OptimizationProblem`` for ``topopt_gran.optim`` built from a Problem."""

    def __init__(self, problem, integrator: str | None = None, dt: float | None = None,
                 history: str | None = None, t_end: float | None = None, criterion: str | None = None,
                 integrator_options: dict | None = None):
        spec = problem.optimization
        if spec is None:
            raise InputError(f"problem {problem.name!r} declares no optimisation (no design or objective)")
        self.problem, self.spec = problem, spec
        self.criterion = check_criterion(criterion or "objective", spec, problem.name)
        self.scene = problem.scene
        self.param = spec.parametrisation
        self.integrator = integrator or spec.integrator
        integ = integrators.find(self.integrator)
        if integ is None or not integ.has_adjoint:
            raise InputError(f"integrator {self.integrator!r} has no adjoint; use one of "
                             f"{', '.join(integrators.names(lambda i: i.has_adjoint))}")
        self.dt = dt if dt is not None else (spec.dt if spec.dt is not None else integ.default_dt)
        self.dt = check_time("dt", self.dt, "time step")
        # the spec's, with those given here over them (``--integrator-option``)
        self.integrator_options = {**dict(spec.integrator_options or {}), **dict(integrator_options or {})}
        integrators.make_integrator(self.integrator, **self.integrator_options)  # a bad option: refused here
        self.history = check_history(history or spec.history)
        self.t_end = check_time("t_end", problem.t_end if t_end is None else t_end)
        n_steps = step_count(self.t_end, self.dt)  # t_end > 0, dt > 0, dt <= t_end: refused before any run
        self.n = self.param.n_var
        self.lower, self.upper = self.param.lower, self.param.upper
        self.x0 = start_design(spec)
        self.constraints = list(spec.constraints)
        lo = self.lower[0]
        self.discrete_values = (spec.discrete_values[0] if spec.discrete_values[0] is not None else lo,
                                spec.discrete_values[1])
        self.n_forward = 0
        self.n_adjoint = 0
        #: store-all history buffers handed from one evaluation to the next (compiled runs)
        self.history_pool = []
        self._x = None
        self._fwd = None  # (value, GradientResult-in-waiting)
        self._grad = None
        self._g_props = None
        self.scene.validate()
        try:  # the objective's targets, before any run (e.g. an empty target group)
            check_response(spec.objective(), self.scene)
        except InputError as exc:
            raise InputError(f"problem {problem.name!r}, objective: {exc}; check the problem's target "
                             "groups") from None
        self.fingerprint = self._fingerprint()
        self._preflight(n_steps)

    def _preflight(self, n_steps: int) -> None:
        """Before any evaluation: the transient's time and history memory within the bounds, and a
        warning if the impact is outside the Hertz model's validity (``topopt_gran.model.limits``)."""
        system = System(self.scene, self.props(self.x0))
        kind = resolve_history(self.history, system.ndof, n_steps)
        history_bytes = stored_bytes(system.ndof, n_steps) if kind == "store" else 0
        check_run(system.n, n_steps, self.integrator, history_bytes, what=f"problem {self.problem.name!r}",
                  cost_per_particle_step_s=integrators.cost_per_particle_step(self.integrator))
        message = hertz_validity_warning(system)
        if message:
            warnings.warn(f"problem {self.problem.name!r}: {message}", TopoptGranWarning, stacklevel=3)

    def _fingerprint(self) -> str:
        d = {"problem": self.problem.name, "params": {k: repr(v) for k, v in self.problem.params.items()},
             "integrator": self.integrator, "dt": self.dt, "t_end": self.t_end, "n": self.n}
        if self.criterion != "objective":  # (absent for the objective: fingerprints of earlier runs hold)
            d["criterion"] = self.criterion
        if self.integrator_options:  # (absent without: the same)
            d["integrator_options"] = {k: repr(v) for k, v in self.integrator_options.items()}
        digest = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]
        # saved with the state: a refused resume names what differs; the defaults (not hashed) let a
        # run saved before a parameter was added continue at that parameter's default
        defaults = getattr(self.problem, "param_defaults", {})
        self.fingerprint_info = {**d, "defaults": {k: repr(v) for k, v in defaults.items()}}
        return digest

    # --- evaluation ------------------------------------------------------------------
    def props(self, x):
        return self.param.props(x, self.scene.props)

    def _run_with_history(self, x):
        x = self.param.check(x)
        if self._x is not None and np.array_equal(x, self._x):
            return
        self._x, self._grad, self._g_props = x.copy(), None, None
        previous = getattr(self, "_pending", None)
        if previous is not None and previous.hist is not None:
            previous.hist.recycle()  # its buffers go to the next run's history
        self._pending = _forward_with_history(self, x)
        self.n_forward += 1

    def f(self, x) -> float:
        """The criterion at ``x``: the objective (a forward run with history, kept for ``grad``)
        or the scaled plain peak (a forward run)."""
        if self.criterion == "peak":
            return self.evaluate(x, peak=True)["criterion"]
        self._run_with_history(x)
        return self._pending.value * self.spec.objective_scale + self._penalty(self._x)

    def grad(self, x) -> np.ndarray:
        if self.criterion == "peak":
            raise InputError("the plain-peak criterion has no gradient (a maximum over time and beads); "
                             "gradient optimisers need criterion 'objective' (its smooth nested p-norm). "
                             "The discrete search ranks its moves with flip_sensitivity, the objective's")
        self._run_with_history(x)
        if self._grad is None:
            g = self.param.props_grad_to_x(self._x, self._props_gradient()) * self.spec.objective_scale
            if self.spec.penalty is not None:
                g = g + self.spec.penalty.gradient(self._x)
            self._grad = g
        return self._grad.copy()

    def _props_gradient(self) -> dict:
        """``df/d(E, nu, rho, R)`` per particle at the last ``x`` (one adjoint sweep, kept)."""
        if self._g_props is None:
            self._g_props = self._pending.gradient()
            self.n_adjoint += 1
        return self._g_props

    def flip_sensitivity(self, x) -> np.ndarray:
        """Predicted change of ``f`` when design variable ``i`` alone moves to its other discrete
        value, ``(n,)``: ``sum_props df/dprop . (prop(x with x_i flipped) - prop(x))``.

        Always the smooth objective's (with criterion ``"peak"`` it is the stand-in that ranks
        moves; the forward runs then judge them by the peak).
        First order in the particle properties, exact in the interpolation law: at a void
        (``x_i = x_min``) a SIMP law's ``df/dx_i`` is ~``p x_min^(p-1)`` times too small to
        rank "add an intruder here" against "remove one there", while the property change of
        a whole flip is what the move does. The penalty's change is exact. Costs what ``grad``
        costs (and shares its transient and adjoint sweep).
        """
        self._run_with_history(x)
        g_props = self._props_gradient()
        x = self._x
        lo, hi = (np.broadcast_to(np.asarray(v, float), (self.n,)) for v in self.discrete_values)
        other = np.where(np.abs(x - lo) > np.abs(x - hi), lo, hi)
        base = self.props(x)
        out = np.empty(self.n)
        for i in range(self.n):
            xf = x.copy()
            xf[i] = other[i]
            pf = self.props(xf)
            change = sum(float(np.dot(g_props[k], getattr(pf, k) - getattr(base, k))) for k in ("E", "nu", "rho"))
            out[i] = change * self.spec.objective_scale + self._penalty(xf) - self._penalty(x)
        return out

    def _penalty(self, x):
        return self.spec.penalty.value(x) if self.spec.penalty is not None else 0.0

    def evaluate(self, x, t_end: float | None = None, peak: bool = False) -> dict:
        """Forward only (no history): objective, ``criterion`` (= f), and the plain peak if asked
        (always with criterion ``"peak"``)."""
        x = self.param.check(x)
        resp = self.spec.objective()
        forward_only = getattr(resp, "forward_only", None)  # a Response's (a user's observer may have none)
        if forward_only is not None:
            forward_only()  # no sweep follows: the response keeps no per-step values
        obs = [resp]
        peak = peak or self.criterion == "peak"
        pk = self.spec.peak() if (peak and self.spec.peak is not None) else None
        if pk is not None:
            obs.append(pk)
        run = simulate(self.scene, self.t_end if t_end is None else t_end, self.integrator, self.dt,
                       observers=obs, props=self.props(x), energy_drift=False, preflight=False,
                       integrator_options=self.integrator_options)
        self.n_forward += 1
        out = {"objective": resp.value() * self.spec.objective_scale + self._penalty(x),
               "response": resp.value(), "wall_time_s": run.wall_time_s}
        if pk is not None:
            out["peak"] = pk.result()["peak"]
        out["criterion"] = (out["objective"] if self.criterion == "objective" else
                            self.spec.peak_sign * out["peak"] * self.spec.objective_scale + self._penalty(x))
        return out

    #: optional batch evaluator (``topopt_gran.batch.engines.attach_batch``): ``f_many`` delegates to
    #: ``batch.f_many(self, X)``, which runs the designs in parallel and returns ``inf`` for failed ones
    batch = None

    def f_many(self, X) -> np.ndarray:
        if self.batch is not None:
            return self.batch.f_many(self, X)
        return np.array([self.evaluate(x)["criterion"] for x in X])

    def greyness(self, x) -> float:
        return self.param.greyness(x)


def check_criterion(criterion, spec: OptimizationSpec, name: str) -> str:
    """``criterion`` if it is one of :data:`CRITERIA` that ``spec`` can measure, else InputError."""
    if criterion not in CRITERIA:
        raise InputError(f"criterion {criterion!r}: use one of {', '.join(CRITERIA)}")
    if criterion == "peak" and spec.peak is None:
        raise InputError(f"problem {name!r} declares no plain peak (OptimizationSpec.peak); "
                         "use criterion 'objective'")
    return criterion


def _forward_with_history(rp: ReducedProblem, x) -> ForwardWithHistory:
    """A forward run at ``x`` with history, whose adjoint is run on demand (``gradient()``); the
    history's buffers go round the problem's pool; the preflight was the problem's, once."""
    props = rp.props(x)
    return ForwardWithHistory(rp.scene, rp.spec.objective(), rp.t_end, rp.integrator, rp.dt, props, rp.history,
                              pool=rp.history_pool, integrator_options=rp.integrator_options, preflight=False)


__all__ = ["OptimizationSpec", "ReducedProblem", "transient_gradient"]
