"""Equipartition between two chains coupled by intruders (PROBLEMS.md ``equipartition``).

Two rows of beads (row 0 excited by the striker, row 1 not), coupled only
through the intruders in the sites between them. Outputs (docs/physics.md,
"Equipartition"):

- ``amplitude_excited`` / ``amplitude_other``: the leading-pulse amplitude of
  every bead of each row: the largest x-velocity of the bead within
  ``window`` seconds after the pulse first reaches it (first time its
  x-velocity exceeds ``arrival`` (1 %) of the row's largest x-velocity);
  ``peak_excited`` / ``peak_other``: the plain maximum over the run.
- ``flux_excited`` / ``flux_other`` (fractions of the input energy): the
  energy carried past bead ``i`` of each row over the whole run, the time
  integral of the power through contact ``(i, i+1)``,
  ``P = F (v_i + v_{i+1}) . e / 2`` (with the particle energies' half-and-half
  split of the contact potential this is exactly the energy that crosses
  the contact).
- ``equal_after``: the bead index after which the two rows' leading pulses
  carry equal energy. A solitary pulse's energy is proportional to the square
  of its velocity amplitude (the same constant in both rows), so with
  ``a_ex``, ``a_ot`` the leading-pulse amplitudes: the smallest bead index
  ``i0`` such that ``|a_ex^2 - a_ot^2| <= tol (a_ex^2 + a_ot^2)`` for every
  bead from ``i0`` to ``n - 1 - edge`` (``tol = 0.1``, i.e. energy ratio within
  [0.82, 1.22]; the last ``edge = 3`` beads, where the free end ejects beads,
  are left out). ``None`` if the rows never stay equal.
  ``equal_after_flux``: the same test on the fluxes ``W`` (all the energy
  that passes, leading pulse and tail), contact by contact.
- ``leakage``: ``1 - (W_ex + W_ot)/E_in`` at the reference contact
  ``n - 1 - edge``: input energy that did not travel down the two rows
  (transverse motion, energy left rattling in intruders, energy reflected
  back into the striker, damping); ``transverse_max``: the largest fraction of
  the input in transverse (y) kinetic energy plus side-wall contact potential
  during the run (0 in the 1.5-D model).

The 1.5-D model is the same scene with every particle restricted to x
(``Scene.restrict_dofs("x")``). Its optional linear damping ``-lambda v`` on
the intruders is a ``damper`` element on each (the problem's ``damping``
parameter): velocity Verlet then treats it as central differences do
(``v_{n+1} = (v_p - dt/2 S(u_{n+1})/M) / (1 + dt c/(2M))``), and every other
integrator and the adjoints take it into account. :func:`run_equipartition`
runs it.
"""
from __future__ import annotations

import numpy as np

from topopt_gran.analysis.partition import timed
from topopt_gran.errors import InputError
from topopt_gran.model.problem import Analysis
from topopt_gran.model.problem import build_problem
from topopt_gran.solve.observers import ElementEnergy, ProbeSignals
from topopt_gran.solve.simulate import simulate

TimedProbe, TimedElementEnergy = timed(ProbeSignals), timed(ElementEnergy)
_trapezoid = getattr(np, "trapezoid", None) or np.trapz


def _row_contacts(system, row):
    """Element index of contact (row[i], row[i+1]) in the ``contacts`` group, and its sign."""
    bg = system.group("contacts")
    key = {(int(a), int(b)): k for k, (a, b) in enumerate(bg.group.nodes)}
    idx = []
    for a, b in zip(row[:-1], row[1:]):
        k = key.get((int(a), int(b)), key.get((int(b), int(a))))
        if k is None:
            raise InputError(f"beads {a} and {b} of a row are not in contact")
        idx.append(k)
    return bg, np.array(idx)


def row_flux(system, row, t, u, v):
    """Energy carried past each contact of ``row`` (``(len(row) - 1,)``), from sampled
    displacements and velocities ``(n_rec, len(row), d)`` (linearised contacts)."""
    bg, idx = _row_contacts(system, row)
    e = bg.group.data["e"][idx]
    A = bg.params[idx, 0]
    nodes = bg.group.nodes[idx]
    pos = {int(p): k for k, p in enumerate(row)}
    ui, uj = u[:, [pos[int(i)] for i in nodes[:, 0]]], u[:, [pos[int(j)] for j in nodes[:, 1]]]
    vi, vj = v[:, [pos[int(i)] for i in nodes[:, 0]]], v[:, [pos[int(j)] for j in nodes[:, 1]]]
    delta = bg.group.data["delta0"][idx] + np.einsum("tkd,kd->tk", ui - uj, e)
    F = A * np.clip(delta, 0.0, None) ** 1.5
    # power from the i side to the j side through the contact midpoint
    P = F * 0.5 * np.einsum("tkd,kd->tk", vi + vj, e)
    return _trapezoid(P, t, axis=0)


