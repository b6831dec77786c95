"""``chain_precompressed``: a monatomic chain squeezed by ``F0`` and struck: sound speed and solitary wave vs F0.

``n`` beads pushed by ``F0`` on the first bead against a wall behind the last (the static solve,
docs/precompression.md); a striker of the same bead hits the compressed chain at ``v0``. Reported:
the long-wavelength sound speed ``c0`` of the linearised chain (Bloch dispersion, ``q -> 0``), the
speed of the leading pulse between beads n/4 and 3n/4 with its peak contact force ``F_m``, the
force ratio ``f_r = F_m / F0`` and Nesterenko's speed with precompression at it (Daraio et al.
2006). A small ``v0`` gives ``f_r`` near 1 (weakly nonlinear, the pulse travels near ``c0``), a
large one ``f_r >> 1`` (the uncompressed solitary wave). ``topopt-gran sweep chain_precompressed
--set F0=...`` is the tunability study.
"""
from topopt_gran.analysis.linear_chains import PrecompressedWaveSpeed, SoundSpeed
from topopt_gran.model import lattice
from topopt_gran.model.loads import Force
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.solve.static import precompress

PARAMETERS = {
    "F0": Param("static precompression: a force along +x on the first bead, held by the wall behind the last",
                "N", 0.0, 1e3, low_open=True),
}


def build(n: int = 60, F0: float = 1.0, v0: float = 0.05, material: str = "steel", t_end: float = 4e-3,
          geometry: str = "linearised") -> Problem:
    """``n`` beads under ``F0``, a striker of the same bead touching the first at ``v0``."""
    lay = lattice.chain_layout(n, BEAD_RADIUS, material)
    s = lattice.place_striker(lay, [0], BEAD_RADIUS, material)
    scene = lattice.build_scene(lay, {"end": lattice.bounding_walls_square(lay, range(n))["right"]},
                                geometry=geometry)
    scene.velocity0[s, 0] = v0
    scene.groups["chain"] = lattice.np.arange(n)
    scene = precompress(scene, [Force(0, (F0, 0.0))], dofs="x")
    return Problem("chain_precompressed", scene, t_end, analyses=[SoundSpeed("chain"), PrecompressedWaveSpeed(F0)],
                   description=f"chain of {n} beads precompressed by F0 = {F0:g} N, struck at {v0:g} m/s")
