"""Velocity Verlet on several threads: one large transient on both cores (issue 18, item 6).

The system's elements are split by :func:`topopt_gran.solve.compiled.partition_system`: thread
``t`` owns a slab of particles (one range of indices once they are renumbered slab by slab) and
the elements all of whose particles it owns; the few elements that join two slabs (the
``rest``) are evaluated first, on one thread. A bare step is then one parallel region: each
thread runs its part's force pass, which writes only its own rows of the force, and at once the
end of this step and the start of the next on its own dofs (``part_end``; they read dof ``i``
only). No two threads write one place, so there is no lock, no atomic and no colour barrier, and
the region's start is the step's only synchronisation. The rows and columns loops take a row
between the two halves of the dofs' update, so they end the region after the forces and update
the dofs in a second parallel loop.

The arithmetic per dof is ``explicit.py``'s; only the order in which the elements' forces are
summed into a particle touched by the rest differs (the rest first), so the states equal the
serial ones to rounding (tests/test_threads.py states the tolerance), and they do not depend on
how numba schedules the threads: the partition fixes every sum's order.

The loops are templates as in ``explicit.py`` (``topopt_gran.solve.compiled``): ``force_rest``
and ``force_parts`` are the partitioned system's generated force passes, and the templates with a
``prange`` compile with ``parallel=True`` in the module they are copied into. The drivers step the
renumbered state and hand back states, rows and columns in the system's numbering.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from topopt_gran.solve.compiled import loop_factory, partition_system
from topopt_gran.solve.integrators.base import State, row_times
from topopt_gran.solve.integrators.explicit import (_coefficients, _end_time, _finite, _finite_rows, _first_bad_step,
                                                     _store_columns, _verlet_correct, _verlet_end_range,
                                                     _verlet_predict_dof,
                                                     new_block, rk4_bare, rk4_columns, rk4_stages)


# --- templates (compiled per partitioned kernel set, parallel) -------------------------------
@njit(inline="always")
def _store_at(r, i, j, u, v, a, U, V, A):
    """``explicit._store`` of dof ``i`` into column ``j``."""
    U[r, j] = u[i]
    V[r, j] = v[i]
    A[r, j] = a[i]


def _threads_start(u, v, a, f, c_a, c_v0, dt, Ux, rest, parts, out, energies):
    """A step's first half on every dof (in parallel), then the force; returns the energy."""
    for i in prange(u.shape[0]):
        _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)
    return force(Ux, (rest, parts, energies), out)


def part_end(t, U, out, bounds, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more):
    """Thread ``t``'s dofs (``bounds[t] .. bounds[t + 1] - 1``, its own particles) right after its
    force pass, inside the same parallel region: this step's end and, if ``more``, the next one's
    start (``explicit._verlet_end_range``)."""
    _verlet_end_range(np.uint64(bounds[t]), np.uint64(bounds[t + 1]), u, v, a, out.reshape(u.shape[0]), M_inf,
                      c_a, c_v0, c_v1, dt, more)


def verlet_threads_bare(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, rest, parts, bounds, out, n_steps):
    """``explicit.verlet_bare`` on threads: the rest's forces, then one parallel region per step in
    which each thread runs its part's force pass and at once its own dofs (``part_end``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    energies = np.empty(len(parts))
    if n_steps == 0:
        return
    for i in prange(n_dof):
        _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)
    for r in range(n_steps):
        force_rest(Ux, rest, out)
        force_parts(Ux, parts, out, energies, bounds, u, v, a, M_inf, c_a, c_v0, c_v1, dt, r < n_steps - 1)


def verlet_threads_block(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, rest, parts, out, dofs, U, V, A, PE):
    """``explicit.verlet_block`` on threads: every row written (dof ``i`` of the renumbered state
    into column ``dofs[i]``) with its energy, the rows' finiteness tested as there (``_finite_rows``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    energies = np.empty(len(parts))
    for r in range(U.shape[0]):
        PE[r] = _threads_start(u, v, a, f, c_a, c_v0, dt, Ux, rest, parts, out, energies)
        for i in prange(n_dof):
            _verlet_correct(i, v, a, f, M_inf, c_v1)
            _store_at(r, i, dofs[i], u, v, a, U, V, A)
    return _finite_rows(U, V, U.shape[0])


