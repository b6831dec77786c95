"""What a precompressed chain problem reports: band edges, transmission spectrum, sound and solitary-wave speeds.

The linear-regime numbers come from :mod:`topopt_gran.analysis.linear` (the tangent and lumped
mass of the precompressed scene, along x); the closed forms they are compared with take the
contact stiffness ``k`` read off that tangent (``-K_ij`` of an interior contact) and the beads'
masses, so they check the eigen-solver, the Bloch matrix and the frequency sweep, not the Hertz
law (the tests check ``k`` against ``3/2 A^(2/3) F0^(1/3)``). The solitary wave is measured in the
transient (:class:`PrecompressedWaveSpeed`) and compared with Nesterenko's speed with
precompression (:func:`nesterenko_precompressed_speed`). docs/precompression.md, "Linear regime".
"""
from __future__ import annotations

import math

import numpy as np

from topopt_gran.analysis.linear import (bloch_dispersion, cell_period, diatomic_band_edges, eigenfrequencies,
                                         linearise, long_wave_speed, transmission)
from topopt_gran.analysis.wave import WaveSpeed
from topopt_gran.errors import InputError
from topopt_gran.model.problem import Analysis

#: A mode with more than this fraction of its kinetic energy (M-weighted) in the chain's first and
#: last :data:`EDGE_FRACTION` of beads is an edge (surface) mode, not a bulk one.
EDGE_ENERGY = 0.5
EDGE_FRACTION = 0.1
#: The finite chain's gap must be this many times wider than its next widest mode spacing.
GAP_RESOLVED = 3.0
#: Bloch wavenumbers sampled per branch for the dispersion curve.
N_Q = 101


def nesterenko_precompressed_speed(E: float, nu: float, rho: float, R: float, F0: float, F_m: float) -> float:
    """Nesterenko's solitary-wave speed in a chain precompressed by ``F0``, peak contact force ``F_m``
    (Daraio et al., PRE 73, 026610 (2006), eq. 4, with the static force inside the prefactor):

        V_s = C (4 E^2 F0 / (a^2 rho^3 (1 - nu^2)^2))^(1/6) h(f_r),  f_r = F_m / F0,  a = 2R,
        h = sqrt((4/15) (3 + 2 f_r^(5/3) - 5 f_r^(2/3))) / (f_r^(2/3) - 1)
          = (2 / (x + 1)) sqrt((2 x^3 + 4 x^2 + 6 x + 3) / 15),  x = f_r^(1/3)

    (the second form, ``3 + 2x^5 - 5x^2 = (x - 1)^2 (2x^3 + 4x^2 + 6x + 3)``, has no cancellation
    as ``f_r -> 1``). ``C = sqrt(9/pi) 3^(-1/3) 4^(-1/6) = 0.931455`` (0.9314 in the paper) makes
    ``f_r -> 1`` the sound speed ``c0 = 2R sqrt(k/m)`` exactly and ``f_r -> inf`` the uncompressed
    ``0.6802 (2E / (a rho^(3/2) (1 - nu^2)))^(1/3) F_m^(1/6)`` (MODEL.md section 9)."""
    if not (math.isfinite(F0) and math.isfinite(F_m) and F0 > 0.0 and F_m > F0):
        raise InputError(f"F0={F0!r}, F_m={F_m!r}: Nesterenko's speed with precompression needs 0 < F0 < F_m "
                         "(a pulse on top of a static force)")
    a = 2.0 * R
    c = math.sqrt(9.0 / math.pi) * 3.0 ** (-1.0 / 3.0) * 4.0 ** (-1.0 / 6.0)
    base = c * (4.0 * E**2 * F0 / (a**2 * rho**3 * (1.0 - nu**2) ** 2)) ** (1.0 / 6.0)
    x = (F_m / F0) ** (1.0 / 3.0)
    return base * 2.0 / (x + 1.0) * math.sqrt((2.0 * x**3 + 4.0 * x**2 + 6.0 * x + 3.0) / 15.0)


def chain_model(problem, chain: str = "chain"):
    """The linear model (along x) of a problem's precompressed chain and the chain's bead indices."""
    return linearise(problem.scene, dofs="x"), problem.scene.group(chain)


def contact_stiffness(model, i: int, j: int) -> float:
    """``k`` of the contact between beads ``i`` and ``j``: ``-K_ij`` of the tangent (x dofs)."""
    return float(-model.K[model.index(i), model.index(j)])


