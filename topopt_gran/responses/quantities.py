"""Per-step quantities of the transient and their partial derivatives (MODEL.md sections 4-5).

A *quantity* (:class:`Quantity`) gives ``fhat`` for its target items at a
state and the vector-Jacobian product of a weighting of those items with
respect to the state (u, v, a) and to the design (particle masses and element
parameters): the per-step facts an aggregation over time (``pnorm``) sums and
the backward sweep differentiates. Blocks of steps (compiled explicit runs)
have twins of both, evaluated at every row of the block in one kernel call
(:class:`_Stacked`); the base class falls back to the per-step pair.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from topopt_gran.errors import InputError
from topopt_gran.model.element import ElementGroup
from topopt_gran.responses.kernels import gather_columns, kinetic_rows, share_pairs, share_rows
from topopt_gran.solve.assembly import _scatter_add
from topopt_gran.solve.recording import Recording


@dataclass
class Partials:
    """Partial derivatives of one step's contribution (flat dof vectors; None = zero).

    ``g_params`` is sparse: a list of ``(group index, element indices, values
    (len(idx), n_par))``, since a target touches only a few elements.
    """

    gu: np.ndarray | None = None
    gv: np.ndarray | None = None
    ga: np.ndarray | None = None
    g_mass: np.ndarray | None = None  # (n,)
    g_params: list = field(default_factory=list)


def _add(a, b):
    if b is None:
        return a
    return b if a is None else a + b


def merge(p: Partials, q: Partials) -> Partials:
    return Partials(_add(p.gu, q.gu), _add(p.gv, q.gv), _add(p.ga, q.ga), _add(p.g_mass, q.g_mass),
                    p.g_params + q.g_params)


@dataclass
class BlockPartials:
    """The partials of a block of steps (compiled explicit runs), a row per step.

    ``gu``, ``gv``, ``ga``: lists of ``(dof indices (k,), values (B, k))``;
    the design partials ``g_mass`` and ``g_params`` are summed over the rows
    (they enter the gradient directly, with no recursion).
    """

    gu: list = field(default_factory=list)
    gv: list = field(default_factory=list)
    ga: list = field(default_factory=list)
    g_mass: np.ndarray | None = None
    g_params: list = field(default_factory=list)

    def __iadd__(self, q: "BlockPartials"):
        self.gu += q.gu
        self.gv += q.gv
        self.ga += q.ga
        self.g_mass = _add(self.g_mass, q.g_mass)
        self.g_params += q.g_params
        return self

    def field(self, name: str, rows: int):
        """One field's indices and values concatenated (repeated indices add up)."""
        parts = getattr(self, name)
        if not parts:
            return np.zeros(0, dtype=np.int64), np.zeros((rows, 0))
        return (np.concatenate([i for i, _ in parts]).astype(np.int64),
                np.ascontiguousarray(np.hstack([v for _, v in parts])))

    def row_dense(self, name: str, r: int, ndof: int) -> np.ndarray:
        out = np.zeros(ndof)
        for idx, vals in getattr(self, name):
            np.add.at(out, idx, vals[r])
        return out

    @classmethod
    def from_steps(cls, partials: list, ndof: int) -> "BlockPartials":
        """From per-step ``Partials`` (for quantities without a block VJP): dense rows."""
        out = cls()
        every = np.arange(ndof)
        for name in ("gu", "gv", "ga"):
            rows = [getattr(p, name) for p in partials]
            if any(r is not None for r in rows):
                getattr(out, name).append((every, np.array([np.zeros(ndof) if r is None else r for r in rows])))
        for p in partials:
            out.g_mass = _add(out.g_mass, p.g_mass)
            out.g_params += p.g_params
        return out


# --- the contract --------------------------------------------------------------------
class QuantityKind(str, enum.Enum):
    """What a quantity measures. A ``str`` enum, so that tables keyed by the plain names (e.g.
    the units of ``studies.forward``) look it up as before."""

    ENERGY = "energy"
    FORCE = "force"

    def __str__(self) -> str:
        return self.value


