"""One optimisation run of a problem: the optimiser, then the post-processing, written to its run
directory (``result.json``, the pictures, the VTK files) under the run lock."""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from topopt_gran.io.files import load_design, to_jsonable
from topopt_gran.io.lock import RunLock
from topopt_gran.optim.state import writable_dir, write_json_atomic
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.observers import Snapshots
from topopt_gran.solve.simulate import step_count
from topopt_gran.studies.defaults import DEFAULT_OPTIMIZER
from topopt_gran.studies.pictures import write_pictures
from topopt_gran.studies.postprocess import postprocess
from topopt_gran.studies.prepare import attach_screen, checked_optimizer, optimization_problem, population_workers, run_criterion

log = logging.getLogger(__name__)


def optimize(problem: str, optimizer: str | None = None, overrides: dict | None = None,
             max_iter: int | None = None, seed: int | None = None, out: str | os.PathLike = "out/optimize",
             resume: bool = False, integrator: str | None = None, options: dict | None = None,
             progress: bool = True, overwrite: bool = False, pictures: bool = True, _cache: dict | None = None,
             scheduler: str | None = None, workers: int | None = None, criterion: str | None = None,
             x0=None, integrator_options: dict | None = None) -> dict:
    """Run ``optimizer`` (default: the one the problem recommends, ``OptimizationSpec.optimizer``,
    else :data:`DEFAULT_OPTIMIZER`) on ``problem``, write the run directory, return ``result.json``'s
    content.

    ``integrator_options``: the integrator's options over the problem's (``--integrator-option``).
    ``criterion``: what the run minimises (:func:`run_criterion`). ``x0``: the start design (an
    array, a ``.npy`` file or a ``result.json``) instead of the problem's. ``_cache``: a dict shared
    between runs on the same problem (``compare``) so that the benchmark designs are simulated once.
    ``scheduler`` (``processes``, ``local`` or a dask address; ``inprocess``/None: no workers)
    evaluates populations and candidate batches (``f_many``: the GA, the discrete searches) on
    ``workers`` workers (default 2); gradient optimisers gain nothing. Every argument is checked and
    the problem built (nothing evaluated) before the run directory is made and locked
    (``topopt_gran.io.lock``); result.json and the pictures are written under the lock.
    """
    prob = optimization_problem(problem, overrides, integrator)
    opt = checked_optimizer(optimizer or prob.optimization.optimizer or DEFAULT_OPTIMIZER, options, seed,
                            scheduler, workers)
    opt.check_max_iter(max_iter)
    opt.check_seed(seed)
    rp = ReducedProblem(prob, integrator=integrator, criterion=run_criterion(prob, opt, criterion),
                        integrator_options=integrator_options)
    if x0 is not None:
        rp.x0 = rp.param.check(load_design(x0, rp.n))
    if getattr(opt, "needs_screen", False):
        attach_screen(rp, prob, opt.options.screen_factor)
    out = writable_dir(out)
    with RunLock(out):
        return _optimize_locked(problem, prob, rp, opt, max_iter, seed, out, resume, progress, overwrite,
                                pictures, _cache, scheduler, workers)


def _optimize_locked(problem, prob, rp, opt, max_iter, seed, out: Path, resume, progress, overwrite, pictures,
                     _cache, scheduler, workers) -> dict:
    """:func:`optimize` once its arguments are checked and ``out`` is locked."""
    with population_workers(rp, problem, scheduler, workers):
        res = opt.run(rp, max_iter=max_iter, out_dir=out, resume=resume, progress=progress, seed=seed,
                      overwrite=overwrite)
    t0 = time.perf_counter()
    snaps = None
    if pictures:
        snaps = Snapshots(every=max(1, step_count(2.0 * rp.t_end, rp.dt) // 400))  # ~400 frames for ParaView
    # post-processing takes a few forward runs (seconds to minutes): a bar over its two stages
    bar = tqdm(total=2 if pictures else 1, desc="post-processing: design and benchmark runs", unit="stage",
               disable=not progress, leave=False, mininterval=0)
    log.info("post-processing %s: the design's own forward runs and the benchmarks", out)
    result = postprocess(prob, rp, opt, res, seed, _cache if _cache is not None else {},
                         extra_observers=[snaps] if snaps else [])
    bar.update(1)
    files = {"result": str(out / "result.json"), "history": str(out / "history.csv")}
    if pictures:
        bar.set_description("post-processing: pictures and VTK")
        log.info("writing the pictures and the VTK files of %s", out)
        files.update(write_pictures(out, rp, np.asarray(res.x, float), res.history, result, snaps.result()))
        bar.update(1)
    bar.close()
    del result["cache"]
    result["files"] = files
    result["postprocess_time_s"] = time.perf_counter() - t0
    result = to_jsonable(result)
    write_json_atomic(out / "result.json", result)
    return result
