"""The threaded bare Verlet loop with one parallel region per step against two (issue 18, item 6).

``explicit_threads.verlet_threads_bare`` runs each thread's force pass and its own dofs in one
parallel region (``part_end``). The variant written here ends the region after the forces and
steps the dofs in a second parallel loop, split evenly (as the rows and columns loops do). Both
run on the same partitioned system, on one and on two threads, interleaved over ``--rounds``
rounds; the minimum per step is printed (the machine is shared: the minimum is the least
disturbed run).

    .venv/bin/python benchmarks/thread_regions.py [--n 200] [--kind none|all] [--steps 500] [--rounds 10]
"""
import argparse
import sys
import time

import numba
import numpy as np
from numba import prange

from speed import DT, packing  # benchmarks/speed.py, beside this file
from topopt_gran.solve.assembly import System
from topopt_gran.solve.compiled import loop_factory
from topopt_gran.solve.integrators import explicit_threads, make_integrator
from topopt_gran.solve.integrators.explicit import _verlet_correct, _verlet_predict_dof

def two_regions(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, rest, parts, bounds, out, n_steps):
    """``verlet_threads_bare`` with the dofs in a second parallel loop (a template)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    energies = np.empty(len(parts))
    for i in prange(n_dof):
        _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)
    for r in range(n_steps):
        force(Ux, (rest, parts, energies), out)  # the partitioned module's generated force
        for i in prange(n_dof):
            _verlet_correct(i, v, a, f, M_inf, c_v1)
            _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--kind", default="none", choices=("none", "all"))
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    scene = packing(args.n, args.kind).scene
    system = System(scene)
    integ = make_integrator("verlet", threads=2)
    s = integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
    ps = explicit_threads.partitioned(system, 2)
    consts = explicit_threads.VERLET.args(integ, ps, DT["verlet"], True)
    out = np.zeros((system.n, system.dim))
    loops = {"one region": explicit_threads.bare_loop(ps), "two regions": loop_factory(two_regions)(ps)}
    best = {}
    for _ in range(args.rounds):
        for threads in (1, 2):
            numba.set_num_threads(threads)
            for name, run in loops.items():
                u, v, a = s.u[ps.dofs], s.v[ps.dofs], s.a[ps.dofs]
                t0 = time.perf_counter()
                run(u, v, a, ps.M, *consts, out, args.steps)
                us = (time.perf_counter() - t0) / args.steps * 1e6
                best[name, threads] = min(best.get((name, threads), float("inf")), us)
    print(f"{args.n}x{args.n} {args.kind}, {args.steps} steps, minimum of {args.rounds} rounds, us/step")
    for (name, threads), us in best.items():
        print(f"  {name:<12} {threads} thread{'s' if threads > 1 else ''}: {us:8.1f}")
    print(f"one region / two regions on 2 threads: {best['one region', 2] / best['two regions', 2]:.3f}",
          file=sys.stdout)


if __name__ == "__main__":
    with make_integrator("verlet", threads=2).run_scope():  # a threaded run's arithmetic and BLAS
        main()
