"""Command-line interface: ``topopt-gran list | simulate | ...``.

Errors meant for the user (``TopoptGranError``) are printed as one message
with a non-zero exit, never as a traceback (``TOPOPT_GRAN_DEBUG=1`` prints the
traceback too, e.g. to debug a problem module).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import traceback

from .errors import InputError, TopoptGranError
from .io import to_jsonable


def write_json(path: str, data: dict) -> None:
    from .io import atomic_write_text

    atomic_write_text(path, json.dumps(to_jsonable(data), indent=2))


def cmd_list(args):
    from .problem import known_problems, load_problem_module, problem_parameters

    for name in sorted(known_problems()):
        mod = load_problem_module(name)
        doc = (mod.__doc__ or "").strip().splitlines()[0] if mod.__doc__ else ""
        print(f"{name}: {doc}")
        for k, v in problem_parameters(mod).items():
            print(f"    {k} = {v!r}")


def cmd_simulate(args):
    from .problem import build_problem, parse_set
    from .run import run_problem
    from .validation import check_output_dir, check_output_file

    overrides = parse_set(args.set)
    # outputs are checked before the run, not found unwritable after it
    if args.json:
        check_output_file(args.json, "--json")
    if args.vtk:
        check_output_dir(args.vtk, "--vtk")
    if args.vtk_every < 1:
        raise InputError(f"--vtk-every {args.vtk_every}: give a positive number of steps")
    prob = build_problem(args.problem, overrides)
    out = run_problem(prob, integrator=args.integrator, dt=args.dt, t_end=args.t_end,
                      progress=not args.quiet, vtk_dir=args.vtk, vtk_every=args.vtk_every)
    text = json.dumps(to_jsonable(out), indent=2)
    if args.json:
        write_json(args.json, out)
    print(text)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="topopt-gran", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("list", help="the problems and their parameters with defaults")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("simulate", help="run a problem's transient and print its outputs")
    p.add_argument("problem", help="a problem name (see `list`) or a path to a problem module")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a problem parameter")
    p.add_argument("--integrator", default="newmark", choices=["newmark", "rk4", "verlet"])
    p.add_argument("--dt", type=float, default=None, help="time step in s (default: the integrator's)")
    p.add_argument("--t-end", type=float, default=None, help="end time in s (default: the problem's)")
    p.add_argument("--json", metavar="FILE", help="also write the outputs to FILE")
    p.add_argument("--vtk", metavar="DIR", help="write a ParaView time series to DIR")
    p.add_argument("--vtk-every", type=int, default=10, help="write every k-th step to the series")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    for register in _extra_commands():
        register(sub)
    return ap


def _extra_commands():
    """Sub-commands contributed by other modules (each adds its parser)."""
    from . import cli_commands

    return cli_commands.REGISTERED


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except TopoptGranError as exc:
        if os.environ.get("TOPOPT_GRAN_DEBUG"):
            traceback.print_exc()
        print(f"topopt-gran: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        hint = ""
        if args.command in ("optimize", "compare") and getattr(args, "out", None):
            hint = f"; {args.out} holds the last completed iteration: continue with --resume"
        print(f"topopt-gran: interrupted{hint}", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
