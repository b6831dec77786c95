"""Ipopt through cyipopt: interior point, limited-memory (L-BFGS) Hessian.

Constraints map one to one: a constraint ``lower <= g(x) <= upper`` becomes
Ipopt's ``cl <= g(x) <= cu`` (infinite bounds become +-1e20, which Ipopt
reads as "none"; ``lower == upper`` is an equality).  The Jacobian is passed
dense.  History, progress and state are written from Ipopt's ``intermediate``
callback, once per Ipopt iteration; iteration 0 is the starting point.

The current iterate is not given to ``intermediate`` by Ipopt < 3.14, so it is
taken as the last point at which a derivative (objective gradient or
constraint Jacobian) was asked: Ipopt evaluates derivatives only at accepted
iterates, and the constraint Jacobian also during the restoration phase.

Resume is exact: Ipopt's internal state (L-BFGS memory, multipliers, barrier
parameter) cannot be saved, so a resumed run starts Ipopt again from ``x0``
and answers its calls from the record of the saved run until the saved
iterate is reached (:mod:`topopt_gran.optim.replay`); it then equals the
uninterrupted run bit for bit.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from dataclasses import dataclass
from typing import Any, Mapping

import cyipopt
import numpy as np

from topopt_gran.checks import Param
from topopt_gran.errors import InputError
from topopt_gran.optim.base import EvaluationFailed, Optimizer, Outcome, RunContext
from topopt_gran.optim.options import Option

#: Ipopt treats bounds at or beyond +-1e19 as absent.
_IPOPT_INF = 1e20

_STATUS = {0: "converged", 1: "converged (acceptable level)", -1: "max_iter"}


def _finite_or_inf(values: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(values, dtype=float), -_IPOPT_INF, _IPOPT_INF)


class _Probe:
    """A one-variable problem on which raw options are tried before a run."""

    def objective(self, x):
        return float(x[0] ** 2)

    def gradient(self, x):
        return 2.0 * x


@contextlib.contextmanager
def _captured_stdout(sink: list):
    """Ipopt explains a rejected option on the C-level stdout: collect that text into ``sink``."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            sink.append(tmp.read().decode(errors="replace"))


def _gist(text: str) -> str:
    """Ipopt's explanation of a rejected option, on one line."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("###")]
    return " ".join(lines)[:400] or "Ipopt gave no reason"


def check_raw_options(options: Mapping[str, Any]) -> None:
    """Give every option to a one-variable Ipopt problem: a bad name, type or value is an
    InputError with Ipopt's own explanation now, before any evaluation of the real problem."""
    nlp = cyipopt.Problem(n=1, m=0, problem_obj=_Probe(), lb=[0.0], ub=[1.0])
    for key, value in options.items():
        if not isinstance(key, str) or isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise InputError(f"ipopt option ipopt_options[{key!r}]={value!r}: an Ipopt option takes a str, int or "
                             "float (for yes/no options the strings 'yes' and 'no')")
        said: list = []
        try:
            with _captured_stdout(said):
                nlp.add_option(key, value)
        except TypeError:
            raise InputError(f"Ipopt rejected option {key} = {value!r}: {_gist(said[0] if said else '')}; "
                             "check its name and type (a Real option needs a float, e.g. 0.0)") from None


class _Callbacks:
    """The object cyipopt calls; every evaluation goes through the run context."""

    def __init__(self, ctx: RunContext, n: int, backtrack: bool):
        self.ctx = ctx
        self.n = n
        self.backtrack = backtrack
        self.x_iterate = ctx.x_start

    def _value(self, fn, x):
        """Evaluate a value; on failure let Ipopt cut the step if asked to backtrack."""
        try:
            return fn(x)
        except EvaluationFailed:
            if not self.backtrack:
                raise
            # failed_design.json is already written; Ipopt now cuts the step.
            raise cyipopt.CyIpoptEvaluationError() from None

    def objective(self, x):
        return self._value(self.ctx.f, x)

    def constraints(self, x):
        return self._value(self.ctx.cons, x)

    def gradient(self, x):
        self.x_iterate = np.array(x, dtype=float)
        return self.ctx.grad(x)

    def jacobian(self, x):
        self.x_iterate = np.array(x, dtype=float)
        return self.ctx.jac(x).ravel()

    def intermediate(self, alg_mod, iter_count, obj_value, inf_pr, inf_du, mu, d_norm,
                     regularization_size, alpha_du, alpha_pr, ls_trials):
        """Record one Ipopt iteration; stop Ipopt (return False) after an interrupt it caught."""
        if self.ctx.interrupted is not None:
            return False
        x = self.x_iterate
        status = "restoration" if alg_mod == 1 else "ok"
        # In restoration Ipopt may not have evaluated f at x; use its value then.
        objective = self.ctx.f(x) if status == "ok" else float(obj_value)
        self.ctx.record(iter_count, x, objective, self.ctx.violation(x), status)
        return True


