"""Compiled block stepping of implicit Newmark and its compiled backward sweep.

The forward template runs ``NewmarkFamily.step`` with the diagonal Newton
(``newton="diagonal"``) operation for operation inside numba, around the
system's fused force (``topopt_gran.solve.compiled``): predictor, Newton's
start (``guess``), iterations ``a -= R / M`` to ``|R| <= rtol |M a| + atol``,
corrector. A step the diagonal Jacobian cannot finish (its residual falls by
less than 10x in an iteration, or ``max_iter`` is reached) is handed back:
the loop returns its row, the driver redoes that step from the same start
with ``NewmarkFamily.newton_step`` (which switches to CHOLMOD, or raises
``ConvergenceError`` with its message) and resumes the loop at the next row.
The element-wise arithmetic is the Python step's; only the two norms of the
convergence test are summed in another order (numba loop against BLAS), so
the states are the Python loop's unless a residual lands within round-off of
the tolerance (tests/test_newmark_compiled.py: bitwise, with the same Newton
iterations, on every scene it runs).

The backward template is ``newmark.newmark_adjoint``'s recursion (module
docstring of ``newmark.py``) with ``K2 lam = rhs`` solved by conjugate
gradients preconditioned with ``M`` (as ``NewmarkFamily.solve_K2``); a row
where CG does not reach round-off is handed back to CHOLMOD in Python and the
loop resumes at it with the ``lam`` given. The ``K w`` products of CG come
from the element's adjoint kernel (the contract has no other stiffness
product), its design term going to a scratch accumulator.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from topopt_gran.solve.compiled import loop_factory
from topopt_gran.solve.integrators.base import Block, State, block_rows, row_times
from topopt_gran.solve.integrators.explicit import SUM_MATH, _kept, _squares, new_block, new_column_block
from topopt_gran.solve.integrators.explicit_adjoint import _blocks_ahead, _clear, _scatter_row
from topopt_gran.solve.integrators.linear import PCG_MAX_ITER, PCG_RTOL, CholeskySolver
from topopt_gran.solve.integrators.sensitivity import Sensitivity

#: what ``newmark_block`` returns in ``status`` for the row it stopped at
DONE, FALLBACK, NONFINITE = 0, 1, 2


@njit(inline="always")
def _hand_back(u, a, u_in, a_in):
    """The state into the caller's arrays (the loop's iterate may sit in its work vectors)."""
    for i in range(u.shape[0]):
        u_in[i] = u[i]
        a_in[i] = a[i]


# The dof passes below are functions of their own (numba inlines ``inline="always"`` helpers into
# the loop, where the iterates swap arrays every iteration and LLVM then left every pass scalar;
# compiled apart, each one vectorises: docs/solvers.md, "Compiled Newmark"). The two norms of the
# convergence test are sums in any order (``SUM_MATH``): only the test reads them, and the Python
# step sums them with BLAS anyway.


@njit(nogil=True, error_model="numpy", cache=True)
def _predict(u, v, a, a1, a2, up, vp, a0, c_a, c_v0, c, dt, extrapolate, shift):
    """The predictor and Newton's start (``step``/``start_guess``), the accelerations before
    shifted down (``shift``); a branch-free pass per case."""
    if extrapolate:
        for i in range(u.shape[0]):
            up[i] = (u[i] + dt * v[i]) + c_a * a[i]
            vp[i] = v[i] + c_v0 * a[i]
            ai = a[i]
            a[i] = (3.0 * ai - 3.0 * a1[i]) + a2[i]
            a0[i] = a[i]
            u[i] = up[i] + c * a[i]
            a2[i] = a1[i]
            a1[i] = ai
        return
    for i in range(u.shape[0]):
        up[i] = (u[i] + dt * v[i]) + c_a * a[i]
        vp[i] = v[i] + c_v0 * a[i]
        a0[i] = a[i]
        u[i] = up[i] + c * a[i]
    if shift:
        for i in range(u.shape[0]):
            a2[i] = a1[i]
            a1[i] = a[i]


@njit(nogil=True, error_model="numpy", fastmath=SUM_MATH, cache=True)
def _residual(a, f, M, free, up, c, an, un):
    """``R = M a + S(u)`` (``f`` holds ``S``, left zeroed), the next diagonal iterate
    ``an = a - R / M``, ``un = up + c an``, and the test's ``(sum R_i^2, sum (M_i a_i)^2)``, in one
    pass. ``SUM_MATH`` may reorder only the two sums: each dof's values are two products and a
    sum, a quotient, a product and a sum, which no reassociation changes, so they are the Python
    step's (tests/test_newmark_compiled.py, bitwise). One pass where there were three (the residual,
    then each norm over its arrays again): 1-5 % of a step in ``benchmarks/newmark_speed.py``, about
    its noise, as the force pass is most of a step."""
    squares, scaled = 0.0, 0.0
    for i in range(a.shape[0]):
        ma = M[i] * a[i]
        ri = ma + f[i] * free[i]
        f[i] = 0.0
        ai = a[i] - ri / M[i]
        an[i] = ai
        un[i] = up[i] + c * ai
        squares += ri * ri
        scaled += ma * ma
    return squares, scaled


@njit(nogil=True, error_model="numpy", cache=True)
def _correct(r, u, v, a, vp, c_v1, U, V, A):
    """The corrector and row ``r``; returns ``sum u_i^2 + v_i^2`` for the finiteness check."""
    for i in range(v.shape[0]):
        v[i] = vp[i] + c_v1 * a[i]
        U[r, i] = u[i]
        V[r, i] = v[i]
        A[r, i] = a[i]
    return _squares(u) + _squares(v)


@njit(nogil=True, error_model="numpy", cache=True)
def _correct_columns(r, cols, u, v, a, vp, c_v1, U, V, A):
    """``_correct`` keeping only the columns ``cols`` of row ``r`` (the same values)."""
    for i in range(v.shape[0]):
        v[i] = vp[i] + c_v1 * a[i]
    for q in range(cols.shape[0]):
        c = cols[q]
        U[r, q] = u[c]
        V[r, q] = v[c]
        A[r, q] = a[c]
    return _squares(u) + _squares(v)


# The loops below are templates (``topopt_gran.solve.compiled.loop_factory``): copied into a module
# generated per set of element kernels, where ``force`` and ``adjoint`` are the system's fused
# kernels, and compiled there with ``njit(nogil=True, cache=True)``. Never called as they stand.
def newmark_block(u_in, v, a_in, a1, a2, known, M, free, c_a, c_v0, c_v1, c, rtol, atol, max_iter, margin, dt,
                  datas, out, up, vp, a0, u_alt, a_alt, U, V, A, PE, ITER, r0, status, energies, whole, cols):
    """Rows ``r0 ..`` of a block from the state ``(u_in, v, a_in)``, left updated; returns the row it
    stopped at (``U.shape[0]``: all done) with ``status[0]`` saying why (``DONE``, ``FALLBACK``: the
    diagonal Newton gives up on this row, whose start is left in ``a0``; ``NONFINITE``). ``a1, a2``:
    the accelerations before ``a_in``, ``known[0]`` how many of them are (-1: the guess is
    ``previous``). ``margin > 0``: ``stop="predicted"`` (``NewmarkFamily.predicted_margin``), whose
    rows accepted unevaluated get a NaN potential energy. ``energies`` False: every row's is NaN,
    and the force evaluations sum no energy (``Block.energies``). ``whole`` False: the rows keep
    only the columns ``cols`` (observers that read those, ``Block.cols``). ``out`` must come in
    zeroed and is left so; ``u_alt, a_alt`` are work vectors."""
    n_dof = v.shape[0]
    f = out.reshape(n_dof)
    u, a, un, an = u_in, a_in, u_alt, a_alt  # the iterate and the next one, swapped per iteration
    for r in range(r0, U.shape[0]):
        _predict(u, v, a, a1, a2, up, vp, a0, c_a, c_v0, c, dt, known[0] >= 2, known[0] >= 0)
        if 0 <= known[0] < 2:
            known[0] += 1
        previous = np.inf
        it = 0
        while True:
            pe = np.nan
            if energies:
                pe = force(u.reshape(out.shape), datas, out)
            else:
                force_without_energy(u.reshape(out.shape), datas, out)
            squares, scaled = _residual(a, f, M, free, up, c, an, un)
            rnorm = np.sqrt(squares)
            tol = rtol * np.sqrt(scaled) + atol
            if rnorm <= tol:
                break
            if it == max_iter or rnorm > 0.1 * previous:  # the Python step takes over (CHOLMOD)
                status[0] = 1  # FALLBACK (a literal: the generated module imports functions only)
                return r
            predicted = it > 0 and rnorm * (rnorm / previous) <= margin * tol
            previous = rnorm
            u, un, a, an = un, u, an, a
            it += 1
            if predicted:  # accepted unevaluated: no potential energy of it
                pe = np.nan
                break
        if whole:
            norm = _correct(r, u, v, a, vp, c_v1, U, V, A)
        else:
            norm = _correct_columns(r, cols, u, v, a, vp, c_v1, U, V, A)
        ITER[r] = it
        if not _kept(r, norm, pe, PE):
            status[0] = 2  # NONFINITE
            _hand_back(u, a, u_in, a_in)
            return r
    status[0] = 0  # DONE
    _hand_back(u, a, u_in, a_in)
    return U.shape[0]


newmark_block_loop = loop_factory(newmark_block)


def _coefficients(integ, dt: float) -> tuple:
    """The step's scalars, computed as ``NewmarkFamily.predictor``/``step``/``_newton`` do."""
    return ((0.5 - integ.beta) * dt * dt, (1.0 - integ.gamma) * dt, integ.gamma * dt, integ.beta * dt * dt)


