"""Response functions of the transient: nested p-norm objectives (MODEL.md section 5).

    f(x) = sum_k alpha_k [ sum_{j in target k} ( sum_n w_n fhat_{j,n}^T )^{S/T} ]^{1/S}

with ``w_n = 1`` over steps ``n = 1..N`` (``time="sum"``, the reference
definition; its value depends on dt) or the trapezoid weights ``dt/2, dt, ...,
dt, dt/2`` over ``n = 0..N`` (``time="integral"``: a second-order time
integral, comparable across time steps and solvers). ``mode="average"`` is ``S = T = 1`` divided by
the number of terms (targets x steps, or targets x t_end for the integral).

The ``fhat`` are the values of per-step quantities (``responses.quantities``).
A response is an observer: it accumulates ``fhat`` during the forward run (no
history) and hands the backward sweep the per-step partials (:class:`Response`).
Plain peaks of a quantity (:class:`PeakValue`, :class:`PeakTrace`) are observers
for reporting, not differentiated.

Values are scaled by ``ref`` (default: the first target quantity's
``reference``, the input energy for energies, 1 for forces) and accumulated
with the running maximum factored out, so exponents up to 32 neither under-
nor overflow.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from topopt_gran.errors import InputError, TopoptGranError
from topopt_gran.responses.kernels import (average_accumulate, pnorm_accumulate, pnorm_accumulate_blocks,
                                          power_exponent)
from topopt_gran.responses.quantities import (BlockPartials, ParticleEnergy, Partials, Quantity,  # noqa: F401
                                              ReactionForce, merge)
from topopt_gran.solve.observers import Observer

# ParticleEnergy and ReactionForce live in responses.quantities; imported here too for the
# callers of ``topopt_gran.responses.pnorm`` (problem modules, benchmarks) that name them so.


class Aggregate(enum.Enum):
    """How the items and steps are combined (``NestedPNorm(mode=...)``)."""

    PNORM = "pnorm"  # the nested p-norm
    AVERAGE = "average"  # S = T = 1, divided by the number of terms


class TimeMeasure(enum.Enum):
    """The weights of the steps (``NestedPNorm(time=...)``)."""

    SUM = "sum"  # 1 for every step after the first (the reference definition)
    INTEGRAL = "integral"  # the trapezoid rule: a time integral, comparable across dt


def _parse(kind: type[enum.Enum], value, message: str):
    """``value`` (a member or its string) as a member of ``kind``, else InputError(message)."""
    try:
        return kind(value)
    except ValueError:
        raise InputError(message) from None


class Response(Observer):
    """An observer whose value the transient adjoint differentiates.

    Forward: ``start / record / record_block / result`` (``Observer``). Backward:
    ``prepare_adjoint()`` once, then ``step_partials(n, state)`` for the steps of a
    step-by-step sweep, or ``block_partials(block)`` for the blocks of a compiled one
    (here from the step partials, row by row).
    """

    def prepare_adjoint(self) -> None:
        raise NotImplementedError

    def forward_only(self) -> None:
        """The run ahead has no adjoint sweep: keep nothing for one (a forward-only run keeps no
        history). Here nothing is kept anyway."""

    def step_partials(self, n: int, state) -> Partials:
        raise NotImplementedError

    def block_partials(self, blk) -> BlockPartials:
        return BlockPartials.from_steps([self.step_partials(blk.n0 + r, blk.state(r)) for r in range(len(blk))],
                                        blk.u.shape[1])


# --- the nested p-norm -----------------------------------------------------------------
@dataclass
class Target:
    quantity: Quantity  # ParticleEnergy | ReactionForce | ...
    alpha: float = 1.0  # +1 minimise, -1 maximise
    name: str = ""


@dataclass
class NestedPNorm(Response):
    """The nested p-norm of the module docstring; ``mode`` and ``time`` take an
    :class:`Aggregate` / :class:`TimeMeasure` or its string."""

    targets: list
    S: float = 8.0
    T: float = 8.0
    mode: Aggregate = Aggregate.PNORM
    time: TimeMeasure = TimeMeasure.SUM
    ref: float | None = None

    def __post_init__(self):
        self.mode = _parse(Aggregate, self.mode, f"objective mode {self.mode!r}: use 'pnorm' or 'average'")
        self.time = _parse(TimeMeasure, self.time,
                           f"objective time measure {self.time!r}: use 'sum' or 'integral'")
        if not self.targets:
            raise InputError("an objective needs at least one target")
        if self.mode is Aggregate.PNORM and not (self.S >= 1 and self.T >= 1):
            raise InputError(f"p-norm exponents S={self.S}, T={self.T} must be >= 1")

    #: whether every step's values are kept for ``prepare_adjoint`` (``forward_only`` clears it)
    _keep_steps = True

    def forward_only(self) -> None:
        """Keep no per-step values in the runs ahead (their memory, 8 bytes per item and step, and
        its first touch: a few % of a 20 x 20 `dispersion` run, ``benchmarks/recording_cost.py``'s
        fwd only column); ``prepare_adjoint`` then refuses."""
        self._keep_steps = False

    @property
    def _average(self) -> bool:
        return self.mode is Aggregate.AVERAGE

    # forward --------------------------------------------------------------------
    def start(self, system, n_steps: int, dt: float):
        for t in self.targets:
            t.quantity.bind(system)
        if self.ref is None:
            self.ref = self.targets[0].quantity.reference(system)
        self.dt, self.n_steps = dt, n_steps
        # s at every step n = 0 .. n_steps, for the backward sweep (no rows if forward_only), written
        # in place: one array per target rather than a new one per record, which cost a 20 x 20
        # `dispersion` run 2-3 % (``benchmarks/recording_cost.py``, docs/solvers.md), and
        # ``prepare_adjoint`` a copy of them all
        rows = n_steps + 1 if self._keep_steps else 0
        try:
            self._s = [np.empty((rows, len(t.quantity))) for t in self.targets]
        except MemoryError:
            raise TopoptGranError(f"this response cannot keep the {rows} steps' values of its "
                                  f"{sum(len(t.quantity) for t in self.targets)} items for an adjoint sweep: "
                                  "shorten t_end, or call forward_only() on it if no gradient follows") from None
        self._rows_kept = 0
        self.M = [np.zeros(len(t.quantity)) for t in self.targets]  # running max of s
        self.acc = [np.zeros(len(t.quantity)) for t in self.targets]  # sum w (s/M)^T

    def weight(self, n: int) -> float:
        """Time weight of step n: 1 for n >= 1 (``sum``), or the trapezoid rule
        ``dt/2, dt, ..., dt, dt/2`` over n = 0..N (``integral``, second order)."""
        if self.time is TimeMeasure.SUM:
            return 1.0 if n > 0 else 0.0
        return 0.5 * self.dt if n in (0, self.n_steps) else self.dt

    def weights(self, n0: int, n1: int) -> np.ndarray:
        """``weight(n)`` for n = n0 .. n1 - 1."""
        n = np.arange(n0, n1)
        if self.time is TimeMeasure.SUM:
            return (n > 0).astype(float)
        return np.where((n == 0) | (n == self.n_steps), 0.5 * self.dt, self.dt)

    def kept_steps(self, k: int) -> np.ndarray:
        """The scaled values ``s`` of target k kept so far for an adjoint sweep, one row per step from
        step 0 (no rows after ``forward_only``)."""
        return self._s[k][:self._rows_kept]

    def record(self, n: int, state):
        w = self.weight(n)
        for k, t in enumerate(self.targets):
            s = t.quantity.values(state) / self.ref
            if self._keep_steps:
                self._s[k][n] = s
            if w != 0.0:
                self._accumulate(k, s, w)
        self._rows_kept += 1

    def record_block(self, blk):
        """``record`` for every row of a block at once (same sums, in another order), the sums
        compiled (``responses.kernels``)."""
        self.record_values(blk.n0, blk.t, [t.quantity.values_block(blk) for t in self.targets])

    def recordings(self):
        recs = [t.quantity.recording() for t in self.targets]
        return None if any(r is None for r in recs) else recs

    def record_values(self, n0, t, values, block=None):
        w = self.weights(n0, n0 + len(t))
        for k, V in enumerate(values):
            S = np.divide(V, self.ref, out=self._s[k][n0:n0 + len(t)] if self._keep_steps else None)
            if self._average:  # row by row: the same sums whatever the blocks
                average_accumulate(S, w, self.acc[k])
            elif block is None or block >= len(t):
                pnorm_accumulate(S, w, power_exponent(self.T), self.M[k], self.acc[k])
            else:  # the running maximum is factored out per block: keep to the blocks
                pnorm_accumulate_blocks(S, w, power_exponent(self.T), self.M[k], self.acc[k], block)
        self._rows_kept += len(t)

    def columns(self):
        """The dofs the targets' quantities read, or None if one of them needs whole states."""
        cols = [t.quantity.columns() for t in self.targets]
        return None if any(c is None for c in cols) else np.unique(np.concatenate(cols))

    def _accumulate(self, k: int, s: np.ndarray, w: float) -> None:
        """Add to target k's sums one step ``s`` ``(m,)`` of weight ``w``: ``w s`` (average), or
        ``w (s/M)^T`` with the running maximum ``M`` factored out (p-norm). The step-by-step
        twin of ``responses.kernels``' block sums."""
        if self._average:
            self.acc[k] += w * s
            return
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
        if self._average:
            return float(self.acc[k].sum() / (len(self.acc[k]) * self._total_weight()))
        q = self._q(k)
        qm = q.max()
        return 0.0 if qm == 0 else float(qm * np.sum((q / qm) ** self.S) ** (1.0 / self.S))

    def _total_weight(self) -> float:
        """Number of steps (``sum``) or t_end (``integral``): the average's denominator."""
        return self.n_steps * (1.0 if self.time is TimeMeasure.SUM else self.dt)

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
        if not self._keep_steps:
            raise TopoptGranError("this response was told its runs are forward only (forward_only()) and kept no "
                                  "per-step values for an adjoint sweep: differentiate a fresh response "
                                  "(transient_gradient or ForwardWithHistory)")
        if self._rows_kept != self.n_steps + 1:
            raise TopoptGranError(f"this response recorded {self._rows_kept} of the run's {self.n_steps + 1} states "
                                  "(steps 0 .. n_steps); its adjoint needs every one: differentiate a run "
                                  "that went to its end")
        self._w = self.weights(0, self.n_steps + 1)[:, None]
        self._S, self._fac, self._qsafe = self._s, [], []  # (n_steps + 1, m) each
        for k, t in enumerate(self.targets):
            if self._average:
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
        if self._average:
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
            if C.any():  # not e.g. the steps before the wave reaches the targets
                out += t.quantity.vjp_block(blk, C)
        return out


