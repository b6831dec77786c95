"""chain3d: a 3-D chain of steel beads along x (three coordinates per particle), steel/PTFE design, no peak."""
import numpy as np
from topopt_gran.model import lattice
from topopt_gran.design import MaterialLaw, parametrise
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.model.scene import scene_from_layout
from topopt_gran.model.element import ElementGroup

def build(n: int = 6, t_end: float = 4e-4):
    R = 9.52e-3
    X = np.zeros((n + 1, 3)); X[:n, 0] = 2 * R * np.arange(n); X[n, 0] = -2 * R
    sc = scene_from_layout(X, R, "steel")
    pairs = lattice.touching_pairs(sc.X, sc.props.R)
    e = sc.X[pairs[:, 1]] - sc.X[pairs[:, 0]]; e /= np.linalg.norm(e, axis=1)[:, None]
    sc.elements["contacts"] = ElementGroup("hertz_sphere", pairs, data={"e": e, "delta0": np.zeros(len(pairs))})
    sc.velocity0[n, 0] = 0.2; sc.striker = n
    param = parametrise(sc, MaterialLaw("steel", "ptfe"), entities=np.arange(1, n - 1), ranges={"phi": (0, 1)})
    spec = OptimizationSpec(param, lambda: NestedPNorm([Target(ParticleEnergy([n - 1]))]), objective_scale=1 / sc.input_energy())
    return Problem("chain3d", sc, t_end, optimization=spec)
