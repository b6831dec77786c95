"""Observers: what a run records. A run records only what is asked for.

Each observer (a subclass of :class:`Observer`) has ``start(system, n_steps,
dt)``, ``record(n, state)`` (called at step 0 and after every step) and
``result() -> dict`` of arrays/numbers. Compiled explicit runs hand over
blocks of steps (``integrators.base.Block``) to ``record_block(block)``,
which by default feeds the block's rows to ``record`` one by one; an observer
that can take a block whole overrides it. States are not to be kept without
a copy.
"""
from __future__ import annotations

import enum

import numpy as np

from topopt_gran.solve.recording import TotalEnergy


class Observer:
    """Base of the observers (see the module docstring)."""

    every = 1
    #: whether ``record_block`` reads ``Block.pe`` (the rows' potential energy): a run none of whose
    #: observers does lets its loops leave it out (``Block.energies``; its rows NaN)
    reads_energy = False

    def start(self, system, n_steps: int, dt: float) -> None:
        self.system, self.n_steps, self.dt = system, n_steps, dt

    def record(self, n: int, state) -> None:
        raise NotImplementedError

    def record_block(self, blk) -> None:
        """``record`` for every row of a block, in order."""
        for r in range(len(blk)):
            self.record(blk.n0 + r, blk.state(r))

    def result(self) -> dict:
        raise NotImplementedError

    def columns(self) -> np.ndarray | None:
        """The dofs whose columns ``record_block`` reads (after ``start``; through ``Block.at``),
        so that a compiled run may keep only those; None (the default): whole rows and states."""
        return None

    def record_bytes(self, system) -> int:
        """Bytes one record keeps (``topopt_gran.model.limits`` estimates a run's memory from
        it, times the records of a run); 0: nothing kept per step."""
        return 0

    def recordings(self) -> list | None:
        """What this observer's ``record_block`` evaluates, as ``topopt_gran.solve.recording.Recording``
        values a compiled loop can compute itself (after ``start``), handed back block by block to
        ``record_values``; None (the default): it reads states or columns."""
        return None

    def record_values(self, n0: int, t: np.ndarray, values: list, block: int | None = None) -> None:
        """``record_block`` for the steps ``n0, n0 + 1, ...`` at the times ``t``, from the values
        ``(B, m)`` of each of ``recordings()`` at those steps. ``block``: the rows of the blocks
        ``record_block`` would have got in their place (each ``block`` consecutive rows one, the
        last maybe shorter; None: one block), for sums that depend on the blocks (a p-norm's
        rescaling) to be the same bits."""
        raise NotImplementedError


class Recorder:
    """What the forward loop hands every step to for a backward sweep (``topopt_gran.adjoint.history``):
    ``record(n, state)`` and ``record_block(block, copy)``. ``block_buffers(rows, ndof)``, where a
    recorder has it, lends the buffers it keeps, so a compiled run writes its blocks straight into
    them; ``None``: the run writes to its own buffer and the recorder copies. ``states_every``:
    None if the recorder reads every state, else ``k``: it keeps only the states of the steps that
    are multiples of ``k`` (and needs the last), so a run whose observers read a few columns can
    step in column blocks and hand it just those states (``solve.simulate``)."""

    block_buffers = None
    states_every = None


class EnergyDrift(Observer):
    """Largest relative deviation of the total energy from its initial value.

    With velocity-dependent elements (dampers) the energy they took out is added back: the
    balance ``E(t) + W(t) = E(0)``, ``W`` the dissipated work (trapezoid rule over the steps of
    the power ``v . D(u, v)``), whose deviation is then the drift; ``W`` is reported too.
    """

    reads_energy = True  # the rows' potential energy (a row without one is computed here)

    def __init__(self, every: int = 1):
        self.every = every

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.E0 = None
        self.max_dev = 0.0
        self.dissipated, self._power = 0.0, None

    def record(self, n, state):
        E = self.system.total_energy(state.u, state.v)
        if self.system.velocity_dependent:
            P = self.system.damping_power(state.u, state.v)
            if self._power is not None:
                self.dissipated += 0.5 * self.dt * (self._power + P)
            self._power = P
            E += self.dissipated
        if self.E0 is None:
            self.E0 = E
        self.max_dev = max(self.max_dev, abs(E - self.E0))

    def record_block(self, blk):
        if self.system.velocity_dependent:  # a dissipated work to add, row by row
            super().record_block(blk)
            return
        pe = np.full(len(blk), np.nan) if blk.pe is None else blk.pe
        unknown = np.isnan(pe)  # rows the loop did not evaluate (or a block with no energies)
        if unknown.any():
            pe = pe.copy()
            pe[unknown] = self.system.potential_energies(blk.u[unknown])
        self._track(0.5 * (blk.v * blk.v) @ self.system.M + pe)

    def _track(self, E: np.ndarray) -> None:
        """The deviations of the energies ``E`` of consecutive steps (the first sets ``E0``)."""
        if self.E0 is None:
            self.E0 = float(E[0])
        self.max_dev = max(self.max_dev, float(np.abs(E - self.E0).max()))

    def recordings(self):
        """The total energy, computed in the compiled Verlet loop (``solve.recording``), unless a
        dissipated work is to be added (dampers: row by row, above)."""
        return None if self.system.velocity_dependent else [TotalEnergy()]

    def record_values(self, n0, t, values, block=None):
        self._track(values[0][:, 0])

    def result(self):
        out = {"energy_drift": self.max_dev / self.E0 if self.E0 else 0.0, "initial_energy": self.E0}
        if self.system.velocity_dependent:
            out["dissipated_energy"] = self.dissipated
        return out


