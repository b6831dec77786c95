"""Response functions of the transient: nested p-norm objectives (MODEL.md section 5).

    f(x) = sum_k alpha_k [ sum_{j in target k} ( sum_n w_n fhat_{j,n}^T )^{S/T} ]^{1/S}

with ``w_n = 1`` over steps ``n = 1..N`` (``time="sum"``, the reference
definition; its value depends on dt) or the trapezoid weights ``dt/2, dt, ...,
dt, dt/2`` over ``n = 0..N`` (``time="integral"``: a second-order time
integral, comparable across time steps and solvers). ``mode="average"`` is ``S = T = 1`` divided by
the number of terms (targets x steps, or targets x t_end for the integral).

A *quantity* gives ``fhat`` for its target items at a state and the
vector-Jacobian product of a weighting of those items with respect to the
state (u, v, a) and to the design (particle masses and element parameters).
The response accumulates ``fhat`` during the forward run (no history) and
hands the backward sweep the per-step partials.

Values are scaled by ``ref`` (default: the input energy, or the peak Hertz
force scale for forces) and accumulated with the running maximum factored
out, so exponents up to 32 neither under- nor overflow.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from topopt_gran.errors import InputError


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
            from topopt_gran.model.element import ElementGroup

            m, sub = len(self.nodes), self.sub
            nodes = (self.local[None] + m * np.arange(B)[:, None, None]).reshape(-1, sub.nodes.shape[1])
            data = {k: np.tile(v, (B,) + (1,) * (v.ndim - 1)) for k, v in sub.data.items()}
            X = np.tile(self.system.X[self.nodes], (B, 1))
            if len(self._replicas) > 4:  # block sizes seen: the full block, a last one, segments
                self._replicas.clear()
            self._replicas[B] = (ElementGroup(sub.kind, nodes, data), X, np.tile(self.params, (B, 1)))
        return self._replicas[B]

    def _u(self, U):
        return np.ascontiguousarray(U[:, self.dofs]).reshape(-1, self.system.dim)

    def energy(self, U) -> np.ndarray:
        """``(B, n_el)`` element energies at the block's displacements ``U`` ``(B, n d)``."""
        group, X, params = self._replica(len(U))
        return self.etype.energy(self._u(U), X, group, params).reshape(len(U), -1)

    def force_magnitude(self, U) -> np.ndarray:
        group, X, params = self._replica(len(U))
        return self.etype.force_magnitude(self._u(U), X, group, params).reshape(len(U), -1)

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
    from topopt_gran.solve.assembly import _scatter_add

    out = np.zeros(system.ndof)
    _scatter_add(out, ldofs, f.ravel())
    if not system.all_free:
        out *= system.free
    return out


# --- quantities ------------------------------------------------------------------
def _share_matrix(pos: np.ndarray, m: int, share: float):
    """``(m, n_el)`` matrix adding ``share`` of each element's energy to each of its target
    nodes (``pos``: node positions among the ``m`` targets, -1 for others); dense while small."""
    rows, cols = np.nonzero(pos >= 0)
    data = np.full(len(rows), share)
    mat = sp.csr_matrix((data, (pos[rows, cols], rows)), shape=(m, pos.shape[0]))
    return mat.toarray() if m * pos.shape[0] <= 200_000 else mat


class ParticleEnergy:
    """Particle total energy ``e_j`` of the particles ``idx`` (MODEL.md section 4).

    Only the elements incident to the targets are evaluated.
    """

    kind = "energy"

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
        self.free_dofs = system.free[self.dofs]
        return self

    def __len__(self):
        return len(self.idx)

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
        """``values`` at every row of a block: ``(B, m)``."""
        V = blk.v[:, self.dofs].reshape(len(blk), len(self.idx), self.system.dim)
        e = 0.5 * self.mass * np.sum(V * V, axis=2)
        for (gi, sel, sub, share), st in zip(self.sub, self.stacks):
            e += (share @ st.energy(blk.u).T).T
        return e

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


class ReactionForce:
    """Scalar force of the elements ``idx`` of element group ``group`` (e.g. a wall's contacts)."""

    kind = "force"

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
        return self.stack.force_magnitude(blk.u)

    def vjp_block(self, blk, C) -> BlockPartials:
        gu, gp = self.stack.force_magnitude_vjp(blk.u, C)
        st = self.stack
        return BlockPartials(gu=[(st.dofs, gu * self.system.free[st.dofs])], g_params=[(self.gi, self.idx, gp)])


# --- the nested p-norm -----------------------------------------------------------------
@dataclass
class Target:
    quantity: object  # ParticleEnergy | ReactionForce
    alpha: float = 1.0  # +1 minimise, -1 maximise
    name: str = ""


