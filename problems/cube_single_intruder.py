"""``cube_single_intruder``: n x n x n simple-cubic steel packing, one intruder at a cube centre: the energy transmitted along the impacted line vs deflected (the 3-D single_intruder).

docs/problems/cube_single_intruder.md has the measurements.

The striker hits bead ``(0, c, c)``, ``c = n // 2``, along [100] through an opening of the left
wall (walls on all six faces). The intruder, radius ``(sqrt 3 - 1) R`` (touching its 8 corners),
sits in the cube cell ``(c - 1, c, c)``: its shell holds beads ``c - 1`` and ``c`` of the impacted
line and six beads of the three neighbouring x-lines. In a simple-cubic packing the x-lines touch
each other only through intruders, so without one the whole pulse stays on the impacted line.

Chains (named groups; ``i`` counts along x, the intruder's cell is ``i0 = c - 1``):

- ``reflected``: the impacted line, beads ``0..i0``, plus the striker;
- ``transmitted``: the impacted line past the designed cells, beads ``i0 + design_cells..`` (``i0 + 1..``
  for the single intruder);
- ``between``: with ``design_cells > 1``, the impacted-line beads inside the designed cells;
- ``side_y``, ``side_z``, ``diagonal``: the x-lines through ``(c + 1, c)``, ``(c, c + 1)``,
  ``(c + 1, c + 1)`` (the rest of the intruder's shell).

Output: the energy partition (``topopt_gran.analysis.partition``), measured when the transmitted
pulse reaches the right wall; ``partition_deflected = 1 - transmitted - reflected``.

Design (``optimize``): ``design_cells = 0``: the one intruder's existence (one variable).
``design_cells = k >= 1``: TC intruders at the four cube sites around the impacted line in each of
the ``k`` cells ``i0 .. i0 + k - 1``, the sites of a cell tied by ``symmetry`` (``c4``: the
four-fold rotation about the impact axis, one variable per cell; ``mirror_y``: the plane
``y = y_axis``, two; ``none``: four). Objective: minimise the peak total energy of the
``transmitted`` beads (nested p-norm, scaled by the input energy); benchmarks: no intruders, all
design sites.

Precompression (``F0``, N, default 0 = none; docs/three_d.md, "Precompression"): every bead of the
left (impact) face is pushed along +x, of the top face along -y and of the front face along -z by
``F0``, against the right, bottom and back walls (``lattice3d.SQUEEZE``: one load per axis, or the
beads are free sideways), so every x-, y- and z-line of beads is a chain carrying ``F0``. The loads
stay on in the transient, the striker hits the squeezed packing, and each design's run solves the
static problem again (the gradient includes its adjoint). The same ``F0`` on ``cube_dispersion``
and ``fcc_material``.
"""
from __future__ import annotations

import numpy as np

from topopt_gran.analysis import EnergyPartition
from topopt_gran.design import X_MIN, DesignMap, Parametrisation, TwoPhase
from topopt_gran.errors import InputError
from topopt_gran.model import lattice3d
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, PeakValue, Target
from topopt_gran.solve.static import precompress

SIDE_CHAINS = {"side_y": (1, 0), "side_z": (0, 1), "diagonal": (1, 1)}
SYMMETRIES = ("c4", "mirror_y", "none")
SECONDS_PER_BEAD = 6e-5  # automatic t_end per bead along x (single_intruder: 1.2e-3 s for 20 columns)
#: ``F0`` of the 3-D problems (module docstring, "Precompression").
F0_CRYSTAL = Param("static precompression: a force on every bead of the left face along +x, of the top face "
                   "along -y and of the front face along -z, held by the right, bottom and back walls; 0 = none",
                   "N", 0.0, 1e4, low_open=True, auto=0.0)

PARAMETERS = {
    "n": Param("beads per edge of the cube (odd: the impacted line is the centre line)", "beads", 5, 41),
    "t_end": Param("end time; 0 = automatic (6e-5 s per bead along x)", "s", 0.0, 10.0, low_open=True, auto=0.0),
    "design_cells": Param("cells along the impacted line whose 4 sites are designed; 0 = the one intruder",
                          "cells", 0, 40),
    "symmetry": Param("symmetry of the sites of a designed cell", choices=SYMMETRIES),
    "x0": Param("uniform start design; 0 = automatic (1, the intruder as built, for design_cells = 0; else 0.5)",
                "", X_MIN, 1.0, auto=0.0),
    "F0": F0_CRYSTAL,
}


