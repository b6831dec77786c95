"""Generic finite-element assembly: lumped mass, internal force, tangent.

The assembly loops over element groups and calls their kernels; it knows no
physics. The tangent's sparsity pattern (CSC, all dofs, diagonal included so
that ``M + c K`` shares it) and the scatter map from element entries to the
CSC data array are computed once per system, on first use.

Dofs are numbered ``particle * d + component``; vectors are flat ``(n d,)``.
Constrained dofs (``scene.free == False``) get zero force, and their rows and
columns of ``K`` are dropped, so ``M + c K`` stays SPD and they never move.

Velocity-dependent element types (dashpots, dampers) add ``D(u, v)`` to the
force when a velocity is given, their ``C = dD/dv`` to the tangent
(``tangent_data(..., v, c_v)``: ``c K + c_v C``) and their transposed terms
to the adjoint's products (:meth:`System.adjoint_products_v`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit

from topopt_gran.model.element import PROPS, ElementGroup, ElementType, get_element_type
from topopt_gran.model.scene import ParticleProps, Scene
from topopt_gran.solve.compiled import compile_system, potential_rows_loop


@dataclass
class BoundGroup:
    """An element group bound to its type and its current parameters."""

    name: str
    etype: ElementType
    group: ElementGroup
    params: np.ndarray  # (n_el, n_par)

    def local_dofs(self, dim: int) -> np.ndarray:
        nodes = self.group.nodes
        return (nodes[:, :, None] * dim + np.arange(dim)).reshape(len(nodes), -1)


@njit(cache=True)
def _scatter_add(data, index, values):
    for k in range(index.shape[0]):
        data[index[k]] += values[k]


class TangentPattern:
    """CSC pattern of ``K`` over all dofs, plus the element-entry scatter map."""

    def __init__(self, groups: list[BoundGroup], ndof: int, free: np.ndarray, dim: int):
        rows, cols = [np.arange(ndof)], [np.arange(ndof)]
        self.offsets = []  # start of each group's entries in the flat entry list
        start = ndof
        for bg in groups:
            ld = bg.local_dofs(dim)
            nd = ld.shape[1]
            rows.append(np.repeat(ld, nd, axis=1).ravel())
            cols.append(np.tile(ld, (1, nd)).ravel())
            self.offsets.append(start)
            start += ld.shape[0] * nd * nd
        r, c = np.concatenate(rows), np.concatenate(cols)
        keep = free[r] & free[c]
        key = c.astype(np.int64) * ndof + r
        ukey, inv = np.unique(key[keep], return_inverse=True)
        self.nnz = len(ukey)
        self.indices = (ukey % ndof).astype(np.int32)
        counts = np.bincount(ukey // ndof, minlength=ndof)
        self.indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        # entries of constrained rows/columns go to a trash slot at index nnz
        index = np.full(len(key), self.nnz, dtype=np.int64)
        index[keep] = inv
        self.diag = index[:ndof].copy()
        self.group_index = [index[o:o + len(bg.group) * bg.local_dofs(dim).shape[1] ** 2]
                            for o, bg in zip(self.offsets, groups)]
        self.ndof = ndof

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((data[: self.nnz], self.indices, self.indptr), shape=(self.ndof, self.ndof))


class System:
    """A scene with particle properties, ready to evaluate."""

    def __init__(self, scene: Scene, props: ParticleProps | None = None):
        self.scene = scene
        self.props = props if props is not None else scene.props
        self.n, self.dim = scene.X.shape
        self.ndof = self.n * self.dim
        self.X = scene.X
        self.mass = self.props.mass
        self.M = np.repeat(self.mass, self.dim)
        self.free = scene.free.ravel().copy()
        self.all_free = bool(self.free.all())
        self.groups = []
        for name, g in scene.elements.items():
            if len(g) == 0:
                continue
            et = get_element_type(g.kind)
            self.groups.append(BoundGroup(name, et, g, et.parameters(g, self.props)))
        self._pattern = None
        self._energy_cache = None
        self._compiled = False  # not built yet (None: some element type has no kernels)
        #: some element depends on velocities: the residual is ``M a + S(u) + D(u, v)``
        self.velocity_dependent = any(bg.etype.velocity_dependent for bg in self.groups)
        #: every element's tangent (and damping matrix) is symmetric: Cholesky applies
        self.symmetric = all(bg.etype.symmetric_tangent for bg in self.groups)

    # --- helpers -----------------------------------------------------------
    def as_points(self, x: np.ndarray) -> np.ndarray:
        return x.reshape(self.n, self.dim)

    def group(self, name: str) -> BoundGroup:
        for bg in self.groups:
            if bg.name == name:
                return bg
        raise KeyError(name)

    @property
    def pattern(self) -> TangentPattern:
        if self._pattern is None:
            self._pattern = TangentPattern(self.groups, self.ndof, self.free, self.dim)
        return self._pattern

    @property
    def compiled(self):
        """The groups' numba kernels fused (``topopt_gran.solve.compiled.CompiledSystem``),
        or None if some element type has none; built on first use."""
        if self._compiled is False:
            self._compiled = compile_system(self)
        return self._compiled

    def _built(self):
        """The fused compiled kernels if a run has built them already, else None: the global
        quantities below then take one compiled call for the groups' several (the same arithmetic
        in the same order, so the same values: only an open wall contact's parameter term is a
        zero of the other sign, as the group path takes it from another kernel), and a new process
        loads one compiled function for
        them, not each group's (docs/architecture.md, "Cold start"). Never built here: a run that
        steps in Python does not compile them for this."""
        return self._compiled or None

    # --- global quantities ---------------------------------------------------
    def internal_force(self, u: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
        """``S(u)``, plus ``D(u, v)`` of the velocity-dependent elements if ``v`` is given; flat,
        zero on constrained dofs."""
        out = np.zeros((self.n, self.dim))
        U = self.as_points(u)
        cs = self._built()
        if cs is not None:
            pe = cs.add_force(U, out)
        else:
            pe = 0.0
            for bg in self.groups:
                pe += bg.etype.add_force(U, self.X, bg.group, bg.params, out)
        # the potential energy comes with the force; keep it for the same array
        self._energy_cache = (u, pe)
        if v is not None and self.velocity_dependent:
            V = self.as_points(v)
            for bg in self.groups:
                if bg.etype.velocity_dependent:
                    bg.etype.add_damping_force(U, V, self.X, bg.group, bg.params, out)
        f = out.ravel()
        if not self.all_free:
            f *= self.free
        return f

    def damping_power(self, u: np.ndarray, v: np.ndarray) -> float:
        """Power ``v . D(u, v)`` (W) the velocity-dependent elements take out of the motion."""
        if not self.velocity_dependent:
            return 0.0
        out = np.zeros((self.n, self.dim))
        U, V = self.as_points(u), self.as_points(v * self.free if not self.all_free else v)
        return float(sum(bg.etype.add_damping_force(U, V, self.X, bg.group, bg.params, out)
                         for bg in self.groups if bg.etype.velocity_dependent))

    def tangent_data(self, u: np.ndarray, c: float = 1.0, diag: np.ndarray | None = None,
                     v: np.ndarray | None = None, c_v: float = 0.0) -> np.ndarray:
        """CSC data of ``c K(u, v) + c_v C(u, v) + diag(diag)`` on the fixed pattern (plus a trash
        slot); ``K`` includes ``dD/du`` and ``C = dD/dv`` of the velocity-dependent elements when ``v``
        is given."""
        pat = self.pattern
        data = np.zeros(pat.nnz + 1)
        U = self.as_points(u)
        V = None if v is None or not self.velocity_dependent else self.as_points(v)
        for bg, idx in zip(self.groups, pat.group_index):
            Ke = bg.etype.local_stiffness(U, self.X, bg.group, bg.params)
            if V is not None and bg.etype.velocity_dependent:
                Ke = Ke + bg.etype.damping_stiffness(U, V, self.X, bg.group, bg.params)
                if c_v != 0.0:
                    _scatter_add(data, idx, c_v * bg.etype.local_damping(U, V, self.X, bg.group, bg.params).ravel())
            _scatter_add(data, idx, c * Ke.ravel())
        if diag is not None:
            data[pat.diag] += diag
        return data

    def tangent(self, u: np.ndarray) -> sp.csc_matrix:
        return self.pattern.matrix(self.tangent_data(u))

    def element_energies(self, u: np.ndarray) -> list[np.ndarray]:
        U = self.as_points(u)
        return [bg.etype.energy(U, self.X, bg.group, bg.params) for bg in self.groups]

    def potential_energy(self, u: np.ndarray) -> float:
        """Total potential energy; free if ``internal_force`` was last called with
        this very array (the integrators never modify a state in place)."""
        cached = self._energy_cache
        if cached is not None and cached[0] is u:
            return cached[1]
        cs = self._built()
        if cs is not None:  # the force pass's energy, as the cached one and the compiled loops'
            return float(cs.add_force(self.as_points(u), np.zeros((self.n, self.dim))))
        return float(sum(e.sum() for e in self.element_energies(u)))

    def potential_energies(self, U: np.ndarray) -> np.ndarray:
        """Total potential energy of each row of ``U`` (``(B, ndof)``), by the fused compiled force
        where every element type has one (the value a compiled loop keeps), else row by row."""
        cs = self.compiled
        if cs is None:
            return np.array([self.potential_energy(u) for u in U], dtype=float)
        PE = np.empty(U.shape[0])
        potential_rows_loop(cs)(np.ascontiguousarray(U, dtype=float), cs.datas, np.zeros((self.n, self.dim)), PE)
        return PE

    def kinetic_energy(self, v: np.ndarray) -> float:
        return float(0.5 * np.dot(self.M, v * v))

    def total_energy(self, u: np.ndarray, v: np.ndarray) -> float:
        return self.kinetic_energy(v) + self.potential_energy(u)

    def particle_energy(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Particle total energy ``e_j`` (MODEL.md section 4), ``(n,)``."""
        e = 0.5 * self.mass * np.sum(self.as_points(v) ** 2, axis=1)
        for bg, en in zip(self.groups, self.element_energies(u)):
            share = bg.etype.energy_share * en
            for a in range(bg.group.nodes.shape[1]):
                e += np.bincount(bg.group.nodes[:, a], weights=share, minlength=self.n)
        return e

    def contact_forces(self, u: np.ndarray, v: np.ndarray | None = None) -> list[np.ndarray]:
        """Scalar force of every element, per group (in ``self.groups`` order); with ``v``, a
        velocity-dependent element's includes its damping part."""
        U = self.as_points(u)
        out = []
        for bg in self.groups:
            f = bg.etype.force_magnitude(U, self.X, bg.group, bg.params)
            if v is not None and bg.etype.velocity_dependent:
                f = f + bg.etype.damping_force_magnitude(U, self.as_points(v), self.X, bg.group, bg.params)
            out.append(f)
        return out

    # --- products and sensitivities for the adjoint -------------------------------
    def stiffness_product(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``K(u) w``, flat, zero on constrained dofs."""
        out = np.zeros((self.n, self.dim))
        U, W = self.as_points(u), self.as_points(w * self.free if not self.all_free else w)
        for bg in self.groups:
            bg.etype.stiffness_product(U, self.X, bg.group, bg.params, W, out)
        f = out.ravel()
        if not self.all_free:
            f *= self.free
        return f

    def adjoint_products(self, u: np.ndarray, lam: np.ndarray):
        """``(K(u) lam, [lam . dS/dp_e per group])``: both products of a backward step, fused."""
        out = np.zeros((self.n, self.dim))
        U = self.as_points(u)
        L = self.as_points(lam * self.free if not self.all_free else lam)
        cs = self._built()
        if cs is not None and cs.adjoint is not None:  # the compiled sweep's kernel: g -= lam . dS/dp
            minus = tuple(np.zeros_like(bg.params) for bg in self.groups)
            cs.add_adjoint(U, L, out, minus)
            g = [-x for x in minus]
        else:
            g = [bg.etype.adjoint_products(U, self.X, bg.group, bg.params, L, out) for bg in self.groups]
        f = out.ravel()
        if not self.all_free:
            f *= self.free
        return f, g

    def adjoint_products_v(self, u: np.ndarray, v: np.ndarray, lam: np.ndarray):
        """``(K^T lam, C^T lam, [lam . dS/dp_e per group])`` with the velocity-dependent elements'
        terms (``K`` includes ``dD/du``, ``C = dD/dv``); the backward step of a damped run."""
        Klam, g = self.adjoint_products(u, lam)
        if not self.velocity_dependent:
            return Klam, None, g
        out_u, out_v = np.zeros((self.n, self.dim)), np.zeros((self.n, self.dim))
        U, V = self.as_points(u), self.as_points(v)
        L = self.as_points(lam * self.free if not self.all_free else lam)
        for k, bg in enumerate(self.groups):
            if bg.etype.velocity_dependent:
                g[k] = g[k] + bg.etype.damping_adjoint_products(U, V, self.X, bg.group, bg.params, L, out_u, out_v)
        fu, fv = out_u.ravel(), out_v.ravel()
        if not self.all_free:
            fu, fv = fu * self.free, fv * self.free
        return Klam + fu, fv, g

    def props_gradient(self, g_mass: np.ndarray, g_params: list[np.ndarray]) -> dict[str, np.ndarray]:
        """Chain ``d/d mass`` and ``d/d param`` to the particle properties E, nu, rho, R."""
        p = self.props
        g = {prop: np.zeros(self.n) for prop in PROPS}
        g.update(p.mass_vjp(g_mass))  # the body model's dm/dprop
        for bg, gp in zip(self.groups, g_params):
            dpp = bg.etype.param_prop_grad(bg.group, p)  # prop -> (n_el, n_par, k)
            for prop, d in dpp.items():
                contrib = np.einsum("kp,kpa->ka", gp, d)
                for a in range(bg.group.nodes.shape[1]):
                    g[prop] += np.bincount(bg.group.nodes[:, a], weights=contrib[:, a], minlength=self.n)
        return g
