"""``topopt-gran sweep``: one forward run per combination of parameter values, possibly in parallel.

    topopt-gran sweep chain_1d --set v0=0.1,0.2,0.4 --set material=steel,brass \\
        [--integrator newmark] [--scheduler inprocess|processes|local|ADDRESS] [--json FILE] [--out DIR]

Each ``--set key=v1,v2,...`` lists the values of one problem parameter
(converted to the type of its default; for a tuple-valued parameter separate
the values with ``;`` and the components with ``,``). The rows are the
cartesian product, in the order given (the last ``--set`` varies fastest).
Each row runs the problem forward as ``simulate`` does (``run_problem``: the
transient plus the problem's analyses), through
:func:`topopt_gran.batch.engines.map_tasks`, so rows run in parallel on local
processes or a dask cluster. A row whose run raises is kept with
``status: failed`` and its message; the others are unaffected.

Written to ``--out`` (default ``out/sweep``): ``sweep.json`` (``rows``: each
with ``params`` (the swept values), ``status``, ``error``, ``wall_time_s``,
``worker`` and ``outputs``, the problem's outputs), ``sweep.md`` (a table of
the scalar outputs) and ``sweep.png`` (one scalar output, ``--plot`` or the
first the problem reports, against the first swept parameter; one line per
combination of the others). ``--json FILE`` writes the JSON there as well.

Outputs first: every value, flag and output location (``--out``, ``--json``,
``--plot``, ``--scheduler``) is checked before the first row runs; ``sweep.json``
is rewritten (atomically) as each row finishes (``"complete": false`` until the
last), so rows that finished are never lost; ``--out`` is locked for the sweep
(``topopt_gran.io.lock``). If every row failed the command exits with status 1.
"""
from __future__ import annotations

import itertools
import logging
import math
import sys
from pathlib import Path

from topopt_gran.errors import InputError, RunFailed
from topopt_gran.solve.integrators import names as integrator_names

log = logging.getLogger(__name__)

#: run-summary keys left out of the table (the same in every row) and of the default plot choice
_CONSTANT = ("problem", "params", "integrator", "dt", "t_end", "steps")
_RUN_KEYS = ("wall_time_s", "newton_iterations", "energy_drift")


def parse_axes(problem: str, items) -> list[tuple[str, list]]:
    """``--set key=v1,v2`` items -> ``[(key, [values...]), ...]``, each value converted to its default's
    type and checked against the parameter's range (``topopt_gran.model.parameters``) before anything runs."""
    from topopt_gran.model.parameters import check_value, specs_of
    from topopt_gran.model.problem import convert_value, load_problem_module, problem_parameters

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
    from topopt_gran.io.files import to_jsonable
    from topopt_gran.model.problem import build_problem
    from topopt_gran.studies.forward import run_problem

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
    from topopt_gran.batch.engines import check_scheduler
    from topopt_gran.checks import Param, check_arg
    from topopt_gran.model.problem import check_overrides, load_problem_module, problem_label
    from topopt_gran.solve.simulate import check_time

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
    from tqdm.auto import tqdm

    from topopt_gran.batch.engines import map_tasks
    from topopt_gran.model.problem import problem_label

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


# ----------------------------------------------------------------------------- table and plot
def _is_scalar(v) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def flat_outputs(outputs: dict | None, prefix: str = "") -> dict:
    """A row's scalar outputs with nested ones under dotted keys (``partition.transmitted``)."""
    flat = {}
    for k, v in (outputs or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(flat_outputs(v, key + "."))
        elif _is_scalar(v):
            flat[key] = v
    return flat


def output(row: dict, key: str):
    """The value of a (possibly dotted) output key in a row, or None."""
    return flat_outputs(row["outputs"]).get(key)


def scalar_outputs(result: dict) -> list[str]:
    """Scalar output keys (nested ones dotted: ``partition.transmitted``), in the order the first
    successful rows report them."""
    keys = []
    for row in result["rows"]:
        for k in flat_outputs(row["outputs"]):
            if k.split(".", 1)[0] not in _CONSTANT and k not in keys:
                keys.append(k)
    return keys


def default_plot_key(result: dict) -> str | None:
    keys = scalar_outputs(result)
    numeric = [k for k in keys if any(isinstance(output(r, k), (int, float)) and not isinstance(output(r, k), bool)
                                      for r in result["rows"])]
    physics = [k for k in numeric if k not in _RUN_KEYS]
    return (physics or numeric or [None])[0]


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v).replace("|", "\\|")


