"""A parameter sweep: one forward run of a problem per combination of parameter values, on an engine.

Each axis ``(key, [values ...])`` lists the values of one problem parameter;
the rows are the cartesian product, in the order given (the last axis varies
fastest). Each row runs the problem forward as ``simulate`` does
(:func:`~topopt_gran.studies.forward.run_problem`: the transient plus the
problem's analyses) through :func:`topopt_gran.batch.map_tasks`, so rows run in
parallel on local processes or a dask cluster; a row whose run raises is kept
with ``status: failed`` and its message. :class:`RowWriter` rewrites
``sweep.json`` as each row finishes.
"""
from __future__ import annotations

import itertools
import logging
from pathlib import Path

from tqdm.auto import tqdm

from topopt_gran.batch import check_scheduler, map_tasks
from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.io.files import to_jsonable, write_json
from topopt_gran.model.parameters import check_value, specs_of
from topopt_gran.model.problem import (build_problem, check_overrides, convert_value, load_problem_module,
                                       problem_label, problem_parameters)
from topopt_gran.solve.integrators import names as integrator_names
from topopt_gran.solve.simulate import check_time
from topopt_gran.studies.forward import run_problem

log = logging.getLogger(__name__)


def parse_axes(problem: str, items) -> list[tuple[str, list]]:
    """``--set key=v1,v2`` items -> ``[(key, [values...]), ...]``, each value converted to its default's
    type and checked against the parameter's range (``topopt_gran.model.parameters``) before anything runs."""
    mod = load_problem_module(problem)
    params, specs = problem_parameters(mod), specs_of(mod)
    axes, seen = [], set()
    for item in items or []:
        if "=" not in item:
            raise InputError(f"--set {item!r}: use key=v1,v2,...")
        key, text = (s.strip() for s in item.split("=", 1))
        if key not in params:
            raise InputError(f"problem {problem!r} has no parameter {key!r}; its parameters: "
                             f"{', '.join(f'{k}={v!r}' for k, v in params.items())}")
        if key in seen:
            raise InputError(f"--set {key}=... given twice; list all its values in one --set")
        seen.add(key)
        default = params[key]
        sep = ";" if isinstance(default, (tuple, list)) else ","
        texts = [t.strip() for t in text.split(sep) if t.strip()]
        if not texts:
            raise InputError(f"--set {key}=: give at least one value")
        values = [convert_value(key, t, default) for t in texts]
        for v in values:
            check_value(key, v, default, specs.get(key))
        axes.append((key, values))
    if not axes:
        raise InputError("give at least one --set key=v1,v2,... to sweep over")
    return axes


def combinations(axes) -> list[dict]:
    """The cartesian product of the axes' values, as ``key -> value`` dicts."""
    keys = [k for k, _ in axes]
    return [dict(zip(keys, vals)) for vals in itertools.product(*(v for _, v in axes))]


def run_row(problem: str, overrides: dict, integrator: str, dt, t_end) -> dict:
    """One sweep row (runs in a worker): ``run_problem`` outputs, JSON-ready."""
    out = run_problem(build_problem(problem, overrides), integrator=integrator, dt=dt, t_end=t_end)
    return to_jsonable(out)


def _row(i: int, params: dict, record: dict) -> dict:
    """One row of ``sweep.json`` from a task's final record."""
    ok = record["status"] == "ok"
    return {"index": i, "params": params, "status": record["status"], "error": record["error"],
            "wall_time_s": float(record["wall_time_s"]), "attempts": record["attempt"],
            "worker": record["worker"], "outputs": record["value"] if ok else None}


def check_sweep_args(problem, axes, integrator, dt, t_end, scheduler, n_workers, retries, fixed) -> None:
    """Every argument of :func:`sweep`, before the first row runs (same messages as the CLI)."""
    problem = problem_label(problem)
    if not isinstance(axes, (list, tuple)) or not axes or not all(
            isinstance(a, (list, tuple)) and len(a) == 2 and isinstance(a[1], (list, tuple)) and a[1] for a in axes):
        raise InputError(f"axes={axes!r:.80}: give [(parameter, [values ...]), ...] (--set key=v1,v2,...)")
    check_arg("integrator", integrator, str, Param("time integrator", choices=integrator_names()))
    for name, value, what in (("dt", dt, "time step"), ("t_end", t_end, "time")):
        if value is not None:
            check_time(name, value, what)
    check_arg("--retries", retries, int, Param("retries of a row whose worker was lost", "", 0, 100), sep=" ")
    check_arg("--workers", n_workers, int, Param("worker processes", "", 1, 1024), sep=" ")
    check_scheduler(scheduler)
    mod = load_problem_module(problem)
    check_overrides(problem, mod, fixed, flag="--fix")
    clash = set(fixed or {}) & {k for k, _ in axes}
    if clash:
        raise InputError(f"parameter(s) {', '.join(sorted(clash))} both swept (--set) and fixed (--fix)")


