"""Exact resume of the gradient optimisers: split runs against whole ones, and the size of the record.

    .venv/bin/python benchmarks/resume_record.py

For Ipopt, MMA, CCSAQ and SLSQP on ``hex_min_end`` (k = 3, t_end = 4e-4 s,
dt = 2e-6 s, 11 variables): a run of 12 iterations against a run stopped
after 5 and resumed to 12 (max |dx|, |df|, analysis counts, history equal),
and the bytes of ``evaluations.jsonl`` per iteration. Then the bytes per
MMA iteration for an analytic problem of 380 variables and two constraints
(the size of ``layered``), which depend only on the sizes.
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

HEX = {"k": 3, "t_end": 4e-4, "dt": 2e-6}


def hex_runs(name: str, tmp: Path) -> dict:
    from topopt_gran.studies.optimize import optimize
    from topopt_gran.optim.state import load_state

    def run(out, max_iter, resume=False):
        r = optimize("hex_min_end", name, HEX, max_iter=max_iter, out=out, resume=resume, progress=False,
                     pictures=False)
        return r, load_state(out)["history"]

    whole, hw = run(tmp / f"{name}_whole", 12)
    run(tmp / f"{name}_split", 5)
    split, hs = run(tmp / f"{name}_split", 12, resume=True)
    strip = [[{k: v for k, v in row.items() if k != "wall_time_s"} for row in h] for h in (hw, hs)]
    size = (tmp / f"{name}_whole" / "evaluations.jsonl").stat().st_size
    return {"dx": float(np.max(np.abs(np.subtract(whole["x"], split["x"])))),
            "df": abs(whole["objective"] - split["objective"]),
            "counts": (whole["n_forward"], whole["n_adjoint"]) == (split["n_forward"], split["n_adjoint"]),
            "history": strip[0] == strip[1], "bytes_per_iter": size / max(whole["n_iter"], 1)}


def analytic_bytes_per_iteration(tmp: Path, n: int = 380, iters: int = 10) -> float:
    from topopt_gran.optim import CountingProblem, FunctionConstraint, get_optimizer

    c = np.linspace(0.1, 0.9, n)
    cons = [FunctionConstraint(lambda x: float(x.sum()), lambda x: np.ones(n), upper=0.3 * n, name="volume"),
            FunctionConstraint(lambda x: float((1 / x).sum()), lambda x: -1 / x**2, lower=n, name="srv")]
    prob = CountingProblem(lambda x: float(((x - c) ** 2).sum()), lambda x: 2 * (x - c), np.full(n, 0.001),
                           np.ones(n), np.full(n, 0.3), cons)
    get_optimizer("mma").run(prob, iters, out_dir=tmp / "analytic", progress=False)
    return (tmp / "analytic" / "evaluations.jsonl").stat().st_size / iters


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print("| optimiser | max abs dx | abs df | counts equal | history equal | record bytes / iteration |")
        print("|---|---|---|---|---|---|")
        for name in ("ipopt", "mma", "ccsaq", "slsqp"):
            r = hex_runs(name, tmp)
            print(f"| {name} | {r['dx']:.3g} | {r['df']:.3g} | {r['counts']} | {r['history']} | "
                  f"{r['bytes_per_iter']:.0f} |")
        print(f"\n380 variables, 2 constraints, MMA: {analytic_bytes_per_iteration(tmp) / 1e3:.1f} kB per iteration")
    return 0


if __name__ == "__main__":
    sys.exit(main())
