"""The element contract: what an element type computes for the assembly, and how a type is found
by name (the registry). One job: the boundary between the generic core and every element.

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

Velocity-dependent elements (dashpots, dampers: ``velocity_dependent = True``)
add a force ``D_e(u, v)`` to ``S_e(u)``, so the residual becomes
``M a + S(u) + D(u, v)``; they provide ``damping_force`` (``(n_el, nd)``),
``local_damping`` (``C_e = dD_e/dv_e``, ``(n_el, nd, nd)``), optionally
``damping_stiffness`` (``dD_e/du_e``, default zero) and ``damping_param_grad``
(``dD_e/dp``, ``(n_el, n_par, nd)``); the adjoint uses their transposes
(``damping_adjoint_products``). A purely viscous element has no potential
(``energy`` zero) and no ``S_e``.

Stability estimates (``topopt_gran.solve.stability``) ask each element for
``peak_tangent(group, params, X, energy)``: its own tangent at the stiffest
state it can reach storing at most ``energy`` (J), element by element; and,
if it has a notion of compression, ``peak_compression`` (for the small-strain
validity warning). The defaults find that state from the element's own
``energy`` and ``local_stiffness`` (no law assumed); a closed form is faster.

Scene checks of the law's own (``check(group, scene, tol)``, called by
``Scene.validate``; e.g. the Hertz spheres of a contact touch) and of its static
data (``check_data``) belong to the element type; the scene knows no law.

Optionally, ``compiled(group, params, X)`` returns numba kernels of the group
(:class:`CompiledKernels`); when every group of a scene has them, explicit
runs and their adjoint step in compiled loops instead of Python (same
results to round-off). Without them everything still works, step by step.
Velocity-dependent elements always step in Python (the compiled loops have
no velocity argument).

A new element type is one file in ``elements/`` plus one line in
``elements/__init__.py``, or a file of the user's own (``load_element_file``,
``--elements FILE``) or a package's entry point in the group
``topopt_gran.elements`` (:func:`load_plugins`); no edit of this package.
"""
from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.loader import load_module_file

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
      through unchanged. The element's own fused kernels usually fit as they are;
    - ``energy(U, *data, out)`` (optional): ``out[k]`` = element k's potential
      energy, the values of the type's ``energy``. With it, responses that share
      element energies out to particles are recorded inside the compiled loop
      (``topopt_gran.solve.recording``); without it they read columns of the states.
    """

    force: object
    adjoint: object
    data: tuple
    energy: object = None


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

    def detached(self, X: np.ndarray) -> tuple["ElementGroup", np.ndarray]:
        """Every element on nodes of its own: ``(group, X_local)`` with ``n_el k`` particles, element
        ``e``'s node ``a`` being particle ``e k + a`` (so each element can be put in a state of its own,
        as the stability estimates do)."""
        n_el, k = self.nodes.shape
        nodes = np.arange(n_el * k, dtype=np.int64).reshape(n_el, k)
        return ElementGroup(self.kind, nodes, dict(self.data)), np.asarray(X, dtype=float)[self.nodes.ravel()]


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

    def check_data(self, name: str, group: ElementGroup) -> None:
        """Refuse static data outside the law's range with an InputError (called by
        ``Scene.validate`` after the shapes are checked); default: no further check."""

    def check(self, group: ElementGroup, scene, tol: float) -> None:
        """Refuse a scene in which the law does not hold for ``group`` (e.g. contacts whose
        particles do not touch) with an InputError; called by ``Scene.validate`` after the
        arrays and the particle properties are checked. ``tol``: the relative tolerance of
        geometric conditions. Default: no check."""

    def nonnegative_data(self, name: str, group: ElementGroup, key: str, what: str) -> None:
        """``check_data`` helper: every element's ``data[key] >= 0``, else an InputError naming it."""
        bad = np.flatnonzero(np.asarray(group.data[key]) < 0)
        if bad.size:
            k = int(bad[0])
            raise InputError(f"element group {name!r} ({self.name}) data {key!r} of element {k} is "
                             f"{float(group.data[key][k])!r}; {what} must be >= 0")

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

    # --- stability estimates (topopt_gran.solve.stability) ----------------------------
    #: scales (m) searched by the default :meth:`peak_tangent` for a displacement that stores the
    #: energy budget: from a femtometre to a metre
    PEAK_SEARCH = (1e-15, 1.0)

    def peak_tangent(self, group, params, X, energy) -> np.ndarray:
        """The element's tangent ``(n_el, nd, nd)`` at the stiffest state it can reach while storing
        at most ``energy`` ``(n_el,)`` J, each element on its own.

        Default, from the element's own ``energy`` and ``local_stiffness`` only: for each local dof
        and sign, the largest displacement of that dof alone whose energy stays within the budget
        (bisection on a log scale over :attr:`PEAK_SEARCH`), and the tangent there; per element the
        one with the largest trace. Exact for a law whose stiffness grows with its one deformation
        measure (any direction that deforms it reaches the same state), and the reference tangent
        for an element that stores no energy. An element with a closed form overrides it.
        """
        local, Xl = group.detached(X)
        n_el, k = group.nodes.shape
        d = Xl.shape[1]
        nd = k * d
        zero = np.zeros((n_el * k, d))
        best = self.local_stiffness(zero, Xl, local, params)
        best_tr = np.trace(best, axis1=1, axis2=2)
        budget = np.asarray(energy, dtype=float)
        lo_s, hi_s = (np.log(v) for v in self.PEAK_SEARCH)
        for dof in range(nd):
            for sign in (1.0, -1.0):
                def state(scale):
                    u = zero.copy().reshape(n_el, nd)
                    u[:, dof] = sign * scale
                    return u.reshape(n_el * k, d)

                lo, hi = np.full(n_el, lo_s), np.full(n_el, hi_s)
                for _ in range(60):
                    mid = 0.5 * (lo + hi)
                    over = self.energy(state(np.exp(mid)), Xl, local, params) > budget
                    hi, lo = np.where(over, mid, hi), np.where(over, lo, mid)
                Kt = self.local_stiffness(state(np.exp(lo)), Xl, local, params)
                tr = np.trace(Kt, axis1=1, axis2=2)
                better = tr > best_tr
                best[better], best_tr[better] = Kt[better], tr[better]
        return best

    def peak_compression(self, group, params, energy) -> np.ndarray | None:
        """Largest compression ``(n_el,)`` (m) storing ``energy`` J, for the small-strain validity
        warning; None (the default) for an element without a compression."""
        return None

    def peak_damping(self, group, params, X, energy) -> np.ndarray:
        """Velocity-dependent elements: the damping matrix ``(n_el, nd, nd)`` at the same state
        (explicit RK4's limit). Default: ``local_damping`` at rest in the reference configuration."""
        local, Xl = group.detached(X)
        zero = np.zeros((local.nodes.size, Xl.shape[1]))
        return self.local_damping(zero, zero, Xl, local, params)

    # --- starting a transient from a static state (topopt_gran.solve.static) ----------
    def rebase(self, group: ElementGroup, u, X) -> ElementGroup:
        """The group with the deformed state ``u`` ``(n, d)`` made its reference: at zero
        displacement the returned group gives the force and tangent this one gives at ``u`` (its
        energy up to a constant), so a transient from rest starts in that state. Default: refused
        (a type that cannot say it)."""
        raise InputError(f"element type {self.name!r} cannot start a transient from a static state (it has no "
                         "rebase(group, u, X)); solve the static problem without it, or give the type a rebase")

    # --- velocity-dependent elements (velocity_dependent = True) ------------------
    #: True: the element adds a force ``D_e(u, v)`` (a dashpot, a damper): see the module docstring
    velocity_dependent: bool = False
    #: ``dS_e/du``, ``dD_e/du`` and ``C_e`` are symmetric (the implicit solvers may use Cholesky)
    symmetric_tangent: bool = True

    def damping_force(self, u, v, X, group, params) -> np.ndarray:
        """``D_e(u, v)`` ``(n_el, nd)``."""
        raise NotImplementedError

    def damping_force_magnitude(self, u, v, X, group, params) -> np.ndarray:
        """The scalar force of the damping part ``(n_el,)`` (added to ``force_magnitude`` in
        outputs such as the VTK ``contact_force``); default NaN: not known."""
        return np.full(len(group), np.nan)

    def local_damping(self, u, v, X, group, params) -> np.ndarray:
        """``C_e = dD_e/dv_e`` ``(n_el, nd, nd)``."""
        raise NotImplementedError

    def damping_stiffness(self, u, v, X, group, params) -> np.ndarray:
        """``dD_e/du_e`` ``(n_el, nd, nd)``. Default: zero (a damping coefficient that does not
        change with the deformation)."""
        nd = group.nodes.shape[1] * u.shape[1]
        return np.zeros((len(group), nd, nd))

    def damping_param_grad(self, u, v, X, group, params) -> np.ndarray:
        """``dD_e/dp`` ``(n_el, n_par, nd)``."""
        raise NotImplementedError

    def add_damping_force(self, u, v, X, group, params, out) -> float:
        """Accumulate ``D_e`` into ``out`` ``(n, d)``; return the power it takes out of the motion,
        ``sum_e v_e . D_e`` (W). Default: scatter ``damping_force``."""
        f = self.damping_force(u, v, X, group, params)
        d = u.shape[1]
        for a in range(group.nodes.shape[1]):
            np.add.at(out, group.nodes[:, a], f[:, a * d:(a + 1) * d])
        return float(np.sum(f * v[group.nodes].reshape(len(group), -1)))

    def damping_adjoint_products(self, u, v, X, group, params, lam, out_u, out_v) -> np.ndarray:
        """``out_u += (dD_e/du_e)^T lam_e``, ``out_v += C_e^T lam_e``; return ``lam_e . dD_e/dp``
        ``(n_el, n_par)``: the damping's terms of a backward step. Default: through the local
        matrices (transposed, so a non-symmetric law is right too)."""
        d = u.shape[1]
        lam_l = lam[group.nodes].reshape(len(group), -1)
        for mats, out in ((self.damping_stiffness(u, v, X, group, params), out_u),
                          (self.local_damping(u, v, X, group, params), out_v)):
            f = np.einsum("kba,kb->ka", mats, lam_l)
            for a in range(group.nodes.shape[1]):
                np.add.at(out, group.nodes[:, a], f[:, a * d:(a + 1) * d])
        return np.einsum("kpa,ka->kp", self.damping_param_grad(u, v, X, group, params), lam_l)

    def compiled(self, group, params, X) -> CompiledKernels | None:
        """Numba kernels for the compiled time loops, or None (the default: the
        scene then steps in Python, through the vectorised methods above)."""
        return None


