"""How well a coarser time step ranks a problem's designs: the screening model of ``screened_bga``.

Takes the designs a finished discrete search evaluated (its archive, in ``state.json``; run
``benchmarks/discrete_study.py`` first, or point ``--state`` at any run of ``discrete``,
``flip_search`` or ``bga``), draws a sample of them (seed 0) plus the best 20, runs them at the
problem's time step times each ``--factors`` value, and prints Spearman's rank correlation of
those values with the archived ones, over the sample and over its best 20, the largest relative
difference and the wall time of each step size, measured in one run.

    .venv/bin/python benchmarks/screen_fidelity.py hex_min_center            # factors 4 and 10
    .venv/bin/python benchmarks/screen_fidelity.py hex_min_end --factors 2,4,10

Not part of the test run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from topopt_gran.optim.binary import Archive  # noqa: E402
from topopt_gran.studies.prepare import attach_screen, reduced_problem  # noqa: E402


def archived(state_path: Path, n: int):
    """The designs (high bits) of a run's archive and their objectives."""
    table = json.loads(state_path.read_text())["optimizer_state"]["archive"]
    highs = np.array([Archive.high_of(k, n) for k in table])
    return highs, np.array([v[0] for v in table.values()])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--state", default=None, help="state.json of the run whose archive is sampled (default "
                                                  "out/study/PROBLEM/default/discrete/state.json)")
    ap.add_argument("--factors", default="4,10", help="comma-separated time-step factors")
    ap.add_argument("--sample", type=int, default=80, help="designs drawn at random (seed 0), plus the best 20")
    args = ap.parse_args(argv)
    state = Path(args.state or f"out/study/{args.problem}/default/discrete/state.json")
    prob, rp = reduced_problem(args.problem, {})
    highs, values = archived(state, rp.n)
    rng = np.random.default_rng(0)
    idx = np.unique(np.r_[rng.choice(len(values), size=min(args.sample, len(values)), replace=False),
                          np.argsort(values)[:20]])
    best = np.argsort(values[idx])[:20]
    lo, hi = rp.discrete_values
    print(f"{args.problem}: {len(idx)} of the {len(values)} designs archived in {state}; dt = {rp.dt:g} s")
    print("| factor | dt (s) | Spearman | Spearman, best 20 | largest relative difference | wall (s) |")
    print("|---|---|---|---|---|---|")
    for factor in [float(v) for v in args.factors.split(",")]:
        attach_screen(rp, prob, factor)  # what screened_bga runs
        coarse = rp.screen
        t0 = time.perf_counter()
        f = coarse.f_many(np.where(highs[idx], hi, lo))
        wall = time.perf_counter() - t0
        print(f"| {factor:g} | {coarse.dt:.3g} | {spearmanr(f, values[idx])[0]:.4f} | "
              f"{spearmanr(f[best], values[idx][best])[0]:.3f} | {np.max(np.abs(f / values[idx] - 1)):.3g} | "
              f"{wall:.1f} |", flush=True)


if __name__ == "__main__":
    main()
