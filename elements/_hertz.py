"""The Hertz law shared by the sphere-sphere and sphere-wall elements.

Force ``F = A [delta]_+^{3/2}``, stiffness ``k = 3/2 A [delta]_+^{1/2}``,
potential ``phi = 2/5 A [delta]_+^{5/2}`` with

    A = 4/3 sqrt(R_eff) E*,   1/E* = (1 - nu_i^2)/E_i + (1 - nu_j^2)/E_j,

which is MODEL.md's ``A_ij`` rewritten (``R_eff = R_i R_j/(R_i + R_j)``, or
``R_i`` against a wall).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from topopt_gran.errors import InputError
from topopt_gran.model.element import ElementGroup, ElementType


@njit(cache=True, inline="always")
def hertz_force(A, delta):
    return A * delta * np.sqrt(delta) if delta > 0.0 else 0.0


@njit(cache=True, inline="always")
def hertz_stiffness(A, delta):
    return 1.5 * A * np.sqrt(delta) if delta > 0.0 else 0.0


@njit(cache=True, inline="always")
def hertz_energy(A, delta):
    return 0.4 * A * delta * delta * np.sqrt(delta) if delta > 0.0 else 0.0


#: Node indices the compiled kernels take: unsigned, so numba indexes with no negative-index
#: wraparound test (1.3-1.4x the contact rate of int64 indices, benchmarks/speed.py); 32 bits
#: halve the connectivity's memory traffic. The arithmetic is the same, so are the results.
KERNEL_INDEX = np.uint32


def kernel_nodes(nodes: np.ndarray) -> np.ndarray:
    """``nodes`` as the compiled kernels' contiguous unsigned indices (``KERNEL_INDEX``)."""
    if nodes.size and int(nodes.max()) >= np.iinfo(KERNEL_INDEX).max:
        raise InputError(f"{int(nodes.max()) + 1} particles: the compiled contact kernels index at most "
                         f"{np.iinfo(KERNEL_INDEX).max} particles; split the scene")
    return np.ascontiguousarray(nodes, dtype=KERNEL_INDEX)


def prefactor_and_grad(Ei, nui, Ri, Ej, nuj, Rj):
    """``A`` and its derivatives w.r.t. (E, nu, R) of both bodies.

    ``Rj = inf`` describes a wall (then ``R_eff = R_i``). Returns ``A`` and a
    dict ``prop -> (dA/dprop_i, dA/dprop_j)``.
    """
    ci = (1.0 - nui**2) / Ei
    cj = (1.0 - nuj**2) / Ej
    Estar = 1.0 / (ci + cj)
    wall = np.isinf(Rj)
    Rj_safe = np.where(wall, 1.0, Rj)
    Reff = np.where(wall, Ri, Ri * Rj_safe / (Ri + Rj_safe))
    sq = np.sqrt(Reff)
    A = 4.0 / 3.0 * sq * Estar
    # dE*/dE_i = E*^2 (1 - nu_i^2)/E_i^2 ; dE*/dnu_i = E*^2 2 nu_i / E_i
    dA_dEstar = 4.0 / 3.0 * sq
    dA_dReff = A / (2.0 * Reff)
    dReff_dRi = np.where(wall, 1.0, Rj_safe**2 / (Ri + Rj_safe) ** 2)
    dReff_dRj = np.where(wall, 0.0, Ri**2 / (Ri + Rj_safe) ** 2)
    grad = {
        "E": (dA_dEstar * Estar**2 * ci / Ei, dA_dEstar * Estar**2 * cj / Ej),
        "nu": (dA_dEstar * Estar**2 * 2.0 * nui / Ei, dA_dEstar * Estar**2 * 2.0 * nuj / Ej),
        "R": (dA_dReff * dReff_dRi, dA_dReff * dReff_dRj),
    }
    return A, grad


