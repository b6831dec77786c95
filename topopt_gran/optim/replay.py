"""Exact resume of a gradient run: its recorded problem calls, served again in order.

Ipopt's L-BFGS memory, multipliers and barrier parameter, the MMA asymptotes
and the SLSQP quasi-Newton matrix live inside the solvers and cannot be saved.
So a resumed gradient run does not restart from the last iterate: a fresh
solver starts from the original ``x0`` and every call it makes of the problem
(objective, gradient, constraint, Jacobian) is answered from the record of
the saved run (``evaluations.jsonl``), in order, without evaluating anything.
The solvers are deterministic, so they ask for the same points, bit for bit,
and reach the saved iterate with their internal state exactly as it was; from
there the run evaluates again. The resumed run then equals the uninterrupted
one: same iterates, history, result and analysis counts.

If the solver asks for something else than the record says (a solver that is
not deterministic, or a record from another build of it), the replay stops
there: :meth:`Replay.take` returns None and the run continues from that point
by evaluating, with a warning that it is no longer an exact continuation.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from topopt_gran.optim.state import as_float_array


class Replay:
    """The committed calls of a saved run (``events``, each ``sizes[i]`` bytes of the log), in order."""

    def __init__(self, events: list[dict], sizes: list[int]):
        self._queue = deque(zip(events, sizes))
        self.consumed_events = 0
        self.consumed_bytes = 0

    @property
    def active(self) -> bool:
        return bool(self._queue)

    def take(self, what: str, x: np.ndarray) -> dict | None:
        """The recorded answer to call ``what`` at ``x`` if it is the next one, else None (diverged)."""
        if not self._queue:
            return None
        event, size = self._queue[0]
        if event.get("call") != what or as_float_array(event.get("x", [])).tobytes() != x.tobytes():
            return None
        self._queue.popleft()
        self.consumed_events += 1
        self.consumed_bytes += size
        return event

    def stop(self) -> None:
        self._queue.clear()