_REGISTRY: dict[str, ElementType] = {}

#: Entry-point groups through which installed packages contribute element types and problems.
ELEMENT_ENTRY_POINTS = "topopt_gran.elements"


def register(etype: ElementType) -> ElementType:
    """Make an element type known under ``etype.name`` (an instance of an :class:`ElementType`
    subclass). A name taken by another class is refused: a user's type never silently replaces a
    built-in one; registering the same class again (a module loaded twice) replaces it."""
    if isinstance(etype, type) and issubclass(etype, ElementType):
        etype = etype()
    if not isinstance(etype, ElementType):
        raise InputError(f"register({etype!r}): give an instance of a topopt_gran.model.element.ElementType subclass")
    if not isinstance(etype.name, str) or not etype.name:
        raise InputError(f"element type {type(etype).__name__} has no name; set the class attribute name = '...'")
    old = _REGISTRY.get(etype.name)
    if old is not None and _identity(old) != _identity(etype):
        raise InputError(f"element type name {etype.name!r} is taken by {_qualname(old)}; give "
                         f"{_qualname(etype)} another name")
    _REGISTRY[etype.name] = etype
    return etype


def _qualname(obj) -> str:
    """The class of ``obj`` as ``module.QualName`` (for messages)."""
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


def _identity(obj) -> str:
    """What makes two element classes the same: their source file and name where the class has
    methods (a file loaded twice, under two module names, is the same class), else the module."""
    cls = type(obj)
    for v in vars(cls).values():
        code = getattr(v, "__code__", None)
        if code is not None:
            return f"{code.co_filename}:{cls.__qualname__}"
    return _qualname(obj)


