"""The compiled backward sweeps of the explicit integrators (MODEL.md section 7).

The same recursions as ``newmark.newmark_adjoint`` (beta = 0) and
``rk4.rk4_adjoint``, run block by block in numba around the system's
fused adjoint kernel (``topopt_gran.solve.compiled``), for forward runs that
stepped in compiled blocks (``integrators/explicit.py``). The response's
partials of a whole block come from its ``block_partials``; a worker thread
prepares the next block (a checkpointed segment's recomputation, those
partials) while the current one is swept (``_blocks_ahead``): the loops
release the GIL, so on two cores the two overlap; on one (the process's CPU
affinity) the thread is not started, since the two would take turns and the
handoffs are pure cost (``prefetch_pays``). The results equal the
step-by-step sweeps to round-off (tests/test_compiled.py).
"""
from __future__ import annotations

import contextlib
import os
import queue
import threading

import numpy as np
from numba import njit

from topopt_gran.solve.compiled import loop_factory
from topopt_gran.solve.integrators.base import blas_on_the_caller
from topopt_gran.solve.integrators.sensitivity import Sensitivity


@njit(cache=True)
def _scatter_row(idx, vals, r, dense):
    for k in range(idx.shape[0]):
        dense[idx[k]] += vals[r, k]


@njit(cache=True)
def _clear(idx, dense):
    for k in range(idx.shape[0]):
        dense[idx[k]] = 0.0


# The sweeps below are templates (``topopt_gran.solve.compiled.loop_factory``): copied into a module
# generated per set of element kernels, where ``force`` and ``adjoint`` are the system's fused
# kernels, and compiled there with ``njit(nogil=True, cache=True)``. Never called as they stand.
def verlet_backward(U, A, iu, GU, iv, GV, ia, GA, free_over_M, free, c_a, c_v0, c_v1, dt, datas, out, lam, mu,
                    nu, g_mass_dof, gs, last_row):
    """Rows ``B - 1 .. last_row`` of a block: ``newmark_adjoint``'s recursion with beta = 0
    (``lam = rhs / M``, as a product with ``free / M``), in place on ``(mu, nu)``, the
    accumulators and ``gs``. One pass over the dofs per row: row r's ``mu`` update and
    row r-1's ``nu``, ``lam`` and mass term only read index i."""
    n_dof = free.shape[0]
    f = out.reshape(n_dof)
    L = lam.reshape(out.shape)
    gu, gv, ga = np.zeros(n_dof), np.zeros(n_dof), np.zeros(n_dof)
    last = U.shape[0] - 1
    if last < last_row:  # nothing to do (the block of step 0 alone)
        return
    _scatter_row(iv, GV, last, gv)
    _scatter_row(ia, GA, last, ga)
    for i in range(n_dof):  # lam of the block's last row, from the (mu, nu) carried in
        carry = c_a * mu[i] + c_v0 * nu[i]
        nu[i] = (gv[i] + dt * mu[i]) + nu[i]
        lam[i] = ((ga[i] + c_v1 * nu[i]) + carry) * free_over_M[i]
        g_mass_dof[i] += lam[i] * A[last, i]
    _clear(iv, gv)
    _clear(ia, ga)
    for r in range(last, last_row - 1, -1):
        adjoint(U[r].reshape(out.shape), datas, L, out, gs)
        _scatter_row(iu, GU, r, gu)
        if r > last_row:
            _scatter_row(iv, GV, r - 1, gv)
            _scatter_row(ia, GA, r - 1, ga)
            for i in range(n_dof):
                m = (gu[i] - f[i] * free[i]) + mu[i]
                f[i] = 0.0  # ready for the next row
                carry = c_a * m + c_v0 * nu[i]
                nv = (gv[i] + dt * m) + nu[i]
                li = ((ga[i] + c_v1 * nv) + carry) * free_over_M[i]
                mu[i], nu[i], lam[i] = m, nv, li
                g_mass_dof[i] += li * A[r - 1, i]
            _clear(iv, gv)
            _clear(ia, ga)
        else:
            for i in range(n_dof):
                mu[i] = (gu[i] - f[i] * free[i]) + mu[i]
                f[i] = 0.0
        _clear(iu, gu)


