"""Design maps and parametrisations (MODEL.md section 6).

A :class:`DesignMap` takes the design vector ``x`` (``(n_var,)``, bounds
``[x_min, 1]``) to one or more per-entity fields (``(n_ent,)`` each; entities are
design sites or particles)::

    field_f = P_f x + c_f

with ``P_f`` sparse ``(n_ent, n_var)``. Each designed entity reads exactly one
variable (mirror pairs share one); non-design entities have a zero row and a
fixed value in ``c_f``. Gradients return through ``P_f^T``.

A :class:`Parametrisation` adds the interpolation law and the particles the
entities stand for, and turns ``x`` into :class:`ParticleProps`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from topopt_gran.errors import InputError
from topopt_gran.design.laws import PROPS, Law
from topopt_gran.measures import GREY_TOL, greyness  # noqa: F401  (GREY_TOL re-exported by topopt_gran.design)
from topopt_gran.model.parameters import X_MIN  # noqa: F401  (the design's lower bound, declared with the problems' x0)
from topopt_gran.model.scene import ParticleProps


# --------------------------------------------------------------------------- symmetry
def mirror_pairs(points, axis: int = 1, center: float = 0.0, tol: float | None = None) -> np.ndarray:
    """Pairs ``(i, j)``, ``i < j``, of points that are mirror images about the
    plane ``points[:, axis] = center`` (``y = y0`` for ``axis = 1``).

    ``points``: ``(n, d)``. Points on the plane are their own image and appear in
    no pair. ``tol`` (absolute distance) defaults to ``1e-9`` times the extent of
    the point set. Raises :class:`InputError` naming the first point whose image
    is not in the set.
    """
    X = np.atleast_2d(np.asarray(points, dtype=float))
    if X.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if not 0 <= axis < X.shape[1]:
        raise InputError(f"mirror axis {axis} does not exist for {X.shape[1]}-d points; use 0..{X.shape[1] - 1}")
    if tol is None:
        tol = 1e-9 * max(float(np.ptp(X, axis=0).max()), 1e-300)
    image = X.copy()
    image[:, axis] = 2.0 * center - X[:, axis]
    dist, j = cKDTree(X).query(image, distance_upper_bound=tol)
    lost = np.flatnonzero(~np.isfinite(dist))
    if lost.size:
        i = int(lost[0])
        raise InputError(
            f"point {i} at {X[i].tolist()} has no mirror image about {'xyz'[axis] if axis < 3 else axis} = {center} "
            f"within {tol:.3g} ({lost.size} point(s) unmatched); make the design region symmetric "
            f"or drop the symmetry"
        )
    if np.any(j[j] != np.arange(len(X))):
        i = int(np.flatnonzero(j[j] != np.arange(len(X)))[0])
        raise InputError(f"point {i}: mirror matching is not one-to-one (duplicate points?); remove duplicates")
    i = np.arange(len(X))
    keep = i < j
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


# --------------------------------------------------------------------------- map
class DesignMap:
    """``x -> {field: P_f x + c_f}``; see the module docstring.

    Build with :meth:`build`; the constructor takes the assembled pieces:
    ``P``: field -> sparse ``(n_ent, n_var)``; ``c``: field -> ``(n_ent,)``.
    """

    def __init__(self, n_var: int, P: dict, c: dict, x_min: float = X_MIN):
        self.n_var, self.x_min = int(n_var), float(x_min)
        self.P = {f: sp.csr_matrix(m) for f, m in P.items()}
        self.c = {f: np.asarray(v, dtype=float) for f, v in c.items()}
        self.fields = tuple(self.P)
        shapes = {self.P[f].shape for f in self.fields} | {(len(self.c[f]), self.n_var) for f in self.fields}
        if len(shapes) != 1:
            raise InputError(f"design map pieces disagree in shape: {sorted(shapes)}")
        self.n_entities = self.P[self.fields[0]].shape[0]
        self.PT = {f: self.P[f].T.tocsr() for f in self.fields}
        self.groups, self.n_groups, self._ab = None, None, None  # set by build()

    @classmethod
    def build(cls, n_entities: int, fields: Sequence[str] = ("xi",), design=None, pairs=None,
              fixed: dict | None = None, ranges: dict | None = None, x_min: float = X_MIN) -> "DesignMap":
        """Assemble a map.

        ``design``: bool ``(n_ent,)`` mask or index array of the designed entities
        (default: all); the others are fixed. ``pairs``: ``(k, 2)`` mirrored
        entity pairs that share a variable (from :func:`mirror_pairs`); pairs that chain (the orbits
        of ``topopt_gran.model.lattice3d.symmetry_pairs``) share one variable.
        ``fixed``: field -> scalar or ``(n_ent,)`` value of the non-design
        entities (required for each field if any entity is fixed).
        ``ranges``: field -> ``(lo, hi)``: ``x`` in ``[x_min, 1]`` maps linearly
        onto ``[lo, hi]`` (default ``(x_min, 1)``, the identity); e.g. ``(0, 1)``
        for a phase field makes ``x = x_min`` exactly material B.

        Variables are numbered field-major: for fields ``(xi, phi)``,
        ``x = [xi of group 0..G-1, phi of group 0..G-1]``; groups are ordered by
        their smallest entity index.
        """
        fields = tuple(fields)
        groups = cls._groups(n_entities, design, pairs)  # (n_ent,) group id, -1 fixed
        G = int(groups.max()) + 1 if groups.size and groups.max() >= 0 else 0
        on = np.flatnonzero(groups >= 0)
        P, c = {}, {}
        for k, f in enumerate(fields):
            a, b = cls._affine((ranges or {}).get(f), x_min, f)
            P[f] = sp.csr_matrix((np.full(on.size, a), (on, k * G + groups[on])), shape=(n_entities, len(fields) * G))
            c[f] = np.full(n_entities, b)
            off = groups < 0
            if off.any():
                if fixed is None or f not in fixed:
                    raise InputError(
                        f"{int(off.sum())} entities are not designed but no fixed value of field {f!r} was "
                        f"given; pass fixed={{{f!r}: value}}"
                    )
                c[f][off] = np.broadcast_to(np.asarray(fixed[f], dtype=float), (n_entities,))[off]
        m = cls(len(fields) * G, P, c, x_min)
        m.groups = groups
        m.n_groups = G
        m._ab = {f: cls._affine((ranges or {}).get(f), x_min, f) for f in fields}
        return m

    @staticmethod
    def _affine(rng, x_min, f):
        """``(a, b)`` with ``field = a x + b`` mapping ``[x_min, 1]`` onto ``rng``."""
        if rng is None:
            return 1.0, 0.0
        lo, hi = map(float, rng)
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise InputError(f"range of field {f!r} = {rng}: give finite (lo, hi) with hi > lo")
        a = (hi - lo) / (1.0 - x_min)
        return a, lo - a * x_min

    @staticmethod
    def _groups(n, design, pairs) -> np.ndarray:
        """Group id of every entity (mirror pairs merged), ``-1`` for fixed ones."""
        mask = np.ones(n, dtype=bool)
        if design is not None:
            d = np.asarray(design)
            if d.dtype == bool:
                if d.shape != (n,):
                    raise InputError(f"design mask has shape {d.shape}, expected ({n},)")
                mask = d.copy()
            else:
                if d.size and (d.min() < 0 or d.max() >= n):
                    raise InputError(f"design indices must lie in 0..{n - 1}")
                mask = np.zeros(n, dtype=bool)
                mask[d.astype(np.int64)] = True
        rep = np.arange(n)  # representative (smallest index) of each entity's group
        if pairs is not None:
            pr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
            if pr.size and (pr.min() < 0 or pr.max() >= n):
                raise InputError(f"mirror pairs refer to entities outside 0..{n - 1}")
            bad = np.flatnonzero(mask[pr[:, 0]] != mask[pr[:, 1]])
            if bad.size:
                i, j = pr[bad[0]]
                raise InputError(f"mirror pair ({i}, {j}): one is designed and the other fixed; make both the same")
            # chained pairs (the orbit of a symmetry group, e.g. a four-fold rotation) share one variable
            _, label = connected_components(sp.coo_matrix((np.ones(len(pr)), (pr[:, 0], pr[:, 1])), shape=(n, n)),
                                            directed=False)
            first = np.full(label.max() + 1, n)
            np.minimum.at(first, label, np.arange(n))
            rep = first[label]
        groups = np.full(n, -1, dtype=np.int64)
        reps = np.unique(rep[mask])
        groups[mask] = np.searchsorted(reps, rep[mask])
        return groups

    def __call__(self, x) -> dict:
        """``{field: (n_ent,)}`` for ``x`` ``(n_var,)``."""
        x = np.asarray(x, dtype=float)
        return {f: self.P[f] @ x + self.c[f] for f in self.fields}

    def transpose(self, g_fields: dict) -> np.ndarray:
        """``g_x = sum_f P_f^T g_f``: ``(n_var,)`` from field gradients ``(n_ent,)``
        (fields missing from ``g_fields`` count as zero)."""
        unknown = set(g_fields) - set(self.fields)
        if unknown:
            raise InputError(f"gradient given for unknown design field(s) {sorted(unknown)}; map fields: {self.fields}")
        g = np.zeros(self.n_var)
        for f, v in g_fields.items():
            g += self.PT[f] @ np.asarray(v, dtype=float)
        return g

    def designed(self, field: str) -> np.ndarray:
        """Bool ``(n_ent,)``: entities whose ``field`` depends on ``x``."""
        return np.diff(self.P[field].indptr) > 0

    def x_for(self, values: dict) -> np.ndarray:
        """The uniform design that sets every designed entity's field ``f`` to
        ``values[f]`` (scalar), e.g. an initial guess. Needs a map from :meth:`build`."""
        if self._ab is None:
            raise InputError("x_for needs a map made by DesignMap.build")
        x = np.empty(self.n_var)
        for k, f in enumerate(self.fields):
            a, b = self._ab[f]
            x[k * self.n_groups:(k + 1) * self.n_groups] = (float(values[f]) - b) / a
        return x


# --------------------------------------------------------------------------- parametrisation
class Parametrisation:
    """Map + law + the particles the entities stand for.

    ``particles``: ``(n_ent,)`` particle index of each entity (``scene.sites`` for
    intruder problems); ``-1`` marks an entity with no particle (ignored).
    """

    def __init__(self, map: DesignMap, law: Law, particles, x_min: float | None = None):
        self.map, self.law = map, law
        self.particles = np.asarray(particles, dtype=np.int64)
        self.x_min = map.x_min if x_min is None else float(x_min)
        if self.particles.shape != (map.n_entities,):
            raise InputError(f"{self.particles.shape} particle indices given for {map.n_entities} design entities")
        missing = set(law.fields) - set(map.fields)
        if missing:
            raise InputError(f"the law needs field(s) {sorted(missing)} that the design map does not provide")
        self._on = self.particles >= 0
        used = self.particles[self._on]
        if np.unique(used).size != used.size:
            raise InputError("two design entities refer to the same particle; give each particle one entity")

    @property
    def n_var(self) -> int:
        return self.map.n_var

    @property
    def lower(self) -> np.ndarray:
        return np.full(self.n_var, self.x_min)

    @property
    def upper(self) -> np.ndarray:
        return np.ones(self.n_var)

    def check(self, x) -> np.ndarray:
        """``x`` as a float ``(n_var,)`` array, or :class:`InputError` saying what is wrong
        (strings are not read as numbers)."""
        try:
            raw = np.asarray(x)
        except Exception:  # ragged lists and the like
            raw = np.asarray(None)
        if raw.dtype.kind not in "iuf":
            raise InputError(f"design vector {x!r:.60} is not an array of numbers (dtype {raw.dtype}); "
                             "give a numpy array of floats")
        x = raw.astype(float)
        if x.shape != (self.n_var,):
            raise InputError(f"design vector has shape {x.shape}; this problem has {self.n_var} design variables")
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            raise InputError(f"design variable {int(bad[0])} is {x[bad[0]]} ({bad.size} non-finite); give finite values")
        slack = 1e-12  # optimisers may land on a bound to round-off
        bad = np.flatnonzero((x < self.x_min - slack) | (x > 1.0 + slack))
        if bad.size:
            i = int(bad[0])
            raise InputError(
                f"design variable {i} = {float(x[i])!r} is outside [{self.x_min}, 1] ({bad.size} out of bounds); "
                f"clip it to the bounds"
            )
        return x

    def fields(self, x) -> dict:
        return self.map(self.check(x))

    def props(self, x, base: ParticleProps) -> ParticleProps:
        """A copy of ``base`` with ``E, nu, rho`` of the designed particles set by the law."""
        f = self.fields(x)
        vals = self.law({k: f[k] for k in self.law.fields})
        out = base.copy()
        idx = self.particles[self._on]
        if idx.size and idx.max() >= len(out.E):
            raise InputError(f"design refers to particle {int(idx.max())} but the scene has {len(out.E)} particles")
        for k in PROPS:
            getattr(out, k)[idx] = np.broadcast_to(vals[k], (self.map.n_entities,))[self._on]
        return out

    def props_grad_to_x(self, x, g_props: dict) -> np.ndarray:
        """``df/dx`` ``(n_var,)`` from ``g_props = {"E", "nu", "rho": df/dprop (n_particles,)}``.

        Chain rule: ``df/dfield_f = sum_prop g_prop[particle] * dprop/dfield_f``
        per entity, then ``P^T``. Missing keys count as zero; ``"R"`` is accepted
        and ignored (radii are not designed).
        """
        unknown = set(g_props) - set(PROPS) - {"R"}
        if unknown:
            raise InputError(f"props gradient has unknown key(s) {sorted(unknown)}; use 'E', 'nu', 'rho'")
        f = self.fields(x)
        lf = {k: f[k] for k in self.law.fields}
        d = self.law.grad(lf)
        n_ent = self.map.n_entities
        g_fields = {k: np.zeros(n_ent) for k in self.law.fields}
        idx = self.particles[self._on]
        for prop, g in g_props.items():
            if prop == "R":
                continue
            g_ent = np.zeros(n_ent)
            g_ent[self._on] = np.asarray(g, dtype=float)[idx]
            for k in self.law.fields:
                g_fields[k] += g_ent * np.broadcast_to(d[prop][k], (n_ent,))
        return self.map.transpose(g_fields)

    def greyness(self, x) -> float:
        return greyness(self.check(x), self.x_min, 1.0)

    def particle_values(self, x, n: int) -> np.ndarray:
        """Grey value in [0, 1] of each of ``n`` particles for pictures and VTK files.

        Designed particles: ``xi`` (two-phase), ``phi`` (material problems: 1 =
        material A), ``e`` (modulus law), ``xi (1 + phi) / 2`` (three-phase: empty
        0, material B 1/2, material A 1); the scale of ``law.phases()``. Other
        particles: 1 (striker, lattice beads of fixed material).
        """
        f = self.fields(x)
        if "xi" in f and "phi" in f:
            v = f["xi"] * (1.0 + f["phi"]) / 2.0
        else:
            v = f[next(k for k in ("xi", "phi", "e") if k in f)]
        out = np.ones(n)
        on = self.particles >= 0
        out[self.particles[on]] = np.clip(v[on], 0.0, 1.0)
        return out

    def describe_variables(self, sites=None) -> list[dict]:
        """What each design variable controls: ``{"index", "field", "particles", ["sites"], "lower",
        "upper"}``, the bounds each as ``{"x", "field" (its value there), "phase"}`` (what the
        entities are: a material, "empty", or "near ..." where the field is not exactly 0 or 1).
        ``sites``: the scene's design sites; where the entities are those sites their indices are
        given too."""
        by_sites = sites is not None and np.array_equal(np.asarray(sites), self.particles)
        out = []
        for i in range(self.n_var):
            for f in self.map.fields:
                row = self.map.PT[f].getrow(i)
                if row.nnz == 0:
                    continue
                ents = row.indices
                a, b = float(row.data[0]), float(self.map.c[f][ents[0]])
                names = self.law.field_phases(f) if f in self.law.fields else ("0", "1")
                entry = {"index": i, "field": f, "particles": [int(p) for p in self.particles[ents] if p >= 0]}
                if by_sites:
                    entry["sites"] = [int(e) for e in ents]
                for side, x in (("lower", self.x_min), ("upper", 1.0)):
                    value = a * x + b
                    near = 0 if abs(value) <= abs(value - 1.0) else 1
                    exact = value == float(near)
                    entry[side] = {"x": x, "field": value,
                                   "phase": names[near] if exact else f"near {names[near]} ({f} = {value:.3g})"}
                out.append(entry)
        return out


def parametrise(scene, law: Law, entities=None, mirror_y: float | None = None, design=None,
                fixed: dict | None = None, ranges: dict | None = None, x_min: float = X_MIN,
                tol: float | None = None) -> Parametrisation:
    """Declare a problem's parametrisation in one call.

    ``entities``: particle index of each entity; default ``scene.sites`` if the
    scene has sites, else every particle of kind ``"bead"``. ``mirror_y``: mirror
    symmetry about ``y = mirror_y`` (pairing from the entities' coordinates;
    entities without a particle are paired by nothing and must not be designed
    under symmetry). Other arguments as in :meth:`DesignMap.build`; the map's
    fields are the law's fields.
    """
    if entities is None:
        if scene.sites is not None:
            entities = scene.sites
        else:
            entities = np.flatnonzero(np.asarray(scene.kind) == "bead")
    entities = np.asarray(entities, dtype=np.int64)
    pairs = None
    if mirror_y is not None:
        if np.any(entities < 0):
            raise InputError("mirror symmetry needs a particle at every design entity; some sites are empty (-1)")
        pairs = mirror_pairs(scene.X[entities], axis=1, center=mirror_y, tol=tol)
    m = DesignMap.build(len(entities), law.fields, design=design, pairs=pairs, fixed=fixed, ranges=ranges, x_min=x_min)
    return Parametrisation(m, law, entities, x_min=x_min)
