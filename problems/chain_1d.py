"""``chain_1d``: a line of beads struck at one end (PROBLEMS.md, validation).

Checks: solitary-wave speed against Nesterenko's formula, energy conservation,
wave shape.
"""
from topopt_gran.model import lattice
from topopt_gran.analysis import WaveSpeed
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.model.problem import Problem


def build(n: int = 20, v0: float = 0.2, material: str = "steel", walls: bool = False,
          t_end: float = 1e-3, geometry: str = "linearised") -> Problem:
    """``n`` beads, a striker of the same bead at ``v0``; ``walls=True`` adds a wall at the far end."""
    lay = lattice.chain_layout(n, BEAD_RADIUS, material)
    s = lattice.place_striker(lay, [0], BEAD_RADIUS, material)
    wall_set = None
    if walls:
        wall_set = {"end": lattice.bounding_walls_square(lay, range(n))["right"]}
    scene = lattice.build_scene(lay, wall_set, geometry=geometry)
    scene.velocity0[s, 0] = v0
    scene.groups["chain"] = lattice.np.arange(n)
    return Problem("chain_1d", scene, t_end, analyses=[WaveSpeed("chain")],
                   description="1-D chain, striker at one end")
