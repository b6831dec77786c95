"""The design gradient an adjoint sweep accumulates: a response's sensitivity to masses and element parameters.

It lives with the integrators because each integrator owns its backward sweep
(``Integrator.adjoint``) and the solve stage may not import the adjoint stage above it;
``topopt_gran.adjoint`` records the history and turns a :class:`Sensitivity` into
``df/d(E, nu, rho, R)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Sensitivity:
    """Gradient of a response with respect to masses and element parameters.

    The residual's mass term is accumulated per dof (``lam * a``, one in-place
    update per step) and summed over components once, in ``g_mass``.
    """

    g_mass_direct: np.ndarray
    g_params: list
    g_mass_dof: np.ndarray
    #: ``df/du_0`` (flat): the response's sensitivity to the initial displacement, ``v_0`` held and
    #: ``a_0`` following ``u_0`` (``M a_0 + S(u_0) = 0``); what the gradient through a static
    #: precompression needs (``topopt_gran.adjoint.static``). None if a sweep does not give it.
    g_u0: np.ndarray | None = None

    @classmethod
    def zeros(cls, system):
        return cls(np.zeros(system.n), [np.zeros_like(bg.params) for bg in system.groups],
                   np.zeros(system.ndof))

    @property
    def g_mass(self) -> np.ndarray:
        return self.g_mass_direct - self.g_mass_dof.reshape(len(self.g_mass_direct), -1).sum(axis=1)

    def add_partials(self, p):
        """The response's direct design partials of one step or block (``responses.Partials``)."""
        if p.g_mass is not None:
            self.g_mass_direct += p.g_mass
        for gi, idx, vals in p.g_params:
            self.g_params[gi][idx] += vals

    def add_residual_term(self, system, lam, u, a, v=None):
        """``- lam . (dM/dx a + dS/dx(u, v))``, the design's entry through the residual;
        returns ``(K^T lam, C^T lam)``, computed in the same element pass (``C^T lam`` is None
        unless the system has velocity-dependent elements and ``v`` is given)."""
        self.g_mass_dof += lam * a
        if v is not None and system.velocity_dependent:
            Klam, Clam, g_param = system.adjoint_products_v(u, v, lam)
        else:
            (Klam, g_param), Clam = system.adjoint_products(u, lam), None
        for acc, b in zip(self.g_params, g_param):
            acc -= b
        return Klam, Clam


def or_zero(x, zero):
    """``x``, or the shared zero vector (never written to) for an absent partial."""
    return zero if x is None else x


def sweeps_compiled(integ, system) -> bool:
    """Whether the backward sweep can run compiled: the forward run was, and every element type
    has an adjoint kernel (a response gives block partials: ``responses.Response``)."""
    return integ.blocked(system) and system.compiled.adjoint is not None