class _Sampled(Observer):
    """Base for observers that store a value every ``every`` steps."""

    def __init__(self, every: int = 1):
        self.every = int(every)

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.t, self.rows = [], []

    def record(self, n, state):
        if n % self.every == 0:
            self.t.append(state.t)
            self.rows.append(self.sample(state))

    def record_block(self, blk):
        """``record`` of the block's sampled rows only (its steps that are multiples of ``every``):
        the others were each a Python call that did nothing."""
        for r in range((-blk.n0) % self.every, len(blk), self.every):
            self.record(blk.n0 + r, blk.state(r))

    def sample(self, state):
        raise NotImplementedError

    #: Python/numpy overhead of one stored row (list slot, array header), for the memory estimate.
    ROW_OVERHEAD = 128

    def record_bytes(self, system) -> int:
        """Bytes one record holds (``topopt_gran.model.limits`` estimates a run's memory from it)."""
        return self.ROW_OVERHEAD + 8 * self.values_per_record(system)

    def values_per_record(self, system) -> int:
        return 1


class StateField(enum.Enum):
    """A field of the state a probe records; the value is the ``State`` attribute and the key
    of the probe's result."""

    U = "u"  # displacement
    V = "v"  # velocity
    A = "a"  # acceleration


class ProbeSignals(_Sampled):
    """Displacement, velocity or acceleration of probe particles: ``(n_rec, n_probe, d)``;
    ``quantity`` a :class:`StateField` or its string ``"u"``, ``"v"``, ``"a"``."""

    def __init__(self, particles, quantity: StateField | str = StateField.A, every: int = 1):
        super().__init__(every)
        try:
            self.quantity = StateField(quantity)
        except ValueError:
            raise ValueError(f"probe quantity {quantity!r}: use 'u', 'v' or 'a'") from None
        self.particles = np.asarray(particles)

    def sample(self, state):
        return self.system.as_points(getattr(state, self.quantity.value))[self.particles].copy()

    def values_per_record(self, system):
        return self.particles.size * system.dim

    def result(self):
        return {"t": np.array(self.t), self.quantity.value: np.array(self.rows)}


class GroupEnergy(_Sampled):
    """Total energy carried by named particle groups over time: ``name -> (n_rec,)``."""

    def __init__(self, groups: dict, every: int = 1):
        super().__init__(every)
        self.groups = {k: np.asarray(v) for k, v in groups.items()}

    def sample(self, state):
        e = self.system.particle_energy(state.u, state.v)
        return [e[idx].sum() for idx in self.groups.values()]

    def values_per_record(self, system):
        return 4 * len(self.groups)  # numpy scalars in a list: ~32 bytes each

    def result(self):
        rows = np.array(self.rows).reshape(len(self.t), len(self.groups))
        return {"t": np.array(self.t), **{k: rows[:, i] for i, k in enumerate(self.groups)}}


class ElementEnergy(_Sampled):
    """Summed potential energy of element subsets, e.g. of each wall: ``label -> (n_rec,)``.

    ``subsets`` maps a label to ``(group name, element indices or None)``.
    """

    def __init__(self, subsets: dict, every: int = 1):
        super().__init__(every)
        self.subsets = subsets

    def sample(self, state):
        names = [bg.name for bg in self.system.groups]
        en = self.system.element_energies(state.u)
        out = []
        for gname, idx in self.subsets.values():
            e = en[names.index(gname)] if gname in names else np.zeros(0)
            out.append(e.sum() if idx is None else e[idx].sum())
        return out

    def values_per_record(self, system):
        return 4 * len(self.subsets)

    def result(self):
        rows = np.array(self.rows).reshape(len(self.t), len(self.subsets))
        return {"t": np.array(self.t), **{k: rows[:, i] for i, k in enumerate(self.subsets)}}


class PeakContactForce(Observer):
    """Largest force of every element over the run, per element group."""

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.peak = [np.zeros(len(bg.group)) for bg in system.groups]

    def record(self, n, state):
        for p, f in zip(self.peak, self.system.contact_forces(state.u, state.v)):
            np.maximum(p, f, out=p)

    def result(self):
        return {bg.name: p for bg, p in zip(self.system.groups, self.peak)}


class Snapshots(_Sampled):
    """Full-state frames every ``every`` steps (for VTK time series)."""

    def sample(self, state):
        s = self.system
        return (s.as_points(state.u).copy(), s.as_points(state.v).copy(),
                s.particle_energy(state.u, state.v), s.contact_forces(state.u, state.v))

    def values_per_record(self, system):
        return 2 * system.ndof + system.n + sum(len(bg.group) for bg in system.groups) + 64

    def result(self):
        return {
            "t": np.array(self.t),
            "u": np.array([r[0] for r in self.rows]),
            "v": np.array([r[1] for r in self.rows]),
            "energy": np.array([r[2] for r in self.rows]),
            "contact_force": [[r[3][g] for r in self.rows] for g in range(len(self.system.groups))],
        }
