"""Gradient cost and memory on the 20 x 20 packing with TC intruders in all 361 sites at x = 0.5.

`dispersion` settings: centred striker at 0.095 m/s, 1.5 ms, objective the
peak (S = T = 8) total energy of the last-column beads. Per solver: forward
time (forward only, no history), gradient time (forward recording the
history + adjoint sweep) for the first gradient of a reduced problem and for
the next one (at another x: what an optimiser's later iterations cost; a
store-all history reuses the buffers of the previous evaluation, whose first
touch dominates a first gradient here), their ratios, and the peak traced
memory (numpy allocations, tracemalloc) of store-all vs checkpointed history,
with the checkpointed gradient's time relative to store-all (next gradients).
Forward and next-gradient times are the minimum over ``--repeat`` interleaved
runs (the machine is shared; the minimum is the least disturbed run).
The last line compares the Verlet gradient (30 000 steps at the default
t_end) with the JAX reference quoted in issue #3 (2 s, 0.6 GB). Ratios come
from one run.

    .venv/bin/python benchmarks/adjoint.py [--t-end 1.5e-3] [--solvers newmark,verlet,rk4]
"""
import argparse
import time
import tracemalloc

import numpy as np

from topopt_gran.model import lattice
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target

DT = {"newmark": 1e-6, "verlet": 5e-8, "rk4": 5e-8}


def problem(t_end, integrator, history):
    sites = [(r, c) for r in range(19) for c in range(19)]
    pk = lattice.square_packing(20, 20, sites, "tc", striker="centre", v0=0.095)
    sc = pk.scene
    last = np.array([pk.bead(r, 19) for r in range(20)])
    param = parametrise(sc, TwoPhase("tc"), mirror_y=sc.X[pk.bead(9, 0), 1] - lattice.BEAD_RADIUS)

    def objective():
        return NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8)

    spec = OptimizationSpec(param, objective, x0=np.full(param.n_var, 0.5), integrator=integrator,
                            dt=DT[integrator], history=history)
    return ReducedProblem(Problem("bench", sc, t_end, optimization=spec))


def measure(t_end, integrator, history, repeat):
    warm = problem(40 * DT[integrator], integrator, history)  # compile the kernels and loops
    warm.f(warm.x0)
    warm.grad(warm.x0)
    rp = problem(t_end, integrator, history)
    x = rp.x0
    t0 = time.perf_counter()
    rp.f(x)
    g_first = rp.grad(x)
    first = time.perf_counter() - t0
    fwd, nxt = [], []
    for k in range(repeat):  # forward-only and next gradients interleaved; the minimum of each
        t0 = time.perf_counter()
        rp.evaluate(x)
        fwd.append(time.perf_counter() - t0)
        xk = (0.98 - 0.01 * k) * x  # another design each time: no cached transient
        t0 = time.perf_counter()
        rp.f(xk)
        rp.grad(xk)
        nxt.append(time.perf_counter() - t0)
    fwd, times = min(fwd), [first, min(nxt)]
    # memory in a second, traced run (tracing slows numpy allocations, so it is not timed)
    rp = problem(t_end, integrator, history)
    tracemalloc.start()
    rp.f(x)
    rp.grad(x)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return fwd, times, peak, g_first


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=1.5e-3)
    ap.add_argument("--solvers", default="newmark,verlet,rk4")
    ap.add_argument("--repeat", type=int, default=3, help="forward and next-gradient runs (minimum taken)")
    args = ap.parse_args()
    print(f"20 x 20 packing, 361 TC sites at x = 0.5, t_end = {args.t_end:g} s, 190 design variables")
    print(f"{'solver':8s} {'history':10s} {'forward s':>9s} {'grad 1st s':>10s} {'grad next s':>11s} "
          f"{'1st/fwd':>7s} {'next/fwd':>8s} {'peak MB':>8s}")
    rows = {}
    for integ in args.solvers.split(","):
        for hist in ("store", "checkpoint"):
            fwd, (g1, g2), mem, g = rows[integ, hist] = measure(args.t_end, integ, hist, args.repeat)
            print(f"{integ:8s} {hist:10s} {fwd:9.3f} {g1:10.3f} {g2:11.3f} {g1 / fwd:7.2f} {g2 / fwd:8.2f} "
                  f"{mem / 1e6:8.1f}")
        s, c = rows[integ, "store"], rows[integ, "checkpoint"]
        diff = np.abs(s[3] - c[3]).max() / np.abs(s[3]).max()
        print(f"{integ:8s} checkpoint/store: memory {c[2] / s[2]:.3f}, time (next) {c[1][1] / s[1][1]:.2f}, "
              f"gradients agree to {diff:.1e}")
    if ("verlet", "store") in rows:
        steps = int(round(args.t_end / DT["verlet"]))
        for hist in ("store", "checkpoint"):
            _, (g1, g2), mem, _ = rows["verlet", hist]
            print(f"verlet {steps} steps, {hist}: gradient {g2:.2f} s (first {g1:.2f} s), {mem / 1e9:.3f} GB; "
                  f"JAX reference 2 s, 0.6 GB: {2.0 / g2:.1f}x faster, {0.6e9 / mem:.1f}x leaner")


if __name__ == "__main__":
    main()
