"""Solver speed on the 20 x 20 packing with a TC intruder in all 361 sites.

Centred striker, v0 = 0.095 m/s, 1.5 ms (the `dispersion` scene with every
site filled). Per solver: wall time, contact updates per second (elements x
force evaluations / s) and total-energy drift; and the ratios measured in this
one run (the machine is shared: compare ratios, not absolute times).
``verlet`` steps in compiled blocks (integrators/explicit.py), ``verlet-py``
is the same integrator in the Python step loop.

    .venv/bin/python benchmarks/solvers.py [--t-end 1.5e-3] [--repeat 1]
"""
import argparse
import time

import numpy as np

from topopt_gran.model import lattice
from topopt_gran.solve.assembly import System
from topopt_gran.solve.simulate import simulate

FORCE_EVALS_PER_STEP = {"verlet": 1, "rk4": 4}


def scene():
    sites = [(r, c) for r in range(19) for c in range(19)]
    return lattice.square_packing(20, 20, sites, "tc", striker="centre", v0=0.095).scene


def bare_kernel_rate(system, u, n=2000):
    """Contact updates per second of the fused force kernels alone (no integrator), at state ``u``."""
    system.internal_force(u)  # compile
    t0 = time.perf_counter()
    for _ in range(n):
        system.internal_force(u)
    dt = time.perf_counter() - t0
    return n * sum(len(bg.group) for bg in system.groups) / dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--t-end", type=float, default=1.5e-3)
    args = ap.parse_args()
    sc = scene()
    system = System(sc)
    n_el = sum(len(bg.group) for bg in system.groups)
    print(f"scene: {sc.n} bodies, {n_el} contact elements, t_end = {args.t_end:g} s")
    mid = simulate(sc, 0.5e-3, "verlet", 5e-8, energy_drift=False).final_state.u  # wave inside the packing
    dl = np.concatenate([bg.etype.delta(system.as_points(mid), system.X, bg.group) for bg in system.groups])
    print(f"force kernel alone, at t = 0.5 ms ({np.mean(dl > 0):.0%} of contacts compressed): "
          f"{bare_kernel_rate(system, mid):.3g} contact updates/s")
    rows = []
    cases = [("verlet", "verlet", 5e-8, {}), ("verlet-py", "verlet", 5e-8, {"compiled": False}),
             ("rk4", "rk4", 5e-8, {}), ("newmark", "newmark", 1e-6, {})]
    for label, integ, dt, opts in cases:
        simulate(sc, 20 * dt, integ, dt, energy_drift=False, integrator_options=opts)  # warm-up (compile)
        run = simulate(sc, args.t_end, integ, dt, integrator_options=opts)
        evals = run.steps * FORCE_EVALS_PER_STEP.get(integ, 0)
        if integ == "newmark":
            evals = run.steps + run.newton_iterations  # residual evaluations
        rate = evals * n_el / run.wall_time_s
        per_step = run.wall_time_s / run.steps
        rows.append((label, dt, run.steps, run.wall_time_s, per_step, rate, run.energy_drift, run.newton_iterations))
    print(f"{'solver':8s} {'dt':>8s} {'steps':>7s} {'wall s':>8s} {'us/step':>8s} {'updates/s':>10s} {'drift':>9s} newton")
    for r in rows:
        print(f"{r[0]:8s} {r[1]:8.0e} {r[2]:7d} {r[3]:8.3f} {r[4]*1e6:8.1f} {r[5]:10.3g} {r[6]:9.2e} {r[7] or ''}")
    t = {r[0]: r[4] for r in rows}
    print(f"ratio Verlet Python loop / compiled blocks: {t['verlet-py'] / t['verlet']:.1f}")
    print(f"ratio Newmark step / Verlet step: {t['newmark'] / t['verlet']:.1f}")
    print(f"ratio Newmark step / RK4 step:    {t['newmark'] / t['rk4']:.1f}")


if __name__ == "__main__":
    main()
