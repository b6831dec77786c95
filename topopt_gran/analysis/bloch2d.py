"""Bloch dispersion of 2-D periodic cells: ``w(q)`` of a precompressed square or hexagonal lattice.

A periodic cell is its lattice vectors ``a1, a2``, the mass of each of its dofs and the stiffness
blocks ``B_R`` coupling the cell's dofs to those of the cell translated by ``R = n1 a1 + n2 a2``.
The Bloch condition ``u_{cell + R} = e^{i q.R} u_cell`` turns ``M u'' + K u = 0`` into
``D(q) phi = w^2 M phi``, ``D(q) = sum_R B_R e^{i q.R}`` (Hermitian: ``B_{-R} = B_R^T``).

Two ways to build a cell (docs/precompression.md, "Linear regime"):

- :func:`cell_from_model`: the blocks are read from the linearised ``K`` of a precompressed finite
  packing (:func:`topopt_gran.analysis.linear.linearise`): the rows of an interior cell, each coupled
  particle matched to its image in the cell by position. The stiffness is the element tangent at
  equilibrium, so no physics is repeated here;
- :func:`spring_cell`: central springs ``k n n^T`` between particles (``n`` the contact normal from
  the positions), e.g. :func:`square_lattice_cell` and :func:`hex_lattice_cell` with a given ``k``.

:func:`dispersion` returns ``w`` along wavevectors; :func:`lattice_path` samples the path through
the zone's corners (:func:`square_corners` Gamma-X-M-Gamma, :func:`hex_corners` Gamma-M-K-Gamma).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.model.validation import index_array

#: A position mismatch (fraction of the shortest lattice vector) above which no image matches.
MATCH_TOL = 1e-6
#: ``D(q)`` differing from its conjugate transpose by more than this fraction is not periodic.
HERMITIAN_TOL = 1e-9


@dataclass
class PeriodicCell:
    """A 2-D periodic cell: ``lattice`` rows ``a1, a2`` (m), ``mass`` per dof (kg) and ``blocks``
    ``{(n1, n2): B}`` (N/m, ``(m, m)``) coupling the cell to its translate by ``n1 a1 + n2 a2``."""

    lattice: np.ndarray
    mass: np.ndarray
    blocks: dict

    @property
    def size(self) -> int:
        return len(self.mass)


def dynamical_matrix(cell: PeriodicCell, q) -> np.ndarray:
    """``D(q) = sum_R B_R e^{i q.R}`` (complex ``(m, m)``, N/m) at one wavevector ``q`` (rad/m)."""
    q = check_wavevectors(q)
    if len(q) != 1:
        raise InputError(f"dynamical_matrix: q has {len(q)} wavevectors; give one (qx, qy)")
    return _assemble(cell, q[0])


def _assemble(cell: PeriodicCell, q: np.ndarray) -> np.ndarray:
    D = np.zeros((cell.size, cell.size), dtype=complex)
    for (n1, n2), B in cell.blocks.items():
        R = n1 * cell.lattice[0] + n2 * cell.lattice[1]
        D += B * np.exp(1j * float(q @ R))
    return D


def dispersion(cell: PeriodicCell, q) -> np.ndarray:
    """``w(q)`` (rad/s, ``(len(q), m)``, ascending per wavevector) of ``D(q) phi = w^2 M phi``,
    ``q`` an ``(n, 2)`` array of wavevectors (rad/m)."""
    q = check_wavevectors(q)
    M = np.diag(cell.mass)
    out = np.empty((len(q), cell.size))
    for j, qj in enumerate(q):
        D = _assemble(cell, qj)
        if np.max(np.abs(D - D.conj().T)) > HERMITIAN_TOL * max(np.max(np.abs(D)), 1e-300):
            raise InputError("the cell's couplings are not periodic (D(q) is not Hermitian: B_-R != B_R^T); take "
                             "the cell from the interior of a uniformly precompressed packing")
        lam = sla.eigh(D, M, eigvals_only=True)
        out[j] = np.sqrt(np.maximum(lam, 0.0))
    return out


def check_wavevectors(q) -> np.ndarray:
    """``q`` as an ``(n, 2)`` array of finite wavevectors (one pair also accepted), or an InputError."""
    try:
        a = np.asarray(q, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"q={q!r}: give wavevectors (qx, qy) in rad/m") from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 2 or len(a) == 0:
        raise InputError(f"q has shape {np.shape(q)}: give an (n, 2) array of wavevectors (qx, qy) in rad/m")
    if not np.all(np.isfinite(a)):
        raise InputError("q: give finite wavevectors (rad/m); some are nan or inf")
    return a


# --- building cells ------------------------------------------------------------------------------
def check_lattice(lattice) -> np.ndarray:
    """Two finite, independent lattice vectors as the rows of a ``(2, 2)`` array (m), or an InputError."""
    try:
        a = np.asarray(lattice, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"lattice={lattice!r}: give two lattice vectors [[a1x, a1y], [a2x, a2y]] (m)") from None
    if a.shape != (2, 2) or not np.all(np.isfinite(a)):
        raise InputError(f"lattice={lattice!r}: give two finite lattice vectors as a (2, 2) array (m)")
    if abs(np.linalg.det(a)) <= 1e-12 * np.sum(a * a):
        raise InputError(f"lattice={lattice!r}: the two lattice vectors are parallel (or zero); give independent ones")
    return a


def spring_cell(lattice, positions, masses, springs, k) -> PeriodicCell:
    """The cell of particles at ``positions`` (``(n, 2)``, m) with ``masses`` (kg) and central springs
    ``springs`` rows ``(i, j, n1, n2)`` (particle ``i`` of the cell to particle ``j`` of the cell
    translated by ``n1 a1 + n2 a2``) of stiffness ``k`` (N/m, one per spring); each adds
    ``k n n^T`` along the normal ``n`` from ``i`` to the image of ``j``."""
    lattice = check_lattice(lattice)
    X, m = _check_particles(positions, masses)
    S = _check_springs(springs, len(X))
    k = _check_stiffness(k, len(S))
    blocks: dict = {}
    for (i, j, n1, n2), kj in zip(S.tolist(), k):
        n = X[j] + n1 * lattice[0] + n2 * lattice[1] - X[i]
        if np.linalg.norm(n) == 0.0:
            raise InputError(f"spring ({i}, {j}, {n1}, {n2}) joins a particle to itself; it has no normal")
        kn = kj * np.outer(n, n) / (n @ n)
        _add(blocks, (0, 0), len(X), i, i, kn)
        _add(blocks, (0, 0), len(X), j, j, kn)
        _add(blocks, (n1, n2), len(X), i, j, -kn)
        _add(blocks, (-n1, -n2), len(X), j, i, -kn)
    return PeriodicCell(lattice, np.repeat(m, 2), blocks)


def _check_springs(springs, n: int) -> np.ndarray:
    """Rows ``(i, j, n1, n2)`` of integers, ``i, j`` in ``0..n-1``, or an InputError."""
    S = np.atleast_2d(np.asarray(springs, dtype=object))
    ok = S.ndim == 2 and S.shape[1] == 4 and len(S) > 0 and all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in S.ravel())
    if not ok or not np.all((S[:, :2] >= 0) & (S[:, :2] < n)):
        raise InputError(f"springs={springs!r}: give rows of integers (i, j, n1, n2), i and j particles of the cell "
                         f"(0..{n - 1}), n1, n2 the translation of j's cell")
    return S.astype(np.int64)


def _add(blocks: dict, R: tuple, n: int, i: int, j: int, b: np.ndarray) -> None:
    B = blocks.setdefault(R, np.zeros((2 * n, 2 * n)))
    B[2 * i:2 * i + 2, 2 * j:2 * j + 2] += b


def _check_particles(positions, masses):
    try:
        X, m = np.asarray(positions, dtype=float), np.atleast_1d(np.asarray(masses, dtype=float))
    except (TypeError, ValueError):
        raise InputError("positions and masses: give numbers ((n, 2) positions in m, n masses in kg)") from None
    if X.ndim != 2 or X.shape[1] != 2 or len(X) == 0 or m.shape != (len(X),):
        raise InputError(f"positions has shape {X.shape} and masses {m.shape}: give (n, 2) positions and n masses")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(m)) and np.all(m > 0.0)):
        raise InputError("positions must be finite and masses finite and > 0 (kg)")
    return X, m


def _check_stiffness(k, n: int) -> np.ndarray:
    try:
        k = np.broadcast_to(np.asarray(k, dtype=float), (n,))
    except (TypeError, ValueError):
        raise InputError(f"k={k!r}: give one stiffness (N/m) or one per spring ({n})") from None
    if not (np.all(np.isfinite(k)) and np.all(k > 0.0)):
        raise InputError(f"k={k!r}: every spring stiffness must be finite and > 0 (N/m); a contact without "
                         "precompression has none")
    return k


def square_lattice_cell(k: float, m: float, a: float) -> PeriodicCell:
    """One bead of mass ``m`` at spacing ``a``, springs ``k`` to its neighbours along x and y."""
    _check_positive(k=k, m=m, a=a)
    return spring_cell(a * np.eye(2), [[0.0, 0.0]], [m], [[0, 0, 1, 0], [0, 0, 0, 1]], k)


def hex_lattice_cell(k: float, m: float, a: float) -> PeriodicCell:
    """The triangular (hexagonally packed) lattice: one bead, springs ``k`` to its six neighbours
    at distance ``a`` (``a1 = a (1, 0)``, ``a2 = a (1/2, sqrt(3)/2)``; three springs per cell)."""
    _check_positive(k=k, m=m, a=a)
    lattice = a * np.array([[1.0, 0.0], [0.5, 0.5 * math.sqrt(3.0)]])
    return spring_cell(lattice, [[0.0, 0.0]], [m], [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -1, 1]], k)


def _check_positive(**values) -> None:
    for name, v in values.items():
        check_arg(name, v, float, Param("a stiffness (N/m), mass (kg) or spacing (m) of the lattice", "", 0.0, None,
                                        low_open=True))


def cell_from_model(model, cell, lattice) -> PeriodicCell:
    """The periodic cell of the particles ``cell`` of a linearised 2-D packing (``LinearModel``):
    ``B_R`` are the rows of ``K`` of the cell's dofs, each coupled particle matched by position to
    the cell particle it is an image of (translated by ``R``). The cell must be interior, and the
    packing uniformly precompressed around it (else ``D(q)`` is not Hermitian: refused)."""
    scene, lattice = model.scene, check_lattice(lattice)
    if scene.dim != 2:
        raise InputError(f"cell_from_model: the scene is {scene.dim}-D; a 2-D periodic cell needs a 2-D packing")
    cell = np.unique(index_array(f"cell={cell!r}", np.atleast_1d(cell), scene.n))
    position = {int(d): i for i, d in enumerate(model.dofs)}
    rows = _cell_rows(model, cell, position)
    K = model.K.tocsr()
    blocks: dict = {}
    m = len(rows)
    for r, dof in enumerate(rows):
        row = K[position[dof]]
        for col, value in zip(row.indices, row.data):
            R, image = _image(scene.X, cell, int(model.dofs[col]) // 2, lattice)
            image_dof = 2 * image + int(model.dofs[col]) % 2
            if image_dof not in rows:
                raise InputError(f"particle {int(model.dofs[col]) // 2} couples to the cell along a dof the cell does "
                                 "not analyse; analyse the same axes everywhere")
            blocks.setdefault(R, np.zeros((m, m)))[r, rows.index(image_dof)] += value
    return PeriodicCell(lattice, model.M[[position[d] for d in rows]], blocks)


def _cell_rows(model, cell: np.ndarray, position: dict) -> list:
    rows = [2 * int(p) + a for p in cell for a in range(2) if 2 * int(p) + a in position]
    if not rows:
        raise InputError(f"cell={cell.tolist()}: none of its dofs is analysed (fixed or excluded)")
    return rows


def _image(X: np.ndarray, cell: np.ndarray, p: int, lattice: np.ndarray):
    """``((n1, n2), c)``: particle ``p`` sits at ``X[c] + n1 a1 + n2 a2`` for a cell particle ``c``."""
    scale = float(np.min(np.linalg.norm(lattice, axis=1)))
    inv = np.linalg.inv(lattice.T)
    for c in cell:
        n = inv @ (X[p] - X[c])
        r = np.round(n)
        if np.linalg.norm(lattice.T @ (n - r)) <= MATCH_TOL * scale:
            return (int(r[0]), int(r[1])), int(c)
    raise InputError(f"particle {p} couples to the cell but is no lattice translate of a cell particle; the packing "
                     "is not periodic there (pick an interior cell and its lattice vectors)")


# --- paths through the Brillouin zone ------------------------------------------------------------
def square_corners(a: float) -> dict:
    """Gamma, X, M of the square lattice of spacing ``a`` (rad/m)."""
    _check_positive(a=a)
    return {"G": np.zeros(2), "X": np.array([math.pi / a, 0.0]), "M": np.array([math.pi / a, math.pi / a])}


def hex_corners(a: float) -> dict:
    """Gamma, M, K of the triangular lattice of spacing ``a`` (:func:`hex_lattice_cell`, rad/m)."""
    _check_positive(a=a)
    return {"G": np.zeros(2), "M": np.array([0.0, 2.0 * math.pi / (math.sqrt(3.0) * a)]),
            "K": np.array([4.0 * math.pi / (3.0 * a), 0.0])}


def lattice_path(corners: dict, names: str, n: int = 30):
    """``(q, s)``: ``n`` wavevectors per leg of the path through ``corners`` named by ``names``
    (e.g. ``"GXMG"``), and the path length ``s`` (rad/m) at each."""
    check_arg("n", n, int, Param("wavevectors per leg of the path", "", 1, 100000))
    if not isinstance(names, str) or len(names) < 2 or any(c not in corners for c in names):
        raise InputError(f"names={names!r}: give at least two corners among {sorted(corners)}")
    legs = [np.linspace(corners[a], corners[b], n, endpoint=False) for a, b in zip(names, names[1:])]
    q = np.vstack(legs + [corners[names[-1]][None, :]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    return q, s
