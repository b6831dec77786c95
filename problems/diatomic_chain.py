"""``diatomic_chain``: a precompressed chain of alternating light and heavy beads: its pass and stop bands.

``n_cells`` cells of a light bead (``material``, radius R) and a heavy one (``material2``, its
radius chosen so that ``m2 / m1 = mass_ratio``), pushed by ``F0`` on the first bead against a wall
behind the last (docs/precompression.md). Linearised about that state the chain has an acoustic
band up to ``sqrt(2k/m2)`` and an optical band from ``sqrt(2k/m1)`` to ``sqrt(2k (1/m1 + 1/m2))``
(``k`` the contacts' stiffness at F0): the analyses report the band edges from the finite chain's
eigenfrequencies, the Bloch dispersion of a unit cell and the closed forms, and the transmission
spectrum of a harmonic force at the first bead. The transient is a weak striker impact
(``v0``) on the compressed chain. ``topopt-gran sweep diatomic_chain --set F0=...`` is the
tunability study: the gap moves as ``F0^(1/6)``.
"""
from topopt_gran.analysis.linear_chains import BandEdges, TransmissionSpectrum
from topopt_gran.model import lattice
from topopt_gran.model.loads import Force
from topopt_gran.model.materials import BEAD_RADIUS, get_material
from topopt_gran.model.parameters import Param, SHARED
from topopt_gran.model.problem import Problem
from topopt_gran.solve.static import precompress

PARAMETERS = {
    "n_cells": Param("unit cells (a light and a heavy bead each; the band edges take every mode of the chain, "
                     "dense)", "cells", 3, 1000),
    "F0": Param("static precompression: a force along +x on the first bead, held by the wall behind the last",
                "N", 0.0, 1e3, low_open=True),
    "mass_ratio": Param("mass of the heavy bead over the light one, m2 / m1 (1: a monatomic chain, no gap)", "",
                        1.0, 100.0),
    "material": SHARED["material"],
    "material2": Param("material of the heavy beads", choices=SHARED["material"].choices),
}


def build(n_cells: int = 100, F0: float = 10.0, mass_ratio: float = 2.0, material: str = "steel",
          material2: str = "steel", v0: float = 0.01, t_end: float = 2e-4) -> Problem:
    """The chain under ``F0``, a striker of the light bead touching its first bead at ``v0``."""
    R2 = BEAD_RADIUS * (mass_ratio * get_material(material).rho / get_material(material2).rho) ** (1.0 / 3.0)
    lay = lattice.Layout()
    x = 0.0
    for i in range(2 * n_cells):
        R, mat = (BEAD_RADIUS, material) if i % 2 == 0 else (R2, material2)
        if i:
            x += lay.R[-1] + R
        lay.add((x, 0.0), R, mat)
    n = lay.n
    s = lattice.place_striker(lay, [0], BEAD_RADIUS, material)
    scene = lattice.build_scene(lay, {"end": lattice.bounding_walls_square(lay, range(n))["right"]})
    scene.velocity0[s, 0] = v0
    scene.groups["chain"] = lattice.np.arange(n)
    scene = precompress(scene, [Force(0, (F0, 0.0))], dofs="x")
    return Problem("diatomic_chain", scene, t_end, analyses=[BandEdges("chain"), TransmissionSpectrum("chain")],
                   description=f"diatomic chain of {n_cells} cells, m2/m1 = {mass_ratio:g}, precompressed by "
                               f"F0 = {F0:g} N")