class SoundSpeed(Analysis):
    """The long-wavelength sound speed ``c0`` of a monatomic precompressed chain: ``w / q`` of its
    Bloch dispersion as ``q -> 0``, a cell one bead at the chain's middle."""

    outputs = ("sound_speed", "contact_stiffness")

    def __init__(self, chain: str = "chain"):
        self.chain = chain

    def evaluate(self, problem, run, observers):
        model, beads = chain_model(problem, self.chain)
        mid = int(beads[len(beads) // 2])
        return {"sound_speed": long_wave_speed(model, [mid], 1), "contact_stiffness": contact_stiffness(model, mid,
                                                                                                       mid + 1)}


class PrecompressedWaveSpeed(WaveSpeed):
    """:class:`WaveSpeed` in a chain precompressed by ``F0``: also the force ratio ``f_r = F_m / F0``
    and Nesterenko's speed with precompression at it."""

    outputs = WaveSpeed.outputs + ("static_force", "force_ratio", "nesterenko_precompressed_speed",
                                   "speed_ratio")

    def __init__(self, F0: float, chain: str = "chain", first: int | None = None, last: int | None = None):
        super().__init__(chain, first, last)
        self.F0 = float(F0)

    def evaluate(self, problem, run, observers):
        out = super().evaluate(problem, run, observers)
        out["static_force"] = self.F0
        F_m = out["peak_force"]
        if out["wave_speed"] is None or not F_m > self.F0:
            return {**out, "force_ratio": None, "nesterenko_precompressed_speed": None, "speed_ratio": None}
        b = int(problem.scene.group(self.chain)[0])
        p = problem.scene.props
        V_s = nesterenko_precompressed_speed(float(p.E[b]), float(p.nu[b]), float(p.rho[b]), float(p.R[b]), self.F0,
                                             F_m)
        return {**out, "force_ratio": F_m / self.F0, "nesterenko_precompressed_speed": V_s,
                "speed_ratio": out["wave_speed"] / V_s}


# --- the diatomic chain ------------------------------------------------------------------------------
def edge_modes(model, modes, beads: np.ndarray) -> np.ndarray:
    """Which modes are edge modes: most of their ``M phi^2`` in the chain's end beads."""
    n_end = max(1, int(EDGE_FRACTION * len(beads)))
    ends = np.concatenate([beads[:n_end], beads[-n_end:]])
    at_end = np.isin(model.dofs // model.scene.dim, ends)
    weight = model.M[:, None] * modes.shapes**2
    return weight[at_end].sum(axis=0) > EDGE_ENERGY * weight.sum(axis=0)


def measured_band_edges(model, modes, beads: np.ndarray) -> dict:
    """Band edges of a finite diatomic chain from its eigenfrequencies: the widest gap between
    consecutive bulk (not edge) modes, and the highest bulk mode. The edges are None, with a
    ``reason``, where that gap is not :data:`GAP_RESOLVED` times wider than the next widest
    spacing: a gap narrower than the mode spacing (a short chain, a mass ratio near 1)."""
    edge = edge_modes(model, modes, beads)
    bulk = modes.omega[~edge]
    out = {"edge_modes": modes.omega[edge].tolist()}
    if len(bulk) < 4:
        raise InputError(f"the chain has {len(bulk)} bulk modes: too few for band edges; use a longer chain")
    spacing = np.diff(bulk)
    k = int(np.argmax(spacing))
    second = float(np.max(np.delete(spacing, k)))
    if spacing[k] < GAP_RESOLVED * second:
        hz = TWO_PI
        reason = (f"the finite chain resolves no gap: its widest mode spacing ({spacing[k] / hz:.4g} Hz) is not "
                  f"{GAP_RESOLVED:g} times the next ({second / hz:.4g} Hz); use more cells or a larger mass ratio")
        return {**out, "acoustic_top": None, "optical_bottom": None, "optical_top": None, "reason": reason}
    return {**out, "acoustic_top": float(bulk[k]), "optical_bottom": float(bulk[k + 1]),
            "optical_top": float(bulk[-1])}


class BandEdges(Analysis):
    """Band edges of a precompressed diatomic chain (beads alternating light, heavy), three ways:
    the finite chain's eigenfrequencies (bulk modes), the Bloch dispersion of an interior two-bead
    cell (at ``q = pi / L``), and the closed forms at ``k`` and the two masses. Frequencies in Hz;
    ``*_error``: the largest relative difference from the closed forms."""

    outputs = ("acoustic_top_hz", "optical_bottom_hz", "optical_top_hz", "gap_hz", "finite_chain_error",
               "bloch_error", "band_edges", "dispersion")

    def __init__(self, chain: str = "chain"):
        self.chain = chain

    def evaluate(self, problem, run, observers):
        model, beads = chain_model(problem, self.chain)
        cell = _interior_cell(beads)
        L = cell_period(model, cell, 2)
        k = contact_stiffness(model, cell[0], cell[1])
        masses = [float(model.M[model.index(cell[0])]), float(model.M[model.index(cell[1])])]
        closed = _hz(diatomic_band_edges(k, *masses))
        finite = measured_band_edges(model, eigenfrequencies(model, n=model.size), beads)
        edge_modes = [w / TWO_PI for w in finite.pop("edge_modes")]
        reason = finite.pop("reason", None)
        finite = _hz(finite)
        w = bloch_dispersion(model, cell, 2, [math.pi / L, 0.0])
        bloch = _hz({"acoustic_top": w[0, 0], "optical_bottom": w[0, 1], "optical_top": w[1, 1]})
        q = np.linspace(0.0, math.pi / L, N_Q)
        return {
            **{f"{key}_hz": value for key, value in closed.items()},
            "gap_hz": closed["optical_bottom"] - closed["acoustic_top"],
            "finite_chain_error": _largest_error(finite, closed), "bloch_error": _largest_error(bloch, closed),
            "band_edges": {"closed_form": closed, "finite_chain": finite, "bloch": bloch,
                           "edge_modes_hz": edge_modes, "k": k, "cell_length": L, "masses": masses,
                           **({"finite_chain_reason": reason} if reason else {})},
            "dispersion": {"q": q.tolist(), "hz": (bloch_dispersion(model, cell, 2, q) / TWO_PI).tolist()},
        }


TWO_PI = 2.0 * math.pi


def _hz(edges: dict) -> dict:
    return {key: None if w is None else float(w) / TWO_PI for key, w in edges.items()}


def _largest_error(found: dict, closed: dict) -> float | None:
    if any(found[key] is None for key in closed):
        return None
    return max(abs(found[key] / closed[key] - 1.0) for key in closed)


def _interior_cell(beads: np.ndarray) -> list[int]:
    """A light-heavy pair at the chain's middle (beads alternate, the first is light)."""
    if len(beads) < 6:
        raise InputError(f"the chain has {len(beads)} beads: the Bloch cell needs at least three cells (6 beads)")
    j = 2 * (len(beads) // 4)
    return [int(beads[j]), int(beads[j + 1])]


class TransmissionSpectrum(Analysis):
    """``|U_last / U_first|`` of the chain driven harmonically along x at its first bead (steady
    state of ``(K - w^2 M + i w beta K) U = F``), at ``n_freq`` frequencies from 0 to ``span`` times the
    optical top; ``beta = 2 zeta / w_top`` (damping ratio ``zeta`` at the optical top)."""

    outputs = ("transmission_pass", "transmission_gap", "transmission_contrast", "transmission")

    def __init__(self, chain: str = "chain", n_freq: int = 400, span: float = 1.25, zeta: float = 1e-3):
        self.chain, self.n_freq, self.span, self.zeta = chain, n_freq, span, zeta

    def evaluate(self, problem, run, observers):
        model, beads = chain_model(problem, self.chain)
        cell = _interior_cell(beads)
        m = model.scene.props.mass
        edges = diatomic_band_edges(contact_stiffness(model, cell[0], cell[1]), float(m[cell[0]]), float(m[cell[1]]))
        top = edges["optical_top"]
        w = np.linspace(top * self.span / self.n_freq, top * self.span, self.n_freq)
        T = transmission(model, model.index(int(beads[0])), model.index(int(beads[-1])), w,
                         beta=2.0 * self.zeta / top)
        pass_T, gap_T = _pass_and_gap(w, T, edges["acoustic_top"], edges["optical_bottom"])
        contrast = pass_T / gap_T if pass_T and gap_T else None
        return {"transmission_pass": pass_T, "transmission_gap": gap_T, "transmission_contrast": contrast,
                "transmission": {"hz": (w / TWO_PI).tolist(), "ratio": T.tolist(), "zeta": self.zeta}}


def _pass_and_gap(w: np.ndarray, T: np.ndarray, top: float, bottom: float):
    """The median transmission below the acoustic ``top`` and the largest in the middle half of the
    gap up to the optical ``bottom`` (near the gap's edges the decay length diverges); None where
    no frequency falls there (no gap at a mass ratio of 1)."""
    passband = w < top
    mid_gap = np.abs(w - 0.5 * (top + bottom)) <= 0.25 * (bottom - top)
    mid_gap &= bottom > top
    pass_T = float(np.median(T[passband])) if passband.any() else None
    gap_T = float(np.max(T[mid_gap])) if mid_gap.any() else None
    return pass_T, gap_T
