"""``topopt-gran sweep``: one forward run per combination of parameter values, possibly in parallel.

    topopt-gran sweep chain_1d --set v0=0.1,0.2,0.4 --set material=steel,brass \\
        [--integrator newmark] [--scheduler inprocess|processes|local|ADDRESS] [--json FILE] [--out DIR]

Each ``--set key=v1,v2,...`` lists the values of one problem parameter
(converted to the type of its default; for a tuple-valued parameter separate
the values with ``;`` and the components with ``,``). The rows are the
cartesian product, in the order given (the last ``--set`` varies fastest).
Each row runs the problem forward as ``simulate`` does (``run_problem``: the
transient plus the problem's analyses), through
:func:`topopt_gran.batch.map_tasks`, so rows run in parallel on local
processes or a dask cluster. A row whose run raises is kept with
``status: failed`` and its message; the others are unaffected.

Written to ``--out`` (default ``out/sweep``): ``sweep.json`` (``rows``: each
with ``params`` (the swept values), ``status``, ``error``, ``wall_time_s``,
``worker`` and ``outputs``, the problem's outputs), ``sweep.md`` (a table of
the scalar outputs) and ``sweep.png`` (one scalar output, ``--plot`` or the
first the problem reports, against the first swept parameter; one line per
combination of the others). ``--json FILE`` writes the JSON there as well.
"""
from __future__ import annotations

import itertools
import math
import sys
from pathlib import Path

from .errors import InputError

#: run-summary keys left out of the table (the same in every row) and of the default plot choice
_CONSTANT = ("problem", "params", "integrator", "dt", "t_end", "steps")
_RUN_KEYS = ("wall_time_s", "newton_iterations", "energy_drift")


def parse_axes(problem: str, items) -> list[tuple[str, list]]:
    """``--set key=v1,v2`` items -> ``[(key, [values...]), ...]``, values converted to the defaults' types."""
    from .problem import convert_value, load_problem_module, problem_parameters

    params = problem_parameters(load_problem_module(problem))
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
        axes.append((key, [convert_value(key, t, default) for t in texts]))
    if not axes:
        raise InputError("give at least one --set key=v1,v2,... to sweep over")
    return axes


def combinations(axes) -> list[dict]:
    """The cartesian product of the axes' values, as ``key -> value`` dicts."""
    keys = [k for k, _ in axes]
    return [dict(zip(keys, vals)) for vals in itertools.product(*(v for _, v in axes))]


def run_row(problem: str, overrides: dict, integrator: str, dt, t_end) -> dict:
    """One sweep row (runs in a worker): ``run_problem`` outputs, JSON-ready."""
    from .io import to_jsonable
    from .problem import build_problem
    from .run import run_problem

    out = run_problem(build_problem(problem, overrides), integrator=integrator, dt=dt, t_end=t_end)
    return to_jsonable(out)


def sweep(problem: str, axes, integrator: str = "newmark", dt: float | None = None, t_end: float | None = None,
          scheduler: str | None = "inprocess", n_workers: int = 2, retries: int = 1, fixed: dict | None = None,
          before_task=None) -> dict:
    """Run every combination of ``axes`` (``[(key, values)]``); ``fixed``: overrides common to all rows."""
    from .batch import map_tasks

    combos = combinations(axes)
    args = [(problem, {**(fixed or {}), **c}, integrator, dt, t_end) for c in combos]
    res = map_tasks(run_row, args, scheduler=scheduler, retries=retries, n_workers=n_workers,
                    before_task=before_task)
    rows = []
    for i, c in enumerate(combos):
        rows.append({"index": i, "params": c, "status": res.status[i], "error": res.errors[i],
                     "wall_time_s": float(res.wall_time_s[i]), "attempts": res.attempts[i],
                     "worker": res.workers[i], "outputs": res.values[i] if res.status[i] == "ok" else None})
    return {"problem": problem, "swept": [k for k, _ in axes], "fixed": fixed or {}, "integrator": integrator,
            "dt": dt, "t_end": t_end, "executor": res.executor, "n_workers": res.n_workers,
            "total_wall_time_s": res.total_wall_time_s, "n_failed": len(res.failed), "rows": rows}


