"""Transient discrete adjoint of the integrators exactly as they run (MODEL.md section 7).

For the Newmark family (Newmark, velocity Verlet), going n = N .. 1 from
``mu_{N+1} = nu_{N+1} = 0``:

    nu_n  = dF/dv_n + dt mu_{n+1} + nu_{n+1}
    K2_n lam_n = dF/da_n + beta dt^2 (dF/du_n + mu_{n+1}) + gamma dt nu_n
                 + (1 - 2 beta) dt^2/2 mu_{n+1} + (1 - gamma) dt nu_{n+1}
    mu_n  = dF/du_n - K_n lam_n + mu_{n+1}
    df/dx = dF/dx - sum_n lam_n . (dM/dx a_n + dS/dx (u_n))

and at n = 0 (u_0, v_0 given, ``M a_0 + S(u_0) = 0``):
``M lam_0 = dF/da_0 + (1 - 2 beta) dt^2/2 mu_1 + (1 - gamma) dt nu_1``.
For RK4 the adjoint is the exact reverse of its four stages. An explicit
Newmark run whose elements all have compiled kernels (velocity Verlet on the
Hertz elements) sweeps back in compiled blocks (``explicit_newmark_adjoint``),
with the same arithmetic as ``newmark_adjoint``.

The design enters through the lumped masses and the element parameters;
the result is the gradient with respect to the particle properties
(E, nu, rho, R), which a design parametrisation maps on to ``x``.
"""
from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from .assembly import System
from .compiled import loop_factory
from .history import make_history, resolve_history
from .responses import Partials
from .simulate import simulate


@dataclass
class Sensitivity:
    """Gradient of a response with respect to masses and element parameters.

    The residual's mass term is accumulated per dof (``lam * a``, one in-place
    update per step) and summed over components once, in ``g_mass``.
    """

    g_mass_direct: np.ndarray
    g_params: list
    g_mass_dof: np.ndarray

    @classmethod
    def zeros(cls, system):
        return cls(np.zeros(system.n), [np.zeros_like(bg.params) for bg in system.groups],
                   np.zeros(system.ndof))

    @property
    def g_mass(self) -> np.ndarray:
        return self.g_mass_direct - self.g_mass_dof.reshape(len(self.g_mass_direct), -1).sum(axis=1)

    def add_partials(self, p: Partials):
        if p.g_mass is not None:
            self.g_mass_direct += p.g_mass
        for gi, idx, vals in p.g_params:
            self.g_params[gi][idx] += vals

    def add_residual_term(self, system, lam, u, a) -> np.ndarray:
        """``- lam . (dM/dx a + dS/dx(u))``, the design's entry through the residual;
        returns ``K(u) lam``, computed in the same element pass."""
        self.g_mass_dof += lam * a
        Klam, g_param = system.adjoint_products(u, lam)
        for acc, b in zip(self.g_params, g_param):
            acc -= b
        return Klam


def _z(x, zero):
    """``x``, or the shared zero vector (never written to) for an absent partial."""
    return zero if x is None else x


def newmark_adjoint(system, integ, history, response, dt) -> Sensitivity:
    beta, gamma = integ.beta, integ.gamma
    c = beta * dt * dt
    M = system.M
    sens = Sensitivity.zeros(system)
    zero = np.zeros(system.ndof)
    mu_next, nu_next = zero, zero
    for n, s in history.backward():
        P = response.step_partials(n, s)
        sens.add_partials(P)
        gu, gv, ga = _z(P.gu, zero), _z(P.gv, zero), _z(P.ga, zero)
        carry = (0.5 - beta) * dt * dt * mu_next + (1.0 - gamma) * dt * nu_next
        if n == 0:
            lam = (ga + carry) / M
            sens.add_residual_term(system, lam, s.u, s.a)
            break
        nu = gv + dt * mu_next + nu_next
        rhs = ga + c * (gu + mu_next) + gamma * dt * nu + carry
        lam = integ.solve_K2(system, s.u, dt, rhs)
        mu = gu - sens.add_residual_term(system, lam, s.u, s.a) + mu_next
        mu_next, nu_next = mu, nu
    return sens


@njit(cache=True)
def _scatter_row(idx, vals, r, dense):
    for k in range(idx.shape[0]):
        dense[idx[k]] += vals[r, k]


@njit(cache=True)
def _clear(idx, dense):
    for k in range(idx.shape[0]):
        dense[idx[k]] = 0.0


def _make_backward_loop(adjoint):
    @njit(nogil=True)
    def run(U, A, iu, GU, iv, GV, ia, GA, free_over_M, free, c_a, c_v0, c_v1, dt, datas, out, lam, mu, nu,
            g_mass_dof, gs, last_row):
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

    return run


backward_loop = loop_factory(_make_backward_loop)


