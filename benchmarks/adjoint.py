"""Gradient cost and memory on the 20 x 20 packing with TC intruders in all 361 sites at x = 0.5.

`dispersion` settings: centred striker at 0.095 m/s, 1.5 ms, objective the
peak (S = T = 8) total energy of the last-column beads. Per solver: forward
time (forward only, no history), gradient time (forward recording the
history + adjoint sweep), their ratio, and the peak traced memory (numpy
allocations, tracemalloc) of store-all vs checkpointed history, with the
checkpointed gradient's time relative to store-all. Ratios come from one run.

    .venv/bin/python benchmarks/adjoint.py [--t-end 1.5e-3] [--solvers newmark,verlet,rk4]
"""
import argparse
import time
import tracemalloc

import numpy as np

from topopt_gran import lattice
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.problem import Problem
from topopt_gran.reduced import OptimizationSpec, ReducedProblem
from topopt_gran.responses import NestedPNorm, ParticleEnergy, Target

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


def measure(t_end, integrator, history):
    warm = problem(40 * DT[integrator], integrator, history)  # compile the kernels and loops
    warm.f(warm.x0)
    warm.grad(warm.x0)
    rp = problem(t_end, integrator, history)
    x = rp.x0
    t0 = time.perf_counter()
    rp.evaluate(x)
    fwd = time.perf_counter() - t0
    t0 = time.perf_counter()
    rp.f(x)
    g = rp.grad(x)
    grad_t = time.perf_counter() - t0
    # memory in a second, traced run (tracing slows numpy allocations, so it is not timed)
    rp = problem(t_end, integrator, history)
    tracemalloc.start()
    rp.f(x)
    rp.grad(x)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return fwd, grad_t, peak, g


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=1.5e-3)
    ap.add_argument("--solvers", default="newmark,verlet,rk4")
    args = ap.parse_args()
    print(f"20 x 20 packing, 361 TC sites at x = 0.5, t_end = {args.t_end:g} s, 190 design variables")
    print(f"{'solver':8s} {'forward s':>9s} {'grad s':>8s} {'grad/fwd':>8s} {'mem store MB':>12s} "
          f"{'mem ckpt MB':>11s} {'ckpt/store mem':>14s} {'ckpt/store time':>15s} {'max |dg|':>9s}")
    for integ in args.solvers.split(","):
        fwd, gs, ms, g1 = measure(args.t_end, integ, "store")
        _, gc, mc, g2 = measure(args.t_end, integ, "checkpoint")
        diff = np.abs(g1 - g2).max() / np.abs(g1).max()
        print(f"{integ:8s} {fwd:9.3f} {gs:8.3f} {gs / fwd:8.2f} {ms / 1e6:12.1f} {mc / 1e6:11.1f} "
              f"{mc / ms:14.3f} {gc / gs:15.2f} {diff:9.1e}")


if __name__ == "__main__":
    main()