backward_loop = loop_factory(verlet_backward)


def prefetch_pays() -> bool:
    """Whether the prefetch thread can run beside the sweep: the process may use a second CPU
    (its affinity). On one CPU the worker only takes turns with the sweep, and the handoffs cost
    time (measured: benchmarks/adjoint.py, the ``on``/``off`` columns of the 1-core row)."""
    affinity = getattr(os, "sched_getaffinity", None)  # Linux; elsewhere the CPU count
    return (len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)) > 1


#: The share of the blocks whose response partials the worker thread computes beside a checkpointed
#: history's recomputation (the sweep's side computes the others, after its kernel): 1 all of
#: them, 0 none, 1/2 every other block, so that each side gets half. Since stop 31 the
#: recomputation is the shorter side on the reference case, and all on the worker was 4-6 %
#: faster than none (to stop 30 it was the longer one); ``benchmarks/adjoint.py --partials``
#: compares the shares, interleaved (docs/adjoint.md).
PARTIALS_WITH_RECOMPUTATION = 1.0


def _worker_takes(k: int, share: float) -> bool:
    """Whether the worker computes block ``k``'s partials: ``share`` of the blocks, spread evenly."""
    return int((k + 1) * share) > int(k * share)


def _blocks_ahead(history, response, pipeline: bool | None):
    """``(block, its partials)``, last block first. With ``pipeline`` a worker thread
    prepares the next block while the caller sweeps the current one: the compiled loops
    release the GIL, so on two cores the two overlap. ``None``: with a worker thread where
    it pays (``prefetch_pays``) and the history's recomputation is not threaded itself. The
    worker computes the response's partials too, beside a recomputation those of the share
    ``PARTIALS_WITH_RECOMPUTATION`` of the blocks (docs/adjoint.md)."""
    if pipeline is None:  # a threaded recomputation takes the cores itself: no worker thread beside it
        pipeline = prefetch_pays() and getattr(getattr(history, "integrator", None), "threads", 1) == 1
    if not pipeline:
        for blk in history.backward_blocks():
            yield blk, response.block_partials(blk)
        return
    share = PARTIALS_WITH_RECOMPUTATION if getattr(history, "recomputes", False) else 1.0
    with contextlib.closing(_prefetched(history, response, share)) as blocks:
        for blk, P in blocks:  # closing: an abandoned sweep stops the worker at once
            yield blk, (P if P is not None else response.block_partials(blk))


def _prefetched(history, response, share: float = 1.0):
    """``(block, its partials or None)`` from a worker thread running one block ahead
    (the partials of the ``share`` of the blocks ``_worker_takes``); each block is released once
    the caller asks for the next."""
    handoff, stop = queue.Queue(maxsize=1), threading.Event()

    def produce():
        try:
            for k, blk in enumerate(history.backward_blocks(n_buffers=2)):
                item = (blk, response.block_partials(blk) if _worker_takes(k, share) else None)
                while not stop.is_set():
                    try:
                        handoff.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            handoff.put(None)
        except BaseException as exc:  # handed to the sweep, which raises it
            handoff.put(exc)

    worker = threading.Thread(target=produce, name="adjoint-prefetch", daemon=True)
    with blas_on_the_caller():  # the worker and the sweep take both cores: no BLAS worker beside them
        worker.start()
        try:
            while (item := handoff.get()) is not None:
                if isinstance(item, BaseException):
                    raise item
                yield item
                history.release(item[0])
        finally:
            stop.set()
            while worker.is_alive():  # unblock a producer waiting for a buffer or the handoff
                try:
                    blk, _ = handoff.get(timeout=0.1)
                    history.release(blk)
                except (queue.Empty, TypeError, ValueError, KeyError):
                    pass
            worker.join()