def markdown_table(result: dict) -> str:
    swept = result["swept"]
    outs = scalar_outputs(result)
    head = swept + ["status"] + outs
    lines = [f"# sweep of `{result['problem']}` ({len(result['rows'])} rows, {result['executor']}, "
             f"{result['total_wall_time_s']:.1f} s)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in result["rows"]:
        o = flat_outputs(row["outputs"])
        status = row["status"] if row["status"] == "ok" else f"failed: {row['error']}"
        cells = [_fmt(row["params"][k]) for k in swept] + [_fmt(status)] + [_fmt(o.get(k)) for k in outs]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_sweep(path, result: dict, key: str) -> str:
    """``key`` against the first swept parameter; one line per combination of the other swept values."""
    from topopt_gran.io.plots import _figure, _save

    swept = result["swept"]
    first, others = swept[0], swept[1:]
    xs_all = []
    for row in result["rows"]:
        if row["params"][first] not in xs_all:
            xs_all.append(row["params"][first])
    numeric_x = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs_all)
    fig, ax = _figure((7, 4))
    groups: dict = {}
    for row in result["rows"]:
        label = ", ".join(f"{k}={row['params'][k]}" for k in others)
        groups.setdefault(label, []).append(row)
    for label, rows in groups.items():
        pts = []
        for row in rows:
            y = output(row, key)
            if isinstance(y, (int, float)) and not isinstance(y, bool) and math.isfinite(y):
                x = row["params"][first]
                pts.append((x if numeric_x else xs_all.index(x), float(y)))
        if pts:
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label or None)
    if not numeric_x:
        ax.set_xticks(range(len(xs_all)), [str(x) for x in xs_all])
    ax.set_xlabel(first)
    ax.set_ylabel(key)
    ax.set_title(f"{result['problem']}: {key} across the sweep")
    if others:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def write_outputs(result: dict, out_dir, plot_key: str | None = None, json_file: str | None = None) -> dict:
    """``sweep.json``, ``sweep.md`` and ``sweep.png`` in ``out_dir``; returns the paths written.

    The JSON goes first: a ``--plot`` that the rows do not report is refused after it is written.
    """
    from topopt_gran.cli.app import write_json
    from topopt_gran.io.files import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": str(out / "sweep.json"), "md": str(out / "sweep.md")}
    if json_file:
        files["json_file"] = str(json_file)
    bad_plot = plot_key is not None and plot_key not in scalar_outputs(result)
    key = None if bad_plot else (plot_key or default_plot_key(result))
    result["plot"] = key
    if key is not None:
        files["plot"] = str(out / "sweep.png")
    result["files"] = files
    write_json(files["json"], result)
    if json_file:
        write_json(json_file, result)
    atomic_write_text(files["md"], markdown_table(result))
    if bad_plot:
        raise InputError(f"--plot {plot_key!r}: not a scalar output of the rows (sweep.json and sweep.md are "
                         f"written); scalar outputs: {', '.join(scalar_outputs(result)) or 'none'}")
    if key is not None:
        plot_sweep(out / "sweep.png", result, key)
    return files


#: keys of the run summary every row reports (``RunResult.summary``)
_SUMMARY_KEYS = ("integrator", "dt", "t_end", "steps", "wall_time_s", "newton_iterations", "energy_drift")