@dataclass
class NestedPNorm:
    targets: list
    S: float = 8.0
    T: float = 8.0
    mode: str = "pnorm"  # or "average"
    time: str = "sum"  # or "integral"
    ref: float | None = None
    _acc: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        if self.mode not in ("pnorm", "average"):
            raise InputError(f"objective mode {self.mode!r}: use 'pnorm' or 'average'")
        if self.time not in ("sum", "integral"):
            raise InputError(f"objective time measure {self.time!r}: use 'sum' or 'integral'")
        if not self.targets:
            raise InputError("an objective needs at least one target")
        if self.mode == "pnorm" and not (self.S >= 1 and self.T >= 1):
            raise InputError(f"p-norm exponents S={self.S}, T={self.T} must be >= 1")

    # forward --------------------------------------------------------------------
    def start(self, system, n_steps: int, dt: float):
        for t in self.targets:
            t.quantity.bind(system)
        if self.ref is None:
            self.ref = system.scene.input_energy() if self.targets[0].quantity.kind == "energy" else 1.0
        self.dt, self.n_steps, self._ndof = dt, n_steps, system.ndof
        self._s = [[] for _ in self.targets]  # s at every step, for the backward sweep (small)
        self.M = [np.zeros(len(t.quantity)) for t in self.targets]  # running max of s
        self.acc = [np.zeros(len(t.quantity)) for t in self.targets]  # sum w (s/M)^T

    def weight(self, n: int) -> float:
        """Time weight of step n: 1 for n >= 1 (``sum``), or the trapezoid rule
        ``dt/2, dt, ..., dt, dt/2`` over n = 0..N (``integral``, second order)."""
        if self.time == "sum":
            return 1.0 if n > 0 else 0.0
        return 0.5 * self.dt if n in (0, self.n_steps) else self.dt

    def weights(self, n0: int, n1: int) -> np.ndarray:
        """``weight(n)`` for n = n0 .. n1 - 1."""
        n = np.arange(n0, n1)
        if self.time == "sum":
            return (n > 0).astype(float)
        return np.where((n == 0) | (n == self.n_steps), 0.5 * self.dt, self.dt)

    def record_block(self, blk):
        """``record`` for every row of a block at once (same sums, in another order)."""
        w = self.weights(blk.n0, blk.n0 + len(blk))
        on = w > 0
        for k, t in enumerate(self.targets):
            q = t.quantity
            S = (q.values_block(blk) if hasattr(q, "values_block")
                 else np.array([q.values(blk.state(r)) for r in range(len(blk))])) / self.ref
            self._s[k].append(S)
            if self.mode == "average":
                self.acc[k] += w @ S
                continue
            if not on.any():
                continue
            Sa, wa = S[on], w[on]
            M_old = self.M[k]
            M_new = np.maximum(M_old, Sa.max(axis=0))
            safe = np.where(M_new > 0, M_new, 1.0)
            self.acc[k] = self.acc[k] * (M_old / safe) ** self.T + wa @ (Sa / safe) ** self.T
            self.M[k] = M_new

    def record(self, n: int, state):
        w = self.weight(n)
        for k, t in enumerate(self.targets):
            s = t.quantity.values(state) / self.ref
            self._s[k].append(s)
            if w == 0.0:
                continue
            if self.mode == "average":
                self.acc[k] += w * s
                continue
            M_old = self.M[k]
            M_new = np.maximum(M_old, s)
            safe = np.where(M_new > 0, M_new, 1.0)
            self.acc[k] = self.acc[k] * (M_old / safe) ** self.T + w * (s / safe) ** self.T
            self.M[k] = M_new

    def result(self):
        return {"objective": self.value(), "parts": self.parts()}

    def _q(self, k):
        """Per-item time norm ``q_j = (sum_n w s^T)^{1/T}``."""
        return self.M[k] * self.acc[k] ** (1.0 / self.T)

    def _f(self, k):
        if self.mode == "average":
            return float(self.acc[k].sum() / (len(self.acc[k]) * self._total_weight()))
        q = self._q(k)
        qm = q.max()
        return 0.0 if qm == 0 else float(qm * np.sum((q / qm) ** self.S) ** (1.0 / self.S))

    def _total_weight(self) -> float:
        """Number of steps (``sum``) or t_end (``integral``): the average's denominator."""
        return self.n_steps * (1.0 if self.time == "sum" else self.dt)

    def parts(self) -> dict:
        return {t.name or f"target{k}": self._f(k) * self.ref for k, t in enumerate(self.targets)}

    def value(self) -> float:
        return float(sum(t.alpha * self._f(k) for k, t in enumerate(self.targets)) * self.ref)

    # backward --------------------------------------------------------------------
    def prepare_adjoint(self):
        """Fix what the weights ``c_{j,n} = df/dfhat_{j,n}`` need from the forward run:
        ``c_{j,n} = alpha w_n fac_j (s_{j,n} / q_j)^(T-1)``. The rows themselves are made
        per block when the sweep asks (``weights_c``: on the compiled sweep's prefetch
        thread), or all at once for a step-by-step sweep."""
        self._w = self.weights(0, self.n_steps + 1)[:, None]
        self._S, self._fac, self._qsafe = [], [], []
        for k, t in enumerate(self.targets):
            self._S.append(np.vstack(self._s[k]))  # (n_steps + 1, m): single steps and blocks
            if self.mode == "average":
                self._fac.append(np.ones(len(t.quantity)) / (len(t.quantity) * self._total_weight()))
                self._qsafe.append(None)
                continue
            q, f = self._q(k), self._f(k)
            with np.errstate(divide="ignore", invalid="ignore"):
                self._fac.append(np.where(q > 0, (q / f) ** (self.S - 1.0), 0.0) if f > 0 else np.zeros_like(q))
            self._qsafe.append(np.where(q > 0, q, 1.0))
        self._c = None  # all rows, made on the first step_partials

    def weights_c(self, k: int, n0: int, n1: int) -> np.ndarray:
        """``c_{j,n}`` of target k for steps n0 .. n1 - 1, ``(n1 - n0, m)``."""
        aw = self.targets[k].alpha * self._w[n0:n1]
        if self.mode == "average":
            return aw * self._fac[k]
        # where q_j = 0, fac_j = 0 (and q is replaced by 1): those items get c = 0
        return aw * self._fac[k] * (self._S[k][n0:n1] / self._qsafe[k]) ** (self.T - 1.0)

    def step_partials(self, n: int, state) -> Partials:
        if self._c is None:
            self._c = [self.weights_c(k, 0, self.n_steps + 1) for k in range(len(self.targets))]
            self._active = [c.any(axis=1) for c in self._c]
        out = Partials()
        for k, t in enumerate(self.targets):
            if self._active[k][n]:  # skips e.g. the steps before the wave reaches the targets
                out = merge(out, t.quantity.vjp(state, self._c[k][n]))
        return out

    def block_partials(self, blk) -> BlockPartials:
        """``step_partials`` of every row of a block (the compiled adjoint's input)."""
        out = BlockPartials()
        n0, n1 = blk.n0, blk.n0 + len(blk)
        for k, t in enumerate(self.targets):
            C = self.weights_c(k, n0, n1)
            if not C.any():  # e.g. the steps before the wave reaches the targets
                continue
            q = t.quantity
            if hasattr(q, "vjp_block"):
                out += q.vjp_block(blk, C)
            else:
                out += BlockPartials.from_steps([q.vjp(blk.state(r), C[r]) for r in range(len(blk))],
                                                self._ndof)
        return out


