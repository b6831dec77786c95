"""Three-dimensional packings: simple cubic, BCC, FCC and HCP crystals of touching spheres, their
interstitial intruder sites, planar walls with an opening for the striker, a striker aimed along a
lattice direction, named groups (faces, layers, the impact axis) and the design's symmetry pairs.

The 3-D counterpart of :mod:`topopt_gran.model.lattice` (whose :class:`~topopt_gran.model.lattice.Layout`,
:class:`~topopt_gran.model.lattice.Wall` and :func:`~topopt_gran.model.lattice.build_scene` it uses:
contacts are the touching pairs of the layout, whatever its dimension).

Lattices (bead radius ``R``; ``n_x x n_y x n_z`` counts along the axes; docs/three_d.md):

- ``sc``: beads at ``2R (i, j, k)``; coordination 6. Sites ``cube``: the ``(n_x-1)(n_y-1)(n_z-1)``
  cube centres, radius ``(sqrt 3 - 1) R`` (touching the 8 corners).
- ``bcc``: cubic cell ``a = 4R / sqrt 3``, ``n_x n_y n_z`` corners plus ``(n_x-1)(n_y-1)(n_z-1)``
  body centres; coordination 8.
- ``fcc``: the points ``sqrt(2) R (i, j, k)``, ``0 <= i < n_x`` ..., with ``i + j + k`` even (the
  cubic cell ``a = 2 sqrt(2) R`` spans two counts); coordination 12. Sites ``octahedral`` (the odd
  points, radius ``(sqrt 2 - 1) R``, 6 neighbours) and ``tetrahedral`` (the centres of the small
  cubes, radius ``(sqrt(3/2) - 1) R``, 4 neighbours).
- ``hcp``: close-packed layers in x-y (rows along x, ``2R`` apart in a row, ``sqrt(3) R`` between
  rows, every other row shifted by ``R``), ``n_x`` beads per row, ``n_y`` rows, ``n_z`` layers stacked
  ABAB along z ``2 sqrt(2/3) R`` apart; coordination 12. Sites ``octahedral`` and ``tetrahedral``
  between two layers, with the radii of FCC.

A site is kept only where its whole shell of neighbours exists (a pocket in a face is no site).
Faces are named as in 2-D, plus z: ``left``/``right`` (-x/+x), ``bottom``/``top`` (-y/+y),
``back``/``front`` (-z/+z).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.model.lattice import Layout, Wall, build_scene
from topopt_gran.model.limits import check_particles
from topopt_gran.model.loads import WALL_GROUP, Force
from topopt_gran.model.materials import BEAD_RADIUS, get_material
from topopt_gran.model.scene import Scene

LATTICES = ("sc", "bcc", "fcc", "hcp")
#: interior coordination number of each lattice
COORDINATION = {"sc": 6, "bcc": 8, "fcc": 12, "hcp": 12}
#: the interstitial sites each lattice has
SITE_KINDS = {"sc": ("cube",), "bcc": (), "fcc": ("octahedral", "tetrahedral"), "hcp": ("octahedral", "tetrahedral")}
#: intruder radius / R that touches the site's whole shell exactly, and the shell's size
SITE_RADIUS = {"cube": math.sqrt(3.0) - 1.0, "octahedral": math.sqrt(2.0) - 1.0,
               "tetrahedral": math.sqrt(1.5) - 1.0}
SITE_SHELL = {"cube": 8, "octahedral": 6, "tetrahedral": 4}
#: face name -> (axis, side)
FACES = {"left": (0, -1), "right": (0, 1), "bottom": (1, -1), "top": (1, 1), "back": (2, -1), "front": (2, 1)}
TOUCH_TOL = 1e-9  # relative gap of touching particles (as lattice.build_scene)
RADIUS = Param("bead radius", "m", 0.0, 1.0, low_open=True)
COUNT = Param("a number of beads along an axis", "beads", 1, 10_000)
HCP_LAYER = 2.0 * math.sqrt(2.0 / 3.0)  # layer spacing / R of close-packed layers


# --------------------------------------------------------------------------- checked arguments
def _choice(what: str, value, choices) -> str:
    if not isinstance(value, str) or value not in choices:
        raise InputError(f"{what}={value!r}: unknown; use one of {', '.join(choices)}")
    return value


def _count(name: str, value) -> int:
    return check_arg(name, int(value) if isinstance(value, np.integer) else value, int, COUNT)


def _radius(R, name: str = "R") -> float:
    return float(check_arg(name, float(R) if isinstance(R, np.floating) else R, float, RADIUS))


def _counts3(counts) -> tuple:
    """``n`` or ``(n_x, n_y, n_z)``."""
    c = tuple(counts) if isinstance(counts, (tuple, list, np.ndarray)) else (counts,) * 3
    if len(c) != 3:
        raise InputError(f"counts={counts!r}: give one number of beads per edge or three (n_x, n_y, n_z)")
    return c


def lattice_direction(direction) -> np.ndarray:
    """A unit vector from a lattice direction: ``"[100]"``, ``"[1-10]"`` (one digit per index, a
    minus before a negative one) or three numbers ``(1, 1, 0)``, in the packing's x, y, z axes."""
    if isinstance(direction, str):
        m = re.fullmatch(r"\[?(-?\d)(-?\d)(-?\d)\]?", direction.strip())
        if m is None:
            raise InputError(f"direction={direction!r}: unknown; write a lattice direction as '[100]', '[110]', "
                             "'[1-10]' (one digit per index) or as three numbers (1, 1, 0)")
        d = np.array([int(g) for g in m.groups()], dtype=float)
    else:
        try:
            d = np.asarray(direction, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise InputError(f"direction={direction!r}: give three numbers (1, 0, 0) or a string '[100]'") from None
    norm = float(np.linalg.norm(d))
    if not (np.all(np.isfinite(d)) and norm > 0):
        raise InputError(f"direction={direction!r}: needs finite components, not all zero, e.g. '[100]'")
    return d / norm


# --------------------------------------------------------------------------- crystals
@dataclass
class Crystal:
    """Bead centres ``X`` ``(n, 3)`` of a lattice and their integer grid labels ``cell`` ``(n, 3)``
    (sc, fcc, hcp: ``(i, j, k)``; bcc: ``2 (i, j, k)`` for corners, ``+1`` for body centres)."""

    lattice: str
    counts: tuple
    R: float
    X: np.ndarray
    cell: np.ndarray
    _index: dict = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return len(self.X)

    def bead(self, i: int, j: int, k: int) -> int:
        """Index of the bead labelled ``(i, j, k)``."""
        if self._index is None:
            self._index = {tuple(c): b for b, c in enumerate(self.cell.tolist())}
        try:
            return self._index[(int(i), int(j), int(k))]
        except KeyError:
            raise InputError(f"the {self.lattice} crystal {self.counts} has no bead labelled ({i}, {j}, {k}); "
                             "see Crystal.cell for the labels") from None


def _grid(nx: int, ny: int, nz: int) -> np.ndarray:
    return np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)


