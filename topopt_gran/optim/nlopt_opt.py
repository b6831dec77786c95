"""NLopt gradient algorithms: MMA, CCSAQ and SLSQP.

Constraint mapping (NLopt wants ``c(x) <= 0``): a constraint
``lower <= g(x) <= upper`` becomes ``(g(x) - upper) / s <= 0`` if ``upper`` is
finite and ``(lower - g(x)) / s <= 0`` if ``lower`` is finite (a two-sided
constraint gives two rows).  ``s`` is the constraint's reference magnitude,
the largest of its finite bounds and ``|g(x0)|`` when that exceeds 100, else
1: an SRV bound of ~3e5 with site gradients up to 1e6 would otherwise dwarf
an O(1) objective, and MMA's first step jumps to a trivial design; rows of
order 1 to 100 are what MMA is made for (Svanberg's scaling guideline) and
stay as they are.  ``constraint_tol`` applies to the scaled rows.
An equality (``lower == upper``) becomes ``(g(x) - lower) / s = 0`` for SLSQP.
MMA and CCSAQ do not take equalities: by default a problem with one is
refused with an InputError (a two-inequality band was tried and stalls
MMA/CCSAQ at wrong points); option ``equalities="upper"`` states each
equality as ``g <= bound`` (for the volume equality of ``n_max`` intruders:
"at most ``n_max``", which its SRV companion still pushes to 0/1), and
``"lower"`` as ``g >= bound``.

One iteration = one objective evaluation (NLopt's ``maxeval``); history is
recorded at every evaluation, including CCSA inner iterations and line-search
points.  Resume is exact: the algorithm starts again from ``x0`` and its calls
are answered from the record of the saved run until the saved point is
reached (:mod:`topopt_gran.optim.replay`), so the MMA asymptotes and the
SLSQP quasi-Newton matrix are rebuilt exactly as they were.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import nlopt
import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.checks import Param
from topopt_gran.optim.base import EvaluationFailed, Optimizer, Outcome, RunContext
from topopt_gran.optim.options import Option

_STATUS = {nlopt.SUCCESS: "converged", nlopt.STOPVAL_REACHED: "converged (stopval)",
           nlopt.FTOL_REACHED: "converged (ftol)", nlopt.XTOL_REACHED: "converged (xtol)",
           nlopt.MAXEVAL_REACHED: "max_iter", nlopt.MAXTIME_REACHED: "max_time"}


@dataclass(frozen=True)
class _Rows:
    """Constraint rows as NLopt sees them: ``sign * (g[index] - bound)``, ``sign`` = +-1 over the
    constraint's reference magnitude."""

    index: np.ndarray
    sign: np.ndarray
    bound: np.ndarray

    def values(self, g: np.ndarray) -> np.ndarray:
        return self.sign * (g[self.index] - self.bound)

    def jacobian(self, jac: np.ndarray) -> np.ndarray:
        return self.sign[:, None] * jac[self.index]


#: Constraint magnitudes up to this are left unscaled (Svanberg's guideline for MMA: constraint
#: values of order 1 to 100; dividing these changes MMA's conservative steps for no gain).
UNSCALED_UP_TO = 100.0


def reference_magnitudes(c_lower: np.ndarray, c_upper: np.ndarray, g0: np.ndarray) -> np.ndarray:
    """Per constraint: the largest of its finite bounds and ``|g(x0)|`` where that exceeds
    :data:`UNSCALED_UP_TO`, else 1."""
    mags = [np.abs(g0)] + [np.where(np.isfinite(b), np.abs(b), 0.0) for b in (c_lower, c_upper)]
    ref = np.max(mags, axis=0)
    return np.where(ref > UNSCALED_UP_TO, ref, 1.0)


def _constraint_rows(c_lower: np.ndarray, c_upper: np.ndarray, scale: np.ndarray,
                     equalities: str = "keep") -> tuple[_Rows, _Rows]:
    """Split the constraints into NLopt inequality rows and equality rows, each divided by its
    reference magnitude ``scale``; ``equalities="upper"|"lower"`` turns each equality into that
    one-sided inequality."""
    ineq, eq = [], []
    for i, (lo, hi, s) in enumerate(zip(c_lower, c_upper, scale)):
        if lo == hi and equalities == "keep":
            eq.append((i, 1.0 / s, lo))
            continue
        if np.isfinite(hi) and not (lo == hi and equalities == "lower"):
            ineq.append((i, 1.0 / s, hi))
        if np.isfinite(lo) and not (lo == hi and equalities == "upper"):
            ineq.append((i, -1.0 / s, lo))

    def pack(rows):
        idx, sign, bound = (np.array(v) for v in zip(*rows)) if rows else ([], [], [])
        return _Rows(np.asarray(idx, dtype=int), np.asarray(sign, float), np.asarray(bound, float))

    return pack(ineq), pack(eq)


