"""Rigid-body collision model of a solitary wave meeting one intruder (MODEL.md section 9).

A square packing of beads of mass ``m``; an interstitial intruder of mass
``m_d`` touching the impacted bead ``B`` (its *backward* diagonal neighbour)
and the bead ``F`` diagonally across (its *forward* neighbour). The pulse is
replaced by bead ``B`` arriving with velocity ``v``; reflection in this first
collision is neglected.

1. ``B`` shares its velocity with the next bead of its row and with the
   intruder (momentum and energy conservation): the next bead takes
   ``v_trans = m/(m+m_d) v`` along x, the intruder ``v_d = sqrt(2) m/(m+m_d) v``
   along the diagonal, and ``B`` is left with ``v_up = m_d/(m+m_d) v`` along
   +y, into the column above it. Energy fractions (of ``E = m v^2 / 2``):

       transmitted  T  = (m/(m+m_d))^2
       up (direct)  U0 = (m_d/(m+m_d))^2
       intruder     D  = 2 m m_d/(m+m_d)^2          (T + U0 + D = 1)

2. The intruder bounces between ``F`` and ``B`` in an infinite series of
   elastic collisions with a neighbour at rest: each gives the neighbour
   ``2 m_d/(m_d+m)`` of the intruder's velocity, i.e. the fraction
   ``1 - q`` of the intruder's energy, ``q = ((m_d-m)/(m_d+m))^2``, and the
   intruder keeps ``(m_d-m)/(m_d+m)`` of its velocity (it reverses, since
   ``m_d < m``; the model is only defined for intruders lighter than the
   beads, which an interstitial sphere of radius ``0.414 R`` is unless it is
   over 14 times denser). Collision ``k = 0, 1, 2, ...`` hits ``F`` for even ``k`` and
   ``B`` for odd ``k`` and hands over ``D (1 - q) q^k``. Summed:

       to F:  D (1-q) sum_j q^(2j)   = D / (1 + q)
       to B:  D (1-q) q sum_j q^(2j) = D q / (1 + q)

3. Energy reaching ``F`` splits equally between the adjacent and bottom
   chains; energy reaching ``B`` splits equally between up and reflected:

       adjacent = bottom = D / (2 (1 + q))
       reflected        = D q / (2 (1 + q))
       up               = U0 + D q / (2 (1 + q))

The five fractions sum to 1 exactly. ``deflected`` is ``1 - transmitted -
reflected`` (the energy sent out of the impacted row), the same definition
as for the simulated partition.
"""
from __future__ import annotations

import math

from topopt_gran.errors import InputError
from topopt_gran.model.materials import BEAD_RADIUS, INTRUDER_RADIUS, get_material

FRACTIONS = ("reflected", "transmitted", "up", "adjacent", "bottom")


def sphere_mass(material: str, R: float) -> float:
    return get_material(material).rho * 4.0 / 3.0 * math.pi * R**3


def _masses(m: float, m_d: float) -> tuple[float, float]:
    m, m_d = float(m), float(m_d)
    if not (math.isfinite(m) and m > 0 and math.isfinite(m_d) and m_d > 0):
        raise InputError(f"collision model: masses must be positive, got m={m}, m_d={m_d}")
    if m_d >= m:
        raise InputError(
            f"collision model: the intruder (m_d={m_d:.4g} kg) must be lighter than the beads "
            f"(m={m:.4g} kg): the model has it bounce back after every collision")
    return m, m_d


def collision_fractions(m: float, m_d: float) -> dict:
    """Closed-form fractions of the input energy (module docstring)."""
    m, m_d = _masses(m, m_d)
    s = m + m_d
    T = (m / s) ** 2
    U0 = (m_d / s) ** 2
    D = 2.0 * m * m_d / s**2
    q = ((m_d - m) / s) ** 2
    fwd, back = D / (1.0 + q), D * q / (1.0 + q)
    out = {
        "reflected": 0.5 * back,
        "transmitted": T,
        "up": U0 + 0.5 * back,
        "adjacent": 0.5 * fwd,
        "bottom": 0.5 * fwd,
    }
    out["deflected"] = 1.0 - out["transmitted"] - out["reflected"]
    return out


def collision_series(m: float, m_d: float, n_terms: int = 2000) -> dict:
    """The same fractions by explicitly stepping through the collision series
    (velocities, not energies), for checking the closed form."""
    m, m_d = _masses(m, m_d)
    v = 1.0
    E_in = 0.5 * m * v**2
    v_trans, v_up, v_d = m / (m + m_d) * v, m_d / (m + m_d) * v, math.sqrt(2.0) * m / (m + m_d) * v
    out = dict.fromkeys(FRACTIONS, 0.0)
    out["transmitted"] = 0.5 * m * v_trans**2 / E_in
    out["up"] = 0.5 * m * v_up**2 / E_in
    w = v_d  # intruder speed; direction alternates F, B, F, ...
    for k in range(n_terms):
        v_nb = 2.0 * m_d / (m_d + m) * w  # neighbour at rest before the collision
        e = 0.5 * m * v_nb**2 / E_in
        if k % 2 == 0:
            out["adjacent"] += 0.5 * e
            out["bottom"] += 0.5 * e
        else:
            out["up"] += 0.5 * e
            out["reflected"] += 0.5 * e
        w = abs((m_d - m) / (m_d + m) * w)
    out["deflected"] = 1.0 - out["transmitted"] - out["reflected"]
    return out


def collision_model(intruder: str, bead: str = "steel", R: float = BEAD_RADIUS,
                    r: float = INTRUDER_RADIUS) -> dict:
    """Collision-model fractions for an intruder material in a packing of ``bead`` spheres."""
    m, m_d = sphere_mass(bead, R), sphere_mass(intruder, r)
    fr = collision_fractions(m, m_d)
    return {"intruder": get_material(intruder).name, "bead": get_material(bead).name,
            "m": m, "m_d": m_d, "fractions": fr,
            "sum": sum(fr[k] for k in FRACTIONS)}