def _sc(nx, ny, nz, R):
    g = _grid(nx, ny, nz)
    return 2.0 * R * g, g


def _bcc(nx, ny, nz, R):
    a = 4.0 * R / math.sqrt(3.0)
    corners, centres = _grid(nx, ny, nz), _grid(max(nx - 1, 0), max(ny - 1, 0), max(nz - 1, 0))
    return np.vstack([a * corners, a * (centres + 0.5)]), np.vstack([2 * corners, 2 * centres + 1])


def _fcc(nx, ny, nz, R):
    g = _grid(nx, ny, nz)
    g = g[g.sum(axis=1) % 2 == 0]
    return math.sqrt(2.0) * R * g, g


def _layer_offset(shift: int, R: float) -> np.ndarray:
    """x-y offset of close-packed layer type A (0), B (1) or C (2): over the hollows of A."""
    return np.multiply.outer(shift, np.array([R, R / math.sqrt(3.0)]))


def _layer(ii, jj, shift, R):
    """x-y centres of a close-packed layer's beads ``(i, j)`` (``i`` along the row, ``j`` the row)."""
    xy = np.column_stack([2.0 * R * ii + R * (jj % 2), math.sqrt(3.0) * R * jj])
    return xy + _layer_offset(shift, R)


def _hcp(nx, ny, nz, R):
    g = _grid(nx, ny, nz)
    xy = _layer(g[:, 0], g[:, 1], g[:, 2] % 2, R)
    return np.column_stack([xy, HCP_LAYER * R * g[:, 2]]), g


