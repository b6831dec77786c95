"""Energy partition: the fraction of the input energy each named chain carries away.

Definition (docs/physics.md): each chain's energy is the sum of the particle
total energies ``e_j`` (MODEL.md section 4) of its particles, evaluated at
the *measurement time* ``t_m``: the first time the energy stored in the wall
contacts exceeds ``wall_threshold`` (default 1e-3) of the input energy, i.e.
just before reflections from the walls return. Fractions are relative to the
input energy (the striker's initial kinetic energy). What is in no chain at
``t_m`` (the intruder region, leakage, the walls) is reported as ``other``, so
that the fractions plus ``other`` equal the total energy over the input
(1 up to the run's energy drift).
"""
from __future__ import annotations

import numpy as np

from ..observers import ElementEnergy, GroupEnergy
from ..problem import Analysis


class EnergyPartition(Analysis):
    def __init__(self, chains: tuple[str, ...], wall_threshold: float = 1e-3, every: int = 1):
        self.chains, self.wall_threshold, self.every = tuple(chains), wall_threshold, every

    def observers(self, problem):
        groups = {c: problem.scene.group(c) for c in self.chains}
        groups["_all"] = np.arange(problem.scene.n)
        return [GroupEnergy(groups, self.every), ElementEnergy({"walls": ("walls", None)}, self.every)]

    def evaluate(self, problem, run, observers):
        ge, we = observers[0].result(), observers[1].result()
        E_in = problem.scene.input_energy()
        hit = np.flatnonzero(we["walls"] > self.wall_threshold * E_in)
        k = int(hit[0]) if len(hit) else len(ge["t"]) - 1
        fractions = {c: float(ge[c][k] / E_in) for c in self.chains}
        total = float(ge["_all"][k] / E_in)
        return {
            "partition": fractions,
            "partition_other": total - sum(fractions.values()),
            "partition_time": float(ge["t"][k]),
            "partition_walls_reached": bool(len(hit)),
        }
