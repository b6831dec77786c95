"""What the optimisers of 0/1 designs share: the two values, rounding, and the archive.

A 0/1 design puts each variable at one of two values, the problem's
``discrete_values`` (default: the bounds), and is stored as its "high" bits.
The :class:`Archive` keeps every design a run evaluated, with its objective
and constraint violation: a design is run once per run, new designs go to the
problem in one ``f_many`` call (so a batch engine runs them in parallel), and
a resumed run, which restores the archive, costs what the uninterrupted one
did.  The GA, the adjoint-ranked discrete search and the baseline searches use
it (:class:`ArchiveSearch` is the base of the searches).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from topopt_gran.optim.base import Optimizer, Outcome
from topopt_gran.optim.context import EvaluationFailed, RunContext
from topopt_gran.optim.problem import violations


def discrete_values(problem: Any, ctx: RunContext) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` value of each variable: ``problem.discrete_values``, else the bounds."""
    values = getattr(problem, "discrete_values", None)
    if values is None:
        return ctx.lower.copy(), ctx.upper.copy()
    lo, hi = (np.broadcast_to(np.asarray(v, float), (problem.n,)) for v in values)
    return np.minimum(lo, hi), np.maximum(lo, hi)


def is_high(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """True where a value is nearer its high discrete value (ties go low)."""
    return np.abs(x - low) > np.abs(x - high)


def discretise(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Round each value to the nearer of its two discrete values (ties go low)."""
    return np.where(is_high(x, low, high), high, low)


class Archive:
    """Every 0/1 design evaluated in a run: key -> (objective, sum, max violation).

    Keys are the packed high bits.  ``table`` is what the state saves.
    """

    def __init__(self, table: dict | None = None):
        self.table = {k: tuple(float(v) for v in vals) for k, vals in (table or {}).items()}

    @staticmethod
    def key(high: np.ndarray) -> str:
        return np.packbits(np.asarray(high, dtype=np.uint8)).tobytes().hex()

    @staticmethod
    def high_of(key: str, n: int) -> np.ndarray:
        """The design of a key (inverse of :meth:`key`)."""
        return np.unpackbits(np.frombuffer(bytes.fromhex(key), dtype=np.uint8))[:n].astype(bool)

    def __contains__(self, key: str) -> bool:
        return key in self.table

    def __getitem__(self, key: str) -> tuple:
        return self.table[key]

    def __len__(self) -> int:
        return len(self.table)

    def to_state(self) -> dict:
        return {k: list(v) for k, v in self.table.items()}

    def evaluate(self, ctx: RunContext, highs: np.ndarray, values, f_many=None) -> np.ndarray:
        """``(m, 3)`` rows (objective, sum, max violation) of the designs ``highs``;
        designs not yet in the archive are evaluated, in one ``f_many`` call (default ``ctx.f_many``:
        the problem's; a screening model's for the archive of its values)."""
        highs = np.asarray(highs, dtype=bool).reshape(-1, values[0].size)
        keys = [self.key(h) for h in highs]
        new = list(dict.fromkeys(k for k in keys if k not in self))  # unique, in order
        if new:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            designs = np.array([np.where(highs[first[k]], values[1], values[0]) for k in new])
            objective = (f_many or ctx.f_many)(designs)
            for key, x, f in zip(new, designs, objective):
                self.table[key] = (float(f), *constraint_violation(ctx, x))
        return np.array([self.table[k] for k in keys]).reshape(len(keys), 3)


def flipped(high: np.ndarray, idx) -> np.ndarray:
    """A copy of ``high`` with the variables ``idx`` flipped."""
    out = high.copy()
    out[list(idx)] = ~out[list(idx)]
    return out


def total_violation(ctx: RunContext, high: np.ndarray, values) -> float:
    """Summed constraint violation of the design ``high`` (constraints only: no simulation)."""
    return constraint_violation(ctx, np.where(high, values[1], values[0]))[0]


def constraint_violation(ctx: RunContext, x: np.ndarray) -> tuple[float, float]:
    """(sum, max) of the constraint violations at ``x``; inf if they cannot be evaluated."""
    if not ctx.constraints:
        return 0.0, 0.0
    try:
        v = violations(ctx.cons(x), ctx.c_lower, ctx.c_upper)
    except EvaluationFailed:
        return np.inf, np.inf
    return float(v.sum()), float(v.max())


class ArchiveSearch(Optimizer):
    """Base of the baseline searches: 0/1 iterates, every candidate run forward through one archive
    (saved in the state, so a resumed run costs what the uninterrupted one did)."""

    needs_gradient = False
    evaluates_batches = True
    default_max_iter = 1000

    def begin(self, problem: Any, ctx: RunContext, start: np.ndarray):
        """``(values, archive, design, f)`` at the start (recorded as iteration 0) or the saved iterate."""
        values = discrete_values(problem, ctx)
        archive = Archive((ctx.optimizer_state if ctx.saved is not None else {}).get("archive"))
        high = start if ctx.saved is None else is_high(ctx.x_current, *values)
        f, _, viol = archive.evaluate(ctx, high[None], values)[0]
        if ctx.saved is None:
            self.record(ctx, 0, high, (f, 0.0, viol), values, archive)
        return values, archive, high, f

    @staticmethod
    def record(ctx: RunContext, iteration: int, high, row, values, archive: Archive) -> None:
        ctx.record(iteration, np.where(high, values[1], values[0]), float(row[0]), float(row[2]),
                   optimizer_state={"archive": archive.to_state()})

    @staticmethod
    def finish(ctx: RunContext, high, f: float, values, archive: Archive, status: str, message: str) -> Outcome:
        # the last sweep ran designs after the last record (none of them improved): keep them with the
        # final state, so a resumed finished run finds them and runs nothing again
        ctx.optimizer_state = {**ctx.optimizer_state, "archive": archive.to_state()}
        return Outcome(np.where(high, values[1], values[0]), float(f), status, message,
                       {"distinct_designs": len(archive)})
