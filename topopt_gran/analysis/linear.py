"""The linear regime of a precompressed scene: eigenfrequencies, Bloch dispersion, harmonic response.

A precompressed scene (``solve.static``: the equilibrium made every element's reference state) is
linearised about that state: ``K`` is the assembly's tangent at ``u = 0`` of the rebased scene and
``M`` the lumped mass, so the analysis uses only the element contract and knows no physics.
From them (docs/precompression.md, "Linear regime"):

- :func:`eigenfrequencies`: ``K phi = w^2 M phi`` of a finite packing, the lowest ``n`` or those
  in a band, by shift-invert Lanczos (``scipy.sparse.linalg.eigsh``; dense below
  :data:`DENSE_LIMIT` dofs or when nearly all are asked for); rigid modes (``w^2`` below
  :data:`RIGID_TOL` of the largest ``K_ii / M_ii``) are counted and returned as ``w = 0``;
- :func:`bloch_dispersion`: ``w(q)`` of a periodic chain from one interior unit cell of a long
  finite one, ``D(q) = K_cc + K_cn e^{iqL} + K_cn^T e^{-iqL}`` (Bloch condition
  ``u_{next cell} = e^{iqL} u_cell``), and :func:`long_wave_speed` its ``w / q`` as ``q -> 0`` (extrapolated);
- :func:`harmonic_response` / :func:`transmission`: the steady state of
  ``(K - w^2 M + i w C) U = F``, ``C = alpha M + beta K`` (Rayleigh), a unit force at one dof,
  solved sparse at each frequency, and ``|U_response / U_drive|``;
- the closed forms these are checked against: :func:`monatomic_dispersion`,
  :func:`diatomic_dispersion`, :func:`diatomic_band_edges`.

Dofs with no stiffness at all (a straight chain's lateral dofs, a striker that only touches, a
scene without precompression) make ``K`` singular in a way no eigen-solver should guess at:
:func:`linearise` refuses them with an InputError naming them; analyse fewer axes (``dofs="x"``)
or ``exclude`` those particles (held fixed: their dofs dropped). Velocity-dependent elements
(dashpots, dampers) add nothing to ``K``; damping enters the harmonic response as ``alpha, beta``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.model.scene import Scene
from topopt_gran.model.validation import index_array
from topopt_gran.solve.assembly import System

#: A dof whose stiffness ``K_ii`` is below this fraction of the largest is taken to have none.
ZERO_STIFFNESS = 1e-12
#: An eigenvalue ``w^2`` below this fraction of the largest ``K_ii / M_ii`` is a rigid mode.
RIGID_TOL = 1e-10
#: Below this many dofs, or when all but one eigenvalue are asked for, the dense solver is used.
DENSE_LIMIT = 200
#: The dense solver stores ``K`` as bands when its bandwidth is below this fraction of its size.
BANDED_FRACTION = 0.125
#: ``q L`` of the long-wave limit in :func:`long_wave_speed` (extrapolated: error ~(qL)^4 / 500).
LONG_WAVE_QL = 1e-2


@dataclass
class LinearModel:
    """``K`` and lumped ``M`` of a scene linearised about its reference (equilibrium) state, on the
    analysed dofs ``dofs`` (flat indices ``particle * dim + axis`` of the scene)."""

    K: sp.csc_matrix  # (m, m)
    M: np.ndarray  # (m,)
    dofs: np.ndarray  # (m,)
    scene: Scene

    @property
    def size(self) -> int:
        return len(self.dofs)

    def index(self, particle: int, axis: int = 0) -> int:
        """The position of a particle's dof among the analysed ones (an InputError if not analysed)."""
        where = np.flatnonzero(self.dofs == int(particle) * self.scene.dim + int(axis))
        if len(where) == 0:
            raise InputError(f"particle {particle}, axis {axis}: this dof is not analysed (fixed, excluded or "
                             "not among dofs=); pick a particle and axis of the linear model")
        return int(where[0])

    def rate_scale(self) -> float:
        """The largest ``K_ii / M_ii`` (rad^2/s^2): the scale of the spectrum."""
        return float(np.max(self.K.diagonal() / self.M))