def check_plot_key(problem: str, axes, fixed: dict, plot_key: str | None) -> None:
    """Refuse a ``--plot`` that the problem's analyses do not declare, before the run.

    The problem is built once (nothing is simulated) to read its analyses'
    ``outputs``; if one of them declares none, the key is checked after the run.
    """
    if plot_key is None:
        return
    from topopt_gran.model.problem import build_problem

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
        from topopt_gran.cli.app import write_json

        done = [r for r in rows if r is not None]
        write_json(str(self.path), {**self.head, "n_done": len(done), "n_rows": len(rows),
                                    "n_failed": sum(r["status"] != "ok" for r in done), "rows": done})


# ----------------------------------------------------------------------------- CLI
def cmd_sweep(args):
    from topopt_gran.io.lock import RunLock
    from topopt_gran.model.problem import parse_set
    from topopt_gran.io.paths import check_output_dir, check_output_file

    axes = parse_axes(args.problem, args.set)
    fixed = parse_set(args.fix)
    workers = 2 if args.workers is None else args.workers
    if args.workers is not None and args.scheduler not in ("processes", "local"):
        raise InputError(f"--workers {args.workers} sets how many workers --scheduler processes or local starts; "
                         f"with --scheduler {args.scheduler} it has no effect")
    check_sweep_args(args.problem, axes, args.integrator, args.dt, args.t_end, args.scheduler, workers,
                     args.retries, fixed)
    check_plot_key(args.problem, axes, fixed, args.plot)
    out = check_output_dir(args.out, "--out")
    if args.json:
        check_output_file(args.json, "--json")
    with RunLock(out):
        result = sweep(args.problem, axes, integrator=args.integrator, dt=args.dt, t_end=args.t_end,
                       scheduler=args.scheduler, n_workers=workers, retries=args.retries, fixed=fixed,
                       on_row=RowWriter(out, args.problem, axes, fixed, args.integrator), progress=not args.quiet)
        files = write_outputs(result, out, args.plot, args.json)
    print(markdown_table(result))
    if result["n_failed"] == len(result["rows"]):
        first = next(r["error"] for r in result["rows"])
        raise RunFailed(f"every one of the {len(result['rows'])} rows failed (first: {first}); their errors are "
                        f"in {files['json']}")
    if result["n_failed"]:
        print(f"topopt-gran sweep: {result['n_failed']} of {len(result['rows'])} rows failed (see the table)",
              file=sys.stderr)
    print(f"written: {', '.join(files.values())}")


def register(subparsers):
    from topopt_gran.cli.app import add_common

    p = subparsers.add_parser(
        "sweep", help="run a problem forward for every combination of parameter values (in parallel); "
                      "writes JSON rows, a markdown table and a plot")
    p.add_argument("problem", help="a problem name (see `list`) or a path to a problem module")
    p.add_argument("--set", action="append", metavar="KEY=V1,V2,...", required=True,
                   help="a swept parameter and its values (repeatable: the cartesian product is run)")
    p.add_argument("--fix", action="append", metavar="KEY=VALUE",
                   help="a parameter fixed for every row (repeatable; default: the problem's values)")
    p.add_argument("--integrator", default="newmark", choices=integrator_names(), help="time integrator")
    p.add_argument("--dt", type=float, default=None, help="time step in s (default: the integrator's)")
    p.add_argument("--t-end", type=float, default=None, help="end time in s (default: the problem's)")
    p.add_argument("--scheduler", default="inprocess", metavar="inprocess|processes|local|ADDRESS",
                   help="where rows run: this process (default), local processes, a dask LocalCluster "
                        "(local) or the dask scheduler at ADDRESS (tcp://host:port)")
    p.add_argument("--workers", type=int, default=None, help="worker processes for processes/local (default 2)")
    p.add_argument("--retries", type=int, default=1, help="retries of a row whose worker was lost (default 1)")
    p.add_argument("--plot", metavar="KEY", default=None,
                   help="the scalar output to plot, nested ones dotted, e.g. partition.transmitted "
                        "(default: the problem's first)")
    p.add_argument("--json", metavar="FILE", help="also write the JSON to FILE (default: only in --out)")
    p.add_argument("--out", default="out/sweep", help="directory for sweep.json, sweep.md, sweep.png")
    add_common(p)
    p.set_defaults(func=cmd_sweep)
