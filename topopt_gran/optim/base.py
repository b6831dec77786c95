"""The optimiser interface: what an optimiser sees of a problem, and the run loop.

An optimiser sees only :class:`OptimizationProblem` (``f``, ``grad``, the
constraints with their Jacobians, bounds and ``x0``); it never sees scenes,
transients or adjoints.  :class:`Optimizer` is the template every adapter
fills in: :meth:`Optimizer.run` validates the problem, prepares the run
directory, restores a saved state, calls the adapter's :meth:`Optimizer._solve`
and turns what happened (convergence, budget, failed evaluation, Ctrl-C) into
an :class:`OptimResult`.  Adapters talk to the problem only through a
:class:`RunContext`, which counts, caches, records history, shows progress and
saves the state after every iteration.

Re-exports the problem-side names (:mod:`.problem`) and the run context
(:mod:`.context`) so adapters import from one place.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.io.lock import RunLock
from topopt_gran.measures import GREY_TOL, greyness
from topopt_gran.optim import state as st
from topopt_gran.optim.context import EvaluationFailed, RunContext
from topopt_gran.optim.options import check_options
from topopt_gran.optim.problem import (FEAS_TOL, ConstraintLike, CountingProblem, FunctionConstraint,
                      OptimizationProblem, default_fingerprint, max_violation,
                      validate_problem, violations)

__all__ = ["FEAS_TOL", "GREY_TOL", "ConstraintLike", "CountingProblem", "EvaluationFailed", "FunctionConstraint",
           "OptimResult", "OptimizationProblem", "Optimizer", "Outcome",
           "RunContext", "default_fingerprint", "greyness", "max_violation",
           "validate_problem", "violations"]


# ---------------------------------------------------------------- result
@dataclass
class OptimResult:
    """Outcome of :meth:`Optimizer.run`.

    ``x`` is the optimiser's answer (the last good design after a failure);
    ``x_best`` the best recorded design (feasible first, then lowest
    objective).  Counts are those used by this run, including resumed parts.
    """

    optimizer: str
    x: np.ndarray
    objective: float
    constraint_violation: float
    greyness: float
    n_forward: int
    n_adjoint: int
    wall_time_s: float
    n_iter: int
    status: str
    message: str = ""
    x_best: np.ndarray | None = None
    objective_best: float | None = None
    history: list[dict] = field(default_factory=list)
    #: optimiser-specific facts of the run (e.g. the GA's distinct designs and duplicates)
    info: dict = field(default_factory=dict)
    seed: int | None = None  # the seed the run used (a resumed run: the saved one); None if it takes none

    @property
    def success(self) -> bool:
        """True unless the run failed (budget exhaustion counts as success)."""
        return not self.status.startswith("failed")


# ---------------------------------------------------------------- optimiser
@dataclass(frozen=True)
class Outcome:
    """What an adapter's ``_solve`` returns: its answer and why it stopped."""

    x: np.ndarray
    objective: float
    status: str
    message: str = ""
    info: dict = field(default_factory=dict)