class IpoptOptimizer(Optimizer):
    """Interior-point NLP solver Ipopt (cyipopt), limited-memory Hessian."""

    name = "ipopt"
    default_max_iter = 100
    replays_on_resume = True  # L-BFGS memory, multipliers and barrier live inside Ipopt (.replay)

    @dataclass(frozen=True)
    class Options:
        """Ipopt settings.

        tol: Ipopt ``tol`` (overall NLP error). constr_viol_tol: Ipopt
        ``constr_viol_tol``. lbfgs_memory: ``limited_memory_max_history``.
        on_failure: "stop" ends the run at a failed evaluation; "backtrack"
        lets Ipopt cut the step when the objective or a constraint fails at a
        trial point (gradient failures always stop). verbose: Ipopt's own
        output (print_level 5) instead of silence. ipopt_options: any further
        raw Ipopt options, e.g. ``{"mu_strategy": "adaptive"}``.
        """

        tol: float = 1e-8
        constr_viol_tol: float = 1e-8
        lbfgs_memory: int = 6
        on_failure: str = "stop"
        verbose: bool = False
        ipopt_options: Mapping[str, Any] | None = None

    option_specs = {
        "tol": Option(float, Param("Ipopt's overall NLP tolerance", "", 0.0, 1.0, low_open=True)),
        "constr_viol_tol": Option(float, Param("Ipopt's constraint violation tolerance", "", 0.0, 1.0,
                                               low_open=True)),
        "lbfgs_memory": Option(int, Param("L-BFGS pairs kept (limited_memory_max_history)", "", 1, 1000)),
        "on_failure": Option(str, Param("at a failed evaluation: stop the run, or let Ipopt cut the step",
                                        choices=("stop", "backtrack"))),
        "verbose": Option(bool, Param("Ipopt's own output")),
        "ipopt_options": Option(dict, Param("raw Ipopt options, each checked by Ipopt itself"), optional=True),
    }

    def __init__(self, **options: Any):
        super().__init__(**options)
        check_raw_options(self._ipopt_options(1))  # names, types and values, before any evaluation

    def _ipopt_options(self, max_iter: int) -> dict:
        opts = self.options
        base = {"hessian_approximation": "limited-memory",
                "limited_memory_max_history": int(opts.lbfgs_memory),
                "tol": float(opts.tol), "constr_viol_tol": float(opts.constr_viol_tol),
                "max_iter": int(max_iter),
                "print_level": 5 if opts.verbose else 0,
                "sb": "no" if opts.verbose else "yes",  # sb=yes: no banner
                # Ipopt relaxes bounds by 1e-8 (relative) by default, so an iterate can
                # land at 1 + 1e-8, outside the design's [x_min, 1]; keep it inside.
                "bound_relax_factor": 0.0}
        return {**base, **dict(opts.ipopt_options or {})}

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        callbacks = _Callbacks(ctx, problem.n, self.options.on_failure == "backtrack")
        nlp = cyipopt.Problem(
            n=problem.n, m=len(ctx.constraints), problem_obj=callbacks,
            lb=_finite_or_inf(ctx.lower), ub=_finite_or_inf(ctx.upper),
            cl=_finite_or_inf(ctx.c_lower), cu=_finite_or_inf(ctx.c_upper))
        for key, value in self._ipopt_options(max_iter - ctx.iteration).items():
            try:
                nlp.add_option(key, value)
            except TypeError as exc:
                raise InputError(f"Ipopt rejected option {key} = {value!r} ({exc}); check its "
                                 "name and type (a Real option needs a float, e.g. 0.0)") from exc
        x, info = nlp.solve(ctx.x_start)
        message = info["status_msg"]
        message = message.decode() if isinstance(message, bytes) else str(message)
        status = _STATUS.get(info["status"], f"stopped: {message}")
        return Outcome(np.asarray(x, dtype=float), float(info["obj_val"]), status, message)
