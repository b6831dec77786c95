"""Solitary-wave shape against Nesterenko's long-wave profile (MODEL.md section 9).

For an uncompressed chain of beads of diameter ``a = 2R``, Nesterenko's
solution gives the strain ``xi = delta / a`` (``delta`` the contact
compression) as

    xi(x, t) = xi_m cos^4( sqrt(10)/(5a) (x - V t) ),  |sqrt(10)/(5a)(x - V t)| <= pi/2,
    xi_m = (5 V^2 / (4 c^2))^2,   c^2 = 2E / (pi rho (1 - nu^2)),

zero elsewhere: a pulse ``5 pi a / sqrt(10) = 4.97 a`` (about five beads)
wide, whose speed follows from its amplitude, ``V = 2 c xi_m^{1/4} / sqrt(5)``.

Seen at one contact the pulse is the time signal
``delta(t) = delta_m cos^4(sqrt(10) V (t - t_p) / (5a))``. :func:`compare_pulse`
measures, for a row of contacts, the peak compression and peak time of each,
the speed between them (peak times, parabola-refined), and compares the
normalised signal of one contact with the profile at the *measured* speed:

- ``speed_ratio``: measured speed over ``V(xi_m)`` from the amplitude;
- ``fwhm_beads`` vs ``fwhm_theory_beads`` = ``2 arccos(2^{-1/4}) 5/sqrt(10)``
  = 1.808 bead diameters (full width at half maximum, in space);
- ``shape_error``: max |delta/delta_m - profile| over the profile's support
  (the continuum profile has compact support; the discrete chain's pulse has
  small compressive tails outside it: ``tail_max`` is the largest
  compression there; after the pulse the beads may also separate, a
  negative ``delta`` that is not counted).

:func:`chain_pulse` does this in ``chain_1d``; :func:`adjacent_pulse` for the
pulse an intruder scatters into the adjacent chain of ``single_intruder``.
"""
from __future__ import annotations

import math

import numpy as np

from topopt_gran.analysis.wave import peak_time
from topopt_gran.errors import InputError
from topopt_gran.model.problem import build_problem
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.solve.simulate import simulate

WIDTH_K = math.sqrt(10.0) / 5.0  # times 1/a
FWHM_THEORY = 2.0 * math.acos(2.0 ** -0.25) / WIDTH_K  # in bead diameters


def sound_speed_sq(E: float, nu: float, rho: float) -> float:
    return 2.0 * E / (math.pi * rho * (1.0 - nu**2))


def nesterenko_profile(s, xi_m: float, a: float):
    """``xi_m cos^4(sqrt(10)/(5a) s)`` on its support, 0 outside; ``s = x - V t``."""
    th = WIDTH_K * np.asarray(s, dtype=float) / a
    return np.where(np.abs(th) <= math.pi / 2, xi_m * np.cos(th) ** 4, 0.0)


def speed_from_strain(xi_m: float, E: float, nu: float, rho: float) -> float:
    """``V = 2 c xi_m^{1/4} / sqrt(5)`` (inverting ``xi_m = (5V^2/(4c^2))^2``)."""
    return 2.0 * math.sqrt(sound_speed_sq(E, nu, rho)) * xi_m**0.25 / math.sqrt(5.0)