_POINTS = {"sc": _sc, "bcc": _bcc, "fcc": _fcc, "hcp": _hcp}


def crystal(lattice: str, nx: int, ny: int, nz: int, R: float = BEAD_RADIUS) -> Crystal:
    """The beads of a ``lattice`` packing ``nx x ny x nz`` (module docstring), touching exactly."""
    lattice = _choice("lattice", lattice, LATTICES)
    nx, ny, nz = (_count(name, v) for name, v in (("n_x", nx), ("n_y", ny), ("n_z", nz)))
    R = _radius(R)
    check_particles(2 * nx * ny * nz, f"a {nx} x {ny} x {nz} {lattice} packing (beads and sites)")
    X, cell = _POINTS[lattice](nx, ny, nz, R)
    return Crystal(lattice, (nx, ny, nz), R, X, cell.astype(np.int64))


# --------------------------------------------------------------------------- interstitial sites
@dataclass
class Sites:
    """Interstitial sites of one kind: centres ``X`` ``(m, 3)``, the radius ``r`` that touches the
    shell exactly and the shell's bead indices ``shell`` ``(m, SITE_SHELL[kind])``."""

    kind: str
    X: np.ndarray
    r: float
    shell: np.ndarray

    def __len__(self) -> int:
        return len(self.X)


def site_radius(kind: str, R: float = BEAD_RADIUS) -> float:
    """The intruder radius that touches every bead of a ``kind`` site's shell."""
    return SITE_RADIUS[_choice("site kind", kind, tuple(SITE_RADIUS))] * _radius(R)


def _cube_candidates(cr: Crystal) -> np.ndarray:
    nx, ny, nz = cr.counts
    return 2.0 * cr.R * (_grid(max(nx - 1, 0), max(ny - 1, 0), max(nz - 1, 0)) + 0.5)


def _fcc_candidates(cr: Crystal, kind: str) -> np.ndarray:
    nx, ny, nz = cr.counts
    if kind == "octahedral":
        g = _grid(nx, ny, nz)
        return math.sqrt(2.0) * cr.R * g[g.sum(axis=1) % 2 == 1]
    return math.sqrt(2.0) * cr.R * (_grid(max(nx - 1, 0), max(ny - 1, 0), max(nz - 1, 0)) + 0.5)


def _hcp_candidates(cr: Crystal, kind: str) -> np.ndarray:
    """Between layers ``k`` (type ``a``) and ``k + 1`` (type ``b``): octahedral sites over the third
    type at mid-height, tetrahedral ones over ``a`` at 3/4 and over ``b`` at 1/4 of the spacing."""
    nx, ny, nz = cr.counts
    R, h = cr.R, HCP_LAYER * cr.R
    ij = _grid(nx + 2, ny + 2, 1)[:, :2] - 1  # one row and column beyond the layer: shells are filtered
    out = []
    for k in range(nz - 1):
        a, b = k % 2, (k + 1) % 2
        z0 = h * k
        levels = [(3 - a - b, 0.5)] if kind == "octahedral" else [(a, 0.75), (b, 0.25)]
        for shift, frac in levels:
            xy = _layer(ij[:, 0], ij[:, 1], shift, R)
            out.append(np.column_stack([xy, np.full(len(xy), z0 + frac * h)]))
    return np.vstack(out) if out else np.zeros((0, 3))


