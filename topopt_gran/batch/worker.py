"""What runs inside a worker: the warm-up, a design's task, and any task turned into its record."""
from __future__ import annotations

import os
import socket
import time
from typing import Callable

import numpy as np

from topopt_gran import elements  # noqa: F401  (the element kernels' modules, loaded by the warm-up)
from topopt_gran.batch.results import task_record
from topopt_gran.batch.retry import retryable
from topopt_gran.batch.spec import ProblemSpec, problem_for
from topopt_gran.errors import InstabilityError
from topopt_gran.model import lattice
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve import integrators  # noqa: F401  (the integrators' kernels, loaded by the warm-up)
from topopt_gran.solve.simulate import simulate

#: (spec key, gradients) already warmed in this process
_WARMED: set = set()


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def warm_worker(spec: ProblemSpec | None = None, gradients: bool = False) -> dict:
    """Build ``spec``'s problem and run a two-step transient (loads numba's cache).

    Runs once per worker process and spec (later calls return at once).
    Never raises: a problem that cannot be built is reported by the tasks.
    """
    t0 = time.perf_counter()
    key = (None if spec is None else spec.key(), bool(gradients))
    out = {"worker": worker_name(), "warmed": False, "error": None}
    if key in _WARMED:
        return {**out, "wall_time_s": 0.0}
    try:
        if spec is None:
            _warm_common_kernels()
        else:
            _warm_problem(spec, gradients)
        out["warmed"] = True
        _WARMED.add(key)
    except Exception as exc:  # reported per task instead
        out["error"] = f"{type(exc).__name__}: {exc}"
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def _warm_common_kernels() -> None:
    """No problem to build: a two-bead transient loads the common kernels."""
    scene = lattice.build_scene(lattice.chain_layout(2, BEAD_RADIUS, "steel"))
    scene.velocity0[0, 0] = 0.1
    simulate(scene, 2e-6, "newmark", 1e-6, energy_drift=False)


def _warm_problem(spec: ProblemSpec, gradients: bool) -> None:
    """Two steps of ``spec``'s transient (and of its adjoint if ``gradients``)."""
    rp = problem_for(spec)
    rp.evaluate(rp.x0, t_end=2 * rp.dt)
    if gradients:
        short = ReducedProblem(rp.problem, integrator=rp.integrator, dt=rp.dt, history=rp.history,
                               t_end=2 * rp.dt, integrator_options=rp.integrator_options)
        short.f(short.x0)
        short.grad(short.x0)


def design_task(spec: ProblemSpec, x: np.ndarray, gradients: bool = False) -> dict:
    """One design on a worker: objective (forward only, as ``rp.evaluate``) or ``f`` and ``grad``."""
    rp = problem_for(spec)
    if gradients:
        f = float(rp.f(x))
        g = rp.grad(x)
    else:
        f, g = float(rp.evaluate(x)["criterion"]), None
    if not np.isfinite(f):
        raise InstabilityError(f"non-finite objective {f}")
    if g is not None and not np.isfinite(g).all():
        raise InstabilityError(f"non-finite gradient ({int((~np.isfinite(g)).sum())} components)")
    return {"objective": f, "gradient": g, "fingerprint": rp.fingerprint}


def run_task(func: Callable, args: tuple, hook: Callable | None, index: int, attempt: int) -> dict:
    """Run one task, turning an exception into a ``'failed'`` record (runs in the worker).

    ``hook(index, attempt)`` runs first (fault injection and instrumentation).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        if hook is not None:
            hook(index, attempt)
        value = func(*args)
    except Exception as exc:  # reported per task, the batch goes on
        return task_record(index, attempt, worker_name(), error=f"{type(exc).__name__}: {exc}",
                           retry=retryable(exc), wall_time_s=time.perf_counter() - t0,
                           cpu_time_s=time.process_time() - c0)
    return task_record(index, attempt, worker_name(), value=value, wall_time_s=time.perf_counter() - t0,
                       cpu_time_s=time.process_time() - c0)