def explicit_newmark_adjoint(system, integ, history, response, dt, pipeline: bool | None = None) -> Sensitivity:
    """``newmark_adjoint`` for beta = 0, block by block in compiled code.

    The response's partials of a whole block come from its ``block_partials``
    (vectorised over the rows), prepared one block ahead on a worker thread
    (``pipeline``, by default where a second CPU can run it; the result is the same either way); step 0
    (``M lam_0 = dF/da_0 + carry``) is done here.
    """
    cs = system.compiled
    sens = Sensitivity.zeros(system)
    n_dof = system.ndof
    mu, nu, lam = np.zeros(n_dof), np.zeros(n_dof), np.zeros(n_dof)
    out = np.zeros((system.n, system.dim))  # K lam of a row; the loop leaves it zeroed
    free = system.free.astype(float)
    free_over_M = free / system.M
    c_a, c_v0, c_v1 = (0.5 - integ.beta) * dt * dt, (1.0 - integ.gamma) * dt, integ.gamma * dt
    run = backward_loop(cs)
    gs = tuple(sens.g_params)
    for blk, P in _blocks_ahead(history, response, pipeline):
        sens.add_partials(P)
        first = 1 if blk.n0 == 0 else 0
        run(blk.u, blk.a, *P.field("gu", len(blk)), *P.field("gv", len(blk)), *P.field("ga", len(blk)),
            free_over_M, free, c_a, c_v0, c_v1, dt, cs.datas, out, lam, mu, nu, sens.g_mass_dof, gs,
            first)
        if blk.n0 == 0:
            carry = c_a * mu + c_v0 * nu
            lam0 = (P.row_dense("ga", 0, n_dof) + carry) / system.M
            Klam0, _ = sens.add_residual_term(system, lam0, blk.u[0], blk.a[0])
            sens.g_u0 = P.row_dense("gu", 0, n_dof) - Klam0 + mu  # mu: mu_1 here
    return sens


def rk4_reverse_stage(Us, As, p_next, c_next, pu, pv, nbu, nbv, yu, yv, w, M, free, datas, out, gs,
                      g_mass_dof):
    """Adjoint of one stage ``k = (V, acc(Us))`` with weights ``(nbu, nbv)``: its share
    ``(-K w, nbu)`` of the state's adjoint into ``(yu, yv)``, its design term, and the
    weights of the stage before (``p_next p + c_next (-K w, nbu)``), in place."""
    n_dof = free.shape[0]
    f = out.reshape(n_dof)
    for i in range(n_dof):
        w[i] = nbv[i] / M[i] * free[i]
        g_mass_dof[i] += w[i] * As[i]  # d acc/dx = -M^{-1} (dS/dx + dM/dx acc)
    adjoint(Us.reshape(out.shape), datas, w.reshape(out.shape), out, gs)
    for i in range(n_dof):
        Ub = -(f[i] * free[i])
        Vb = nbu[i]
        f[i] = 0.0
        yu[i] += Ub
        yv[i] += Vb
        nbu[i] = p_next * pu[i] + c_next * Ub
        nbv[i] = p_next * pv[i] + c_next * Vb