def sweep(problem: str, axes, integrator: str = "newmark", dt: float | None = None, t_end: float | None = None,
          scheduler: str | None = "inprocess", n_workers: int = 2, retries: int = 1, fixed: dict | None = None,
          before_task=None, on_row=None, progress: bool = False) -> dict:
    """Run every combination of ``axes`` (``[(key, values)]``); ``fixed``: overrides common to all rows.

    ``on_row(rows)``: called with the rows so far (``None`` where not finished) each time one finishes.
    ``progress``: a bar over the rows, moved as each finishes.
    """
    check_sweep_args(problem, axes, integrator, dt, t_end, scheduler, n_workers, retries, fixed)
    problem = problem_label(problem)
    combos = combinations(axes)
    args = [(problem, {**(fixed or {}), **c}, integrator, dt, t_end) for c in combos]
    rows: list = [None] * len(combos)
    bar = tqdm(total=len(combos), desc=f"sweep {problem}", unit="row", disable=not progress, leave=False,
               mininterval=0)

    def done(i, record):
        rows[i] = _row(i, combos[i], record)
        bar.update(1)
        log.info("sweep row %d of %d (%s): %s in %.2f s", i + 1, len(combos), combos[i], record["status"],
                 record["wall_time_s"])
        if on_row is not None:
            on_row(rows)

    try:
        res = map_tasks(run_row, args, scheduler=scheduler, retries=retries, n_workers=n_workers,
                        before_task=before_task, on_done=done)
    finally:
        bar.close()
    rows = [_row(i, c, {"status": res.status[i], "error": res.errors[i], "wall_time_s": res.wall_time_s[i],
                        "attempt": res.attempts[i], "worker": res.workers[i], "value": res.values[i]})
            for i, c in enumerate(combos)]
    return {"problem": problem, "swept": [k for k, _ in axes], "fixed": fixed or {}, "integrator": integrator,
            "dt": dt, "t_end": t_end, "executor": res.executor, "n_workers": res.n_workers,
            "total_wall_time_s": res.total_wall_time_s, "n_failed": len(res.failed), "rows": rows,
            "complete": True}


#: keys of the run summary every row reports (``RunResult.summary``)
_SUMMARY_KEYS = ("integrator", "dt", "t_end", "steps", "wall_time_s", "newton_iterations", "energy_drift")


def check_plot_key(problem: str, axes, fixed: dict, plot_key: str | None) -> None:
    """Refuse a ``--plot`` that the problem's analyses do not declare, before the run.

    The problem is built once (nothing is simulated) to read its analyses'
    ``outputs``; if one of them declares none, the key is checked after the run.
    """
    if plot_key is None:
        return
    first = {**(fixed or {}), **combinations(axes)[0]}
    analyses = build_problem(problem, first).analyses
    if any(a.outputs is None for a in analyses):
        return
    known = [*_SUMMARY_KEYS, *(k for a in analyses for k in a.outputs)]
    if plot_key not in known and plot_key.split(".", 1)[0] not in known:  # a nested key: its parent declared
        raise InputError(f"--plot {plot_key!r}: the problem reports no such output; it reports "
                         f"{', '.join(known)}")


class RowWriter:
    """``sweep.json`` rewritten atomically each time a row finishes (``"complete": false`` until the end)."""

    def __init__(self, out_dir, problem: str, axes, fixed: dict, integrator: str):
        self.path = Path(out_dir) / "sweep.json"
        self.head = {"problem": problem, "swept": [k for k, _ in axes], "fixed": fixed or {},
                     "integrator": integrator, "complete": False}

    def __call__(self, rows: list) -> None:
        done = [r for r in rows if r is not None]
        write_json(str(self.path), {**self.head, "n_done": len(done), "n_rows": len(rows),
                                    "n_failed": sum(r["status"] != "ok" for r in done), "rows": done})
