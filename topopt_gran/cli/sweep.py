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

Outputs first: every value, flag and output location (``--out``, ``--json``,
``--plot``, ``--scheduler``) is checked before the first row runs; ``sweep.json``
is rewritten (atomically) as each row finishes (``"complete": false`` until the
last), so rows that finished are never lost; ``--out`` is locked for the sweep
(``topopt_gran.io.lock``). If every row failed the command exits with status 1.

The sweep itself is library code: :mod:`topopt_gran.studies.sweep` (the rows) and
:mod:`topopt_gran.studies.sweep_report` (what is written); this module parses and
prints, and imports them when the command runs (``topopt-gran --help`` stays fast).
"""
from __future__ import annotations

import sys

from topopt_gran.cli.common import add_common
from topopt_gran.errors import InputError, RunFailed
from topopt_gran.io.lock import RunLock
from topopt_gran.io.paths import check_output_dir, check_output_file
from topopt_gran.model.problem import parse_set
from topopt_gran.solve.integrators import names as integrator_names


def cmd_sweep(args):
    # lazy: see the module docstring
    from topopt_gran.studies.sweep import RowWriter, check_plot_key, check_sweep_args, parse_axes, sweep
    from topopt_gran.studies.sweep_report import markdown_table, write_outputs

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
