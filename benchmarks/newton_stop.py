"""Newmark's diagonal Newton with the residual stop and the predicted stop, on every sample problem.

For each registered problem whose integrator is Newmark, at its start design x0 over its own
t_end and dt (a forward-only problem: its scene over its t_end at Newmark's default dt): the Python step loop (whose decisions are the compiled loop's, bitwise) with Newton
started at ``a_n`` (``guess="previous"``) and at the extrapolated acceleration
(``guess="extrapolated"``), each with ``stop="residual"`` (the default: an iterate is accepted
once its evaluated residual is within ``tol = rtol |M a| + atol``) and ``stop="predicted"`` (the
next iterate is also accepted, unevaluated, once ``theta |R_k| <= PREDICTED_MARGIN tol``). Printed
per run (``NewmarkFamily.newton_log``): force evaluations per step, and the residual of every
accepted iterate evaluated afresh after its step, as ``|R| / tol``: the share of steps above 1 and the largest. Steps handed to
CHOLMOD (full Newton) are counted as they come. No timings: benchmarks/newmark_speed.py has those.

    .venv/bin/python benchmarks/newton_stop.py [--problems dispersion,deflection] [--margin 0.5]
"""
import argparse
import warnings

import numpy as np

from topopt_gran.model.problem import build_problem, registered_problems
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.integrators import make_integrator
from topopt_gran.solve.integrators.newmark import NewmarkFamily
from topopt_gran.solve.simulate import simulate

RUNS = [("previous", "residual"), ("previous", "predicted"), ("extrapolated", "residual"),
        ("extrapolated", "predicted")]


def measure(name: str, guess: str, stop: str):
    prob = build_problem(name)
    spec = prob.optimization
    if spec is not None and spec.integrator != "newmark":
        return None
    if spec is None:  # a forward-only problem: its scene over its t_end at Newmark's default step
        t_end, dt, props = prob.t_end, None, None
    else:
        rp = ReducedProblem(prob)
        t_end, dt, props = rp.t_end, rp.dt, rp.props(rp.x0)
    integ = make_integrator("newmark", compiled=False, guess=guess, stop=stop)
    integ.newton_log = []  # (force evaluations, |R| / tol of the accepted iterate) per step
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        simulate(prob.scene, t_end, "newmark", dt, props=props, energy_drift=False, preflight=False,
                 integrator_instance=integ)
    return np.array(integ.newton_log)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", default=None, help="comma-separated problem names (default: every registered one)")
    ap.add_argument("--margin", type=float, default=NewmarkFamily.PREDICTED_MARGIN,
                    help=f"PREDICTED_MARGIN for the predicted stop (default {NewmarkFamily.PREDICTED_MARGIN:g})")
    args = ap.parse_args()
    NewmarkFamily.PREDICTED_MARGIN = args.margin
    names = args.problems.split(",") if args.problems else list(registered_problems())
    print(f"diagonal Newton per step at x0, PREDICTED_MARGIN = {args.margin:g}: force evaluations/step; "
          "accepted |R|/tol: share of steps above 1, largest")
    print(f"{'problem':22s} {'steps':>6s} " + " ".join(f"{g[:5] + '/' + s[:4]:>26s}" for g, s in RUNS))
    worst = {run: (0.0, 0.0) for run in RUNS}
    for name in names:
        cells, n = [], None
        for run in RUNS:
            steps = measure(name, *run)
            if steps is None:
                break
            n = len(steps)
            share, top = float((steps[:, 1] > 1.0).mean()), float(steps[:, 1].max())
            worst[run] = (max(worst[run][0], share), max(worst[run][1], top))
            cells.append(f"{steps[:, 0].mean():5.3f} {100 * share:6.2f}% {top:9.3g}")
        if cells:
            print(f"{name:22s} {n:6d} " + " ".join(f"{c:>26s}" for c in cells), flush=True)
    print("largest share above the tolerance / largest |R|/tol over the problems: "
          + ", ".join(f"{g}/{s} {100 * w[0]:.2f}% {w[1]:.3g}" for (g, s), w in worst.items()))


if __name__ == "__main__":
    main()
