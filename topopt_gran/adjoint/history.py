"""History for the backward sweep, behind one interface the forward loop does not see.

``record(n, state)`` is called by the forward run at every step (through
``simulate``'s ``recorder``), or ``record_block(block)`` for each block of a
compiled explicit run; ``backward()`` yields ``(n, state)`` from the last
step down to 0, ``backward_blocks()`` the same as blocks (each in increasing
order inside), for the compiled adjoint. ``backward_blocks(n_buffers=2)``
may run ahead of its consumer (on another thread): the consumer then hands
each block back with ``release(block)`` when done with it.

- ``StoreAll``: keeps every state (memory ~ N states).
- ``Checkpointed(every=k)``: keeps every k-th state and recomputes each
  segment forward, from its checkpoint, when the sweep reaches it (memory
  ~ N/k + k states, one extra forward run). ``k = None`` picks ``sqrt(N)``.
- ``"auto"`` (the default of an optimisation spec): store-all while the
  states fit in ``STORE_LIMIT_BYTES`` (256 MB), checkpointed beyond.
"""
from __future__ import annotations

import math
import queue

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.solve.integrators.base import Block, State
from topopt_gran.solve.integrators.explicit import new_block
from topopt_gran.solve.observers import Recorder


def _copy(s: State) -> State:
    return State(s.t, s.u.copy(), s.v.copy(), s.a.copy())


class StoreAll(Recorder):
    """Every state. A compiled run writes its blocks straight into buffers lent by
    ``block_buffers``; with a ``pool`` (a list kept by the caller, e.g. a reduced
    problem) the buffers of one evaluation are reused by the next, since touching
    fresh memory costs more here than the steps that fill it (docs/adjoint.md)."""

    name = "store"

    def __init__(self, pool: list | None = None):
        self.pool = pool

    def bind(self, system, integrator, dt, n_steps):
        self.blocks = []  # in forward order: a State per step of a Python loop, or Blocks
        self.count = 0

    def block_buffers(self, rows: int, ndof: int) -> Block:
        """Buffers for the next compiled block (``record_block(..., copy=False)`` keeps them)."""
        for i, b in enumerate(self.pool or ()):
            if b.u.shape == (rows, ndof):
                return self.pool.pop(i)
        return new_block(rows, ndof)

    def record(self, n, state):
        self.blocks.append((n, _copy(state)))
        self.count += 1

    def record_block(self, blk, copy: bool = True):
        self.blocks.append(blk.copy() if copy else blk)
        self.count += len(blk)

    def backward_blocks(self, n_buffers: int = 1):
        """The stored blocks, last first (``n_buffers`` is moot: they are all distinct)."""
        while self.blocks:
            blk = self.blocks.pop()
            if isinstance(blk, tuple):  # (n, state) of a Python loop
                n, state = blk
                blk = Block.of_states(n, [state])
            yield blk
            self._release(blk)  # back to the pool, or freed as the sweep goes

    def release(self, blk):
        """Nothing to do: stored blocks are distinct arrays."""

    def backward(self):
        while self.blocks:
            item = self.blocks.pop()
            if isinstance(item, tuple):  # (n, state) of a Python loop
                yield item
                continue
            for r in range(len(item) - 1, -1, -1):
                yield item.n0 + r, item.state(r)
            self._release(item)

    def _release(self, blk):
        if self.pool is not None and isinstance(blk, Block) and blk.pe is not None:  # a compiled block
            self.pool.append(blk)

    def recycle(self):
        """Hand the buffers to the pool without a sweep (the gradient was not asked for)."""
        while self.blocks:
            self._release(self.blocks.pop())

    @property
    def n_stored(self):
        return self.count


class Checkpointed(Recorder):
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

    def record_block(self, blk, copy: bool = True):
        first = -(-blk.n0 // self.k) * self.k  # first multiple of k in the block
        for n in range(first, blk.n0 + len(blk), self.k):
            self.checkpoints[n] = _copy(blk.state(n - blk.n0))
        self.last = blk.n0 + len(blk) - 1

    def _segments(self):
        """``(checkpoint step, its state, last step of the segment)``, last segment first."""
        end = self.last
        for c in sorted(self.checkpoints, reverse=True):
            yield c, self.checkpoints.pop(c), end
            end = c - 1

    def backward(self):
        for c, state, end in self._segments():
            seg = [state]
            for _ in range(c, end):
                seg.append(self.integrator.step(self.system, seg[-1], self.dt))
            self.max_stored = max(self.max_stored, len(seg) + len(self.checkpoints))
            for i in range(len(seg) - 1, -1, -1):
                yield c + i, seg[i]

    def backward_blocks(self, n_buffers: int = 1):
        """Segments recomputed in compiled blocks (the integrator's ``step_block``) into
        buffers of ``k`` rows (a segment's length at most). With one buffer each block
        must be consumed before the next is asked for; with more, the generator may
        run ahead and waits for ``release`` before it reuses a buffer."""
        free = queue.Queue()
        for _ in range(n_buffers):
            free.put(new_block(self.k, self.system.ndof))
        self._lent = {}
        for c, state, end in self._segments():
            buf = free.get()
            seg = buf.rows(0, end - c + 1)
            seg.n0, seg.t[0], seg.u[0], seg.v[0], seg.a[0], seg.pe[0] = c, state.t, state.u, state.v, state.a, np.nan
            if end > c:
                self.integrator.step_block(self.system, state, self.dt, end - c, seg.rows(1, end - c + 1), n0=c)
            self.max_stored = max(self.max_stored, n_buffers * self.k + len(self.checkpoints))
            if n_buffers == 1:
                yield seg
                free.put(buf)  # asked for the next: the consumer is done with this one
            else:
                self._lent[id(seg)] = (buf, free)
                yield seg

    def release(self, blk):
        buf, free = self._lent.pop(id(blk))
        free.put(buf)

    @property
    def n_stored(self):
        return self.max_stored

    def recycle(self):
        self.checkpoints = {}


#: ``history="auto"``: store every state up to this much memory, checkpoint beyond
STORE_LIMIT_BYTES = 256 * 2**20


HISTORY_KINDS = ("store", "checkpoint", "auto")


def check_history(kind) -> str:
    if kind not in HISTORY_KINDS:
        raise InputError(f"history={kind!r}: use 'store', 'checkpoint' or 'auto'")
    return kind


def stored_bytes(ndof: int, n_steps: int) -> int:
    """Memory of a store-all history: the states (u, v, a) of steps 0 .. n_steps in float64."""
    return 3 * 8 * ndof * (n_steps + 1)


def resolve_history(kind: str, ndof: int, n_steps: int) -> str:
    """``"auto"`` -> ``"store"`` if all states (u, v, a) fit in ``STORE_LIMIT_BYTES``,
    else ``"checkpoint"``; other kinds unchanged."""
    if check_history(kind) != "auto":
        return kind
    return "store" if stored_bytes(ndof, n_steps) <= STORE_LIMIT_BYTES else "checkpoint"


def make_history(kind: str = "store", every: int | None = None, pool: list | None = None):
    """``pool``: a list in which store-all history lends its buffers on to the next run.
    ``kind="auto"`` must be resolved first (``resolve_history``)."""
    if kind == "store":
        return StoreAll(pool)
    if check_history(kind) == "checkpoint":
        return Checkpointed(every)
    raise ValueError("history='auto': resolve it first (resolve_history)")