def linearise(scene: Scene, dofs: str | None = None, exclude=None) -> LinearModel:
    """``K`` (the tangent at ``u = 0``) and ``M`` of a precompressed scene, on its free dofs along
    ``dofs`` (e.g. ``"x"``; default all), leaving out the particles ``exclude`` (default: the
    striker). An InputError if some analysed dof has no stiffness (see the module docstring)."""
    if not isinstance(scene, Scene):
        raise InputError(f"linearise: {scene!r} is a {type(scene).__name__}; give a Scene (e.g. solve_static(...)"
                         ".scene or a problem's .scene)")
    if dofs is not None:
        scene = scene.restrict_dofs(dofs)
    system = System(scene)
    keep = system.free.copy()
    out = _excluded(scene, exclude)
    keep.reshape(scene.n, scene.dim)[out] = False
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        raise InputError("linearise: no dof left to analyse (every dof fixed or excluded)")
    K = system.tangent(np.zeros(system.ndof)).tocsr()[idx][:, idx].tocsc()
    model = LinearModel(K, system.M[idx], idx, scene)
    _refuse_zero_stiffness(model)
    return model


def _excluded(scene: Scene, exclude) -> np.ndarray:
    if exclude is None:
        extra = [] if scene.striker is None else [scene.striker]
        kinds = np.flatnonzero(np.asarray(scene.kind) == "striker")
        return np.unique(np.concatenate([kinds, extra]).astype(np.int64))
    return np.unique(index_array(f"exclude={exclude!r}", np.atleast_1d(exclude), scene.n))


def _refuse_zero_stiffness(model: LinearModel) -> None:
    diag = model.K.diagonal()
    top = float(np.max(diag, initial=0.0))
    if top <= 0.0:
        raise InputError("the scene has no precompression: its linearised stiffness is zero on every analysed dof "
                         "(a Hertz contact is stiff only when compressed); precompress it first "
                         "(solve_static / precompress, or --set F0=... on a chain)")
    zero = np.flatnonzero(diag <= ZERO_STIFFNESS * top)
    if len(zero):
        dim = model.scene.dim
        names = [f"{model.scene.kind[d // dim]} {d // dim} along {'xyz'[d % dim]}" for d in model.dofs[zero]]
        more = f" (and {len(names) - 1} more: {', '.join(names[1:9])}{', ...' if len(names) > 9 else ''})"
        raise InputError(f"the linearised stiffness is zero for {names[0]}{more if len(names) > 1 else ''}: nothing "
                         "holds it at equilibrium (a straight chain has no lateral stiffness, an uncompressed contact "
                         "none at all). Analyse only the stiff axes (dofs='x'), exclude those particles, or "
                         "precompress them")


# --- eigenfrequencies --------------------------------------------------------------------------
@dataclass
class Modes:
    """Eigenfrequencies (rad/s, ascending) and M-orthonormal mode shapes (columns, analysed dofs)."""

    omega: np.ndarray
    shapes: np.ndarray
    rigid: int  # how many of them are rigid modes (w = 0)

    @property
    def hertz(self) -> np.ndarray:
        return self.omega / (2.0 * math.pi)


def eigenfrequencies(model: LinearModel, n: int | None = None, band=None) -> Modes:
    """The lowest ``n`` eigenfrequencies of ``K phi = w^2 M phi`` (default 6), or all those in
    ``band = (w_low, w_high)`` (rad/s)."""
    if band is not None and n is not None:
        raise InputError("eigenfrequencies: give n (the lowest n) or band=(w_low, w_high), not both")
    m = model.size
    if band is None:
        n = 6 if n is None else n
        check_arg("n", n, int, Param("eigenfrequencies asked for", "", 1, m))
        lam, phi = _lowest(model, n)
    else:
        lo, hi = check_band(band)
        lam, phi = _in_band(model, lo * lo, hi * hi)
    return _modes(model, lam, phi)


