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

from .errors import InputError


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


def _local_dofs(system, nodes) -> np.ndarray:
    return (nodes[:, :, None] * system.dim + np.arange(system.dim)).reshape(len(nodes), -1).ravel()


def _scatter_local(system, ldofs, f) -> np.ndarray:
    """Sum local element vectors ``f`` ``(n_el, k d)`` into a flat dof vector."""
    from .assembly import _scatter_add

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
        self.sub = bg.group.subset(self.idx)
        self.params = bg.params[self.idx]
        self.ldofs = _local_dofs(system, self.sub.nodes)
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
        self.dt, self.n_steps = dt, n_steps
        self._s = [[] for _ in self.targets]  # s at every step, for the backward sweep (small)
        self.M = [np.zeros(len(t.quantity)) for t in self.targets]  # running max of s
        self.acc = [np.zeros(len(t.quantity)) for t in self.targets]  # sum w (s/M)^T

    def weight(self, n: int) -> float:
        """Time weight of step n: 1 for n >= 1 (``sum``), or the trapezoid rule
        ``dt/2, dt, ..., dt, dt/2`` over n = 0..N (``integral``, second order)."""
        if self.time == "sum":
            return 1.0 if n > 0 else 0.0
        return 0.5 * self.dt if n in (0, self.n_steps) else self.dt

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
        """The weights ``c_{j,n} = df/dfhat_{j,n}`` of every step, fixed by the forward run
        (computed for all steps at once; the sweep only looks them up)."""
        w = np.array([self.weight(n) for n in range(self.n_steps + 1)])
        self._c = []
        for k, t in enumerate(self.targets):
            m = len(t.quantity)
            if self.mode == "average":
                self._c.append(t.alpha * w[:, None] * np.ones(m) / (m * self._total_weight()))
                continue
            q, f = self._q(k), self._f(k)
            S = np.array(self._s[k])  # (n_steps + 1, m)
            with np.errstate(divide="ignore", invalid="ignore"):
                fac = np.where(q > 0, (q / f) ** (self.S - 1.0), 0.0) if f > 0 else np.zeros_like(q)
                ratio = np.where(q > 0, S / np.where(q > 0, q, 1.0), 0.0)
            self._c.append(t.alpha * w[:, None] * fac * ratio ** (self.T - 1.0))
        self._active = [c.any(axis=1) for c in self._c]

    def step_partials(self, n: int, state) -> Partials:
        out = Partials()
        for k, t in enumerate(self.targets):
            if self._active[k][n]:  # skips e.g. the steps before the wave reaches the targets
                out = merge(out, t.quantity.vjp(state, self._c[k][n]))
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

    def result(self):
        return {"peak": self.peak}