class _NloptOptimizer(Optimizer):
    """Common adapter; subclasses name the NLopt algorithm."""

    algorithm: ClassVar[int]
    supports_equality: ClassVar[bool] = False
    default_max_iter = 200
    replays_on_resume = True  # the MMA asymptotes / SLSQP quasi-Newton matrix live inside NLopt (.replay)

    @dataclass(frozen=True)
    class Options:
        """NLopt stopping and feasibility tolerances.

        xtol_rel, ftol_rel: NLopt relative tolerances on x and f.
        constraint_tol: NLopt tolerance of every constraint row (rows are scaled by the
        constraint's reference magnitude, so it is relative).
        equalities: "keep" (SLSQP: native; MMA/CCSAQ: refused), "upper" (state each
        equality as g <= bound) or "lower" (g >= bound).
        """

        xtol_rel: float = 1e-8
        ftol_rel: float = 1e-12
        constraint_tol: float = 1e-8
        equalities: str = "keep"

    option_specs = {
        "xtol_rel": Option(float, Param("NLopt relative tolerance on x (0: off)", "", 0.0, 1.0)),
        "ftol_rel": Option(float, Param("NLopt relative tolerance on f (0: off)", "", 0.0, 1.0)),
        "constraint_tol": Option(float, Param("NLopt tolerance of every constraint row", "", 0.0, 1e6)),
        "equalities": Option(str, Param("how equalities reach NLopt: keep (SLSQP), upper (g <= bound), "
                                        "lower (g >= bound)", choices=("keep", "upper", "lower"))),
    }

    def check_problem(self, problem: Any) -> None:
        if self.supports_equality or self.options.equalities != "keep":
            return
        for con in problem.constraints:
            if float(con.lower) == float(con.upper):
                raise InputError(
                    f"optimiser {self.name!r} does not take equality constraints, but "
                    f"constraint {getattr(con, 'name', '?')!r} is an equality "
                    f"(= {float(con.lower)}); use --optimizer slsqp or ipopt, or state it as an "
                    "inequality with --option equalities=upper (g <= bound) or equalities=lower")

    def _build(self, problem: Any, ctx: RunContext, budget: int, cb: "_Callbacks") -> "nlopt.opt":
        opt = nlopt.opt(self.algorithm, problem.n)
        opt.set_lower_bounds(ctx.lower)
        opt.set_upper_bounds(ctx.upper)
        opt.set_min_objective(cb.objective)
        # from the start point, so that a replayed resume builds the same rows
        scale = reference_magnitudes(ctx.c_lower, ctx.c_upper, ctx.cons(ctx.x_start)) if ctx.constraints \
            else np.ones(0)
        ineq, eq = _constraint_rows(ctx.c_lower, ctx.c_upper, scale, self.options.equalities)
        tol = self.options.constraint_tol
        if ineq.index.size:
            opt.add_inequality_mconstraint(cb.rows(ineq), [tol] * ineq.index.size)
        if eq.index.size:
            opt.add_equality_mconstraint(cb.rows(eq), [tol] * eq.index.size)
        opt.set_xtol_rel(self.options.xtol_rel)
        opt.set_ftol_rel(self.options.ftol_rel)
        opt.set_maxeval(budget)
        return opt

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        cb = _Callbacks(ctx, max_iter)
        opt = self._build(problem, ctx, max_iter - ctx.iteration, cb)
        try:
            x = opt.optimize(ctx.x_start)
        except nlopt.ForcedStop:
            if cb.failure is not None:
                raise cb.failure from None  # base class: clean stop, last good design
            return Outcome(ctx.x_current, cb.last_f, "max_iter", "forced stop at the budget")
        except nlopt.RoundoffLimited:
            return Outcome(ctx.x_best, ctx.f_best, "stopped: roundoff limited",
                           "NLopt stopped: roundoff errors limited progress; x is the best design")
        result = opt.last_optimize_result()
        status = _STATUS.get(result, f"stopped: nlopt result {result}")
        return Outcome(np.asarray(x, float), float(opt.last_optimum_value()), status,
                       f"nlopt result {result}")


class _Callbacks:
    """Objective and constraint functions in NLopt's in-place form."""

    def __init__(self, ctx: RunContext, max_iter: int):
        self.ctx = ctx
        self.max_iter = max_iter
        self.failure: EvaluationFailed | None = None
        self.last_f = np.nan

    def objective(self, x: np.ndarray, grad: np.ndarray) -> float:
        """f(x), gradient written into ``grad``; one history row per call."""
        if self.ctx.iteration >= self.max_iter:
            raise nlopt.ForcedStop("iteration budget used")
        try:
            f = self.ctx.f(x)
            if grad.size:
                grad[:] = self.ctx.grad(x)
            violation = self.ctx.violation(x)
        except EvaluationFailed as exc:
            self.failure = exc
            raise nlopt.ForcedStop(str(exc)) from None
        self.last_f = f
        self.ctx.record(self.ctx.iteration + 1, x, f, violation)
        return f

    def rows(self, rows: _Rows):
        """An NLopt mconstraint ``(result, x, grad)`` for the given rows."""

        def mconstraint(result: np.ndarray, x: np.ndarray, grad: np.ndarray) -> None:
            try:
                result[:] = rows.values(self.ctx.cons(x))
                if grad.size:
                    grad[:] = rows.jacobian(self.ctx.jac(x))
            except EvaluationFailed as exc:
                self.failure = exc
                raise nlopt.ForcedStop(str(exc)) from None

        return mconstraint


class MMA(_NloptOptimizer):
    """Method of moving asymptotes (Svanberg 2002, CCSA form), NLopt LD_MMA."""

    name = "mma"
    algorithm = nlopt.LD_MMA


class CCSAQ(_NloptOptimizer):
    """CCSA with quadratic approximations, NLopt LD_CCSAQ."""

    name = "ccsaq"
    algorithm = nlopt.LD_CCSAQ


class SLSQP(_NloptOptimizer):
    """Sequential least-squares quadratic programming (Kraft 1988), NLopt LD_SLSQP."""

    name = "slsqp"
    algorithm = nlopt.LD_SLSQP
    supports_equality = True
