"""The one retry policy of every engine: which failed tasks run again.

An exception raised by a task is deterministic when it is a
:class:`~topopt_gran.errors.TopoptGranError` (bad input, a diverging or
non-converging transient, a non-finite objective: same code, same inputs, same
failure) and is not retried; any other exception (``MemoryError``, ``OSError``)
and a lost worker may pass on another attempt, up to ``retries`` more attempts.
"""
from __future__ import annotations

from dataclasses import dataclass

from topopt_gran.errors import TopoptGranError


def retryable(exc: BaseException) -> bool:
    """Whether a task that raised ``exc`` may pass on another attempt."""
    return not isinstance(exc, TopoptGranError)


@dataclass(frozen=True)
class RetryPolicy:
    """``retries``: attempts after the first that a retryable failure gets."""

    retries: int = 1

    def again(self, record: dict, attempt: int) -> bool:
        """Whether the task whose attempt number ``attempt`` ended with ``record`` runs once more."""
        return record["status"] != "ok" and record["retry"] and attempt <= self.retries
