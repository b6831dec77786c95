"""State shared by the integrators."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class State:
    """Flat ``(n d,)`` displacement, velocity and acceleration at time ``t``."""

    t: float
    u: np.ndarray
    v: np.ndarray
    a: np.ndarray


@dataclass
class Block:
    """Consecutive states ``n0 .. n0 + len - 1`` as the rows of ``(B, n d)`` arrays.

    What a compiled time loop hands the observers in one go. The arrays may be
    buffers the run reuses for its next block: an observer that keeps states
    copies them (as it would a ``State``). ``pe`` is the potential energy of
    each row, computed with the force (None if unknown).
    """

    n0: int
    t: np.ndarray
    u: np.ndarray
    v: np.ndarray
    a: np.ndarray
    pe: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    def state(self, r: int) -> State:
        return State(float(self.t[r]), self.u[r], self.v[r], self.a[r])

    def rows(self, start: int, stop: int) -> "Block":
        pe = None if self.pe is None else self.pe[start:stop]
        return Block(self.n0 + start, self.t[start:stop], self.u[start:stop], self.v[start:stop],
                     self.a[start:stop], pe)

    def copy(self) -> "Block":
        return Block(self.n0, self.t.copy(), self.u.copy(), self.v.copy(), self.a.copy(),
                     None if self.pe is None else self.pe.copy())

    @classmethod
    def of_states(cls, n0: int, states: list) -> "Block":
        return cls(n0, np.array([s.t for s in states]), np.array([s.u for s in states]),
                   np.array([s.v for s in states]), np.array([s.a for s in states]))


def acceleration(system, u: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
    """``a = -M^{-1} (S(u) + D(u, v))`` (zero on constrained dofs, since S is); ``D`` only for a
    system with velocity-dependent elements and a given ``v``."""
    return -system.internal_force(u, v) / system.M