class Quantity:
    """The per-step quantity a response aggregates over time, over its target items.

    A subclass gives ``kind``, ``bind`` (the system it is evaluated on), ``len`` (its number
    of items), ``values`` and ``vjp``; ``values_block`` / ``vjp_block`` are the same at
    every row of a block, here row by row (a quantity with a batched evaluation overrides
    them). ``reference`` is the scale a response divides the values by when none is given.
    """

    kind: QuantityKind

    def bind(self, system) -> "Quantity":
        self.system = system
        return self

    def __len__(self) -> int:
        raise NotImplementedError

    def reference(self, system) -> float:
        """The default scale of the values (1: no scaling)."""
        return 1.0

    def values(self, state) -> np.ndarray:
        """``fhat`` of every item at ``state``: ``(m,)``."""
        raise NotImplementedError

    def vjp(self, state, c: np.ndarray) -> Partials:
        """The partials of ``c . fhat`` at ``state`` (``c``: ``(m,)``)."""
        raise NotImplementedError

    def values_block(self, blk) -> np.ndarray:
        """``values`` at every row of a block: ``(B, m)``."""
        return np.array([self.values(blk.state(r)) for r in range(len(blk))])

    def columns(self) -> np.ndarray | None:
        """The dofs ``values_block`` reads (``Observer.columns``); None: whole states."""
        return None

    def recording(self):
        """``values_block`` as a ``topopt_gran.solve.recording.Recording`` the compiled loop computes
        (after ``bind``); None (the default): it is evaluated from the block."""
        return None

    def vjp_block(self, blk, C) -> BlockPartials:
        """``vjp`` at every row, weights ``C`` ``(B, m)``."""
        return BlockPartials.from_steps([self.vjp(blk.state(r), C[r]) for r in range(len(blk))],
                                        blk.u.shape[1])


class _Stacked:
    """A subgroup of elements evaluated at the B states of a block in one kernel call.

    The B copies of the subgroup's nodes are laid side by side as ``B m``
    particles (``m`` nodes touched), so an element kernel written for one
    displacement field evaluates all B states at once: only the element
    contract is used, so this works for any element type.
    """

    def __init__(self, system, bg, sel):
        self.system, self.etype = system, bg.etype
        self.sub = bg.group.subset(sel)
        self.params = bg.params[sel]
        self.nodes = np.unique(self.sub.nodes)
        self.local = np.searchsorted(self.nodes, self.sub.nodes)
        d = system.dim
        self.dofs = (self.nodes[:, None] * d + np.arange(d)).ravel()
        self._replicas = {}

    def _replica(self, B):
        if B not in self._replicas:
            m, sub = len(self.nodes), self.sub
            nodes = (self.local[None] + m * np.arange(B)[:, None, None]).reshape(-1, sub.nodes.shape[1])
            data = {k: np.tile(v, (B,) + (1,) * (v.ndim - 1)) for k, v in sub.data.items()}
            X = np.tile(self.system.X[self.nodes], (B, 1))
            if len(self._replicas) > 4:  # block sizes seen: the full block, a last one, segments
                self._replicas.clear()
            self._replicas[B] = (ElementGroup(sub.kind, nodes, data), X, np.tile(self.params, (B, 1)))
        return self._replicas[B]

    def _u(self, U, at=None):
        """The subgroup's displacements in ``U``'s rows (``at``: where its dofs are, if not whole rows)."""
        return gather_columns(U, self.dofs if at is None else at).reshape(-1, self.system.dim)

    def energy(self, U, at=None) -> np.ndarray:
        """``(B, n_el)`` element energies at the block's displacements ``U`` ``(B, n d)``, or at
        the columns ``at`` of a block of selected columns."""
        group, X, params = self._replica(len(U))
        return self.etype.energy(self._u(U, at), X, group, params).reshape(len(U), -1)

    def force_magnitude(self, U, at=None) -> np.ndarray:
        group, X, params = self._replica(len(U))
        return self.etype.force_magnitude(self._u(U, at), X, group, params).reshape(len(U), -1)

    def energy_vjp(self, U, W):
        """For weights ``W`` ``(B, n_el)``: ``(sum_e W dphi_e/du`` at ``self.dofs`` ``(B, k)``,
        ``sum_rows W dphi/dp`` ``(n_el, n_par))``."""
        B = len(U)
        group, X, params = self._replica(B)
        gu = np.zeros((B * len(self.nodes), self.system.dim))
        gp = self.etype.energy_vjp(self._u(U), X, group, params, np.ascontiguousarray(W.ravel()), gu)
        return gu.reshape(B, -1), gp.reshape(B, len(self.sub), -1).sum(axis=0)

    def force_magnitude_vjp(self, U, C):
        """The same for the scalar force magnitude, weights ``C`` ``(B, n_el)``."""
        B, d = len(U), self.system.dim
        group, X, params = self._replica(B)
        u = self._u(U)
        w = C.reshape(-1, 1)
        f = w * self.etype.force_magnitude_grad(u, X, group, params)  # (B n_el, k d)
        idx = (group.nodes[:, :, None] * d + np.arange(d)).reshape(len(f), -1)
        gu = np.bincount(idx.ravel(), weights=f.ravel(), minlength=B * len(self.nodes) * d)
        gp = (w * self.etype.force_magnitude_param_grad(u, X, group, params)).reshape(B, len(self.sub), -1)
        return gu.reshape(B, -1), gp.sum(axis=0)