def verlet_threads_columns(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, rest, parts, out, cols, U, V, A, PE):
    """``explicit.verlet_columns`` on threads (the columns copied after the dofs' pass)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    energies = np.empty(len(parts))
    for r in range(U.shape[0]):
        PE[r] = _threads_start(u, v, a, f, c_a, c_v0, dt, Ux, rest, parts, out, energies)
        for i in prange(n_dof):
            _verlet_correct(i, v, a, f, M_inf, c_v1)
        _store_columns(r, cols, u, v, a, U, V, A)
    return U.shape[0]


bare_loop = loop_factory(part_end, verlet_threads_bare)
block_loop = loop_factory(_threads_start, verlet_threads_block)
columns_loop = loop_factory(_threads_start, verlet_threads_columns)


def rk4_threads_block(u, v, a, M, free, dt, datas, out, dofs, U, V, A, PE):
    """``explicit.rk4_block`` on threads (rows as ``verlet_threads_block``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    work = np.empty((5, n_dof))
    for r in range(U.shape[0]):
        PE[r] = rk4_stages(u, v, a, M, free, dt, datas, out, work[0], work[1], work[2], work[3], work[4])
        for i in prange(n_dof):
            a[i] = -(f[i] * free[i]) / M[i]
            _store_at(r, i, dofs[i], u, v, a, U, V, A)
    return _finite_rows(U, V, U.shape[0])


# RK4's bare and columns loops are explicit.py's, compiled parallel with the partitioned ``force``
rk4_bare_loop = loop_factory(rk4_stages, rk4_bare)
rk4_block_loop = loop_factory(rk4_stages, rk4_threads_block)
rk4_columns_loop = loop_factory(rk4_stages, rk4_columns)


def _verlet_args(integ, ps, dt, bare):
    """What the Verlet loops take between ``M`` and ``out``: ``M_inf``, the coefficients and the
    partitioned force's data (the bare one: the threads' bounds too)."""
    return (ps.M_inf, *_coefficients(integ, dt), ps.rest_datas, ps.part_datas) + ((ps.bounds,) if bare else ())


def _rk4_args(integ, ps, dt, bare):
    """What the RK4 loops take between ``M`` and ``out``: ``free``, ``dt`` and the partitioned
    ``force``'s data."""
    return ps.free, dt, (ps.rest_datas, ps.part_datas, np.empty(len(ps.part_datas)))


@dataclass(frozen=True)
class Scheme:
    """An explicit integrator's threaded loops and ``args(integ, ps, dt, bare)``, what they take
    between ``M`` and ``out``."""

    bare: object
    block: object
    columns: object
    args: object


VERLET = Scheme(bare_loop, block_loop, columns_loop, _verlet_args)
RK4 = Scheme(rk4_bare_loop, rk4_block_loop, rk4_columns_loop, _rk4_args)


# --- drivers ------------------------------------------------------------------------------
def partitioned(system, threads: int):
    """``system`` partitioned for ``threads`` threads, built once per system and count."""
    cache = system.__dict__.setdefault("_partitions", {})
    if threads not in cache:
        cache[threads] = partition_system(system, threads)
    return cache[threads]


def _threaded(threads: int, run):
    """Call ``run()`` with numba's thread count set to ``threads`` (restored after)."""
    before = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        return run()
    finally:
        numba.set_num_threads(before)


@njit(parallel=True, cache=True)
def _gathered(u, v, a, dofs):
    """``u[dofs], v[dofs], a[dofs]``, new arrays, filled on numba's threads."""
    n = dofs.shape[0]
    U, V, A = np.empty(n), np.empty(n), np.empty(n)
    for k in prange(n):
        U[k] = u[dofs[k]]
        V[k] = v[dofs[k]]
        A[k] = a[dofs[k]]
    return U, V, A


@njit(parallel=True, cache=True)
def _scattered(U, V, A, dofs):
    """The arrays ``u, v, a`` with ``u[dofs] = U`` (and so on), new, filled on numba's threads
    (``dofs`` is a permutation: no two threads write one place)."""
    n = dofs.shape[0]
    u, v, a = np.empty(n), np.empty(n), np.empty(n)
    for k in prange(n):
        u[dofs[k]] = U[k]
        v[dofs[k]] = V[k]
        a[dofs[k]] = A[k]
    return u, v, a


def _renumbered(ps, s: State):
    """``s``'s ``u, v, a`` in the partition's numbering (copies the loops step in place). Compiled
    and threaded: numpy's fancy indexing there and back took 2.3-2.7x as long, 1.1 ms on 200 x 200
    with every site (``benchmarks/part_functions.py``)."""
    return _gathered(s.u, s.v, s.a, ps.dofs)


def _state(ps, t: float, u, v, a) -> State:
    """The state of renumbered ``u, v, a`` at time ``t``, in the system's numbering."""
    return State(t, *_scattered(u, v, a, ps.dofs))


def _run_rows(integ, system, s: State, dt: float, n: int, buffers, n0: int, call):
    """``call(ps, u, v, a, out, block)`` over ``n`` fresh rows from ``s`` (as ``explicit._advance``):
    ``(block of steps n0+1 .. n0+n, last state, rows written)``."""
    ps = partitioned(system, integ.threads)
    blk = new_block(n, system.ndof) if buffers is None else buffers.rows(0, n)
    u, v, a = _renumbered(ps, s)
    n_ok = _threaded(integ.threads, lambda: call(ps, u, v, a, np.zeros((system.n, system.dim)), blk))
    blk.t[:] = row_times(s.t, dt, n)
    blk.n0 = n0 + 1
    return blk, _state(ps, float(blk.t[n_ok - 1]) if n_ok else s.t, u, v, a), n_ok


def threads_step_block(integ, system, s: State, dt: float, n: int, buffers=None, n0: int = 0, scheme=VERLET):
    """``explicit.step_block`` (``rk4_step_block`` with ``scheme=RK4``) on ``integ.threads`` threads."""
    def call(ps, u, v, a, out, b):
        return scheme.block(ps)(u, v, a, ps.M, *scheme.args(integ, ps, dt, False), out, ps.dofs,
                                b.u, b.v, b.a, b.pe)

    return _run_rows(integ, system, s, dt, n, buffers, n0, call)


def threads_step_columns(integ, system, s: State, dt: float, n: int, buffers, n0: int = 0, scheme=VERLET):
    """``explicit.step_columns`` on threads; a block that ends NaN/inf is located by the rows loop."""
    def call(ps, u, v, a, out, b):
        cols = ps.new_dofs[b.cols]  # where the system's dofs ``b.cols`` are in the new numbering
        return scheme.columns(ps)(u, v, a, ps.M, *scheme.args(integ, ps, dt, False), out, cols,
                                  b.u, b.v, b.a, b.pe)

    blk, last, n_ok = _run_rows(integ, system, s, dt, n, buffers, n0, call)
    if _finite(last):
        return blk, last, n_ok
    last, n_ok = _first_bad_step(lambda st, m, b, k: threads_step_block(integ, system, st, dt, m, b, k, scheme),
                                 system, s, n, n0)
    return blk, last, n_ok


def threads_advance_bare(integ, system, s: State, dt: float, n: int, scheme=VERLET, run=None):
    """``explicit.advance_bare`` on threads: ``(last state, steps done)``. ``run(ps, u, v, a, out)``:
    another bare loop on the partition (``explicit_chunked``'s), else the scheme's."""
    ps = partitioned(system, integ.threads)
    if run is None:
        def run(ps, u, v, a, out):
            scheme.bare(ps)(u, v, a, ps.M, *scheme.args(integ, ps, dt, True), out, n)
    u, v, a = _renumbered(ps, s)
    _threaded(integ.threads, lambda: run(ps, u, v, a, np.zeros((system.n, system.dim))))
    last = _state(ps, _end_time(s.t, dt, n), u, v, a)
    if _finite(last):
        return last, n
    return _first_bad_step(lambda st, m, b, k: threads_step_block(integ, system, st, dt, m, b, k, scheme),
                           system, s, n, 0)
