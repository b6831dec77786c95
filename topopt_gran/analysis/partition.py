"""Energy partition: the fraction of the input energy each named chain carries away.

Definition (docs/physics.md, "Energy partition"). Each chain's energy is the
sum of the particle total energies ``e_j`` (MODEL.md section 4) of its
particles: kinetic energy, half of each particle-particle contact potential
and the whole of each wall-contact potential. It is evaluated at the
*measurement time* ``t_m``: the first time the energy stored in the wall
contacts (all walls, or the walls named in ``trigger_walls``) exceeds
``wall_threshold`` (default 1e-3) of the input energy, i.e. when the leading
(transmitted) pulse reaches the far wall, before any reflection can return.

Why a snapshot is enough: in a square packing the rows and columns touch each
other only through intruders (diagonal neighbours are ``2 sqrt(2) R`` apart),
so once a pulse has left the beads touching an intruder its chain exchanges
no energy with the rest until something comes back to the intruder; and a
wall contact's potential is counted in its particle's energy, so a pulse
bouncing off a wall keeps its chain's energy. ``partition_settled`` reports
the largest change of any chain's fraction over the interval
``[(1 - settle) t_m, t_m]`` (default ``settle = 0.1``): small means the
snapshot is a plateau, not a moment inside an exchange.

Outputs (fractions of the input energy, the striker's initial kinetic energy):
``partition`` (chain -> fraction, plus ``other``: all energy in no chain at
``t_m`` -- intruders, junction beads, beads outside the named chains; so that
the entries of ``partition`` add up to the total energy over the input, 1 up
to the run's energy drift), ``partition_balance`` (|sum - 1|),
``partition_deflected`` (``1 - transmitted - reflected``, the energy sent out
of the impacted row; when the scene has both chains), ``partition_time``,
``partition_walls_reached`` and ``partition_settled``; and for the groups in
``track`` (default: ``intruder`` / ``intruders`` if the scene has them),
``partition_tracked[name]`` = the group's peak energy, and the mean and
minimum of its energy over ``[t_m, t_end]`` (long after the transmitted pulse
left): an intruder that localises energy keeps a late energy comparable
with its peak. Energies are sampled
every ``sample_dt`` (default 0.5 us, whatever the integrator's step).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.model.problem import Analysis
from topopt_gran.solve.observers import ElementEnergy, GroupEnergy


def timed(cls):
    """A sampled observer class whose period is given in seconds (``sample_dt``)
    rather than steps: ``every = max(1, round(sample_dt / dt))``, fixed at ``start``,
    so that records are equally fine for Verlet (dt 5e-8) and Newmark (dt 1e-6)."""

    class Timed(cls):
        def __init__(self, *args, sample_dt: float = 5e-7, **kw):
            super().__init__(*args, **kw)
            self.sample_dt = float(sample_dt)

        def start(self, system, n_steps, dt):
            self.every = max(1, int(round(self.sample_dt / dt)))
            super().start(system, n_steps, dt)

    Timed.__name__ = Timed.__qualname__ = "Timed" + cls.__name__
    return Timed


TimedGroupEnergy, TimedElementEnergy = timed(GroupEnergy), timed(ElementEnergy)


class EnergyPartition(Analysis):
    outputs = ("partition", "partition_other", "partition_balance", "partition_time", "partition_settled",
               "partition_deflected", "partition_walls_reached", "partition_tracked")

    def __init__(self, chains: tuple[str, ...], wall_threshold: float = 1e-3, sample_dt: float = 5e-7,
                 trigger_walls: tuple[str, ...] | None = None, settle: float = 0.1,
                 track: tuple[str, ...] | None = None):
        self.chains, self.wall_threshold, self.sample_dt = tuple(chains), wall_threshold, float(sample_dt)
        self.trigger_walls = None if trigger_walls is None else tuple(trigger_walls)
        self.settle = float(settle)
        self.track = track

    def _tracked(self, scene):
        if self.track is not None:
            return tuple(self.track)
        return tuple(g for g in ("intruder", "intruders") if g in scene.groups)

    def _wall_subsets(self, scene):
        if "walls" not in scene.elements:
            return {}
        if self.trigger_walls is None:
            return {"walls": ("walls", None)}
        tags = scene.elements["walls"].tags
        idx = np.concatenate([np.asarray(tags[w], dtype=np.int64) for w in self.trigger_walls if w in tags]
                             or [np.zeros(0, dtype=np.int64)])
        return {"walls": ("walls", idx)}

    def observers(self, problem):
        groups = {c: problem.scene.group(c) for c in self.chains + self._tracked(problem.scene)}
        groups["_all"] = np.arange(problem.scene.n)
        obs = [TimedGroupEnergy(groups, sample_dt=self.sample_dt)]
        subsets = self._wall_subsets(problem.scene)
        if subsets:
            obs.append(TimedElementEnergy(subsets, sample_dt=self.sample_dt))
        return obs

    def evaluate(self, problem, run, observers):
        ge = observers[0].result()
        E_in = problem.scene.input_energy()
        t = ge["t"]
        hit = np.zeros(0, dtype=np.int64)
        if len(observers) > 1:
            we = observers[1].result()
            hit = np.flatnonzero(we["walls"] > self.wall_threshold * E_in)
        k = int(hit[0]) if len(hit) else len(t) - 1
        out = partition_at(ge, k, self.chains, E_in, self.settle)
        out["partition_walls_reached"] = bool(len(hit))
        tracked = {}
        for g in self._tracked(problem.scene):
            late = ge[g][k:] / E_in
            tracked[g] = {"peak": float(ge[g].max() / E_in), "late_mean": float(late.mean()),
                          "late_min": float(late.min())}
        if tracked:
            out["partition_tracked"] = tracked
        return out


def partition_at(ge: dict, k: int, chains, E_in: float, settle: float = 0.1) -> dict:
    """The partition outputs from GroupEnergy records ``ge`` at record index ``k``."""
    t = ge["t"]
    fractions = {c: float(ge[c][k] / E_in) for c in chains}
    total = float(ge["_all"][k] / E_in)
    other = total - sum(fractions.values())
    k0 = int(np.searchsorted(t, (1.0 - settle) * t[k]))
    settled = max((float(np.ptp(ge[c][k0:k + 1]) / E_in) for c in chains), default=0.0)
    out = {
        "partition": {**fractions, "other": other},
        "partition_other": other,
        "partition_balance": abs(total - 1.0),
        "partition_time": float(t[k]),
        "partition_settled": settled,
    }
    if "transmitted" in fractions and "reflected" in fractions:
        out["partition_deflected"] = 1.0 - fractions["transmitted"] - fractions["reflected"]
    return out