def _local_dofs(system, nodes) -> np.ndarray:
    return (nodes[:, :, None] * system.dim + np.arange(system.dim)).reshape(len(nodes), -1).ravel()


def _scatter_local(system, ldofs, f) -> np.ndarray:
    """Sum local element vectors ``f`` ``(n_el, k d)`` into a flat dof vector."""
    out = np.zeros(system.ndof)
    _scatter_add(out, ldofs, f.ravel())
    if not system.all_free:
        out *= system.free
    return out


# --- the quantities -------------------------------------------------------------------
def _share_matrix(pos: np.ndarray, m: int, share: float):
    """``(m, n_el)`` matrix adding ``share`` of each element's energy to each of its target
    nodes (``pos``: node positions among the ``m`` targets, -1 for others); dense while small."""
    rows, cols = np.nonzero(pos >= 0)
    data = np.full(len(rows), share)
    mat = sp.csr_matrix((data, (pos[rows, cols], rows)), shape=(m, pos.shape[0]))
    return mat.toarray() if m * pos.shape[0] <= 200_000 else mat


class ParticleEnergy(Quantity):
    """Particle total energy ``e_j`` of the particles ``idx`` (MODEL.md section 4).

    Only the elements incident to the targets are evaluated; the values are scaled by the
    input energy unless the response gives a scale.
    """

    kind = QuantityKind.ENERGY

    def __init__(self, idx):
        self.idx = np.asarray(idx, dtype=np.int64)
        if len(self.idx) == 0:
            raise InputError("an energy target needs at least one particle")

    def bind(self, system):
        self.system = system
        pos = np.full(system.n, -1)
        pos[self.idx] = np.arange(len(self.idx))
        self.mass = system.mass[self.idx]
        self.dofs = (self.idx[:, None] * system.dim + np.arange(system.dim)).ravel()
        # per group: the incident elements, and the matrix that shares their
        # energies out to the targets (energy_share per target node)
        self.sub = []  # (group index, element selection, subgroup, share matrix (m, n_sub))
        for gi, bg in enumerate(system.groups):
            sel = np.flatnonzero((pos[bg.group.nodes] >= 0).any(axis=1))
            if len(sel):
                sub = bg.group.subset(sel)
                self.sub.append((gi, sel, sub, _share_matrix(pos[sub.nodes], len(self.idx),
                                                             bg.etype.energy_share)))
        self.stacks = [_Stacked(system, system.groups[gi], sel) for gi, sel, _, _ in self.sub]
        # for the compiled block values: the (element, target) pairs of each stack, and the share
        self.block_shares = [(share_pairs(pos, st.sub.nodes), float(system.groups[gi].etype.energy_share))
                             for (gi, _, _, _), st in zip(self.sub, self.stacks)]
        self.free_dofs = system.free[self.dofs]
        return self

    def __len__(self):
        return len(self.idx)

    def reference(self, system) -> float:
        return system.scene.input_energy()

    def values(self, state) -> np.ndarray:
        s = self.system
        V = state.v[self.dofs].reshape(len(self.idx), s.dim)
        e = 0.5 * self.mass * np.sum(V * V, axis=1)
        U = s.as_points(state.u)
        for gi, sel, sub, share in self.sub:
            bg = s.groups[gi]
            e += share @ bg.etype.energy(U, s.X, sub, bg.params[sel])
        return e

    def vjp(self, state, c: np.ndarray) -> Partials:
        s = self.system
        gv = np.zeros(s.ndof)
        V = state.v[self.dofs].reshape(len(self.idx), s.dim)
        gv[self.dofs] = ((c * self.mass)[:, None] * V).ravel()
        g_mass = np.zeros(s.n)
        g_mass[self.idx] = 0.5 * c * np.sum(V * V, axis=1)
        gu = np.zeros((s.n, s.dim))
        g_params = []
        U = s.as_points(state.u)
        for gi, sel, sub, share in self.sub:
            bg = s.groups[gi]
            w = share.T @ c
            g_params.append((gi, sel, bg.etype.energy_vjp(U, s.X, sub, bg.params[sel], w, gu)))
        gu = gu.ravel()
        if not s.all_free:
            gu *= s.free
        return Partials(gu=gu, gv=gv, g_mass=g_mass, g_params=g_params)

    # The block twins of values/vjp. One state as a block of one row gives the same numbers,
    # but ~2x the per-step cost (the stacking's numpy overhead pays off only over many
    # rows: Newmark gradients were 19 % slower through it), so the per-step pair stays.
    def values_block(self, blk) -> np.ndarray:
        """``values`` at every row of a block: ``(B, m)``; the kinetic energies and the sharing
        out of the element energies compiled (``responses.kernels``: no matrix product)."""
        e = np.empty((len(blk), len(self.idx)))
        kinetic_rows(blk.v, blk.at(self.dofs), self.mass, self.system.dim, e)
        for st, (pairs, share) in zip(self.stacks, self.block_shares):
            share_rows(st.energy(blk.u, blk.at(st.dofs)), pairs, share, e)
        return e

    def recording(self):
        """The kinetic energies and the shared element energies of ``values_block``, with each
        subset's compiled ``energy`` kernel; None if an element type has none."""
        subsets = []
        for st in self.stacks:
            kernels = st.etype.compiled(st.sub, st.params, self.system.X)
            if kernels is None or kernels.energy is None:
                return None
            subsets.append(kernels)
        read = np.unique(np.concatenate([np.asarray(self.idx, dtype=np.int64), *(st.nodes for st in self.stacks)]))
        return Recording(self.dofs, self.mass, tuple(subsets), tuple(p for p, _ in self.block_shares),
                         tuple(share for _, share in self.block_shares), read)

    def columns(self) -> np.ndarray:
        """The targets' velocities and the displacements of their elements' nodes."""
        return np.unique(np.concatenate([self.dofs, *(st.dofs for st in self.stacks)]))

    def vjp_block(self, blk, C) -> BlockPartials:
        """``vjp`` at every row, weights ``C`` ``(B, m)``."""
        s, B, m = self.system, len(blk), len(self.idx)
        V = blk.v[:, self.dofs].reshape(B, m, s.dim)
        gv = ((C * self.mass)[:, :, None] * V).reshape(B, -1) * self.free_dofs
        g_mass = np.zeros(s.n)
        g_mass[self.idx] = 0.5 * np.sum(C[:, :, None] * V * V, axis=(0, 2))
        out = BlockPartials(gv=[(self.dofs, gv)], g_mass=g_mass)
        for (gi, sel, sub, share), st in zip(self.sub, self.stacks):
            W = (share.T @ C.T).T  # (B, n_el): each element's weight
            gu, gp = st.energy_vjp(blk.u, W)
            out.gu.append((st.dofs, gu * s.free[st.dofs]))
            out.g_params.append((gi, sel, gp))
        return out


