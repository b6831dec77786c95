"""The element contract and the element-type registry.

An element type is a family of small nonlinear elements (a Hertz contact, a
wall contact, a dashpot ...) evaluated *vectorised over a whole group*. The
assembly only ever talks to this interface; it knows no physics. An element
knows nothing of time integration.

Shapes (``n_el`` elements of ``k`` nodes each, space dimension ``d``, local
dof count ``nd = k d``, ``n`` particles):

- ``u``: displacements, ``(n, d)``;
- ``local_force``: the element's contribution to the internal force
  ``S(u) = dPhi/du`` at its nodes, ``(n_el, nd)``;
- ``local_stiffness``: ``dS_e/du_e``, ``(n_el, nd, nd)``;
- ``energy``: the potential of each element, ``(n_el,)``;
- ``force_magnitude``: the scalar contact force (e.g. the reaction on a wall),
  ``(n_el,)``, and ``force_magnitude_grad`` its derivative, ``(n_el, nd)``;
- parameters: ``(n_el, n_par)`` values of the element's own parameters
  (``param_names``), computed from the properties of its nodes;
- ``force_magnitude_param_grad``: ``d force_magnitude / d param``, ``(n_el, n_par)``;
- ``force_param_grad``: ``d local_force / d param``, ``(n_el, n_par, nd)``;
- ``energy_param_grad``: ``d energy / d param``, ``(n_el, n_par)``;
- ``param_prop_grad``: ``d param / d prop`` of each node for each particle
  property in ``PROPS``, a dict ``prop -> (n_el, n_par, k)``.

Optionally, ``compiled(group, params, X)`` returns numba kernels of the group
(:class:`CompiledKernels`); when every group of a scene has them, explicit
runs and their adjoint step in compiled loops instead of Python (same
results to round-off). Without them everything still works, step by step.

A new element type is one file in ``elements/`` plus one line in
``elements/__init__.py``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

#: Per-particle properties an element parameter may depend on.
PROPS = ("E", "nu", "rho", "R")


@dataclass(frozen=True)
class CompiledKernels:
    """An element group's numba kernels for the compiled time loops.

    - ``force(U, *data, out) -> float``: ``out (n, d) += S_e(U)`` for every
      element; returns the group's potential energy;
    - ``adjoint(U, *data, lam, out, g)`` (or None): ``out += K_e(U) lam_e`` and
      ``g (n_el, n_par) -= lam_e . dS_e/dp``, the two products of a backward step;
    - ``data``: the tuple of arrays both read after ``U`` (connectivity, static
      data, current parameters; ``X`` too if the kinematics needs it), passed
      through unchanged. The element's own fused kernels usually fit as they are.
    """

    force: object
    adjoint: object
    data: tuple


@dataclass
class ElementGroup:
    """A group of elements of one type: connectivity plus static data.

    ``data`` holds per-element arrays fixed for the scene (directions,
    initial overlaps, wall properties ...). ``tags`` names subsets of the
    group's elements (e.g. the contacts with the ``top`` wall).
    """

    kind: str
    nodes: np.ndarray  # (n_el, k) particle indices
    data: dict[str, np.ndarray] = field(default_factory=dict)
    tags: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self.nodes = np.ascontiguousarray(self.nodes, dtype=np.int64)
        if self.nodes.ndim != 2:
            raise InputError(f"element group {self.kind!r}: nodes must be a 2-D array (n_el, k)")

    def __len__(self) -> int:
        return self.nodes.shape[0]

    def subset(self, sel: np.ndarray) -> "ElementGroup":
        """The elements ``sel`` of this group (data sliced along the element axis)."""
        return ElementGroup(self.kind, self.nodes[sel], {k: v[sel] for k, v in self.data.items()})


class ElementType:
    """Base class documenting the contract (see the module docstring)."""

    name: str = ""
    n_nodes: int = 2
    param_names: tuple[str, ...] = ()
    #: fraction of an element's energy attributed to each of its nodes
    #: (particle total energy, MODEL.md section 4)
    energy_share: float = 0.5
    #: per-element static data the kernels read, with its trailing shape
    #: (``"d"`` = space dimension); checked before any kernel runs
    data_shapes: dict = {}

    # --- parameters from node properties ---------------------------------
    def parameters(self, group: ElementGroup, props) -> np.ndarray:
        raise NotImplementedError

    def param_prop_grad(self, group: ElementGroup, props) -> dict[str, np.ndarray]:
        raise NotImplementedError

    # --- state-dependent kernels ------------------------------------------
    def local_force(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def add_force(self, u, X, group, params, out) -> float:
        """Accumulate the internal force into ``out`` ``(n, d)`` and return the
        group's potential energy (computed alongside: explicit runs track the
        energy drift at no extra pass).

        Default: scatter ``local_force``; fast element types override it with
        a fused kernel.
        """
        f = self.local_force(u, X, group, params)
        d = u.shape[1]
        for a in range(group.nodes.shape[1]):
            np.add.at(out, group.nodes[:, a], f[:, a * d:(a + 1) * d])
        return float(self.energy(u, X, group, params).sum())

    def local_stiffness(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def energy(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def force_magnitude(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def force_magnitude_grad(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def force_param_grad(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def energy_param_grad(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def force_magnitude_param_grad(self, u, X, group, params) -> np.ndarray:
        raise NotImplementedError

    def force_param_vjp(self, u, X, group, params, lam) -> np.ndarray:
        """``lam_e . dS_e/dp`` for a field ``lam`` ``(n, d)``: ``(n_el, n_par)``.

        Default: through ``force_param_grad``; the adjoint calls it every step.
        """
        lam_local = lam[group.nodes].reshape(len(group), -1)
        return np.einsum("kpa,ka->kp", self.force_param_grad(u, X, group, params), lam_local)

    def energy_vjp(self, u, X, group, params, w, gu_out) -> np.ndarray:
        """For element weights ``w`` ``(n_el,)``: accumulate ``sum_e w_e dphi_e/du`` into
        ``gu_out`` ``(n, d)`` and return ``w_e dphi_e/dp`` ``(n_el, n_par)``.

        Energy targets call it at every step of the backward sweep. Default:
        through ``local_force`` (which is ``dphi/du``) and ``energy_param_grad``.
        """
        d = u.shape[1]
        f = w[:, None] * self.local_force(u, X, group, params)
        for a in range(group.nodes.shape[1]):
            np.add.at(gu_out, group.nodes[:, a], f[:, a * d:(a + 1) * d])
        return w[:, None] * self.energy_param_grad(u, X, group, params)

    def adjoint_products(self, u, X, group, params, lam, out) -> np.ndarray:
        """``K_e lam_e`` accumulated into ``out`` and ``lam_e . dS_e/dp`` returned: the two
        products of one backward step at the same state, in one pass where fused."""
        self.stiffness_product(u, X, group, params, lam, out)
        return self.force_param_vjp(u, X, group, params, lam)

    def stiffness_product(self, u, X, group, params, w, out) -> None:
        """Accumulate ``K_e(u) w_e`` into ``out`` ``(n, d)`` for a field ``w`` ``(n, d)``.

        Default: through ``local_stiffness``; used by the adjoint (``K_n lam_n``).
        """
        d = u.shape[1]
        wl = w[group.nodes].reshape(len(group), -1)
        f = np.einsum("kab,kb->ka", self.local_stiffness(u, X, group, params), wl)
        for a in range(group.nodes.shape[1]):
            np.add.at(out, group.nodes[:, a], f[:, a * d:(a + 1) * d])

    def max_stiffness(self, delta_max, group, params) -> np.ndarray:
        """Tangent stiffness at a compression ``delta_max`` (stability estimates)."""
        raise NotImplementedError

    def compiled(self, group, params, X) -> CompiledKernels | None:
        """Numba kernels for the compiled time loops, or None (the default: the
        scene then steps in Python, through the vectorised methods above)."""
        return None


_REGISTRY: dict[str, ElementType] = {}


def register(etype: ElementType) -> ElementType:
    """Make an element type known under ``etype.name``."""
    _REGISTRY[etype.name] = etype
    return etype


def get_element_type(name: str) -> ElementType:
    from . import elements  # noqa: F401  (populates the registry)

    try:
        return _REGISTRY[name]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY))
        raise InputError(f"unknown element type {name!r}; known: {known}") from None
