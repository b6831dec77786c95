"""Lattice builders: chains, square and hexagonal packings, two-row channels,
walls with an opening for the striker, and striker placement.

All builders work in the x-y plane (particles carry ``d = 2`` coordinates);
nothing downstream assumes ``d = 2``.

Conventions: the striker travels along +x and hits the packing's left face;
square packings index beads row-major with row 0 at the top
(``y = -2 R r``, ``x = 2 R c``); interstitial site ``(r, c)`` lies between
beads ``(r, c)`` and ``(r + 1, c + 1)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.model.element import ElementGroup
from topopt_gran.model.limits import check_particles
from topopt_gran.model.materials import BEAD_RADIUS, INTRUDER_RADIUS, get_material
from topopt_gran.model.scene import Scene, scene_from_layout

GEOMETRIES = {"linearised": "hertz_sphere", "exact": "hertz_sphere_exact"}


@dataclass
class Layout:
    """Particles being laid out: centres, radii, materials and kinds."""

    X: list = field(default_factory=list)
    R: list = field(default_factory=list)
    material: list = field(default_factory=list)
    kind: list = field(default_factory=list)

    def add(self, x, R, material, kind="bead") -> int:
        get_material(material)
        x = np.asarray(x, dtype=float)
        if self.X and x.shape != self.X[0].shape:
            raise InputError(f"particle {len(self.X)} at {x.tolist()} has {x.size} coordinates, the layout's "
                             f"first has {self.X[0].size}; give every particle the same number of coordinates")
        self.X.append(x)
        self.R.append(float(R))
        self.material.append(material)
        self.kind.append(kind)
        return len(self.X) - 1

    @property
    def n(self) -> int:
        return len(self.X)


def _counts(**counts) -> None:
    """The bead counts of a builder are integers >= 1 (a str or a float is an InputError, not a TypeError)."""
    for name, value in counts.items():
        check_arg(name, int(value) if isinstance(value, np.integer) else value, int, Param("a number of beads", "", 1))


def _check_size(n: int, what: str) -> None:
    """Refuse a layout too large to build, before a single particle is placed (``topopt_gran.model.limits``)."""
    check_particles(n, what)


def chain_layout(n: int, R: float = BEAD_RADIUS, material: str = "steel") -> Layout:
    _counts(n=n)
    _check_size(n, f"a chain of {n} beads")
    lay = Layout()
    for i in range(n):
        lay.add((2.0 * R * i, 0.0), R, material)
    return lay


def square_layout(rows: int, cols: int, R: float = BEAD_RADIUS, material: str = "steel") -> Layout:
    """``rows x cols`` touching beads; bead ``(r, c)`` has index ``r * cols + c``."""
    _counts(rows=rows, cols=cols)
    _check_size(rows * cols + (rows - 1) * (cols - 1), f"a {rows} x {cols} square packing (beads and sites)")
    lay = Layout()
    for r in range(rows):
        for c in range(cols):
            lay.add((2.0 * R * c, -2.0 * R * r), R, material)
    return lay


def square_site_centre(r: int, c: int, R: float = BEAD_RADIUS) -> np.ndarray:
    """Centre of interstitial site ``(r, c)`` of a square packing."""
    return np.array([2.0 * R * c + R, -2.0 * R * r - R])


def add_intruders(lay: Layout, sites, R: float = BEAD_RADIUS, r: float = INTRUDER_RADIUS,
                  material: str = "tc") -> list[int]:
    """Intruders of radius ``r`` at square-packing sites ``[(row, col), ...]``."""
    return [lay.add(square_site_centre(sr, sc, R), r, material, kind="intruder") for sr, sc in sites]


def hex_layout(k: int = 5, R: float = BEAD_RADIUS, material: str = "steel") -> Layout:
    """Hexagonal packing with ``k`` beads per side in vertical columns.

    Columns hold ``k, k+1, ..., 2k-1, ..., k`` beads (61 beads for ``k = 5``),
    spaced ``sqrt(3) R`` apart, beads ``2 R`` apart within a column, centred
    on ``y = 0``. The left and right faces are vertical.
    """
    _counts(k=k)
    if k < 2:
        raise InputError(f"hexagonal packing needs k >= 2 beads per side, got {k}")
    _check_size(3 * k * (k - 1) + 1, f"a hexagonal packing with k = {k}")
    lay = Layout()
    counts = [k + i for i in range(k)] + [2 * k - 2 - i for i in range(k - 1)]
    for ci, m in enumerate(counts):
        x = np.sqrt(3.0) * R * ci
        for j in range(m):
            lay.add((x, R * (m - 1) - 2.0 * R * j), R, material)
    return lay


def channel_layout(n: int, R: float = BEAD_RADIUS, material: str = "steel") -> Layout:
    """Two rows of ``n`` touching beads (row 0 on top)."""
    return square_layout(2, n, R, material)


def planar(lay: Layout, what: str) -> None:
    """Refuse a layout that is not in the x-y plane for a builder that only builds there (it would
    place particles and walls as if the scene were flat; ``lattice3d`` builds in 3-D)."""
    d = lay.X[0].size if lay.X else 2
    if d != 2:
        raise InputError(f"{what} builds in the x-y plane; this layout is {d}-D. Place the striker and walls of a "
                         f"{d}-D scene with topopt_gran.model.lattice3d (aim_striker, face_walls) or yourself "
                         "(Layout.add, Wall(point, normal), build_scene)")


def place_striker(lay: Layout, targets, R: float = BEAD_RADIUS, material: str = "steel") -> int:
    """A striker on the -x side touching every bead in ``targets`` (one or two beads).

    With one target it sits on the target's row; with two it is centred
    between them, touching both. (2-D layouts only.)
    """
    planar(lay, "place_striker")
    T = np.array([lay.X[t] for t in targets])
    Rt = np.array([lay.R[t] for t in targets])
    if len(targets) == 1:
        x = T[0] - np.array([Rt[0] + R, 0.0])
    elif len(targets) == 2:
        y = T[:, 1].mean()
        dy = abs(T[0, 1] - y)
        dist = Rt[0] + R
        if not np.isclose(T[0, 0], T[1, 0]) or dy >= dist:
            raise InputError("a centred striker needs two targets in one column, closer than R_t + R")
        x = np.array([T[0, 0] - np.sqrt(dist**2 - dy**2), y])
    else:
        raise InputError(f"a striker touches one or two beads, got {len(targets)}")
    return lay.add(x, R, material, kind="striker")


@dataclass
class Wall:
    """A flat wall: a point on its surface and its outward normal (pointing into the wall)."""

    point: np.ndarray
    normal: np.ndarray


def bounding_walls_square(lay: Layout, idx) -> dict[str, Wall]:
    """Left, right, top and bottom walls touching the beads ``idx`` (2-D layouts only)."""
    planar(lay, "bounding_walls_square")
    X = np.array([lay.X[i] for i in idx])
    R = np.array([lay.R[i] for i in idx])
    return {
        "left": Wall(np.array([np.min(X[:, 0] - R), 0.0]), np.array([-1.0, 0.0])),
        "right": Wall(np.array([np.max(X[:, 0] + R), 0.0]), np.array([1.0, 0.0])),
        "top": Wall(np.array([0.0, np.max(X[:, 1] + R)]), np.array([0.0, 1.0])),
        "bottom": Wall(np.array([0.0, np.min(X[:, 1] - R)]), np.array([0.0, -1.0])),
    }


def bounding_walls_hex(lay: Layout, idx) -> dict[str, Wall]:
    """The six faces of a hexagonal packing (vertical left/right faces; 2-D layouts only)."""
    planar(lay, "bounding_walls_hex")
    X = np.array([lay.X[i] for i in idx])
    R = np.array([lay.R[i] for i in idx])
    walls = {}
    s, c = 0.5, np.sqrt(3.0) / 2.0
    normals = {
        "left": (-1.0, 0.0), "right": (1.0, 0.0),
        "upper_left": (-s, c), "lower_left": (-s, -c),
        "upper_right": (s, c), "lower_right": (s, -c),
    }
    for name, nrm in normals.items():
        nrm = np.array(nrm)
        reach = X @ nrm + R  # support function of the packing along nrm
        walls[name] = Wall(nrm * np.max(reach), nrm)
    return walls


def build_scene(lay: Layout, walls: dict[str, Wall] | None = None, wall_material: str = "delrin",
                no_wall_contact=(), geometry: str = "linearised", touch_tol: float = 1e-9) -> Scene:
    """Turn a layout into a scene: every touching pair becomes a Hertz contact,
    every particle touching a wall a wall contact (except ``no_wall_contact``,
    e.g. the bead behind the striker's opening: particles, left out of every wall, or
    ``{wall name: particles}``, left out of those walls only)."""
    if geometry not in GEOMETRIES:
        raise InputError(f"geometry={geometry!r}: use one of {', '.join(GEOMETRIES)}")
    scene = scene_from_layout(np.array(lay.X), lay.R, lay.material, kind=np.array(lay.kind, dtype=object))
    R = scene.props.R
    pairs = touching_pairs(scene.X, R, touch_tol)
    e = scene.X[pairs[:, 1]] - scene.X[pairs[:, 0]]
    e /= np.linalg.norm(e, axis=1)[:, None]
    scene.elements["contacts"] = ElementGroup(
        GEOMETRIES[geometry], pairs,
        data={"e": e, "delta0": np.zeros(len(pairs)), "Rsum": R[pairs[:, 0]] + R[pairs[:, 1]]},
    )
    if walls:
        exclude = ({k: set(v) for k, v in no_wall_contact.items()} if isinstance(no_wall_contact, dict)
                   else set(no_wall_contact))
        scene.elements["walls"] = wall_group(scene, walls, wall_material, exclude, touch_tol)
    striker = [i for i, k in enumerate(lay.kind) if k == "striker"]
    scene.striker = striker[0] if striker else None
    return scene


def touching_pairs(X: np.ndarray, R: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """All pairs ``(i, j)``, ``i < j``, whose gap is within ``tol * (R_i + R_j)`` of zero."""
    tree = cKDTree(X)
    cand = tree.query_pairs(2.0 * R.max() * (1.0 + tol), output_type="ndarray")
    if len(cand) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    i, j = cand[:, 0], cand[:, 1]
    gap = np.linalg.norm(X[j] - X[i], axis=1) - R[i] - R[j]
    keep = np.abs(gap) <= tol * (R[i] + R[j])
    pairs = np.sort(cand[keep], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))].astype(np.int64)


def wall_group(scene: Scene, walls: dict[str, Wall], material: str, exclude: set | dict, tol: float) -> ElementGroup:
    mat = get_material(material)
    nodes, normals, tags = [], [], {}
    for name, w in walls.items():
        nrm = w.normal / np.linalg.norm(w.normal)
        dist = (w.point - scene.X) @ nrm  # centre-to-wall distance
        touch = np.flatnonzero(np.abs(dist - scene.props.R) <= tol * scene.props.R)
        skip = exclude.get(name, ()) if isinstance(exclude, dict) else exclude
        touch = [int(i) for i in touch if i not in skip]
        tags[name] = np.arange(len(nodes), len(nodes) + len(touch))
        nodes += touch
        normals += [nrm] * len(touch)
    m = len(nodes)
    return ElementGroup(
        "hertz_wall", np.array(nodes, dtype=np.int64).reshape(m, 1),
        data={"n": np.array(normals).reshape(m, scene.dim), "delta0": np.zeros(m),
              "E_w": np.full(m, mat.E), "nu_w": np.full(m, mat.nu)},
        tags=tags,
    )


def _coefficient(c, n: int, what: str) -> np.ndarray:
    """A damping coefficient (N s/m): a finite number >= 0, or one per element."""
    if np.ndim(c) == 0:
        check_arg(what, float(c) if isinstance(c, (int, np.integer)) and not isinstance(c, bool) else c, float,
                  Param("damping coefficient", "N s/m", 0.0, None), name="c")
    a = np.broadcast_to(np.asarray(c, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(a) & (a >= 0)):
        raise InputError(f"{what}: every damping coefficient must be a finite number >= 0 (N s/m)")
    return a


def add_dashpots(scene: Scene, c, contacts: str = "contacts", name: str = "dashpots") -> Scene:
    """A ``dashpot`` (restitution, ``elements/dashpot.py``) in parallel with every contact of the
    group ``contacts``, coefficient ``c`` (N s/m; one value or one per contact); returns ``scene``."""
    g = scene.elements[contacts]
    e = g.data.get("e")
    if e is None:
        i, j = g.nodes[:, 0], g.nodes[:, 1]
        e = scene.X[j] - scene.X[i]
        e = e / np.linalg.norm(e, axis=1)[:, None]
    scene.elements[name] = ElementGroup("dashpot", g.nodes.copy(), data={
        "e": np.array(e, dtype=float), "delta0": np.array(g.data.get("delta0", np.zeros(len(g))), dtype=float),
        "c": _coefficient(c, len(g), f"dashpot coefficient c of {contacts!r}")})
    return scene


def add_dampers(scene: Scene, particles, c, name: str = "dampers") -> Scene:
    """A ``damper`` (``D = c v`` to the fixed frame, ``elements/damper.py``) on each of ``particles``,
    coefficient ``c`` (N s/m = kg/s); returns ``scene``."""
    idx = np.asarray(particles, dtype=np.int64).reshape(-1, 1)
    scene.elements[name] = ElementGroup("damper", idx, data={"c": _coefficient(c, len(idx), "damper coefficient c")})
    return scene


# --- ready-made scenes ---------------------------------------------------------
@dataclass
class SquarePacking:
    """A square packing scene plus its index helpers."""

    scene: Scene
    rows: int
    cols: int
    site_particle: dict  # (r, c) -> particle index of the intruder at that site

    def bead(self, r: int, c: int) -> int:
        return r * self.cols + c


def square_packing(rows: int = 20, cols: int = 20, intruders=(), intruder_material: str = "tc",
                   bead_material: str = "steel", striker: str | tuple = "centre", v0: float = 0.1,
                   walls: bool = True, wall_material: str = "delrin", geometry: str = "linearised",
                   R: float = BEAD_RADIUS) -> SquarePacking:
    """Square packing with intruders at ``intruders`` sites, a striker and walls.

    ``striker``: ``"centre"`` (between the two central rows; needs an even
    number of rows), or ``("row", r)`` (hitting the first bead of row ``r``).
    The left wall has an opening where the striker enters.
    """
    _counts(rows=rows, cols=cols)
    if rows < 2 or cols < 2:
        raise InputError(f"a square packing needs at least 2 x 2 beads, got {rows} x {cols}")
    lay = square_layout(rows, cols, R, bead_material)
    for (sr, sc) in intruders:
        if not (0 <= sr < rows - 1 and 0 <= sc < cols - 1):
            raise InputError(f"intruder site ({sr}, {sc}) is outside the {rows - 1} x {cols - 1} sites")
    ids = add_intruders(lay, intruders, R, INTRUDER_RADIUS, intruder_material)
    if striker == "centre":
        if rows % 2:
            raise InputError("a centred striker needs an even number of rows")
        targets = [(rows // 2 - 1) * cols, (rows // 2) * cols]
    else:
        targets = [striker[1] * cols]
    s = place_striker(lay, targets, R, bead_material)
    wall_set = bounding_walls_square(lay, range(rows * cols)) if walls else None
    scene = build_scene(lay, wall_set, wall_material, no_wall_contact=targets, geometry=geometry)
    scene.velocity0[s, 0] = v0
    site_particle = dict(zip(map(tuple, intruders), ids))
    scene.sites = np.array([site_particle.get((r, c), -1) for r in range(rows - 1) for c in range(cols - 1)])
    return SquarePacking(scene, rows, cols, site_particle)


@dataclass
class HexPacking:
    """A hexagonal packing scene plus its faces (particle index arrays)."""

    scene: Scene
    columns: list  # particle indices per column, top to bottom
    faces: dict  # face name -> particle indices


def hex_packing(k: int = 5, material: str = "steel", v0: float = 0.155, wall_material: str = "delrin",
                geometry: str = "linearised", R: float = BEAD_RADIUS) -> HexPacking:
    """Hexagonal packing with ``k`` beads per side inside six walls; the striker
    hits the middle bead of the left face along +x through an opening."""
    lay = hex_layout(k, R, material)
    counts = [k + i for i in range(k)] + [2 * k - 2 - i for i in range(k - 1)]
    columns, start = [], 0
    for m in counts:
        columns.append(np.arange(start, start + m))
        start += m
    n_beads = start
    target = int(columns[0][k // 2])
    s = place_striker(lay, [target], R, material)
    walls = bounding_walls_hex(lay, range(n_beads))
    scene = build_scene(lay, walls, wall_material, no_wall_contact=[target], geometry=geometry)
    scene.velocity0[s, 0] = v0
    mid = len(columns) // 2
    faces = {
        "left": columns[0], "right": columns[-1],
        "upper_right": np.array([c[0] for c in columns[mid:]]),
        "lower_right": np.array([c[-1] for c in columns[mid:]]),
        "upper_left": np.array([c[0] for c in columns[:mid + 1]]),
        "lower_left": np.array([c[-1] for c in columns[:mid + 1]]),
        "centre": np.array([columns[mid][len(columns[mid]) // 2]]),
    }
    return HexPacking(scene, columns, faces)