def _columns_of(done, blk: Block):
    """``newmark_step_block``'s whole rows ``done`` copied into the columns of ``blk``."""
    whole, last, n_ok = done
    for src, dst in ((whole.u, blk.u), (whole.v, blk.v), (whole.a, blk.a)):
        dst[:] = src[:, blk.cols]
    blk.pe[:] = whole.pe if blk.energies else np.nan
    return blk, last, n_ok


def newmark_advance_bare(integ, system, s: State, dt: float, n: int):
    """``n`` implicit Newmark steps keeping nothing but the last state, for a run no observer reads
    (``Integrator.advance``): blocks of no column (``newmark_step_block``), so no row is stored,
    and no energy; ``block_rows`` rows at a time, so that a block the diagonal Newton gives up on is
    stepped again by rows in a normal block's memory. ``(last state, steps done)``, the last state
    carrying the run's Newton iterations; the states of ``newmark_step_block`` bit for bit."""
    rows = min(block_rows(system.ndof), max(n, 1))
    buffers = new_column_block(rows, np.empty(0, dtype=np.int64))
    buffers.energies = False
    done = newton = 0
    while done < n:
        m = min(rows, n - done)
        _, s, n_ok = newmark_step_block(integ, system, s, dt, m, buffers, done)
        newton += s.newton_iterations
        done += n_ok
        if n_ok < m:
            break
    last = State(s.t, s.u, s.v, s.a, newton)
    integ.remember(last, integ.recent_accelerations(s))  # the extrapolated guess goes on from it
    return last, done


