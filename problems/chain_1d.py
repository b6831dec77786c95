"""``chain_1d``: a line of beads struck at one end (PROBLEMS.md, validation).

Checks: solitary-wave speed against Nesterenko's formula, energy conservation,
wave shape. ``F0 > 0`` precompresses the chain (docs/precompression.md): a static force on the
first bead pushes it against the wall at the far end, the transient starts from that equilibrium
with the force still on, and the striker hits the compressed chain.
"""
from topopt_gran.errors import InputError
from topopt_gran.model import lattice
from topopt_gran.analysis import WaveSpeed
from topopt_gran.model.loads import Force
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.solve.static import precompress

PARAMETERS = {
    "F0": Param("static precompression: a force along +x on the first bead, held by the wall at the far end "
                "(needs walls=true); 0 = none", "N", 0.0, 1e4, low_open=True, auto=0.0),
}


def build(n: int = 20, v0: float = 0.2, material: str = "steel", walls: bool = False,
          t_end: float = 1e-3, geometry: str = "linearised", F0: float = 0.0) -> Problem:
    """``n`` beads, a striker of the same bead at ``v0``; ``walls=True`` adds a wall at the far end;
    ``F0`` (N) precompresses the chain against it."""
    lay = lattice.chain_layout(n, BEAD_RADIUS, material)
    s = lattice.place_striker(lay, [0], BEAD_RADIUS, material)
    wall_set = None
    if walls:
        wall_set = {"end": lattice.bounding_walls_square(lay, range(n))["right"]}
    scene = lattice.build_scene(lay, wall_set, geometry=geometry)
    scene.velocity0[s, 0] = v0
    scene.groups["chain"] = lattice.np.arange(n)
    if F0 > 0:
        scene = _precompressed(scene, F0, walls)
    return Problem("chain_1d", scene, t_end, analyses=[WaveSpeed("chain")],
                   description="1-D chain, striker at one end" + (f", precompressed by F0 = {F0:g} N" if F0 else ""))


def _precompressed(scene, F0: float, walls: bool):
    """The chain in equilibrium under ``F0`` on its first bead. The static problem moves along x only:
    a straight chain has no lateral stiffness, so its beads would be free along y there."""
    if not walls:
        raise InputError(f"F0={F0:g} N pushes the chain against a wall at its far end: add --set walls=true")
    return precompress(scene, [Force(0, (F0, 0.0))], dofs="x")
