"""Solitary-wave speed in a chain against Nesterenko's formula (MODEL.md section 9)."""
from __future__ import annotations

import numpy as np

from topopt_gran.model.problem import Analysis
from topopt_gran.solve.observers import PeakContactForce, ProbeSignals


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


def leading_pulse(y: np.ndarray, threshold: float) -> tuple[int, int] | None:
    """``(first, stop)``: the samples of the first excursion of ``y`` above ``threshold`` (``y`` rises
    above it at ``first`` and is below it again at ``stop``), or None if it has not ended by the last
    sample (or never began)."""
    above = np.flatnonzero(y > threshold)
    if len(above) == 0:
        return None
    first = int(above[0])
    below = np.flatnonzero(y[first:] <= threshold)
    if len(below) == 0:
        return None
    return first, first + int(below[0])


class WaveSpeed(Analysis):
    """Speed of the leading pulse between beads ``first`` and ``last`` of a chain
    (peak times of their x-velocity), and Nesterenko's speed at the peak contact
    force measured between them.

    The leading pulse at a bead is its velocity's first excursion above
    :attr:`THRESHOLD` of the pulse's peak velocity at bead ``first``; its peak time is
    refined by a parabola. A pulse that has not risen and fallen again by ``t_end``
    is not measured: the speed is then ``None`` with the reason and the ``t_end``
    it would need (estimated at Nesterenko's speed). Later peaks (reflections, the
    beads' rebound) are never taken for the leading pulse.
    """

    #: fraction of the leading pulse's peak velocity at bead ``first`` that marks its passage
    THRESHOLD = 0.3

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
        X = problem.scene.X
        p = problem.scene.props
        b = beads[min(max(i1, 0), len(beads) - 1)]
        v_nest = nesterenko_speed(p.E[b], p.nu[b], p.rho[b], p.R[b], F_peak) if F_peak > 0 else 0.0
        dist = float(np.linalg.norm(X[beads[i2]] - X[beads[i1]])) if 0 <= i1 < i2 < len(beads) else 0.0
        reason = self._unmeasurable(beads, i1, i2, t, v, F_peak, dist / v_nest if v_nest > 0 else None)
        if reason is not None:
            return {"wave_speed": None, "nesterenko_speed": None, "peak_force": F_peak,
                    "wave_speed_beads": [int(i1), int(i2)], "wave_speed_reason": reason}
        t1, t2 = self._pulse_times(t, v, i1, i2)
        contacts = problem.scene.elements["contacts"].nodes
        inside = np.isin(contacts[:, 0], beads[i1:i2 + 1]) & np.isin(contacts[:, 1], beads[i1:i2 + 1])
        F_peak = float(peak["contacts"][inside].max())
        return {
            "wave_speed": dist / (t2 - t1),
            "nesterenko_speed": nesterenko_speed(p.E[b], p.nu[b], p.rho[b], p.R[b], F_peak),
            "peak_force": F_peak,
            "wave_speed_beads": [int(i1), int(i2)],
        }

    def _threshold(self, v, i1) -> float:
        return self.THRESHOLD * float(v[:, i1].max())

    def _pulse_times(self, t, v, i1, i2) -> tuple[float, float]:
        """Peak times of the leading pulse at beads ``i1`` and ``i2`` (both checked to have passed)."""
        thr = self._threshold(v, i1)
        out = []
        for i in (i1, i2):
            first, stop = leading_pulse(v[:, i], thr)
            k = first + int(np.argmax(v[first:stop, i]))
            lo = max(k - 1, 0)
            out.append(peak_time(t[lo:k + 2], v[lo:k + 2, i]) if k > 0 else float(t[k]))
        return out[0], out[1]

    def _unmeasurable(self, beads, i1, i2, t, v, F_peak, travel_time: float | None = None) -> str | None:
        """Why no speed can be measured from this run, or None. ``travel_time``: the pulse's
        expected time from bead ``i1`` to ``i2`` (for the hint on ``t_end``)."""
        if not 0 <= i1 < i2 < len(beads):
            return (f"the chain {self.chain!r} has {len(beads)} bead(s): the speed needs two distinct beads "
                    f"(here {i1} and {i2}); use a longer chain")
        if F_peak <= 0.0 or not np.any(v[:, [i1, i2]] > 0.0):
            return "no pulse travelled along the chain (no contact was compressed); give the striker a speed"
        thr = self._threshold(v, i1)
        for i in (i1, i2):
            if thr <= 0.0 or leading_pulse(v[:, i], thr) is None:
                hint = "increase t_end"
                if i == i2 and travel_time is not None and leading_pulse(v[:, i1], thr) is not None:
                    t1 = self._pulse_times(t, v, i1, i1)[0]
                    hint += f" (the pulse needs about {1.5 * travel_time + t1:.2g} s at Nesterenko's speed)"
                return (f"the pulse has not passed bead {i} of chain {self.chain!r} by t_end = {t[-1]:.3e} s; "
                        f"{hint}")
        t1, t2 = self._pulse_times(t, v, i1, i2)
        if not t2 > t1:
            return f"the velocity peak at bead {i2} does not come after the one at bead {i1}"
        return None
