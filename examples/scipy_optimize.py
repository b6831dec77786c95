"""Drive a ReducedProblem from scipy.optimize: L-BFGS-B on examples/ptfe_chain.py with the adjoint gradient.

    python examples/scipy_optimize.py [--n 8] [--t-end 1e-3] [--max-iter 15]

ReducedProblem is the whole interface an optimiser needs: ``f(x)``, ``grad(x)`` (one transient and
one adjoint sweep, cached for the last x), ``lower``/``upper``, ``x0``, the constraints. Prints a
JSON summary: the start and final objective, the iterations, the analyses used, the design.
"""
import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from topopt_gran.model.problem import build_problem
from topopt_gran.reduced.functional import ReducedProblem


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10, help="beads in the chain (default 10)")
    ap.add_argument("--t-end", type=float, default=2e-3, help="end time in s (default 2e-3)")
    ap.add_argument("--max-iter", type=int, default=30, help="L-BFGS-B iterations (default 30)")
    args = ap.parse_args(argv)

    problem = build_problem(Path(__file__).with_name("ptfe_chain.py"), {"n": args.n, "t_end": args.t_end})
    rp = ReducedProblem(problem)                       # x -> f, grad f (adjoint), bounds, start
    history = []
    result = minimize(rp.f, rp.x0, jac=rp.grad, method="L-BFGS-B", bounds=list(zip(rp.lower, rp.upper)),
                      options={"maxiter": args.max_iter}, callback=lambda x: history.append(rp.f(x)))
    x = result.x
    summary = {"f_start": rp.f(rp.x0), "f_final": float(result.fun), "iterations": int(result.nit),
               "scipy_message": str(result.message), "n_forward": rp.n_forward, "n_adjoint": rp.n_adjoint,
               "x": np.round(x, 4).tolist(), "history": history,
               "peak_final_J": rp.evaluate(x, peak=True)["peak"], "peak_start_J": rp.evaluate(rp.x0, peak=True)["peak"]}
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
