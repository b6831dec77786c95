"""Linear dashpot between two particles in contact (restitution): ``dashpot``.

Along the contact's reference direction ``e`` (the linearised kinematics of
``hertz_sphere``), while the pair is in contact (``delta = delta0 + (u_i - u_j) . e > 0``):

    D_i = c delta_dot e,   D_j = -D_i,   delta_dot = (v_i - v_j) . e,
    C_e = c g g^T,  g = (e, -e)            (zero when the pair is apart)

It dissipates ``c delta_dot^2`` (W). Put it in parallel with a contact (same node pairs,
``lattice.add_dashpots``): with a linear contact spring ``k`` a collision of two bodies
(``m_eff``) ends with the coefficient of restitution ``exp(-zeta pi / sqrt(1 - zeta^2))``,
``zeta = c / (2 sqrt(k m_eff))``; with Hertz's law the coefficient depends on the impact speed
(docs/elements.md compares both with the simulation). The switch at ``delta = 0`` is that of the
contact; ``dD/du`` is zero away from it.

Static data per element: ``e`` (unit vector i -> j), ``delta0``, ``c`` (N s/m, >= 0).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.model.element import register

from ._viscous import Viscous


class Dashpot(Viscous):
    """Linear dashpot c between two particles while they are in contact (restitution)."""

    name = "dashpot"
    n_nodes = 2
    data_shapes = {"e": ("d",), "delta0": (), "c": ()}

    def _g(self, group):
        e = group.data["e"]
        return np.concatenate([e, -e], axis=1)

    def _in_contact(self, u, group):
        i, j = group.nodes[:, 0], group.nodes[:, 1]
        return group.data["delta0"] + np.einsum("kc,kc->k", u[i] - u[j], group.data["e"]) > 0.0

    def damping_pattern(self, u, X, group):
        g = self._g(group) * self._in_contact(u, group)[:, None]
        return g[:, :, None] * g[:, None, :]

    def damping_force_magnitude(self, u, v, X, group, params):
        """``c delta_dot`` while in contact (positive while the pair closes)."""
        rate = np.einsum("ka,ka->k", self._g(group), v[group.nodes].reshape(len(group), -1))
        return params[:, 0] * rate * self._in_contact(u, group)

    def peak_damping(self, group, params, X, energy):
        g = self._g(group)
        return params[:, 0, None, None] * g[:, :, None] * g[:, None, :]


register(Dashpot())
