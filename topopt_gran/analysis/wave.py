"""Solitary-wave speed in a chain against Nesterenko's formula (MODEL.md section 9)."""
from __future__ import annotations

import numpy as np

from ..observers import PeakContactForce, ProbeSignals
from ..problem import Analysis


def nesterenko_speed(E: float, nu: float, rho: float, R: float, F_peak: float) -> float:
    """``V = 0.6802 (2E / (a rho^{3/2} (1 - nu^2)))^{1/3} F_d^{1/6}``, ``a = 2R``."""
    a = 2.0 * R
    return 0.6802 * (2.0 * E / (a * rho**1.5 * (1.0 - nu**2))) ** (1.0 / 3.0) * F_peak ** (1.0 / 6.0)


def peak_time(t: np.ndarray, y: np.ndarray) -> float:
    """Time of the maximum of ``y``, refined by a parabola through the three top samples."""
    k = int(np.argmax(y))
    if 0 < k < len(y) - 1:
        y0, y1, y2 = y[k - 1], y[k], y[k + 1]
        den = y0 - 2.0 * y1 + y2
        if den != 0.0:
            return float(t[k] + 0.5 * (y0 - y2) / den * (t[1] - t[0]))
    return float(t[k])


class WaveSpeed(Analysis):
    """Speed of the leading pulse between beads ``first`` and ``last`` of a chain
    (peak times of their x-velocity), and Nesterenko's speed at the peak contact
    force measured between them."""

    def __init__(self, chain: str = "chain", first: int | None = None, last: int | None = None):
        self.chain, self.first, self.last = chain, first, last

    def _beads(self, problem):
        beads = problem.scene.group(self.chain)
        n = len(beads)
        i1 = n // 4 if self.first is None else self.first
        i2 = (3 * n) // 4 if self.last is None else self.last
        return beads, i1, i2

    def observers(self, problem):
        beads, _, _ = self._beads(problem)
        return [ProbeSignals(beads, "v"), PeakContactForce()]

    #: the keys :meth:`evaluate` returns (``sweep --plot`` is checked against them before the run)
    outputs = ("wave_speed", "nesterenko_speed", "peak_force", "wave_speed_beads", "wave_speed_reason")

    def evaluate(self, problem, run, observers):
        """The speeds, or ``None`` with ``wave_speed_reason`` where they cannot be measured."""
        probe, peak = observers[0].result(), observers[1].result()
        beads, i1, i2 = self._beads(problem)
        t, v = probe["t"], probe["v"][:, :, 0]
        F_peak = float(peak["contacts"].max()) if len(peak.get("contacts", [])) else 0.0
        reason = self._unmeasurable(beads, i1, i2, t, v, F_peak)
        if reason is not None:
            return {"wave_speed": None, "nesterenko_speed": None, "peak_force": F_peak,
                    "wave_speed_beads": [int(i1), int(i2)], "wave_speed_reason": reason}
        t1, t2 = peak_time(t, v[:, i1]), peak_time(t, v[:, i2])
        X = problem.scene.X
        dist = np.linalg.norm(X[beads[i2]] - X[beads[i1]])
        contacts = problem.scene.elements["contacts"].nodes
        inside = np.isin(contacts[:, 0], beads[i1:i2 + 1]) & np.isin(contacts[:, 1], beads[i1:i2 + 1])
        F_peak = float(peak["contacts"][inside].max())
        p = problem.scene.props
        b = beads[i1]
        return {
            "wave_speed": dist / (t2 - t1),
            "nesterenko_speed": nesterenko_speed(p.E[b], p.nu[b], p.rho[b], p.R[b], F_peak),
            "peak_force": F_peak,
            "wave_speed_beads": [int(i1), int(i2)],
        }

    def _unmeasurable(self, beads, i1, i2, t, v, F_peak) -> str | None:
        """Why no speed can be measured from this run, or None."""
        if not 0 <= i1 < i2 < len(beads):
            return (f"the chain {self.chain!r} has {len(beads)} bead(s): the speed needs two distinct beads "
                    f"(here {i1} and {i2}); use a longer chain")
        if F_peak <= 0.0 or not np.any(v[:, [i1, i2]] > 0.0):
            return "no pulse travelled along the chain (no contact was compressed); give the striker a speed"
        for i in (i1, i2):
            if np.argmax(v[:, i]) >= len(t) - 2:
                return (f"the pulse has not passed bead {i} of chain {self.chain!r} by t_end = {t[-1]:.3e} s; "
                        "increase t_end")
        t1, t2 = peak_time(t, v[:, i1]), peak_time(t, v[:, i2])
        if not t2 > t1:
            return f"the velocity peak at bead {i2} does not come after the one at bead {i1}"
        return None
