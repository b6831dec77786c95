"""Hertz sphere-wall contact (MODEL.md section 2), one node.

A wall is a sphere of infinite radius that does not move:
``delta = delta0 + u_i . n`` with ``n`` the wall's outward normal seen from
the particle (pointing into the wall); ``S_i = F n``, ``K_e = k n n^T``. The
reaction force on the wall is the element's force ``F``.

Static data per element: ``n`` (unit normal), ``delta0``, ``E_w``, ``nu_w``
(the wall material).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from topopt_gran.model.element import CompiledKernels, register

from ._hertz import HertzContact, hertz_energy, hertz_stiffness, kernel_nodes, prefactor_and_grad


@njit(cache=True, inline="always")
def _project(x, i, n, k):
    """``x_i . n_k``, summed from 0.0 in the order of c; written out for d = 2 and 3 (the same
    sums, as ``hertz_sphere._gap``)."""
    d = n.shape[1]
    if d == 2:
        return (0.0 + x[i, 0] * n[k, 0]) + x[i, 1] * n[k, 1]
    if d == 3:
        return ((0.0 + x[i, 0] * n[k, 0]) + x[i, 1] * n[k, 1]) + x[i, 2] * n[k, 2]
    p = 0.0
    for c in range(d):
        p += x[i, c] * n[k, c]
    return p


@njit(cache=True)
def _wall_add_force(u, nodes, n, delta0, A, out):
    n_el, d = n.shape
    energy = 0.0
    for k in range(n_el):
        i = nodes[k, 0]
        s = delta0[k] + _project(u, i, n, k)
        if s > 0.0:
            F = A[k] * s * np.sqrt(s)
            energy += 0.4 * F * s
            for c in range(d):
                out[i, c] += F * n[k, c]
    return energy


@njit(cache=True)
def _wall_add_force_2d(u, nodes, n, delta0, A, out):
    """``_wall_add_force`` for d = 2, ``_project``'s sum and the loop over c written in place: the
    same bits, 1.4-2.3x as fast a contact with the adjoint below (``benchmarks/kernel_floor.py --walls``)."""
    energy = 0.0
    for k in range(nodes.shape[0]):
        i = nodes[k, 0]
        s = delta0[k] + ((0.0 + u[i, 0] * n[k, 0]) + u[i, 1] * n[k, 1])
        if s > 0.0:
            F = A[k] * s * np.sqrt(s)
            energy += 0.4 * F * s
            out[i, 0] += F * n[k, 0]
            out[i, 1] += F * n[k, 1]
    return energy


@njit(cache=True)
def _wall_energies(u, nodes, n, delta0, A, out):
    """``out[k]``: contact k's potential energy (the compiled kernels' ``energy``)."""
    for k in range(n.shape[0]):
        i = nodes[k, 0]
        s = delta0[k] + _project(u, i, n, k)
        out[k] = hertz_energy(A[k], s)


@njit(cache=True)
def _wall_energies_2d(u, nodes, n, delta0, A, out):
    """``_wall_energies`` for d = 2, ``_project``'s sum written in place: the same bits, faster."""
    for k in range(n.shape[0]):
        i = nodes[k, 0]
        s = delta0[k] + ((0.0 + u[i, 0] * n[k, 0]) + u[i, 1] * n[k, 1])
        out[k] = hertz_energy(A[k], s)


@njit(cache=True)
def _wall_stiffness_product(u, nodes, n, delta0, A, w, out):
    n_el, d = n.shape
    for k in range(n_el):
        i = nodes[k, 0]
        s = delta0[k] + _project(u, i, n, k)
        if s > 0.0:
            proj = hertz_stiffness(A[k], s) * _project(w, i, n, k)
            for c in range(d):
                out[i, c] += proj * n[k, c]


@njit(cache=True)
def _wall_force_A_vjp(u, nodes, n, delta0, lam):
    n_el = n.shape[0]
    out = np.zeros((n_el, 1))
    for k in range(n_el):
        i = nodes[k, 0]
        s = delta0[k] + _project(u, i, n, k)
        if s > 0.0:
            out[k, 0] = s * np.sqrt(s) * _project(lam, i, n, k)
    return out


@njit(cache=True)
def _wall_energy_vjp(u, nodes, n, delta0, A, w, gu):
    n_el, d = n.shape
    gA = np.zeros((n_el, 1))
    for k in range(n_el):
        i = nodes[k, 0]
        s = delta0[k] + _project(u, i, n, k)
        if s > 0.0 and w[k] != 0.0:
            s32 = s * np.sqrt(s)
            F = w[k] * A[k] * s32
            for c in range(d):
                gu[i, c] += F * n[k, c]
            gA[k, 0] = w[k] * 0.4 * s32 * s
    return gA


