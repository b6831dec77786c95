"""``single_intruder``: one intruder in the centre of a 20 x 20 steel packing (PROBLEMS.md).

The striker hits the first bead of the row just above the intruder (the
impacted chain). Named chains (intruder at site (r, c) between beads (r, c)
and (r+1, c+1); the impacted row is r):

- ``reflected``: row r, columns 0..c, plus the striker;
- ``transmitted``: row r, columns c+1..;
- ``up``: column c, rows above r;
- ``bottom``: column c+1, rows below r+1;
- ``adjacent``: row r+1, columns after c+1.

Output: the energy partition (see ``topopt_gran.analysis.partition``). ``F0 > 0`` precompresses
the packing as the other square problems do (``problems/_grid.py``, docs/precompression.md).
"""
import numpy as np

from topopt_gran.model import lattice
from topopt_gran.analysis import EnergyPartition
from topopt_gran.model.problem import Problem

from ._grid import F0_SQUARE, precompress_square

CHAINS = ("reflected", "transmitted", "up", "bottom", "adjacent")
PARAMETERS = {"F0": F0_SQUARE}


def build(intruder: str = "steel", v0: float = 0.19, rows: int = 20, cols: int = 20,
          t_end: float = 1.2e-3, geometry: str = "linearised", F0: float = 0.0) -> Problem:
    r, c = rows // 2 - 1, cols // 2 - 1
    pk = lattice.square_packing(rows, cols, [(r, c)], intruder, striker=("row", r), v0=v0,
                                geometry=geometry)
    sc = precompress_square(pk, F0)
    sc.groups.update({
        "reflected": np.array([pk.bead(r, j) for j in range(c + 1)] + [sc.striker]),
        "transmitted": np.array([pk.bead(r, j) for j in range(c + 1, cols)]),
        "up": np.array([pk.bead(i, c) for i in range(r)]),
        "bottom": np.array([pk.bead(i, c + 1) for i in range(r + 2, rows)]),
        "adjacent": np.array([pk.bead(r + 1, j) for j in range(c + 2, cols)]),
        "intruder": np.array([pk.site_particle[(r, c)]]),
    })
    sc.probes = np.array([pk.bead(r, c), pk.site_particle[(r, c)], pk.bead(r + 1, c + 1)])
    return Problem("single_intruder", sc, t_end, analyses=[EnergyPartition(CHAINS)],
                   description=f"20 x 20 steel packing, one {intruder} intruder"
                               + (f", precompressed by F0 = {F0:g} N" if F0 else ""))
