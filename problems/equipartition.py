"""``equipartition``: two rows of beads coupled by TC intruders (PROBLEMS.md).

Two rows of ``n`` steel beads (row 0 on top); TC intruders in every site
between the rows (``layout = monomer``, default ``v0 = 0.147``) or every
other site, starting with the first (``layout = dimer``, default
``v0 = 0.161``; the parameter ``v0 = 0`` means "the layout's default"). The striker hits the first bead of row 0 (the excited chain,
group ``excited``; row 1 is ``other``).

Walls (a choice, PROBLEMS.md leaves it open): Delrin side walls along both
rows -- one touching row 0 from above, one touching row 1 from below -- so
that the intruders' push apart of the rows is resisted, as in a channel; no
walls at the ends (the far end is free, so nothing is reflected back into
the rows). The striker does not touch the side wall.

``dofs = x`` is the 1.5-D model: every particle moves along x only. Its
linear damping ``-lambda v`` (``damping = lambda``, kg/s) is a ``damper``
element on each intruder (``elements/damper.py``), so every integrator and
its adjoint take it into account.

Output: see ``topopt_gran.analysis.equipartition``.
"""
import numpy as np

from topopt_gran.model import lattice
from topopt_gran.analysis.equipartition import Equipartition
from topopt_gran.errors import InputError
from topopt_gran.model.materials import BEAD_RADIUS, INTRUDER_RADIUS
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem

V0 = {"monomer": 0.147, "dimer": 0.161}

PARAMETERS = {
    "layout": Param("intruders in every site (monomer) or every other site (dimer)", choices=tuple(V0)),
    "n": Param("beads per row", "beads", 6, 1_000_000),
    "v0": Param("striker speed; 0 = the layout's (0.147 monomer, 0.161 dimer)", "m/s", 0.0, 1000.0,
                low_open=True, auto=0.0),
    "dofs": Param("moving coordinates: xy, or x (the 1.5-D model)", choices=("xy", "x")),
    "t_end": Param("end time; 0 = 6.5e-5 s per bead pair (n + 2)", "s", 0.0, 10.0, low_open=True, auto=0.0),
    "damping": Param("linear damping -lambda v on each intruder (the 1.5-D model's radiation loss; 0 = none)",
                     "kg/s", 0.0, 1e6),
}


def build(layout: str = "monomer", n: int = 40, v0: float = 0.0, dofs: str = "xy", intruder: str = "tc",
          walls: bool = True, t_end: float = 0.0, geometry: str = "linearised", damping: float = 0.0) -> Problem:
    if layout not in V0:
        raise InputError(f"layout={layout!r}: use one of {', '.join(V0)}")
    if n < 6:
        raise InputError(f"n={n}: use at least 6 beads per row")
    v0 = v0 or V0[layout]
    lay = lattice.channel_layout(n, BEAD_RADIUS, "steel")
    step = 1 if layout == "monomer" else 2
    sites = [(0, c) for c in range(0, n - 1, step)]
    ids = lattice.add_intruders(lay, sites, BEAD_RADIUS, INTRUDER_RADIUS, intruder)
    s = lattice.place_striker(lay, [0], BEAD_RADIUS, "steel")
    wall_set = None
    if walls:
        w = lattice.bounding_walls_square(lay, range(2 * n))
        wall_set = {"top": w["top"], "bottom": w["bottom"]}
    sc = lattice.build_scene(lay, wall_set, no_wall_contact=[s], geometry=geometry)
    sc.velocity0[s, 0] = v0
    sc.groups.update({"excited": np.arange(n), "other": np.arange(n, 2 * n),
                      "intruders": np.array(ids, dtype=np.int64)})
    sc.probes = np.array([0, n, n - 1, 2 * n - 1])
    if damping > 0:
        lattice.add_dampers(sc, ids, damping)
    if dofs != "xy":
        sc = sc.restrict_dofs(dofs)
    t_end = t_end or 6.5e-5 * (n + 2)
    return Problem("equipartition", sc, t_end, analyses=[Equipartition()],
                   description=f"two rows of {n} steel beads, {layout} TC intruders, dofs={dofs}"
                               + (f", damping {damping:g} kg/s" if damping > 0 else ""))