def interstitial_sites(cr: Crystal, kind: str) -> Sites:
    """The ``kind`` sites of crystal ``cr`` whose whole shell exists, ordered by x, y, z."""
    kinds = SITE_KINDS[cr.lattice]
    if kind not in kinds:
        raise InputError(f"site kind {kind!r}: a {cr.lattice} packing has "
                         + (f"the sites {', '.join(kinds)}" if kinds else "no interstitial sites here; use sc, fcc "
                            "or hcp"))
    if cr.lattice == "sc":
        cand = _cube_candidates(cr)
    elif cr.lattice == "fcc":
        cand = _fcc_candidates(cr, kind)
    else:
        cand = _hcp_candidates(cr, kind)
    r = SITE_RADIUS[kind] * cr.R
    reach = (cr.R + r) * (1.0 + TOUCH_TOL)
    shells = cKDTree(cr.X).query_ball_point(cand, reach) if len(cand) else []
    keep = [m for m, s in enumerate(shells) if len(s) == SITE_SHELL[kind]]
    X = cand[keep].reshape(-1, 3)
    shell = np.array([sorted(shells[m]) for m in keep], dtype=np.int64).reshape(-1, SITE_SHELL[kind])
    order = np.lexsort((X[:, 2], X[:, 1], X[:, 0]))
    return Sites(kind, X[order], r, shell[order])


# --------------------------------------------------------------------------- walls, striker, groups
def face_walls(X, R, faces=tuple(FACES)) -> dict[str, Wall]:
    """Planar walls on the named ``faces`` of the particles ``X`` ``(n, 3)``, radii ``R``: each touches
    the particles that reach furthest along its outward normal."""
    X, R = np.asarray(X, float), np.broadcast_to(np.asarray(R, float), (len(X),))
    walls = {}
    for name in (faces,) if isinstance(faces, str) else faces:
        axis, side = FACES[_choice("face", name, tuple(FACES))]
        n = np.zeros(3)
        n[axis] = side
        walls[name] = Wall(n * float(np.max(X @ n + R)), n)
    return walls


def face_groups(X, R, faces=tuple(FACES), tol: float = TOUCH_TOL) -> dict[str, np.ndarray]:
    """``{face: indices}``: the particles of ``X`` that a wall on that face would touch."""
    X, R = np.asarray(X, float), np.broadcast_to(np.asarray(R, float), (len(X),))
    out = {}
    for name, w in face_walls(X, R, faces).items():
        reach = X @ w.normal + R
        out[name] = np.flatnonzero(reach >= reach.max() - tol * R)
    return out


def layers(X, axis: int, R: float, tol: float = TOUCH_TOL) -> list[np.ndarray]:
    """The particles of ``X`` in planes normal to ``axis`` (0, 1, 2), ordered along it; a plane holds
    the centres within ``tol R`` of each other's coordinate."""
    if axis not in (0, 1, 2):
        raise InputError(f"axis={axis!r}: use 0 (x), 1 (y) or 2 (z)")
    c = np.asarray(X, float)[:, axis]
    order = np.argsort(c, kind="stable")
    cuts = np.flatnonzero(np.diff(c[order]) > tol * R) + 1
    return [np.sort(part) for part in np.split(order, cuts)]


def line_group(X, through, direction, R: float, tol: float = TOUCH_TOL) -> np.ndarray:
    """The particles whose centres lie on the line through ``through`` along ``direction`` (within
    ``tol R``), ordered along it: the impact axis."""
    d = lattice_direction(direction)
    w = np.asarray(X, float) - np.asarray(through, float)
    along = w @ d
    off = np.linalg.norm(w - along[:, None] * d, axis=1)
    on = np.flatnonzero(off <= tol * R)
    return on[np.argsort(along[on], kind="stable")]


