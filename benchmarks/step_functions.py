"""The explicit loops with each step's work written in the loop's body, against the package's
form, where a step is a function of its own that the loop calls (issue 18, items 1 and 2; stop 35).

Until stop 35 ``explicit.verlet_bare`` and ``verlet_values`` wrote a step's force, recording and
dof pass in the body of their loop over the steps (the helpers inlined by numba). Now the loop
calls ``bare_step`` / ``values_step`` (and that one ``record_row``; a run that records the total
energy calls ``values_step_totals``, not timed here), templates compiled into the same generated
module. The arithmetic is the same, so are the states and values, bit for bit (checked here).
The old forms are copied below as they were at 83fcfaa; each runs on the same system and start
as the package's, interleaved over ``--rounds`` rounds, the minimum us a
step printed. Scenes of more than ``explicit_chunked.CHUNKED_ABOVE`` elements (``CHUNK`` before stop 36) step in chunks. There the
package's chunked values loop (``explicit_chunked.verlet_chunked_values``, its step in the loop's
body) is timed against a copy with its step in a function of its own (``chunked_values_step``,
written here: it was slower, so the package kept its form), beside the chunked bare loop, whose
step is already one call (the generated ``force_chunks``). Since stop 36 the plain columns loop too
(``explicit.verlet_columns``, which probes and a run by columns take; its step now ``columns_step``)
against its old form, copied as it was at 674f0ae, keeping the recording's particles' columns;
for it the end states are compared:

    .venv/bin/python benchmarks/step_functions.py [--sizes 20,50] [--kinds none,all] [--updates 5e7] [--rounds 11]
"""
import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from speed import DT, cpu_model, packing, response  # noqa: E402  (benchmarks/speed.py, beside this file)

from topopt_gran.solve import compiled, recording, subnormals  # noqa: E402
from topopt_gran.solve.assembly import System  # noqa: E402
from topopt_gran.solve.integrators import explicit, explicit_chunked, make_integrator  # noqa: E402
from topopt_gran.solve.integrators.explicit import (_ended_columns, _ended_kinetic, _shared,  # noqa: E402
                                                     _total_kinetic, _verlet_end, _verlet_predict, record_row)


# --- the loops as at 83fcfaa: a step's work in the loop's body ----------------------------------
def verlet_bare(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, n_steps):
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    if n_steps == 0:
        return
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_steps):
        force(Ux, datas, out)  # noqa: F821  (the generated module's)
        _verlet_end(r == n_steps - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


def verlet_columns(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, cols, U, V, A, PE):
    """``explicit.verlet_columns`` as it was to stop 35 (its step in the loop's body)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = U.shape[0]
    if n_rows == 0:
        return 0
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_rows):
        PE[r] = force(Ux, datas, out)  # noqa: F821
        _ended_columns(r, cols, u, v, f, M_inf, c_v1, U, V, A)
        _verlet_end(r == n_rows - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)
    return n_rows


def verlet_values(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, dofs, mass, edatas, offsets, ebuf,
                  pair_element, pair_item, pair_share, totals, S):
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = S.shape[0]
    if n_rows == 0:
        return 0
    with_totals = totals.shape[0] > 0
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_rows):
        pe = 0.0
        if with_totals:
            pe = force(Ux, datas, out)  # noqa: F821
        else:
            force_without_energy(Ux, datas, out)  # noqa: F821
        _ended_kinetic(r, dofs, mass, v, f, M_inf, c_v1, S)
        energies(Ux, edatas, offsets, ebuf)  # noqa: F821
        _shared(r, pair_element, pair_item, pair_share, ebuf, S)
        if with_totals:
            energy = _total_kinetic(v, f, M, M_inf, c_v1) + pe
            for c in range(totals.shape[0]):
                S[r, totals[c]] = energy
        _verlet_end(r == n_rows - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)
    return n_rows


def chunked_values_step(r, last, Ux, datas, offsets, ptr, runs, out, u, v, a, M_inf, c_a, c_v0, c_v1, dt, f, dofs,
                        mass, edatas, eoffsets, ebuf, pair_element, pair_item, pair_share, S):
    more = not last
    force_chunks(Ux, datas, offsets, out, ptr, runs, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more)  # noqa: F821
    record_row(r, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, eoffsets, ebuf, pair_element, pair_item, pair_share, S)
    chunk_end(ptr.shape[0] - 2, Ux, out, ptr, runs, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more)  # noqa: F821
    return 0


def chunked_values_own(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, offsets, ptr, runs, out, dofs, mass,
                       edatas, eoffsets, ebuf, pair_element, pair_item, pair_share, totals, S):
    """``explicit_chunked.verlet_chunked_values`` with its step in ``chunked_values_step``."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = S.shape[0]
    if n_rows == 0:
        return 0
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_rows):
        chunked_values_step(r, r == n_rows - 1, Ux, datas, offsets, ptr, runs, out, u, v, a, M_inf, c_a, c_v0, c_v1,
                            dt, f, dofs, mass, edatas, eoffsets, ebuf, pair_element, pair_item, pair_share, S)
    return n_rows