def equal_after(W_ex, W_ot, tol: float = 0.1, edge: int = 3):
    """Smallest index from which two energy profiles stay within ``tol`` of each other:
    ``|W_ex - W_ot| <= tol (W_ex + W_ot)`` for every index up to ``len - 1 - edge``."""
    W_ex, W_ot = np.asarray(W_ex, dtype=float), np.asarray(W_ot, dtype=float)
    last = len(W_ex) - edge
    ok = np.abs(W_ex - W_ot) <= tol * (W_ex + W_ot)
    ok = ok[:last]
    if not ok[-1]:
        return None
    bad = np.flatnonzero(~ok)
    return int(bad[-1] + 1) if len(bad) else 0


def leading_amplitude(t, vx, arrival: float = 0.01, window: float = 1e-4):
    """Largest value of each column of ``vx`` within ``window`` after it first exceeds
    ``arrival`` times the largest value of all columns."""
    thr = arrival * vx.max()
    out = np.zeros(vx.shape[1])
    for i in range(vx.shape[1]):
        k = np.flatnonzero(vx[:, i] > thr)
        if len(k):
            sel = (t >= t[k[0]]) & (t <= t[k[0]] + window)
            out[i] = vx[sel, i].max()
    return out


class Equipartition(Analysis):
    outputs = ("amplitude_excited", "amplitude_other", "peak_excited", "peak_other", "flux_excited",
               "flux_other", "equal_after", "equal_after_flux", "equal_tol", "leakage", "leakage_contact",
               "transverse_max")

    def __init__(self, excited: str = "excited", other: str = "other", tol: float = 0.1, edge: int = 3,
                 sample_dt: float = 2.5e-7, window: float = 1e-4):
        self.excited, self.other, self.tol, self.edge = excited, other, tol, edge
        self.sample_dt, self.window = float(sample_dt), window

    def observers(self, problem):
        sc = problem.scene
        parts = np.arange(sc.n)
        kw = {"sample_dt": self.sample_dt}
        obs = [TimedProbe(parts, "u", **kw), TimedProbe(parts, "v", **kw)]
        if "walls" in sc.elements:
            obs.append(TimedElementEnergy({"walls": ("walls", None)}, **kw))
        return obs

    def evaluate(self, problem, run, observers):
        sc = problem.scene
        system = observers[0].system
        pu, pv = observers[0].result(), observers[1].result()
        t, u, v = pu["t"], pu["u"], pv["v"]
        E_in = sc.input_energy()
        ex, ot = sc.group(self.excited), sc.group(self.other)
        W_ex = row_flux(system, ex, t, u[:, ex], v[:, ex]) / E_in
        W_ot = row_flux(system, ot, t, u[:, ot], v[:, ot]) / E_in
        trans = 0.5 * np.einsum("p,tp->t", sc.props.mass, v[:, :, 1] ** 2) if sc.dim > 1 else 0 * t
        if len(observers) > 2:
            trans = trans + observers[2].result()["walls"]
        ref = len(W_ex) - 1 - self.edge
        vx = v[:, :, 0]
        amp = leading_amplitude(t, vx[:, np.concatenate([ex, ot])], window=self.window)
        return {
            "amplitude_excited": amp[: len(ex)], "amplitude_other": amp[len(ex):],
            "peak_excited": vx[:, ex].max(axis=0), "peak_other": vx[:, ot].max(axis=0),
            "flux_excited": W_ex, "flux_other": W_ot,
            "equal_after": equal_after(amp[: len(ex)] ** 2, amp[len(ex):] ** 2, self.tol, self.edge),
            "equal_after_flux": equal_after(W_ex, W_ot, self.tol, self.edge),
            "equal_tol": self.tol,
            "leakage": float(1.0 - W_ex[ref] - W_ot[ref]),
            "leakage_contact": int(ref),
            "transverse_max": float(np.max(trans) / E_in),
        }


def run_equipartition(layout: str = "monomer", dofs: str = "xy", damping: float = 0.0, dt: float = 5e-8,
                      t_end: float | None = None, **params) -> dict:
    """Build and run ``equipartition`` (optionally 1.5-D with damping ``lambda`` [kg/s]
    on the intruders) with velocity Verlet; returns the run summary and the outputs."""
    prob = build_problem("equipartition", {"layout": layout, "dofs": dofs, "damping": damping, **params})
    obs = prob.observers()
    flat = [o for g in obs for o in g]
    run = simulate(prob.scene, t_end or prob.t_end, "verlet", dt, observers=flat)
    out = {"problem": prob.name, "params": prob.params, **run.summary()}
    out.update(prob.analyse(run, obs))
    return out
