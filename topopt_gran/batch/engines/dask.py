"""The ``dask.distributed`` engine: its own ``LocalCluster`` (``None``/``'local'``), an address, or a Client.

The scheduler itself reschedules the tasks of a dead worker
(``distributed.scheduler.allowed-failures``, set to ``retries`` for the
``LocalCluster`` started here); a task that exhausts them comes back as
``KilledWorker`` and is reported lost. Other communication failures are
resubmitted as :class:`~topopt_gran.batch.retry.RetryPolicy` allows.
dask is an optional dependency, imported when this engine starts.
"""
from __future__ import annotations

import os

from topopt_gran.batch.environment import ONE_THREAD, environ_defaults
from topopt_gran.batch.results import lost_record, report
from topopt_gran.batch.retry import RetryPolicy
from topopt_gran.batch.worker import run_task, warm_worker
from topopt_gran.errors import InputError


class Dask:
    name = "dask"

    def __init__(self, scheduler, n_workers: int, retries: int):
        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError:
            raise InputError("the dask executor needs dask.distributed: pip install 'dask[distributed]'") from None
        self.cluster = None
        self.own_client = True
        if scheduler is None or scheduler == "local":
            with dask.config.set({"distributed.scheduler.allowed-failures": int(retries)}), \
                    environ_defaults(ONE_THREAD):
                self.cluster = LocalCluster(n_workers=int(n_workers), threads_per_worker=1, processes=True,
                                            dashboard_address=None, host="127.0.0.1",
                                            # no dashboard; its health/metrics server on a free loopback port
                                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
            self.client = Client(self.cluster, set_as_default=False)
        elif isinstance(scheduler, str):
            try:
                self.client = Client(scheduler, set_as_default=False, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot connect to the dask scheduler at {scheduler!r}: {exc}") from None
        else:  # a Client
            self.client, self.own_client = scheduler, False
        self._warmed = set()

    @property
    def n_workers(self) -> int:
        return len(self.client.nthreads())

    def warm(self, spec, gradients) -> list[dict]:
        # client.run: on every worker now; a worker started later warms lazily on its first task
        key = (None if spec is None else spec.key(), bool(gradients))
        if key in self._warmed:
            return []
        out = self.client.run(warm_worker, spec, gradients)
        self._warmed.add(key)
        return list(out.values())

    def run(self, func, arglist, hook, policy: RetryPolicy, on_done=None) -> list[dict]:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        token = os.urandom(4).hex()
        records = [None] * len(arglist)
        attempts = [0] * len(arglist)
        futs = {}

        def submit(i):
            attempts[i] += 1
            f = self.client.submit(run_task, func, arglist[i], hook, i, attempts[i], pure=False,
                                   key=f"topopt-task-{token}-{i}-{attempts[i]}")
            futs[f] = i
            return f

        ac = as_completed([submit(i) for i in range(len(arglist))], loop=self.client.loop)
        for fut in ac:
            i = futs.pop(fut)
            try:
                record = fut.result()
            except KilledWorker as exc:  # the scheduler's own retries are spent
                record = lost_record(i, attempts[i], exc, retry=False)
            except Exception as exc:  # communication, cancellation
                record = lost_record(i, attempts[i], exc)
            fut.release()
            if policy.again(record, attempts[i]):
                ac.add(submit(i))
            else:
                records[i] = report(on_done, i, record)
        return records

    def close(self) -> None:
        if self.own_client:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.cluster = None
