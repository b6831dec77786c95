"""The recording's parts timed alone, at a fixed state, against the bare step (issue 18, item 2).

A step that records the `dispersion` response does, besides the bare step's work, three things
(``explicit.record_row``): the targets' kinetic energies at the step's end, their elements'
energies (the subsets' energy kernels) and the sharing of those out to the targets. Here each is
run ``--calls`` times in a compiled loop at one state from the middle of a run, with nothing
else in the loop, and the three together; beside them the package's bare loop from the start
for as many steps as ``speed.py`` runs. The three parts' time alone, over the bare step, is what
a recording step costs at least with this arithmetic (the values must stay the loop's, bit for
bit). Minimum of ``--repeat`` rounds:

    .venv/bin/python benchmarks/recording_alone.py [--sizes 20] [--kinds none,all] [--calls 200000] [--repeat 7]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from speed import DT, _simulate, cpu_model, n_contacts, packing, response  # noqa: E402

from topopt_gran.solve import compiled, recording, subnormals  # noqa: E402
from topopt_gran.solve.assembly import System  # noqa: E402
from topopt_gran.solve.integrators import explicit, make_integrator  # noqa: E402
from topopt_gran.solve.integrators.explicit import _ended_kinetic, _shared  # noqa: E402


# --- templates: ``calls`` times one part, at one state (copied into a generated module) ---------
def all_three(calls, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, S):
    for q in range(calls):
        r = q % S.shape[0]
        _ended_kinetic(r, dofs, mass, v, f, M_inf, c_v1, S)
        energies(Ux, edatas, offsets, ebuf)  # noqa: F821  (the generated module's)
        _shared(r, pair_element, pair_item, pair_share, ebuf, S)
    return 0


def kinetic(calls, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, S):
    for q in range(calls):
        _ended_kinetic(q % S.shape[0], dofs, mass, v, f, M_inf, c_v1, S)
    return 0


def element_energies(calls, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item,
                     pair_share, S):
    for _ in range(calls):
        energies(Ux, edatas, offsets, ebuf)  # noqa: F821
    return 0


def sharing(calls, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, S):
    for q in range(calls):
        _shared(q % S.shape[0], pair_element, pair_item, pair_share, ebuf, S)
    return 0


PARTS = (kinetic, element_energies, sharing, all_three)


def measure(n: int, kind: str, calls: int, repeat: int) -> None:
    pk = packing(n, kind)
    system = System(pk.scene)
    steps = max(20, int(5e7 / n_contacts(system)))
    dt = DT["verlet"]
    integ = make_integrator("verlet")
    obs = response(pk)
    obs.start(system, steps, dt)
    plan = recording.plan(system, [obs])
    d = plan.loop_data
    mid = _simulate(system, pk.scene, steps // 2).final_state  # a state from the middle of the run
    Ux = mid.u.reshape(system.n, system.dim).copy()
    f = np.zeros((system.n, system.dim))
    system.compiled.add_force(Ux, f)
    f = f.ravel()
    M_inf = compiled.fixed_infinite(system.M, system.free)
    c_v1 = explicit.verlet_constants(integ, system, dt)[3]
    S = np.zeros((256, plan.n_items))
    module = compiled._generate(plan.compiled(system).kernels, PARTS, None)
    args = (Ux, mid.v.copy(), f, M_inf, c_v1, d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], S)
    cs = system.compiled
    bare = explicit.bare_loop(cs)
    consts = explicit.verlet_constants(integ, system, dt)
    s = integ.init(system, np.zeros(system.ndof), pk.scene.velocity0.ravel().astype(float))

    def bare_step():
        u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
        t0 = time.perf_counter()
        bare(u, v, a, system.M, *consts, cs.datas, np.zeros((system.n, system.dim)), steps)
        return (time.perf_counter() - t0) / steps

    def part(fn):
        t0 = time.perf_counter()
        fn(calls, *args)
        return (time.perf_counter() - t0) / calls

    for p in PARTS:
        getattr(module, p.__name__)(10, *args)
    best = {}
    for _ in range(repeat):
        best["bare step"] = min(best.get("bare step", np.inf), bare_step())
        for p in PARTS:
            best[p.__name__] = min(best.get(p.__name__, np.inf), part(getattr(module, p.__name__)))
    print(f"{n}x{n} {kind}: {plan.n_items} items, {len(d[4])} elements, {len(d[6])} shares; minimum of {repeat} rounds")
    for name, t in best.items():
        print(f"  {name:<17} {t * 1e9:8.1f} ns" + ("" if name == "bare step" else
                                                  f"  {100 * t / best['bare step']:5.1f} % of the bare step"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--calls", type=int, default=200000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} ({cpu_model()})")
    for n in (int(x) for x in args.sizes.split(",")):
        for kind in args.kinds.split(","):
            measure(n, kind, args.calls, args.repeat)


if __name__ == "__main__":
    with subnormals.flushed():  # a run's arithmetic (``Integrator.run_scope``)
        main()
