"""The engines that run a batch's tasks, and how the executor is chosen.

An engine has ``name``, ``n_workers``, ``warm(spec, gradients)`` (warm-up
records), ``run(func, arglist, hook, policy, on_done)`` (one final record per
task, :mod:`topopt_gran.batch.results`) and ``close()``:

- ``'inprocess'``: a plain loop here (:mod:`.inprocess`);
- ``'processes'``: a ``concurrent.futures.ProcessPoolExecutor`` (:mod:`.processes`);
- ``'dask'``: a ``dask.distributed.Client`` (:mod:`.dask`).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from topopt_gran.batch.engines.dask import Dask
from topopt_gran.batch.engines.inprocess import InProcess
from topopt_gran.batch.engines.processes import Processes
from topopt_gran.errors import InputError

EXECUTORS = ("inprocess", "processes", "dask")


def make_engine(executor: str, scheduler, n_workers: int, retries: int):
    """The engine of ``executor`` (``scheduler``: the dask one's; ``retries``: dask's own reschedules)."""
    if executor != "inprocess" and not (isinstance(n_workers, (int, np.integer)) and n_workers >= 1):
        raise InputError(f"n_workers={n_workers!r}: give at least one worker (--workers 1 or more)")
    if executor == "inprocess":
        return InProcess()
    if executor == "processes":
        return Processes(n_workers)
    if executor == "dask":
        return Dask(scheduler, n_workers, retries)
    raise InputError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")


def resolve_executor(executor: str | None, scheduler) -> tuple[str, Any]:
    """``(executor, scheduler)`` from the pair or a CLI-style ``--scheduler`` value.

    ``executor=None``: ``'dask'`` if a scheduler is given, else ``'inprocess'``.
    ``scheduler`` ``'inprocess'`` / ``'processes'`` name those executors
    (the ``--scheduler`` option of the CLI).
    """
    if isinstance(scheduler, str) and scheduler in ("inprocess", "processes"):
        if executor not in (None, scheduler):
            raise InputError(f"scheduler {scheduler!r} contradicts executor {executor!r}")
        return scheduler, None
    if executor is None:
        executor = "dask" if scheduler is not None else "inprocess"
    if executor not in EXECUTORS:
        raise InputError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
    if scheduler is not None and executor != "dask":
        raise InputError(f"a scheduler ({scheduler!r}) is only used by the dask executor, not {executor!r}")
    return executor, scheduler


__all__ = ["EXECUTORS", "Dask", "InProcess", "Processes", "make_engine", "resolve_executor"]
