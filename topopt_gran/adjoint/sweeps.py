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

With velocity-dependent elements (residual ``M a + S(u) + D(u, v)``, ``C_n = dD/dv``,
``K_n`` including ``dD/du``) the velocity update's multiplier picks up ``-C_n^T lam_n``
and ``K2`` its ``gamma dt C_n`` (stationarity of the Lagrangian in ``v_n`` and ``a_n``):

    nu~_n = dF/dv_n + dt mu_{n+1} + nu_{n+1}
    K2_n^T lam_n = dF/da_n + beta dt^2 (dF/du_n + mu_{n+1}) + gamma dt nu~_n + (carry as above),
                   K2_n = M + gamma dt C_n + beta dt^2 K_n
    mu_n  = dF/du_n - K_n^T lam_n + mu_{n+1},   nu_n = nu~_n - C_n^T lam_n

(for ``C = 0`` the equations above). RK4's stage reversal gains ``-C^T w`` in the
stage velocity's adjoint. docs/adjoint.md derives both; the tests check them against
central differences.
For RK4 the adjoint is the exact reverse of its four stages. Explicit runs
whose elements all have compiled kernels (Verlet and RK4 on the Hertz
elements) sweep back in compiled blocks instead (``adjoint_compiled.py``),
with the same arithmetic.

The design enters through the lumped masses and the element parameters;
the result is the gradient with respect to the particle properties
(E, nu, rho, R), which a design parametrisation maps on to ``x``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from topopt_gran.solve.assembly import System
from topopt_gran.adjoint.history import make_history, resolve_history
from topopt_gran.solve.integrators import steps_in_blocks
from topopt_gran.responses.pnorm import Partials
from topopt_gran.solve.simulate import simulate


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

    def add_residual_term(self, system, lam, u, a, v=None):
        """``- lam . (dM/dx a + dS/dx(u, v))``, the design's entry through the residual;
        returns ``(K^T lam, C^T lam)``, computed in the same element pass (``C^T lam`` is None
        unless the system has velocity-dependent elements and ``v`` is given)."""
        self.g_mass_dof += lam * a
        if v is not None and system.velocity_dependent:
            Klam, Clam, g_param = system.adjoint_products_v(u, v, lam)
        else:
            (Klam, g_param), Clam = system.adjoint_products(u, lam), None
        for acc, b in zip(self.g_params, g_param):
            acc -= b
        return Klam, Clam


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
            sens.add_residual_term(system, lam, s.u, s.a, s.v)
            break
        nu = gv + dt * mu_next + nu_next
        rhs = ga + c * (gu + mu_next) + gamma * dt * nu + carry
        lam = integ.solve_K2(system, s.u, dt, rhs, s.v)
        Klam, Clam = sens.add_residual_term(system, lam, s.u, s.a, s.v)
        mu = gu - Klam + mu_next
        mu_next, nu_next = mu, (nu if Clam is None else nu - Clam)
    return sens


def _compiled_sweep(system, integ, response) -> bool:
    """Whether the sweep can run compiled: the forward run was, and every element type has
    an adjoint kernel (a response gives block partials: ``responses.Response``)."""
    return steps_in_blocks(integ, system) and system.compiled.adjoint is not None


def _newmark_family_adjoint(system, integ, history, response, dt) -> Sensitivity:
    """The compiled sweep where the forward run was compiled, else the step-by-step one."""
    if _compiled_sweep(system, integ, response):
        from topopt_gran.adjoint.compiled_sweeps import explicit_newmark_adjoint

        return explicit_newmark_adjoint(system, integ, history, response, dt)
    return newmark_adjoint(system, integ, history, response, dt)


def _rk4_family_adjoint(system, integ, history, response, dt) -> Sensitivity:
    if _compiled_sweep(system, integ, response):
        from topopt_gran.adjoint.compiled_sweeps import rk4_compiled_adjoint

        return rk4_compiled_adjoint(system, integ, history, response, dt)
    return rk4_adjoint(system, integ, history, response, dt)


def rk4_adjoint(system, integ, history, response, dt) -> Sensitivity:
    """Reverse of ``y_{n+1} = y_n + dt/6 (k1 + 2 k2 + 2 k3 + k4)``, ``y = (u, v)``."""
    M = system.M
    h = dt
    sens = Sensitivity.zeros(system)
    zero = np.zeros(system.ndof)
    pu_next = pv_next = None

    def acc(u, v):
        return -system.internal_force(u, v) / M

    def stage_reverse(U, V, A, kbar_u, kbar_v):
        """Adjoint of ``k = g(U, V)`` (``g = (V, acc(U, V))``, ``A = acc(U, V)``) and its design term."""
        w = kbar_v / M
        # design: d acc/dx = -M^{-1} (dS/dx + dM/dx acc)
        Klam, Clam = sens.add_residual_term(system, w, U, A, V)
        return -Klam, (kbar_u if Clam is None else kbar_u - Clam)  # (Ubar, Vbar)

    for n, s in history.backward():
        P = response.step_partials(n, s)
        sens.add_partials(P)
        gu, gv, ga = _z(P.gu, zero), _z(P.gv, zero), _z(P.ga, zero)
        # a_n = acc(u_n, v_n) is derived from the state: fold dF/da into u, v and the design
        if P.ga is not None:
            lam = ga / M
            Klam, Clam = sens.add_residual_term(system, lam, s.u, s.a, s.v)
            gu = gu - Klam
            if Clam is not None:
                gv = gv - Clam
        if pu_next is None:  # n = N
            pu_next, pv_next = gu, gv
            continue
        # recompute the stages of step n -> n+1
        U1, V1 = s.u, s.v
        k1u, k1v = V1, s.a
        U2, V2 = s.u + 0.5 * h * k1u, s.v + 0.5 * h * k1v
        k2u, k2v = V2, acc(U2, V2)
        U3, V3 = s.u + 0.5 * h * k2u, s.v + 0.5 * h * k2v
        k3u, k3v = V3, acc(U3, V3)
        U4, V4 = s.u + h * k3u, s.v + h * k3v
        A4 = acc(U4, V4)  # stage 4's acceleration (the design term needs it); stages 1-3 reuse theirs
        # reverse
        yu, yv = pu_next.copy(), pv_next.copy()
        k4bu, k4bv = h / 6 * pu_next, h / 6 * pv_next
        k3bu, k3bv = h / 3 * pu_next, h / 3 * pv_next
        k2bu, k2bv = h / 3 * pu_next, h / 3 * pv_next
        k1bu, k1bv = h / 6 * pu_next, h / 6 * pv_next
        Ub, Vb = stage_reverse(U4, V4, A4, k4bu, k4bv)
        yu += Ub; yv += Vb; k3bu = k3bu + h * Ub; k3bv = k3bv + h * Vb
        Ub, Vb = stage_reverse(U3, V3, k3v, k3bu, k3bv)
        yu += Ub; yv += Vb; k2bu = k2bu + 0.5 * h * Ub; k2bv = k2bv + 0.5 * h * Vb
        Ub, Vb = stage_reverse(U2, V2, k2v, k2bu, k2bv)
        yu += Ub; yv += Vb; k1bu = k1bu + 0.5 * h * Ub; k1bv = k1bv + 0.5 * h * Vb
        Ub, Vb = stage_reverse(U1, V1, s.a, k1bu, k1bv)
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
    from topopt_gran.solve.integrators import make_integrator
    from topopt_gran.solve.simulate import DEFAULT_DT, step_count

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