def check_band(band) -> tuple[float, float]:
    """``(w_low, w_high)``, two finite numbers ``0 <= w_low < w_high`` (rad/s), or an InputError."""
    try:
        lo, hi = (float(b) for b in band)
    except (TypeError, ValueError):
        raise InputError(f"band={band!r}: give two frequencies (w_low, w_high) in rad/s") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
        raise InputError(f"band={band!r}: give finite frequencies 0 <= w_low < w_high (rad/s)")
    return lo, hi


def _dense(model: LinearModel):
    """All eigenpairs of ``M^{-1/2} K M^{-1/2}`` (symmetric): banded storage where ``K`` is narrow
    (a chain is tridiagonal: several times faster than a full matrix), else full."""
    s = 1.0 / np.sqrt(model.M)
    A = model.K.multiply(s[:, None]).multiply(s[None, :]).tocoo()
    width = int(np.max(np.abs(A.row - A.col), initial=0))
    if width + 1 < BANDED_FRACTION * model.size:
        low = A.row >= A.col
        bands = np.zeros((width + 1, model.size))
        np.add.at(bands, ((A.row - A.col)[low], A.col[low]), A.data[low])
        lam, y = sla.eig_banded(bands, lower=True)
    else:
        lam, y = sla.eigh(A.toarray())
    return lam, s[:, None] * y


def _lowest(model: LinearModel, n: int):
    if model.size <= DENSE_LIMIT or n >= model.size - 1:
        lam, phi = _dense(model)
        return lam[:n], phi[:, :n]
    # a negative shift keeps K - sigma M positive definite, rigid modes included
    sigma = -1e-6 * model.rate_scale()
    return spla.eigsh(model.K, k=n, M=sp.diags(model.M).tocsc(), sigma=sigma, which="LM", v0=_start(model))


def _start(model: LinearModel) -> np.ndarray:
    """Lanczos' start vector, fixed so that a run repeats to the last digit (ARPACK's own is random)."""
    return np.random.default_rng(0).normal(size=model.size)


def _in_band(model: LinearModel, lo: float, hi: float):
    """The eigenpairs with ``lo <= w^2 <= hi``. Shift-invert at the band's centre returns the ``k``
    eigenvalues nearest it; once one of them lies outside the band, all inside are among them."""
    sigma, k, m = 0.5 * (lo + hi), 16, model.size
    while True:
        if model.size <= DENSE_LIMIT or k >= m - 1:
            lam, phi = _dense(model)
            break
        lam, phi = spla.eigsh(model.K, k=k, M=sp.diags(model.M).tocsc(), sigma=sigma, which="LM", v0=_start(model))
        if np.any((lam < lo) | (lam > hi)):
            break
        k *= 2
    inside = (lam >= lo) & (lam <= hi)
    return lam[inside], phi[:, inside]


def _modes(model: LinearModel, lam: np.ndarray, phi: np.ndarray) -> Modes:
    order = np.argsort(lam)
    lam, phi = lam[order], phi[:, order]
    rigid = lam < RIGID_TOL * model.rate_scale()
    return Modes(np.sqrt(np.where(rigid, 0.0, lam)), phi, int(rigid.sum()))


# --- periodic chains: Bloch dispersion ---------------------------------------------------------
def bloch_dispersion(model: LinearModel, cell, stride: int, q) -> np.ndarray:
    """``w(q)`` (rad/s, ``(len(q), len(cell dofs))``, ascending per ``q``) of the periodic chain
    whose unit cell is the particles ``cell`` of an interior cell of ``model`` and whose next cell
    is ``cell + stride`` (particle numbering); ``q`` in rad/m."""
    c, nxt, prev, period = _cell_dofs(model, cell, stride)
    _refuse_long_coupling(model, c, np.concatenate([prev, c, nxt]))
    K = model.K.tocsr()
    Kcc, Kcn = K[c][:, c].toarray(), K[c][:, nxt].toarray()
    Mc = np.diag(model.M[c])
    q = np.atleast_1d(np.asarray(q, dtype=float))
    if not np.all(np.isfinite(q)):
        raise InputError(f"q={q!r}: give finite wavenumbers (rad/m)")
    out = np.empty((len(q), len(c)))
    for j, qj in enumerate(q):
        phase = np.exp(1j * qj * period)
        D = Kcc + Kcn * phase + Kcn.T * np.conj(phase)
        lam = sla.eigh(D, Mc, eigvals_only=True)
        out[j] = np.sqrt(np.maximum(lam, 0.0))
    return out