def compare_pulse(t, delta, positions, a: float, E: float, nu: float, rho: float, ref: int | None = None,
                  speed_span: tuple[int, int] | None = None) -> dict:
    """``delta``: ``(n_rec, n_contacts)`` compressions of consecutive contacts of one
    chain at ``positions`` (m, along the chain). ``ref``: the contact whose signal is
    compared with the profile (default: the middle one)."""
    t, delta, positions = np.asarray(t), np.asarray(delta), np.asarray(positions, dtype=float)
    nc = delta.shape[1]
    if nc < 3:
        raise InputError("compare_pulse needs at least three contacts")
    ref = nc // 2 if ref is None else ref
    i1, i2 = speed_span or (0, nc - 1)
    peaks = delta.max(axis=0)
    for i in (i1, i2, ref):
        if np.argmax(delta[:, i]) >= len(t) - 2:
            raise InputError(f"the pulse has not passed contact {i} by t = {t[-1]:.3e} s; run longer")
    tp = np.array([peak_time(t, delta[:, i]) for i in range(nc)])
    V = float((positions[i2] - positions[i1]) / (tp[i2] - tp[i1]))
    d_m = float(peaks[ref])
    xi_m = d_m / a
    V_th = speed_from_strain(xi_m, E, nu, rho)
    s = -V * (t - tp[ref])  # x - V t in the frame of the pulse, seen from a fixed contact
    prof = nesterenko_profile(s, 1.0, a)
    y = delta[:, ref] / d_m
    support = np.abs(WIDTH_K * s / a) <= math.pi / 2
    above = np.flatnonzero(y >= 0.5)
    # FWHM from the contiguous run around the peak, edges interpolated linearly
    k = int(np.argmax(y))
    lo, hi = k, k
    while lo > 0 and y[lo - 1] >= 0.5:
        lo -= 1
    while hi < len(y) - 1 and y[hi + 1] >= 0.5:
        hi += 1
    t_lo = t[lo - 1] + (0.5 - y[lo - 1]) / (y[lo] - y[lo - 1]) * (t[lo] - t[lo - 1]) if lo > 0 else t[lo]
    t_hi = t[hi] + (y[hi] - 0.5) / (y[hi] - y[hi + 1]) * (t[hi + 1] - t[hi]) if hi < len(y) - 1 else t[hi]
    window = np.abs(t - tp[ref]) <= 3.0 * (math.pi / 2) * a / (WIDTH_K * V)
    return {
        "speed": V, "speed_theory": V_th, "speed_ratio": V / V_th,
        "peak_compression": d_m, "peak_strain": xi_m,
        "fwhm_beads": float((t_hi - t_lo) * V / a), "fwhm_theory_beads": FWHM_THEORY,
        "shape_error": float(np.max(np.abs(y - prof)[support])),
        "tail_max": float(max(0.0, np.max(y[window & ~support]))) if np.any(window & ~support) else 0.0,
        "n_above_half": int(len(above)),
        "ref_contact": int(ref),
        "profile_t": t[window] - tp[ref], "profile_sim": y[window], "profile_theory": prof[window],
    }


def _chain_deltas(u, chain, X):
    """Compressions of consecutive contacts of a straight chain from displacements ``(n_rec, n, d)``."""
    e = X[chain[1:]] - X[chain[:-1]]
    e /= np.linalg.norm(e, axis=1)[:, None]
    return np.einsum("tkd,kd->tk", u[:, :-1] - u[:, 1:], e)


def chain_pulse(n: int = 20, v0: float = 0.2, integrator: str = "verlet", dt: float | None = None,
                every: int = 4) -> dict:
    """Run ``chain_1d`` and compare the pulse at its middle contacts with the profile."""
    prob = build_problem("chain_1d", {"n": n, "v0": v0})
    sc = prob.scene
    chain = sc.group("chain")
    probe = ProbeSignals(chain, "u", every)
    simulate(sc, prob.t_end, integrator, dt, observers=[probe], energy_drift=False)
    rec = probe.result()
    d = _chain_deltas(rec["u"], chain, sc.X)
    lo, hi = n // 4, (3 * n) // 4
    b = chain[0]
    p = sc.props
    pos = sc.X[chain[:-1], 0] + p.R[chain[:-1]]
    out = compare_pulse(rec["t"], d[:, lo:hi], pos[lo:hi], 2.0 * p.R[b], p.E[b], p.nu[b], p.rho[b])
    out["contacts"] = [int(lo), int(hi - 1)]
    return out


def adjacent_pulse(intruder: str = "tc", integrator: str = "verlet", dt: float | None = None,
                   every: int = 4) -> dict:
    """Run ``single_intruder`` and compare the pulse scattered into the adjacent
    chain (row below the impacted one, after the intruder) with the profile at
    its own amplitude; also returns the transmitted pulse's comparison."""
    prob = build_problem("single_intruder", {"intruder": intruder})
    sc = prob.scene
    adj, tr = sc.group("adjacent"), sc.group("transmitted")
    probe = ProbeSignals(np.concatenate([adj, tr]), "u", every)
    simulate(sc, prob.t_end, integrator, dt, observers=[probe], energy_drift=False)
    rec = probe.result()
    p = sc.props
    out = {}
    for name, chain, sl in (("adjacent", adj, slice(0, len(adj))), ("transmitted", tr, slice(len(adj), None))):
        d = _chain_deltas(rec["u"][:, sl], chain, sc.X)
        # contacts 2..6 after the chain start: past the junction, before the far wall
        lo, hi = 2, min(7, d.shape[1] - 1)
        pos = sc.X[chain[:-1], 0] + p.R[chain[:-1]]
        b = chain[0]
        # the wall reflection comes back later; cut the record at the first arrival at the last bead
        out[name] = compare_pulse(rec["t"], d[:, lo:hi], pos[lo:hi], 2.0 * p.R[b], p.E[b], p.nu[b], p.rho[b])
        out[name]["contacts"] = [lo, hi - 1]
    return out
