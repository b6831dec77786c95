"""0/1 designs: the recommended optimisers against the baselines a reviewer would try first.

For each problem it runs (or, with the run directories of an earlier run, reloads: each run
resumes from its saved state, so a finished run costs nothing but its post-processing):

- ``discrete``: the adjoint-ranked discrete search (``topopt-gran optimize PROBLEM`` with no
  ``--optimizer`` on the square packings, docs/optimisers.md);
- on the hexagonal problems ``screened_bga`` (their recommended optimiser, so ``topopt-gran
  optimize PROBLEM --seed 0``: the GA on the transient at a 4x larger time step, verified on the
  problem), with its default 40 generations and with 15 (within a tenth of the GA's analyses
  counted one by one);
- ``greedy_search`` (square packings with ``n_max``) or ``flip_search`` (material problems);
- ``bga``, the breeder GA at the thesis budget (population 50; 200 generations, 9,850 distinct
  designs, on the hexagonal problems; 102 generations, 5,048 designs, on the square packings);
- for ``dispersion``: the discrete search from four more starts, random 0/1 designs with
  exactly ``n_max`` intruders (seeds 1-4), for the spread over starts.

and prints, per problem, one row per method: the 0/1 design's plain peak (J), its objective,
the transient and adjoint analyses, the wall time, and the command that reproduces the row,
then the goals of issue 14 with the measured values. Every run is seeded (seed 0; the random
starts seeds 1-4). Wall times depend on the machine's load; the analysis counts do not.

    .venv/bin/python benchmarks/discrete_study.py                 # everything (hours: the GA runs)
    .venv/bin/python benchmarks/discrete_study.py --problems hex_min_end --skip bga
    .venv/bin/python benchmarks/discrete_study.py --json out/study/discrete_study.json

The GA runs dominate the time (9,850 transients of ~0.2 s each per problem); give
``--scheduler processes --workers 2`` to run the GA's generations on two cores.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from topopt_gran.studies.optimize import optimize
from topopt_gran.studies.prepare import reduced_problem
from topopt_gran.io.files import to_jsonable

PROBLEMS = {
    "dispersion": {"n_max": 20},
    "deflection": {"n_max": 20},
    "hex_min_end": {},
    "hex_min_center": {},
    "hex_max_sides": {},
}
#: run directories shared with benchmarks/optimisation_study.py (OUT/<page>/<variant>/<method>)
VARIANT = {"dispersion": "n_max_20_srv", "deflection": "n_max_20_srv", "hex_min_end": "default",
           "hex_min_center": "default", "hex_max_sides": "default"}
BASELINE = {"dispersion": "greedy_search", "deflection": "greedy_search",
            "hex_min_end": "flip_search", "hex_min_center": "flip_search", "hex_max_sides": "flip_search"}
#: figures of the published study that the spec gives (PROBLEMS.md, issue 14); None: not given
PUBLISHED = {"deflection": "2.3x the all-sites design's mean"}
N_STARTS = 4  # extra random starts for dispersion
#: GA generations: the thesis spent 5,000-10,000 transient analyses per hexagonal problem; 200
#: generations of 50 (9,850 designs) there, 102 (5,048, the lower end) on the 20 x 20 packings,
#: whose transients cost ~1.5x more
GA_GENERATIONS = {"dispersion": 102, "deflection": 102}


#: the optimiser each problem recommends (``OptimizationSpec.optimizer``; ``optimize``'s default)
RECOMMENDED = {p: "screened_bga" if p.startswith("hex_") else "discrete" for p in PROBLEMS}
SEEDED = ("bga", "screened_bga")  # the ones that draw random numbers (a seed is refused by the others)
#: the screened GA within a tenth of the GA's analyses counted one by one (15 generations: 50 + 15 x 49
#: = 785 screened designs, ~90 more screened by the polish and ~20 run on the problem)
STRICT = {"generations": 15}


def command(problem, overrides, method, out, extra=()):
    """The CLI command that makes a row."""
    parts = ["topopt-gran", "optimize", problem]
    for k, v in overrides.items():
        parts += ["--set", f"{k}={v}"]
    if method != RECOMMENDED[problem]:  # the problem's default optimiser needs no --optimizer
        parts += ["--optimizer", method]
    if method in SEEDED:
        parts += ["--seed", "0"]
    parts += [*extra, "--out", str(out)]
    return " ".join(shlex.quote(p) for p in parts)


def random_start(problem, overrides, seed: int) -> np.ndarray:
    """A 0/1 design with exactly n_max intruders, units drawn at random (mirrored pairs count 2)."""
    _, rp = reduced_problem(problem, overrides)
    weight = np.rint(rp.constraints[0].jacobian(rp.x0)).astype(int)
    rng = np.random.default_rng(seed)
    x, count = rp.lower.copy(), 0
    for i in rng.permutation(rp.n):
        if count + weight[i] <= overrides["n_max"]:
            x[i], count = 1.0, count + weight[i]
    return x


def run(problem, overrides, method, out: Path, args, x0=None, extra=(), options=None):
    resume = (out / "state.json").exists()
    max_iter = GA_GENERATIONS.get(problem) if method == "bga" else None
    if max_iter is not None:
        extra = ("--max-iter", str(max_iter), *extra)
    extra = (*extra, *(a for k, v in (options or {}).items() for a in ("--option", f"{k}={v}")))
    r = optimize(problem, method, overrides, max_iter=max_iter, seed=0 if method in SEEDED else None, out=out,
                 resume=resume, progress=not args.quiet, scheduler=args.scheduler,
                 workers=None if args.scheduler == "inprocess" else args.workers,
                 pictures=not args.no_pictures, x0=x0, options=options)
    r["command"] = command(problem, overrides, method, out, extra)
    return r


def study(problem, args) -> dict:
    overrides = PROBLEMS[problem]
    base = Path(args.out) / problem / VARIANT[problem]
    rows = {}
    methods = list(dict.fromkeys([RECOMMENDED[problem], "discrete", BASELINE[problem], "bga"]))
    for method in methods:
        if method in args.skip:
            continue
        rows[method] = run(problem, overrides, method, base / method, args)
    if RECOMMENDED[problem] == "screened_bga" and "screened_bga" not in args.skip:
        rows["screened_bga, 15 generations"] = run(problem, overrides, "screened_bga", base / "screened_bga_g15",
                                                   args, options=STRICT)
    if problem == "dispersion" and "starts" not in args.skip:
        for seed in range(1, N_STARTS + 1):
            path = base / f"start{seed}.npy"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, random_start(problem, overrides, seed))
            rows[f"discrete, start {seed}"] = run(problem, overrides, "discrete", base / f"discrete_start{seed}",
                                                     args, x0=path, extra=("--x0", str(path)))
    return rows


def table(problem, rows: dict) -> str:
    lines = [f"## {problem} ({', '.join(f'{k}={v}' for k, v in PROBLEMS[problem].items()) or 'defaults'})", "",
             "| method | plain peak (J) | objective | transient | adjoint | wall (s) | greyness | status |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['peak']:.4g} | {r['objective']:.6g} | {r['n_forward']} | {r['n_adjoint']} | "
                     f"{r['wall_time_s']:.0f} | {r['greyness']:.3f} | {r['status']} |")
    first = next(iter(rows.values()))
    for k, v in first["benchmarks"].items():
        lines.append(f"| benchmark: {k} | {first['benchmarks_peak'][k]:.4g} | {v:.6g} | | | | | |")
    lines.append(f"| published | {PUBLISHED.get(problem, 'not given in the spec')} | | | | | | |")
    lines += ["", "Commands:", ""] + [f"- {name}: `{r['command']}`" for name, r in rows.items()]
    return "\n".join(lines)


def goals(problem, rows: dict) -> list[str]:
    """Issue 14's goals for ``problem``, each with the measured value and a verdict."""
    rec, out = rows.get("discrete"), []
    if rec is None:
        return ["discrete run skipped: no goal evaluated"]
    rank = rec.get("info", {}).get("rank_correlation")
    if rank is not None:  # what chose the passes (docs/optimisers.md, "Which passes")
        rho = "null" if rank["spearman"] is None else f"{rank['spearman']:.3f}"
        out.append(f"sensitivities' rank correlation over the first pass's {rank['moves']} verified moves: "
                   f"{rho}; passes run: {'+'.join(rec['info']['passes'])}")
    if problem == "dispersion":
        out.append(f"plain peak {rec['peak']:.4g} J <= 7.88e-6 J: {rec['peak'] <= 7.88e-6}")
        out.append(f"transient analyses {rec['n_forward']} (+ {rec['n_adjoint']} adjoint) <= 500: "
                   f"{rec['n_forward'] <= 500}")
        if "greedy_search" in rows:
            g = rows["greedy_search"]
            out.append(f"greedy search in this run: {g['peak']:.4g} J with {g['n_forward']} transients")
        peaks = [r["peak"] for k, r in rows.items() if k.startswith("discrete")]
        if len(peaks) > 1:
            spread = (max(peaks) - min(peaks)) / min(peaks)
            out.append(f"spread of the plain peak over {len(peaks)} starts: {spread:.1%} <= 10%: {spread <= 0.10}"
                       f" (peaks {', '.join(f'{p:.4g}' for p in peaks)})")
    elif problem == "deflection":
        allsites = rec["benchmarks"]["all sites"]
        ratio = rec["objective"] / allsites
        out.append(f"mean energy {ratio:.3f}x the all-sites design's >= 1.78x: {ratio >= 1.78} (published 2.3x)")
        if "greedy_search" in rows:
            out.append(f"greedy search in this run: {rows['greedy_search']['objective'] / allsites:.3f}x")
    else:
        ga = rows.get("bga")
        if ga is None:
            out.append("GA skipped: the GA goal is not evaluated")
        else:
            for name, r in rows.items():
                if name != "bga" and name != BASELINE[problem]:
                    out += ga_goal(name, r, ga)
    return out


