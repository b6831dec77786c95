"""One record per task (ok or failed, one shape for every engine) and the results of a batch."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


def task_record(index: int, attempt: int, worker: str | None, value=None, error: str | None = None,
                retry: bool = False, wall_time_s: float = float("nan"), cpu_time_s: float = float("nan")) -> dict:
    """A task's record: ``status`` ``'ok'`` (no ``error``) or ``'failed'`` with ``"Type: message"``;
    ``retry`` says whether the failure may pass on another attempt (see :mod:`.retry`)."""
    return {"index": index, "attempt": attempt, "worker": worker, "status": "ok" if error is None else "failed",
            "value": value, "error": error, "retry": retry, "wall_time_s": wall_time_s, "cpu_time_s": cpu_time_s}


def lost_record(index: int, attempt: int, exc: BaseException, retry: bool = True) -> dict:
    """The record of a task whose worker was lost (died, or the connection to it failed)."""
    return task_record(index, attempt, None, error=f"lost worker: {type(exc).__name__}: {exc}", retry=retry)


def report(on_done: Callable | None, index: int, record: dict) -> dict:
    """A task's final record; ``on_done(index, record)`` sees it as soon as it is known (``sweep``)."""
    if on_done is not None:
        on_done(index, record)
    return record


@dataclass
class TaskResults:
    """One record per task of :func:`~topopt_gran.batch.evaluator.map_tasks` (in input order)."""

    values: list
    status: list  # 'ok' | 'failed'
    errors: list  # None or "Type: message"
    wall_time_s: np.ndarray  # per task, measured in the worker (nan: lost)
    attempts: list
    workers: list
    executor: str
    n_workers: int
    total_wall_time_s: float
    setup_time_s: float = 0.0  # starting workers, shipping and warming up
    cpu_time_s: np.ndarray = None  # per task, CPU time of the worker process (nan: lost)

    @classmethod
    def collect(cls, records, executor, n_workers, t_total, t_setup) -> "TaskResults":
        return cls(values=[r["value"] for r in records], status=[r["status"] for r in records],
                   errors=[r["error"] for r in records],
                   wall_time_s=np.array([r["wall_time_s"] for r in records], dtype=float),
                   attempts=[r["attempt"] for r in records], workers=[r["worker"] for r in records],
                   executor=executor, n_workers=n_workers, total_wall_time_s=t_total, setup_time_s=t_setup,
                   cpu_time_s=np.array([r["cpu_time_s"] for r in records], dtype=float))

    @property
    def ok(self) -> np.ndarray:
        return np.array([s == "ok" for s in self.status], dtype=bool)

    @property
    def failed(self) -> list[int]:
        """Indices of the failed tasks."""
        return [i for i, s in enumerate(self.status) if s != "ok"]

    def tasks(self) -> list[dict]:
        return [{"index": i, "status": s, "error": e, "wall_time_s": float(t), "attempts": a, "worker": w}
                for i, (s, e, t, a, w) in enumerate(zip(self.status, self.errors, self.wall_time_s,
                                                        self.attempts, self.workers))]


@dataclass
class BatchResult(TaskResults):
    """:func:`~topopt_gran.batch.evaluator.evaluate_many`: per design objective (nan if failed) and
    gradient (rows; nan if failed)."""

    objectives: np.ndarray = None
    gradients: np.ndarray | None = None

    @classmethod
    def of_designs(cls, tasks: TaskResults, gradients: bool) -> "BatchResult":
        """The objectives (and gradients) of :func:`~topopt_gran.batch.worker.design_task` records."""
        n = len(tasks.values)
        objectives = np.full(n, np.nan)
        grads = None
        for i, v in enumerate(tasks.values):
            if v is None:
                continue
            objectives[i] = v["objective"]
            if gradients:
                if grads is None:
                    grads = np.full((n, len(v["gradient"])), np.nan)
                grads[i] = v["gradient"]
        return cls(**{k: getattr(tasks, k) for k in TaskResults.__dataclass_fields__},
                   objectives=objectives, gradients=grads)

    def objectives_or_inf(self) -> np.ndarray:
        return np.where(self.ok, self.objectives, np.inf)

    def summary(self) -> dict:
        return {"executor": self.executor, "n_workers": self.n_workers, "n": len(self.status),
                "n_failed": len(self.failed), "total_wall_time_s": self.total_wall_time_s,
                "setup_time_s": self.setup_time_s, "task_wall_time_s": float(np.nansum(self.wall_time_s)),
                "failures": {i: self.errors[i] for i in self.failed}}
