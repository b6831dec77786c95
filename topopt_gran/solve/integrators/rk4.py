"""Classical explicit Runge-Kutta of order 4 on ``u' = v, v' = -M^{-1} (S(u) + D(u, v))``."""
from __future__ import annotations

from topopt_gran.solve.integrators.base import State, acceleration


class RK4:
    """RK4; with ``compiled`` (default) it steps in compiled blocks where every element
    type has compiled kernels (``integrators/explicit.py``, the same states as ``step``)."""

    name = "rk4"
    implicit = False

    def __init__(self, compiled: bool = True):
        self.newton_iterations = 0
        self.compiled = bool(compiled)

    def init(self, system, u0, v0) -> State:
        return State(0.0, u0.copy(), v0.copy(), acceleration(system, u0, v0))

    def blocked(self, system) -> bool:
        return self.compiled and system.compiled is not None

    def step_block(self, system, s: State, dt: float, n: int, buffers=None, n0: int = 0):
        from topopt_gran.solve.integrators.explicit import rk4_step_block

        return rk4_step_block(system, s, dt, n, buffers, n0)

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
