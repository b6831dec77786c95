"""CLI sub-command ``collision-model``: the rigid-body collision model's energy fractions.

    topopt-gran collision-model --intruder tc [--bead steel] [--json FILE]
"""
from __future__ import annotations

import json

from topopt_gran.cli.common import add_common
from topopt_gran.errors import InputError
from topopt_gran.io.files import to_jsonable, write_json
from topopt_gran.model.materials import BEAD_RADIUS, INTRUDER_RADIUS


def cmd_collision_model(args):
    from topopt_gran.analysis.collision_model import collision_model  # lazy: the analysis stack, not at --help

    R = BEAD_RADIUS if args.bead_radius is None else args.bead_radius
    r = INTRUDER_RADIUS / BEAD_RADIUS * R if args.intruder_radius is None else args.intruder_radius
    if not (R > 0 and r > 0):
        raise InputError(f"radii must be positive, got bead {R} m, intruder {r} m")
    out = collision_model(args.intruder, args.bead, R, r)
    out["bead_radius"], out["intruder_radius"] = R, r
    if args.json:
        write_json(args.json, out)
    print(json.dumps(to_jsonable(out), indent=2))


def register(subparsers):
    p = subparsers.add_parser(
        "collision-model",
        help="energy fractions (reflected, transmitted, up, adjacent, bottom) of the rigid-body "
             "collision model of a pulse meeting one intruder (MODEL.md section 9)")
    p.add_argument("--intruder", required=True, metavar="MATERIAL", help="intruder material, e.g. tc, steel, brass, ptfe")
    p.add_argument("--bead", default="steel", metavar="MATERIAL", help="lattice bead material (default steel)")
    p.add_argument("--bead-radius", type=float, default=None, help="bead radius in m (default 9.52e-3)")
    p.add_argument("--intruder-radius", type=float, default=None,
                   help="intruder radius in m (default (sqrt 2 - 1) x bead radius)")
    p.add_argument("--json", metavar="FILE", help="also write the result to FILE (default: printed only)")
    add_common(p, allow_large=False, progress=False)
    p.set_defaults(func=cmd_collision_model)