def _blocks_ahead(history, response, pipeline: bool):
    """``(block, its partials)``, last block first. With ``pipeline`` a worker thread
    prepares the next pair (a checkpointed segment's recomputation, the response's
    partials) while the caller sweeps the current one: the compiled loops release
    the GIL, so on two cores the two overlap."""
    if not pipeline:
        for blk in history.backward_blocks():
            yield blk, response.block_partials(blk)
        return
    handoff, stop = queue.Queue(maxsize=1), threading.Event()

    def produce():
        try:
            for blk in history.backward_blocks(n_buffers=2):
                item = (blk, response.block_partials(blk))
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


def explicit_newmark_adjoint(system, integ, history, response, dt, pipeline: bool = True) -> Sensitivity:
    """``newmark_adjoint`` for beta = 0, block by block in compiled code.

    The response's partials of a whole block come from its ``block_partials``
    (vectorised over the rows), prepared one block ahead on a worker thread
    (``pipeline``; the result is the same either way); step 0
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
    run = backward_loop(cs.adjoint)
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
            sens.add_residual_term(system, lam0, blk.u[0], blk.a[0])
    return sens


def _compiled_sweep(system, integ, response) -> bool:
    """Whether the sweep can run compiled: the forward run was, every element type has
    an adjoint kernel, and the response gives block partials."""
    return (getattr(integ, "blocked", None) is not None and integ.blocked(system)
            and system.compiled.adjoint is not None and hasattr(response, "block_partials"))


def _newmark_family_adjoint(system, integ, history, response, dt) -> Sensitivity:
    """The compiled sweep where the forward run was compiled, else the step-by-step one."""
    if _compiled_sweep(system, integ, response):
        return explicit_newmark_adjoint(system, integ, history, response, dt)
    return newmark_adjoint(system, integ, history, response, dt)


def _make_rk4_backward_loop(force, adjoint):
    @njit(nogil=True)
    def run(U, V, A, iu, GU, iv, GV, ia, GA, M, free, dt, datas, out, pu, pv, started, g_mass_dof, gs,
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
        W = w.reshape(shape)
        for r in range(U.shape[0] - 1, last_row - 1, -1):
            u, v, a = U[r], V[r], A[r]
            _scatter_row(iu, GU, r, gu)
            _scatter_row(iv, GV, r, gv)
            _scatter_row(ia, GA, r, ga)
            if ia.shape[0] > 0:  # a_n = acc(u_n): fold dF/da into u and the design
                for i in range(n_dof):
                    w[i] = ga[i] / M[i] * free[i]
                    g_mass_dof[i] += w[i] * a[i]
                adjoint(u.reshape(shape), datas, W, out, gs)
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
                # reverse: stage 4, 3, 2, 1 (state, its acceleration, weight of the next stage)
                for stage in range(4, 0, -1):
                    Us = U4 if stage == 4 else (U3 if stage == 3 else (U2 if stage == 2 else u))
                    As = A4 if stage == 4 else (k3v if stage == 3 else (k2v if stage == 2 else a))
                    for i in range(n_dof):
                        w[i] = nbv[i] / M[i] * free[i]
                        g_mass_dof[i] += w[i] * As[i]
                    adjoint(Us.reshape(shape), datas, W, out, gs)
                    p_next = h / 3 if stage > 2 else h / 6
                    c_next = h if stage == 4 else 0.5 * h
                    for i in range(n_dof):
                        Ub = -(f[i] * free[i])
                        Vb = nbu[i]
                        f[i] = 0.0
                        yu[i] += Ub
                        yv[i] += Vb
                        nbu[i] = p_next * pu[i] + c_next * Ub
                        nbv[i] = p_next * pv[i] + c_next * Vb
                for i in range(n_dof):
                    pu[i] = gu[i] + yu[i]
                    pv[i] = gv[i] + yv[i]
            _clear(iu, gu)
            _clear(iv, gv)
            _clear(ia, ga)

    return run


rk4_backward_loop = loop_factory(_make_rk4_backward_loop)


def rk4_compiled_adjoint(system, integ, history, response, dt, pipeline: bool = True) -> Sensitivity:
    """``rk4_adjoint`` block by block in compiled code (blocks prepared ahead as for Verlet)."""
    cs = system.compiled
    sens = Sensitivity.zeros(system)
    n_dof = system.ndof
    pu, pv, started = np.zeros(n_dof), np.zeros(n_dof), np.zeros(1, dtype=np.int64)
    out = np.zeros((system.n, system.dim))
    free = system.free.astype(float)
    run = rk4_backward_loop(cs.force, cs.adjoint)
    gs = tuple(sens.g_params)
    for blk, P in _blocks_ahead(history, response, pipeline):
        sens.add_partials(P)
        run(blk.u, blk.v, blk.a, *P.field("gu", len(blk)), *P.field("gv", len(blk)), *P.field("ga", len(blk)),
            system.M, free, dt, cs.datas, out, pu, pv, started, sens.g_mass_dof, gs, 0)
    return sens


def _rk4_family_adjoint(system, integ, history, response, dt) -> Sensitivity:
    if _compiled_sweep(system, integ, response):
        return rk4_compiled_adjoint(system, integ, history, response, dt)
    return rk4_adjoint(system, integ, history, response, dt)


def rk4_adjoint(system, integ, history, response, dt) -> Sensitivity:
    """Reverse of ``y_{n+1} = y_n + dt/6 (k1 + 2 k2 + 2 k3 + k4)``, ``y = (u, v)``."""
    M = system.M
    h = dt
    sens = Sensitivity.zeros(system)
    zero = np.zeros(system.ndof)
    pu_next = pv_next = None

    def acc(u):
        return -system.internal_force(u) / M

    def stage_reverse(U, A, kbar_u, kbar_v):
        """Adjoint of ``k = g(U, V)`` (``g = (V, acc(U))``, ``A = acc(U)``) and its design term."""
        w = kbar_v / M
        # design: d acc/dx = -M^{-1} (dS/dx + dM/dx acc)
        return -sens.add_residual_term(system, w, U, A), kbar_u  # (Ubar, Vbar)

    for n, s in history.backward():
        P = response.step_partials(n, s)
        sens.add_partials(P)
        gu, gv, ga = _z(P.gu, zero), _z(P.gv, zero), _z(P.ga, zero)
        # a_n = acc(u_n) is derived from u_n: fold dF/da into u and the design
        if P.ga is not None:
            lam = ga / M
            gu = gu - sens.add_residual_term(system, lam, s.u, s.a)
        if pu_next is None:  # n = N
            pu_next, pv_next = gu, gv
            continue
        # recompute the stages of step n -> n+1
        U1, V1 = s.u, s.v
        k1u, k1v = V1, s.a
        U2, V2 = s.u + 0.5 * h * k1u, s.v + 0.5 * h * k1v
        k2u, k2v = V2, acc(U2)
        U3, V3 = s.u + 0.5 * h * k2u, s.v + 0.5 * h * k2v
        k3u, k3v = V3, acc(U3)
        U4 = s.u + h * k3u
        A4 = acc(U4)  # stage 4's acceleration (the design term needs it); stages 1-3 reuse theirs
        # reverse
        yu, yv = pu_next.copy(), pv_next.copy()
        k4bu, k4bv = h / 6 * pu_next, h / 6 * pv_next
        k3bu, k3bv = h / 3 * pu_next, h / 3 * pv_next
        k2bu, k2bv = h / 3 * pu_next, h / 3 * pv_next
        k1bu, k1bv = h / 6 * pu_next, h / 6 * pv_next
        Ub, Vb = stage_reverse(U4, A4, k4bu, k4bv)
        yu += Ub; yv += Vb; k3bu = k3bu + h * Ub; k3bv = k3bv + h * Vb
        Ub, Vb = stage_reverse(U3, k3v, k3bu, k3bv)
        yu += Ub; yv += Vb; k2bu = k2bu + 0.5 * h * Ub; k2bv = k2bv + 0.5 * h * Vb
        Ub, Vb = stage_reverse(U2, k2v, k2bu, k2bv)
        yu += Ub; yv += Vb; k1bu = k1bu + 0.5 * h * Ub; k1bv = k1bv + 0.5 * h * Vb
        Ub, Vb = stage_reverse(U1, s.a, k1bu, k1bv)
        yu += Ub; yv += Vb
        if n == 0:
            break
        pu_next, pv_next = gu + yu, gv + yv
    return sens


ADJOINTS = {"newmark": newmark_adjoint, "verlet": _newmark_family_adjoint, "rk4": _rk4_family_adjoint}


@dataclass
class GradientResult:
    value: float
    grad_props: dict  # prop -> (n,)
    sensitivity: Sensitivity
    forward_time_s: float
    adjoint_time_s: float
    run: object
    n_stored_states: int


def transient_gradient(scene, response, t_end, integrator="newmark", dt=None, props=None,
                       history="auto", checkpoint_every=None, extra_observers=(),
                       integrator_options=None) -> GradientResult:
    """Forward run recording the response and a history, then the adjoint sweep."""
    from .integrators import make_integrator
    from .simulate import DEFAULT_DT, step_count

    dt = DEFAULT_DT.get(integrator, 1e-6) if dt is None else dt
    system = System(scene, props)
    hist = make_history(resolve_history(history, system.ndof, step_count(t_end, dt)), checkpoint_every)
    integ = make_integrator(integrator, **(integrator_options or {}))
    hist.bind(system, integ, dt, step_count(t_end, dt))
    t0 = time.perf_counter()
    run = simulate(scene, t_end, integrator, dt, observers=[response, *extra_observers], system=system,
                   recorder=hist, energy_drift=False, integrator_instance=integ)
    t1 = time.perf_counter()
    response.prepare_adjoint()
    sens = ADJOINTS[integrator](system, integ, hist, response, dt)
    t2 = time.perf_counter()
    return GradientResult(response.value(), system.props_gradient(sens.g_mass, sens.g_params), sens,
                          t1 - t0, t2 - t1, run, hist.n_stored)
