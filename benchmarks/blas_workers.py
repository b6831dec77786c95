"""OpenBLAS's idle workers against our threads: a run on both cores right after a threaded BLAS call.

After a threaded call, OpenBLAS's worker threads spin for about 0.1 s before they sleep. A limit to
one thread (threadpoolctl, what a threaded run set before) does not stop them. A threaded run, or
a gradient whose worker thread recomputes beside the sweep, that starts in that time shares both
cores with them. ``integrators.base.blas_on_the_caller`` (``scope``) sets OpenBLAS's thread count
to one, ends its workers, and on the way out gives back only the count. Against it: ``limit``,
threadpoolctl's limit alone (what a threaded run did before; the gradient's sweep did nothing),
and ``limit + stop``, the limit and the workers ended (this stop's first form: leaving, the limit
starts the workers again, and the next run waits for them to end). Timed, each a minimum and a
median over ``--repeat`` interleaved rounds:

- the bare forward of the 200 x 200 packing with every site filled on 2 threads (``speed.forward``,
  209 steps), right after another such run (back to back) and right after a 400 x 400 product
  (``A @ A``: OpenBLAS's threads);
- the gradient of issue 18's reference case (``adjoint.py``: ``grad`` after ``f``, the checkpointed
  history recomputed on the worker thread beside the sweep), after ``f`` alone and after ``f`` and
  a product.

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
    """A threaded run's scope before: BLAS limited to one thread, its spinning workers left alone."""
    with base._blas_controller().limit(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def limit_and_stop():
    """This stop's first form: the limit, and the workers ended (the limit starts them on the way out)."""
    with limit_only():
        for _, _, stop in base._openblas_pools():
            stop()
        yield


SCOPES = {"scope": base.blas_on_the_caller, "limit": limit_only, "limit + stop": limit_and_stop}


@contextlib.contextmanager
def scoped(name: str, sweep_default=None):
    """Runs with the scope ``name`` in place of ``blas_on_the_caller`` (the sweep's: ``sweep_default``
    for ``limit``, as before this stop it entered none)."""
    kept = base.blas_on_the_caller, explicit_adjoint.blas_on_the_caller
    base.blas_on_the_caller = SCOPES[name]
    explicit_adjoint.blas_on_the_caller = sweep_default if (name == "limit" and sweep_default) else SCOPES[name]
    try:
        yield
    finally:
        base.blas_on_the_caller, explicit_adjoint.blas_on_the_caller = kept


def threaded_jobs():
    pk = speed.packing(200, "all")
    system = speed.System(pk.scene)
    steps = max(20, int(5e7 / speed.n_contacts(system)))

    def run(scope: str, after_product: bool):
        def job():
            with scoped(scope):
                if after_product:
                    PRODUCT @ PRODUCT
                else:
                    speed.forward(system, pk.scene, steps, threads=2)  # the run before, back to back
                return speed.forward(system, pk.scene, steps, threads=2)
        return job

    speed.forward(system, pk.scene, steps, threads=2)
    return {f"{scope}, {case}": run(scope, case == "after a product")
            for case in ("back to back", "after a product") for scope in SCOPES}


def gradient_jobs():
    rp = reference.problem(reference.REF_T_END, "verlet", "auto", mirror=False)
    warm = reference.problem(40 * reference.DT["verlet"], "verlet", "auto", mirror=False)
    warm.f(warm.x0)
    warm.grad(warm.x0)
    count = [0]

    def run(scope: str, after_product: bool):
        def job():
            count[0] += 1
            x = (0.98 - 0.002 * count[0]) * rp.x0  # a new design each time: nothing cached
            with scoped(scope, sweep_default=contextlib.nullcontext):
                rp.f(x)
                if after_product:
                    PRODUCT @ PRODUCT
                t0 = time.perf_counter()
                rp.grad(x)
                return time.perf_counter() - t0
        return job

    return {f"{scope}, {case}": run(scope, case == "after a product")
            for case in ("after f", "after a product") for scope in ("scope", "limit")}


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
    for title, jobs, base_case in (("200x200 all, bare forward on 2 threads, s", threaded_jobs(), "scope, back to back"),
                                   ("reference gradient (grad after f, worker beside the sweep), s", gradient_jobs(),
                                    "scope, after f")):
        times = timed(jobs, args.repeat)
        ref = min(times[base_case])
        print(title)
        for name, t in times.items():
            print(f"  {name:32s} min {min(t):.4f}  median {np.median(t):.4f}  min / {base_case}'s {min(t) / ref:.2f}")


if __name__ == "__main__":
    main()