class HertzContact(ElementType):
    """A contact whose force follows the Hertz law of one compression ``delta(u)``.

    Subclasses give the kinematics (``delta`` and its gradient
    ``gap_gradient``, ``(n_el, k d)``), the prefactor ``A`` from the node
    properties, and fused kernels where speed matters; everything that only
    needs ``delta`` and ``d delta/du`` is here, once. Parameter: ``A`` only.
    """

    param_names = ("A",)

    def delta(self, u, X, group) -> np.ndarray:
        raise NotImplementedError

    def gap_gradient(self, u, X, group) -> np.ndarray:
        raise NotImplementedError

    def rebase(self, group, u, X):
        """The compression at ``u`` becomes the contact's ``delta0`` (``delta0 + delta(u) - delta(0)``):
        exact for the linearised geometry; the exact geometry keeps its reference direction, which
        is the deformed one only for collinear contacts (a chain)."""
        moved = self.delta(u, X, group) - self.delta(np.zeros_like(u), X, group)
        data = {**group.data, "delta0": group.data["delta0"] + moved}
        return ElementGroup(group.kind, group.nodes, data, dict(group.tags))

    def _compression(self, u, X, group):
        return np.maximum(self.delta(u, X, group), 0.0)

    def force_magnitude(self, u, X, group, params):
        dl = self._compression(u, X, group)
        return params[:, 0] * dl * np.sqrt(dl)

    def force_magnitude_grad(self, u, X, group, params):
        dl = self._compression(u, X, group)
        return (1.5 * params[:, 0] * np.sqrt(dl))[:, None] * self.gap_gradient(u, X, group)

    def local_force(self, u, X, group, params):
        return self.force_magnitude(u, X, group, params)[:, None] * self.gap_gradient(u, X, group)

    def local_stiffness(self, u, X, group, params):
        """``k g g^T``: exact for a gap linear in ``u``; curved gaps add their term."""
        dl = self._compression(u, X, group)
        g = self.gap_gradient(u, X, group)
        return (1.5 * params[:, 0] * np.sqrt(dl))[:, None, None] * g[:, :, None] * g[:, None, :]

    def energy(self, u, X, group, params):
        dl = self._compression(u, X, group)
        return 0.4 * params[:, 0] * dl * dl * np.sqrt(dl)

    # F, S and phi are linear in A: their A-derivatives are the values at A = 1
    def force_param_grad(self, u, X, group, params):
        dl = self._compression(u, X, group)
        return ((dl * np.sqrt(dl))[:, None] * self.gap_gradient(u, X, group))[:, None, :]

    def force_magnitude_param_grad(self, u, X, group, params):
        dl = self._compression(u, X, group)
        return (dl * np.sqrt(dl))[:, None]

    def energy_param_grad(self, u, X, group, params):
        dl = self._compression(u, X, group)
        return (0.4 * dl * dl * np.sqrt(dl))[:, None]

    # stability estimates: the closed form of the default search in ElementType.peak_tangent
    def peak_compression(self, group, params, energy):
        """``delta`` with ``2/5 A delta^{5/2} = energy``, at least the precompression ``delta0``."""
        d0 = np.maximum(group.data.get("delta0", np.zeros(len(group))), 0.0)
        return np.maximum((2.5 * np.asarray(energy, float) / np.maximum(params[:, 0], 1e-300)) ** 0.4, d0)

    def peak_tangent(self, group, params, X, energy):
        """The element's own tangent with every contact moved along its gap gradient to its peak
        compression (``k g g^T``, plus the curved gap's term for the exact geometry)."""
        local, Xl = group.detached(X)
        zero = np.zeros_like(Xl)
        g = self.gap_gradient(zero, Xl, local)
        more = self.peak_compression(group, params, energy) - self.delta(zero, Xl, local)
        u = ((more / np.sum(g * g, axis=1))[:, None] * g).reshape(Xl.shape)
        return self.local_stiffness(u, Xl, local, params)
