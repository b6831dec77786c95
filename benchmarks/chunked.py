"""The bare Verlet loop with its force pass in chunks against the plain bare loop (issue 18, items 1 and 3).

``integrators/explicit_chunked.py`` steps each particle right after the chunk of elements that
completes its force, while its state is still in the cache; the plain loop (``explicit.verlet_bare``)
makes a force pass, then a pass over every dof. Both give the same states, bit for bit (checked
here on every scene). On `speed.py`'s square packings, per scene: us/step of the plain loop and
of the chunked one for each chunk size of ``--chunks``, the minimum over ``--repeat`` interleaved
rounds, and the ratios (plain / chunked: > 1, the chunks are faster). A run starts at rest with the
striker's velocity and lasts as `speed.py`'s (5e7 contact updates, at least 20 steps). The
default chunk size of the integrator is ``explicit_chunked.CHUNK``; scenes with at most
``explicit_chunked.CHUNKED_ABOVE`` elements step with the plain loop.

    .venv/bin/python benchmarks/chunked.py [--sizes 20,50,100,200] [--kinds none,all] [--chunks 1024,4096,16384] [--repeat 7]
        [--threads 2] [--values]

``--threads N``: the threaded bare loop (``explicit_threads``) on N threads against the same loop
with each thread's part in chunks (``explicit_chunked.threads_advance_bare``; the same bits).

``--values``: the loops that record `speed.py`'s response (the last column's energies) in the loop,
``explicit.step_values`` against ``explicit_chunked.step_values`` (which holds back the particles the
recording reads until it has read them); the same states and values, bit for bit (the states are
compared here).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes)

from topopt_gran.solve import recording  # noqa: E402
from topopt_gran.solve.integrators import explicit, explicit_chunked, explicit_threads, make_integrator  # noqa: E402


def _values_jobs(integ, system, pk, s, dt, steps, chunks) -> dict:
    """``{name: run -> last state}`` of the `dispersion` response recorded in the loop for ``steps``
    steps, by the plain values loop and by the chunked one for each chunk size (``--values``)."""
    obs = speed.response(pk)
    obs.start(system, steps, dt)
    plan = recording.plan(system, [obs])
    S = np.empty((steps, plan.n_items))
    jobs = {"plain": lambda: explicit.step_values(integ, system, s, dt, S, plan)}
    for c in chunks:
        jobs[c] = (lambda c: lambda: explicit_chunked.step_values(integ, system, s, dt, S, plan, chunk=c))(c)
    return jobs


def measure(n: int, kind: str, chunks: list[int], repeat: int, threads: int, values: bool = False) -> dict:
    pk = speed.packing(n, kind)
    system = speed.System(pk.scene)
    steps = max(20, int(5e7 / speed.n_contacts(system)))
    integ = make_integrator("verlet", threads=threads)
    s = integ.init(system, np.zeros(system.ndof), pk.scene.velocity0.ravel().astype(float))
    dt = speed.DT["verlet"]
    if values:
        jobs = _values_jobs(integ, system, pk, s, dt, steps, chunks)
    else:
        plain, cut = ((explicit.advance_bare, explicit_chunked.advance_bare) if threads == 1 else
                      (explicit_threads.threads_advance_bare, explicit_chunked.threads_advance_bare))
        jobs = {"plain": lambda: plain(integ, system, s, dt, steps)[0]}
        for c in chunks:
            jobs[c] = (lambda c: lambda: cut(integ, system, s, dt, steps, chunk=c)[0])(c)
    states = {name: job() for name, job in jobs.items()}  # compiles, and the states to compare
    same = all(np.array_equal(getattr(states["plain"], f).view(np.int64), getattr(st, f).view(np.int64))
               for st in states.values() for f in ("u", "v", "a"))
    best = {name: float("inf") for name in jobs}
    for _ in range(repeat):
        for name, job in jobs.items():
            t0 = time.perf_counter()
            job()
            best[name] = min(best[name], (time.perf_counter() - t0) / steps)
    return {"scene": f"{n}x{n} {kind}", "elements": sum(len(bg.group) for bg in system.groups),
            "us": {k: 1e6 * v for k, v in best.items()}, "same": same,
            "runs": {c: (len(explicit_chunked.chunked(system, c).runs) if threads == 1 else
                         sum(len(r) for r in explicit_chunked.chunked_parts(system, threads, c).runs)) for c in chunks}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,50,100,200")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--chunks", default="1024,4096,16384")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="N > 1: the threaded loops on N threads, each "
                                                            "thread's part in chunks against whole")
    ap.add_argument("--values", action="store_true", help="the recording loops (speed.py's response) instead "
                                                           "of the bare ones")
    args = ap.parse_args()
    if args.values and args.threads > 1:
        ap.error("--values: the recording loops run on one thread")
    chunks = [int(c) for c in args.chunks.split(",")]
    loops = "Verlet recording the dispersion response" if args.values else "bare Verlet"
    print(f"{loops} on {args.threads} thread(s), plain loop vs force pass in chunks; minimum of {args.repeat} rounds; load average "
          f"{os.getloadavg()[0]:.2f} ({speed.cpu_model()}); default chunk {explicit_chunked.CHUNK}, "
          f"chunked above {explicit_chunked.CHUNKED_ABOVE} elements")
    print(f"{'scene':>13} {'elements':>8} {'plain us':>9} " + " ".join(f"{'chunk ' + str(c):>12} {'ratio':>5}" for c in chunks)
          + "  same bits  dof ranges")
    for kind in args.kinds.split(","):
        for n in (int(x) for x in args.sizes.split(",")):
            r = measure(n, kind, chunks, args.repeat, args.threads, args.values)
            cells = " ".join(f"{r['us'][c]:>12.2f} {r['us']['plain'] / r['us'][c]:>5.2f}" for c in chunks)
            print(f"{r['scene']:>13} {r['elements']:>8} {r['us']['plain']:>9.2f} {cells}  {str(r['same']):>9}  "
                  + ",".join(str(r["runs"][c]) for c in chunks), flush=True)
    print("us: per step; ratio: plain / chunked (> 1: the chunks are faster); dof ranges: the runs of "
          "particles stepped after their chunks, per chunk size")


if __name__ == "__main__":
    with make_integrator("verlet", threads=2).run_scope():  # a threaded run's arithmetic and BLAS
        main()
