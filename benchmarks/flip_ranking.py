"""How well do the flip sensitivities rank single flips? The evidence behind docs/optimisers.md.

For each problem and design, every single flip is run forward (n transients) and its true
change of the objective is compared with the predictions of one adjoint sweep:

- ``secant``: ``ReducedProblem.flip_sensitivity`` (the adjoint through the particle properties
  times the property change of the whole flip: what the discrete search uses);
- ``law gradient``: ``grad f_i (other_i - x_i)`` (the interpolation law's derivative).

Printed: Spearman's rank correlation over all flips, and where the five truly best flips rank
among the predictions (0 = predicted best). The designs are deterministic (no seed needed):
the problem's start rounded to 0/1, and for the square packings the empty design.

    .venv/bin/python benchmarks/flip_ranking.py                       # all (~15 min)
    .venv/bin/python benchmarks/flip_ranking.py --problems hex_min_center
"""
from __future__ import annotations

import argparse
import warnings

import numpy as np
from scipy.stats import spearmanr

from topopt_gran.studies.prepare import reduced_problem

CASES = {
    "dispersion": ({"n_max": 20}, "empty"),
    "deflection": ({"n_max": 20}, "empty"),
    "hex_min_end": ({}, "x0 rounded (all steel)"),
    "hex_min_center": ({}, "x0 rounded (all steel)"),
    "hex_max_sides": ({}, "x0 rounded (all steel)"),
}


def ranking(problem: str, overrides: dict) -> dict:
    _, rp = reduced_problem(problem, overrides)
    lo, hi = rp.discrete_values
    x = np.where(np.abs(rp.x0 - lo) > np.abs(rp.x0 - hi), hi, lo) * np.ones(rp.n)
    other = np.where(x > 0.5 * (lo + hi), lo, hi)
    secant = rp.flip_sensitivity(x)
    law = rp.grad(x) * (other - x)
    f0 = rp.evaluate(x)["objective"]
    true = np.array([rp.evaluate(np.where(np.arange(rp.n) == i, other, x))["objective"] - f0 for i in range(rp.n)])
    out = {"n": rp.n, "f0": f0}
    for name, pred in (("secant", secant), ("law gradient", law)):
        order = np.argsort(pred, kind="stable")
        rank_of = np.empty(rp.n, int)
        rank_of[order] = np.arange(rp.n)
        out[name] = {"spearman": float(spearmanr(pred, true)[0]),
                     "ranks_of_true_best5": [int(rank_of[j]) for j in np.argsort(true, kind="stable")[:5]]}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default=",".join(CASES))
    args = ap.parse_args(argv)
    print("| problem | design | n | predictor | Spearman | predicted ranks of the 5 truly best flips |")
    print("|---|---|---|---|---|---|")
    for problem in args.problems.split(","):
        overrides, label = CASES[problem]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = ranking(problem, overrides)
        for name in ("secant", "law gradient"):
            print(f"| {problem} | {label} | {r['n']} | {name} | {r[name]['spearman']:.2f} | "
                  f"{r[name]['ranks_of_true_best5']} |", flush=True)


if __name__ == "__main__":
    main()
