"""The in-process engine: a plain loop here (the default, and every batch smaller than ``min_batch``)."""
from __future__ import annotations

from topopt_gran.batch.results import report
from topopt_gran.batch.retry import RetryPolicy
from topopt_gran.batch.worker import run_task, warm_worker


class InProcess:
    name = "inprocess"
    n_workers = 1

    def warm(self, spec, gradients) -> list[dict]:
        return [warm_worker(spec, gradients)]

    def run(self, func, arglist, hook, policy: RetryPolicy, on_done=None) -> list[dict]:
        return [report(on_done, i, self._attempts(func, args, hook, i, policy)) for i, args in enumerate(arglist)]

    @staticmethod
    def _attempts(func, args, hook, index, policy) -> dict:
        attempt = 1
        record = run_task(func, args, hook, index, attempt)
        while policy.again(record, attempt):
            attempt += 1
            record = run_task(func, args, hook, index, attempt)
        return record

    def close(self) -> None:
        pass