def build(n: int = 9, intruder: str = "tc", v0: float = 0.19, t_end: float = 0.0, geometry: str = "linearised",
          design_cells: int = 0, symmetry: str = "c4", S: float = 8.0, T: float = 8.0, p: float = 3.0,
          q: float = 1.0, x0: float = 0.0, integrator: str = "newmark", dt: float = 1e-6,
          time: str = "sum", F0: float = 0.0) -> Problem:
    if n % 2 == 0:
        raise InputError(f"--set n={n}: needs an odd n (the impacted line is the centre line); try {n + 1}")
    c = n // 2
    i0 = c - 1
    if i0 + design_cells > n - 1:
        raise InputError(f"--set design_cells={design_cells} is out of range: an n = {n} cube has "
                         f"{n - 1 - i0} cells from the intruder's to the far face; give 0 .. {n - 1 - i0}")
    cells = [(i0, c, c)] if design_cells == 0 else [(i, j, k) for i in range(i0, i0 + design_cells)
                                                   for j in (c - 1, c) for k in (c - 1, c)]
    pk = lattice3d.crystal_packing("sc", (n, n, n), site_kind="cube", intruders=[cell_site(n, *m) for m in cells],
                                   intruder_material=intruder, aim=("bead", (0, c, c)), direction="[100]", v0=v0,
                                   geometry=geometry)
    sc = pk.scene = precompress_crystal(pk, F0)
    cr = pk.crystal
    last = i0 + max(design_cells, 1)  # first impacted-line bead past the designed cells

    def line(j, k, lo, hi):  # beads lo..hi-1 of the x-line (j, k)
        return np.array([cr.bead(i, j, k) for i in range(lo, hi)], dtype=np.int64)

    sc.groups.update({"reflected": np.append(line(c, c, 0, i0 + 1), sc.striker),
                      "transmitted": line(c, c, last, n)})
    if last > i0 + 1:
        sc.groups["between"] = line(c, c, i0 + 1, last)
    sc.groups.update({name: line(c + dj, c + dk, 0, n) for name, (dj, dk) in SIDE_CHAINS.items()})
    intruders = sc.groups.pop("intruders")
    sc.groups["intruder" if design_cells == 0 else "intruders"] = intruders
    sc.groups["targets"] = sc.groups["transmitted"]
    sc.probes = np.array([cr.bead(i0, c, c), intruders[0], cr.bead(i0 + 1, c, c)])
    chains = ("reflected", "transmitted", *(("between",) if "between" in sc.groups else ()), *SIDE_CHAINS)
    x0 = x0 if x0 > 0 else (0.5 if design_cells else 1.0)
    spec = design_spec(pk, intruder, symmetry if design_cells else "none", S=S, T=T, p=p, q=q, x0=x0, integrator=integrator, dt=dt,
                       time=time)
    what = "one intruder" if design_cells == 0 else f"{len(cells)} design sites ({symmetry})"
    return Problem("cube_single_intruder", sc, t_end if t_end > 0 else SECONDS_PER_BEAD * n,
                   analyses=[EnergyPartition(chains, trigger_walls=("right",))], optimization=spec,
                   description=f"{n} x {n} x {n} simple-cubic steel packing, {intruder} intruder sites: {what}"
                               + precompressed(F0))


def precompress_crystal(pk, F0: float):
    """``pk.scene`` in equilibrium under ``F0`` on the left, top and front faces, against the right,
    bottom and back walls (module docstring); ``pk.scene`` itself at ``F0 = 0``."""
    if F0 == 0:
        return pk.scene
    return precompress(pk.scene, lattice3d.squeeze_loads(pk.scene, F0))


def precompressed(F0: float) -> str:
    """What a problem's description adds for ``F0``."""
    return f", precompressed by F0 = {F0:g} N" if F0 else ""


def cell_site(n: int, i: int, j: int, k: int) -> int:
    """Index of the cube site of cell ``(i, j, k)`` (``lattice3d.interstitial_sites`` orders the
    ``(n - 1)^3`` sites by x, then y, then z)."""
    return (i * (n - 1) + j) * (n - 1) + k


def symmetry_operations(pk, symmetry: str) -> list:
    """The operations of ``symmetry`` about the impact axis (the line through the striker along x)."""
    axis = pk.scene.X[pk.scene.striker]
    if symmetry == "c4":
        return [lattice3d.Rotation4(0, tuple(axis))]
    if symmetry == "mirror_y":
        return [lattice3d.Mirror(1, float(axis[1]))]
    return []


def design_spec(pk, intruder: str, symmetry: str, *, S, T, p, q, x0, integrator, dt, time) -> OptimizationSpec:
    """TwoPhase(intruder) at the scene's intruders, tied by ``symmetry``; minimise the peak energy
    of the transmitted beads."""
    sc = pk.scene
    entities = np.array(list(pk.site_particle.values()), dtype=np.int64)
    pairs = lattice3d.symmetry_pairs(sc.X[entities], symmetry_operations(pk, symmetry))
    law = TwoPhase(intruder, p=p, q=q)
    param = Parametrisation(DesignMap.build(len(entities), law.fields, pairs=pairs), law, entities)
    tgt = sc.groups["transmitted"]

    def objective():
        return NestedPNorm([Target(ParticleEnergy(tgt), 1.0, name="transmitted")], S=S, T=T, mode="pnorm",
                           time=time)

    def peak():
        return PeakValue(ParticleEnergy(tgt))

    return OptimizationSpec(
        parametrisation=param, objective=objective, peak=peak, x0=np.full(param.n_var, float(x0)),
        benchmarks={"no intruders": param.lower.copy(), "all sites": np.ones(param.n_var)},
        integrator=integrator, dt=dt, objective_scale=1.0 / sc.input_energy(), criterion="peak",
        peak_label="transmitted-bead energy, max over the beads",
    )