def chunked_loops(system, plan, consts, steps):
    """``{(loop, form): run(u, v, a, out, S, steps)}`` of a scene that steps in chunks."""
    import dataclasses

    cs = explicit_chunked.chunked(system, explicit_chunked.CHUNK, plan.reads)
    vc = dataclasses.replace(cs, kernels=dataclasses.replace(cs.kernels, energy=plan.energy_kernels))
    bare_cs = explicit_chunked.chunked(system, explicit_chunked.CHUNK)
    old = explicit_chunked.values_loop(vc)
    new = compiled._generate(vc.kernels, (explicit_chunked.chunk_end, explicit.record_row, chunked_values_step,
                                          chunked_values_own), None).chunked_values_own
    bare = explicit_chunked.chunked_loop(bare_cs)

    def values(loop):
        return lambda u, v, a, out, S, n: loop(u, v, a, system.M, *consts, cs.datas, cs.offsets, cs.ptr, cs.runs, out,
                                               *plan.loop_data, S)

    return {("bare", "one call"): lambda u, v, a, out, S, n: bare(u, v, a, system.M, *consts, bare_cs.datas,
                                                                  bare_cs.offsets, bare_cs.ptr, bare_cs.runs, out, n),
            ("values", "in the body"): values(old), ("values", "own function"): values(new)}


def plain_loops(system, plan, consts, steps):
    """``{(loop, form): run(u, v, a, out, S, steps)}`` of a scene that steps with the plain loops."""
    cs, rc = system.compiled, plan.compiled(system)
    forms = {("bare", "in the body"): compiled._generate(cs.kernels, (verlet_bare,), None).verlet_bare,
             ("bare", "own function"): explicit.bare_loop(cs),
             ("values", "in the body"): compiled._generate(rc.kernels, (verlet_values,), None).verlet_values,
             ("values", "own function"): explicit.values_loop(rc),
             ("columns", "in the body"): compiled._generate(cs.kernels, (verlet_columns,), None).verlet_columns,
             ("columns", "own function"): explicit.columns_loop(cs)}
    cols = np.ascontiguousarray(plan.reads[:, None] * system.dim + np.arange(system.dim)).ravel().astype(np.int64)

    def run(key, loop):
        if key[0] == "bare":
            return lambda u, v, a, out, S, n: loop(u, v, a, system.M, *consts, cs.datas, out, n)
        if key[0] == "columns":  # the recording's particles' columns (what a run by columns keeps)
            U, V, A = (np.empty((steps, len(cols))) for _ in range(3))
            PE = np.empty(steps)
            return lambda u, v, a, out, S, n: loop(u, v, a, system.M, *consts, cs.datas, out, cols, U, V, A, PE)
        return lambda u, v, a, out, S, n: loop(u, v, a, system.M, *consts, cs.datas, out, *plan.loop_data, S)

    return {key: run(key, loop) for key, loop in forms.items()}


def measure(n: int, kind: str, updates: float, rounds: int) -> None:
    pk = packing(n, kind)
    system = System(pk.scene)
    n_elements = sum(len(bg.group) for bg in system.groups)
    steps = max(20, int(updates / n_elements))
    integ = make_integrator("verlet")
    dt = DT["verlet"]
    s = integ.init(system, np.zeros(system.ndof), pk.scene.velocity0.ravel().astype(float))
    obs = response(pk)
    obs.start(system, steps, dt)
    plan = recording.plan(system, [obs])
    consts = explicit.verlet_constants(integ, system, dt)
    chunked = explicit_chunked.pays(system) and plan.reads is not None
    loops = (chunked_loops if chunked else plain_loops)(system, plan, consts, steps)
    S = {key: np.empty((steps, plan.n_items)) for key in loops}

    def run(key):
        u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
        out = np.zeros((system.n, system.dim))
        t0 = time.perf_counter()
        loops[key](u, v, a, out, S[key], steps)
        return time.perf_counter() - t0, u

    best, ends = {}, {}
    for _ in range(rounds):
        for key in loops:
            t, ends[key] = run(key)
            best[key] = min(best.get(key, np.inf), t / steps * 1e6)
    first = next(iter(loops))
    same = (all(np.array_equal(ends[k], ends[first]) for k in loops)
            and np.array_equal(S["values", "in the body"], S["values", "own function"]))
    print(f"{n}x{n} {kind}: {system.n} bodies, {n_elements} elements, {plan.n_items} items recorded, {steps} steps, "
          f"{'in chunks' if chunked else 'plain loops'}; the same states and values, bit for bit: {same}")
    for (loop, form), us in best.items():
        print(f"  {loop:<7} {form:<13} {us:8.3f} us/step")
    bare_new = best.get(("bare", "own function"), best.get(("bare", "one call")))
    bare_old = best.get(("bare", "in the body"), bare_new)
    if ("bare", "in the body") in best:
        print(f"  bare: in the body / own function {bare_old / bare_new:.3f}")
    print(f"  values: in the body / own function {best['values', 'in the body'] / best['values', 'own function']:.3f}")
    if ("columns", "in the body") in best:
        print(f"  columns: in the body / own function "
              f"{best['columns', 'in the body'] / best['columns', 'own function']:.3f}")
    print(f"  recording's cost over the bare loop: in the body {best['values', 'in the body'] / bare_old - 1:.1%}, "
          f"own functions {best['values', 'own function'] / bare_new - 1:.1%}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,50")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--updates", type=float, default=5e7, help="element updates per timed run (as speed.py)")
    ap.add_argument("--rounds", type=int, default=11)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} ({cpu_model()})")
    for n in (int(x) for x in args.sizes.split(",")):
        for kind in args.kinds.split(","):
            measure(n, kind, args.updates, args.rounds)


if __name__ == "__main__":
    with subnormals.flushed():  # a run's arithmetic (``Integrator.run_scope``)
        main()
