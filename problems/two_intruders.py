"""``two_intruders``: two (or more) intruders in a steel square packing (PROBLEMS.md).

The striker hits, from the left, the first bead of row ``r = rows/2 - 1``
(the impacted chain); the first intruder sits at site ``(r, 9)`` as in
``single_intruder`` (a 10-bead run-up, enough for the solitary wave to form).
Intruder at site ``(r, c)`` lies between beads ``(r, c)`` and ``(r+1, c+1)``.

``layout = diagonal`` (20 x 20): intruders at sites ``(r, c)`` and
``(r+1, c+1)``, sharing bead ``(r+1, c+1)`` (the first intruder's forward
neighbour is the second's backward neighbour). Chains: those of
``single_intruder`` (``reflected``, ``transmitted``, ``up``, ``bottom`` =
column c+1 below row r+1, ``adjacent`` = row r+1 after column c+1) plus
``adjacent2`` (row r+2 after column c+2) and ``bottom2`` (column c+2 below
row r+2), into which the second intruder scatters. The quadrant below-right
of bead ``(r+1, c+1)`` is mirror-symmetric about the diagonal, so
``adjacent = bottom`` and ``adjacent2 = bottom2``.

``layout = line``: ``count`` intruders (default 2, TC) in row ``r`` of sites,
at columns ``c_k = 9 + k * spacing`` (``spacing`` interstices apart, default
10). Spacing 10 does not fit a 20 x 20 packing with the first intruder in the
centre, so the packing is lengthened: ``cols = 0`` (auto) gives
``cols = 20 + (count - 1) * spacing``, i.e. the same 10-bead run-up and a
10-bead ``transmitted`` chain after the last intruder as in
``single_intruder`` (``count = 1`` *is* the ``single_intruder`` scene).
Chains: ``reflected``, ``transmitted`` (row r after the last intruder),
``between`` / ``between2`` ... (row r between consecutive intruders), and
for intruder k (suffix "" for the first, "2", "3", ... after):
``up`` (column c_k above row r) and ``bottom`` (column c_k+1 below row
r+1); ``adjacent`` is the whole of row r+1 after the first intruder's
forward bead (the row below is shared by all intruders of the line: each
scatters into it, and its pulses pass the later intruders' lower beads). The partition is measured when the transmitted pulse reaches the
right wall (``trigger_walls = ("right",)``). With 20 rows, pulses reflected
by the top/bottom walls return to the first intruder after about 24 bead
transit times; for ``(count - 1) * spacing + 10`` larger than about 20, only
``transmitted`` (and ``reflected``) stay uncontaminated by that return --
raise ``rows`` if the other chains matter.

``F0 > 0`` precompresses the packing as the other square problems do (``problems/_grid.py``,
docs/precompression.md).
"""
import numpy as np

from topopt_gran.model import lattice
from topopt_gran.analysis import EnergyPartition
from topopt_gran.errors import InputError
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem

from ._grid import F0_SQUARE, precompress_square

LAYOUTS = ("diagonal", "line")

PARAMETERS = {
    "layout": Param("two intruders on a diagonal, or count intruders in a line", choices=LAYOUTS),
    "spacing": Param("interstices between intruders of the line layout", "sites", 1, 1000),
    "count": Param("intruders of the line layout", "intruders", 1, 100),
    "rows": Param("rows of beads (even)", "beads", 6, 1000),
    "cols": Param("columns of beads; 0 = long enough for the layout", "beads", 3, 1000, auto=0),
    "t_end": Param("end time; 0 = 4.5e-5 s per column (cols + 6)", "s", 0.0, 10.0, low_open=True, auto=0.0),
    "F0": F0_SQUARE,
}
BEAD_TRANSIT = 4.5e-5  # s per bead of travel at v0 ~ 0.19 m/s (generous; sets the auto t_end)


def _suffix(k: int) -> str:
    return "" if k == 0 else str(k + 1)


