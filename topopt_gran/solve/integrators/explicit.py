"""Compiled block stepping of the explicit integrators: the Newmark family with
``beta = 0`` (velocity Verlet) and RK4.

One call advances ``B`` steps inside numba, with the system's fused force
(``topopt_gran.solve.compiled``), and writes every state into the rows of a
:class:`~topopt_gran.solve.integrators.base.Block`. The arithmetic is that of
``NewmarkFamily.step``, operation for operation, so both give the same
states; the Python loop's per-step overhead (~15 us here, against ~12 us of
force kernel on a 762-body packing) is gone.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from topopt_gran.solve.compiled import fixed_infinite, loop_factory
from topopt_gran.solve.integrators.base import Block, State, block_rows, row_times


@njit(inline="always")
def _store(r, i, u, v, a, U, V, A):
    """Row r, dof i of the block."""
    U[r, i] = u[i]
    V[r, i] = v[i]
    A[r, i] = a[i]


#: sums whose order nothing depends on (finiteness tests, convergence norms) may be added in any
#: order: ``reassoc`` lets LLVM keep partial sums in a register, and the loop vectorises
SUM_MATH = {"reassoc", "nsz"}


@njit(nogil=True, error_model="numpy", fastmath=SUM_MATH, cache=True)
def _squares(x):
    """``sum x_i^2`` (non-finite if a value is, or if the squares overflow)."""
    total = 0.0
    for i in range(x.shape[0]):
        total += x[i] * x[i]
    return total


@njit(inline="always")
def _finite_rows(U, V, n_rows):
    """How many rows from the first are finite (their ``u_i^2 + v_i^2`` summed, the test ``_kept``
    makes of a row). A NaN or inf in ``u`` or ``v`` stays there in every later step, so when the
    last row is finite every row is; otherwise the first bad row is searched for (the rare path)."""
    if n_rows == 0 or np.isfinite(_squares(U[n_rows - 1]) + _squares(V[n_rows - 1])):
        return n_rows
    for r in range(n_rows):
        if not np.isfinite(_squares(U[r]) + _squares(V[r])):
            return r
    return n_rows


@njit(inline="always")
def _store_columns(r, cols, u, v, a, U, V, A):
    """Row r of a block of the columns ``cols``."""
    for q in range(cols.shape[0]):
        U[r, q] = u[cols[q]]
        V[r, q] = v[cols[q]]
        A[r, q] = a[cols[q]]


@njit(inline="always")
def _kept(r, norm, pe, PE):
    """Whether row r is finite (``norm``: its sum of ``u_i^2 + v_i^2``); if so its potential
    energy ``pe`` is kept."""
    if not np.isfinite(norm):
        return False
    PE[r] = pe
    return True


@njit(inline="always")
def _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt):
    """Dof i of the half of a Verlet step before the force: ``u``, the first half of ``v``; ``f`` cleared."""
    u[i] = (u[i] + dt * v[i]) + c_a * a[i]
    v[i] = v[i] + c_v0 * a[i]
    f[i] = 0.0


@njit(inline="always")
def _verlet_predict(u, v, a, f, c_a, c_v0, dt):
    for i in range(u.shape[0]):
        _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)


@njit(inline="always")
def _verlet_correct(i, v, a, f, M_inf, c_v1):
    """Dof i of the half after the force: ``a`` from ``f``, the second half of ``v``."""
    a[i] = -f[i] / M_inf[i]
    v[i] = v[i] + c_v1 * a[i]


@njit(inline="always")
def _verlet_end_start(i, u, v, f, M_inf, c_a, c_v0, c_v1, dt):
    """``_verlet_correct`` then ``_verlet_predict_dof`` of dof i, the same expressions on the same
    values (so the same bits), each array read once and the new ``a_i``, ``v_i`` kept in registers:
    LLVM cannot tell the arrays apart, so in the two-call form it reloaded what it had just stored.
    ``a_i`` is not stored: the next step's end computes it again from its force, so only a call's
    last step (``_verlet_correct``) leaves ``a``, and ``a`` is one array less to write a step.
    1.3-1.5x a dof against stop 30's form, which stored ``a`` and read ``M`` and ``free``, and 1.4-2.2x
    against the two-call form (``benchmarks/kernel_floor.py``, "dof pass")."""
    ai = -f[i] / M_inf[i]
    vi = v[i] + c_v1 * ai
    u[i] = (u[i] + dt * vi) + c_a * ai
    v[i] = vi + c_v0 * ai
    f[i] = 0.0


@njit(inline="always")
def _verlet_end_range(lo, hi, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt, more):
    """Dofs ``lo .. hi - 1``: this step's end and, if ``more``, the next one's start (else the end
    alone, ``a`` written). Pass ``lo``, ``hi`` unsigned: a signed ``range(lo, hi)`` stays scalar. The
    threads' parts (``part_end``) and the chunks' particles (``chunk_end``) step their dofs so."""
    if more:
        for i in range(lo, hi):
            _verlet_end_start(i, u, v, f, M_inf, c_a, c_v0, c_v1, dt)
    else:
        for i in range(lo, hi):
            _verlet_correct(i, v, a, f, M_inf, c_v1)


@njit(inline="always")
def _verlet_end(last, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt):
    """A step's end on every dof and, unless it is the ``last`` of the call, the next step's start
    in the same pass (each reads dof i only); the last is left ended, as the next call begins with
    a start, and is the only one that writes ``a``."""
    if last:
        for i in range(u.shape[0]):
            _verlet_correct(i, v, a, f, M_inf, c_v1)
    else:
        for i in range(u.shape[0]):
            _verlet_end_start(i, u, v, f, M_inf, c_a, c_v0, c_v1, dt)


@njit(inline="always")
def _ended_columns(r, cols, u, v, f, M_inf, c_v1, U, V, A):
    """Row r of the columns ``cols`` as ``_verlet_correct`` will leave them, computed beside it
    (the same expressions on the same values, so the same bits): the step's end and the next
    step's start then stay one pass over every dof, which vectorises, with no store between."""
    for q in range(cols.shape[0]):
        c = cols[q]
        ac = -f[c] / M_inf[c]
        U[r, q] = u[c]
        V[r, q] = v[c] + c_v1 * ac
        A[r, q] = ac


