"""One GA generation (50 designs of ``hex_min_end``) in process, on 1 and on 2 workers.

The designs are the breeder GA's initial population (seeded uniform genes,
rounded to the two discrete values, the first being ``x0`` rounded), of the
default hexagonal problem (``k = 5``: 61 beads, 33 design variables), Newmark
``dt = 1e-6`` over ``t_end = 3e-3`` (3000 steps). Reported per executor:

- ``wall_s``: the batch's wall time, workers already started and warm
  (the start-up and warm-up, paid once per run, are ``setup_s``);
- ``task_s``: the sum of the tasks' own wall times measured in the workers;
- ``speedup``: the in-process wall time over ``wall_s``;
- ``core_share``: the tasks' CPU time over their wall time (1 = each worker
  had a core to itself; less = the machine was busy);
- ``overhead_per_task_s``: ``(n_workers * wall_s - task_s) / n``, the time a
  worker slot spends per task on anything but the transient (shipping,
  scheduling, idle at the end of the batch);
- ``vs_inprocess_per_task_s``: ``(n_workers * wall_s - inprocess_s) / n``:
  the same against the in-process run (also counts a worker's transient
  being slower than the parent's, e.g. two workers sharing memory bandwidth).

    .venv/bin/python benchmarks/batch.py [--n 50] [--t-end 3e-3] [--executors dask,processes]
        [--workers 1,2] [--json FILE]

The machine's load average is printed with the numbers: on a shared machine
the speed-up is bounded by the free cores, not by the 2 workers.
"""
import argparse
import json
import os
import time

import numpy as np

from topopt_gran.batch import BatchEvaluator, ProblemSpec, problem_for
from topopt_gran.optim.bga import discretise, initial_genes


def population(rp, n, seed=0):
    rng = np.random.default_rng(seed)
    genes = initial_genes(rng, rp.x0, rp.lower, rp.upper, n, include_x0=True)
    lo, hi = (np.broadcast_to(np.asarray(v, float), (rp.n,)) for v in rp.discrete_values)
    return discretise(genes, np.minimum(lo, hi), np.maximum(lo, hi))


def measure(spec, X, executor, n_workers, ref):
    t0 = time.perf_counter()
    ev = BatchEvaluator(spec, executor=executor, n_workers=n_workers)
    ev.engine().warm(spec, False)  # start the workers, build the problem, load the kernels
    setup = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        res = ev.evaluate(X)
        wall = time.perf_counter() - t0
    finally:
        ev.close()
    n = len(X)
    task = float(np.nansum(res.wall_time_s))
    cpu = float(np.nansum(res.cpu_time_s))
    return {"executor": executor, "n_workers": n_workers, "setup_s": setup, "wall_s": wall, "task_s": task,
            "mean_task_s": task / n, "task_cpu_s": cpu, "core_share": cpu / task, "n_failed": len(res.failed),
            "identical_to_inprocess": bool(np.array_equal(res.objectives, ref["objectives"])),
            "speedup": ref["wall_s"] / wall,
            "overhead_per_task_s": (n_workers * wall - task) / n,
            "vs_inprocess_per_task_s": (n_workers * wall - ref["wall_s"]) / n}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--t-end", type=float, default=3e-3)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--executors", default="dask,processes")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()

    spec = ProblemSpec("hex_min_end", {"k": a.k}, integrator="newmark", dt=1e-6, t_end=a.t_end)
    rp = problem_for(spec)
    X = population(rp, a.n)
    rp.evaluate(X[0], t_end=2e-6)  # kernels loaded, as in a warm worker
    t0 = time.perf_counter()
    objectives = np.array([rp.evaluate(x)["objective"] for x in X])
    ref = {"executor": "inprocess", "n_workers": 1, "wall_s": time.perf_counter() - t0, "objectives": objectives}
    print(f"hex_min_end k={a.k} ({rp.n} design variables), newmark dt=1e-6, t_end={a.t_end:g} "
          f"({int(round(a.t_end / 1e-6))} steps), {a.n} designs ({len({x.tobytes() for x in X})} distinct); "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"inprocess: {ref['wall_s']:.2f} s ({ref['wall_s'] / a.n * 1e3:.1f} ms per design)")
    rows = []
    for ex in a.executors.split(","):
        for w in (int(s) for s in a.workers.split(",")):
            r = measure(spec, X, ex, w, ref)
            rows.append(r)
            print(f"{ex:9s} {w} worker(s): setup {r['setup_s']:.2f} s, batch {r['wall_s']:.2f} s, "
                  f"speed-up {r['speedup']:.2f}, core share {r['core_share']:.2f}, overhead {r['overhead_per_task_s'] * 1e3:.1f} ms/task "
                  f"(vs in-process {r['vs_inprocess_per_task_s'] * 1e3:.1f} ms/task), "
                  f"identical {r['identical_to_inprocess']}, failed {r['n_failed']}")
        one = [r for r in rows if r["executor"] == ex and r["n_workers"] == 1]
        two = [r for r in rows if r["executor"] == ex and r["n_workers"] == 2]
        if one and two:
            print(f"{ex:9s} 2 vs 1 workers: speed-up {one[0]['wall_s'] / two[0]['wall_s']:.2f}")
    out = {"problem": "hex_min_end", "k": a.k, "n_var": rp.n, "t_end": a.t_end, "dt": 1e-6, "n": a.n,
           "load_average": os.getloadavg()[0], "cpu_count": os.cpu_count(),
           "inprocess_s": ref["wall_s"], "rows": rows}
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