class PeakValue:
    """Plain peak (max over time and items) of a quantity; for reporting, not differentiated."""

    def __init__(self, quantity):
        self.quantity = quantity

    def start(self, system, n_steps, dt):
        self.quantity.bind(system)
        self.peak = 0.0

    def record(self, n, state):
        self.peak = max(self.peak, float(self.quantity.values(state).max()))

    def record_block(self, blk):
        q = self.quantity
        if not hasattr(q, "values_block"):
            for r in range(len(blk)):
                self.record(blk.n0 + r, blk.state(r))
            return
        self.peak = max(self.peak, float(q.values_block(blk).max()))

    def result(self):
        return {"peak": self.peak}


class PeakTrace(PeakValue):
    """The curve behind a plain peak: the maximum over the items of a quantity, per window of
    ``every`` steps (each point the largest value inside its window, stamped with the window's
    last time, so no peak falls between samples). ``max(result()["max"]) == result()["peak"]``."""

    def __init__(self, quantity, every: int = 1):
        super().__init__(quantity)
        self.every = max(1, int(every))

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.t, self.max, self._window, self._t_last = [], [], -np.inf, 0.0

    def _add(self, n0: int, times, item_max) -> None:
        """Maxima of steps ``n0, n0 + 1, ...``; a window closes at each multiple of ``every``."""
        for k, (t, v) in enumerate(zip(np.atleast_1d(times), np.atleast_1d(item_max))):
            self._window, self._t_last = max(self._window, float(v)), float(t)
            if (n0 + k) % self.every == 0:
                self.t.append(self._t_last)
                self.max.append(self._window)
                self._window = -np.inf
        self.peak = max(self.peak, float(np.max(item_max)))

    def record(self, n, state):
        self._add(n, state.t, self.quantity.values(state).max())

    def record_block(self, blk):
        if not hasattr(self.quantity, "values_block"):
            for r in range(len(blk)):
                self.record(blk.n0 + r, blk.state(r))
            return
        self._add(blk.n0, blk.t, self.quantity.values_block(blk).max(axis=1))

    def result(self):
        t, m = list(self.t), list(self.max)
        if self._window > -np.inf:  # the last, unfinished window
            t.append(self._t_last)
            m.append(self._window)
        return {"peak": self.peak, "t": np.array(t), "max": np.array(m)}