# ----------------------------------------------------------------------------- table and plot
def _is_scalar(v) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def scalar_outputs(result: dict) -> list[str]:
    """Scalar output keys, in the order the first successful rows report them."""
    keys = []
    for row in result["rows"]:
        for k, v in (row["outputs"] or {}).items():
            if k not in _CONSTANT and k not in keys and _is_scalar(v):
                keys.append(k)
    return keys


def default_plot_key(result: dict) -> str | None:
    keys = scalar_outputs(result)
    numeric = [k for k in keys if any(isinstance((r["outputs"] or {}).get(k), (int, float))
                                      and not isinstance((r["outputs"] or {}).get(k), bool)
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
        o = row["outputs"] or {}
        status = row["status"] if row["status"] == "ok" else f"failed: {row['error']}"
        cells = [_fmt(row["params"][k]) for k in swept] + [_fmt(status)] + [_fmt(o.get(k)) for k in outs]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_sweep(path, result: dict, key: str) -> str:
    """``key`` against the first swept parameter; one line per combination of the other swept values."""
    from .plots import _figure, _save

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
            y = (row["outputs"] or {}).get(key)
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
    """``sweep.json``, ``sweep.md`` and ``sweep.png`` in ``out_dir``; returns the paths written."""
    from .cli import write_json
    from .io import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": str(out / "sweep.json"), "md": str(out / "sweep.md")}
    key = plot_key or default_plot_key(result)
    if plot_key is not None and plot_key not in scalar_outputs(result):
        raise InputError(f"--plot {plot_key!r}: not a scalar output of the rows; scalar outputs: "
                         f"{', '.join(scalar_outputs(result)) or 'none'}")
    result["plot"] = key
    if key is not None:
        files["plot"] = plot_sweep(out / "sweep.png", result, key)
    result["files"] = files
    write_json(files["json"], result)
    if json_file:
        write_json(json_file, result)
        files["json_file"] = json_file
    atomic_write_text(files["md"], markdown_table(result))
    return files


# ----------------------------------------------------------------------------- CLI
def cmd_sweep(args):
    from .problem import parse_set

    axes = parse_axes(args.problem, args.set)
    fixed = parse_set(args.fix)
    clash = set(fixed) & {k for k, _ in axes}
    if clash:
        raise InputError(f"parameter(s) {', '.join(sorted(clash))} both swept (--set) and fixed (--fix)")
    result = sweep(args.problem, axes, integrator=args.integrator, dt=args.dt, t_end=args.t_end,
                   scheduler=args.scheduler, n_workers=args.workers, retries=args.retries, fixed=fixed)
    files = write_outputs(result, args.out, args.plot, args.json)
    print(markdown_table(result))
    if result["n_failed"]:
        print(f"topopt-gran sweep: {result['n_failed']} of {len(result['rows'])} rows failed (see the table)",
              file=sys.stderr)
    print(f"written: {', '.join(files.values())}")


def register(subparsers):
    p = subparsers.add_parser(
        "sweep", help="run a problem forward for every combination of parameter values (in parallel); "
                      "writes JSON rows, a markdown table and a plot")
    p.add_argument("problem", help="a problem name (see `list`) or a path to a problem module")
    p.add_argument("--set", action="append", metavar="KEY=V1,V2,...", required=True,
                   help="a swept parameter and its values (repeatable: the cartesian product is run)")
    p.add_argument("--fix", action="append", metavar="KEY=VALUE", help="a parameter fixed for every row")
    p.add_argument("--integrator", default="newmark", choices=["newmark", "rk4", "verlet"])
    p.add_argument("--dt", type=float, default=None, help="time step in s (default: the integrator's)")
    p.add_argument("--t-end", type=float, default=None, help="end time in s (default: the problem's)")
    p.add_argument("--scheduler", default="inprocess", metavar="inprocess|processes|local|ADDRESS",
                   help="where rows run: this process (default), local processes, a dask LocalCluster "
                        "(local) or the dask scheduler at ADDRESS (tcp://host:port)")
    p.add_argument("--workers", type=int, default=2, help="worker processes for processes/local (default 2)")
    p.add_argument("--retries", type=int, default=1, help="retries of a row whose worker was lost (default 1)")
    p.add_argument("--plot", metavar="KEY", default=None,
                   help="the scalar output to plot (default: the problem's first)")
    p.add_argument("--json", metavar="FILE", help="also write the JSON to FILE")
    p.add_argument("--out", default="out/sweep", help="directory for sweep.json, sweep.md, sweep.png")
    p.set_defaults(func=cmd_sweep)