def load_element_file(path) -> list[str]:
    """Import a user's element module from a file (it defines ElementType subclasses and calls
    :func:`register`); returns the names it registered. A problem module that uses its own element
    type calls this with the element file's path, or defines and registers the type itself."""
    path = os.fspath(path)
    before = dict(_REGISTRY)
    stem = os.path.splitext(os.path.basename(path))[0]
    load_module_file(path, f"topopt_gran_user_element_{stem}", what="element module",
                     defines="defines an ElementType subclass and calls topopt_gran.model.element.register")
    added = [n for n, e in _REGISTRY.items() if before.get(n) is not e]
    if not added:
        raise InputError(f"element module {path!r} registered no element type; call "
                         "topopt_gran.model.element.register(YourElement()) in it")
    return added


_PLUGINS_LOADED: set = set()


def entry_points(group: str) -> list:
    """The installed packages' entry points of ``group`` (``importlib.metadata``)."""
    from importlib.metadata import entry_points as eps  # slow to import; only for plugin look-ups

    return list(eps(group=group))


def load_plugins(group: str = ELEMENT_ENTRY_POINTS) -> None:
    """Load, once per process, every entry point of the element group: each names a module
    (importing it registers its types) or an ElementType subclass or instance (registered here).
    A plugin that fails to load is an InputError naming its package and entry point."""
    if group in _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED.add(group)
    for ep in entry_points(group):
        try:
            obj = ep.load()
        except Exception as exc:
            raise InputError(f"the element plugin {ep.name!r} = {ep.value!r} (entry point group {group!r}, "
                             f"package {getattr(ep.dist, 'name', '?')}) failed to load: {type(exc).__name__}: "
                             f"{exc}; fix or uninstall that package") from exc
        if isinstance(obj, ElementType) or (isinstance(obj, type) and issubclass(obj, ElementType)):
            register(obj)


def element_types() -> dict[str, ElementType]:
    """Every known element type: the built-in ones (``elements/``), the installed plugins', and
    those registered from files."""
    importlib.import_module("topopt_gran.elements")  # the built-in types register themselves (found by name,
    # like the entry points: the model depends on no element)

    load_plugins()
    return dict(_REGISTRY)


def get_element_type(name: str) -> ElementType:
    known = element_types()
    try:
        return known[name]
    except KeyError:
        raise InputError(f"unknown element type {name!r}; known: {', '.join(sorted(known))} (a type of your "
                         "own: register it in your problem module, load_element_file(path), or an entry "
                         f"point in the group {ELEMENT_ENTRY_POINTS!r})") from None
