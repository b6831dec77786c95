"""Responses recorded inside the compiled Verlet loop (issue 18, item 2).

A response whose values are, per item, a kinetic energy plus shares of element energies
(``ParticleEnergy``, and the p-norms and averages over it) describes them by a
:class:`Recording`; the energy drift, the system's total energy, by a :class:`TotalEnergy`. When every observer of a run does, the run computes the values in the loop
itself, right after each force pass (``explicit.verlet_values``), instead of writing columns of
the states for the observers to evaluate block by block: no column stores, and one compiled call
per block instead of a few dozen small ones. The element energies come from the element types'
own ``CompiledKernels.energy`` on the subsets of elements the items touch (the assembly knows no
physics); the sums are ``ParticleEnergy.values_block``'s, in its order, so the values are the
same bits (tests/test_recording.py). A run that cannot (another integrator, threads, an element
type with no energy kernel, an observer without a recording) reads columns as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topopt_gran.solve.compiled import CompiledSystem, RecordingKernels


@dataclass(frozen=True)
class Recording:
    """One quantity's values ``(m,)`` at a state: item ``j``'s kinetic energy ``(m_j / 2) |v_j|^2``
    (its velocities the dofs ``dofs[j d : (j + 1) d]``), plus, for every element subset ``i``,
    ``shares[i] * energy_e`` of each pair ``(e, j)`` of ``pairs[i]`` (element ``e`` of the subset,
    item ``j``), in that order. ``subsets[i]``: the subset's ``CompiledKernels`` (with ``energy``).
    ``particles``: every particle whose state the values read (the items and their elements' nodes),
    which a chunked loop holds back until the values are taken (``explicit_chunked``); None if not
    said (the loop then does not step in chunks)."""

    dofs: np.ndarray
    mass: np.ndarray
    subsets: tuple
    pairs: tuple
    shares: tuple
    particles: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.mass)


@dataclass(frozen=True)
class TotalEnergy:
    """One value: the system's total energy at the step's end, the kinetic energy of every dof
    plus the potential energy the force pass returns (``EnergyDrift``'s; summed in another order
    than numpy's ``(v v) @ M``, so equal to it to round-off)."""

    def __len__(self) -> int:
        return 1


class RecordingPlan:
    """The recordings of a run's observers laid end to end (the total energies after the items):
    what ``verlet_values`` takes (``loop_data``), and how to hand each observer its values (``split``)."""

    def __init__(self, system, per_observer: list):
        self.per_observer = per_observer  # per observer: its list of Recording / TotalEnergy
        everything = [rec for recs in per_observer for rec in recs]
        recordings = [rec for rec in everything if isinstance(rec, Recording)]
        subsets = [k for rec in recordings for k in rec.subsets]
        sizes = [len(k.data[0]) for k in subsets]  # elements of each subset (its connectivity's rows)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        item0 = np.concatenate([[0], np.cumsum([len(rec) for rec in recordings])]).astype(np.int64)
        elements, items, shares, s = [], [], [], 0
        for r, rec in enumerate(recordings):
            for pairs, share in zip(rec.pairs, rec.shares):
                elements.append(offsets[s] + pairs[:, 0])
                items.append(item0[r] + pairs[:, 1])
                shares.append(np.full(len(pairs), share))
                s += 1
        # the columns of S: the recordings' items end to end, then one per total energy
        n_items, totals, self._columns, r = int(item0[-1]), [], [], 0
        for rec in everything:
            if isinstance(rec, Recording):
                self._columns.append((item0[r], item0[r + 1]))
                r += 1
            else:
                totals.append(n_items + len(totals))
                self._columns.append((totals[-1], totals[-1] + 1))
        self.n_items = n_items + len(totals)
        self.has_totals = bool(totals)
        #: the particles whose states the recordings read (``Recording.particles``), None if one does not say
        self.reads = (None if any(rec.particles is None for rec in recordings) or not recordings else
                      np.unique(np.concatenate([rec.particles for rec in recordings])).astype(np.int64))
        self._kernels = RecordingKernels(system.compiled.kernels.force, tuple(k.energy for k in subsets))
        cat = (lambda xs, dtype: np.ascontiguousarray(np.concatenate(xs), dtype=dtype) if xs
               else np.empty(0, dtype=dtype))
        self.loop_data = (cat([rec.dofs for rec in recordings], np.int64), cat([rec.mass for rec in recordings], float),
                          tuple(k.data for k in subsets), offsets, np.empty(int(offsets[-1])),
                          cat(elements, np.int64), cat(items, np.int64), cat(shares, float),
                          np.array(totals, dtype=np.int64))

    @property
    def energy_kernels(self) -> tuple:
        """The subsets' energy kernels, in ``loop_data``'s order (``energies``)."""
        return self._kernels.energy

    def compiled(self, system) -> CompiledSystem:
        """What the values loop is generated for: the system's force and the subsets' energies."""
        return CompiledSystem(self._kernels, system.compiled.datas)

    def split(self, S: np.ndarray):
        """``(observer index, [values of each of its recordings])`` from a block of rows ``S``."""
        r = 0
        for o, recs in enumerate(self.per_observer):
            parts = []
            for _ in recs:
                lo, hi = self._columns[r]
                parts.append(S[:, lo:hi])
                r += 1
            yield o, parts


def block_rows(n_items: int) -> int:
    """Steps per compiled call of a recording run: its values ``S`` up to ~1 MB, at most 4096 rows.
    Longer than the column blocks' 256 (``simulate`` rounds it to a multiple of those, which the
    observers still get one by one): a row is a few values, and each call pays numba's unboxing
    of the arrays it takes (~0.1 ms for the 20 x 20 `dispersion` run's; benchmarks/recording_cost.py)."""
    return max(1, min(4096, 2**17 // max(n_items, 1)))


def plan(system, observers) -> RecordingPlan | None:
    """The run's recording plan, if every observer (started) offers recordings; else None."""
    if not observers or system.compiled is None:
        return None
    per_observer = [o.recordings() for o in observers]
    if any(recs is None or not recs for recs in per_observer):
        return None
    return RecordingPlan(system, per_observer)
