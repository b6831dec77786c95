"""Optimisation study: every optimisation problem of PROBLEMS.md solved, one docs page each.

For each problem (and variant) the design is optimised with the adjoint-ranked
discrete search (``discrete``, a 0/1 design) and with Ipopt (the continuous
relaxation the gradient method reaches); the hexagonal problems are also solved
with their recommended ``screened_bga`` (the GA on a coarser transient, verified
on the problem) and with the breeder GA (population 50, 200 generations: the
thesis's budget) for the gradient-vs-genetic comparison.
Every run is seeded (``--seed``, default 0) and deterministic, so a rerun
gives the same numbers; each table row is printed with the command that
produces it. ``benchmarks/discrete_study.py`` shares these run directories
and adds the baseline searches and the GA on the square packings. Each run lives in ``OUT/<page>/<run>/``
(``topopt-gran optimize`` layout: result.json, history.csv, state.json,
pictures, VTK); the page ``DOCS/<page>.md`` gets the picture, the energy
curves of the design against the benchmarks and the numbers (objective, peak,
peak over 2 t_end, benchmarks, transient analyses, wall time), plus, for the
hexagonal problems, a table of gradient vs GA fitness and analyses.

The discrete search on the unconstrained square packings (dispersion, deflection: every
site free, 190 variables) stops after ``BUDGET`` = 2,000 transient analyses (``--option
budget=2000``, printed in its command); left alone it was still improving after 93 moves and
1,982 analyses. Every other run stops by its own rule.

Runs are resumed when their directory holds a state, so an interrupted study
continues where it stopped; a finished run is only post-processed again.

    python benchmarks/optimisation_study.py                   # everything (long: background it)
    python benchmarks/optimisation_study.py --quick           # reduced scenes and budgets -> out/study_quick
    python benchmarks/optimisation_study.py --pages hex_min_end,hex_max_sides --no-ga
    python benchmarks/optimisation_study.py --pages hex_min_end --ga-only --ga-generations 40

Not part of the test run.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from topopt_gran.studies.optimize import optimize  # noqa: E402
from topopt_gran.model.problem import load_problem_module  # noqa: E402

HEX = ("hex_min_end", "hex_min_center", "hex_max_sides")

#: page -> [(run label, problem, overrides)]
RUNS = {
    "hex_min_end": [("default", "hex_min_end", {})],
    "hex_min_center": [("default", "hex_min_center", {})],
    "hex_max_sides": [("default", "hex_max_sides", {})],
    "dispersion": [("unconstrained", "dispersion", {}), ("n_max = 20, SRV", "dispersion", {"n_max": 20})],
    "deflection": [("unconstrained", "deflection", {}), ("n_max = 20, SRV", "deflection", {"n_max": 20})],
    "layered": [("three-phase", "layered", {}), ("two-phase", "layered", {"variant": "two_phase"})],
}

#: (page, run label) -> method -> options: a budget where the search would otherwise run for hours
#: (the unconstrained square packings: the discrete search was still improving after 93 moves and
#: 1,982 analyses on dispersion); the page prints the command with it
BUDGET = 2000
OPTIONS = {(page, "unconstrained"): {"discrete": {"budget": BUDGET}} for page in ("dispersion", "deflection")}

QUICK = {  # reduced scenes for --quick
    "hex": {"k": 3, "t_end": 2e-3, "dt": 2e-6},
    "grid": {"rows": 8, "cols": 8, "t_end": 6e-4},
}


METHODS = ("screened_bga", "discrete", "ipopt", "bga")
SEEDED = ("bga", "screened_bga")  # the ones that draw random numbers (a seed is refused by the others)


def command(problem, ov, method, opts, budget, seed, out) -> str:
    """The ``topopt-gran optimize`` command that makes a run."""
    parts = ["topopt-gran", "optimize", problem] + [a for k, v in ov.items() for a in ("--set", f"{k}={v}")]
    parts += ["--optimizer", method]  # named: the default differs between problems
    if budget is not None:
        parts += ["--max-iter", str(budget)]
    parts += [a for k, v in opts.items() for a in ("--option", f"{k}={v}")]
    if seed is not None:
        parts += ["--seed", str(seed)]
    out = Path(out)
    parts += ["--out", str(out.relative_to(ROOT) if out.is_relative_to(ROOT) else out)]  # as typed in the repo
    return " ".join(parts)


def slug(label: str) -> str:
    s = "".join(c if c.isalnum() else "_" for c in label).lower()
    return "_".join(p for p in s.split("_") if p) or "run"


def run_all(args):
    out, docs = Path(args.out), Path(args.docs)
    (docs / "img").mkdir(parents=True, exist_ok=True)
    pages = args.pages.split(",") if args.pages else list(RUNS)
    summary = {}
    for page in pages:
        if page not in RUNS:
            raise SystemExit(f"unknown page {page!r}; known: {', '.join(RUNS)}")
        sections = []
        for label, problem, ov in RUNS[page]:
            ov = dict(ov)
            if args.quick:
                ov.update(QUICK["hex"] if problem in HEX else QUICK["grid"])
            runs = {}
            base = out / page / slug(label)
            methods = []
            if problem in HEX and not args.ga_only:  # their recommended optimiser (docs/optimisers.md)
                methods.append(("screened_bga", {}, None))
            if not args.ga_only:
                methods.append(("discrete", OPTIONS.get((page, label), {}).get("discrete", {}), None))
                methods.append(("ipopt", {}, args.ipopt_iter))
            if problem in HEX and not args.no_ga:
                methods.append(("bga", {"population": args.population}, args.ga_generations))
            for method, opts, budget in methods:
                d = base / method
                resume = (d / "state.json").exists()
                t0 = time.perf_counter()
                print(f"[{page} / {label}] {method} (budget {budget}){' resumed' if resume else ''} ...", flush=True)
                seed = args.seed if method in SEEDED else None
                r = optimize(problem, method, ov, max_iter=budget, seed=seed, out=d, resume=resume,
                             options=opts, progress=not args.no_progress)
                r["command"] = command(problem, ov, method, opts, budget, seed, d)
                print(f"    {r['command']}", flush=True)
                print(f"    objective {r['objective']:.6g}, benchmarks "
                      + ", ".join(f"{k} {v:.6g}" for k, v in r["benchmarks"].items())
                      + f"; {r['n_forward']} transient / {r['n_adjoint']} adjoint, {r['wall_time_s']:.0f} s "
                      # a resumed run's wall time includes its earlier sessions: only this call's is known
                      + (f"(this call {time.perf_counter() - t0:.0f} s)" if resume else
                         f"(+{time.perf_counter() - t0 - r['wall_time_s']:.0f} s post-processing)"), flush=True)
                runs[method] = r
            for method in METHODS:  # a method not run now but present on disk
                if method not in runs and (base / method / "result.json").exists():
                    runs[method] = json.loads((base / method / "result.json").read_text())
                    runs[method].setdefault("command", "(run directory present; see its result.json)")
            runs = {m: runs[m] for m in METHODS if m in runs}
            sections.append((label, problem, ov, runs))
            summary[f"{page} / {label}"] = {m: {k: r[k] for k in ("objective", "objective_rounded", "peak", "peak_2x",
                                                                  "benchmarks", "benchmarks_peak", "n_forward",
                                                                  "n_adjoint", "wall_time_s", "greyness", "status",
                                                                  "n_intruders")}
                                            for m, r in runs.items()}
        write_page(docs, page, sections, quick=args.quick)
    (out / "summary.json").parent.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"summary: {out / 'summary.json'}; pages in {docs}")


def _copy_img(docs: Path, r: dict, key: str, name: str) -> str | None:
    src = Path(r.get("files", {}).get(key, ""))
    if not src.is_file():
        return None
    dst = docs / "img" / name
    shutil.copyfile(src, dst)
    return f"img/{name}"


def fmt(v, spec=".4g"):
    try:
        return format(float(v), spec)
    except (TypeError, ValueError):
        return str(v)


def write_page(docs: Path, page: str, sections, quick: bool):
    mod = load_problem_module(page)
    doc = (mod.__doc__ or "").strip()
    lines = [f"# `{page}`", "", doc, ""]
    if quick:
        lines += ["> **Quick study** (reduced scene and budgets, `--quick`): numbers are not those of the "
                  "reference setup.", ""]
    lines += ["Generated by `benchmarks/optimisation_study.py` from the run directories "
              "(`topopt-gran optimize` layout). Objective: minimised (a maximised quantity enters with "
              "alpha = -1, so its objective is negative). *peak*: the plain peak (maximum over time and target "
              "beads) of the quantity; *peak (2 t_end)*: the same design re-simulated over twice t_end, which "
              "exposes a design that only delays the wave. Analyses and wall time are those of the optimisation "
              "run only. Wall times: 2 cores shared with other jobs (load average 5-7 during these runs), so they "
              "are upper bounds; the analysis counts are the machine-independent cost.", ""]
    for label, problem, ov, runs in sections:
        if not runs:
            continue
        any_r = next(iter(runs.values()))
        params = ", ".join(f"{k}={v}" for k, v in any_r["params"].items())
        lines += [f"## {label}", "", f"`{problem}` with {params}; {any_r['n']} design variables, "
                  f"integrator {any_r['integrator']}, dt = {any_r['dt']:g} s, t_end = {any_r['t_end']:g} s.", ""]
        tag = f"{page}_{slug(label)}"
        for method, r in runs.items():
            img = _copy_img(docs, r, "png", f"{tag}_{method}_design.png")
            en = _copy_img(docs, r, "energy", f"{tag}_{method}_energy.png")
            cv = _copy_img(docs, r, "convergence", f"{tag}_{method}_convergence.png")
            lines += [f"### {method}", ""]
            lines += [f"`{r.get('command', '')}`", ""]
            if img:
                lines += [f"![{method} design]({img})", ""]
            if en:
                lines += [f"![peak quantity against time over 2 t_end]({en})", ""]
            lines += ["| design | objective | peak | peak (2 t_end) |", "|---|---|---|---|",
                      f"| **optimised ({method})** | **{fmt(r['objective'], '.6g')}** | {fmt(r['peak'])} | "
                      f"{fmt(r['peak_2x'])} |",
                      f"| optimised, rounded to 0/1 | {fmt(r['objective_rounded'], '.6g')} | "
                      f"{fmt(r['peak_rounded'])} | |"]
            for k, v in r["benchmarks"].items():
                lines.append(f"| benchmark: {k} | {fmt(v, '.6g')} | {fmt(r['benchmarks_peak'][k])} | "
                             f"{fmt(r.get('benchmarks_peak_2x', {}).get(k))} |")
            lines.append(f"| start design | {fmt(r['start']['objective'], '.6g')} | {fmt(r['start']['peak'])} | |")
            beats = all(r["objective"] < v for k, v in r["benchmarks"].items()
                        if r.get("benchmarks_violation", {}).get(k, 0.0) <= 1e-6)
            extra = f", {r['n_intruders']} intruders" if r.get("n_intruders") is not None else ""
            cons = "; ".join(f"{k} = {fmt(c['value'], '.6g')} (bounds [{fmt(c['lower'], '.6g')}, "
                             f"{fmt(c['upper'], '.6g')}])" for k, c in r.get("constraints", {}).items())
            lines += ["", f"{r['n_iter']} iterations, status `{r['status']}`; **{r['n_forward']} transient and "
                      f"{r['n_adjoint']} adjoint analyses, {r['wall_time_s']:.0f} s**; greyness "
                      f"{r['greyness']:.3f}{extra}; feasible: "
                      f"{'yes' if r.get('constraint_violation', 0.0) <= 1e-6 else '**no** (max violation ' + fmt(r['constraint_violation']) + ')'}"
                      f"; beats every feasible benchmark: "
                      f"{'yes' if beats else '**no**'}." + (f" Constraints: {cons}." if cons else ""), ""]
            if cv:
                lines += [f"![convergence]({cv})", ""]
        if "bga" in runs:
            ga = runs["bga"]
            lines += ["### Methods against the breeder GA", "",
                      "| method | fitness (objective) | fitness of 0/1-rounded design | greyness | transient analyses "
                      "| adjoint analyses | wall time (s) | vs GA | analyses / GA's |",
                      "|---|---|---|---|---|---|---|---|---|"]
            for m, r in runs.items():
                gap = (r["objective"] - ga["objective"]) / abs(ga["objective"]) if ga["objective"] else float("nan")
                # a screened run's cost: its screening analyses count screen_cost each
                cost = r.get("info", {}).get("equivalent_analyses", r["n_forward"]) + r["n_adjoint"]
                used = cost / ga["n_forward"] if ga["n_forward"] else float("nan")
                lines.append(f"| {m} | {fmt(r['objective'], '.6g')} | {fmt(r['objective_rounded'], '.6g')} | "
                             f"{r['greyness']:.3f} | {r['n_forward']} | {r['n_adjoint']} | {r['wall_time_s']:.0f} | "
                             f"{100 * gap:+.1f} % | {used:.3f} |")
            screened = runs.get("screened_bga", {}).get("info", {})
            note = (f" screened_bga's transient analyses are those on the problem; its "
                    f"{screened['screen_analyses']} on the screening model count {screened['screen_cost']:g} each in "
                    f"*analyses / GA's* ({screened['equivalent_analyses']:.1f} equivalent)." if screened else "")
            lines += ["", "*vs GA*: objective relative to the GA's (negative = better); *analyses / GA's*: transient "
                      "plus adjoint analyses over the GA's transient analyses (goal of issue 14 for the 0/1 design: "
                      "within 5 % at no more than 0.1). The GA breeds only new designs (docs/optimisers.md), so its "
                      f"{ga['n_forward']} analyses are {ga['n_forward']} distinct designs." + note, ""]
    (docs / f"{page}.md").write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced scenes and budgets (out/study_quick)")
    ap.add_argument("--pages", default=None, help=f"comma-separated subset of {', '.join(RUNS)}")
    ap.add_argument("--out", default=None, help="run directories (default out/study or out/study_quick)")
    ap.add_argument("--docs", default=None, help="pages (default docs/problems, or OUT/docs with --quick)")
    ap.add_argument("--ipopt-iter", type=int, default=None, help="Ipopt iterations (default 100; quick 15)")
    ap.add_argument("--ga-generations", type=int, default=None, help="GA generations (default 200; quick 5)")
    ap.add_argument("--population", type=int, default=None, help="GA population (default 50; quick 10)")
    ap.add_argument("--no-ga", action="store_true", help="skip the genetic algorithm")
    ap.add_argument("--ga-only", action="store_true", help="only the genetic algorithm (hex pages)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    q = args.quick
    args.out = args.out or str(ROOT / ("out/study_quick" if q else "out/study"))
    args.docs = args.docs or (str(Path(args.out) / "docs") if q else str(ROOT / "docs/problems"))
    args.ipopt_iter = args.ipopt_iter or (15 if q else 100)
    args.ga_generations = args.ga_generations or (5 if q else 200)
    args.population = args.population or (10 if q else 50)
    run_all(args)


if __name__ == "__main__":
    main()
