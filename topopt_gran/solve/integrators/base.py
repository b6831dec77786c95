"""What every time integrator is: the :class:`Integrator` base with its facts, and the state it steps."""
from __future__ import annotations

import contextlib
import ctypes
import functools
import math
from dataclasses import dataclass

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.solve import subnormals


@dataclass
class State:
    """Flat ``(n d,)`` displacement, velocity and acceleration at time ``t``.

    ``newton_iterations``: what the step that reached this state cost its Newton solve (0 for
    an explicit step and the initial state) -- a run statistic that ``simulate`` sums from the
    states, so the integrator keeps no counter.
    """

    t: float
    u: np.ndarray
    v: np.ndarray
    a: np.ndarray
    newton_iterations: int = 0


def row_times(t0: float, dt: float, n: int) -> np.ndarray:
    """The times of the ``n`` steps after ``t0``, summed step by step: every compiled loop stamps its
    rows so, and the last is the time its last state carries (the same floats either way)."""
    return np.cumsum(np.concatenate([[t0], np.full(n, dt)]))[1:]


def block_rows(ndof: int) -> int:
    """Steps per compiled block: ~4 MB per state array, between 8 and 256 rows (blocks of a few
    columns too: 1024 or 4096 rows measured slower, the observers' per-block arrays outgrowing
    the caches)."""
    return max(8, min(256, 2**19 // max(ndof, 1)))


@dataclass
class Block:
    """Consecutive states ``n0 .. n0 + len - 1`` as the rows of ``(B, n d)`` arrays.

    What a compiled time loop hands the observers in one go. The arrays may be
    buffers the run reuses for its next block: an observer that keeps states
    copies them (as it would a ``State``). ``pe`` is the potential energy of
    each row, computed with the force (None if unknown; NaN in a row whose state the loop accepted
    without evaluating its force: Newmark's ``stop="predicted"``, and in every row of a block
    whose ``energies`` is False).
    """

    n0: int
    t: np.ndarray
    u: np.ndarray
    v: np.ndarray
    a: np.ndarray
    pe: np.ndarray | None = None
    #: None: whole rows; else the dofs (sorted) of the columns kept, for observers that read only
    #: those (``Observer.columns``): ``u[:, at(dofs)]`` is then dofs' displacements
    cols: np.ndarray | None = None
    #: whether the loop filling the block is asked for each row's ``pe``: False where no observer
    #: of the run reads it (``Observer.reads_energy``), so that the loops that honour it (Verlet's
    #: rows loop, compiled Newmark) call ``force_without_energy``, whose kernels' energy sums
    #: LLVM drops (docs/solvers.md, "The energy no one reads"); its rows' ``pe`` are then NaN
    energies: bool = True

    def __len__(self) -> int:
        return len(self.t)

    def at(self, dofs: np.ndarray) -> np.ndarray:
        """Where the columns of ``dofs`` are in ``u``, ``v``, ``a`` (``dofs`` itself for whole rows)."""
        return dofs if self.cols is None else np.searchsorted(self.cols, dofs)

    def state(self, r: int) -> State:
        if self.cols is not None:
            raise TypeError("a block of selected columns has no whole states: read it with Block.at")
        return State(float(self.t[r]), self.u[r], self.v[r], self.a[r])

    def rows(self, start: int, stop: int) -> "Block":
        pe = None if self.pe is None else self.pe[start:stop]
        return Block(self.n0 + start, self.t[start:stop], self.u[start:stop], self.v[start:stop],
                     self.a[start:stop], pe, self.cols, self.energies)

    def copy(self) -> "Block":
        return Block(self.n0, self.t.copy(), self.u.copy(), self.v.copy(), self.a.copy(),
                     None if self.pe is None else self.pe.copy(), self.cols, self.energies)

    @classmethod
    def of_states(cls, n0: int, states: list) -> "Block":
        return cls(n0, np.array([s.t for s in states]), np.array([s.u for s in states]),
                   np.array([s.v for s in states]), np.array([s.a for s in states]))


def acceleration(system, u: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
    """``a = -M^{-1} (S(u) + D(u, v))`` (zero on constrained dofs, since S is); ``D`` only for a
    system with velocity-dependent elements and a given ``v``."""
    return -system.internal_force(u, v) / system.M


@functools.lru_cache(maxsize=1)
def _blas_controller():
    """The process's one threadpoolctl controller. Making one finds the loaded libraries, which
    took 2-4 ms, and every threaded run paid it (3 % of a 200 x 200 run of 600 steps); the BLAS
    libraries (numpy's, scipy's) are loaded with the package, before any run."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@functools.lru_cache(maxsize=1)
def _openblas_pools() -> tuple:
    """``(library, thread count, stop)`` of each loaded pthreads OpenBLAS (numpy's and scipy's
    copies): its ``blas_cpu_number`` (what ``openblas_set_num_threads`` sets) and ``blas_thread_shutdown_`` (its
    fork handler, which ends the worker threads; OpenBLAS starts them again at its next threaded
    call). A library that does not export both is left to threadpoolctl's limit."""
    pools = []
    for lib in _blas_controller().lib_controllers:
        if lib.internal_api != "openblas" or getattr(lib, "threading_layer", None) != "pthreads":
            continue
        try:
            pools.append((lib, ctypes.c_int.in_dll(lib.dynlib, "blas_cpu_number"), lib.dynlib.blas_thread_shutdown_))
        except (AttributeError, ValueError):
            continue
    return tuple(pools)


@contextlib.contextmanager
def blas_on_the_caller():
    """BLAS on the calling thread alone while several threads of ours compute (a threaded run, the
    adjoint's worker thread beside its sweep), and OpenBLAS's idle workers stopped. After a threaded
    call those workers spin for about 0.1 s before they sleep, and a thread limit does not stop
    them. A run on both cores that starts in that time shares the cores with them: a threaded
    200 x 200 run right after a 400 x 400 product took nearly twice its time, and a gradient's sweep
    10 % more (``benchmarks/blas_workers.py``). OpenBLAS's thread count is set to one and its
    workers ended; on the way out only the count is given back, so that no worker starts (and
    spins) until BLAS runs threaded again: threadpoolctl's limit would start them at once, and the
    next threaded run would wait for them to end (runs back to back then took 10-20 ms longer). Other BLAS
    libraries get threadpoolctl's limit. No other thread of the process may be inside BLAS as the
    scope begins."""
    controller, pools = _blas_controller(), _openblas_pools()
    mine = {id(lib) for lib, _, _ in pools}
    others = {lib.prefix: 1 for lib in controller.lib_controllers if lib.user_api == "blas" and id(lib) not in mine}
    kept = [count.value for _, count, _ in pools]
    with controller.limit(limits=others) if others else contextlib.nullcontext():
        for _, count, stop in pools:
            count.value = 1  # first: no call in the scope starts the workers again
            stop()
        try:
            yield
        finally:
            for (_, count, _), n in zip(pools, kept):
                count.value = n


def check_threads(threads, name: str = "threads=") -> int:
    """``threads`` as a thread count this process can run (1 .. numba's ``NUMBA_NUM_THREADS``);
    ``name`` begins the messages (``--threads `` on the command line)."""
    import numba  # here, not above: numba stays out of the registry's import (fast ``--help``)

    limit = numba.config.NUMBA_NUM_THREADS
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)):
        raise InputError(f"{name}{threads!r}: give a whole number of threads, 1 .. {limit}")
    if not 1 <= threads <= limit:
        raise InputError(f"{name}{threads}: this process runs 1 .. {limit} threads (numba's NUMBA_NUM_THREADS, "
                         "the CPUs it sees): give a count in that range (for more, set NUMBA_NUM_THREADS "
                         "before starting)")
    return int(threads)


class Integrator:
    """A time integrator and its facts, asked by name through the registry
    (``topopt_gran.solve.integrators``) by ``simulate``, the adjoint, the stability check, the
    cost estimate and the command line.

    Facts (class or instance attributes): ``name``; ``default_dt`` (s, docs/accuracy.md);
    ``stability_constant`` ``c`` of the explicit limit ``dt omega_max < c`` (None: no limit, an
    unconditionally stable implicit scheme); ``cost_per_particle_step_s``, the measured wall time
    per particle and step (``topopt_gran.solve.limits``; None: unknown); ``implicit``.

    Behaviour: ``init`` and ``step`` (required); ``blocked``/``step_block``, compiled block
    stepping, ``advance``, compiled stepping that keeps no states, and ``adjoint``, the backward
    sweep, are optional: the defaults here say "not available", so callers ask, never sniff. An integrator holds its settings and at most the
    workspace of the run it steps (a factorisation); statistics travel in the states.
    """

    name: str = ""
    default_dt: float = 1e-6
    stability_constant: float | None = None
    cost_per_particle_step_s: float | None = None
    implicit: bool = False
    #: settings ``configured`` accepts (each an ``__init__`` keyword)
    OPTIONS: tuple = ()

    def configured(self, **options) -> "Integrator":
        """A fresh integrator like this one with ``options`` changed (TypeError for an unknown one)."""
        for key in options:
            if key not in self.OPTIONS:
                known = ", ".join(self.OPTIONS) if self.OPTIONS else "none"
                raise TypeError(f"{key!r} is not an option of {self.name or type(self).__name__} (its options: {known})")
        return type(self)(**{**self.settings(), **options})

    def settings(self) -> dict:
        """The ``__init__`` keywords that rebuild this integrator (``configured``)."""
        return {}

    def init(self, system, u0, v0) -> State:
        return State(0.0, u0.copy(), v0.copy(), acceleration(system, u0, v0))

    def step(self, system, s: State, dt: float) -> State:
        raise NotImplementedError(f"integrator {self.name!r} defines no step")

    def blocked(self, system) -> bool:
        """Whether runs on ``system`` step in compiled blocks (``step_block``); by default never."""
        return False

    def step_block(self, system, s: State, dt: float, n: int, buffers=None, n0: int = 0):
        """``(block of steps n0+1 .. n0+n, last state, rows written)`` in one compiled call."""
        raise NotImplementedError(f"integrator {self.name!r} has no compiled block stepping")

    def advance(self, system, s: State, dt: float, n: int):
        """``n`` steps from ``s`` in one compiled call keeping only the last state (a run nobody
        observes): ``(last state, steps done)``, fewer than ``n`` if the state became NaN/inf at
        the next one; None if this integrator has no such loop (the run then uses ``step_block``)."""
        return None

    def step_columns(self, system, s: State, dt: float, n: int, buffers, n0: int = 0):
        """``step_block`` keeping only the columns ``buffers.cols`` of the rows (a run whose
        observers read only those): the same result triple; None if this integrator has no such
        loop (the run then keeps whole rows)."""
        return None

    def step_values(self, system, s: State, dt: float, S, plan):
        """``S.shape[0]`` steps from ``s`` with the values of ``plan`` (a
        ``topopt_gran.solve.recording.RecordingPlan``) written into the rows of ``S``, in one
        compiled call: the last state; False if it came out NaN/inf (the run steps that block
        again by columns); None if this integrator has no such loop."""
        return None

    def steps_back(self) -> int:
        """How many accelerations before a state its next step reads besides the state itself
        (Newmark's extrapolated guess: 2). A checkpoint keeps them, so that a segment recomputed
        from it (``topopt_gran.adjoint.history``) steps as the run did."""
        return 0

    def resume(self, s: State, before: list) -> None:
        """Step on from ``s`` (a checkpoint's copy) with the ``steps_back()`` accelerations
        ``before`` it, newest first, as the run did from the state they came with."""

    #: threads of the compiled explicit loops (``integrators/explicit_threads.py``); 1: serial
    threads: int = 1

    def thread_count(self, threads) -> int:
        """``threads`` checked for this integrator: 1 always; more only for a compiled explicit one
        (``check_threads``: 1 .. numba's thread limit)."""
        if isinstance(threads, int) and not isinstance(threads, bool) and threads == 1:
            return 1  # the serial loop: numba stays out of the registry's import
        if self.implicit:
            raise InputError(f"threads={threads!r}: the implicit {self.name} steps on one thread; threads apply "
                             "to the explicit integrators verlet and rk4 (drop threads, or use --integrator verlet)")
        if not getattr(self, "compiled", False):
            raise InputError(f"threads={threads!r}: threads step the compiled loops; with compiled=False the run "
                             "steps in Python on one thread (drop threads, or compiled=False)")
        return check_threads(threads)

    def run_scope(self):
        """What a run of this integrator sets in the process while it steps (a context manager):
        subnormal numbers flushed to zero on the threads that step it (``solve/subnormals``: an
        operation on one cost a microcode assist, a third of the 20 x 20 filled packing's step), and
        on several threads BLAS on one: the observers' and the response partials' small products run
        between the threaded blocks, and OpenBLAS's own threads would fight numba's OpenMP workers
        (still spinning after a region) for the cores (measured: the energy drift's product made a
        threaded cube_dispersion step 2x the serial one; docs/solvers.md); OpenBLAS's workers still
        spinning from a call before the run are stopped (``blas_on_the_caller``)."""
        scope = contextlib.ExitStack()
        scope.enter_context(subnormals.flushed(self.threads))
        if self.threads > 1:
            scope.enter_context(blas_on_the_caller())
        return scope

    def critical_dt(self, omega_max: float, damping_rate: float) -> float:
        """The largest stable step at the highest frequency ``omega_max`` (rad/s) and the damping
        bound ``damping_rate`` (1/s) of ``topopt_gran.solve.stability``: ``c / omega_max``."""
        return self.stability_constant / omega_max if omega_max > 0 else math.inf

    @property
    def has_adjoint(self) -> bool:
        """Whether this integrator's class defines its backward sweep."""
        return type(self).adjoint is not Integrator.adjoint

    def adjoint(self, system, history, response, dt: float):
        """The discrete adjoint of a run recorded in ``history`` (``topopt_gran.adjoint.history``):
        a :class:`~topopt_gran.solve.integrators.sensitivity.Sensitivity` of ``response``."""
        raise InputError(f"integrator {self.name!r} has no adjoint")