def build(layout: str = "diagonal", intruder: str = "tc", spacing: int = 10, count: int = 2,
          v0: float = 0.19, rows: int = 20, cols: int = 0, t_end: float = 0.0,
          geometry: str = "linearised", F0: float = 0.0) -> Problem:
    if layout not in LAYOUTS:
        raise InputError(f"layout={layout!r}: use one of {', '.join(LAYOUTS)}")
    if rows < 6 or rows % 2:
        raise InputError(f"rows={rows}: use an even number of rows >= 6")
    r, c = rows // 2 - 1, 9
    if layout == "diagonal":
        sites = [(r, c), (r + 1, c + 1)]
        cols = cols or 20
        if cols < c + 5:
            raise InputError(f"cols={cols}: the diagonal layout needs cols >= {c + 5}")
    else:
        if count < 1:
            raise InputError(f"count={count}: use at least one intruder")
        if spacing < 1:
            raise InputError(f"spacing={spacing}: intruders must be at least 1 interstice apart")
        sites = [(r, c + k * spacing) for k in range(count)]
        need = c + (count - 1) * spacing + 3
        cols = cols or 20 + (count - 1) * spacing
        if cols < need:
            raise InputError(f"cols={cols}: {count} intruders {spacing} apart need cols >= {need} "
                             f"(or cols=0 for the automatic length)")
    t_end = t_end or BEAD_TRANSIT * (cols + 6)
    pk = lattice.square_packing(rows, cols, sites, intruder, striker=("row", r), v0=v0, geometry=geometry)
    sc, b = precompress_square(pk, F0), pk.bead
    row = lambda i, j0, j1: [b(i, j) for j in range(j0, j1)]  # noqa: E731
    col = lambda j, i0, i1: [b(i, j) for i in range(i0, i1)]  # noqa: E731
    g = {"reflected": row(r, 0, c + 1) + [sc.striker]}
    if layout == "diagonal":
        g.update({
            "transmitted": row(r, c + 1, cols),
            "up": col(c, 0, r),
            "bottom": col(c + 1, r + 2, rows),
            "adjacent": row(r + 1, c + 2, cols),
            "adjacent2": row(r + 2, c + 3, cols),
            "bottom2": col(c + 2, r + 3, rows),
        })
        chains = ("reflected", "transmitted", "up", "bottom", "adjacent", "adjacent2", "bottom2")
    else:
        cs = [s[1] for s in sites]
        g["transmitted"] = row(r, cs[-1] + 1, cols)
        g["adjacent"] = row(r + 1, c + 2, cols)
        chains = ["reflected", "transmitted", "adjacent"]
        for k, ck in enumerate(cs):
            sfx = _suffix(k)
            g["up" + sfx] = col(ck, 0, r)
            g["bottom" + sfx] = col(ck + 1, r + 2, rows)
            chains += ["up" + sfx, "bottom" + sfx]
            if k + 1 < count:
                g["between" + sfx] = row(r, ck + 1, cs[k + 1] + 1)
                chains.append("between" + sfx)
        chains = tuple(chains)
    g["intruders"] = [pk.site_particle[s] for s in sites]
    sc.groups.update({k: np.array(v, dtype=np.int64) for k, v in g.items() if len(v)})
    chains = tuple(ch for ch in chains if ch in sc.groups)
    sc.probes = np.array([pk.bead(r, c), pk.site_particle[sites[0]], pk.bead(r + 1, c + 1)])
    trigger = ("right",) if layout == "line" else None
    desc = (f"{rows} x {cols} steel packing, two {intruder} intruders on a diagonal" if layout == "diagonal"
            else f"{rows} x {cols} steel packing, {count} {intruder} intruders in a line, {spacing} apart")
    desc += f", precompressed by F0 = {F0:g} N" if F0 else ""
    return Problem("two_intruders", sc, t_end, analyses=[EnergyPartition(chains, trigger_walls=trigger)],
                   description=desc)