def cell_period(model: LinearModel, cell, stride: int) -> float:
    """The length (m) of the unit cell: the distance from ``cell[0]`` to its image in the next cell."""
    return _cell_dofs(model, cell, stride)[3]


def long_wave_speed(model: LinearModel, cell, stride: int) -> float:
    """``w / q`` of the acoustic branch as ``q -> 0``: Richardson's extrapolation of ``w / q`` at
    ``q L = h`` and ``2h`` (:data:`LONG_WAVE_QL`; ``w / q = c (1 - b (qL)^2 + O(qL)^4)``). A smaller
    ``q`` would lose ``w^2 ~ (qL)^2 k`` to the round-off of ``K`` (``~1e-14 k``)."""
    L = cell_period(model, cell, stride)
    q = np.array([LONG_WAVE_QL, 2.0 * LONG_WAVE_QL]) / L
    ratio = bloch_dispersion(model, cell, stride, q)[:, 0] / q
    return float((4.0 * ratio[0] - ratio[1]) / 3.0)


def _cell_dofs(model: LinearModel, cell, stride: int):
    n = model.scene.n
    check_arg("stride", stride, int, Param("particles from one unit cell to the next", "", 1, n))
    cell = np.asarray(index_array(f"cell={cell!r}", np.atleast_1d(cell), n), dtype=np.int64)
    if cell.min() - stride < 0 or cell.max() + stride >= n:
        raise InputError(f"cell={cell.tolist()}, stride={stride}: the cell needs a previous and a next cell "
                         f"inside the {n} particles; pick an interior cell of a long chain")

    analysed = {int(d): i for i, d in enumerate(model.dofs)}
    dim = model.scene.dim

    def dofs(particles):
        return np.array([analysed[p * dim + a] for p in particles for a in range(dim) if p * dim + a in analysed],
                        dtype=np.int64)

    c, nxt, prev = dofs(cell), dofs(cell + stride), dofs(cell - stride)
    if not (len(c) == len(nxt) == len(prev)) or len(c) == 0:
        raise InputError(f"cell={cell.tolist()}, stride={stride}: the neighbouring cells do not have the cell's "
                         "analysed dofs; the chain is not periodic there")
    X = model.scene.X
    period = float(np.linalg.norm(X[cell[0] + stride] - X[cell[0]]))
    return c, nxt, prev, period


def _refuse_long_coupling(model: LinearModel, rows: np.ndarray, allowed: np.ndarray) -> None:
    """The cell must couple only to its two neighbours (else the Bloch matrix misses terms)."""
    K = model.K.tocsr()[rows]
    reach = np.setdiff1d(np.unique(K.indices[K.data != 0.0]), allowed)
    if len(reach):
        raise InputError("the unit cell couples beyond its neighbouring cells (dofs "
                         f"{model.dofs[reach[:5]].tolist()}); take a larger cell (stride)")


# --- harmonic response -------------------------------------------------------------------------
def harmonic_response(model: LinearModel, drive: int, omega, alpha: float = 0.0, beta: float = 0.0) -> np.ndarray:
    """``U(w)`` (complex, ``(len(omega), m)``) of ``(K - w^2 M + i w (alpha M + beta K)) U = e_drive``:
    the steady response to a unit harmonic force at analysed dof ``drive`` (:meth:`LinearModel.index`)."""
    omega = check_frequencies(omega)
    check_arg("alpha", alpha, float, Param("mass-proportional damping", "1/s", 0.0, 1e12))
    check_arg("beta", beta, float, Param("stiffness-proportional damping", "s", 0.0, 1.0))
    check_arg("drive", drive, int, Param("driven dof (index of the linear model)", "", 0, model.size - 1))
    M = sp.diags(model.M).tocsc()
    F = np.zeros(model.size, dtype=complex)
    F[drive] = 1.0
    out = np.empty((len(omega), model.size), dtype=complex)
    for j, w in enumerate(omega):
        A = (model.K * (1.0 + 1j * w * beta) + M * (1j * w * alpha - w * w)).tocsc()
        out[j] = spla.splu(A).solve(F)
    if not np.all(np.isfinite(out)):
        raise InputError("harmonic_response: the system is singular at some frequency (a resonance of an undamped "
                         "model, or a rigid mode at w = 0); add damping (alpha, beta) or move the frequencies")
    return out


