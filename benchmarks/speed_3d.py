"""Cost per particle-step of a 3-D packing against a 2-D one, measured in the same run (issue 19).

A 20 x 20 x 20 simple-cubic steel packing (8,000 beads, 22,800 bead contacts, six Delrin walls,
struck at the centre of the left face along [100]) and the 2-D 100 x 100 square steel packing
(10,000 beads, four walls, centred striker), both at 0.1 m/s with linearised Hertz contacts:

- forward: ``simulate(..., 'verlet', 5e-8)`` without observers (stepping in compiled blocks);
- gradient: one objective value plus its adjoint gradient (Verlet, the whole history stored) of a
  steel/PTFE design on every bead (``MaterialLaw``), the nested p-norm of the far face's energy;
  split into the forward run that records the history and the adjoint sweep.

Each is timed after a warm-up run that compiled the kernels; the minimum over ``--repeat`` runs
(the machine is shared). Cost = wall time / (particles x steps); the ratios 3-D / 2-D are the
figures to compare (absolute times move with the machine's load).

    .venv/bin/python benchmarks/speed_3d.py [--steps 2000] [--grad-steps 400] [--repeat 3]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from topopt_gran.design import MaterialLaw, parametrise
from topopt_gran.model import lattice, lattice3d
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.simulate import simulate

DT = 5e-8


def square():
    """The 100 x 100 square packing and its far (last) column."""
    pk = lattice.square_packing(100, 100, [], striker="centre", v0=0.1)
    return pk.scene, np.array([pk.bead(r, 99) for r in range(100)])


def cube():
    """The 20 x 20 x 20 simple-cubic packing and its far (right) face."""
    pk = lattice3d.crystal_packing("sc", 20, aim=("bead", (0, 10, 10)), direction="[100]", v0=0.1)
    return pk.scene, pk.scene.groups["face_right"]


def best_of(repeat: int, run) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return min(times)


def best_gradient(rp: ReducedProblem, repeat: int) -> tuple[float, float]:
    """The least disturbed (forward with history, adjoint sweep) times, each on another design (no
    cached transient; the history's buffers reused as by an optimiser's later iterations)."""
    split = []
    for x in np.linspace(0.5, 0.6, repeat):
        x = np.full(rp.param.n_var, x)
        t0 = time.perf_counter()
        rp.f(x)
        t1 = time.perf_counter()
        rp.grad(x)
        split.append((t1 - t0, time.perf_counter() - t1))
    return min(split, key=sum)


def reduced(sc, far, steps: int) -> ReducedProblem:
    param = parametrise(sc, MaterialLaw("steel", "ptfe"), ranges={"phi": (0.0, 1.0)})
    spec = OptimizationSpec(param, lambda: NestedPNorm([Target(ParticleEnergy(far))], S=8, T=8),
                            x0=np.full(param.n_var, 0.5), integrator="verlet", dt=DT, history="store")
    return ReducedProblem(Problem("speed_3d", sc, steps * DT, optimization=spec))


def measure(build, steps: int, grad_steps: int, repeat: int) -> dict:
    sc, far = build()
    simulate(sc, 20 * DT, "verlet", DT, energy_drift=False)  # compile
    fwd = best_of(repeat, lambda: simulate(sc, steps * DT, "verlet", DT, energy_drift=False))
    warm = reduced(sc, far, 20)
    warm.f(warm.x0), warm.grad(warm.x0)
    history, sweep = best_gradient(reduced(sc, far, grad_steps), repeat)
    per = 1e6 / (sc.n * grad_steps)
    return {"n": sc.n, "contacts": len(sc.elements["contacts"]), "forward_s": fwd, "gradient_s": history + sweep,
            "forward_us": 1e6 * fwd / (sc.n * steps), "gradient_us": per * (history + sweep),
            "history_us": per * history, "sweep_us": per * sweep}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=2000, help="forward steps (default 2000)")
    ap.add_argument("--grad-steps", type=int, default=400, help="steps of the gradient's transient (default 400)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each (the minimum is taken)")
    args = ap.parse_args(argv)
    rows = {name: measure(build, args.steps, args.grad_steps, args.repeat)
            for name, build in (("2-D 100 x 100 square", square), ("3-D 20 x 20 x 20 simple cubic", cube))}
    print(f"Verlet, dt = {DT:g} s; forward {args.steps} steps, gradient {args.grad_steps} steps; "
          f"best of {args.repeat}")
    print("| packing | particles | contacts | forward (s) | forward (us / particle-step) | gradient (s) | "
          "gradient (us / particle-step) = forward with history + adjoint sweep | gradient / forward |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['n']} | {r['contacts']} | {r['forward_s']:.2f} | {r['forward_us']:.3f} | "
              f"{r['gradient_s']:.2f} | {r['gradient_us']:.3f} = {r['history_us']:.3f} + {r['sweep_us']:.3f} | "
              f"{r['gradient_us'] / r['forward_us']:.1f} |")
    two, three = rows.values()
    print("3-D / 2-D per particle-step: " + ", ".join(
        f"{label} {three[key] / two[key]:.2f}" for label, key in (
            ("forward", "forward_us"), ("gradient", "gradient_us"), ("forward with history", "history_us"),
            ("adjoint sweep", "sweep_us"))))


if __name__ == "__main__":
    main()
