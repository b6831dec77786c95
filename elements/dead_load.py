"""A prescribed force on one particle, constant in time and direction: ``dead_load``, one node.

The static precompression of a packing (``topopt_gran.model.loads.Force``, docs/precompression.md)
is a load that stays on during the impact, as the weight or the clamp of an experiment does; as an
element it is held in every transient, static solve and adjoint without any of them knowing it.
With the load ``F n`` (magnitude ``F`` in N, unit direction ``n``) on particle ``i`` the residual
``M a + S(u) = 0`` needs ``S_i = -F n``: the potential is ``phi = -F n . u_i`` and the tangent is
zero.

Static data per element: ``n`` (unit direction) and ``F`` (N). ``F`` is also the element's
parameter (as ``A`` is a Hertz contact's), independent of the particle properties, so the adjoint's
parameter products already give a gradient with respect to it.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from topopt_gran.model.element import PROPS, CompiledKernels, ElementType, register


@njit(cache=True)
def _load_add_force(u, nodes, n, F, out):
    """``out_i -= F n``; returns the potential ``-F n . u_i`` of the group."""
    energy = 0.0
    for k in range(nodes.shape[0]):
        i = nodes[k, 0]
        for c in range(n.shape[1]):
            out[i, c] -= F[k] * n[k, c]
            energy -= F[k] * n[k, c] * u[i, c]
    return energy


@njit(cache=True)
def _load_adjoint(u, nodes, n, F, lam, out, g):
    """No tangent (``out`` unchanged); ``g -= lam_i . dS/dF = -lam_i . n``."""
    for k in range(nodes.shape[0]):
        i = nodes[k, 0]
        for c in range(n.shape[1]):
            g[k, 0] += lam[i, c] * n[k, c]


class DeadLoad(ElementType):
    """A constant force ``F n`` on one particle (a dead load)."""

    name = "dead_load"
    n_nodes = 1
    energy_share = 1.0
    param_names = ("F",)
    data_shapes = {"n": ("d",), "F": ()}

    def parameters(self, group, props):
        return np.asarray(group.data["F"], dtype=float).reshape(-1, 1).copy()

    def param_prop_grad(self, group, props):
        return {p: np.zeros((len(group), 1, 1)) for p in PROPS}

    def local_force(self, u, X, group, params):
        return -params[:, :1] * group.data["n"]

    def add_force(self, u, X, group, params, out):
        return _load_add_force(u, group.nodes, group.data["n"], params[:, 0].copy(), out)

    def local_stiffness(self, u, X, group, params):
        d = u.shape[1]
        return np.zeros((len(group), d, d))

    def energy(self, u, X, group, params):
        return -params[:, 0] * np.einsum("kc,kc->k", u[group.nodes[:, 0]], group.data["n"])

    def force_magnitude(self, u, X, group, params):
        return params[:, 0].copy()

    def force_magnitude_grad(self, u, X, group, params):
        return np.zeros((len(group), u.shape[1]))

    def force_param_grad(self, u, X, group, params):
        return -group.data["n"][:, None, :]

    def force_magnitude_param_grad(self, u, X, group, params):
        return np.ones((len(group), 1))

    def energy_param_grad(self, u, X, group, params):
        return -np.einsum("kc,kc->k", u[group.nodes[:, 0]], group.data["n"])[:, None]

    def peak_tangent(self, group, params, X, energy):
        """Zero at any state: a dead load has no stiffness."""
        d = np.asarray(X).shape[1]
        return np.zeros((len(group), d, d))

    def rebase(self, group, u, X):
        """The same load: it does not depend on the state (its potential shifts by a constant)."""
        return group

    def compiled(self, group, params, X):
        data = (group.nodes, np.ascontiguousarray(group.data["n"], dtype=float), np.ascontiguousarray(params[:, 0]))
        return CompiledKernels(_load_add_force, _load_adjoint, data)


register(DeadLoad())
