"""OpenBLAS's idle workers against our threads: a run on both cores right after a threaded BLAS call.

After a threaded call, OpenBLAS's worker threads spin for about 0.1 s before they sleep. A limit to
one thread (threadpoolctl, what a threaded run set before) does not stop them. A threaded run, or
a gradient whose worker thread recomputes beside the sweep, that starts in that time shares both
cores with them. ``integrators.base.blas_on_the_caller`` stops them as such a run begins. Timed here,
each a minimum and a median over ``--repeat`` interleaved rounds:

- the bare forward of the 200 x 200 packing with every site filled on 2 threads (``speed.forward``,
  209 steps): alone, right after a 400 x 400 product (``A @ A``: OpenBLAS's threads), and the same
  with the scope's stop left out (only the limit, as before);
- the gradient of issue 18's reference case (``adjoint.py``: ``grad`` after ``f``, the checkpointed
  history recomputed on the worker thread beside the sweep): alone, after ``f`` and a product, and
  the same with the stop left out.

    .venv/bin/python benchmarks/blas_workers.py [--repeat 7]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import adjoint as reference  # noqa: E402  (issue 18's gradient case)
import speed  # noqa: E402

from topopt_gran.solve.integrators import base, explicit_adjoint  # noqa: E402

PRODUCT = np.random.default_rng(0).random((400, 400))


@contextlib.contextmanager
def limit_only():
    """The scope as it was before: BLAS limited to one thread, its spinning workers left alone."""
    with base._blas_controller().limit(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def without_the_stop():
    kept = base.blas_on_the_caller, explicit_adjoint.blas_on_the_caller
    base.blas_on_the_caller = explicit_adjoint.blas_on_the_caller = limit_only
    try:
        yield
    finally:
        base.blas_on_the_caller, explicit_adjoint.blas_on_the_caller = kept


def threaded_jobs():
    pk = speed.packing(200, "all")
    system = speed.System(pk.scene)
    steps = max(20, int(5e7 / speed.n_contacts(system)))

    def run(after_product: bool, stop: bool):
        def job():
            if after_product:
                PRODUCT @ PRODUCT
            with contextlib.nullcontext() if stop else without_the_stop():
                return speed.forward(system, pk.scene, steps, threads=2)
        return job

    run(False, True)()
    return {"alone": run(False, True), "after a product": run(True, True),
            "after a product, no stop": run(True, False)}


def gradient_jobs():
    rp = reference.problem(reference.REF_T_END, "verlet", "auto", mirror=False)
    warm = reference.problem(40 * reference.DT["verlet"], "verlet", "auto", mirror=False)
    warm.f(warm.x0)
    warm.grad(warm.x0)
    count = [0]

    def run(after_product: bool, stop: bool):
        def job():
            count[0] += 1
            x = (0.98 - 0.002 * count[0]) * rp.x0  # a new design each time: nothing cached
            rp.f(x)
            if after_product:
                PRODUCT @ PRODUCT
            with contextlib.nullcontext() if stop else without_the_stop():
                t0 = time.perf_counter()
                rp.grad(x)
                return time.perf_counter() - t0
        return job

    return {"alone": run(False, True), "after a product": run(True, True),
            "after a product, no stop": run(True, False)}


def timed(jobs: dict, repeat: int) -> dict:
    times = {name: [] for name in jobs}
    for _ in range(repeat):
        for name, job in jobs.items():
            times[name].append(job())
    return times


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    print(f"a run on both cores after a threaded BLAS call; minimum and median of {args.repeat} rounds "
          f"({speed.cpu_model()}; load average {os.getloadavg()[0]:.2f})")
    for title, jobs in (("200x200 all, bare forward on 2 threads, s", threaded_jobs()),
                        ("reference gradient (grad after f, worker beside the sweep), s", gradient_jobs())):
        times = timed(jobs, args.repeat)
        alone = min(times["alone"])
        print(title)
        for name, t in times.items():
            print(f"  {name:26s} min {min(t):.4f}  median {np.median(t):.4f}  min / alone {min(t) / alone:.2f}")


if __name__ == "__main__":
    main()
