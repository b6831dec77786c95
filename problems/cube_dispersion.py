"""``cube_dispersion``: n x n x n simple-cubic steel packing, TC intruders at any of the (n - 1)^3 cube sites (729 for n = 10, 135 variables under the scene's symmetry): minimise the peak total energy of the far-face beads (the 3-D dispersion).

docs/problems/cube_dispersion.md has the measurements.

The packing sits inside six Delrin walls; the striker (steel, ``v0``) comes along [100] through an
opening of the left wall, on the line of cube sites through the centre of the left face, touching
the four face beads around it (the 3-D form of dispersion's striker between the two central rows;
``n`` even). Every site holds a designed TC intruder (TwoPhase). The scene is symmetric under the
four-fold rotation about the impact axis and the mirror plane ``y = y_axis`` (together the eight
symmetries of a square); ``symmetry`` ties the sites of each orbit to one variable: ``c4_mirror``
(both, 135 variables for n = 10), ``c4`` (the rotation alone, 189) or ``none`` (729).

Objective, budget and start as in ``dispersion`` (problems/_grid.py): the nested p-norm of the
total energy of the far-face beads (``far_face``: the n^2 beads of the right face) scaled by the
input energy; ``n_max = 0`` unconstrained, ``n_max > 0`` the volume equality plus SRV (``srv =
False``: volume alone); ``x0 = 0`` starts at 0.5 or on the budget. Benchmarks: no intruders,
intruders at every site. ``F0``: the precompression of ``cube_single_intruder`` (the left, top and
front faces pushed against the right, bottom and back walls).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.design import DesignMap, Parametrisation, TwoPhase
from topopt_gran.errors import InputError
from topopt_gran.model import lattice3d
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem

from ._grid import X0_AUTO, energy_spec
from .cube_single_intruder import F0_CRYSTAL, cell_site, precompress_crystal, precompressed, symmetry_operations

SYMMETRIES = ("c4_mirror", "c4", "none")
SECONDS_PER_BEAD = 1.5e-4  # automatic t_end per bead along x: the slowest benchmark (every site filled) has
# its far-face peak by then (the peak is the same at twice the time; docs/problems/cube_dispersion.md)

PARAMETERS = {
    "n": Param("beads per edge of the cube (even: the striker is centred on a line of sites)", "beads", 4, 40),
    "t_end": Param("end time; 0 = automatic (1.5e-4 s per bead along x)", "s", 0.0, 10.0, low_open=True, auto=0.0),
    "symmetry": Param("sites tied to one variable: the orbits of the rotation about the impact axis and the "
                      "mirror y = y_axis, of the rotation alone, or none", choices=SYMMETRIES),
    "x0": X0_AUTO,
    "F0": F0_CRYSTAL,
    "guess_k": Param("arm length of the educated-guess pyramid (8 guess_k - 2 intruders; reduced to fit)",
                     "sites", 1, 100),
}
GUESS_APEX = 2  # cell along x of the guess's apex (dispersion's c0)


def build(n: int = 10, v0: float = 0.095, t_end: float = 0.0, n_max: int = 0, symmetry: str = "c4_mirror",
          S: float = 8.0, T: float = 8.0, p: float = 3.0, q: float = 1.0, x0: float = 0.0, w: float = 0.0,
          srv: bool = True, integrator: str = "newmark", dt: float = 1e-6, time: str = "sum",
          F0: float = 0.0, guess_k: int = 3) -> Problem:
    pk = packing(n, v0)
    sc = pk.scene = precompress_crystal(pk, F0)
    law = TwoPhase("tc", p=p, q=q)
    pairs = lattice3d.symmetry_pairs(sc.X[sc.sites], operations(pk, symmetry))
    param = Parametrisation(DesignMap.build(len(sc.sites), law.fields, pairs=pairs), law, sc.sites)
    far = {"far_face": sc.groups["face_right"]}
    sc.groups.update(far)
    guess = pyramid_sites(n, guess_k)
    sc.groups["educated_guess"] = np.array([pk.site_particle[s] for s in guess], dtype=np.int64)
    spec = energy_spec(sc, param, "cube_dispersion", far, 1.0, n_max=n_max, srv=srv, x0=x0, S=S, T=T,
                       mode="pnorm", time=time, w=w, integrator=integrator, dt=dt,
                       where=f"this {n} x {n} x {n} packing ({symmetry})",
                       benchmarks={f"educated guess ({len(guess)})": sites_design(param, guess)})
    prob = Problem("cube_dispersion", sc, t_end if t_end > 0 else SECONDS_PER_BEAD * n, optimization=spec,
                   description=f"{n} x {n} x {n} simple-cubic packing, TC intruders at the {len(sc.sites)} cube "
                               f"sites ({symmetry}): minimise the peak energy of the far face" + precompressed(F0))
    prob.packing = pk
    return prob


def packing(n: int, v0: float):
    """The walled ``n^3`` SC packing with a TC intruder at every cube site, struck along [100] on
    the line of sites through the centre of the left face."""
    if n % 2:
        raise InputError(f"--set n={n}: needs an even n (the striker is centred on a line of cube sites); "
                         f"try {n + 1}")
    c = n // 2
    return lattice3d.crystal_packing("sc", (n, n, n), site_kind="cube", intruders=range((n - 1) ** 3),
                                     intruder_material="tc", aim=("site", cell_site(n, 0, c - 1, c - 1)),
                                     direction="[100]", v0=v0)


def pyramid_sites(n: int, K: int = 3, c0: int = GUESS_APEX) -> list[int]:
    """The 3-D educated guess: the outline of dispersion's triangle (``_grid.triangle_sites``) in the
    x-y and the x-z plane through the impact axis, apex on the axis at cell ``c0`` pointing at the
    striker, arms at 45 degrees to cell ``c0 + K`` and the back side there: ``8 K - 2`` cube sites,
    invariant under the quarter turn about the axis and the mirror. ``K`` and ``c0`` shrink to fit."""
    a = n // 2 - 1  # cell index of the impact axis in y and z
    K = max(1, min(K, a, n - 3))
    c0 = max(0, min(c0, n - 2 - K))
    cells = {(c0, a, a)}
    for k in range(1, K + 1):
        cells |= {(c0 + k, a + s * k, a) for s in (-1, 1)} | {(c0 + k, a, a + s * k) for s in (-1, 1)}
    for r in range(-K + 1, K):
        cells |= {(c0 + K, a + r, a), (c0 + K, a, a + r)}
    return sorted(cell_site(n, *c) for c in cells)


def sites_design(param, chosen) -> np.ndarray:
    """``x`` with the intruders at the sites ``chosen`` (each variable on if it reads a chosen
    site, else at its lower bound)."""
    ent = np.zeros(param.map.P["xi"].shape[0])
    ent[list(chosen)] = 1.0
    return np.where(param.map.P["xi"].T @ ent > 0, 1.0, param.lower)


def operations(pk, symmetry: str) -> list:
    """The symmetry operations of ``symmetry`` about the impact axis."""
    if symmetry == "c4_mirror":
        return symmetry_operations(pk, "c4") + symmetry_operations(pk, "mirror_y")
    return symmetry_operations(pk, symmetry)
