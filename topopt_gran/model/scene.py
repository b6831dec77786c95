"""The scene: particles, their elements, initial conditions and named sets.

A scene holds only what its problem needs: the particles, the element groups
that couple them, which dofs are free, the initial velocities, the probes
whose signals are recorded and the named particle groups (chains, targets).
It is plain data; the assembly turns it into a discrete system.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.element import ElementGroup, get_element_type
from topopt_gran.model.materials import get_material
from topopt_gran.model.validation import check_scene_arrays


@dataclass
class ParticleProps:
    """Per-particle properties, each an ``(n,)`` array. The particles are spheres: their mass
    and its derivatives with respect to the properties are here (the body model)."""

    E: np.ndarray
    nu: np.ndarray
    rho: np.ndarray
    R: np.ndarray

    @property
    def mass(self) -> np.ndarray:
        return self.rho * self.volume

    @property
    def volume(self) -> np.ndarray:
        # point masses of spheres, whatever the space dimension
        return 4.0 / 3.0 * np.pi * self.R**3

    def mass_vjp(self, g_mass: np.ndarray) -> dict[str, np.ndarray]:
        """``g_mass . dm/dprop`` for the properties the mass depends on (a sphere's
        ``m = rho 4/3 pi R^3``: ``dm/drho = V``, ``dm/dR = 3 m / R``)."""
        return {"rho": g_mass * self.volume, "R": g_mass * 3.0 * self.mass / self.R}

    def copy(self) -> "ParticleProps":
        return ParticleProps(self.E.copy(), self.nu.copy(), self.rho.copy(), self.R.copy())


@dataclass
class Scene:
    """Particles plus elements. ``X`` is ``(n, d)``; every per-particle array has length ``n``."""

    X: np.ndarray
    props: ParticleProps
    material: np.ndarray  # (n,) material names (labels; props may be changed by a design)
    elements: dict[str, ElementGroup] = field(default_factory=dict)
    velocity0: np.ndarray | None = None  # (n, d)
    free: np.ndarray | None = None  # (n, d) bool: dof is free
    groups: dict[str, np.ndarray] = field(default_factory=dict)  # named particle sets
    probes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    striker: int | None = None
    kind: np.ndarray | None = None  # (n,) labels: "bead", "intruder", "striker"
    sites: np.ndarray | None = None  # (n_sites,) particle index at each design site, -1 if none
    # how a precompressed scene was made (``model.loads.Precompression``): a design's run solves it again
    precompression: object | None = None

    def __post_init__(self):
        self.X = np.atleast_2d(np.asarray(self.X, dtype=float))
        n, d = self.X.shape
        if self.velocity0 is None:
            self.velocity0 = np.zeros((n, d))
        if self.free is None:
            self.free = np.ones((n, d), dtype=bool)
        if self.kind is None:
            self.kind = np.full(n, "bead", dtype=object)
        self.probes = np.asarray(self.probes, dtype=np.int64)

    @property
    def n(self) -> int:
        return self.X.shape[0]

    @property
    def dim(self) -> int:
        return self.X.shape[1]

    def with_props(self, props: ParticleProps) -> "Scene":
        """The same scene with other particle properties (a design)."""
        return replace(self, props=props)

    def input_energy(self) -> float:
        """Kinetic energy given at t = 0 (the striker's, for impact scenes)."""
        return float(0.5 * np.sum(self.props.mass[:, None] * self.velocity0**2))

    def group(self, name: str) -> np.ndarray:
        try:
            return self.groups[name]
        except KeyError:
            known = ", ".join(sorted(self.groups)) or "(none)"
            raise InputError(f"the scene has no particle group {name!r}; its groups: {known}") from None

    def restrict_dofs(self, components: str) -> "Scene":
        """Allow motion only along the named axes, e.g. ``"x"`` (the 1.5-D model)."""
        axes = {"x": 0, "y": 1, "z": 2}
        bad = [c for c in components if c not in axes or axes[c] >= self.dim]
        if bad or not components:
            raise InputError(f"dofs={components!r}: use a combination of 'xyz'[:dim], e.g. 'xy' or 'x'")
        free = np.zeros_like(self.free)
        for c in components:
            free[:, axes[c]] = self.free[:, axes[c]]
        return replace(self, free=free)

    def validate(self, touch_tol: float = 1e-9) -> None:
        """Check the scene before any simulation; raise InputError naming the problem.

        ``touch_tol``: the relative tolerance of the geometric checks (particles that touch,
        overlap)."""
        check_scene_arrays(self)  # types and shapes first (float64, shapes, indices in range)
        p = self.props
        for name in ("E", "nu", "rho", "R"):
            a = getattr(p, name)
            if not np.all(np.isfinite(a)):
                i = int(np.flatnonzero(~np.isfinite(a))[0])
                raise InputError(f"particle {i}: {name} is not finite ({a[i]})")
        for name, what in (("E", "Young's modulus"), ("rho", "density; the mass is rho 4/3 pi R^3"),
                           ("R", "radius")):
            a = getattr(p, name)
            if np.any(a <= 0):
                i = int(np.flatnonzero(a <= 0)[0])
                raise InputError(f"particle {i}: {name}={a[i]} must be positive ({what}); "
                                 f"fix its material or props.{name}")
        if np.any((p.nu <= -1) | (p.nu >= 0.5)):
            i = int(np.flatnonzero((p.nu <= -1) | (p.nu >= 0.5))[0])
            raise InputError(f"particle {i}: Poisson ratio nu={p.nu[i]} must lie in (-1, 0.5); "
                             "fix its material or props.nu")
        for gname, g in self.groups.items():  # (their indices are checked with the arrays)
            if len(g) == 0:
                raise InputError(f"particle group {gname!r} is empty; give it at least one particle")
        for g in self.elements.values():
            get_element_type(g.kind).check(g, self, touch_tol)  # the element law's own conditions
        self._check_no_overlap(touch_tol)

    def _check_no_overlap(self, touch_tol: float) -> None:
        """No two particles overlap (declared in contact or not): the model has no contact for
        a pair it did not declare, so overlapping particles would pass through each other."""
        from scipy.spatial import cKDTree

        X, R = self.X, self.props.R
        if self.n < 2:
            return
        pairs = cKDTree(X).query_pairs(2.0 * float(R.max()), output_type="ndarray")
        if len(pairs) == 0:
            return
        i, j = pairs[:, 0], pairs[:, 1]
        gap = np.linalg.norm(X[j] - X[i], axis=1) - R[i] - R[j]
        bad = gap < -touch_tol * (R[i] + R[j])
        if np.any(bad):
            k = int(np.flatnonzero(bad)[np.argmin(gap[bad])])
            raise InputError(f"particles {i[k]} and {j[k]} overlap by {-gap[k]:.3e} m (centre distance "
                             f"{gap[k] + R[i[k]] + R[j[k]]:.6e} m < R_i + R_j = {R[i[k]] + R[j[k]]:.6e} m); "
                             "place them touching or apart; a precompression goes in a contact's delta0")


def scene_from_layout(X, R, material, kind=None) -> Scene:
    """A scene of particles at ``X`` with radii ``R`` and material names; no elements yet."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    n = X.shape[0]
    R = np.broadcast_to(np.asarray(R, dtype=float), (n,)).copy()
    material = np.broadcast_to(np.asarray(material, dtype=object), (n,)).copy()
    mats = {m: get_material(m) for m in set(material)}
    props = ParticleProps(
        E=np.array([mats[m].E for m in material]),
        nu=np.array([mats[m].nu for m in material]),
        rho=np.array([mats[m].rho for m in material]),
        R=R,
    )
    return Scene(X=X, props=props, material=material, kind=kind)