# --- plain peaks (reporting) -------------------------------------------------------------
class PeakValue(Observer):
    """Plain peak (max over time and items) of a quantity; for reporting, not differentiated."""

    def __init__(self, quantity: Quantity):
        self.quantity = quantity

    def start(self, system, n_steps, dt):
        self.quantity.bind(system)
        self.peak = 0.0

    def record(self, n, state):
        self.peak = max(self.peak, float(self.quantity.values(state).max()))

    def record_block(self, blk):
        self.record_values(blk.n0, blk.t, [self.quantity.values_block(blk)])

    def recordings(self):
        rec = self.quantity.recording()
        return None if rec is None else [rec]

    def record_values(self, n0, t, values, block=None):
        self.peak = max(self.peak, float(values[0].max()))

    def result(self):
        return {"peak": self.peak}


class PeakTrace(PeakValue):
    """The curve behind a plain peak: the maximum over the items of a quantity, per window of
    ``every`` steps (each point the largest value inside its window, stamped with the window's
    last time, so no peak falls between samples). ``max(result()["max"]) == result()["peak"]``."""

    def __init__(self, quantity: Quantity, every: int = 1):
        super().__init__(quantity)
        self.every = max(1, int(every))

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.t, self.max, self._window, self._t_last = [], [], -np.inf, 0.0

    def _add(self, n0: int, times, item_max) -> None:
        """Maxima of steps ``n0, n0 + 1, ...``; a window closes at each multiple of ``every``.
        With numpy over the block (a Python loop over its rows cost more than the steps did)."""
        times, item_max = np.atleast_1d(times), np.atleast_1d(item_max).astype(float)
        closes = np.flatnonzero((n0 + np.arange(len(item_max))) % self.every == 0)
        rest = item_max
        if len(closes):  # the windows ending in this block: [start, close] each
            maxima = np.maximum.reduceat(item_max[:closes[-1] + 1], np.concatenate([[0], closes[:-1] + 1]))
            maxima[0] = max(maxima[0], self._window)
            self.t.extend(times[closes].tolist())
            self.max.extend(maxima.tolist())
            self._window, rest = -np.inf, item_max[closes[-1] + 1:]
        if len(rest):
            self._window = max(self._window, float(rest.max()))
        self._t_last = float(times[-1])
        self.peak = max(self.peak, float(np.max(item_max)))

    def record(self, n, state):
        self._add(n, state.t, self.quantity.values(state).max())

    def record_values(self, n0, t, values, block=None):
        self._add(n0, t, values[0].max(axis=1))

    def result(self):
        t, m = list(self.t), list(self.max)
        if self._window > -np.inf:  # the last, unfinished window
            t.append(self._t_last)
            m.append(self._window)
        return {"peak": self.peak, "t": np.array(t), "max": np.array(m)}
