"""ptfe_chain: a steel chain against a wall whose middle beads are each steel or PTFE; minimise the peak energy of the bead at the wall."""
import numpy as np

from topopt_gran.model import lattice
from topopt_gran.design import MaterialLaw, parametrise
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, PeakValue, Target

PARAMETERS = {
    "n": Param("beads in the chain (the first two and the last stay steel)", "beads", 5, 200),
    "v0": Param("striker speed", "m/s", 0.0, 10.0, low_open=True),
    "t_end": Param("end time of the transient", "s", 0.0, 1.0, low_open=True),
}


def build(n: int = 10, v0: float = 0.2, t_end: float = 2e-3):
    layout = lattice.chain_layout(n, material="steel")               # n touching beads along +x
    striker = lattice.place_striker(layout, [0], material="steel")    # one more bead, left of bead 0
    wall = {"end": lattice.bounding_walls_square(layout, range(n))["right"]}
    scene = lattice.build_scene(layout, wall)                         # Hertz contacts, bead-bead and bead-wall
    scene.velocity0[striker, 0] = v0
    scene.groups["targets"] = np.array([n - 1])                       # the bead at the wall
    law = MaterialLaw("steel", "ptfe", p=3.0)                         # phi = 1: steel, phi = 0: PTFE
    param = parametrise(scene, law, entities=np.arange(2, n - 1), ranges={"phi": (0.0, 1.0)})
    spec = OptimizationSpec(
        parametrisation=param,                                        # x[i] -> phi of bead 2 + i
        objective=lambda: NestedPNorm([Target(ParticleEnergy([n - 1]))], S=8, T=8),
        peak=lambda: PeakValue(ParticleEnergy([n - 1])),              # the plain peak, for the report
        objective_scale=1.0 / scene.input_energy(),                   # f ~ 1 for the optimiser
        benchmarks={"all steel": np.ones(param.n_var), "all PTFE": param.lower.copy()},
    )
    return Problem("ptfe_chain", scene, t_end, optimization=spec, description="steel/PTFE chain at a wall")