def rk4_backward(U, V, A, iu, GU, iv, GV, ia, GA, M, free, dt, datas, out, pu, pv, started, g_mass_dof, gs,
                 last_row):
    """Rows ``B - 1 .. last_row`` of ``rk4_adjoint``: the stages of each step recomputed
    from its stored state, then reversed (``pu, pv``: the adjoint of the next state)."""
    n_dof = free.shape[0]
    shape = out.shape
    f = out.reshape(n_dof)
    h = dt
    gu, gv, ga = np.zeros(n_dof), np.zeros(n_dof), np.zeros(n_dof)
    U2, U3, U4 = np.empty(n_dof), np.empty(n_dof), np.empty(n_dof)
    k2v, k3v, A4 = np.empty(n_dof), np.empty(n_dof), np.empty(n_dof)
    yu, yv, nbu, nbv, w = np.empty(n_dof), np.empty(n_dof), np.empty(n_dof), np.empty(n_dof), np.empty(n_dof)
    for r in range(U.shape[0] - 1, last_row - 1, -1):
        u, v, a = U[r], V[r], A[r]
        _scatter_row(iu, GU, r, gu)
        _scatter_row(iv, GV, r, gv)
        _scatter_row(ia, GA, r, ga)
        if ia.shape[0] > 0:  # a_n = acc(u_n): fold dF/da into u and the design
            for i in range(n_dof):
                w[i] = ga[i] / M[i] * free[i]
                g_mass_dof[i] += w[i] * a[i]
            adjoint(u.reshape(shape), datas, w.reshape(shape), out, gs)
            for i in range(n_dof):
                gu[i] = gu[i] - f[i] * free[i]
                f[i] = 0.0
        if started[0] == 0:  # n = N
            pu[:] = gu
            pv[:] = gv
            started[0] = 1
        else:
            # the stages of step n -> n + 1
            for i in range(n_dof):
                U2[i] = u[i] + (0.5 * h) * v[i]
            force(U2.reshape(shape), datas, out)
            for i in range(n_dof):
                k2v[i] = -(f[i] * free[i]) / M[i]
                f[i] = 0.0
                U3[i] = u[i] + (0.5 * h) * (v[i] + (0.5 * h) * a[i])
            force(U3.reshape(shape), datas, out)
            for i in range(n_dof):
                k3v[i] = -(f[i] * free[i]) / M[i]
                f[i] = 0.0
                U4[i] = u[i] + h * (v[i] + (0.5 * h) * k2v[i])
            force(U4.reshape(shape), datas, out)
            for i in range(n_dof):
                A4[i] = -(f[i] * free[i]) / M[i]
                f[i] = 0.0
                yu[i], yv[i] = pu[i], pv[i]
                nbu[i], nbv[i] = h / 6 * pu[i], h / 6 * pv[i]
            # reverse: stage 4 (weights h/6 p), 3 and 2 (h/3 p + ...), 1 (h/6 p + ...)
            args = (pu, pv, nbu, nbv, yu, yv, w, M, free, datas, out, gs, g_mass_dof)
            rk4_reverse_stage(U4, A4, h / 3, h, *args)
            rk4_reverse_stage(U3, k3v, h / 3, 0.5 * h, *args)
            rk4_reverse_stage(U2, k2v, h / 6, 0.5 * h, *args)
            rk4_reverse_stage(u, a, h / 6, 0.5 * h, *args)  # the weights it leaves are not used
            for i in range(n_dof):
                pu[i] = gu[i] + yu[i]
                pv[i] = gv[i] + yv[i]
        _clear(iu, gu)
        _clear(iv, gv)
        _clear(ia, ga)


rk4_backward_loop = loop_factory(rk4_reverse_stage, rk4_backward)


def rk4_compiled_adjoint(system, integ, history, response, dt, pipeline: bool | None = None) -> Sensitivity:
    """``rk4_adjoint`` block by block in compiled code (blocks prepared ahead as for Verlet)."""
    cs = system.compiled
    sens = Sensitivity.zeros(system)
    n_dof = system.ndof
    pu, pv, started = np.zeros(n_dof), np.zeros(n_dof), np.zeros(1, dtype=np.int64)
    out = np.zeros((system.n, system.dim))
    free = system.free.astype(float)
    run = rk4_backward_loop(cs)
    gs = tuple(sens.g_params)
    for blk, P in _blocks_ahead(history, response, pipeline):
        sens.add_partials(P)
        run(blk.u, blk.v, blk.a, *P.field("gu", len(blk)), *P.field("gv", len(blk)), *P.field("ga", len(blk)),
            system.M, free, dt, cs.datas, out, pu, pv, started, sens.g_mass_dof, gs, 0)
    sens.g_u0 = pu.copy()  # the adjoint of the state at step 0
    return sens
