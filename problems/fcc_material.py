"""``fcc_material``: n x n x n face-centred cubic packing, every bead steel, PTFE or in between: minimise the peak total energy at a target region (the far face or the centre), the 3-D hex_min_end / hex_min_center.

docs/problems/fcc_material.md has the measurements.

The FCC packing (``lattice3d``: beads at ``sqrt(2) R (i, j, k)``, ``i + j + k`` even, ``0 <= i, j,
k < n``; 365 beads for n = 9) sits inside six Delrin walls; a steel striker hits the centre bead of
the left face, ``(0, m, m)``, ``m = (n - 1) / 2``, along [100] at ``v0`` through an opening of the
left wall. ``n = 1 (mod 4)`` makes ``(0, m, m)`` a bead and the centre line a four-fold axis of the
packing: the scene is symmetric under the quarter turn about the impact axis and the mirror
``y = y_axis``, and the design has one variable per orbit of these (69 for n = 9, 16 for n = 5).

Design and objective as in the hexagonal problems (problems/_hex.py): ``MaterialLaw('steel',
'ptfe')`` on every bead (field phi: 1 = steel, x_min -> PTFE), start at ``E0_ratio`` of steel's
modulus; the nested p-norm of the total energy of the target beads over the input energy.
``target``: ``far_face`` (the beads of the right face) or ``centre`` (the beads within 2R of the
packing's centre: the centre bead and its 12 neighbours). Benchmarks: uniform steel, uniform PTFE. ``F0``: the precompression of ``cube_single_intruder`` (the
left, top and front faces pushed against the right, bottom and back walls; in FCC every contact
has a component along two axes, so each load spreads into the others).

Recommended optimiser (what ``optimize`` runs when none is named): ``screened_bga``, as for the
hexagonal problems: the adjoint's flip sensitivities do not rank steel/PTFE flips here (Spearman
0.010 over 352 moves) while the transient at 4x the step ranks archived designs with 0.9996; at
about the same cost it ends 15 % below the discrete search (docs/problems/fcc_material.md).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.design import DesignMap, MaterialLaw, Parametrisation
from topopt_gran.errors import InputError
from topopt_gran.model import lattice3d
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem

from ._hex import material_spec
from .cube_dispersion import operations
from .cube_single_intruder import F0_CRYSTAL, precompress_crystal, precompressed

TARGETS = ("far_face", "centre")

PARAMETERS = {
    "n": Param("beads per edge of the cube (n = 1 mod 4: the impact axis is a four-fold axis)", "beads", 5, 41),
    "target": Param("the region whose peak energy is minimised", choices=TARGETS),
    "F0": F0_CRYSTAL,
}


def build(n: int = 9, target: str = "far_face", v0: float = 0.155, t_end: float = 3e-3, w: float = 0.0,
          E0_ratio: float = 0.25, p: float = 3.0, S: float = 8.0, T: float = 8.0, integrator: str = "newmark",
          dt: float = 1e-6, time: str = "sum", F0: float = 0.0) -> Problem:
    if n % 4 != 1:
        raise InputError(f"--set n={n}: needs n = 1 (mod 4) (the centre bead of the left face on a four-fold "
                         f"axis); try {n + (1 - n) % 4}")
    m = (n - 1) // 2
    pk = lattice3d.crystal_packing("fcc", (n, n, n), aim=("bead", (0, m, m)), direction="[100]", v0=v0)
    sc = pk.scene = precompress_crystal(pk, F0)
    beads = np.flatnonzero(np.asarray(sc.kind) == "bead")
    law = MaterialLaw("steel", "ptfe", p=p)
    pairs = lattice3d.symmetry_pairs(sc.X[beads], operations(pk, "c4_mirror"))
    param = Parametrisation(DesignMap.build(len(beads), law.fields, pairs=pairs, ranges={"phi": (0.0, 1.0)}),
                            law, beads)
    centre = 0.5 * (pk.crystal.X.min(axis=0) + pk.crystal.X.max(axis=0))
    sc.groups["far_face"] = sc.groups["face_right"]
    sc.groups["centre"] = beads[np.linalg.norm(sc.X[beads] - centre, axis=1) <= 2 * pk.crystal.R * (1 + 1e-9)]
    spec = material_spec(sc, param, {1.0: sc.groups[target]}, w=w, E0_ratio=E0_ratio, S=S, T=T, mode="pnorm",
                         integrator=integrator, dt=dt, time=time, optimizer="screened_bga")
    return Problem("fcc_material", sc, t_end, optimization=spec,
                   description=f"{n} x {n} x {n} FCC packing ({len(beads)} beads), steel/PTFE material design: "
                               f"minimise the peak energy of the {target.replace('_', ' ')}" + precompressed(F0))
