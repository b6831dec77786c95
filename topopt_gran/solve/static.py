"""Static equilibrium of a scene under prescribed loads, and the scene whose transient starts there.

:func:`solve_static` finds ``u`` with ``S(u) = 0`` for a scene carrying loads
(``topopt_gran.model.loads``: forces on particles as ``dead_load`` elements, walls moved into the
packing), by Newton on the assembly's residual with its tangent, and only through the element
contract (forces, tangent, energy, the tangent at a stored energy, rebase); docs/precompression.md.

- **Load steps**: the load rises in ``load_steps`` equal steps, each Newton solve starting from the
  last equilibrium.
- **The zero-stiffness start**: a Hertz contact has no stiffness at zero compression, so Newton
  cannot start from the untouched reference state. The first step starts from the solution of a
  linear surrogate instead, every element at its tangent when storing about the work of the load
  over 1e-4 of the smallest radius (``ElementType.peak_tangent``): each loaded contact begins a
  little compressed, and Newton from there converges (a stiffening law overshoots once, then
  comes back monotonically).
- **Damping**: a step that lowers neither the residual nor the potential energy is retried with
  ``K + mu s I`` (``s`` the tangent's largest diagonal, ``mu`` raised tenfold, and lowered tenfold
  after each accepted step): Levenberg-Marquardt, so a state where part of the packing has no
  stiffness yet still moves towards the equilibrium.
- **Linear solves**: CHOLMOD on the free dofs' block of the tangent, the symbolic analysis done once
  and reused by every Newton iteration of every load step (``integrators.linear.SparseCholesky``).
- **Convergence**: ``|S(u)| <= rtol |S(0)|``, the residual relative to the load's initial
  imbalance (``rtol = 1e-12``), or, below ``ROUNDOFF``, a full Newton step that lowers it no
  further: the arithmetic allows no smaller residual (long chains).
- **Errors that name the problem and the fix**: a free rigid-body mode (a particle or a group of
  them that nothing holds along some direction: the tangent at the solution or where Newton ran
  away has a null vector), a load that would need a contact to pull (the particles the load moves
  have only open contacts), no equilibrium found (Newton not converged), and an equilibrium past
  the small-strain Hertz regime (compression above 1 % of the radius).

Particles in ``hold`` (default: the striker) are left out of the static problem with their
elements; afterwards each is carried along with the particles it touches, so a striker placed
touching the packing still touches it. :attr:`StaticState.scene` is the loaded scene with the
equilibrium made the elements' reference (``ElementType.rebase``: for Hertz contacts the
compression at equilibrium becomes ``delta0``), so a transient from rest (``simulate``) starts in
the static state, with the forces still applied; the striker's velocity adds the impact.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import ConvergenceError, InputError
from topopt_gran.model.element import get_element_type
from topopt_gran.model.loads import Precompression, apply_loads
from topopt_gran.model.scene import Scene
from topopt_gran.model.validation import index_array
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators.linear import SparseCholesky
from topopt_gran.solve.stability import HERTZ_OVERLAP_LIMIT

log = logging.getLogger(__name__)

#: Displacement, relative to the smallest radius, over which the load's work sets the energy of
#: the linear surrogate that starts the first load step.
START_STRAIN = 1e-4
#: Levenberg-Marquardt damping: the smallest (what a plain Newton step carries, to keep a singular
#: tangent factorisable), the largest before the step is declared failed.
MU_MIN, MU_MAX = 1e-12, 1e12
#: Shift (relative to the tangent's largest diagonal) of the inverse iteration that looks for a
#: free mode, and the Rayleigh quotient (relative to the diagonal of the dofs it moves) below which
#: a vector is taken for one.
MODE_SHIFT, MODE_TOL = 1e-10, 1e-8
#: A full Newton step that lowers the residual no further, once it is below this fraction of
#: ``|S(0)|``, meets round-off: the residual is as small as the arithmetic makes it (in a long chain
#: the overlaps are differences of displacements ~n times larger, so the attainable relative
#: residual grows with n: ~3e-12 for 1000 beads), where Newton, quadratic, would have gone on.
ROUNDOFF = 1e-8


@dataclass
class StaticState:
    """The equilibrium of a loaded scene."""

    scene: Scene  # the loaded scene rebased on the equilibrium: a transient from rest starts there
    u: np.ndarray  # (n, d) equilibrium displacements from the reference configuration
    loaded: Scene  # the scene with the loads at full value, in its reference configuration
    residual: float  # |S(u)| / |S(0)| at full load
    iterations: list = field(default_factory=list)  # Newton iterations of each load step
    held: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # left out, then carried
    system: System | None = None  # the static problem at full load (held particles out, ``dofs`` only)
    _linear: object = None
    props: object = None  # the particle properties it was solved with (None: the scene's)

    @property
    def free_dofs(self) -> np.ndarray:
        """The dofs of the static problem (flat indices)."""
        return self._linear.idx

    def tangent(self, u: np.ndarray | None = None) -> sp.csc_matrix:
        """The free dofs' block of the tangent Newton factorises, at ``u`` (flat; default: the
        equilibrium)."""
        u = self.u.ravel() if u is None else u
        return self._linear.block(self.system.tangent_data(u))

    def solve_tangent(self, rhs: np.ndarray) -> np.ndarray:
        """``K_T(u)^{-1} rhs`` on the free dofs, ``K_T`` the tangent at the equilibrium (symmetric: the
        static problem's adjoint). CHOLMOD refactors it numerically with the static solve's symbolic
        analysis: the last factor Newton made is at the iterate before ``u``, with its damping."""
        self._linear.cholesky.refactor_matrix(self.tangent())
        return self._linear.cholesky.solve(rhs)

    def summary(self) -> dict:
        return {"residual": self.residual, "load_steps": len(self.iterations), "newton_iterations": self.iterations,
                "held": self.held.tolist()}


def solve_static(scene: Scene, loads=(), hold=None, dofs: str | None = None, load_steps: int = 4,
                 rtol: float = 1e-12, max_iter: int = 100, max_overlap: float = HERTZ_OVERLAP_LIMIT,
                 props=None) -> StaticState:
    """The equilibrium of ``scene`` under ``loads`` (``Force``, ``WallMove``); see the module docstring.

    ``hold``: particles left out of the static problem (default: the striker), carried along with
    their neighbours afterwards. ``dofs``: the axes the static problem moves along (``"x"`` for a
    straight chain, whose beads have no lateral stiffness; default: every free dof), the transient's
    scene keeps its own. ``max_overlap``: the largest compression, relative to the smaller
    radius of a contact, accepted at equilibrium (an InputError past it). ``props``: the particle
    properties of a design (default: the scene's). The returned ``scene`` carries
    :class:`~topopt_gran.model.loads.Precompression`, so a run at another design solves again.
    """
    _check_options(load_steps, rtol, max_iter)
    options = {"hold": hold, "dofs": dofs, "load_steps": load_steps, "rtol": rtol, "max_iter": max_iter,
               "max_overlap": max_overlap}
    held = _held(scene, hold)
    loaded = apply_loads(scene, loads)
    statics = [_static_scene(apply_loads(scene, loads, (j + 1) / load_steps), held, dofs) for j in range(load_steps)]
    u = np.zeros(scene.n * scene.dim)
    iterations, residual, linear, system = [], 0.0, None, None
    for j, static in enumerate(statics):
        system = System(static, props)
        if linear is None:
            linear = _FreeSolver(system)
        else:
            linear.bind(system)
        if j == 0:
            u = _surrogate_start(system, linear)
        u, its, residual = _newton(system, linear, u, rtol, max_iter, f"load step {j + 1}/{load_steps}")
        iterations.append(its)
    U = u.reshape(scene.n, scene.dim).copy()
    if np.any(u):  # a load moved something: the equilibrium must be unique and in the model
        _refuse_free_mode(system, linear, u)
        _refuse_overlap(system, u, max_overlap)
    _carry(loaded, U, held, props)
    log.info("static solve: %d load steps, %s Newton iterations, |S(u)|/|S(0)| = %.2e", load_steps, iterations,
             residual)
    start = replace(_rebased(loaded, U), precompression=Precompression(scene, tuple(loads), options))
    return StaticState(start, U, loaded, residual, iterations, held, system, linear, props)


def precompress(scene: Scene, loads, **options) -> Scene:
    """The scene a transient from rest starts in equilibrium under ``loads`` (``solve_static(...).scene``)."""
    return solve_static(scene, loads, **options).scene


def at_design(scene: Scene, props) -> StaticState | None:
    """A precompressed scene's static state at the particle properties ``props`` (its equilibrium
    moves with the Hertz constants; ``StaticState.scene`` is where that design's transient starts),
    or None for a scene without precompression."""
    pre = scene.precompression
    if pre is None:
        return None
    return solve_static(pre.base, pre.loads, props=props, **pre.options)


# --- setting up --------------------------------------------------------------------------------
def _check_options(load_steps, rtol, max_iter) -> None:
    check_arg("load_steps", load_steps, int, Param("load steps of the static solve", "", 1, 10_000))
    check_arg("rtol", rtol, float, Param("relative residual of the static solve", "", 0.0, 1e-2, low_open=True))
    check_arg("max_iter", max_iter, int, Param("Newton iterations per load step", "", 1, 100_000))


def _held(scene: Scene, hold) -> np.ndarray:
    """The particles left out of the static problem: ``hold``, or the strikers."""
    if hold is None:
        kinds = np.flatnonzero(np.asarray(scene.kind) == "striker")
        extra = [] if scene.striker is None else [scene.striker]
        return np.unique(np.concatenate([kinds, extra]).astype(np.int64))
    return np.unique(index_array(f"hold={hold!r}", np.atleast_1d(hold), scene.n))


def _static_scene(scene: Scene, held: np.ndarray, dofs: str | None) -> Scene:
    """``scene`` without the held particles' elements, their dofs fixed, moving along ``dofs`` only."""
    if dofs is not None:
        scene = scene.restrict_dofs(dofs)
    if held.size == 0:
        return scene
    out = np.zeros(scene.n, dtype=bool)
    out[held] = True
    elements = {name: g.subset(~out[g.nodes].any(axis=1)) for name, g in scene.elements.items()}
    free = scene.free.copy()
    free[held] = False
    return replace(scene, elements=elements, free=free)


class _FreeSolver:
    """CHOLMOD on the free dofs' block of a system's tangent (analysed once, for every system of the
    same structure: the load steps'), plus the block's scatter map."""

    def __init__(self, system: System):
        self.idx = np.flatnonzero(system.free)
        self.bind(system)
        self.cholesky = SparseCholesky(self.block(np.ones(system.pattern.nnz + 1)))

    def bind(self, system: System) -> None:
        pat = system.pattern
        marker = np.arange(1.0, pat.nnz + 2.0)  # where each entry of the block sits in the pattern's data
        block = pat.matrix(marker).tocsr()[self.idx][:, self.idx].tocsc()
        block.sort_indices()
        self.where = block.data.astype(np.int64) - 1
        self.indices, self.indptr = block.indices, block.indptr
        self.diag = pat.diag[self.idx]

    def block(self, data: np.ndarray) -> sp.csc_matrix:
        m = len(self.idx)
        return sp.csc_matrix((data[self.where], self.indices, self.indptr), shape=(m, m))

    def solve(self, data: np.ndarray, shift: float, rhs: np.ndarray) -> np.ndarray:
        """``(K + shift I)^{-1} rhs`` on the free dofs, ``data`` the tangent's pattern data."""
        data = data.copy()
        data[self.diag] += shift
        self.cholesky.refactor_matrix(self.block(data))
        return self.cholesky.solve(rhs)

    def scale(self, data: np.ndarray) -> float:
        """The tangent's largest diagonal entry over the free dofs (0 where nothing is stiff yet)."""
        return float(np.max(data[self.diag], initial=0.0))


# --- Newton --------------------------------------------------------------------------------------
def _surrogate_start(system: System, linear: _FreeSolver) -> np.ndarray:
    """``u`` of the linear surrogate ``K_probe u = -S(0)``, ``K_probe`` every element's tangent when
    storing the load's work over ``START_STRAIN`` of the smallest radius."""
    u = np.zeros(system.ndof)
    r = system.internal_force(u)
    work = float(np.abs(r).max()) * START_STRAIN * float(system.props.R.min())
    data = np.zeros(system.pattern.nnz + 1)
    for bg, where in zip(system.groups, system.pattern.group_index):
        Ke = bg.etype.peak_tangent(bg.group, bg.params, system.X, np.full(len(bg.group), work))
        np.add.at(data, where, np.asarray(Ke, dtype=float).ravel())
    s = linear.scale(data) or 1.0
    u[linear.idx] = -linear.solve(data, MODE_SHIFT * s, r[linear.idx])
    return u


def _newton(system: System, linear: _FreeSolver, u: np.ndarray, rtol: float, max_iter: int, where: str):
    """Damped Newton from ``u``: ``(u, iterations, |S(u)| / |S(0)|)``."""
    idx = linear.idx
    ref = float(np.linalg.norm(system.internal_force(np.zeros(system.ndof))[idx]))
    if ref == 0.0:
        return np.zeros(system.ndof), 0, 0.0
    r = system.internal_force(u)
    rn, pe = float(np.linalg.norm(r[idx])), system.potential_energy(u)
    extent = _extent(system)
    mu = MU_MIN
    for it in range(max_iter + 1):
        if rn <= rtol * ref:
            return u, it, rn / ref
        if it == max_iter:
            break
        data = system.tangent_data(u)
        s = linear.scale(data) or rn / (START_STRAIN * float(system.props.R.min()))
        trial = u.copy()
        trial[idx] -= linear.solve(data, mu * s, r[idx])
        r_t = system.internal_force(trial)
        rn_t, pe_t = float(np.linalg.norm(r_t[idx])), system.potential_energy(trial)
        if mu == MU_MIN and rn_t >= rn and rn <= ROUNDOFF * ref:
            log.debug("static solve, %s: converged to round-off, |S(u)|/|S(0)| = %.2e", where, rn / ref)
            return u, it + 1, rn / ref
        if rn_t < rn or pe_t < pe:
            u, r, rn, pe = trial, r_t, rn_t, pe_t
            mu = max(mu / 10.0, MU_MIN)
        else:
            mu *= 10.0
        if mu > MU_MAX or not np.isfinite(rn) or np.abs(u).max() > extent:
            break  # no step helps, or the packing runs away: something holds nothing
    _refuse_unheld_load(system, linear, u, r)
    raise ConvergenceError(
        f"static solve, {where}: Newton did not reach |S(u)| <= {rtol:g} |S(0)| in {it} iterations (now "
        f"{rn / ref:.3e}, largest residual at particle {int(np.argmax(np.abs(r))) // system.dim}): no "
        "equilibrium found for this load; try more load_steps or a smaller load")


def _extent(system: System) -> float:
    """Ten times the packing's size: a displacement past it means the load is not held."""
    size = float(np.ptp(system.X, axis=0).max(initial=0.0)) + 2.0 * float(system.props.R.max())
    return 10.0 * size


# --- the errors that name the problem ------------------------------------------------------------
def _free_mode(system: System, linear: _FreeSolver, u: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """A null vector of the tangent at ``u`` (full dofs) by inverse iteration from ``rhs``, or None."""
    data = system.tangent_data(u)
    s = linear.scale(data) or 1.0
    y = rhs[linear.idx]
    for _ in range(2):
        y = linear.solve(data, MODE_SHIFT * s, y / max(np.linalg.norm(y), 1e-300))
    full = np.zeros(system.ndof)
    full[linear.idx] = y
    # relative to the stiffness of the dofs the vector moves, not the stiffest ones: a particle
    # that is held, if only weakly (a void intruder, 1e-9 times softer than steel), is not free
    local = float(y**2 @ np.maximum(np.abs(data[linear.diag]), MODE_SHIFT * s))
    rayleigh = float(full @ system.stiffness_product(u, full)) / local
    return full if rayleigh < MODE_TOL else None


def _moving(system: System, mode: np.ndarray):
    """The particles a mode moves, the largest first, and its direction there."""
    P = mode.reshape(system.n, system.dim)
    size = np.linalg.norm(P, axis=1)
    moving = np.flatnonzero(size > 1e-3 * size.max())
    moving = moving[np.argsort(-size[moving], kind="stable")]
    return moving, P[moving[0]] / size[moving[0]]


def _direction(v: np.ndarray) -> str:
    """``x``, ``-y`` or ``(0.707, 0.707)``."""
    for axis, name in enumerate("xyz"[: len(v)]):
        if abs(abs(v[axis]) - 1.0) < 1e-6:
            return name if v[axis] > 0 else f"-{name}"
    return "(" + ", ".join(f"{c:.3g}" for c in v) + ")"


def _who(system: System, particles: np.ndarray) -> str:
    """``bead 3`` or ``bead 3 (and 20 more particles: 0, 1, 2, ...)``."""
    kind = np.asarray(system.scene.kind)
    head = f"{kind[particles[0]]} {int(particles[0])}"
    if len(particles) == 1:
        return head
    rest = ", ".join(str(int(i)) for i in sorted(particles[1:])[:8]) + (", ..." if len(particles) > 9 else "")
    return f"{head} (and {len(particles) - 1} more particles: {rest})"


def _free_message(system: System, moving: np.ndarray, direction: str) -> str:
    return (f"the static problem has a free rigid-body mode: {_who(system, moving)} can move along {direction} "
            f"with nothing resisting it. Hold it: add a wall against it, fix that dof (Scene.restrict_dofs, "
            f"Scene.free), or load it against a contact")


def _refuse_free_mode(system: System, linear: _FreeSolver, u: np.ndarray) -> None:
    """At the solution: an InputError naming a free mode if the tangent has one."""
    rhs = np.random.default_rng(0).normal(size=system.ndof)
    mode = _free_mode(system, linear, u, rhs)
    if mode is not None:
        moving, direction = _moving(system, mode)
        raise InputError(_free_message(system, moving, _direction(direction)))


def _open_contacts(system: System, u: np.ndarray, moving: np.ndarray) -> list[str]:
    """The elements between the moving particles and the rest (or on a moving particle alone)
    that carry no force at ``u``: the contacts the load pulls open."""
    inside = np.zeros(system.n, dtype=bool)
    inside[moving] = True
    found = []
    for bg, force in zip(system.groups, system.contact_forces(u)):
        ins = inside[bg.group.nodes]
        links = ins.any(axis=1) & (~ins.all(axis=1) | (bg.group.nodes.shape[1] == 1))
        for k in np.flatnonzero(links & (force == 0.0)):
            found.append(f"the {bg.etype.name} element of group {bg.name!r} on particles {bg.group.nodes[k].tolist()}")
    return found


def _refuse_unheld_load(system: System, linear: _FreeSolver, u: np.ndarray, r: np.ndarray) -> None:
    """Where Newton failed: an InputError if the load drives a free mode (tension or nothing there)."""
    mode = _free_mode(system, linear, u, -r)
    if mode is None:
        return
    if float(mode @ -r) < 0.0:
        mode = -mode  # orient the mode the way the load drives it
    moving, direction = _moving(system, mode)
    opened = _open_contacts(system, u, moving)
    if not opened:
        raise InputError(_free_message(system, moving, _direction(direction)) + "; the load drives this mode, "
                         "so the packing has no equilibrium")
    more = f" (and {len(opened) - 1} more)" if len(opened) > 1 else ""
    raise InputError(f"the load pulls {_who(system, moving)} along {_direction(direction)}, away from what holds "
                     f"it: {opened[0]}{more} would have to carry tension, and a contact only pushes. Reverse the "
                     "load, or hold those particles (a wall behind them, or fix the dof)")


def _refuse_overlap(system: System, u: np.ndarray, limit: float) -> None:
    """An InputError if the equilibrium compresses a contact past ``limit`` of its smaller radius."""
    U = system.as_points(u)
    R = system.props.R
    for bg in system.groups:
        energy = bg.etype.energy(U, system.X, bg.group, bg.params)
        compression = bg.etype.peak_compression(bg.group, bg.params, np.maximum(energy, 0.0))
        if compression is None or len(bg.group) == 0:
            continue
        ratio = compression / R[bg.group.nodes].min(axis=1)
        k = int(np.argmax(ratio))
        if ratio[k] > limit:
            raise InputError(
                f"the load cannot be held within the elastic Hertz model: at equilibrium the {bg.etype.name} element "
                f"of group {bg.name!r} on particles {bg.group.nodes[k].tolist()} is compressed by {compression[k]:.3e} m, "
                f"{100 * ratio[k]:.3g} % of the smaller radius, past the small-strain limit of {100 * limit:g} %; "
                "reduce the load")


# --- the transient's starting scene --------------------------------------------------------------
def _carry(scene: Scene, U: np.ndarray, held: np.ndarray, props=None) -> None:
    """Move each held particle with the mean displacement of the particles it shares elements with,
    then along its initial velocity to where its elements just touch (:func:`_touching`)."""
    is_held = np.zeros(scene.n, dtype=bool)
    is_held[held] = True
    system = System(scene, props) if held.size else None
    for h in held:
        neighbours = set()
        for g in scene.elements.values():
            rows = g.nodes[(g.nodes == h).any(axis=1)]
            neighbours.update(int(i) for i in rows.ravel() if not is_held[i])
        if neighbours:
            U[h] = U[sorted(neighbours)].mean(axis=0)
            _touching(system, U, int(h))


def _touching(system: System, U: np.ndarray, h: int) -> None:
    """Slide particle ``h`` along its initial velocity to the last position where none of its
    elements carries a force (bisection): a striker carried between two targets that moved apart
    overlaps them, one that trails its target stands off; placed so, it just touches."""
    speed = np.linalg.norm(system.scene.velocity0[h])
    if speed == 0.0:
        return
    direction = system.scene.velocity0[h] / speed
    mine = [np.flatnonzero((bg.group.nodes == h).any(axis=1)) for bg in system.groups]
    reach = 10.0 * float(np.abs(U).max()) or float(system.props.R[h])

    def loaded(t: float) -> bool:
        W = U.copy()
        W[h] = U[h] + t * direction
        return any(np.any(f[k] > 0.0) for f, k in zip(system.contact_forces(W.ravel()), mine))

    lo, hi = (-reach, 0.0) if loaded(0.0) else (0.0, reach)
    if loaded(lo) or not loaded(hi):
        return  # nothing to touch along the way
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        lo, hi = (lo, mid) if loaded(mid) else (mid, hi)
    U[h] += lo * direction


def _rebased(scene: Scene, U: np.ndarray) -> Scene:
    """``scene`` with every element group rebased on the state ``U``."""
    elements = {name: get_element_type(g.kind).rebase(g, U, scene.X) for name, g in scene.elements.items()}
    return replace(scene, elements=elements)
