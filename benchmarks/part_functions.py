"""The threaded bare loops with each part's work inside the parallel loop's body, against the
package's form, where it is a serial function of its own (issue 18, item 6; stop 35).

numba compiles the body of a ``prange`` loop into a function of its own (a gufunc). Until stop 35
the generated ``force_parts`` and ``force_parts_chunked`` (``topopt_gran/solve/compiled.py``)
called the element kernels and the dof ranges right in that body, and the plain one summed each
part's potential energy, which the bare loop never reads. Now the body only calls
``part_<t>`` / ``part_chunks_<t>``, serial functions holding the same calls, and the bare loop's
parts sum no energy. This script generates both forms for the same partitioned system (the old
one with the generators as they were, written out below) and times them on one and on two
threads, interleaved with the serial loop a one-thread run uses (``explicit_chunked``'s, in chunks,
on these sizes). Every form steps the same states bit for bit (checked). Minimum of
``--rounds`` rounds, us per step. Then the state's renumbering into the partition's order and
back, which every threaded run pays once: numpy's fancy indexing (the form before stop 35) against
``explicit_threads``' compiled, threaded copies, in ms:

    .venv/bin/python benchmarks/part_functions.py [--sizes 200] [--kinds none,all] [--steps 400] [--rounds 7]
"""
import argparse
import inspect
import os
import sys
import time

import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from speed import DT, packing  # noqa: E402  (benchmarks/speed.py, beside this file)

from topopt_gran.solve import compiled  # noqa: E402
from topopt_gran.solve.assembly import System  # noqa: E402
from topopt_gran.solve.integrators import explicit, explicit_chunked, explicit_threads, make_integrator  # noqa: E402


# --- the generators as at 181da02: each part's work inside the parallel loop's body ---------------
def inline_parts_source(kernels, then=None) -> str:
    extra = list(inspect.signature(then).parameters)[3:] if then is not None else []
    lines = ["@_jit", f"def force_parts({', '.join(['U', 'datas', 'out', 'energies', *extra])}):"]
    for t, part in enumerate(kernels.arity):
        for i, n in enumerate(part):
            lines += [f"    d_{t}_{i}_{k} = datas[{t}][{i}][{k}]" for k in range(n)]
    lines += [f"    for t in prange({len(kernels.parts)}):", "        total = 0.0"]
    for t, part in enumerate(kernels.arity):
        lines.append(f"        {'if' if t == 0 else 'elif'} t == {t}:")
        for i, n in enumerate(part):
            args = ", ".join(f"d_{t}_{i}_{k}" for k in range(n))
            lines.append(f"            total += part_kernel_{t}_{i}(U, {args}, out)")
    lines.append("        energies[t] = total")
    if then is not None:
        lines.append(f"        {then.__name__}({', '.join(['t', 'U', 'out', *extra])})")
    return "\n".join(lines)


def inline_parts_chunks_source(kernels, then) -> str:
    after = list(inspect.signature(then).parameters)[5:]
    lines = ["@_jit", f"def force_parts_chunked({', '.join(['U', 'datas', 'offsets', 'ptrs', 'runss', 'out', *after])}):"]
    for t, part in enumerate(kernels.sliced):
        lines += [f"    p_{t} = ptrs[{t}]", f"    r_{t} = runss[{t}]"]
        lines += compiled._unpack_chunks(t, part, f"datas[{t}]", f"offsets[{t}]", "    ")
    lines.append(f"    for t in prange({len(kernels.parts)}):")
    for t, part in enumerate(kernels.sliced):
        lines.append(f"        {'if' if t == 0 else 'elif'} t == {t}:")
        lines += compiled._chunk_loops(t, part, lambda i, t=t: f"part_kernel_{t}_{i}",
                                       f"{then.__name__}({', '.join(['q', 'U', 'out', f'p_{t}', f'r_{t}', *after])})",
                                       "            ")
    lines.append("    return 0.0")
    return "\n".join(lines)


def generated_with(kernels, templates, **generators):
    """The loop module for ``kernels``, in memory, with ``compiled``'s generators replaced."""
    saved = {name: getattr(compiled, name) for name in generators}
    try:
        for name, gen in generators.items():
            setattr(compiled, name, gen)
        return compiled._generate(kernels, templates, None)
    finally:
        for name, gen in saved.items():
            setattr(compiled, name, gen)


