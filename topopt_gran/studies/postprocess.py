"""What a study reports of a design: its forward runs (peak traces, the design over twice
``t_end``, the benchmarks), the figures of ``result.json``, the picture values."""
from __future__ import annotations

import numpy as np

from topopt_gran.io.render import Legend
from topopt_gran.responses.pnorm import PeakTrace
from topopt_gran.solve.simulate import simulate, step_count


def rounded(rp, x) -> np.ndarray:
    """``x`` rounded to the nearer of the problem's two discrete values (ties low, as the GA)."""
    lo, hi = (np.broadcast_to(np.asarray(v, float), (rp.n,)) for v in rp.discrete_values)
    x = np.asarray(x, float)
    return np.where(np.abs(x - lo) > np.abs(x - hi), hi, lo)


def design_values(rp, x) -> np.ndarray:
    """Grey value in [0, 1] of every particle for the picture and the VTK file
    (:meth:`topopt_gran.design.Parametrisation.particle_values`)."""
    return rp.param.particle_values(x, rp.scene.n)


def design_legend(rp):
    """The picture legend of ``design_values``: the law's phases, the designed particles."""
    designed = np.zeros(rp.scene.n, dtype=bool)
    designed[rp.param.particles[rp.param.particles >= 0]] = True
    fixed = "/".join(dict.fromkeys(str(m) for m in np.asarray(rp.scene.material)[~designed]))
    return Legend(rp.param.law.phases(), designed, fixed_name=f"{fixed or 'bead'}, not designed")


def n_intruders(rp, x) -> int | None:
    """Designed sites holding an intruder (``xi > 1/2``), mirrored sites counted twice."""
    f = rp.param.fields(x)
    if "xi" not in f:
        return None
    return int(np.sum(f["xi"][rp.param.map.designed("xi")] > 0.5))


def peak_trace(rp, x, t_end: float, n_samples: int = 1000, extra_observers=()) -> dict:
    """One forward run of design ``x`` over ``t_end``: the curve whose maximum is the reported plain
    peak (``{"t", "max", "peak"}``: the problem's peak quantity, the largest over its items, per
    sample window), feeding ``extra_observers`` too (e.g. the VTK snapshots)."""
    trace = PeakTrace(rp.spec.peak().quantity, every=max(1, step_count(t_end, rp.dt) // n_samples))
    simulate(rp.scene, t_end, rp.integrator, rp.dt, observers=[trace, *extra_observers], props=rp.props(x),
             energy_drift=False, integrator_options=rp.integrator_options)
    return trace.result()


def evaluate_designs(rp, designs: dict) -> dict:
    """``name -> {"objective", "criterion", "peak", "max_violation"}`` (forward runs only)."""
    out = {}
    for name, x in designs.items():
        e = rp.evaluate(x, peak=True)
        viol = max([c.violation(x) if hasattr(c, "violation") else 0.0 for c in rp.constraints] or [0.0])
        out[name] = {"objective": float(e["objective"]), "criterion": float(e["criterion"]),
                     "peak": float(e.get("peak", np.nan)), "max_violation": float(viol)}
    return out


def over_twice_t_end(rp, x, extra_observers=()) -> dict:
    """The design re-simulated over ``2 t_end`` (a design that only delays the wave shows):
    its peak trace, or ``{"peak": nan}`` for a problem that declares no peak."""
    if rp.spec.peak is None:  # the run still feeds extra_observers (the VTK series)
        resp = rp.spec.objective()
        simulate(rp.scene, 2.0 * rp.t_end, rp.integrator, rp.dt, observers=[resp, *extra_observers],
                 props=rp.props(x), energy_drift=False, integrator_options=rp.integrator_options)
        return {"peak": None, "objective": resp.value() * rp.spec.objective_scale + rp._penalty(x)}
    return peak_trace(rp, x, 2.0 * rp.t_end, extra_observers=extra_observers)


def postprocess(prob, rp, opt, res, seed, cache: dict, extra_observers=()) -> dict:
    """``result.json``'s content: the design's own forward runs (over ``t_end``, and over twice it,
    which also feeds ``extra_observers``), the benchmarks (simulated once per ``cache``), the
    run's counts. The analyses of this post-processing are not counted in ``n_forward``."""
    counts = (res.n_forward, res.n_adjoint)
    x = np.asarray(res.x, float)
    if "bench" not in cache:
        cache["bench"] = evaluate_designs(rp, prob.optimization.benchmarks)
        cache["traces"] = {k: over_twice_t_end(rp, xb) for k, xb in prob.optimization.benchmarks.items()}
        cache["start"] = rp.evaluate(rp.x0, peak=True)
    bench, start = cache["bench"], cache["start"]
    own = rp.evaluate(x, peak=True)
    cache["trace"] = own_2x = over_twice_t_end(rp, x, extra_observers)
    own_r = rp.evaluate(rounded(rp, x), peak=True)
    cons = {c.name: {"value": float(c.value(x)), "lower": float(c.lower), "upper": float(c.upper)}
            for c in rp.constraints}
    spec = prob.optimization

    def peak_of(e):  # a problem that declares no peak has none to report: null, not a number
        return None if spec.peak is None else float(e.get("peak", np.nan))

    return {
        "problem": prob.name, "params": {k: plain(v) for k, v in prob.params.items()},
        "optimizer": opt.name, "options": opt.resume_options(), "seed": res.seed,
        "criterion": rp.criterion, "criterion_value": float(res.objective),
        "integrator": rp.integrator, **({"integrator_options": rp.integrator_options} if rp.integrator_options else {}),
        "dt": rp.dt, "t_end": rp.t_end, "n": rp.n,
        "objective": float(own["objective"]),
        "x": x, "design_variables": rp.param.describe_variables(rp.scene.sites),
        "greyness": float(res.greyness), "constraint_violation": float(res.constraint_violation),
        "constraints": cons, "n_intruders": n_intruders(rp, x),
        "objective_rounded": float(own_r["objective"]), "peak_rounded": peak_of(own_r),
        "n_forward": int(counts[0]), "n_adjoint": int(counts[1]), "n_iter": int(res.n_iter),
        "wall_time_s": float(res.wall_time_s),
        "start": {"objective": float(start["objective"]), "peak": peak_of(start)},
        "benchmarks": {k: v["objective"] for k, v in bench.items()},
        "benchmarks_peak": {k: peak_of(v) for k, v in bench.items()},
        "benchmarks_violation": {k: v["max_violation"] for k, v in bench.items()},
        "peak": peak_of(own), "peak_2x": peak_of(own_2x),
        "peak_unit": None if spec.peak is None else spec.peak_unit,
        "peak_quantity": None if spec.peak is None else spec.peak_label,
        "benchmarks_peak_2x": {k: peak_of(v) for k, v in cache["traces"].items()},
        "beats_benchmarks": bool(all(own["criterion"] < v["criterion"] for v in bench.values()
                                     if v["max_violation"] <= 1e-6)),  # every feasible benchmark
        "status": res.status, "message": res.message,
        "x_best": res.x_best, "objective_best": res.objective_best, "info": dict(res.info),
        "cache": cache,
    }


def plain(v):
    """A parameter value as JSON keeps it: itself if plain, else its repr."""
    return v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)