def transmission(model: LinearModel, drive: int, response: int, omega, alpha: float = 0.0,
                 beta: float = 0.0) -> np.ndarray:
    """``|U_response / U_drive|`` at each frequency of ``omega`` (rad/s), drive and response analysed
    dofs (:meth:`LinearModel.index`)."""
    check_arg("response", response, int, Param("response dof (index of the linear model)", "", 0, model.size - 1))
    U = harmonic_response(model, drive, omega, alpha, beta)
    return np.abs(U[:, response]) / np.abs(U[:, drive])


def check_frequencies(omega) -> np.ndarray:
    """A non-empty 1-D array of finite positive frequencies (rad/s), or an InputError."""
    try:
        w = np.atleast_1d(np.asarray(omega, dtype=float))
    except (TypeError, ValueError):
        raise InputError(f"frequencies {omega!r}: give numbers (rad/s)") from None
    if w.ndim != 1 or len(w) == 0 or not np.all(np.isfinite(w)) or np.any(w <= 0.0):
        raise InputError(f"frequencies {omega!r}: give a non-empty list of finite frequencies > 0 (rad/s)")
    return w


# --- closed forms --------------------------------------------------------------------------------
def _check_positive(**values) -> None:
    """Each value a finite number > 0 (stiffness N/m, masses kg, lengths m), or an InputError."""
    for name, v in values.items():
        check_arg(name, v, float, Param("a stiffness (N/m), mass (kg) or length (m) of the chain", "", 0.0, None,
                                        low_open=True))


def monatomic_dispersion(k: float, m: float, a: float, q) -> np.ndarray:
    """``w(q) = 2 sqrt(k/m) |sin(q a / 2)|`` of beads of mass ``m`` at spacing ``a``, springs ``k``."""
    _check_positive(k=k, m=m, a=a)
    return 2.0 * math.sqrt(k / m) * np.abs(np.sin(0.5 * np.asarray(q, dtype=float) * a))


def diatomic_dispersion(k: float, m1: float, m2: float, L: float, q) -> np.ndarray:
    """Both branches ``(len(q), 2)`` of the diatomic chain (cell length ``L``, springs ``k``):
    ``w^2 = k s -+ k sqrt(s^2 - 4 sin^2(qL/2) / (m1 m2))``, ``s = 1/m1 + 1/m2``."""
    _check_positive(k=k, m1=m1, m2=m2, L=L)
    s = 1.0 / m1 + 1.0 / m2
    root = np.sqrt(np.maximum(s * s - 4.0 * np.sin(0.5 * np.asarray(q, dtype=float) * L) ** 2 / (m1 * m2), 0.0))
    return np.sqrt(np.stack([k * (s - root), k * (s + root)], axis=-1))


def diatomic_band_edges(k: float, m1: float, m2: float) -> dict:
    """The band edges (rad/s) of the diatomic chain: acoustic top ``sqrt(2k/max m)``, optical bottom
    ``sqrt(2k/min m)``, optical top ``sqrt(2k (1/m1 + 1/m2))``."""
    _check_positive(k=k, m1=m1, m2=m2)
    light, heavy = min(m1, m2), max(m1, m2)
    return {"acoustic_top": math.sqrt(2.0 * k / heavy), "optical_bottom": math.sqrt(2.0 * k / light),
            "optical_top": math.sqrt(2.0 * k * (1.0 / m1 + 1.0 / m2))}
