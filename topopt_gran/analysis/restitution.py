"""Coefficient of restitution of a two-body collision with a dashpot (docs/elements.md).

A linear spring ``k`` and a linear dashpot ``c`` in parallel, two bodies of effective mass
``m_eff`` meeting at ``v0``: the compression obeys ``m_eff x'' + c x' + k x = 0`` from ``x = 0,
x' = v0`` until ``x = 0`` again, half a damped period ``pi / omega_d`` later, when
``x' = -v0 exp(-zeta omega_n pi / omega_d)``; so

    e = exp(-zeta pi / sqrt(1 - zeta^2)),   zeta = c / (2 sqrt(k m_eff))   (zeta < 1)

With Hertz's law (``k x`` replaced by ``A x^{3/2}``) the stiffness grows with the compression and
``e`` depends on ``v0``: no closed form, so :func:`hertz_dashpot_restitution_ode` integrates the
same two-body equation to 1e-12 (scipy's DOP853, an event at ``x = 0``), an independent check of
the simulated ``dashpot`` + ``hertz_sphere`` collision (:func:`collision_restitution`).
"""
from __future__ import annotations

import math

import numpy as np

from topopt_gran.model import lattice
from topopt_gran.solve.assembly import System
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.solve.simulate import simulate


def linear_dashpot_restitution(k: float, c: float, m_eff: float) -> float:
    """``exp(-zeta pi / sqrt(1 - zeta^2))`` of a linear spring-dashpot collision (underdamped)."""
    zeta = c / (2.0 * math.sqrt(k * m_eff))
    if not 0.0 <= zeta < 1.0:
        raise ValueError(f"zeta = {zeta:g}: the closed form needs an underdamped contact (0 <= zeta < 1)")
    return math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta * zeta))


def hertz_dashpot_restitution_ode(A: float, m_eff: float, c: float, v0: float) -> float:
    """``-x'(t_c) / v0`` for ``m_eff x'' = -A x^{3/2} - c x'``, ``x(0) = 0``, ``x'(0) = v0``,
    ``t_c`` the first return to ``x = 0`` (DOP853, rtol 1e-12)."""
    from scipy.integrate import solve_ivp

    def f(t, y):
        return [y[1], (-A * max(y[0], 0.0) ** 1.5 - c * y[1]) / m_eff]

    def back(t, y):
        return y[0]

    back.terminal, back.direction = True, -1
    sol = solve_ivp(f, (0.0, 1.0), [0.0, v0], method="DOP853", rtol=1e-12, atol=1e-22, events=back,
                    first_step=1e-12)
    return float(-sol.y_events[0][0][1] / v0)


def collision_restitution(c: float = 5.0, v0: float = 0.2, material: str = "steel", integrator: str = "verlet",
                          dt: float = 1e-8, t_end: float = 1e-4) -> dict:
    """Two touching beads of ``material``, one at ``v0``: Hertz contact plus a ``dashpot`` of ``c``
    (N s/m). The simulated restitution ``(v1 - v0) / v_impact`` at ``t_end``, the energy the dashpot
    took out, and the ODE's restitution and energy loss ``(1 - e^2) 1/2 m_eff v0^2``."""
    sc = lattice.build_scene(lattice.chain_layout(2, material=material))
    sc.velocity0[0, 0] = v0
    lattice.add_dashpots(sc, c)
    probe = ProbeSignals([0, 1], "v")
    run = simulate(sc, t_end, integrator, dt, observers=[probe])
    v = probe.result()["v"][-1, :, 0]
    A = float(System(sc).group("contacts").params[0, 0])
    m_eff = float(1.0 / np.sum(1.0 / sc.props.mass))
    e_ode = hertz_dashpot_restitution_ode(A, m_eff, c, v0)
    return {"restitution": float((v[1] - v[0]) / v0), "restitution_ode": e_ode,
            "dissipated_energy": run.dissipated_energy, "dissipated_energy_ode": (1 - e_ode**2) * 0.5 * m_eff * v0**2,
            "energy_drift": run.energy_drift, "c": c, "v0": v0, "dt": dt, "integrator": integrator}
