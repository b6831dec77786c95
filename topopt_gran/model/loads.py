"""Prescribed static loads on a scene: a force on particles, a wall moved along its normal.

A load is scene data, applied at a fraction of its full value (the static solve's load steps,
``topopt_gran.solve.static``): a :class:`Force` adds ``dead_load`` elements (group ``loads``), which
stay on in the transient; a :class:`WallMove` pushes a wall into the packing by raising the
``delta0`` of that wall's contacts (the walls of ``lattice.build_scene`` are tagged by name). The
scene given is never modified.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.element import ElementGroup
from topopt_gran.model.scene import Scene

#: The element group of the forces.
LOAD_GROUP = "loads"
#: The element group of the wall contacts (``lattice.build_scene``).
WALL_GROUP = "walls"


def _finite(label: str, value) -> np.ndarray:
    a = np.asarray(value, dtype=float) if not isinstance(value, str) else np.array(np.nan)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{label}={value!r}: give finite numbers")
    return a


@dataclass(frozen=True)
class Force:
    """A total force ``vector`` (N, one component per axis) shared equally by the particles ``on``:
    a particle index, a list of them, or the name of a particle group of the scene (a face)."""

    on: object
    vector: tuple

    def particles(self, scene: Scene) -> np.ndarray:
        idx = scene.group(self.on) if isinstance(self.on, str) else np.atleast_1d(np.asarray(self.on))
        if idx.dtype.kind not in "iu" or idx.size == 0 or idx.min() < 0 or idx.max() >= scene.n:
            raise InputError(f"Force on={self.on!r}: give particle indices in [0, {scene.n}) or a particle group name")
        return idx.astype(np.int64)

    def apply(self, scene: Scene, fraction: float) -> Scene:
        f = _finite("Force vector", self.vector)
        if f.shape != (scene.dim,):
            raise InputError(f"Force vector={self.vector!r}: give {scene.dim} components (N), one per axis")
        size = float(np.linalg.norm(f))
        if size == 0.0:
            return scene
        idx = self.particles(scene)
        m = len(idx)
        group = ElementGroup("dead_load", idx.reshape(m, 1),
                             {"n": np.tile(f / size, (m, 1)), "F": np.full(m, fraction * size / m)})
        old = scene.elements.get(LOAD_GROUP)
        if old is not None:
            group = ElementGroup("dead_load", np.vstack([old.nodes, group.nodes]),
                                 {k: np.concatenate([old.data[k], group.data[k]]) for k in group.data})
        return replace(scene, elements={**scene.elements, LOAD_GROUP: group})


@dataclass(frozen=True)
class WallMove:
    """The wall ``wall`` (a name of ``lattice.build_scene``'s walls: ``right``, ``upper_left`` ...)
    moved ``amount`` metres along its normal into the packing."""

    wall: str
    amount: float

    def apply(self, scene: Scene, fraction: float) -> Scene:
        amount = float(_finite("WallMove amount", self.amount))
        walls = scene.elements.get(WALL_GROUP)
        tags = {} if walls is None else walls.tags
        if self.wall not in tags:
            raise InputError(f"WallMove wall={self.wall!r}: the scene has no such wall; its walls: "
                             f"{', '.join(sorted(tags)) or '(none)'}")
        delta0 = walls.data["delta0"].copy()
        delta0[tags[self.wall]] += fraction * amount
        moved = ElementGroup(walls.kind, walls.nodes, {**walls.data, "delta0": delta0}, dict(walls.tags))
        return replace(scene, elements={**scene.elements, WALL_GROUP: moved})


def apply_loads(scene: Scene, loads, fraction: float = 1.0) -> Scene:
    """``scene`` with every load of ``loads`` applied at ``fraction`` of its value."""
    for load in loads:
        if not hasattr(load, "apply"):
            raise InputError(f"load {load!r}: give topopt_gran.model.loads.Force or WallMove objects")
        scene = load.apply(scene, fraction)
    return scene


@dataclass(frozen=True)
class Precompression:
    """How a precompressed scene was made: the unloaded ``base`` scene, its ``loads`` and the static
    solve's ``options`` (``solve.static.solve_static``'s keywords). A precompressed scene carries it
    (``Scene.precompression``) because its equilibrium depends on the particle properties (the Hertz
    constants): a run at another design solves the static problem again from ``base``
    (``solve.static.at_design``), and the gradient adds the static problem's adjoint
    (``adjoint.static``)."""

    base: Scene
    loads: tuple
    options: dict

    def forces(self) -> list[Force]:
        """The :class:`Force` loads, in the order their ``dead_load`` elements were added."""
        return [load for load in self.loads if isinstance(load, Force)]
