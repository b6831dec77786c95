"""Compiled block stepping of the explicit Newmark family (``beta = 0``: velocity Verlet).

One call advances ``B`` steps inside numba, with the system's fused force
(``topopt_gran.compiled``), and writes every state into the rows of a
:class:`~topopt_gran.integrators.base.Block`. The arithmetic is that of
``NewmarkFamily.step``, operation for operation, so both give the same
states; the Python loop's per-step overhead (~15 us here, against ~12 us of
force kernel on a 762-body packing) is gone.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..compiled import loop_factory
from .base import Block, State


def _make_block_loop(force):
    @njit(nogil=True)  # the adjoint's prefetch thread recomputes segments while the sweep runs
    def run(u, v, a, M, free, c_a, c_v0, c_v1, dt, datas, out, U, V, A, PE):
        """Advance ``U.shape[0]`` steps in place; return how many rows were written
        before the state became non-finite (all of them, normally)."""
        n_dof = u.shape[0]
        f = out.reshape(n_dof)
        Ux = u.reshape(out.shape)
        for r in range(U.shape[0]):
            for i in range(n_dof):
                u[i] = (u[i] + dt * v[i]) + c_a * a[i]
                v[i] = v[i] + c_v0 * a[i]
                f[i] = 0.0
            pe = force(Ux, datas, out)
            norm = 0.0
            for i in range(n_dof):
                ai = -(f[i] * free[i]) / M[i]
                vi = v[i] + c_v1 * ai
                a[i] = ai
                v[i] = vi
                U[r, i] = u[i]
                V[r, i] = vi
                A[r, i] = ai
                norm += u[i] * u[i] + vi * vi
            if not np.isfinite(norm):
                return r
            PE[r] = pe
        return U.shape[0]

    return run


block_loop = loop_factory(_make_block_loop)


def new_block(n_rows: int, ndof: int) -> Block:
    return Block(0, np.empty(n_rows), np.empty((n_rows, ndof)), np.empty((n_rows, ndof)),
                 np.empty((n_rows, ndof)), np.empty(n_rows))


def step_block(integ, system, s: State, dt: float, n: int, buffers: Block | None = None, n0: int = 0):
    """``n`` explicit Newmark steps from ``s``: ``(block of steps n0+1 .. n0+n, last state,
    rows written)``; fewer rows than ``n`` means the state became NaN/inf at the next one."""
    cs = system.compiled
    blk = new_block(n, system.ndof) if buffers is None else buffers.rows(0, n)
    u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
    out = np.zeros((system.n, system.dim))
    free = system.free.astype(float)
    c_a = (0.5 - integ.beta) * dt * dt
    n_ok = block_loop(cs.force)(u, v, a, system.M, free, c_a, (1.0 - integ.gamma) * dt, integ.gamma * dt, dt,
                                cs.datas, out, blk.u, blk.v, blk.a, blk.pe)
    blk.t[:] = np.cumsum(np.concatenate([[s.t], np.full(n, dt)]))[1:]
    blk.n0 = n0 + 1
    return blk, State(float(blk.t[n_ok - 1]) if n_ok else s.t, u, v, a), n_ok
