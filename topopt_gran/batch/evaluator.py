"""Batches on an engine: :func:`map_tasks` (any function), :class:`BatchEvaluator` and
:func:`evaluate_many` (designs of one problem), :func:`attach_batch` (the GA's hook)."""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from topopt_gran.batch.engines import InProcess, make_engine, resolve_executor
from topopt_gran.batch.results import BatchResult, TaskResults
from topopt_gran.batch.retry import RetryPolicy
from topopt_gran.batch.spec import ProblemSpec, problem_for
from topopt_gran.batch.worker import design_task
from topopt_gran.errors import InputError


def run_on(engine, func: Callable, arglist: list, hook: Callable | None, retries: int, warm: ProblemSpec | None,
           gradients: bool = False, on_done: Callable | None = None, t_start: float | None = None) -> TaskResults:
    """Warm ``engine`` for ``warm``'s problem, run ``func`` over ``arglist``, collect the records."""
    t_start = time.perf_counter() if t_start is None else t_start
    t0 = time.perf_counter()
    engine.warm(warm, gradients)
    t_setup = time.perf_counter() - t0
    records = engine.run(func, arglist, hook, RetryPolicy(retries), on_done)
    return TaskResults.collect(records, engine.name, engine.n_workers, time.perf_counter() - t_start, t_setup)


def map_tasks(func: Callable, arglist: Sequence[tuple], executor: str | None = None, scheduler=None,
              retries: int = 1, n_workers: int = 2, before_task: Callable | None = None,
              warm: ProblemSpec | None = None, on_done: Callable | None = None) -> TaskResults:
    """``func(*args)`` for each tuple of ``arglist`` (``func`` picklable: a module-level function).

    Same executors, failure records and retries as :func:`evaluate_many`.
    ``on_done(index, record)`` is called here, in this process, as each task's
    final record arrives (``sweep`` writes its rows as they finish).
    """
    executor, scheduler = resolve_executor(executor, scheduler)
    arglist = [tuple(a) for a in arglist]
    t_start = time.perf_counter()
    if len(arglist) < 2:
        executor = "inprocess"
    engine = make_engine(executor, scheduler, n_workers, retries)
    try:
        return run_on(engine, func, arglist, before_task, retries, warm, on_done=on_done, t_start=t_start)
    finally:
        engine.close()


class BatchEvaluator:
    """Evaluates batches of designs of one :class:`ProblemSpec` on a persistent set of workers.

    The pool or cluster is started on first use and kept until :meth:`close`
    (or the end of a ``with`` block), so GA generations reuse warm workers.
    ``min_batch``: batches smaller than this run in this process.
    ``fingerprint``: if given, each result's problem fingerprint must match
    (the worker rebuilt the same problem).
    """

    def __init__(self, spec: ProblemSpec, executor: str | None = None, scheduler=None, n_workers: int = 2,
                 retries: int = 1, min_batch: int = 2, fingerprint: str | None = None):
        self.spec = spec
        self.executor, self.scheduler = resolve_executor(executor, scheduler)
        self.n_workers, self.retries, self.min_batch = int(n_workers), int(retries), int(min_batch)
        self.fingerprint = fingerprint
        self._engine = None
        self._local = None
        self.last_result: BatchResult | None = None

    def engine(self):
        if self._engine is None:
            self._engine = make_engine(self.executor, self.scheduler, self.n_workers, self.retries)
        return self._engine

    def _engine_for(self, n: int):
        """This process for a small batch (or the in-process executor), else the workers."""
        if n < self.min_batch or self.executor == "inprocess":
            if self._local is None:
                self._local = InProcess()
            return self._local
        return self.engine()

    def evaluate(self, designs, gradients: bool = False, before_task: Callable | None = None) -> BatchResult:
        """Objective (and gradient) of each row of ``designs``.

        ``before_task(index, attempt)``: called in the worker before each task
        (fault injection and instrumentation; must be picklable).
        """
        t_start = time.perf_counter()
        X = [np.array(x, dtype=float) for x in designs]
        tasks = run_on(self._engine_for(len(X)), design_task, [(self.spec, x, bool(gradients)) for x in X],
                       before_task, self.retries, self.spec, gradients, t_start=t_start)
        self._check_fingerprints(tasks.values)
        self.last_result = BatchResult.of_designs(tasks, gradients)
        return self.last_result

    def _check_fingerprints(self, values) -> None:
        for v in values:
            if v is not None and self.fingerprint is not None and v["fingerprint"] != self.fingerprint:
                raise InputError(f"a worker rebuilt a different problem (fingerprint {v['fingerprint']} "
                                 f"instead of {self.fingerprint}); the spec {self.spec} does not rebuild it")

    def f_many(self, rp, X) -> np.ndarray:
        """``ReducedProblem.f_many`` with this evaluator attached: objectives, ``inf`` where a design failed.

        Adds one forward analysis per design to ``rp.n_forward``.
        """
        res = self.evaluate(np.asarray(X, dtype=float).reshape(len(X), -1))
        rp.n_forward += len(res.status)
        return res.objectives_or_inf()

    def close(self) -> None:
        if self._engine is not None:
            self._engine.close()
            self._engine = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def evaluate_many(problem_spec: ProblemSpec, designs, gradients: bool = False, executor: str | None = None,
                  scheduler=None, retries: int = 1, n_workers: int = 2, min_batch: int = 2,
                  before_task: Callable | None = None) -> BatchResult:
    """Objective (and gradient) of each design of ``problem_spec``; see :mod:`topopt_gran.batch`.

    Starts and stops its own workers; for repeated batches keep a
    :class:`BatchEvaluator` (or pass a dask ``Client`` as ``scheduler``).
    """
    if not isinstance(problem_spec, ProblemSpec):
        raise InputError(f"evaluate_many needs a ProblemSpec, not {type(problem_spec).__name__}")
    with BatchEvaluator(problem_spec, executor, scheduler, n_workers, retries, min_batch) as ev:
        return ev.evaluate(designs, gradients, before_task)


def attach_batch(rp, executor: str | None = None, scheduler=None, n_workers: int = 2, retries: int = 1,
                 spec: ProblemSpec | None = None, name_or_path: str | None = None,
                 min_batch: int = 2) -> BatchEvaluator:
    """Make ``rp.f_many`` (the GA's population evaluation) run on a batch evaluator; returns it.

    ``spec`` defaults to :meth:`ProblemSpec.from_reduced` (``name_or_path``
    for a problem built from a module file). Use as a context manager to
    stop the workers and detach afterwards::

        with attach_batch(rp, scheduler=args.scheduler, name_or_path=args.problem):
            BreederGA().run(rp, ...)
    """
    if spec is None:
        spec = ProblemSpec.from_reduced(rp, name_or_path)
    elif problem_for(spec).fingerprint != rp.fingerprint:  # built once here, reused for small batches
        raise InputError(f"the spec {spec} builds a problem with fingerprint {problem_for(spec).fingerprint}, "
                         f"not this problem's {rp.fingerprint}")
    ev = _AttachedEvaluator(rp, spec, executor, scheduler, n_workers, retries, min_batch,
                            fingerprint=rp.fingerprint)
    rp.batch = ev
    return ev


class _AttachedEvaluator(BatchEvaluator):
    """A :class:`BatchEvaluator` that detaches itself from ``rp`` when closed."""

    def __init__(self, rp, *args, **kw):
        super().__init__(*args, **kw)
        self.rp = rp

    def close(self) -> None:
        super().close()
        if getattr(self.rp, "batch", None) is self:
            self.rp.batch = None
