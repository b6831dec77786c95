"""The local-processes engine: a spawned ``ProcessPoolExecutor``, restarted when a worker dies.

At most ``n_workers`` tasks are in flight; every worker runs with one thread
(:data:`~topopt_gran.batch.environment.ONE_THREAD`) and is warmed by the pool's
initializer (restarted ones too). A task lost with a broken pool is resubmitted
as :class:`~topopt_gran.batch.retry.RetryPolicy` allows.
"""
from __future__ import annotations

import multiprocessing
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from topopt_gran.batch.environment import ONE_THREAD, environ_defaults
from topopt_gran.batch.results import lost_record, report
from topopt_gran.batch.retry import RetryPolicy
from topopt_gran.batch.worker import run_task, warm_worker


class Processes:
    name = "processes"

    def __init__(self, n_workers: int):
        self.n_workers = int(n_workers)
        self.pool = None
        self.warm_args = (None, False)

    def _start(self) -> list[dict]:
        with environ_defaults(ONE_THREAD):
            self.pool = ProcessPoolExecutor(self.n_workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=warm_worker, initargs=self.warm_args)
            # start every worker now (inside the one-thread environment) and wait for the warm-up
            futs = [self.pool.submit(warm_worker, *self.warm_args) for _ in range(self.n_workers)]
            wait(futs)
        return [f.result() for f in futs if f.exception() is None]

    def warm(self, spec, gradients) -> list[dict]:
        # a pool already running for another spec builds it lazily in each worker
        if self.pool is not None:
            return []
        self.warm_args = (spec, gradients)
        return self._start()

    def run(self, func, arglist, hook, policy: RetryPolicy, on_done=None) -> list[dict]:
        if self.pool is None:
            self._start()
        return _Run(self, func, arglist, hook, policy, on_done).results()

    def restart(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
        self.pool = None
        self._start()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None


class _Run:
    """One batch on the pool: submit, collect, resubmit what the policy allows, restart a broken pool."""

    def __init__(self, engine: Processes, func, arglist, hook, policy, on_done):
        self.engine, self.func, self.arglist, self.hook = engine, func, arglist, hook
        self.policy, self.on_done = policy, on_done
        self.records = [None] * len(arglist)
        self.attempts = [0] * len(arglist)
        self.pending = deque(range(len(arglist)))
        self.inflight = {}

    def results(self) -> list[dict]:
        while self.pending or self.inflight:
            self._fill()
            done, _ = wait(list(self.inflight), return_when=FIRST_COMPLETED)
            if any([self._finish(fut) for fut in done]):
                # every task in flight on a broken pool fails; take the ones that finished first
                for fut in wait(list(self.inflight))[0]:
                    self._finish(fut)
                self.engine.restart()
        return self.records

    def _fill(self) -> None:
        """Submit pending tasks until ``n_workers`` are in flight."""
        while self.pending and len(self.inflight) < self.engine.n_workers:
            i = self.pending.popleft()
            self.attempts[i] += 1
            try:
                fut = self.engine.pool.submit(run_task, self.func, self.arglist[i], self.hook, i, self.attempts[i])
            except BrokenProcessPool:  # broke since the last wait: not this task's fault
                self.attempts[i] -= 1
                self.pending.appendleft(i)
                if self.inflight:
                    return  # the wait collects the broken tasks and restarts the pool
                self.engine.restart()
                continue
            self.inflight[fut] = i

    def _finish(self, fut) -> bool:
        """File a finished future's record (or resubmit it); True if it found the pool broken."""
        i = self.inflight.pop(fut)
        broken = False
        try:
            record = fut.result()
        except Exception as exc:  # a broken pool, or e.g. an argument that cannot be pickled
            record, broken = lost_record(i, self.attempts[i], exc), isinstance(exc, BrokenProcessPool)
        if self.policy.again(record, self.attempts[i]):
            self.pending.appendleft(i)
        else:
            self.records[i] = report(self.on_done, i, record)
        return broken