def _write_row(blk: Block, r: int, s: State, pe: float) -> None:
    blk.u[r], blk.v[r], blk.a[r], blk.pe[r] = s.u, s.v, s.a, pe


def newmark_step_block(integ, system, s: State, dt: float, n: int, buffers: Block | None = None, n0: int = 0):
    """``n`` implicit Newmark steps from ``s``: ``(block of steps n0+1 .. n0+n, last state, rows
    written)``, as ``explicit.step_block``; the last state carries the block's Newton iterations.
    A block of columns (``buffers.cols``, observers that read only those) keeps only those: no
    whole row written, the same states and columns. Where the diagonal Newton gives up on a row
    of such a block (CHOLMOD's step starts from the whole state before it), the block is stepped
    again by rows."""
    cs = system.compiled
    run = newmark_block_loop(cs)
    blk = new_block(n, system.ndof) if buffers is None else buffers.rows(0, n)
    cols = np.empty(0, dtype=np.int64) if blk.cols is None else np.ascontiguousarray(blk.cols, dtype=np.int64)
    blk.t[:] = row_times(s.t, dt, n)
    blk.n0 = n0 + 1
    consts = (*_coefficients(integ, dt), integ.rtol, integ.newton_floor(system, s, dt), integ.max_iter,
              integ.predicted_margin(), dt)
    u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
    before = integ.recent_accelerations(s)
    a12 = np.zeros((2, system.ndof))
    for k, acc in enumerate(before):
        a12[k] = acc
    known = np.array([len(before) if integ.guess == "extrapolated" else -1])
    free, out = system.free.astype(float), np.zeros((system.n, system.dim))
    up, vp, a0, u_alt, a_alt = (np.empty(system.ndof) for _ in range(5))
    iters, status = np.zeros(n, dtype=np.int64), np.zeros(1, dtype=np.int64)
    r = 0
    while True:
        r = run(u, v, a, a12[0], a12[1], known, system.M, free, *consts, cs.datas, out, up, vp, a0, u_alt, a_alt,
                blk.u, blk.v, blk.a, blk.pe, iters, r, status, blk.energies, blk.cols is None, cols)
        if status[0] != FALLBACK:
            break
        if blk.cols is not None:  # the row before is not kept whole: step the block again by rows
            return _columns_of(newmark_step_block(integ, system, s, dt, n, None, n0), blk)
        start = s if r == 0 else State(float(blk.t[r - 1]), blk.u[r - 1].copy(), blk.v[r - 1].copy(),
                                       blk.a[r - 1].copy())
        after = integ.newton_step(system, start, dt, a0.copy())  # CHOLMOD, or its ConvergenceError
        _write_row(blk, r, after, system.potential_energy(after.u) if blk.energies else np.nan)
        iters[r] = after.newton_iterations
        u[:], v[:], a[:] = after.u, after.v, after.a
        out[:] = 0.0
        r += 1
    n_ok = r if status[0] == NONFINITE else n
    last = State(float(blk.t[n_ok - 1]) if n_ok else s.t, u, v, a, int(iters[:n_ok].sum()))
    integ.remember(last, list(a12[: max(known[0], 0)].copy()))
    return blk, last, n_ok


