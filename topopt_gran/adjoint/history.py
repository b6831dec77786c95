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
  ~ N/k + 2 k states, one extra forward run). ``k = None`` picks the ``k`` of
  least memory (``checkpoint_interval``, ~ ``sqrt(N/2)``). A checkpoint keeps the
  accelerations before it that the integrator's next step reads
  (``Integrator.steps_back``: Newmark's extrapolated guess), so the recomputed
  states are bitwise the run's.
- ``"auto"`` (the default of an optimisation spec): store-all while the
  states fit in the memory budget (``memory_mb``, default ``DEFAULT_MEMORY_MB``
  = 256 MB), checkpointed beyond (``plan_history``).
"""
from __future__ import annotations

import math
import queue

import numpy as np

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.solve.integrators.base import Block, State, block_rows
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
    recomputes = False  # its sweep only reads the blocks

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
    recomputes = True  # its sweep recomputes every segment (one more forward run)

    def __init__(self, every: int | None = None):
        self.every = every

    def bind(self, system, integrator, dt, n_steps):
        self.system, self.integrator, self.dt = system, integrator, dt
        self.back = integrator.steps_back()  # accelerations a checkpoint keeps besides its state
        self.k = self.every or checkpoint_interval(system.ndof, n_steps, self.back)
        self.checkpoints = {}  # step -> (state, the accelerations before it, newest first)
        self._tail = []  # the last ``back`` accelerations seen, newest first
        self.last = -1
        self.max_stored = 0

    @property
    def states_every(self) -> int | None:
        """Only every k-th state is kept: the forward may hand over just those (``Recorder``);
        None if the checkpoints keep the accelerations before them too (every state is read)."""
        return self.k if self.back == 0 else None

    def record(self, n, state):
        if n % self.k == 0:
            self.checkpoints[n] = (_copy(state), list(self._tail))
        if self.back:
            self._tail = [state.a.copy(), *self._tail][: self.back]
        self.last = n

    def record_block(self, blk, copy: bool = True):
        first = -(-blk.n0 // self.k) * self.k  # first multiple of k in the block
        for n in range(first, blk.n0 + len(blk), self.k):
            r = n - blk.n0
            self.checkpoints[n] = (_copy(blk.state(r)), self._before(blk, r))
        if self.back:
            self._tail = self._before(blk, len(blk))
        self.last = blk.n0 + len(blk) - 1

    def _before(self, blk, r: int) -> list:
        """Copies of the ``back`` accelerations before row ``r`` of ``blk``, newest first."""
        rows = [blk.a[i].copy() for i in range(r - 1, max(r - 1 - self.back, -1), -1)]
        return (rows + self._tail)[: self.back]

    def _checkpoint_states(self) -> int:
        """The checkpoints kept, in states (u, v, a): each with its ``back`` accelerations."""
        return len(self.checkpoints) * (3 + self.back) // 3

    def _segments(self):
        """``(checkpoint step, its state, last step of the segment)``, last segment first; the
        integrator resumes at each state with the accelerations kept before it."""
        end = self.last
        for c in sorted(self.checkpoints, reverse=True):
            state, before = self.checkpoints.pop(c)
            self.integrator.resume(state, before)
            yield c, state, end
            end = c - 1

    def backward(self):
        for c, state, end in self._segments():
            seg = [state]
            for _ in range(c, end):
                seg.append(self.integrator.step(self.system, seg[-1], self.dt))
            self.max_stored = max(self.max_stored, len(seg) + self._checkpoint_states())
            for i in range(len(seg) - 1, -1, -1):
                yield c + i, seg[i]

    def backward_blocks(self, n_buffers: int = 1):
        """Segments recomputed in compiled blocks (the integrator's ``step_block``) into
        buffers of ``k`` rows (a segment's length at most). With one buffer each block
        must be consumed before the next is asked for; with more, the generator may
        run ahead and waits for ``release`` before it reuses a buffer."""
        free = queue.Queue()
        for _ in range(n_buffers):
            buf = new_block(self.k, self.system.ndof)
            buf.energies = False  # the sweep reads no potential energy
            free.put(buf)
        self._lent = {}
        for c, state, end in self._segments():
            buf = free.get()
            seg = buf.rows(0, end - c + 1)
            seg.n0, seg.t[0], seg.u[0], seg.v[0], seg.a[0], seg.pe[0] = c, state.t, state.u, state.v, state.a, np.nan
            if end > c:
                self.integrator.step_block(self.system, state, self.dt, end - c, seg.rows(1, end - c + 1), n0=c)
            self.max_stored = max(self.max_stored, n_buffers * self.k + self._checkpoint_states())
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


#: the default memory budget of a gradient's history, in MB (10**6 bytes): a history that fits is
#: stored whole (the fastest gradient: the 3-D and large Newmark problems, 60-250 MB, would
#: otherwise recompute every segment); one that does not is checkpointed at the interval of least
#: memory, which puts issue 18's 30 000-step Verlet reference case at 32.6 MB, under its 58 MB goal
#: (docs/adjoint.md, "Speed and memory")
DEFAULT_MEMORY_MB = 256.0
#: ``history="auto"`` with the default budget: store every state up to this much memory, checkpoint beyond
STORE_LIMIT_BYTES = int(DEFAULT_MEMORY_MB * 10**6)
#: budgets are refused above this (1 TB): beyond any machine this runs on, i.e. a unit mistake
MAX_MEMORY_MB = 1e6
#: checkpointed recomputation buffers (the sweep's block and the one the prefetch thread fills)
N_BUFFERS = 2
#: the share of the budget left for what the plan does not count (the response's block partials,
#: the sweep's work vectors)
PLAN_MARGIN = 0.1

MEMORY_PARAM = Param("memory budget of the gradient's history (checkpoints and recomputation buffers)", "MB",
                     low=0.0, high=MAX_MEMORY_MB, low_open=True)


HISTORY_KINDS = ("store", "checkpoint", "auto")


def check_history(kind) -> str:
    if kind not in HISTORY_KINDS:
        raise InputError(f"history={kind!r}: use 'store', 'checkpoint' or 'auto'")
    return kind


def check_memory_mb(memory_mb) -> float:
    """``memory_mb`` as a float, or an ``InputError`` naming it (nan, inf, <= 0, > 1 TB, not a number)."""
    return float(check_arg("memory_mb", memory_mb, float, MEMORY_PARAM, default=DEFAULT_MEMORY_MB))


def stored_bytes(ndof: int, n_steps: int) -> int:
    """Memory of a store-all history: the states (u, v, a) of steps 0 .. n_steps in float64."""
    return 3 * 8 * ndof * (n_steps + 1)


def _row_bytes(ndof: int) -> int:
    """One row of a compiled block: ``t``, ``u``, ``v``, ``a`` and ``pe``."""
    return 8 * (3 * ndof + 2)


def _checkpoint_bytes(ndof: int, back: int) -> int:
    """One checkpoint: its state (u, v, a) and the ``back`` accelerations before it."""
    return stored_bytes(ndof, 0) + back * 8 * ndof


def checkpointed_bytes(ndof: int, n_steps: int, every: int, back: int = 0) -> int:
    """Memory of a checkpointed history with interval ``every``: the checkpoints (with ``back``
    accelerations each, ``Integrator.steps_back``), the sweep's recomputation buffers, and the
    block the forward run writes its rows into."""
    checkpoints = (n_steps // every + 1) * _checkpoint_bytes(ndof, back)
    forward_block = min(block_rows(ndof), max(n_steps, 1)) * _row_bytes(ndof)
    return checkpoints + N_BUFFERS * every * _row_bytes(ndof) + forward_block


def checkpoint_interval(ndof: int, n_steps: int, back: int = 0) -> int:
    """The interval of least memory: ``N/k`` checkpoints against ``N_BUFFERS k`` rows, at
    ``k ~ sqrt(N / N_BUFFERS)``. Every interval recomputes each segment once, so the budget
    buys no speed beyond this one (a longer segment outgrows the caches: docs/adjoint.md)."""
    k = math.sqrt(max(n_steps, 1) * _checkpoint_bytes(ndof, back) / (N_BUFFERS * _row_bytes(ndof)))
    return max(1, min(int(round(k)), max(n_steps, 1)))


def plan_history(kind: str, ndof: int, n_steps: int, memory_mb=None,
                 every: int | None = None, back: int = 0) -> tuple[str, int | None]:
    """``(kind, every)`` for a run of ``n_steps`` steps of ``ndof`` dofs within ``memory_mb`` MB.

    ``"auto"``: store-all if its states fit, else checkpointed at the interval of least memory.
    ``"checkpoint"``: at ``every`` or that interval. ``"store"``: as asked (the budget is not
    applied). ``back``: the accelerations a checkpoint keeps besides its state
    (``Integrator.steps_back``). ``memory_mb=None`` is the default budget ``DEFAULT_MEMORY_MB``, a target: a run
    that cannot meet it gets the leaner of the two histories. A budget given is a bound: a
    checkpointed history that cannot fit in it is refused with the budget it needs."""
    given = memory_mb is not None
    budget = check_memory_mb(memory_mb if given else DEFAULT_MEMORY_MB) * 10**6
    kind = check_history(kind)
    store = stored_bytes(ndof, n_steps)
    if kind == "store" or (kind == "auto" and store <= budget):
        return "store", None
    k = every or checkpoint_interval(ndof, n_steps, back)
    need = checkpointed_bytes(ndof, n_steps, k, back) / (1.0 - PLAN_MARGIN)
    if need <= budget:
        return "checkpoint", k
    if not given:  # the default budget: the leaner history
        return ("store", None) if kind == "auto" and store <= need else ("checkpoint", k)
    raise InputError(
        f"memory_mb={memory_mb!r}: the checkpointed history of this run ({n_steps} steps of {ndof} dofs, "
        f"a checkpoint every {k} steps) needs about {need / 1e6:.3g} MB; raise memory_mb to at least "
        f"{math.ceil(need / 1e6)}, shorten t_end, or use history='store'")


def resolve_history(kind: str, ndof: int, n_steps: int, memory_mb=None) -> str:
    """The kind ``plan_history`` chooses: ``"auto"`` -> ``"store"`` if all states (u, v, a) fit
    in ``memory_mb`` (default ``DEFAULT_MEMORY_MB``), else ``"checkpoint"``; other kinds unchanged."""
    return plan_history(kind, ndof, n_steps, memory_mb)[0]


def make_history(kind: str = "store", every: int | None = None, pool: list | None = None):
    """``pool``: a list in which store-all history lends its buffers on to the next run.
    ``kind="auto"`` must be resolved first (``resolve_history``)."""
    if kind == "store":
        return StoreAll(pool)
    if check_history(kind) == "checkpoint":
        return Checkpointed(every)
    raise ValueError("history='auto': resolve it first (resolve_history)")
