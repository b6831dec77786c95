"""History for the backward sweep, behind one interface the forward loop does not see.

``record(n, state)`` is called by the forward run at every step (through
``simulate``'s ``step_hook``); ``backward()`` yields ``(n, state)`` from the
last step down to 0.

- ``StoreAll``: keeps every state (memory ~ N states).
- ``Checkpointed(every=k)``: keeps every k-th state and recomputes each
  segment forward, from its checkpoint, when the sweep reaches it (memory
  ~ N/k + k states, one extra forward run). ``k = None`` picks ``sqrt(N)``.
"""
from __future__ import annotations

import math

from .integrators.base import State


def _copy(s: State) -> State:
    return State(s.t, s.u.copy(), s.v.copy(), s.a.copy())


class StoreAll:
    name = "store"

    def bind(self, system, integrator, dt, n_steps):
        self.states = []

    def record(self, n, state):
        self.states.append(_copy(state))

    def backward(self):
        for n in range(len(self.states) - 1, -1, -1):
            yield n, self.states[n]

    @property
    def n_stored(self):
        return len(self.states)


class Checkpointed:
    name = "checkpoint"

    def __init__(self, every: int | None = None):
        self.every = every

    def bind(self, system, integrator, dt, n_steps):
        self.system, self.integrator, self.dt = system, integrator, dt
        self.k = self.every or max(1, int(math.isqrt(max(n_steps, 1))))
        self.checkpoints = {}
        self.last = -1
        self.max_stored = 0

    def record(self, n, state):
        if n % self.k == 0:
            self.checkpoints[n] = _copy(state)
        self.last = n

    def backward(self):
        starts = sorted(self.checkpoints, reverse=True)
        end = self.last
        for c in starts:
            seg = [self.checkpoints[c]]
            for _ in range(c, end):
                seg.append(self.integrator.step(self.system, seg[-1], self.dt))
            self.max_stored = max(self.max_stored, len(seg) + len(self.checkpoints))
            for i in range(len(seg) - 1, -1, -1):
                yield c + i, seg[i]
            end = c - 1
            del self.checkpoints[c]

    @property
    def n_stored(self):
        return self.max_stored


def make_history(kind: str = "store", every: int | None = None):
    if kind == "store":
        return StoreAll()
    if kind == "checkpoint":
        return Checkpointed(every)
    from .errors import InputError

    raise InputError(f"history={kind!r}: use 'store' or 'checkpoint'")