def aim_striker(lay: Layout, aim, direction, R: float = BEAD_RADIUS, material: str = "steel") -> tuple[int, list]:
    """A striker of radius ``R`` on the line through the point ``aim`` (a bead's or a site's centre)
    along ``direction``, moved back along it until it only touches what it meets first; returns its
    index and the particles it touches (give them to ``build_scene(no_wall_contact=...)``: the
    opening of the wall the striker comes through)."""
    d = lattice_direction(direction)
    R = _radius(R)
    P, Rb = np.array(lay.X, float), np.array(lay.R, float)
    aim = np.asarray(aim, float).reshape(3)
    w = P - aim
    along = w @ d
    reach = (Rb + R) ** 2 - (np.sum(w * w, axis=1) - along**2)  # > 0: the particle is on the striker's path
    on_path = reach >= 0.0
    if not np.any(on_path):
        raise InputError(f"a striker aimed at {aim.tolist()} along {d.round(6).tolist()} meets no particle; "
                         "aim at a bead or a site of the packing")
    s = float(np.max(np.sqrt(reach[on_path]) - along[on_path]))  # back from aim until clear of all on its path
    centre = aim - s * d
    gap = np.linalg.norm(P - centre, axis=1) - Rb - R
    targets = [int(i) for i in np.flatnonzero(np.abs(gap) <= TOUCH_TOL * (Rb + R))]
    return lay.add(centre, R, material, kind="striker"), targets


# --------------------------------------------------------------------------- precompression
#: The loads of a precompressed packing (docs/three_d.md, "Precompression"): ``(loaded face, unit
#: direction, holding wall)``. Every bead of the face is pushed along the direction, against the
#: wall of the opposite face; one load per axis, because a load along x alone leaves the beads free
#: sideways (a Hertz contact has no stiffness across its normal, and the x-lines of a simple-cubic
#: packing touch each other only through y and z contacts).
SQUEEZE = (("left", (1.0, 0.0, 0.0), "right"), ("top", (0.0, -1.0, 0.0), "bottom"),
           ("front", (0.0, 0.0, -1.0), "back"))


def squeeze_loads(scene: Scene, F0: float) -> list[Force]:
    """``F0`` (N) on every bead of each loaded face of :data:`SQUEEZE` (the scene's ``face_<name>``
    groups), along its direction; refuses a scene without the holding walls, naming them."""
    walls = scene.elements.get(WALL_GROUP)
    holding = [wall for _, _, wall in SQUEEZE]
    missing = sorted(set(holding) - set({} if walls is None else walls.tags))
    if missing:
        raise InputError(f"F0={F0:g} N presses the packing against its {', '.join(holding)} walls, and it has "
                         f"no {', '.join(missing)} wall: build it with walls on those faces "
                         "(lattice3d.crystal_packing(walls=...)) or use F0=0")
    loads = []
    for face, direction, _ in SQUEEZE:
        beads = scene.group(f"face_{face}")
        loads.append(Force(beads, tuple(F0 * len(beads) * np.asarray(direction))))
    return loads


# --------------------------------------------------------------------------- design symmetry
@dataclass(frozen=True)
class Mirror:
    """The mirror plane ``x[axis] = at``."""

    axis: int
    at: float

    def __call__(self, X: np.ndarray) -> np.ndarray:
        Y = np.array(X, float)
        Y[:, self.axis] = 2.0 * self.at - Y[:, self.axis]
        return Y


@dataclass(frozen=True)
class Rotation4:
    """A quarter turn about the line through ``through`` along ``axis`` (0, 1, 2)."""

    axis: int
    through: tuple

    def __call__(self, X: np.ndarray) -> np.ndarray:
        a, b = [c for c in range(3) if c != self.axis]
        c0 = np.asarray(self.through, float)
        Y = np.array(X, float)
        Y[:, a] = c0[a] - (X[:, b] - c0[b])
        Y[:, b] = c0[b] + (X[:, a] - c0[a])
        return Y


