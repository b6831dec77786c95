"""Cold start of a transient: a new process with an empty loop cache, with a warm one, and a warm repeat.

Issue 18, item 3: the first transient in a new process should cost <= 0.3 s more
than a warm one, for every integrator and its adjoint. Scene: the 20 x 20 packing
with TC intruders in all 361 sites (the `dispersion` scene of benchmarks/adjoint.py),
200 steps. Per integrator (newmark, verlet, rk4) and per job (``forward``: a
``simulate`` with no observers; ``gradient``: the reduced problem's ``f`` and
``grad``, with the problem built inside the timing), a fresh subprocess runs the job
once (its first transient, after the imports) and then ``--warm`` more times (the
minimum is the warm time):

- ``cold, no cache``: the subprocess starts on an empty ``TOPOPT_GRAN_CACHE_DIR``
  (it compiles the loops and writes the cache);
- ``cold, cached``: a second subprocess on that directory (numba loads the loops);
- ``warm``: the repeats inside the subprocesses.

``numba init`` is numba's own first-call start-up in a new process (the first call of
any jitted function, cached or not, loads its typing and lowering registries),
measured alone in a subprocess; it is part of every first transient. Everything is
the minimum over ``--repeat`` interleaved rounds (the machine is shared: the minimum
is the least disturbed run), measured side by side in one run.

    .venv/bin/python benchmarks/cold_start.py [--repeat 3] [--warm 3] [--steps 200]
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

# imported here, not in the timings: importing the package is not the transient's cost
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.model import lattice
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.integrators.explicit_adjoint import _clear
from topopt_gran.solve.simulate import simulate

DT = {"newmark": 1e-6, "verlet": 5e-8, "rk4": 5e-8}
INTEGRATORS = ("newmark", "verlet", "rk4")
JOBS = ("forward", "gradient")
GOAL_S = 0.3


def _problem(integrator, steps):
    sites = [(r, c) for r in range(19) for c in range(19)]
    pk = lattice.square_packing(20, 20, sites, "tc", striker="centre", v0=0.095)
    sc = pk.scene
    last = np.array([pk.bead(r, 19) for r in range(20)])
    param = parametrise(sc, TwoPhase("tc"), mirror_y=sc.X[pk.bead(9, 0), 1] - lattice.BEAD_RADIUS)
    spec = OptimizationSpec(param, lambda: NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8),
                            x0=np.full(param.n_var, 0.5), integrator=integrator, dt=DT[integrator],
                            history="store")
    return ReducedProblem(Problem("cold_start", sc, steps * DT[integrator], optimization=spec))


def _job(integrator, job, steps):
    rp = _problem(integrator, steps)
    if job == "forward":
        simulate(rp.problem.scene, rp.problem.t_end, integrator, DT[integrator], energy_drift=False)
    else:
        rp.f(rp.x0)
        rp.grad(rp.x0)


def child(integrator, job, steps, warm):
    """In a new process: the first transient, then ``warm`` repeats; prints JSON."""
    times = []
    for _ in range(1 + warm):
        t0 = time.perf_counter()
        _job(integrator, job, steps)
        times.append(time.perf_counter() - t0)
    print(json.dumps({"first": times[0], "warm": min(times[1:])}))


def numba_init():
    """In a new process: numba's first call of a (cached) jitted function."""
    t0 = time.perf_counter()
    _clear(np.zeros(0, dtype=np.int64), np.zeros(1))
    print(json.dumps({"first": time.perf_counter() - t0}))


def _run(args, cache):
    env = {**os.environ, "TOPOPT_GRAN_CACHE_DIR": cache}
    out = subprocess.run([sys.executable, __file__, *args], env=env, check=True, capture_output=True,
                         text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def measure(steps, warm, repeat):
    best = {}

    def keep(key, value):
        best[key] = min(best.get(key, float("inf")), value)

    for r in range(repeat):
        for integrator in INTEGRATORS:
            for job in JOBS:
                with tempfile.TemporaryDirectory(prefix="topopt_gran_loops_") as cache:
                    args = ["--child", integrator, job, "--steps", str(steps), "--warm", str(warm)]
                    cold, cached = _run(args, cache), _run(args, cache)
                keep((integrator, job, "cold, no cache"), cold["first"])
                keep((integrator, job, "cold, cached"), cached["first"])
                keep((integrator, job, "warm"), min(cold["warm"], cached["warm"]))
        with tempfile.TemporaryDirectory() as cache:
            keep("numba init", _run(["--numba-init"], cache)["first"])
        print(f"round {r + 1}/{repeat} done", file=sys.stderr)
    return best


def report(best, steps):
    init = best["numba init"]
    print(f"20 x 20, all 361 TC sites, {steps} steps; minimum of the rounds; seconds")
    print(f"{'integrator':<10} {'job':<9} {'cold, no cache':>15} {'cold, cached':>13} {'warm':>7} "
          f"{'cached - warm':>14} {'goal':>6} {'- numba init':>13} {'goal':>6}")
    for integrator in INTEGRATORS:
        for job in JOBS:
            cold, cached, warm = (best[(integrator, job, k)] for k in ("cold, no cache", "cold, cached", "warm"))
            extra = cached - warm
            print(f"{integrator:<10} {job:<9} {cold:>15.3f} {cached:>13.3f} {warm:>7.3f} {extra:>14.3f} "
                  f"{_verdict(extra):>6} {extra - init:>13.3f} {_verdict(extra - init):>6}")
    print(f"numba init (numba's first call of any jitted function in a new process, part of every "
          f"'cold' above): {init:.3f}")
    print(f"goal: cached - warm <= {GOAL_S} s")


def _verdict(extra):
    return "met" if extra <= GOAL_S else "missed"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--warm", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--child", nargs=2, metavar=("INTEGRATOR", "JOB"), help=argparse.SUPPRESS)
    ap.add_argument("--numba-init", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child, args.steps, args.warm)
    elif args.numba_init:
        numba_init()
    else:
        report(measure(args.steps, args.warm, args.repeat), args.steps)


if __name__ == "__main__":
    main()
