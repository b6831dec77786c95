"""plug_chain: a chain of plugin springs, each bead steel or PTFE; minimise the energy reaching the last bead."""
import numpy as np

from topopt_gran.model import lattice
from topopt_gran.design import MaterialLaw, parametrise
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target

PARAMETERS = {"n": Param("beads", "beads", 4, 100), "t_end": Param("end time", "s", 0.0, 1.0, low_open=True)}


def build(n: int = 6, t_end: float = 2e-4):
    lay = lattice.chain_layout(n)
    s = lattice.place_striker(lay, [0])
    sc = lattice.build_scene(lay)
    g = sc.elements["contacts"]
    g.kind = "plug_spring"            # the plugin's element type, found through its entry point
    g.data["kappa"] = np.full(len(g), 1.5e-4)
    sc.velocity0[s, 0] = 0.2
    param = parametrise(sc, MaterialLaw("steel", "ptfe"), entities=np.arange(1, n - 1), ranges={"phi": (0, 1)})
    spec = OptimizationSpec(param, lambda: NestedPNorm([Target(ParticleEnergy([n - 1]))], S=4, T=4, time="integral"),
                            x0=np.full(param.n_var, 0.6), objective_scale=1.0 / sc.input_energy(), dt=1e-7)
    return Problem("plug_chain", sc, t_end, optimization=spec)
