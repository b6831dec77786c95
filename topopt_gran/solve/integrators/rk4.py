"""Classical explicit Runge-Kutta of order 4 on ``u' = v, v' = -M^{-1} (S(u) + D(u, v))``, and its adjoint.

The adjoint is the exact reverse of the four stages (MODEL.md section 7); with
velocity-dependent elements the stage velocity's adjoint gains ``-C^T w``. docs/adjoint.md
derives it; the tests check it against central differences. A run that stepped in compiled
blocks sweeps back in compiled blocks (``explicit_adjoint.py``), with the same arithmetic.
"""
from __future__ import annotations

import math

import numpy as np

from topopt_gran.solve.integrators.base import Integrator, State, acceleration
from topopt_gran.solve.integrators.sensitivity import Sensitivity, or_zero, sweeps_compiled

#: Radius of the largest half-disc of the left half-plane inside RK4's stability region
#: (``|1 + z + z^2/2 + z^3/6 + z^4/24| <= 1``); ``rk4_left_radius()`` computes it.
RK4_LEFT_RADIUS = 2.6155


def rk4_left_radius(n: int = 2001) -> float:
    """The smallest distance from 0 to the boundary of RK4's stability region over the directions of
    the left half-plane (bisection along each ray)."""
    def inside(z):
        return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) <= 1.0

    theta = np.linspace(0.5 * np.pi, 1.5 * np.pi, n)
    lo, hi = np.zeros(n), np.full(n, 4.0)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        ok = inside(mid * np.exp(1j * theta))
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return float(lo.min())


class RK4(Integrator):
    """RK4; with ``compiled`` (default) it steps in compiled blocks where every element
    type has compiled kernels (``integrators/explicit.py``, the same states as ``step``).

    Explicit: ``dt omega_max < 2 sqrt(2)`` (where its stability region meets the imaginary
    axis), and inside ``RK4_LEFT_RADIUS`` with dampers (``critical_dt``). Default step:
    docs/accuracy.md; cost 59 us/step on the 762-body packing of docs/solvers.md.
    """

    name = "rk4"
    default_dt = 5e-8
    stability_constant = 2.0 * math.sqrt(2.0)
    cost_per_particle_step_s = 59e-6 / 762
    implicit = False
    OPTIONS = ("compiled", "threads")

    def __init__(self, compiled: bool = True, threads: int = 1):
        self.compiled = bool(compiled)
        self.threads = self.thread_count(threads)  # > 1: integrators/explicit_threads.py

    def settings(self) -> dict:
        return {"compiled": self.compiled, "threads": self.threads}

    def blocked(self, system) -> bool:
        return self.compiled and system.compiled is not None

    def step_block(self, system, s: State, dt: float, n: int, buffers=None, n0: int = 0):
        # imported here, not above: numba stays out of the registry's import (fast ``--help``)
        if self.threads > 1:
            from topopt_gran.solve.integrators.explicit_threads import RK4, threads_step_block

            return threads_step_block(self, system, s, dt, n, buffers, n0, scheme=RK4)
        from topopt_gran.solve.integrators.explicit import rk4_step_block

        return rk4_step_block(system, s, dt, n, buffers, n0)

    def advance(self, system, s: State, dt: float, n: int):
        if not self.blocked(system):
            return None
        if self.threads > 1:
            from topopt_gran.solve.integrators.explicit_threads import RK4, threads_advance_bare

            return threads_advance_bare(self, system, s, dt, n, scheme=RK4)
        from topopt_gran.solve.integrators.explicit import rk4_advance_bare  # numba kept out of the registry's import

        return rk4_advance_bare(system, s, dt, n)

    def step_columns(self, system, s: State, dt: float, n: int, buffers, n0: int = 0):
        if not self.blocked(system):
            return None
        if self.threads > 1:
            from topopt_gran.solve.integrators.explicit_threads import RK4, threads_step_columns

            return threads_step_columns(self, system, s, dt, n, buffers, n0, scheme=RK4)
        from topopt_gran.solve.integrators.explicit import rk4_step_columns  # numba kept out of the registry's import

        return rk4_step_columns(system, s, dt, n, buffers, n0)

    def step(self, system, s: State, dt: float) -> State:
        h = 0.5 * dt
        k1u, k1v = s.v, s.a
        # each stage's velocity is its displacement slope (k_u): the forces see it (dampers)
        k2u = s.v + h * k1v
        k2v = acceleration(system, s.u + h * k1u, k2u)
        k3u = s.v + h * k2v
        k3v = acceleration(system, s.u + h * k2u, k3u)
        k4u = s.v + dt * k3v
        k4v = acceleration(system, s.u + dt * k3u, k4u)
        u = s.u + dt / 6.0 * (k1u + 2.0 * k2u + 2.0 * k3u + k4u)
        v = s.v + dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        return State(s.t + dt, u, v, acceleration(system, u, v))

    def critical_dt(self, omega_max: float, damping_rate: float) -> float:
        """Explicit in the damping too: with dampers the damped spectrum's radius
        ``c/2 + sqrt(c^2/4 + omega^2)`` must stay inside ``RK4_LEFT_RADIUS``."""
        if damping_rate > 0:
            c, w = damping_rate, omega_max
            return RK4_LEFT_RADIUS / (0.5 * c + math.sqrt(0.25 * c * c + w * w))
        return super().critical_dt(omega_max, damping_rate)

    def adjoint(self, system, history, response, dt: float) -> Sensitivity:
        """The compiled sweep where the forward run was compiled, else the step-by-step one."""
        with self.run_scope():
            if sweeps_compiled(self, system):
                # imported here, not above: numba stays out of the registry's import (fast ``--help``)
                from topopt_gran.solve.integrators.explicit_adjoint import rk4_compiled_adjoint

                return rk4_compiled_adjoint(system, self, history, response, dt)
            return rk4_adjoint(system, self, history, response, dt)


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
        gu, gv, ga = or_zero(P.gu, zero), or_zero(P.gv, zero), or_zero(P.ga, zero)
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
            sens.g_u0 = gu + yu
            break
        pu_next, pv_next = gu + yu, gv + yv
    return sens
