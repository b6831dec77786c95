"""Explicit stability limit: the stiffest state a run can reach, and the step it allows.

An explicit scheme (velocity Verlet / central difference, RK4) on
``M a + S(u) = 0`` is stable while ``dt omega_max < c``, with ``omega_max^2``
the largest eigenvalue of ``M^-1 K(u)`` along the run and ``c = 2`` for
Verlet, ``c = 2 sqrt(2) ~ 2.83`` for RK4 (where its stability region meets
the imaginary axis). Contacts such as Hertz's stiffen with compression, so
the limit depends on how hard the run hits. The core assumes no contact law:
each element type says what tangent it reaches. The constant ``c`` and the step it
allows at ``omega_max`` are the integrator's own facts (``Integrator.stability_constant``,
``Integrator.critical_dt``), asked of the registry by name.

The estimate (cheap: one pass over the elements, no time stepping):

1. **Energy budget of each element.** ``method="energy"`` (default, a
   rigorous bound for a conservative model): no single element can store
   more than the run's total energy ``E_0 = sum 1/2 m v_0^2 + Phi(u_0)``.
   ``method="collision"``: the two-body collision of the element's nodes at
   the relative speed ``rel_factor * v_max``, ``1/2 m_eff v^2`` with
   ``m_eff = m_i m_j/(m_i + m_j)`` (a wall: ``m``), plus the element's initial
   energy -- closer to what actually happens, not a bound.
2. **The element's tangent there**: ``etype.peak_tangent(group, params, X,
   energy)``, its own tangent at the stiffest state it can reach storing that
   energy (the Hertz types in closed form: ``2/5 A delta^{5/2} = E``, so
   ``k = 3/2 A sqrt(delta)``; a user's type by a search over its own energy
   and tangent, see :meth:`topopt_gran.model.element.ElementType.peak_tangent`).
3. **omega_max**: Gershgorin bound of ``M^-1/2 |K| M^-1/2`` with ``K``
   assembled from those tangents -- every element at its own peak at once,
   which bounds the true spectrum from above. For a chain it is ``4 k / m``.
   The stiffest element on its own: ``trace(M_e^-1 K_e)`` (exact for a rank-one
   tangent ``k g g^T``), reported with its ``k`` (largest eigenvalue of
   ``K_e`` per node: the spring constant of a one- or two-node spring).

Velocity-dependent elements (dashpots, dampers) add ``C``. Verlet treats it
implicitly (``v_{n+1}`` solves with ``M + dt/2 C``), and for the Newmark family
with ``gamma = 1/2`` the limit ``dt omega < 2`` does not depend on the damping
ratio. RK4 is explicit in ``C``: the eigenvalues of the damped system lie
within ``r = c/2 + sqrt(c^2/4 + omega^2)`` (``c`` the Gershgorin bound of
``M^-1/2 |C| M^-1/2``), and the step must keep ``dt r`` inside RK4's region
(``RK4_LEFT_RADIUS``, the largest half-disc of the left half-plane it holds).

``check_explicit_dt`` compares a step with the estimate and, per ``policy``,
raises :class:`InstabilityError`, warns, or just returns the estimate.
``simulate`` calls it before the loop of every explicit run.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from topopt_gran.errors import InputError, InstabilityError
from topopt_gran.solve import integrators
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators.rk4 import RK4_LEFT_RADIUS, rk4_left_radius  # noqa: F401  (re-exported)

#: Suggested step = ``SAFETY * dt_crit``.
SAFETY = 0.5


class StabilityWarning(UserWarning):
    """A time step above the estimated explicit stability limit (policy ``"warn"``)."""


@dataclass
class StabilityEstimate:
    integrator: str
    dt_crit: float  # estimated largest stable step
    omega_max: float  # rad/s
    energy: float  # energy budget used (J), method "energy"
    v_max: float  # speed used (m/s)
    method: str
    stiffest: dict  # group, element, nodes, delta_max, k, omega of the stiffest element
    suggested_dt: float
    damping_rate: float = 0.0  # 1/s: Gershgorin bound of M^-1/2 |C| M^-1/2 (0 without dampers)

    def summary(self) -> dict:
        return {"integrator": self.integrator, "dt_crit": self.dt_crit, "omega_max": self.omega_max,
                "suggested_dt": self.suggested_dt, "method": self.method, "v_max": self.v_max,
                "stiffest": self.stiffest, "damping_rate": self.damping_rate}


def _system(system_or_scene, props=None):
    if isinstance(system_or_scene, System):
        return system_or_scene
    return System(system_or_scene, props)


def _energy_budget(system, v_max: float | None) -> tuple[float, float]:
    """Total energy ``E_0`` the run can put into one contact, and the speed it corresponds to."""
    sc = system.scene
    v0 = np.asarray(sc.velocity0, dtype=float).reshape(system.n, system.dim)
    speed = np.linalg.norm(v0, axis=1)
    pe0 = system.potential_energy(np.zeros(system.ndof))
    if v_max is None:
        ke = float(0.5 * np.sum(system.mass * speed**2))
        vm = float(speed.max()) if len(speed) else 0.0
    else:
        moving = speed > 0
        m = system.mass[moving].sum() if moving.any() else system.mass.max()
        ke = 0.5 * float(m) * float(v_max) ** 2
        vm = float(v_max)
    return ke + pe0, vm


def element_budgets(system, v_max: float | None = None, method: str = "energy",
                    rel_factor: float = 2.0) -> list[np.ndarray]:
    """The energy (J) each element may store at its peak, per group (``system.groups`` order)."""
    if method not in ("energy", "collision"):
        raise InputError(f"stability estimate method={method!r}: use 'energy' or 'collision'")
    E0, vm = _energy_budget(system, v_max)
    out = []
    U = np.zeros((system.n, system.dim))
    for bg in system.groups:
        if method == "energy":
            out.append(np.full(len(bg.group), E0))
            continue
        m = system.mass[bg.group.nodes]
        m_eff = 1.0 / np.sum(1.0 / m, axis=1)  # wall: a single node, m_eff = m
        v = rel_factor * vm
        out.append(0.5 * m_eff * v * v + bg.etype.energy(U, system.X, bg.group, bg.params))
    return out


def peak_compressions(system, v_max: float | None = None, method: str = "energy",
                      rel_factor: float = 2.0) -> list[np.ndarray | None]:
    """Estimated peak compression of every element, per group (None for a type without one)."""
    return [bg.etype.peak_compression(bg.group, bg.params, e)
            for bg, e in zip(system.groups, element_budgets(system, v_max, method, rel_factor))]


def _gershgorin(system, mats: list) -> float:
    """Gershgorin bound of ``M^-1/2 |sum_e A_e| M^-1/2`` for local matrices ``(group, (n_el, nd, nd))``."""
    dim, ndof = system.dim, system.ndof
    rows, cols, vals = [], [], []
    for bg, Ke in mats:
        ld = bg.local_dofs(dim)
        nd = ld.shape[1]
        rows.append(np.repeat(ld, nd, axis=1).ravel())
        cols.append(np.tile(ld, (1, nd)).ravel())
        vals.append(Ke.ravel())
    if not rows:
        return 0.0
    K = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(ndof, ndof))
    if not system.all_free:
        f = system.free.astype(float)
        K = sp.diags(f) @ K @ sp.diags(f)
    s = 1.0 / np.sqrt(system.M)
    Ks = sp.diags(s) @ abs(K) @ sp.diags(s)
    return float(np.asarray(Ks.sum(axis=1)).max())


def omega_max(system, v_max: float | None = None, method: str = "energy", rel_factor: float = 2.0,
              return_details: bool = False):
    """Upper estimate of the highest natural frequency (rad/s) the run can reach (and, with
    ``return_details``, the stiffest element and the damping bound ``c`` in 1/s)."""
    best = {"omega": 0.0}
    stiff, damp = [], []
    for bg, budget in zip(system.groups, element_budgets(system, v_max, method, rel_factor)):
        if len(bg.group) == 0:
            continue
        Ke = bg.etype.peak_tangent(bg.group, bg.params, system.X, budget)
        stiff.append((bg, Ke))
        if bg.etype.velocity_dependent:
            damp.append((bg, bg.etype.peak_damping(bg.group, bg.params, system.X, budget)))
        # the stiffest element on its own: trace(M_e^-1 K_e) (exact for a rank-one tangent)
        minv = np.repeat(1.0 / system.mass[bg.group.nodes], system.dim, axis=1)
        w2 = np.einsum("ka,kaa->k", minv, Ke)
        i = int(np.flatnonzero(w2 >= w2.max() * (1 - 1e-12))[0])  # the first of equals (round-off ties)
        if w2[i] > 0 and math.sqrt(w2[i]) > best["omega"]:
            k = float(np.linalg.eigvalsh(0.5 * (Ke[i] + Ke[i].T)).max()) / bg.group.nodes.shape[1]
            dl = bg.etype.peak_compression(bg.group.subset([i]), bg.params[[i]], budget[[i]])
            best = {"group": bg.name, "element": i, "nodes": bg.group.nodes[i].tolist(),
                    "delta_max": None if dl is None else float(dl[0]), "k": k, "omega": float(math.sqrt(w2[i]))}
    w = math.sqrt(max(_gershgorin(system, stiff), 0.0))
    c = _gershgorin(system, damp)
    return (w, best, c) if return_details else w


def explicit_dt_limit(system_or_scene, integrator: str = "verlet", v_max: float | None = None,
                      method: str = "energy", rel_factor: float = 2.0, props=None) -> StabilityEstimate:
    """Estimated largest stable step of an explicit integrator on this scene."""
    integ = _explicit(integrator)
    if integ is None:
        raise InputError(f"no explicit stability limit for integrator {integrator!r}; "
                         f"known: {', '.join(integrators.names(_has_limit))} (implicit Newmark is "
                         "unconditionally stable)")
    system = _system(system_or_scene, props)
    E0, vm = _energy_budget(system, v_max)
    w, best, c = omega_max(system, v_max, method, rel_factor, return_details=True)
    dt_crit = integ.critical_dt(w, c)
    return StabilityEstimate(integrator, dt_crit, w, E0, vm, method, best,
                             suggested_dt=_round_down(SAFETY * dt_crit), damping_rate=c)


def _has_limit(integ) -> bool:
    return integ.stability_constant is not None


def _explicit(name):
    """The registered integrator ``name`` if it has an explicit stability limit, else None."""
    integ = integrators.find(name)
    return integ if integ is not None and _has_limit(integ) else None


def _round_down(x: float) -> float:
    """``x`` rounded down to 1, 2 or 5 times a power of ten."""
    if not math.isfinite(x) or x <= 0:
        return x
    p = 10.0 ** math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * p <= x * (1 + 1e-12):
            return m * p
    return p


def check_explicit_dt(system_or_scene, integrator: str, dt: float, v_max: float | None = None,
                      policy: str = "error", method: str = "energy", props=None) -> StabilityEstimate | None:
    """Compare ``dt`` with the explicit stability estimate.

    ``policy``: ``"error"`` raises :class:`InstabilityError`, ``"warn"`` issues a
    :class:`StabilityWarning`, ``"off"`` does nothing (returns None). Implicit
    integrators (unconditionally stable) return None. Otherwise returns the
    :class:`StabilityEstimate`.
    """
    if policy not in ("error", "warn", "off"):
        raise InputError(f"stability check policy={policy!r}: use 'error', 'warn' or 'off'")
    if policy == "off" or _explicit(integrator) is None:
        return None
    est = explicit_dt_limit(system_or_scene, integrator, v_max, method, props=props)
    if dt > est.dt_crit:
        b = est.stiffest
        at = "" if b.get("delta_max") is None else f" at delta = {b['delta_max']:.3e} m"
        damped = f", damping rate {est.damping_rate:.3e} 1/s" if est.damping_rate > 0 else ""
        msg = (f"{integrator}: dt = {dt:.3e} s is above the estimated stability limit "
               f"dt_crit = {est.dt_crit:.3e} s (omega_max = {est.omega_max:.3e} rad/s{damped} at impact speed "
               f"{est.v_max:.3g} m/s; stiffest contact: {b.get('group')} element {b.get('element')} "
               f"between particles {b.get('nodes')}, k = {b.get('k', 0):.3e} N/m{at}). Use dt <= "
               f"{est.suggested_dt:.1e} s, or the implicit "
               f"{_implicit_names()} integrator; stability_check='warn' or 'off' overrides this check.")
        if policy == "error":
            raise InstabilityError(msg)
        warnings.warn(msg, StabilityWarning, stacklevel=3)
    return est


def _implicit_names() -> str:
    """The registered implicit integrators' names, quoted and joined by "or", for a message."""
    return " or ".join(repr(n) for n in integrators.names(lambda integ: integ.implicit))


