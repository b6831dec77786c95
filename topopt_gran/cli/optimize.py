"""``topopt-gran optimize | compare | gradcheck``: their arguments and what they print.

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

The work is library code in :mod:`topopt_gran.studies` (:func:`~topopt_gran.studies.optimize.optimize`,
:func:`~topopt_gran.studies.compare.compare`, :func:`~topopt_gran.studies.gradcheck.gradcheck`
return dictionaries; the study scripts and the tests call them). Each command imports
its study when it runs, not here: ``topopt-gran --help`` stays fast (no solver stack).
"""
from __future__ import annotations

import dataclasses
import json
import sys

from topopt_gran.cli.common import SET_HELP, add_common, add_integrator_option, integrator_option_values, json_or_text
from topopt_gran.errors import InputError
from topopt_gran.io.files import to_jsonable, write_json
from topopt_gran.io.paths import check_output_file
from topopt_gran.model.problem import parse_set
from topopt_gran.optim import optimizer_class, optimizer_names
from topopt_gran.solve.integrators import names as integrator_names
from topopt_gran.studies.defaults import DEFAULT_OPTIMIZER, GRADCHECK_H, GRADCHECK_TOL


def parse_options(items) -> dict:
    """``--option key=value``: values parsed as JSON (numbers, true/false, lists), else kept as text."""
    return parse_set(items, "--option", json_or_text)


def verdict_line(r: dict) -> str:
    """``gradcheck``'s one-line verdict."""
    err = "none" if r["max_rel_error"] is None else f"{r['max_rel_error']:.2e}"
    unresolved = sum(s["rel_error"] is None for s in r["fd_steps"])
    below = f", {unresolved} below the differences' resolution" if unresolved else ""
    return (f"gradcheck {r['problem']}: {r['verdict']}: largest relative error {err} "
            f"over {r['n_checked']} component(s){below} (tolerance {r['tol']:g}, h = {r['h']:g})")


def _common(p, integrator=True):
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


def _option_names(optimizer: str) -> set[str]:
    return {f.name for f in dataclasses.fields(optimizer_class(optimizer).Options)}


def cmd_optimize(args):
    from topopt_gran.studies.optimize import optimize  # lazy: see the module docstring

    opts = _options(args)
    optimizer = args.optimizer  # None: the problem's recommended one (optimize resolves it)
    if args.population is not None and "population" in parse_options(args.option):
        raise InputError("--population and --option population=... both set the population; give one")
    if args.population is not None and optimizer is not None and "population" not in _option_names(optimizer):
        raise InputError("--population is an option of the genetic algorithms (--optimizer bga or screened_bga)")
    r = optimize(args.problem, optimizer, parse_set(args.set), max_iter=args.max_iter, seed=args.seed,
                 out=args.out, resume=args.resume, integrator=args.integrator, options=opts,
                 progress=not args.quiet, overwrite=args.overwrite, scheduler=args.scheduler,
                 workers=args.workers, criterion=args.criterion, x0=args.x0,
                 integrator_options=integrator_option_values(args.integrator_option))
    print(summary_text(r))
    print(f"  written: {', '.join(r['files'].values())}")


def summary_text(r: dict) -> str:
    """The lines ``optimize`` prints: what was minimised, the design's own figures, the benchmarks."""
    from topopt_gran.studies.compare import fmt  # lazy: see the module docstring

    unit = r.get("peak_unit", "")

    def peak(v) -> str:  # nothing for a problem that declares no peak
        return "" if v is None else f", peak {fmt(v)} {unit}"

    lines = [f"{r['problem']} with {r['optimizer']} (minimising the {r['criterion']}): {r['status']}",
             f"  objective {r['objective']:.6g}{peak(r['peak'])}"
             + ("" if r["peak_2x"] is None else f" (over 2 t_end {fmt(r['peak_2x'])} {unit})")
             + f", greyness {r['greyness']:.3f}"
             + (f", {r['n_intruders']} intruders" if r.get("n_intruders") is not None else ""),
             f"  {r['n_forward']} transient + {r['n_adjoint']} adjoint analyses{_screened(r)}, "
             f"{r['wall_time_s']:.1f} s"]
    for k, v in r["benchmarks"].items():
        lines.append(f"  benchmark {k}: objective {v:.6g}{peak(r['benchmarks_peak'][k])}")
    return "\n".join(lines)


def _screened(r: dict) -> str:
    """The screening model's share of a multi-fidelity run (screened_bga), else nothing."""
    info = r.get("info") or {}
    if "screen_analyses" not in info:
        return ""
    return (f" + {info['screen_analyses']} on the screening model (each {info['screen_cost']:.3g} of one): "
            f"{info['equivalent_analyses']:.1f} equivalent")


def cmd_compare(args):
    from topopt_gran.studies.compare import compare  # lazy: see the module docstring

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
    from topopt_gran.studies.gradcheck import gradcheck  # lazy: see the module docstring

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
    budgets = ", ".join(f"{n} {optimizer_class(n).default_max_iter}" for n in optimizer_names())
    max_iter_help = (f"total iteration budget, resumed parts included (default: the optimiser's own: {budgets}; "
                     "NLopt counts evaluations, the GA generations)")
    p = sub.add_parser("optimize", help="optimise a problem's design; writes result.json, history, pictures, VTK")
    _common(p)
    p.add_argument("--optimizer", default=None, choices=optimizer_names(),
                   help=f"optimiser (default: the problem's recommended one, else {DEFAULT_OPTIMIZER}, the "
                        "adjoint-ranked discrete search; the hexagonal problems recommend screened_bga; both "
                        "give 0/1 designs; docs/optimisers.md compares them)")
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
    add_integrator_option(p)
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
