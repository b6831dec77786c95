"""Linear damper of one particle to the fixed frame: ``damper``, ``D_i = c v_i`` (``C_e = c I``).

The damping ``-lambda v`` of the 1.5-D model (MODEL.md section 9), standing for the transverse
radiation that model removes: ``equipartition --set dofs=x --set damping=LAMBDA`` puts one on each
intruder. It dissipates ``c |v_i|^2`` (W). Static data per element: ``c`` (N s/m = kg/s, >= 0).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.model.element import register

from ._viscous import Viscous


class Damper(Viscous):
    """Linear damper of one particle to the fixed frame, D = c v (the 1.5-D model's damping)."""

    name = "damper"
    n_nodes = 1
    energy_share = 1.0
    data_shapes = {"c": ()}

    def damping_pattern(self, u, X, group):
        return np.broadcast_to(np.eye(u.shape[1]), (len(group), u.shape[1], u.shape[1]))

    def damping_force_magnitude(self, u, v, X, group, params):
        return params[:, 0] * np.linalg.norm(v[group.nodes[:, 0]], axis=1)


register(Damper())