class Optimizer:
    """Base of every optimiser adapter.

    Subclasses set ``name``, ``default_max_iter``, an ``Options`` dataclass
    (constructor keywords, validated) and implement :meth:`_solve`.  Options
    listed in ``resume_free_options`` may change between a run and its resume;
    any other change is refused (it would not continue the same run).
    """

    name: ClassVar[str] = "base"
    default_max_iter: ClassVar[int] = 100
    #: True if the algorithm uses ``grad f`` as the derivative of the ``f`` it minimises (a
    #: gradient method); False if it judges designs by ``f`` alone (it may still rank moves
    #: with sensitivities, as the discrete search does)
    needs_gradient: ClassVar[bool] = True
    resume_free_options: ClassVar[tuple[str, ...]] = ("verbose",)
    #: type and range of every option (``topopt_gran.optim.options``), checked in ``__init__``
    option_specs: ClassVar[dict] = {}
    #: resume by replaying the saved run's problem calls to a fresh solver (``.replay``): for
    #: algorithms whose internal state cannot be saved (Ipopt, NLopt); exact
    replays_on_resume: ClassVar[bool] = False
    #: the algorithm draws random numbers (``seed`` has an effect)
    uses_seed: ClassVar[bool] = False
    #: the algorithm evaluates batches of designs (``f_many``), which batch evaluators run in parallel
    evaluates_batches: ClassVar[bool] = False

    @dataclass(frozen=True)
    class Options:
        """No options."""

    def __init__(self, **options: Any):
        known = [f.name for f in dataclasses.fields(self.Options)]
        unknown = sorted(set(options) - set(known))
        if unknown:
            raise InputError(f"optimiser {self.name!r} has no option(s) {', '.join(unknown)}; "
                             f"known options: {', '.join(known) or '(none)'}")
        self.options = self.Options(**options)
        check_options(self.name, self.options, self.option_specs)

    def resume_options(self) -> dict:
        """Options that must match between a run and its resume."""
        opts = dataclasses.asdict(self.options)
        return {k: v for k, v in opts.items() if k not in self.resume_free_options}

    # -- hooks -----------------------------------------------------------------
    def check_problem(self, problem: Any) -> None:
        """Refuse problems this algorithm cannot take (override; default accepts)."""

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed: int | None) -> Outcome:
        """Run the algorithm until ``max_iter`` total iterations; record via ``ctx``."""
        raise NotImplementedError

    # -- template --------------------------------------------------------------
    def run(self, problem: Any, max_iter: int | None = None, out_dir: str | Path | None = None,
            resume: bool = False, progress: bool = True, seed: int | None = None, *,
            fingerprint: str | None = None, callback: Callable[[dict], None] | None = None,
            overwrite: bool = False) -> OptimResult:
        """Optimise ``problem`` and return an :class:`OptimResult`.

        ``max_iter`` is the total iteration budget of the run, resumed parts
        included (default ``default_max_iter``).  With ``out_dir`` the state is
        saved after every iteration; ``resume=True`` continues the run saved
        there.  ``fingerprint`` overrides ``problem.fingerprint``.
        ``callback(row)`` is called after each iteration's state is on disk.
        A failed evaluation ends the run cleanly (status ``failed: ...``); a
        KeyboardInterrupt is re-raised after the state has been written.
        """
        max_iter = self.check_max_iter(max_iter)
        seed = self.check_seed(seed)
        validate_problem(problem)
        self.check_problem(problem)
        fp = fingerprint or getattr(problem, "fingerprint", None) or default_fingerprint(problem)
        with self._run_dir(out_dir, resume, overwrite, fp, problem, seed) as (out, saved):
            ctx = RunContext(optimizer=self, problem=problem, fingerprint=fp, out_dir=out,
                             max_iter=max_iter, progress=progress, callback=callback, saved=saved)
            try:
                if saved is not None and self._saved_run_is_done(saved, max_iter):
                    return self._result(ctx, self._outcome_from_saved(ctx, saved))
                ctx.begin_solve()
                outcome = self._solve_safely(problem, ctx, max_iter, seed)
                if ctx.interrupted is not None:
                    raise ctx.interrupted  # the solver caught it in a callback and returned
            except KeyboardInterrupt:
                # The last iteration is already on disk; only mark the state as interrupted.
                ctx.save("interrupted", at_last_iteration=True)
                raise
            finally:
                ctx.close()
            ctx.save(outcome.status)
            return self._result(ctx, outcome)

    def check_max_iter(self, max_iter: int | None) -> int:
        """The total iteration budget: ``default_max_iter`` or a non-negative int (else InputError)."""
        max_iter = self.default_max_iter if max_iter is None else max_iter
        max_iter = int(max_iter) if isinstance(max_iter, np.integer) else max_iter
        return check_arg("max_iter", max_iter, int,
                         Param("total iteration budget, resumed parts included (--max-iter)", "", 0, None))

    @staticmethod
    def check_seed(seed):
        if seed is None:
            return None
        seed = int(seed) if isinstance(seed, np.integer) else seed
        return check_arg("seed", seed, int, Param("random seed (--seed)", "", 0, None))

    @contextlib.contextmanager
    def _run_dir(self, out_dir, resume: bool, overwrite: bool, fp: str, problem, seed):
        """``(out, saved)``: the run directory, locked for this run (``topopt_gran.io.lock``), and the
        saved state to continue (None for a new run); everything checked before any evaluation."""
        if out_dir is None:
            if resume:
                raise InputError("resume=True needs the run directory; pass out_dir (--out DIR)")
            yield None, None
            return
        out = st.writable_dir(out_dir)
        with RunLock(out):
            st.remove_stale_temporaries(out)  # left by a writer killed mid-write; the lock is ours now
            st.check_presence(out, resume, overwrite)
            if not resume:
                for name in (st.FAILED_FILE, st.EVALUATIONS_FILE):  # from an overwritten run
                    (out / name).unlink(missing_ok=True)
                yield out, None
                return
            saved = st.load_state(out)
            path = out / st.STATE_FILE
            st.check_resumable(saved, self.name, fp, self.resume_options(), path,
                               getattr(problem, "fingerprint_info", None))
            st.check_design_length(saved, int(problem.n), path)
            saved_seed = saved["optimizer_state"].get("seed")
            if seed is not None and saved_seed is not None and seed != saved_seed:
                raise InputError(f"--seed {seed}: the run saved in {out} used seed {saved_seed}, and a resumed run "
                                 f"keeps it; drop --seed (or give --seed {saved_seed})")
            yield out, saved

    @staticmethod
    def _saved_run_is_done(saved: dict, max_iter: int) -> bool:
        return int(saved["iteration"]) >= max_iter or saved["status"] == "converged"

    def _outcome_from_saved(self, ctx: RunContext, saved: dict) -> Outcome:
        x, f, info = self.saved_answer(ctx)
        return Outcome(x, f, saved["status"], "nothing left to do: the saved run already used its budget or "
                       "converged", info)

    def saved_answer(self, ctx: RunContext) -> tuple[np.ndarray, float, dict]:
        """The answer of a finished saved run: ``(x, f, info)`` (override where it is not the last
        recorded iterate, or to restore ``info`` from ``ctx.optimizer_state``)."""
        last = ctx.history[-1] if ctx.history else {"objective": np.nan}
        return ctx.x_current, float(last["objective"]), {}

    def _solve_safely(self, problem, ctx: RunContext, max_iter: int, seed) -> Outcome:
        """Run ``_solve``; a failed evaluation ends the run with the last good design."""
        try:
            return self._solve(problem, ctx, max_iter, seed)
        except EvaluationFailed as exc:
            last = ctx.history[-1]["objective"] if ctx.history else np.nan
            return Outcome(ctx.x_current, float(last), f"failed: {exc}",
                           f"evaluation failed after iteration {exc.record['last_completed_iteration']}; "
                           "design saved to failed_design.json; x is the last good design")

    def _result(self, ctx: RunContext, outcome: Outcome) -> OptimResult:
        x = np.asarray(outcome.x, dtype=float)
        try:
            viol = ctx.violation(x)
        except EvaluationFailed:
            viol = np.nan
        return OptimResult(
            optimizer=self.name, x=x, objective=float(outcome.objective),
            constraint_violation=viol, greyness=greyness(x, ctx.lower, ctx.upper),
            n_forward=ctx.counters.forward, n_adjoint=ctx.counters.adjoint,
            wall_time_s=ctx.wall_time_s, n_iter=ctx.iteration, status=outcome.status,
            message=outcome.message, x_best=ctx.x_best, objective_best=ctx.f_best,
            history=list(ctx.history), info=dict(outcome.info),
            seed=ctx.optimizer_state.get("seed") if self.uses_seed else None)