def symmetry_pairs(points, operations, tol: float | None = None) -> np.ndarray:
    """``(k, 2)`` pairs ``(i, j)``, ``i < j``, of points mapped onto each other by one of the
    ``operations`` (:class:`Mirror`, :class:`Rotation4`): the ``pairs`` of
    ``topopt_gran.design.DesignMap.build``, which gives every chain of pairs (an orbit of the
    symmetry group) one variable. Raises InputError naming a point whose image is not a point."""
    X = np.atleast_2d(np.asarray(points, float))
    if len(X) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if X.shape[1] != 3:
        raise InputError(f"symmetry_pairs takes 3-D points, got {X.shape[1]} coordinates each")
    tol = 1e-9 * max(float(np.ptp(X, axis=0).max()), 1e-300) if tol is None else tol
    tree, out = cKDTree(X), []
    for op in operations:
        where = np.asarray(getattr(op, "at", getattr(op, "through", np.nan)), float).ravel()
        if (not isinstance(op, (Mirror, Rotation4)) or op.axis not in (0, 1, 2)
                or where.size != (1 if isinstance(op, Mirror) else 3) or not np.all(np.isfinite(where))):
            raise InputError(f"symmetry operation {op!r}: use Mirror(axis, at) or Rotation4(axis, through), "
                             "axis 0, 1 or 2, a finite at, through a point (x, y, z)")
        dist, j = tree.query(op(X), distance_upper_bound=tol)
        lost = np.flatnonzero(~np.isfinite(dist))
        if lost.size:
            i = int(lost[0])
            raise InputError(f"point {i} at {X[i].tolist()} has no image under {op} ({lost.size} unmatched); "
                             "make the design region symmetric or drop that symmetry")
        i = np.arange(len(X))
        out.append(np.sort(np.stack([i, j], axis=1)[i != j], axis=1))
    return np.unique(np.vstack(out), axis=0).astype(np.int64) if out else np.zeros((0, 2), dtype=np.int64)


# --------------------------------------------------------------------------- ready-made scenes
@dataclass
class CrystalPacking:
    """A 3-D packing scene plus its crystal, sites, the particle at each site and the striker's
    direction and targets."""

    scene: Scene
    crystal: Crystal
    sites: Sites | None
    site_particle: dict  # site index -> particle index
    direction: np.ndarray
    targets: list


def opening(walls: dict | None, lay: Layout, striker: int, targets) -> dict:
    """What the walls leave out, ``{wall name: particles}``: the striker's opening -- its targets, in
    the walls it comes through (its centre within its radius of the wall's plane, or beyond it) --
    and the striker itself, which is outside the container (aimed at an edge bead it would touch
    the side walls' planes). The targets keep their contacts with every other wall: a corner bead
    struck along [100] still rests on its side walls."""
    c, r = np.asarray(lay.X[striker], float), float(lay.R[striker])
    crossed = {k for k, w in (walls or {}).items()
               if (np.asarray(w.point) - c) @ (w.normal / np.linalg.norm(w.normal)) < r}
    return {k: {striker} | (set(targets) if k in crossed else set()) for k in (walls or {})}


