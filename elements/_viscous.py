"""What the viscous element types share: a force ``D_e(u, v)`` that is linear in the velocities,
``D_e = c_e B_e(u) v_e`` with a coefficient ``c`` (N s/m, per element, static data) and a
matrix ``B_e`` that the kinematics gives (``C_e = c_e B_e``), no potential and no elastic force.

A subclass gives ``B_e`` (``damping_pattern``) and, for the outputs, the scalar force. The
coefficient does not depend on the design (``param_prop_grad`` is zero), but it is the element's
parameter, so the adjoint returns ``df/dc`` too (``Sensitivity.g_params``).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.model.element import ElementType


class Viscous(ElementType):
    """Base of the linear viscous elements (``velocity_dependent``); see the module docstring."""

    param_names = ("c",)
    velocity_dependent = True

    def damping_pattern(self, u, X, group) -> np.ndarray:
        """``B_e(u)`` ``(n_el, nd, nd)``: ``D_e = c_e B_e v_e``."""
        raise NotImplementedError

    def check_data(self, name, group):
        self.nonnegative_data(name, group, "c", "a damping coefficient (N s/m)")

    # parameters: the coefficient, from the static data
    def parameters(self, group, props):
        return np.asarray(group.data["c"], dtype=float)[:, None]

    def param_prop_grad(self, group, props):
        zero = np.zeros((len(group), 1, group.nodes.shape[1]))
        return {p: zero for p in ("E", "nu", "rho", "R")}

    # no potential, no elastic force
    def _local_zeros(self, u, group, square=False):
        nd = group.nodes.shape[1] * u.shape[1]
        return np.zeros((len(group), nd, nd) if square else (len(group), nd))

    def local_force(self, u, X, group, params):
        return self._local_zeros(u, group)

    def add_force(self, u, X, group, params, out):
        return 0.0

    def local_stiffness(self, u, X, group, params):
        return self._local_zeros(u, group, square=True)

    def energy(self, u, X, group, params):
        return np.zeros(len(group))

    def energy_param_grad(self, u, X, group, params):
        return np.zeros((len(group), 1))

    def force_magnitude(self, u, X, group, params):
        return np.zeros(len(group))

    def force_param_grad(self, u, X, group, params):
        return self._local_zeros(u, group)[:, None, :]

    def peak_tangent(self, group, params, X, energy):
        return np.zeros((len(group),) + (group.nodes.shape[1] * X.shape[1],) * 2)

    # the damping part
    def _B_v(self, u, v, X, group):
        B = self.damping_pattern(u, X, group)
        return B, np.einsum("kab,kb->ka", B, v[group.nodes].reshape(len(group), -1))

    def damping_force(self, u, v, X, group, params):
        return params[:, :1] * self._B_v(u, v, X, group)[1]

    def local_damping(self, u, v, X, group, params):
        return params[:, 0, None, None] * self.damping_pattern(u, X, group)

    def damping_param_grad(self, u, v, X, group, params):
        return self._B_v(u, v, X, group)[1][:, None, :]