def ga_goal(name: str, r: dict, ga: dict) -> list[str]:
    """The hexagonal goal for one row: objective within 5 % of the GA's, at <= 1/10 of its analyses
    (adjoints counted; a screened run's analyses both in equivalents and one by one)."""
    rel = (r["objective"] - ga["objective"]) / abs(ga["objective"])
    lines = [f"{name}: objective {r['objective']:.6g} vs the GA's {ga['objective']:.6g}: {rel:+.1%} "
             f"(goal <= +5%): {rel <= 0.05}"]
    info = r.get("info", {})
    total = r["n_forward"] + r["n_adjoint"]
    if "screen_analyses" in info:
        counted = total + info["screen_analyses"]
        eq = info["equivalent_analyses"] + r["n_adjoint"]
        lines.append(f"{name}: {r['n_forward']} transients on the problem + {info['screen_analyses']} on the "
                     f"screening model ({info['screen_cost']:g} of one each) = {eq:.1f} equivalent: "
                     f"{eq / ga['n_forward']:.3f} of the GA's {ga['n_forward']} (goal <= 0.1): "
                     f"{eq <= 0.1 * ga['n_forward']}; counted one by one {counted}: {counted / ga['n_forward']:.3f}: "
                     f"{counted <= 0.1 * ga['n_forward']}")
    else:
        lines.append(f"{name}: analyses {r['n_forward']} transient + {r['n_adjoint']} adjoint = {total} vs the GA's "
                     f"{ga['n_forward']}: {total / ga['n_forward']:.3f} (goal <= 0.1, counting adjoints too): "
                     f"{total <= 0.1 * ga['n_forward']}")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default=",".join(PROBLEMS), help="comma-separated subset")
    ap.add_argument("--skip", default="", help="comma-separated methods to skip: bga, greedy_search, "
                                              "flip_search, discrete, starts")
    ap.add_argument("--out", default="out/study", help="run directories (shared with optimisation_study.py)")
    ap.add_argument("--json", default=None, help="also write every result here")
    ap.add_argument("--markdown", default=None, help="also write the tables and goals here (docs)")
    ap.add_argument("--scheduler", default="inprocess")
    ap.add_argument("--workers", type=int, default=2, help="workers for --scheduler processes|local")
    ap.add_argument("--no-pictures", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    args.skip = {s for s in args.skip.split(",") if s}
    everything, text = {}, []
    for problem in [p for p in args.problems.split(",") if p]:
        if problem not in PROBLEMS:
            sys.exit(f"unknown problem {problem!r}; choose from {', '.join(PROBLEMS)}")
        rows = study(problem, args)
        everything[problem] = rows
        text.append(table(problem, rows) + "\n\nGoals:\n\n" + "\n".join(f"- {g}" for g in goals(problem, rows)) + "\n")
        print(text[-1], flush=True)
    if args.markdown:
        Path(args.markdown).write_text("\n".join(text))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(to_jsonable(everything), indent=1))


if __name__ == "__main__":
    main()