# The loops below are templates (``topopt_gran.solve.compiled.loop_factory``): copied into a module
# generated per set of element kernels, where ``force`` is the system's fused force, and compiled
# there with ``njit(nogil=True, error_model="numpy", cache=True)`` (nogil: the adjoint's prefetch
# thread recomputes segments while the sweep runs; error_model: compiled.SERIAL). They are never
# called as they stand. The Verlet loops take ``M`` and ``M_inf`` (``fixed_infinite``): ``M`` is
# read only where a mass weighs a velocity (the energy drift's kinetic sum), ``M_inf`` by the
# dof passes; the RK4 loops take ``M`` and ``free``.
def verlet_block(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, U, V, A, PE, energies):
    """Advance ``U.shape[0]`` steps in place; return how many rows are finite, from the first (all
    of them, normally; the caller keeps only those). One pass over the dofs per step: this step's
    end, its row, and the next step's start (each reads dof i only), with no sum in it, so it
    vectorises (the finiteness test is ``_finite_rows``, once a block); the last row is left
    ended, not started, as the next call begins with a start. ``energies`` False: ``PE`` is left
    NaN and the force pass sums no energy (``Block.energies``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = U.shape[0]
    if n_rows == 0:
        return 0
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_rows):
        if energies:
            PE[r] = force(Ux, datas, out)
        else:
            force_without_energy(Ux, datas, out)
            PE[r] = np.nan
        if r == n_rows - 1:
            for i in range(n_dof):
                _verlet_correct(i, v, a, f, M_inf, c_v1)
                _store(r, i, u, v, a, U, V, A)
        else:
            for i in range(n_dof):
                _verlet_correct(i, v, a, f, M_inf, c_v1)
                _store(r, i, u, v, a, U, V, A)
                _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)
    return _finite_rows(U, V, n_rows)


def bare_step(Ux, datas, out, last, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt):
    """A step of ``verlet_bare`` after its start: the force, then this step's end and, unless
    ``last``, the next one's start. A function of its own, which the loop calls: written in the
    loop's body, the same code ran 1.06-1.14x slower a step (the same bits; docs/solvers.md,
    "Steps in functions of their own")."""
    force_without_energy(Ux, datas, out)
    _verlet_end(last, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


def verlet_bare(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, n_steps):
    """``verlet_block``'s arithmetic for ``n_steps`` steps with nothing kept but the last state
    (no rows, no per-step check: NaN/inf persist, so the caller checks the end)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    if n_steps == 0:
        return
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_steps):
        bare_step(Ux, datas, out, r == n_steps - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


def columns_step(r, last, cols, Ux, datas, out, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt, U, V, A):
    """A step of ``verlet_columns`` after its start: the force, row r's columns, the dofs; its
    energy returned. A function of its own, which the loop calls, as ``bare_step`` (written in the
    loop's body: 1.08-1.12x slower a step, ``benchmarks/step_functions.py``)."""
    pe = force(Ux, datas, out)
    _ended_columns(r, cols, u, v, f, M_inf, c_v1, U, V, A)
    _verlet_end(last, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)
    return pe


def verlet_columns(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, cols, U, V, A, PE):
    """``verlet_block`` keeping the columns ``cols`` of the rows only (and every row's energy);
    no per-step check, as ``verlet_bare``, and its one pass over the dofs per step: each row's
    columns are taken first (``_ended_columns``, in ``columns_step``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = U.shape[0]
    if n_rows == 0:
        return 0
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_rows):
        PE[r] = columns_step(r, r == n_rows - 1, cols, Ux, datas, out, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt,
                             U, V, A)
    return n_rows


@njit(inline="always")
def _ended_velocity(i, v, f, M_inf, c_v1):
    """Dof i's velocity as ``_verlet_correct`` will leave it (``_ended_columns``' expressions)."""
    return v[i] + c_v1 * (-f[i] / M_inf[i])


@njit(inline="always")
def _ended_kinetic(r, dofs, mass, v, f, M_inf, c_v1, S):
    """``S[r, j] = (m_j / 2) |v_j|^2`` at the step's end, item ``j``'s velocities the dofs
    ``dofs[j d : (j + 1) d]``, squared and summed from 0 in the order of
    ``responses.kernels.kinetic_rows``: the same bits. Written out for d = 2 and 3 (a loop of
    unknown length per item cost 3x, as in the Hertz kernels' gaps)."""
    dim = dofs.shape[0] // mass.shape[0]
    for j in range(mass.shape[0]):
        if dim == 2:
            x0 = _ended_velocity(dofs[2 * j], v, f, M_inf, c_v1)
            x1 = _ended_velocity(dofs[2 * j + 1], v, f, M_inf, c_v1)
            squares = (0.0 + x0 * x0) + x1 * x1
        elif dim == 3:
            x0 = _ended_velocity(dofs[3 * j], v, f, M_inf, c_v1)
            x1 = _ended_velocity(dofs[3 * j + 1], v, f, M_inf, c_v1)
            x2 = _ended_velocity(dofs[3 * j + 2], v, f, M_inf, c_v1)
            squares = ((0.0 + x0 * x0) + x1 * x1) + x2 * x2
        else:
            squares = 0.0
            for c in range(dim):
                x = _ended_velocity(dofs[j * dim + c], v, f, M_inf, c_v1)
                squares += x * x
        S[r, j] = (0.5 * mass[j]) * squares


@njit(inline="always")
def _shared(r, pair_element, pair_item, pair_share, ebuf, S):
    """``S[r, item] += share * energy`` of every (element, item) pair, in order (``share_rows``'
    expression)."""
    for p in range(pair_item.shape[0]):
        S[r, pair_item[p]] += pair_share[p] * ebuf[pair_element[p]]


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "nsz"})
def _total_kinetic(v, f, M, M_inf, c_v1):
    """``sum (M_i / 2) v_i^2`` over every dof at the step's end (``_ended_velocity``). The sum may
    be reordered, so that it vectorises: only the energy drift reads it, against a ``(v v) @ M``
    that sums in BLAS's order anyway. ``error_model="numpy"`` as the generated loops: python's
    zero-divisor test kept the division scalar (2.6x, ``benchmarks/recording_cost.py --kernels``)."""
    total = 0.0
    for i in range(v.shape[0]):
        x = _ended_velocity(i, v, f, M_inf, c_v1)
        total += M[i] * (x * x)
    return 0.5 * total


