"""``topopt-gran optimize | compare | gradcheck``: optimisation from the command line.

``optimize`` runs one optimiser on a problem's reduced problem and writes, in
the run directory ``DIR`` (the optimiser's own ``state.json`` and
``history.csv`` live there too, so ``--resume`` continues in place):

- ``result.json``: objective, x, greyness, analyses, wall time, the benchmark
  designs' objectives, the plain peak of the design and of the design
  re-simulated over twice ``t_end`` (``peak``, ``peak_2x``), the benchmarks'
  plain peaks, status;
- ``design.vtu`` (ParaView), ``design.png`` (targets outlined),
  ``energy.png`` (energy of the target group against time, design vs
  benchmarks), ``convergence.png``.

``compare`` runs several optimisers on the same problem (each in
``DIR/<name>``) and writes ``DIR/compare.md`` and ``DIR/convergence.png``.
``gradcheck`` compares the adjoint gradient with central differences and runs
a Taylor test.

The functions :func:`optimize`, :func:`compare` and :func:`gradcheck` do the
work and return dictionaries; the study script and the tests call them.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.io.files import load_design  # noqa: F401  (re-exported: --x0, gradcheck --x)
from topopt_gran.solve.integrators import names as integrator_names

log = logging.getLogger(__name__)

#: Design variables farther than this from the nearer discrete value count as grey.
DISCRETE_TOL = 0.01


# ----------------------------------------------------------------------------- set-up
def optimization_problem(problem: str, overrides: dict | None = None, integrator: str | None = None):
    """Build a registered problem (or module path) that declares an optimisation."""
    from topopt_gran.model.problem import build_problem, refuse_flag_and_set

    prob = build_problem(problem, overrides or {})
    if prob.optimization is None:
        raise InputError(f"problem {problem!r} declares no optimisation; choose one of the optimisation "
                         "problems (see `topopt-gran list`)")
    refuse_flag_and_set(prob, overrides or {}, {"integrator": ("--integrator", integrator)})
    return prob


def reduced_problem(problem: str, overrides: dict | None = None, integrator: str | None = None,
                    criterion: str | None = None):
    """Build a registered problem (or module path) and its reduced problem."""
    from topopt_gran.reduced.functional import ReducedProblem

    prob = optimization_problem(problem, overrides, integrator)
    return prob, ReducedProblem(prob, integrator=integrator, criterion=criterion)


#: The optimiser ``optimize`` runs when none is named: the adjoint-ranked discrete search,
#: chosen by the measurements of docs/optimisers.md (0/1 designs, the best plain peaks, fewest analyses).
DEFAULT_OPTIMIZER = "discrete"


def run_criterion(prob, opt, criterion: str | None) -> str:
    """What the run minimises: ``criterion`` if given, else the problem's goal quantity
    (``OptimizationSpec.criterion``) for optimisers that judge designs by forward runs, and the
    objective for gradient optimisers (they need ``grad f`` of the ``f`` they minimise)."""
    if criterion is None:
        return "objective" if opt.needs_gradient else prob.optimization.criterion
    if criterion != "objective" and opt.needs_gradient:
        raise InputError(f"--criterion {criterion}: optimiser {opt.name!r} needs the gradient of what it "
                         "minimises, and only the objective has one; use --criterion objective or a "
                         "forward-verified optimiser (discrete, bga, greedy_search, flip_search)")
    return criterion


def _json_or_text(v: str):
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def parse_options(items) -> dict:
    """``--option key=value``: values parsed as JSON (numbers, true/false, lists), else kept as text."""
    from topopt_gran.model.problem import parse_set

    return parse_set(items, "--option", _json_or_text)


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
    from topopt_gran.io.render import Legend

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
    from topopt_gran.responses.pnorm import PeakTrace
    from topopt_gran.solve.simulate import simulate, step_count

    trace = PeakTrace(rp.spec.peak().quantity, every=max(1, step_count(t_end, rp.dt) // n_samples))
    simulate(rp.scene, t_end, rp.integrator, rp.dt, observers=[trace, *extra_observers], props=rp.props(x),
             energy_drift=False)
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


# ----------------------------------------------------------------------------- optimize
def _population_workers(rp, problem: str, scheduler: str | None, workers: int | None):
    """``rp.f_many`` on a batch evaluator while the optimiser runs (docs/parallel.md)."""
    if scheduler in (None, "inprocess"):
        return contextlib.nullcontext()
    from topopt_gran.batch.engines import attach_batch

    return attach_batch(rp, scheduler=scheduler, n_workers=2 if workers is None else workers, name_or_path=problem)


def checked_optimizer(optimizer: str, options: dict | None, seed=None, scheduler=None, workers=None):
    """The optimiser with its options checked, and the flags that have no effect with it refused.

    ``--seed`` for an algorithm that draws no random numbers, ``--scheduler`` for one that
    evaluates one design at a time, ``--workers`` without a scheduler that starts workers:
    each would be accepted and do nothing, so each is an InputError.
    """
    from topopt_gran.batch.engines import check_scheduler
    from topopt_gran.optim import get_optimizer

    if options is not None and not isinstance(options, dict):
        raise InputError(f"options={options!r}: give a dict {{option: value}} (--option key=value)")
    if not isinstance(optimizer, str):
        raise InputError(f"optimizer={optimizer!r}: give an optimiser name (--optimizer)")
    opt = get_optimizer(optimizer, **dict(options or {}))
    if seed is not None and not opt.uses_seed:
        raise InputError(f"--seed {seed}: optimiser {opt.name!r} draws no random numbers, so a seed has no "
                         "effect; drop --seed")
    if scheduler not in (None, "inprocess") and not opt.evaluates_batches:
        raise InputError(f"--scheduler {scheduler}: optimiser {opt.name!r} evaluates one design at a time, so "
                         "there is nothing to spread over workers; drop --scheduler (it serves populations, "
                         "--optimizer bga)")
    if workers is not None:
        check_arg("--workers", workers, int, Param("worker processes", "", 1, 1024), sep=" ")
        if scheduler not in ("processes", "local"):
            raise InputError(f"--workers {workers} sets how many workers --scheduler processes or local starts; "
                             f"with --scheduler {scheduler or 'inprocess'} it has no effect")
    check_scheduler(scheduler)  # an unreachable address is refused now, not at the first population
    return opt


def optimize(problem: str, optimizer: str | None = None, overrides: dict | None = None,
             max_iter: int | None = None, seed: int | None = None, out: str | os.PathLike = "out/optimize",
             resume: bool = False, integrator: str | None = None, options: dict | None = None,
             progress: bool = True, overwrite: bool = False, pictures: bool = True, _cache: dict | None = None,
             scheduler: str | None = None, workers: int | None = None, criterion: str | None = None,
             x0=None) -> dict:
    """Run ``optimizer`` (default :data:`DEFAULT_OPTIMIZER`) on ``problem``, write the run directory,
    return ``result.json``'s content.

    ``criterion``: what the run minimises (:func:`run_criterion`). ``x0``: the start design (an
    array, a ``.npy`` file or a ``result.json``) instead of the problem's. ``_cache``: a dict shared
    between runs on the same problem (``compare``) so that the benchmark designs are simulated once.
    ``scheduler`` (``processes``, ``local`` or a dask address; ``inprocess``/None: no workers)
    evaluates populations and candidate batches (``f_many``: the GA, the discrete searches) on
    ``workers`` workers (default 2); gradient optimisers gain nothing. Every argument is checked and
    the problem built (nothing evaluated) before the run directory is made and locked
    (``topopt_gran.io.lock``); result.json and the pictures are written under the lock.
    """
    from topopt_gran.io.lock import RunLock
    from topopt_gran.optim.state import writable_dir

    opt = checked_optimizer(optimizer or DEFAULT_OPTIMIZER, options, seed, scheduler, workers)
    opt.check_max_iter(max_iter)
    opt.check_seed(seed)
    from topopt_gran.reduced.functional import ReducedProblem

    prob = optimization_problem(problem, overrides, integrator)
    rp = ReducedProblem(prob, integrator=integrator, criterion=run_criterion(prob, opt, criterion))
    if x0 is not None:
        rp.x0 = rp.param.check(load_design(x0, rp.n))
    out = writable_dir(out)
    with RunLock(out):
        return _optimize_locked(problem, prob, rp, opt, max_iter, seed, out, resume, progress, overwrite,
                                pictures, _cache, scheduler, workers)


def _optimize_locked(problem, prob, rp, opt, max_iter, seed, out: Path, resume, progress, overwrite, pictures,
                     _cache, scheduler, workers) -> dict:
    """:func:`optimize` once its arguments are checked and ``out`` is locked."""
    from topopt_gran.optim.state import to_jsonable, write_json_atomic

    with _population_workers(rp, problem, scheduler, workers):
        res = opt.run(rp, max_iter=max_iter, out_dir=out, resume=resume, progress=progress, seed=seed,
                      overwrite=overwrite)
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    snaps = None
    if pictures:
        from topopt_gran.solve.observers import Snapshots
        from topopt_gran.solve.simulate import step_count

        snaps = Snapshots(every=max(1, step_count(2.0 * rp.t_end, rp.dt) // 400))  # ~400 frames for ParaView
    # post-processing takes a few forward runs (seconds to minutes): a bar over its two stages
    bar = tqdm(total=2 if pictures else 1, desc="post-processing: design and benchmark runs", unit="stage",
               disable=not progress, leave=False, mininterval=0)
    log.info("post-processing %s: the design's own forward runs and the benchmarks", out)
    result = postprocess(prob, rp, opt, res, seed, _cache if _cache is not None else {},
                         extra_observers=[snaps] if snaps else [])
    bar.update(1)
    files = {"result": str(out / "result.json"), "history": str(out / "history.csv")}
    if pictures:
        bar.set_description("post-processing: pictures and VTK")
        log.info("writing the pictures and the VTK files of %s", out)
        files.update(write_pictures(out, rp, np.asarray(res.x, float), res.history, result, snaps.result()))
        bar.update(1)
    bar.close()
    del result["cache"]
    result["files"] = files
    result["postprocess_time_s"] = time.perf_counter() - t0
    result = to_jsonable(result)
    write_json_atomic(out / "result.json", result)
    return result


def over_twice_t_end(rp, x, extra_observers=()) -> dict:
    """The design re-simulated over ``2 t_end`` (a design that only delays the wave shows):
    its peak trace, or ``{"peak": nan}`` for a problem that declares no peak."""
    if rp.spec.peak is None:  # the run still feeds extra_observers (the VTK series)
        from topopt_gran.solve.simulate import simulate

        resp = rp.spec.objective()
        simulate(rp.scene, 2.0 * rp.t_end, rp.integrator, rp.dt, observers=[resp, *extra_observers],
                 props=rp.props(x), energy_drift=False)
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
        "problem": prob.name, "params": {k: _plain(v) for k, v in prob.params.items()},
        "optimizer": opt.name, "options": opt.resume_options(), "seed": res.seed,
        "criterion": rp.criterion, "criterion_value": float(res.objective),
        "integrator": rp.integrator, "dt": rp.dt, "t_end": rp.t_end, "n": rp.n,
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


def _plain(v):
    return v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)


def write_pictures(out: Path, rp, x, history, result: dict, frames: dict) -> dict:
    """``design.vtu``, ``series/*.pvd`` (the design's transient over ``2 t_end`` for ParaView),
    ``design.png``, ``energy.png`` (the peak quantity against time over ``2 t_end``, design and
    benchmarks, ``t_end`` marked), ``convergence.png``; returns their paths."""
    import warnings

    from topopt_gran.io.render import render_design
    from topopt_gran.io.vtk import write_design, write_series
    from topopt_gran.io.plots import plot_convergence, plot_peak_traces

    sc = rp.scene.with_props(rp.props(x))
    dv = design_values(rp, x)
    targets = ["targets"] if "targets" in rp.scene.groups else []
    files = {"vtu": write_design(out / "design.vtu", sc, design=dv, targets=targets)}
    if sc.dim == 2:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "pyvista cannot render off-screen": matplotlib is fine
            files["png"] = render_design(out / "design.png", sc, design_values=dv, targets=targets,
                                         legend=design_legend(rp))
    else:  # the picture would flatten the scene: say so, and write everything else
        from topopt_gran.errors import TopoptGranWarning

        warnings.warn(f"design.png is not drawn for a {sc.dim}-D scene (a top view would hide beads behind "
                      "each other); open design.vtu in ParaView", TopoptGranWarning, stacklevel=2)
    files["series"] = write_series(out / "series", sc, frames["t"], frames["u"], frames["v"], frames["energy"],
                                   frames["contact_force"], design=dv, targets=targets)
    cache = result["cache"]
    if rp.spec.peak is not None:
        files["energy"] = plot_peak_traces(
            out / "energy.png", cache["trace"], cache["traces"], t_end=rp.t_end,
            ylabel=f"{rp.spec.peak_label} ({rp.spec.peak_unit})",
            title=f"{rp.problem.name}: design ({result['optimizer']}) vs benchmarks")
    bench = {k + (" (infeasible)" if v["max_violation"] > 1e-6 else ""): v["criterion"]
             for k, v in cache["bench"].items()}
    ylabel = "f = plain peak x objective scale" if rp.criterion == "peak" else "f = objective"
    files["convergence"] = plot_convergence(out / "convergence.png", history, benchmarks=bench, logy=True,
                                            ylabel=ylabel, title=f"{rp.problem.name}: {result['optimizer']}, "
                                                                 f"minimising the {rp.criterion}")
    return files


# ----------------------------------------------------------------------------- compare
def compare(problem: str, optimizers, overrides: dict | None = None, max_iter: int | None = None,
            seed: int | None = 0, out: str | os.PathLike = "out/compare", integrator: str | None = None,
            options: dict | None = None, progress: bool = True, resume: bool = False,
            overwrite: bool = False, pictures: bool = False) -> dict:
    """Run each optimiser on the same problem (``DIR/<name>``); write ``compare.md`` and ``convergence.png``.

    ``options``: ``{optimiser name: {option: value}}``. ``seed`` goes to the optimisers that
    draw random numbers. Every optimiser and its options are checked before the first runs.
    """
    from topopt_gran.io.lock import RunLock
    from topopt_gran.io.plots import plot_convergence
    from topopt_gran.io.paths import check_output_dir

    if isinstance(optimizers, str):
        optimizers = [optimizers]
    if not isinstance(optimizers, (list, tuple)) or not all(isinstance(n, str) for n in optimizers):
        raise InputError(f"optimizers={optimizers!r}: give a list of optimiser names, e.g. ['ipopt', 'mma', 'bga']")
    optimizers = list(optimizers)
    if not optimizers or len(set(optimizers)) != len(optimizers):
        raise InputError(f"--optimizers {','.join(map(str, optimizers))}: give each optimiser once, e.g. ipopt,mma,bga")
    extra = sorted(set(options or {}) - set(optimizers))
    if extra:
        raise InputError(f"options for {', '.join(extra)}, which is not among --optimizers "
                         f"{','.join(optimizers)}: they would have no effect")
    seeds = {name: seed if checked_optimizer(name, (options or {}).get(name)).uses_seed else None
             for name in optimizers}
    out = Path(check_output_dir(out, "--out"))
    with RunLock(out):
        return _compare_locked(problem, optimizers, overrides, max_iter, seeds, out, integrator, options, progress,
                               resume, overwrite, pictures, plot_convergence)


def _compare_locked(problem, optimizers, overrides, max_iter, seeds, out, integrator, options, progress, resume,
                    overwrite, pictures, plot_convergence) -> dict:
    results, cache = {}, {}
    for name in optimizers:
        results[name] = optimize(problem, name, overrides, max_iter=max_iter, seed=seeds[name], out=out / name,
                                 resume=resume, integrator=integrator, options=(options or {}).get(name),
                                 progress=progress, overwrite=overwrite, pictures=pictures, _cache=cache)
    histories = {}
    for name in optimizers:
        from topopt_gran.optim.state import load_state

        histories[name] = load_state(out / name)["history"]
    first = next(iter(results.values()))
    plot_convergence(out / "convergence.png", histories, benchmarks=first["benchmarks"], best_so_far=True,
                     title=f"{first['problem']}: optimisers compared")
    text = compare_markdown(results)
    (out / "compare.md").write_text(text)
    return {"results": results, "markdown": text, "files": {"md": str(out / "compare.md"),
                                                            "convergence": str(out / "convergence.png")}}


def compare_markdown(results: dict) -> str:
    """The side-by-side table of a comparison (one row per method, then the benchmarks)."""
    first = next(iter(results.values()))
    unit = f" ({first['peak_unit']})" if first.get("peak_unit") else ""
    params = ", ".join(f"{k}={v}" for k, v in first["params"].items())
    lines = [f"# {first['problem']}: optimisers compared", "",
             f"Problem parameters: {params}; integrator {first['integrator']}, dt = {first['dt']:g} s, "
             f"t_end = {first['t_end']:g} s, {first['n']} design variables.", "",
             "Fitness = objective of the returned design (minimised). Transient / adjoint analyses and wall "
             "time are those of the optimisation run (benchmarks and post-processing not counted). "
             "`rounded` = objective of the design rounded to 0/1 (the GA's designs already are).", "",
             f"| method | fitness | rounded | greyness | peak{unit} | peak (2 t_end){unit} | transient analyses | "
             "adjoint analyses | wall time (s) | iterations | status |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['objective']:.6g} | {r['objective_rounded']:.6g} | {r['greyness']:.3f} | "
                     f"{_fmt(r['peak'])} | {_fmt(r['peak_2x'])} | {r['n_forward']} | {r['n_adjoint']} | "
                     f"{r['wall_time_s']:.1f} | {r['n_iter']} | {r['status']} |")
    lines += ["", "Benchmark designs (same objective):", "", f"| design | fitness | peak{unit} | peak (2 t_end){unit} |",
              "|---|---|---|---|"]
    for k, v in first["benchmarks"].items():
        lines.append(f"| {k} | {v:.6g} | {_fmt(first['benchmarks_peak'][k])} | "
                     f"{_fmt(first['benchmarks_peak_2x'].get(k))} |")
    lines.append(f"| start design | {first['start']['objective']:.6g} | {_fmt(first['start']['peak'])} | |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- gradcheck
#: ``gradcheck``'s defaults: the finite-difference step and the relative error it calls a PASS. Central
#: differences of these objectives at h = 1e-5 carry ~2e-5 of truncation error (it falls as h^2:
#: 1.6e-7 at 1e-6, hex_min_end k = 3), so the default step is 1e-6 and the tolerance 1e-5.
GRADCHECK_H = 1e-6
GRADCHECK_TOL = 1e-5


def fd_derivative(f, x, i: int, h: float, lower, upper):
    """``(scheme, df/dx_i)`` by second-order finite differences of ``f`` that stay in the bounds:
    central ``(f(x+h) - f(x-h)) / 2h`` inside, one-sided ``(-3 f(x) + 4 f(x+h) - f(x+2h)) / 2h``
    (or its mirror) at a bound; ``(None, nan)`` if not even ``2h`` fits between the bounds."""
    def at(step):
        xs = x.copy()
        xs[i] += step
        return f(xs)

    if x[i] - h >= lower[i] and x[i] + h <= upper[i]:
        return "central", (at(h) - at(-h)) / (2 * h)
    if x[i] + 2 * h <= upper[i]:
        return "forward", (-3 * f(x) + 4 * at(h) - at(2 * h)) / (2 * h)
    if x[i] - 2 * h >= lower[i]:
        return "backward", (3 * f(x) - 4 * at(-h) + at(-2 * h)) / (2 * h)
    return None, float("nan")


def gradcheck(problem: str, overrides: dict | None = None, integrator: str | None = None, n_check: int = 3,
              h: float = GRADCHECK_H, taylor_eps: float = 1e-2, taylor_halvings: int = 4, seed: int = 0,
              x=None, tol: float = GRADCHECK_TOL, progress: bool = False) -> dict:
    """Adjoint gradient vs finite differences on the ``n_check`` largest-|g| components, a verdict,
    and a Taylor test.

    ``x``: the design checked (an array, a ``.npy`` file or a ``result.json``; default the
    problem's start). FD (:func:`fd_derivative`): central where ``x_i +- h`` stays in the bounds,
    second-order one-sided at a bound (a 0/1 design is checked, not skipped). Relative error
    ``|g - fd| / max(|g|, |fd|)``; ``verdict`` is ``PASS`` if every checked component is within
    ``tol``, ``FAIL`` if one is not, ``INCONCLUSIVE`` (with a warning) if the gradient and the
    differences are zero at every checked component, which shows nothing (e.g. the wave does not
    reach the targets by ``t_end``). A check that can check no component is refused. Taylor test
    along a random direction ``d`` (scaled to stay in the bounds):
    ``r(eps) = |f(x + eps d) - f(x) - eps g.d|`` for ``eps = taylor_eps / 2^k``,
    ``k = 0..taylor_halvings``; the rates ``log2(r(eps) / r(eps/2))`` are ~2 where ``f`` is smooth
    (contacts opening and closing make it only C^1: see tests/test_adjoint.py).
    """
    import warnings

    from topopt_gran.errors import TopoptGranWarning

    for label, value, kind, spec in (
            ("n_check", n_check, int, Param("gradient components checked (--n-check)", "", 1, 100_000)),
            ("h", h, float, Param("finite-difference step in design units (--h)", "", 0.0, 0.1, low_open=True)),
            ("tol", tol, float, Param("largest relative error that passes (--tol)", "", 0.0, 1.0, low_open=True)),
            ("taylor_eps", taylor_eps, float, Param("first Taylor step", "", 0.0, 1.0, low_open=True)),
            ("taylor_halvings", taylor_halvings, int, Param("Taylor step halvings", "", 1, 40)),
            ("seed", seed, int, Param("seed of the Taylor direction", "", 0, None))):
        check_arg(label, value, kind, spec)
    prob, rp = reduced_problem(problem, overrides, integrator)
    x = rp.x0.copy() if x is None else rp.param.check(load_design(x, rp.n, "--x"))
    t0 = time.perf_counter()
    f0 = rp.f(x)
    t_fwd = time.perf_counter() - t0
    t0 = time.perf_counter()
    g = rp.grad(x)
    t_adj = time.perf_counter() - t0
    t0 = time.perf_counter()
    from tqdm.auto import tqdm

    bar = tqdm(total=n_check + taylor_halvings + 1, desc="gradcheck: finite differences, Taylor test",
               unit="check", disable=not progress, leave=False, mininterval=0)
    objective = lambda xs: rp.evaluate(xs)["objective"]  # noqa: E731  (forward only, no history)
    steps = []
    for i in np.argsort(-np.abs(g)):
        if len(steps) >= n_check:
            break
        scheme, fd = fd_derivative(objective, x, int(i), h, rp.lower, rp.upper)
        if scheme is None:
            continue
        den = max(abs(g[i]), abs(fd))
        steps.append({"index": int(i), "x": float(x[i]), "scheme": scheme, "adjoint": float(g[i]),
                      "fd": float(fd), "rel_error": float(abs(g[i] - fd) / den) if den > 0 else 0.0})
        log.info("gradcheck: x[%d] = %g: adjoint %.10g, %s difference %.10g, relative error %.2e", i, x[i],
                 g[i], scheme, fd, steps[-1]["rel_error"])
        bar.update(1)
    if not steps:
        raise InputError(f"gradcheck checked no component: no design variable has room for a step of 2 h = "
                         f"{2 * h:g} between its bounds; use a smaller --h")
    t_fd = time.perf_counter() - t0
    max_err = max(s["rel_error"] for s in steps)
    run_warnings = []
    if all(s["adjoint"] == 0.0 and s["fd"] == 0.0 for s in steps):
        verdict = "INCONCLUSIVE"
        run_warnings.append(f"gradcheck: the gradient and the finite differences are zero at all {len(steps)} "
                            "checked components, which checks nothing (does the wave reach the targets by "
                            "t_end?); check another design (--x) or a longer t_end")
        warnings.warn(run_warnings[-1], TopoptGranWarning, stacklevel=2)
    else:
        verdict = "PASS" if max_err <= tol else "FAIL"
    rng = np.random.default_rng(seed)
    d = rng.standard_normal(rp.n)
    room = np.where(d > 0, rp.upper - x, x - rp.lower)
    scale = min(1.0, float(np.min(room / (np.abs(d) * taylor_eps + 1e-300))))
    d *= scale
    gd = float(g @ d)
    eps_list = [taylor_eps / 2**k for k in range(taylor_halvings + 1)]
    rem = []
    bar.total = len(steps) + len(eps_list)
    for eps in eps_list:
        rem.append(abs(objective(np.clip(x + eps * d, rp.lower, rp.upper)) - f0 - eps * gd))
        bar.update(1)
    bar.close()
    rates = [float(np.log2(a / b)) if a > 0 and b > 0 else None for a, b in zip(rem[:-1], rem[1:])]
    out = {"problem": prob.name, "params": {k: _plain(v) for k, v in prob.params.items()},
           "integrator": rp.integrator, "dt": rp.dt, "n": rp.n, "f": float(f0), "h": h, "tol": tol,
           "verdict": verdict, "max_rel_error": max_err, "n_checked": len(steps), "fd_steps": steps,
           "taylor": {"eps": eps_list, "remainder": [float(r) for r in rem], "g_dot_d": gd},
           "rates": rates, "timings": {"forward": t_fwd, "adjoint": t_adj, "fd": t_fd}}
    if run_warnings:
        out["warnings"] = run_warnings
    return out


def verdict_line(r: dict) -> str:
    """``gradcheck``'s one-line verdict."""
    return (f"gradcheck {r['problem']}: {r['verdict']}: largest relative error {r['max_rel_error']:.2e} "
            f"over {r['n_checked']} component(s) (tolerance {r['tol']:g}, h = {r['h']:g})")


# ----------------------------------------------------------------------------- CLI
def _common(p, integrator=True):
    from topopt_gran.cli.app import SET_HELP

    p.add_argument("problem", help="an optimisation problem (see `list`) or a path to a problem module")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=SET_HELP)
    if integrator:
        p.add_argument("--integrator", default=None, choices=integrator_names(),
                       help="time integrator (default: the problem's)")


def _options(args) -> dict:
    opts = parse_options(args.option)
    if getattr(args, "population", None) is not None:
        opts["population"] = args.population
    return opts


def cmd_optimize(args):
    from topopt_gran.model.problem import parse_set

    opts = _options(args)
    optimizer = args.optimizer or DEFAULT_OPTIMIZER
    if args.population is not None and "population" in parse_options(args.option):
        raise InputError("--population and --option population=... both set the population; give one")
    if "population" in opts and optimizer != "bga":
        raise InputError("--population is an option of the genetic algorithm (--optimizer bga)")
    r = optimize(args.problem, optimizer, parse_set(args.set), max_iter=args.max_iter, seed=args.seed,
                 out=args.out, resume=args.resume, integrator=args.integrator, options=opts,
                 progress=not args.quiet, overwrite=args.overwrite, scheduler=args.scheduler,
                 workers=args.workers, criterion=args.criterion, x0=args.x0)
    print(summary_text(r))
    print(f"  written: {', '.join(r['files'].values())}")


def summary_text(r: dict) -> str:
    """The lines ``optimize`` prints: what was minimised, the design's own figures, the benchmarks."""
    unit = r.get("peak_unit", "")

    def peak(v) -> str:  # nothing for a problem that declares no peak
        return "" if v is None else f", peak {_fmt(v)} {unit}"

    lines = [f"{r['problem']} with {r['optimizer']} (minimising the {r['criterion']}): {r['status']}",
             f"  objective {r['objective']:.6g}{peak(r['peak'])}"
             + ("" if r["peak_2x"] is None else f" (over 2 t_end {_fmt(r['peak_2x'])} {unit})")
             + f", greyness {r['greyness']:.3f}"
             + (f", {r['n_intruders']} intruders" if r.get("n_intruders") is not None else ""),
             f"  {r['n_forward']} transient + {r['n_adjoint']} adjoint analyses, {r['wall_time_s']:.1f} s"]
    for k, v in r["benchmarks"].items():
        lines.append(f"  benchmark {k}: objective {v:.6g}{peak(r['benchmarks_peak'][k])}")
    return "\n".join(lines)


def _fmt(v) -> str:
    """A number as ``%.4g``; a value the run could not measure (no peak declared) as n/a."""
    return f"{v:.4g}" if isinstance(v, (int, float)) and np.isfinite(v) else "n/a"


def cmd_compare(args):
    from topopt_gran.model.problem import parse_set

    names = [s.strip() for s in args.optimizers.split(",") if s.strip()]
    if not names:
        raise InputError("--optimizers: give a comma-separated list, e.g. ipopt,mma,bga")
    options = {}
    if args.population is not None:
        if "bga" not in names:
            raise InputError(f"--population {args.population} sets the genetic algorithm's population, but "
                             f"--optimizers {args.optimizers} has no bga: it would have no effect")
        options["bga"] = {"population": args.population}
    c = compare(args.problem, names, parse_set(args.set), max_iter=args.max_iter, seed=args.seed, out=args.out,
                integrator=args.integrator, options=options, progress=not args.quiet, resume=args.resume,
                overwrite=args.overwrite)
    print(c["markdown"])
    print(f"written: {c['files']['md']}, {c['files']['convergence']}")


def cmd_gradcheck(args):
    from topopt_gran.cli.app import write_json
    from topopt_gran.io.files import to_jsonable
    from topopt_gran.model.problem import parse_set
    from topopt_gran.io.paths import check_output_file

    if args.json:
        check_output_file(args.json, "--json")  # before the analyses, not after
    r = gradcheck(args.problem, parse_set(args.set), integrator=args.integrator, n_check=args.n_check,
                  h=args.h, tol=args.tol, x=args.x, progress=not args.quiet)  # checked before the build
    keys = ("problem", "verdict", "max_rel_error", "tol", "fd_steps", "rates", "timings", "warnings")
    print(json.dumps(to_jsonable({k: r[k] for k in keys if k in r}), indent=2))  # strict JSON
    if args.json:
        write_json(args.json, r)
    print(verdict_line(r), file=sys.stderr)
    return 0 if r["verdict"] == "PASS" else 1


def register(sub):
    from topopt_gran.cli.app import add_common
    from topopt_gran.optim import optimizer_class, optimizer_names

    budgets = ", ".join(f"{n} {optimizer_class(n).default_max_iter}" for n in optimizer_names())
    max_iter_help = (f"total iteration budget, resumed parts included (default: the optimiser's own: {budgets}; "
                     "NLopt counts evaluations, the GA generations)")
    p = sub.add_parser("optimize", help="optimise a problem's design; writes result.json, history, pictures, VTK")
    _common(p)
    p.add_argument("--optimizer", default=None, choices=optimizer_names(),
                   help=f"optimiser (default {DEFAULT_OPTIMIZER}: the adjoint-ranked discrete search, "
                        "a 0/1 design; docs/optimisers.md compares them)")
    p.add_argument("--criterion", default=None, choices=["objective", "peak"],
                   help="what the run minimises (default: the problem's goal quantity for the discrete "
                        "search, the GA and the baseline searches; the objective for gradient optimisers)")
    p.add_argument("--max-iter", type=int, default=None, help=max_iter_help)
    p.add_argument("--seed", type=int, default=None,
                   help="random seed of the optimisers that draw random numbers (bga) (default: drawn, and "
                        "recorded in result.json, so the run can be repeated)")
    p.add_argument("--out", default="out/optimize", help="run directory (default out/optimize)")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--overwrite", action="store_true", help="start again in an --out that holds a run")
    p.add_argument("--population", type=int, default=None, help="GA population (default 50)")
    p.add_argument("--x0", metavar="FILE", default=None,
                   help="start design: a result.json (its x) or a .npy file (default: the problem's start)")
    p.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="an optimiser option (repeatable; default: the optimiser's, docs/optimisers.md)")
    p.add_argument("--scheduler", default="inprocess", metavar="inprocess|processes|local|ADDRESS",
                   help="where the GA's populations are evaluated: here (default), worker processes, a local "
                        "dask cluster, or the dask scheduler at ADDRESS")
    p.add_argument("--workers", type=int, default=None, help="workers for processes/local (default 2)")
    add_common(p)
    p.set_defaults(func=cmd_optimize)

    p = sub.add_parser("compare", help="run several optimisers on one problem; writes compare.md and a plot")
    _common(p)
    p.add_argument("--optimizers", default="discrete,ipopt,bga",
                   help="comma-separated (default discrete,ipopt,bga)")
    p.add_argument("--max-iter", type=int, default=None, help=max_iter_help)
    p.add_argument("--seed", type=int, default=0, help="random seed of the optimisers that draw random numbers")
    p.add_argument("--population", type=int, default=None, help="GA population (default 50)")
    p.add_argument("--out", default="out/compare", help="directory; each optimiser's run in DIR/<name>")
    p.add_argument("--resume", action="store_true", help="continue the runs saved in --out")
    p.add_argument("--overwrite", action="store_true", help="start again in an --out that holds runs")
    add_common(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("gradcheck", help="adjoint gradient vs finite differences (PASS/FAIL), plus a Taylor test")
    _common(p)
    p.add_argument("--n-check", type=int, default=3, metavar="K",
                   help="check the K largest-|g| components (default 3)")
    p.add_argument("--h", type=float, default=GRADCHECK_H,
                   help=f"finite-difference step in design units (default {GRADCHECK_H:g}; one-sided at a bound)")
    p.add_argument("--tol", type=float, default=GRADCHECK_TOL,
                   help=f"largest relative error that passes (default {GRADCHECK_TOL:g}); exit status 1 otherwise")
    p.add_argument("--x", metavar="FILE", default=None,
                   help="the design to check: a result.json (its x) or a .npy file (default: the problem's start)")
    p.add_argument("--json", metavar="FILE", help="write the full report to FILE (default: the summary is printed)")
    add_common(p)
    p.set_defaults(func=cmd_gradcheck)