#: Peak contact compression, relative to the smaller radius, beyond which the small-strain contact law
#: (Hertz's) is outside its validity (contact radius sqrt(R delta) > 10 % of R).
HERTZ_OVERLAP_LIMIT = 1e-2


def peak_overlap_ratio(system) -> tuple[float, dict]:
    """Largest estimated ``delta_max / R`` over the impact's contacts (those of the particles moving
    at t = 0) that have a compression, and where: the two-body collision at the run's largest
    initial speed (``method="collision"`` with ``rel_factor = 1``). Only the impact: a contact deep
    in the packing sees a wave that has spread the energy, and a near-void design particle (an
    empty site at ``x_min``) would give a meaningless huge compression."""
    worst, where = 0.0, {}
    R = system.props.R
    v0 = np.asarray(system.scene.velocity0, dtype=float).reshape(system.n, system.dim)
    moving = np.linalg.norm(v0, axis=1) > 0
    for bg, dl in zip(system.groups, peak_compressions(system, method="collision", rel_factor=1.0)):
        if dl is None or len(bg.group) == 0:
            continue
        ratio = np.where(moving[bg.group.nodes].any(axis=1), dl / R[bg.group.nodes].min(axis=1), 0.0)
        i = int(np.argmax(ratio))
        if ratio[i] > worst:
            worst, where = float(ratio[i]), {"group": bg.name, "nodes": bg.group.nodes[i].tolist(),
                                             "delta_max": float(dl[i])}
    return worst, where


def hertz_validity_warning(system) -> str | None:
    """A message if the impact compresses a contact past the small-strain regime, else None."""
    ratio, where = peak_overlap_ratio(system)
    if ratio <= HERTZ_OVERLAP_LIMIT:
        return None
    speed = _energy_budget(system, None)[1]
    return (f"the impact at {speed:.3g} m/s compresses contacts to about "
            f"{100 * ratio:.3g} % of the bead radius (estimate; {where.get('group')} between particles "
            f"{where.get('nodes')}), past the elastic small-strain Hertz regime (<= "
            f"{100 * HERTZ_OVERLAP_LIMIT:g} %); results at this speed are outside the model's validity")