def record_row(r, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, S):
    """Row r of the values ``S`` of the responses recorded in the loop, at the step's end, before
    its dofs are stepped: every item's kinetic energy plus its shares of its elements' energies
    (``energies``, the subsets' element kernels), in the order ``ParticleEnergy.values_block`` adds
    them. A function of its own, as ``values_step`` (``bare_step``'s reason)."""
    _ended_kinetic(r, dofs, mass, v, f, M_inf, c_v1, S)
    energies(Ux, edatas, offsets, ebuf)
    _shared(r, pair_element, pair_item, pair_share, ebuf, S)


def values_step(r, last, u, v, a, M_inf, c_a, c_v0, c_v1, dt, datas, out, Ux, f, dofs, mass, edatas, offsets, ebuf,
                pair_element, pair_item, pair_share, S):
    """A step of ``verlet_values`` after its start, with no total energy recorded: the force (its
    energy sum left out), row r (``record_row``), then the dofs (``bare_step``'s end). A function
    of its own, which the loop calls, as ``bare_step``; the total energy's code is in another
    (``values_step_totals``): in the same function, even unused, it cost this step the gain."""
    force_without_energy(Ux, datas, out)
    record_row(r, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, S)
    _verlet_end(last, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


def values_step_totals(r, last, u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, Ux, f, dofs, mass, edatas,
                       offsets, ebuf, pair_element, pair_item, pair_share, totals, S):
    """``values_step`` with the system's total energy (``_total_kinetic`` plus the force pass's
    potential energy) written in each of the columns ``totals`` of row r."""
    pe = force(Ux, datas, out)
    record_row(r, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, S)
    energy = _total_kinetic(v, f, M, M_inf, c_v1) + pe
    for c in range(totals.shape[0]):
        S[r, totals[c]] = energy
    _verlet_end(last, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


def verlet_values(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, dofs, mass, edatas, offsets, ebuf,
                  pair_element, pair_item, pair_share, totals, S):
    """``verlet_columns`` writing, instead of columns, the values of the responses recorded in the
    loop (``topopt_gran.solve.recording``): row r of ``S`` holds every item's kinetic energy plus
    its shares of its elements' energies (``record_row``), and in each of the columns ``totals``
    the system's total energy (``values_step_totals``). No per-step check (the caller tests the
    last state, as for ``verlet_columns``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = S.shape[0]
    if n_rows == 0:
        return 0
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    if totals.shape[0] > 0:
        for r in range(n_rows):
            values_step_totals(r, r == n_rows - 1, u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, Ux, f, dofs,
                               mass, edatas, offsets, ebuf, pair_element, pair_item, pair_share, totals, S)
    else:
        for r in range(n_rows):
            values_step(r, r == n_rows - 1, u, v, a, M_inf, c_a, c_v0, c_v1, dt, datas, out, Ux, f, dofs, mass, edatas,
                        offsets, ebuf, pair_element, pair_item, pair_share, S)
    return n_rows


block_loop = loop_factory(verlet_block)
bare_loop = loop_factory(bare_step, verlet_bare)
columns_loop = loop_factory(columns_step, verlet_columns)
values_loop = loop_factory(record_row, values_step, values_step_totals, verlet_values)


def new_block(n_rows: int, ndof: int) -> Block:
    return Block(0, np.empty(n_rows), np.empty((n_rows, ndof)), np.empty((n_rows, ndof)),
                 np.empty((n_rows, ndof)), np.empty(n_rows))


def _advance(system, s: State, dt: float, n: int, buffers, n0: int, loop):
    """Run ``loop(u, v, a, out, blk)`` over ``n`` fresh rows from ``s``: ``(block of steps
    n0+1 .. n0+n, last state, rows written)``; fewer rows than ``n`` means the state became
    NaN/inf at the next one."""
    blk = new_block(n, system.ndof) if buffers is None else buffers.rows(0, n)
    u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
    n_ok = loop(u, v, a, np.zeros((system.n, system.dim)), blk)
    blk.t[:] = row_times(s.t, dt, n)
    blk.n0 = n0 + 1
    return blk, State(float(blk.t[n_ok - 1]) if n_ok else s.t, u, v, a), n_ok


def _coefficients(integ, dt: float) -> tuple:
    """``(c_a, c_v0, c_v1, dt)`` of the explicit Newmark step (beta = 0: Verlet)."""
    return (0.5 - integ.beta) * dt * dt, (1.0 - integ.gamma) * dt, integ.gamma * dt, dt


def verlet_constants(integ, system, dt: float) -> tuple:
    """What the Verlet loops take between ``M`` and ``datas``: ``M_inf`` and the coefficients."""
    return (fixed_infinite(system.M, system.free), *_coefficients(integ, dt))


def rk4_constants(system, dt: float) -> tuple:
    """What the RK4 loops take between ``M`` and ``datas``: ``free`` and ``dt``."""
    return system.free.astype(float), dt


def step_block(integ, system, s: State, dt: float, n: int, buffers: Block | None = None, n0: int = 0):
    """``n`` explicit Newmark steps from ``s`` in one compiled call (see ``_advance``)."""
    cs = system.compiled
    run = block_loop(cs)
    c = verlet_constants(integ, system, dt)
    return _advance(system, s, dt, n, buffers, n0, lambda u, v, a, out, b: run(
        u, v, a, system.M, *c, cs.datas, out, b.u, b.v, b.a, b.pe, b.energies))


def _finite(s: State) -> bool:
    """Whether ``s`` is finite: NaN/inf in ``u`` or ``v`` persist, so the end of a block tells."""
    return bool(np.isfinite(s.u).all() and np.isfinite(s.v).all())


def stepped_to_first_bad(step, s: State, n: int, chunk: int):
    """``(last state, steps done)`` of ``n`` steps from ``s`` taken ``chunk`` at a time by
    ``step(state, m, done) -> (block, state, rows good)``, up to the first NaN/inf step."""
    done, state = 0, s
    while done < n:
        m = min(chunk, n - done)
        _, state, n_ok = step(state, m, done)
        done += n_ok
        if n_ok < m:
            break
    return state, done


def _first_bad_step(rows_loop, system, s: State, n: int, n0: int):
    """``(last state, steps done)`` of ``n`` steps from ``s`` stepped again with whole rows by
    ``rows_loop(state, m, buffers, n0)`` (a ``step_block``), a few at a time (``block_rows``: the
    memory of a normal block, not ``n`` rows of a large scene), up to the first NaN/inf step."""
    buffers = new_block(min(block_rows(system.ndof), n), system.ndof)
    return stepped_to_first_bad(lambda st, m, done: rows_loop(st, m, buffers.rows(0, m), n0 + done), s, n,
                                len(buffers))


def _columns(system, s: State, dt: float, n: int, buffers: Block, n0: int, loop, consts, rows_loop):
    """``loop`` (a columns template) over ``n`` rows of the columns ``buffers.cols``, as
    ``_advance``, taking ``consts`` between ``M`` and ``datas``; a block that ends NaN/inf is stepped again by ``rows_loop`` to locate its first
    bad step (the columns of the rows before it are the valid ones)."""
    cs = system.compiled
    run = loop(cs)
    blk, last, n_ok = _advance(system, s, dt, n, buffers, n0, lambda u, v, a, out, b: run(
        u, v, a, system.M, *consts, cs.datas, out, b.cols, b.u, b.v, b.a, b.pe))
    if _finite(last):
        return blk, last, n_ok
    last, n_ok = _first_bad_step(rows_loop, system, s, n, n0)
    return blk, last, n_ok


def step_columns(integ, system, s: State, dt: float, n: int, buffers: Block, n0: int = 0):
    """``step_block`` writing only the columns ``buffers.cols`` of the rows (for observers that
    read only those): the same states bit for bit."""
    return _columns(system, s, dt, n, buffers, n0, columns_loop, verlet_constants(integ, system, dt),
                    lambda st, m, b, k: step_block(integ, system, st, dt, m, b, k))


def step_values(integ, system, s: State, dt: float, S: np.ndarray, plan):
    """``S.shape[0]`` Verlet steps from ``s`` recording ``plan``'s values (a
    :class:`~topopt_gran.solve.recording.RecordingPlan`) into the rows of ``S``: the last state, or
    None if it is NaN/inf (nothing is kept then: the caller steps the block again by columns,
    which finds the first bad step)."""
    run, consts = values_loop(plan.compiled(system)), verlet_constants(integ, system, dt)
    return _values(system, s, dt, S, lambda u, v, a, out: run(
        u, v, a, system.M, *consts, system.compiled.datas, out, *plan.loop_data, S))


def _values(system, s: State, dt: float, S: np.ndarray, run):
    """``run(u, v, a, out)`` (a values loop's ``S.shape[0]`` steps in place) from ``s``: the last
    state, or None if it is NaN/inf (``step_values``)."""
    u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
    run(u, v, a, np.zeros((system.n, system.dim)))
    last = State(_end_time(s.t, dt, S.shape[0]), u, v, a)
    return last if _finite(last) else None


def new_column_block(n_rows: int, cols: np.ndarray) -> Block:
    """A block of ``n_rows`` rows of the columns ``cols`` (sorted dofs)."""
    blk = new_block(n_rows, len(cols))
    blk.cols = cols
    return blk


def _end_time(t0: float, dt: float, n: int) -> float:
    """The time after ``n`` steps, summed step by step as ``_advance`` does (the same float)."""
    return float(row_times(t0, dt, n)[-1]) if n else float(t0)


def _bare(system, s: State, dt: float, n: int, run, rows_loop):
    """``run(u, v, a, out)`` (a bare loop's ``n`` steps in place) from ``s``: ``(last state, steps
    done)``; a run that ends NaN/inf is stepped again by ``rows_loop`` (``_first_bad_step``) to find
    its first bad step (the rare path costs the steps twice)."""
    u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
    run(u, v, a, np.zeros((system.n, system.dim)))
    last = State(_end_time(s.t, dt, n), u, v, a)
    if _finite(last):
        return last, n
    return _first_bad_step(rows_loop, system, s, n, 0)


def advance_bare(integ, system, s: State, dt: float, n: int):
    """``n`` explicit Newmark steps from ``s`` keeping nothing but the last state, for a run that no
    observer, recorder or hook reads: ``(last state, steps done)``, the states of ``step_block``
    bit for bit."""
    cs, consts = system.compiled, verlet_constants(integ, system, dt)
    return _bare(system, s, dt, n, lambda u, v, a, out: bare_loop(cs)(u, v, a, system.M, *consts, cs.datas, out, n),
                 lambda st, m, b, k: step_block(integ, system, st, dt, m, b, k))


# --- RK4 -------------------------------------------------------------------------------
def rk4_stages(u, v, a, M, free, dt, datas, out, Us, k2u, k3u, k2v, k3v):
    """One ``RK4.step`` in place, operation for operation, up to the new state's force (in
    ``out``, its energy returned): the caller sets ``a`` from it. ``Us``, ``k*``: work arrays.
    ``prange``: a plain ``range`` here; the threaded loops (``explicit_threads.py``) compile the
    same source parallel, with the partitioned ``force``."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    shape = out.shape
    h, c6 = 0.5 * dt, dt / 6.0
    Ux = Us.reshape(shape)
    for i in prange(n_dof):
        k2u[i] = v[i] + h * a[i]
        Us[i] = u[i] + h * v[i]
        f[i] = 0.0
    force(Ux, datas, out)
    for i in prange(n_dof):
        k2v[i] = -(f[i] * free[i]) / M[i]
        k3u[i] = v[i] + h * k2v[i]
        Us[i] = u[i] + h * k2u[i]
        f[i] = 0.0
    force(Ux, datas, out)
    for i in prange(n_dof):
        k3v[i] = -(f[i] * free[i]) / M[i]
        Us[i] = u[i] + dt * k3u[i]
        f[i] = 0.0
    force(Ux, datas, out)
    for i in prange(n_dof):
        k4v = -(f[i] * free[i]) / M[i]
        k4u = v[i] + dt * k3v[i]
        un = u[i] + c6 * (((v[i] + 2.0 * k2u[i]) + 2.0 * k3u[i]) + k4u)
        v[i] = v[i] + c6 * (((a[i] + 2.0 * k2v[i]) + 2.0 * k3v[i]) + k4v)
        u[i] = un
        f[i] = 0.0
    return force(u.reshape(shape), datas, out)


def rk4_block(u, v, a, M, free, dt, datas, out, U, V, A, PE):
    """``RK4.step`` ``U.shape[0]`` times in place (``rk4_stages``); rows as above."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    work = np.empty((5, n_dof))
    for r in range(U.shape[0]):
        PE[r] = rk4_stages(u, v, a, M, free, dt, datas, out, work[0], work[1], work[2], work[3], work[4])
        for i in range(n_dof):
            a[i] = -(f[i] * free[i]) / M[i]
            _store(r, i, u, v, a, U, V, A)
    return _finite_rows(U, V, U.shape[0])


def rk4_bare(u, v, a, M, free, dt, datas, out, n_steps):
    """``rk4_block`` keeping nothing but the last state (as ``verlet_bare``; ``prange`` as in
    ``rk4_stages``: threaded, ``explicit_threads.py`` runs this source as it stands)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    work = np.empty((5, n_dof))
    for _ in range(n_steps):
        rk4_stages(u, v, a, M, free, dt, datas, out, work[0], work[1], work[2], work[3], work[4])
        for i in prange(n_dof):
            a[i] = -(f[i] * free[i]) / M[i]


def rk4_columns(u, v, a, M, free, dt, datas, out, cols, U, V, A, PE):
    """``rk4_block`` keeping the columns ``cols`` of the rows only (as ``verlet_columns``; run
    threaded as it stands, as ``rk4_bare``)."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    work = np.empty((5, n_dof))
    for r in range(U.shape[0]):
        PE[r] = rk4_stages(u, v, a, M, free, dt, datas, out, work[0], work[1], work[2], work[3], work[4])
        for i in prange(n_dof):
            a[i] = -(f[i] * free[i]) / M[i]
        _store_columns(r, cols, u, v, a, U, V, A)
    return U.shape[0]


rk4_block_loop = loop_factory(rk4_stages, rk4_block)
rk4_bare_loop = loop_factory(rk4_stages, rk4_bare)
rk4_columns_loop = loop_factory(rk4_stages, rk4_columns)


def rk4_step_block(system, s: State, dt: float, n: int, buffers: Block | None = None, n0: int = 0):
    """``n`` RK4 steps from ``s`` in one compiled call (see ``_advance``)."""
    cs = system.compiled
    run = rk4_block_loop(cs)
    c = rk4_constants(system, dt)
    return _advance(system, s, dt, n, buffers, n0, lambda u, v, a, out, b: run(
        u, v, a, system.M, *c, cs.datas, out, b.u, b.v, b.a, b.pe))


def rk4_advance_bare(system, s: State, dt: float, n: int):
    """``n`` RK4 steps keeping nothing but the last state (see ``advance_bare``)."""
    cs, consts = system.compiled, rk4_constants(system, dt)
    return _bare(system, s, dt, n, lambda u, v, a, out: rk4_bare_loop(cs)(u, v, a, system.M, *consts, cs.datas, out, n),
                 lambda st, m, b, k: rk4_step_block(system, st, dt, m, b, k))


def rk4_step_columns(system, s: State, dt: float, n: int, buffers: Block, n0: int = 0):
    """``rk4_step_block`` writing only the columns ``buffers.cols`` (see ``step_columns``)."""
    return _columns(system, s, dt, n, buffers, n0, rk4_columns_loop, rk4_constants(system, dt),
                    lambda st, m, b, k: rk4_step_block(system, st, dt, m, b, k))