class ReactionForce(Quantity):
    """Scalar force of the elements ``idx`` of element group ``group`` (e.g. a wall's contacts)."""

    kind = QuantityKind.FORCE

    def __init__(self, group: str, idx):
        self.group_name, self.idx = group, np.asarray(idx, dtype=np.int64)
        if len(self.idx) == 0:
            raise InputError(f"a reaction-force target on {group!r} needs at least one element")

    def bind(self, system):
        self.system = system
        names = [bg.name for bg in system.groups]
        if self.group_name not in names:
            raise InputError(f"reaction-force target: the scene has no element group {self.group_name!r}")
        self.gi = names.index(self.group_name)
        bg = system.groups[self.gi]
        if bg.etype.velocity_dependent:
            raise InputError(f"reaction-force target on {self.group_name!r}: its element type "
                             f"{bg.etype.name!r} depends on velocities, which a force target does not "
                             "differentiate; target the contact group it is in parallel with")
        self.sub = bg.group.subset(self.idx)
        self.params = bg.params[self.idx]
        self.ldofs = _local_dofs(system, self.sub.nodes)
        self.stack = _Stacked(system, bg, self.idx)
        return self

    def __len__(self):
        return len(self.idx)

    def values(self, state) -> np.ndarray:
        s, bg = self.system, self.system.groups[self.gi]
        return bg.etype.force_magnitude(s.as_points(state.u), s.X, self.sub, self.params)

    def vjp(self, state, c: np.ndarray) -> Partials:
        s, bg = self.system, self.system.groups[self.gi]
        U = s.as_points(state.u)
        f = c[:, None] * bg.etype.force_magnitude_grad(U, s.X, self.sub, self.params)
        gp = c[:, None] * bg.etype.force_magnitude_param_grad(U, s.X, self.sub, self.params)
        return Partials(gu=_scatter_local(s, self.ldofs, f), g_params=[(self.gi, self.idx, gp)])

    def values_block(self, blk) -> np.ndarray:
        return self.stack.force_magnitude(blk.u, blk.at(self.stack.dofs))

    def columns(self) -> np.ndarray:
        return self.stack.dofs

    def vjp_block(self, blk, C) -> BlockPartials:
        gu, gp = self.stack.force_magnitude_vjp(blk.u, C)
        st = self.stack
        return BlockPartials(gu=[(st.dofs, gu * self.system.free[st.dofs])], g_params=[(self.gi, self.idx, gp)])