@njit(cache=True)
def _wall_adjoint_acc(u, nodes, n, delta0, A, lam, out, g):
    """``out += K lam`` and ``g -= lam_e . dS_e/dA`` in one pass."""
    d = n.shape[1]
    for k in range(nodes.shape[0]):
        i = nodes[k, 0]
        s = delta0[k] + _project(u, i, n, k)
        if s > 0.0:
            sq = np.sqrt(s)
            proj = _project(lam, i, n, k)
            g[k, 0] -= s * sq * proj
            kp = 1.5 * A[k] * sq * proj
            for c in range(d):
                out[i, c] += kp * n[k, c]


@njit(cache=True)
def _wall_adjoint_acc_2d(u, nodes, n, delta0, A, lam, out, g):
    """``_wall_adjoint_acc`` for d = 2, written in place as ``_wall_add_force_2d``: the same bits."""
    for k in range(nodes.shape[0]):
        i = nodes[k, 0]
        s = delta0[k] + ((0.0 + u[i, 0] * n[k, 0]) + u[i, 1] * n[k, 1])
        if s > 0.0:
            sq = np.sqrt(s)
            proj = (0.0 + lam[i, 0] * n[k, 0]) + lam[i, 1] * n[k, 1]
            g[k, 0] -= s * sq * proj
            kp = 1.5 * A[k] * sq * proj
            out[i, 0] += kp * n[k, 0]
            out[i, 1] += kp * n[k, 1]


class HertzWall(HertzContact):
    """Hertz sphere-wall contact (a wall is a sphere of infinite radius)."""

    name = "hertz_wall"
    n_nodes = 1
    energy_share = 1.0
    data_shapes = {"n": ("d",), "delta0": (), "E_w": (), "nu_w": ()}

    def _prefactor(self, group, props):
        i = group.nodes[:, 0]
        Ew, nuw = group.data["E_w"], group.data["nu_w"]
        return prefactor_and_grad(props.E[i], props.nu[i], props.R[i], Ew, nuw, np.full(len(i), np.inf))

    def parameters(self, group, props):
        return self._prefactor(group, props)[0][:, None]

    def param_prop_grad(self, group, props):
        _, g = self._prefactor(group, props)
        out = {p: g[p][0][:, None, None] for p in g}
        out["rho"] = np.zeros((len(group), 1, 1))
        return out

    def delta(self, u, X, group):
        i = group.nodes[:, 0]
        return group.data["delta0"] + np.einsum("kc,kc->k", u[i], group.data["n"])

    def gap_gradient(self, u, X, group):
        return group.data["n"]

    def add_force(self, u, X, group, params, out):
        kernel = _wall_add_force_2d if u.shape[1] == 2 else _wall_add_force
        return kernel(u, group.nodes, group.data["n"], group.data["delta0"], params[:, 0], out)

    def energy(self, u, X, group, params):
        out = np.empty(len(group.nodes))
        kernel = _wall_energies_2d if u.shape[1] == 2 else _wall_energies
        kernel(u, group.nodes, group.data["n"], group.data["delta0"], params[:, 0], out)
        return out

    def energy_vjp(self, u, X, group, params, w, gu_out):
        return _wall_energy_vjp(u, group.nodes, group.data["n"], group.data["delta0"], params[:, 0], w, gu_out)

    def force_param_vjp(self, u, X, group, params, lam):
        return _wall_force_A_vjp(u, group.nodes, group.data["n"], group.data["delta0"], lam)

    def stiffness_product(self, u, X, group, params, w, out):
        _wall_stiffness_product(u, group.nodes, group.data["n"], group.data["delta0"], params[:, 0], w, out)

    def compiled(self, group, params, X):
        data = (kernel_nodes(group.nodes), np.ascontiguousarray(group.data["n"], dtype=float),
                np.ascontiguousarray(group.data["delta0"], dtype=float), np.ascontiguousarray(params[:, 0]))
        if X.shape[1] == 2:
            return CompiledKernels(_wall_add_force_2d, _wall_adjoint_acc_2d, data, _wall_energies_2d)
        return CompiledKernels(_wall_add_force, _wall_adjoint_acc, data, _wall_energies)


register(HertzWall())
