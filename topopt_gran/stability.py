"""Explicit stability limit: the stiffest contact a run can reach, and the step it allows.

An explicit scheme (velocity Verlet / central difference, RK4) on
``M a + S(u) = 0`` is stable while ``dt omega_max < c``, with ``omega_max^2``
the largest eigenvalue of ``M^-1 K(u)`` along the run and ``c = 2`` for
Verlet, ``c = 2 sqrt(2) ~ 2.83`` for RK4 (where its stability region meets
the imaginary axis). Hertz contacts stiffen with compression
(``k = 3/2 A sqrt(delta)``), so the limit depends on how hard the run hits.

The estimate (cheap: one pass over the elements, no time stepping):

1. **Peak compression of each contact.**
   ``method="energy"`` (default, a rigorous bound for the conservative model):
   no single contact can store more than the run's total energy
   ``E_0 = sum 1/2 m v_0^2 + Phi(u_0)``, so
   ``2/5 A delta^{5/2} <= E_0``, i.e. ``delta_max = (5 E_0 / (2 A))^{2/5}``.
   For a striker of mass ``m_s`` at ``v`` this is the two-body collision
   formula ``(5 m v^2 / (4 A))^{2/5}`` with ``m = m_s`` instead of the
   pair's ``m_eff`` (``2^{2/5} = 1.32`` larger compression, ``1.07`` larger
   ``omega`` than the striker's own first collision).
   ``method="collision"``: the two-body collision of each contact pair at the
   relative speed ``rel_factor * v_max``, ``delta_max = (5 m_eff v^2/(4 A))^{2/5}``,
   ``m_eff = m_i m_j/(m_i + m_j)`` -- closer to what actually happens, not a bound.
2. **Stiffness there**: each element type's ``max_stiffness(delta_max, group, params)``.
3. **omega_max**: Gershgorin bound of ``M^-1/2 K M^-1/2`` with ``K`` assembled
   from ``k_e g_e g_e^T`` (``g_e`` the element's gap gradient) -- every contact
   at its own peak at once, which bounds the true spectrum from above. For a
   chain it is ``4 k / m``.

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

from .errors import InputError, InstabilityError

#: ``dt_crit = STABILITY_CONSTANT[integrator] / omega_max``
STABILITY_CONSTANT = {"verlet": 2.0, "rk4": 2.0 * math.sqrt(2.0)}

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

    def summary(self) -> dict:
        return {"integrator": self.integrator, "dt_crit": self.dt_crit, "omega_max": self.omega_max,
                "suggested_dt": self.suggested_dt, "method": self.method, "v_max": self.v_max,
                "stiffest": self.stiffest}


def _system(system_or_scene, props=None):
    from .assembly import System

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


def peak_compressions(system, v_max: float | None = None, method: str = "energy",
                      rel_factor: float = 2.0) -> list[np.ndarray]:
    """Estimated peak compression of every element, per group (in ``system.groups`` order)."""
    E0, vm = _energy_budget(system, v_max)
    out = []
    for bg in system.groups:
        A = bg.params[:, 0]
        d0 = np.maximum(bg.group.data.get("delta0", np.zeros(len(bg.group))), 0.0)
        if method == "energy":
            dl = (2.5 * E0 / np.maximum(A, 1e-300)) ** 0.4
        elif method == "collision":
            nodes = bg.group.nodes
            m = system.mass[nodes]
            m_eff = 1.0 / np.sum(1.0 / m, axis=1)  # wall: a single node, m_eff = m
            v = rel_factor * vm
            dl = d0 + (1.25 * m_eff * v * v / np.maximum(A, 1e-300)) ** 0.4
        else:
            raise InputError(f"stability estimate method={method!r}: use 'energy' or 'collision'")
        out.append(np.maximum(dl, d0))
    return out


def omega_max(system, v_max: float | None = None, method: str = "energy", rel_factor: float = 2.0,
              return_details: bool = False):
    """Upper estimate of the highest natural frequency (rad/s) the run can reach."""
    dim, ndof = system.dim, system.ndof
    U = np.zeros((system.n, dim))
    rows, cols, vals = [], [], []
    best = {"omega": 0.0}
    for bg, dl in zip(system.groups, peak_compressions(system, v_max, method, rel_factor)):
        if len(bg.group) == 0:
            continue
        k = bg.etype.max_stiffness(dl, bg.group, bg.params)
        g = bg.etype.gap_gradient(U, system.X, bg.group)  # (n_el, nd)
        ld = bg.local_dofs(dim)
        Ke = k[:, None, None] * g[:, :, None] * g[:, None, :]
        nd = ld.shape[1]
        rows.append(np.repeat(ld, nd, axis=1).ravel())
        cols.append(np.tile(ld, (1, nd)).ravel())
        vals.append(Ke.ravel())
        # the stiffest element on its own: k (1/m_i + 1/m_j)
        w2 = k * np.sum(1.0 / system.mass[bg.group.nodes], axis=1)
        i = int(np.argmax(w2))
        if math.sqrt(w2[i]) > best["omega"]:
            best = {"group": bg.name, "element": i, "nodes": bg.group.nodes[i].tolist(),
                    "delta_max": float(dl[i]), "k": float(k[i]), "omega": float(math.sqrt(w2[i]))}
    if not rows:
        return (0.0, best) if return_details else 0.0
    K = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(ndof, ndof))
    if not system.all_free:
        f = system.free.astype(float)
        K = sp.diags(f) @ K @ sp.diags(f)
    s = 1.0 / np.sqrt(system.M)
    Ks = sp.diags(s) @ abs(K) @ sp.diags(s)
    lam = float(np.asarray(Ks.sum(axis=1)).max())  # Gershgorin
    w = math.sqrt(max(lam, 0.0))
    return (w, best) if return_details else w


def explicit_dt_limit(system_or_scene, integrator: str = "verlet", v_max: float | None = None,
                      method: str = "energy", rel_factor: float = 2.0, props=None) -> StabilityEstimate:
    """Estimated largest stable step of an explicit integrator on this scene."""
    if integrator not in STABILITY_CONSTANT:
        raise InputError(f"no explicit stability limit for integrator {integrator!r}; "
                         f"known: {', '.join(STABILITY_CONSTANT)} (implicit Newmark is unconditionally stable)")
    system = _system(system_or_scene, props)
    E0, vm = _energy_budget(system, v_max)
    w, best = omega_max(system, v_max, method, rel_factor, return_details=True)
    dt_crit = STABILITY_CONSTANT[integrator] / w if w > 0 else math.inf
    return StabilityEstimate(integrator, dt_crit, w, E0, vm, method, best,
                             suggested_dt=_round_down(SAFETY * dt_crit))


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
    if policy == "off" or integrator not in STABILITY_CONSTANT:
        return None
    est = explicit_dt_limit(system_or_scene, integrator, v_max, method, props=props)
    if dt > est.dt_crit:
        b = est.stiffest
        msg = (f"{integrator}: dt = {dt:.3e} s is above the estimated stability limit "
               f"dt_crit = {est.dt_crit:.3e} s (omega_max = {est.omega_max:.3e} rad/s at impact speed "
               f"{est.v_max:.3g} m/s; stiffest contact: {b.get('group')} element {b.get('element')} "
               f"between particles {b.get('nodes')}, k = {b.get('k', 0):.3e} N/m at delta = "
               f"{b.get('delta_max', 0):.3e} m). Use dt <= {est.suggested_dt:.1e} s, or the implicit "
               f"'newmark' integrator; stability_check='warn' or 'off' overrides this check.")
        if policy == "error":
            raise InstabilityError(msg)
        warnings.warn(msg, StabilityWarning, stacklevel=3)
    return est


#: Peak Hertz compression, relative to the smaller radius, beyond which the small-strain Hertz law is
#: outside its validity (contact radius sqrt(R delta) > 10 % of R).
HERTZ_OVERLAP_LIMIT = 1e-2


def peak_overlap_ratio(system) -> tuple[float, dict]:
    """Largest estimated ``delta_max / R`` over the impact's contacts (those of the particles moving
    at t = 0), and where: the two-body collision at the run's largest initial speed
    (``method="collision"`` with ``rel_factor = 1``). Only the impact: a contact deep in the
    packing sees a wave that has spread the energy, and a near-void design particle (an empty
    site at ``x_min``) would give a meaningless huge compression."""
    worst, where = 0.0, {}
    R = system.props.R
    v0 = np.asarray(system.scene.velocity0, dtype=float).reshape(system.n, system.dim)
    moving = np.linalg.norm(v0, axis=1) > 0
    for bg, dl in zip(system.groups, peak_compressions(system, method="collision", rel_factor=1.0)):
        if len(bg.group) == 0:
            continue
        ratio = np.where(moving[bg.group.nodes].any(axis=1), dl / R[bg.group.nodes].min(axis=1), 0.0)
        i = int(np.argmax(ratio))
        if ratio[i] > worst:
            worst, where = float(ratio[i]), {"group": bg.name, "nodes": bg.group.nodes[i].tolist(),
                                             "delta_max": float(dl[i])}
    return worst, where


def hertz_validity_warning(system) -> str | None:
    """A message if the impact compresses a contact past the small-strain Hertz regime, else None."""
    ratio, where = peak_overlap_ratio(system)
    if ratio <= HERTZ_OVERLAP_LIMIT:
        return None
    speed = _energy_budget(system, None)[1]
    return (f"the impact at {speed:.3g} m/s compresses contacts to about "
            f"{100 * ratio:.3g} % of the bead radius (estimate; {where.get('group')} between particles "
            f"{where.get('nodes')}), past the elastic small-strain Hertz regime (<= "
            f"{100 * HERTZ_OVERLAP_LIMIT:g} %); results at this speed are outside the model's validity")