# --- the backward sweep -------------------------------------------------------------------
def k2_product(Ux, w, M, free, c, datas, out, scratch, wf, y):
    """``y = (M + c K(u)) w`` with ``K``'s constrained rows and columns dropped, as
    ``System.stiffness_product`` (``K`` from the adjoint kernel; its design term goes to
    ``scratch``; ``wf`` is a work vector); ``out`` is left zeroed."""
    n_dof = w.shape[0]
    f = out.reshape(n_dof)
    for i in range(n_dof):
        wf[i] = w[i] * free[i]
    adjoint(Ux, datas, wf.reshape(out.shape), out, scratch)
    for i in range(n_dof):
        y[i] = M[i] * w[i] + c * (f[i] * free[i])
        f[i] = 0.0


def k2_solve(Ux, b, M, Minv, free, c, datas, out, scratch, x, r, z, p, q, wf, rtol, max_iter):
    """``newmark.linear.pcg`` on ``K2 = M + c K``: ``x`` with ``|b - K2 x| <= rtol |b|``; False if CG
    does not get there in ``max_iter`` iterations (within 10x of it, as ``pcg`` accepts)."""
    n_dof = b.shape[0]
    bb = 0.0
    for i in range(n_dof):
        bb += b[i] * b[i]
    bnorm = np.sqrt(bb)
    if bnorm == 0.0:
        x[:] = 0.0
        return True
    for i in range(n_dof):
        x[i] = Minv[i] * b[i]
    k2_product(Ux, x, M, free, c, datas, out, scratch, wf, q)
    rz = 0.0
    for i in range(n_dof):
        r[i] = b[i] - q[i]
        z[i] = Minv[i] * r[i]
        p[i] = z[i]
        rz += r[i] * z[i]
    for _ in range(max_iter):
        rn = 0.0
        for i in range(n_dof):
            rn += r[i] * r[i]
        if np.sqrt(rn) <= rtol * bnorm:
            return True
        k2_product(Ux, p, M, free, c, datas, out, scratch, wf, q)
        pq = 0.0
        for i in range(n_dof):
            pq += p[i] * q[i]
        alpha = rz / pq
        rz_new = 0.0
        for i in range(n_dof):
            x[i] += alpha * p[i]
            r[i] -= alpha * q[i]
            z[i] = Minv[i] * r[i]
            rz_new += r[i] * z[i]
        beta = rz_new / rz
        for i in range(n_dof):
            p[i] = z[i] + beta * p[i]
        rz = rz_new
    rn = 0.0
    for i in range(n_dof):
        rn += r[i] * r[i]
    return np.sqrt(rn) <= 10.0 * rtol * bnorm