def crystal_packing(lattice: str = "sc", counts=(5, 5, 5), *, R: float = BEAD_RADIUS, material: str = "steel",
                    site_kind: str | None = None, intruders=(), intruder_material: str = "tc",
                    aim=("bead", (0, 2, 2)), direction="[100]", v0: float = 0.1, walls=tuple(FACES),
                    wall_material: str = "delrin", geometry: str = "linearised") -> CrystalPacking:
    """A crystal with intruders at the ``site_kind`` sites ``intruders`` (site indices), a striker and
    walls on the faces ``walls`` (the striker's targets get no contact with the wall it comes through:
    the opening, ``opening``).

    ``aim``: ``("bead", (i, j, k))`` (a bead label), ``("site", m)`` (a site index; needs
    ``site_kind``) or a point ``(x, y, z)``; the striker moves along ``direction`` at ``v0``.
    Scene groups: ``face_<name>`` (the beads of each face), ``impact_axis`` (the particles on the
    line through the striker along ``direction``, the striker first) and ``intruders``.
    """
    cr = crystal(lattice, *_counts3(counts), R)
    v0 = check_arg("v0", float(v0) if isinstance(v0, (int, np.integer)) and not isinstance(v0, bool) else v0,
                   float, Param("striker speed", "m/s", 0.0, 1000.0))
    get_material(material), get_material(intruder_material)
    sites = interstitial_sites(cr, site_kind) if site_kind is not None else None
    lay = Layout()
    for x in cr.X:
        lay.add(x, cr.R, material)
    ids = _add_intruders(lay, sites, intruders, intruder_material)
    d = lattice_direction(direction)
    striker, targets = aim_striker(lay, _aim_point(cr, sites, aim), d, cr.R, material)
    wall_set = face_walls(cr.X, cr.R, walls) if walls else None
    scene = build_scene(lay, wall_set, wall_material, no_wall_contact=opening(wall_set, lay, striker, targets),
                        geometry=geometry)
    scene.velocity0[striker] = v0 * d
    scene.groups.update({f"face_{k}": v for k, v in face_groups(cr.X, cr.R).items()})
    scene.groups["impact_axis"] = line_group(scene.X, scene.X[striker], d, cr.R)
    if ids:
        scene.groups["intruders"] = np.array(list(ids.values()), dtype=np.int64)
    if sites is not None:
        scene.sites = np.array([ids.get(m, -1) for m in range(len(sites))], dtype=np.int64)
    return CrystalPacking(scene, cr, sites, ids, d, targets)


def _add_intruders(lay: Layout, sites: Sites | None, intruders, material: str) -> dict:
    chosen = [int(m) for m in intruders]
    if chosen and sites is None:
        raise InputError("intruders given without site_kind; name the sites they sit in, e.g. site_kind='cube'")
    bad = [m for m in chosen if not 0 <= m < (len(sites) if sites is not None else 0)]
    if bad:
        raise InputError(f"intruder site {bad[0]} is outside the {len(sites)} {sites.kind} sites (0..{len(sites) - 1})")
    return {m: lay.add(sites.X[m], sites.r, material, kind="intruder") for m in dict.fromkeys(chosen)}


def _aim_point(cr: Crystal, sites: Sites | None, aim) -> np.ndarray:
    if isinstance(aim, tuple) and len(aim) == 2 and aim[0] == "bead":
        return cr.X[cr.bead(*aim[1])]
    if isinstance(aim, tuple) and len(aim) == 2 and aim[0] == "site":
        if sites is None or not 0 <= int(aim[1]) < len(sites):
            raise InputError(f"aim={aim!r}: no such site (give site_kind, and a site index in range)")
        return sites.X[int(aim[1])]
    try:
        p = np.asarray(aim, float).reshape(3)
    except (TypeError, ValueError):
        p = np.full(3, np.nan)
    if not np.all(np.isfinite(p)):
        raise InputError(f"aim={aim!r}: give ('bead', (i, j, k)), ('site', m) or a finite point (x, y, z)")
    return p


__all__ = ["COORDINATION", "FACES", "LATTICES", "SITE_KINDS", "SITE_RADIUS", "SITE_SHELL", "SQUEEZE", "Crystal",
           "CrystalPacking", "Mirror", "Rotation4", "Sites", "aim_striker", "crystal", "crystal_packing",
           "face_groups", "face_walls", "interstitial_sites", "lattice_direction", "layers", "line_group",
           "site_radius", "squeeze_loads", "symmetry_pairs"]