def loops(system, chunked: bool):
    """``{form: run(u, v, a, steps)}`` of the threaded bare loop, each on the renumbered state."""
    integ = make_integrator("verlet", threads=2)
    ps = explicit_threads.partitioned(system, 2)
    consts = explicit._coefficients(integ, DT["verlet"])
    out = np.zeros((system.n, system.dim))
    if chunked:
        pc = explicit_chunked.chunked_parts(system, 2, explicit_chunked.CHUNK)
        templates = (explicit_chunked.chunk_end, explicit_chunked.verlet_threads_chunked_bare)
        forms = {"in the body": generated_with(pc.kernels, templates, _parts_chunks_source=inline_parts_chunks_source),
                 "own functions": compiled._generate(pc.kernels, templates, None)}
        return {name: (lambda u, v, a, n, m=m: m.verlet_threads_chunked_bare(
            u, v, a, ps.M, ps.M_inf, *consts, ps.rest_datas, pc.datas, pc.offsets, pc.ptrs, pc.runs, out, n))
            for name, m in forms.items()}, ps
    templates = (explicit_threads.part_end, explicit_threads.verlet_threads_bare)
    forms = {"in the body": generated_with(ps.kernels, templates, _parts_source=inline_parts_source),
             "own functions": compiled._generate(ps.kernels, templates, None)}
    return {name: (lambda u, v, a, n, m=m: m.verlet_threads_bare(
        u, v, a, ps.M, ps.M_inf, *consts, ps.rest_datas, ps.part_datas, ps.bounds, out, n))
        for name, m in forms.items()}, ps


def measure(n: int, kind: str, steps: int, rounds: int) -> None:
    scene = packing(n, kind).scene
    system = System(scene)
    serial_integ = make_integrator("verlet")
    s = serial_integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
    chunked = explicit_chunked.pays(system, 2)
    forms, ps = loops(system, chunked)
    best, ends = {}, {}

    def serial():
        return explicit_chunked.advance_bare(serial_integ, system, s, DT["verlet"], steps)[0].u

    def threaded(run, threads):
        u, v, a = s.u[ps.dofs], s.v[ps.dofs], s.a[ps.dofs]
        numba.set_num_threads(threads)
        try:
            run(u, v, a, steps)
        finally:
            numba.set_num_threads(2)
        back = np.empty_like(u)
        back[ps.dofs] = u
        return back

    jobs = {("serial loop", 1): serial}
    for name, run in forms.items():
        for threads in (1, 2):
            jobs[name, threads] = lambda run=run, threads=threads: threaded(run, threads)
    for _ in range(rounds):
        for key, job in jobs.items():
            t0 = time.perf_counter()
            ends[key] = job()
            best[key] = min(best.get(key, np.inf), (time.perf_counter() - t0) / steps * 1e6)
    threaded_ends = [u for key, u in ends.items() if key[0] != "serial loop"]
    same = all(np.array_equal(u, threaded_ends[0]) for u in threaded_ends)
    ref = best["serial loop", 1]
    print(f"{n}x{n} {kind}: threaded parts {'in chunks' if chunked else 'plain'}, {steps} steps, "
          f"minimum of {rounds} rounds; every threaded form the same bits: {same}")
    for (name, threads), us in best.items():
        print(f"  {name:<14} {threads} thread{'s' if threads > 1 else ' '} {us:8.2f} us/step   serial loop / this {ref / us:5.3f}")
    for threads in (1, 2):
        print(f"  in the body / own functions on {threads}: {best['in the body', threads] / best['own functions', threads]:.3f}")
    renumbering(ps, s, rounds)


def renumbering(ps, s, rounds: int) -> None:
    """Milliseconds of the state's copy into the partition's numbering and back, both ways."""
    def with_numpy():
        u, v, a = s.u[ps.dofs], s.v[ps.dofs], s.a[ps.dofs]
        back = [np.empty_like(x) for x in (u, v, a)]
        for x, y in zip(back, (u, v, a)):
            x[ps.dofs] = y
        return back

    def compiled_copies():
        renumbered = explicit_threads._renumbered(ps, s)
        st = explicit_threads._state(ps, 0.0, *renumbered)
        return st.u, st.v, st.a

    best = {}
    for _ in range(rounds):
        for name, job in (("numpy", with_numpy), ("compiled", compiled_copies)):
            t0 = time.perf_counter()
            back = job()
            best[name] = min(best.get(name, np.inf), (time.perf_counter() - t0) * 1e3)
            assert all(np.array_equal(x, y) for x, y in zip(back, (s.u, s.v, s.a)))
    print(f"  renumbering there and back, ms: numpy {best['numpy']:.3f}, compiled {best['compiled']:.3f} "
          f"({numba.get_num_threads()} threads), numpy / compiled {best['numpy'] / best['compiled']:.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="200")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f}; numba threading layer after the first run below")
    for n in (int(x) for x in args.sizes.split(",")):
        for kind in args.kinds.split(","):
            measure(n, kind, args.steps, args.rounds)
    print(f"numba threading layer: {numba.threading_layer()}")


if __name__ == "__main__":
    with make_integrator("verlet", threads=2).run_scope():  # a threaded run's arithmetic and BLAS
        main()