def newmark_backward(U, A, iu, GU, iv, GV, ia, GA, M, Minv, free, c_a, c_v0, c_v1, c, dt, datas, out, lam, mu, nu,
                     rhs, nu_new, work, g_mass_dof, gs, scratch, cg_rtol, cg_iter, start_row, lam_given, last_row):
    """Rows ``start_row .. last_row`` (descending) of ``newmark_adjoint``, in place on ``(mu, nu)``,
    the accumulators and ``gs``. Returns -1 when done, or the row whose ``K2 lam = rhs`` CG could not
    solve (``rhs``, ``nu_new`` hold that row's; call again from it with ``lam_given``)."""
    n_dof = free.shape[0]
    f = out.reshape(n_dof)
    gu, gv, ga = np.zeros(n_dof), np.zeros(n_dof), np.zeros(n_dof)
    x, r_, z, p, q, wf = work[0], work[1], work[2], work[3], work[4], work[5]
    for r in range(start_row, last_row - 1, -1):
        Ux = U[r].reshape(out.shape)
        _scatter_row(iu, GU, r, gu)
        if not (lam_given and r == start_row):
            _scatter_row(iv, GV, r, gv)
            _scatter_row(ia, GA, r, ga)
            for i in range(n_dof):
                carry = c_a * mu[i] + c_v0 * nu[i]
                nu_new[i] = (gv[i] + dt * mu[i]) + nu[i]
                rhs[i] = ((ga[i] + c * (gu[i] + mu[i])) + c_v1 * nu_new[i]) + carry
            _clear(iv, gv)
            _clear(ia, ga)
            if not k2_solve(Ux, rhs, M, Minv, free, c, datas, out, scratch, x, r_, z, p, q, wf, cg_rtol, cg_iter):
                _clear(iu, gu)
                return r
            for i in range(n_dof):
                lam[i] = x[i]
        for i in range(n_dof):
            g_mass_dof[i] += lam[i] * A[r, i]
            z[i] = lam[i] * free[i]
        adjoint(Ux, datas, z.reshape(out.shape), out, gs)
        for i in range(n_dof):
            mu[i] = (gu[i] - f[i] * free[i]) + mu[i]
            nu[i] = nu_new[i]
            f[i] = 0.0
        _clear(iu, gu)
    return -1


newmark_backward_loop = loop_factory(k2_product, k2_solve, newmark_backward)


def newmark_compiled_adjoint(system, integ, history, response, dt, pipeline: bool = True) -> Sensitivity:
    """``newmark_adjoint`` block by block in compiled code (blocks prepared ahead as for Verlet);
    step 0 (``M lam_0 = dF/da_0 + carry``) and CHOLMOD fallbacks are done here."""
    cs = system.compiled
    sens = Sensitivity.zeros(system)
    n_dof = system.ndof
    mu, nu, lam, rhs, nu_new = (np.zeros(n_dof) for _ in range(5))
    work = np.zeros((6, n_dof))
    out = np.zeros((system.n, system.dim))
    free = system.free.astype(float)
    c_a, c_v0, c_v1, c = _coefficients(integ, dt)
    run = newmark_backward_loop(cs)
    gs, scratch = tuple(sens.g_params), tuple(np.zeros_like(g) for g in sens.g_params)
    own = None  # the sweep's CHOLMOD: a checkpointed recomputation may refactorise the run's meanwhile
    for blk, P in _blocks_ahead(history, response, pipeline):
        sens.add_partials(P)
        fields = (*P.field("gu", len(blk)), *P.field("gv", len(blk)), *P.field("ga", len(blk)))
        row, given = len(blk) - 1, False
        while True:
            row = run(blk.u, blk.a, *fields, system.M, 1.0 / system.M, free, c_a, c_v0, c_v1, c, dt, cs.datas, out, lam, mu, nu,
                      rhs, nu_new, work, sens.g_mass_dof, gs, scratch, PCG_RTOL, PCG_MAX_ITER, row, given,
                      1 if blk.n0 == 0 else 0)
            if row < 0:
                break
            own = own or CholeskySolver(system)
            lam[:] = integ.cholesky_K2(system, blk.u[row], dt, rhs, own)
            given = True
        if blk.n0 == 0:
            carry = c_a * mu + c_v0 * nu
            lam0 = (P.row_dense("ga", 0, n_dof) + carry) / system.M
            Klam, _ = sens.add_residual_term(system, lam0, blk.u[0], blk.a[0])
            sens.g_u0 = P.row_dense("gu", 0, n_dof) - Klam + mu  # df/du_0 (the static state's adjoint)
    return sens
