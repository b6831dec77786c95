"""Run context: the one door through which an adapter evaluates and records.

Evaluations are cached for the last few ``x``, failures are saved to
``failed_design.json`` and raised as :class:`EvaluationFailed`, analyses are
counted, and every recorded iteration is written to the run directory
atomically before the next one starts. For optimisers that resume by replay
(``Optimizer.replays_on_resume``) every problem call is also appended to
``evaluations.jsonl`` and, on resume, answered from it (:mod:`.replay`).

An interrupt (Ctrl-C, SIGTERM) inside a problem call is remembered and
raised again at every later call, so a solver that catches exceptions in its
callbacks (cyipopt) cannot go on with a half-finished evaluation; the run
re-raises it when the solver returns.
"""

from __future__ import annotations

import time
import traceback
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np
from tqdm.auto import tqdm

from topopt_gran.errors import InputError, TopoptGranWarning
from topopt_gran.measures import greyness
from topopt_gran.optim import state as st
from topopt_gran.optim.problem import FEAS_TOL, max_violation
from topopt_gran.optim.replay import Replay

if TYPE_CHECKING:
    from topopt_gran.optim.base import Optimizer


# ---------------------------------------------------------------- failures
class EvaluationFailed(Exception):
    """An evaluation of the problem raised or returned a non-finite value.

    ``record`` is what was saved to ``failed_design.json``.
    """

    def __init__(self, record: dict):
        super().__init__(record["error"])
        self.record = record


# ---------------------------------------------------------------- counters
class _Counters:
    """Analyses used by this run: the problem's counters if it has them."""

    def __init__(self, problem: Any, offset: tuple[int, int]):
        self.problem = problem
        self.native = hasattr(problem, "n_forward") and hasattr(problem, "n_adjoint")
        self.start = (problem.n_forward, problem.n_adjoint) if self.native else (0, 0)
        self.offset = offset
        self.own_forward = 0  # used only when the problem does not count
        self.own_adjoint = 0

    @property
    def forward(self) -> int:
        used = self.problem.n_forward - self.start[0] if self.native else self.own_forward
        return int(self.offset[0] + used)

    @property
    def adjoint(self) -> int:
        used = self.problem.n_adjoint - self.start[1] if self.native else self.own_adjoint
        return int(self.offset[1] + used)

    def rebase(self, counts: tuple[int, int]) -> None:
        """Count on from ``counts`` (what has been used so far) from now."""
        self.offset = counts
        self.start = (self.problem.n_forward, self.problem.n_adjoint) if self.native else (0, 0)
        self.own_forward = self.own_adjoint = 0


# ---------------------------------------------------------------- context
class RunContext:
    """Everything an adapter needs besides its algorithm.

    Evaluations (``f``, ``grad``, ``cons``, ``jac``, ``f_many``) go through
    here: results are cached for the last few ``x`` (so an adapter may ask
    twice), a raised exception or a non-finite value is saved to
    ``failed_design.json`` and turned into :class:`EvaluationFailed`.
    :meth:`record` appends a history row, updates the best design, saves the
    state atomically, moves the progress bar and calls the user callback.
    """

    CACHE_SIZE = 8

    def __init__(self, *, optimizer: "Optimizer", problem: Any, fingerprint: str,
                 out_dir: Path | None, max_iter: int, progress: bool,
                 callback: Callable[[dict], None] | None, saved: dict | None):
        self.optimizer = optimizer
        self.problem = problem
        self.fingerprint = fingerprint
        self.out_dir = out_dir
        self.callback = callback
        self.lower = np.asarray(problem.lower, dtype=float) * np.ones(problem.n)
        self.upper = np.asarray(problem.upper, dtype=float) * np.ones(problem.n)
        cons = list(problem.constraints)
        self.constraints = cons
        self.c_lower = np.array([float(c.lower) for c in cons])
        self.c_upper = np.array([float(c.upper) for c in cons])
        self._cache: OrderedDict[bytes, dict] = OrderedDict()
        self._t0 = time.perf_counter()
        self._restore(saved)
        self.interrupted: BaseException | None = None  # a Ctrl-C / SIGTERM met inside a problem call
        self.log, self.replay = self._open_log(saved)
        self.replay_until = 0  # iterations whose rows the replay re-traces (already in the history)
        self._committed = None if self.log is None else {"bytes": self.log.size, "events": self.log.events}
        self.counters = _Counters(problem, self._count_offset)
        # mininterval 0: every iteration is drawn with its own figures (tqdm's default 0.1 s
        # throttle would show the previous iteration's)
        self.pbar = tqdm(total=max_iter, initial=self.iteration, disable=not progress,
                         desc=optimizer.name, unit="it", leave=False, mininterval=0)

    # -- state restore -----------------------------------------------------
    def _restore(self, saved: dict | None) -> None:
        """Start fresh, or continue history, best design, counts and clock of ``saved``."""
        self.saved = saved
        if saved is None:
            self.history: list[dict] = []
            self.iteration = 0
            self.x_current = np.asarray(self.problem.x0, dtype=float).copy()
            self.x_best, self.f_best, self.v_best = None, None, None
            self.optimizer_state: dict = {}
            self._count_offset, self._wall_offset = (0, 0), 0.0
            return
        self.history = list(saved["history"])
        self.iteration = int(saved["iteration"])
        self.x_current = st.as_float_array(saved["x_current"])
        self.x_best = None if saved["x_best"] is None else st.as_float_array(saved["x_best"])
        self.f_best = None if saved["objective_best"] is None else float(saved["objective_best"])
        self.v_best = None if saved["violation_best"] is None else float(saved["violation_best"])
        self.optimizer_state = dict(saved["optimizer_state"])
        self._count_offset = (int(saved["n_forward"]), int(saved["n_adjoint"]))
        self._wall_offset = float(saved["wall_time_s"])

    def _open_log(self, saved: dict | None):
        """The evaluation log of a replaying optimiser (new, or the saved run's) and its replay."""
        if self.out_dir is None or not getattr(self.optimizer, "replays_on_resume", False):
            return None, None
        if saved is None:
            return st.EvaluationLog.start(self.out_dir), None
        committed = saved.get("evaluations")
        if committed is None:
            raise InputError(f"cannot resume {self.out_dir / st.STATE_FILE}: it has no record of the run's "
                             f"evaluations ({st.EVALUATIONS_FILE}, written since the exact resume of gradient "
                             "optimisers), so it cannot be continued exactly; start a new run (--overwrite)")
        log, events, sizes = st.EvaluationLog.open(self.out_dir, committed)
        return log, Replay(events, sizes)

    def begin_solve(self) -> None:
        """Called once before the optimiser starts: a replaying run starts again from iteration 0."""
        if self.replay is not None:
            self.replay_until, self.iteration = self.iteration, 0

    @property
    def x_start(self) -> np.ndarray:
        """Where the optimiser starts: ``x0`` for a new or replayed run, else the saved iterate."""
        if self.saved is None or self.replay is not None:
            return np.asarray(self.problem.x0, dtype=float).copy()
        return self.x_current.copy()

    @property
    def replaying(self) -> bool:
        """True while the optimiser re-traces iterations that the saved run already recorded."""
        return self.iteration < self.replay_until

    @property
    def wall_time_s(self) -> float:
        return self._wall_offset + (time.perf_counter() - self._t0)

    # -- evaluations ---------------------------------------------------------
    def _entry(self, x: np.ndarray) -> dict:
        key = np.asarray(x, dtype=float).tobytes()
        if key not in self._cache:
            self._cache[key] = {}
            while len(self._cache) > self.CACHE_SIZE:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]

    def _call(self, what: str, func: Callable, x: np.ndarray):
        """Call ``func(x)``; on an exception or non-finite value save the design and raise.

        During a replay the recorded answer is returned instead; live calls are logged.
        """
        x = np.array(x, dtype=float)
        if self.interrupted is not None:
            raise self.interrupted
        if self.replay is not None and self.replay.active:
            served = self.replay.take(what, x)
            if served is not None:
                if "failed" in served:
                    raise EvaluationFailed(served["failed"])
                return served["value"]
            self._diverge(what)
        try:
            value = func(x)
            arr = np.asarray(value, dtype=float)
        except KeyboardInterrupt as exc:  # Ctrl-C / SIGTERM: no failure of the design
            self.interrupted = exc
            raise
        except Exception as exc:  # any failure of the simulation at this design
            self._fail(x, what, f"{type(exc).__name__}: {exc}", traceback.format_exc())
        if not np.isfinite(arr).all():
            self._fail(x, what, f"non-finite {what} value")
        if self.log is not None:
            self.log.append({"call": what, "x": x, "value": value})
        return value

    def _diverge(self, what: str) -> None:
        """The optimiser asked for something the record does not hold: evaluate from here on."""
        warnings.warn(f"{self.optimizer.name}: the resumed run left the recorded path at iteration "
                      f"{self.iteration} ({what} at a point the saved run did not evaluate next); it goes on "
                      "from there by evaluating, and is no longer an exact continuation of the saved run",
                      TopoptGranWarning, stacklevel=4)
        self.replay.stop()
        self.log.cut(self.replay.consumed_events, self.replay.consumed_bytes)
        self._committed = {"bytes": self.log.size, "events": self.log.events}
        self.history = [r for r in self.history if r["iter"] <= self.iteration]
        last = self.history[-1] if self.history else {"n_forward": 0, "n_adjoint": 0}
        self.counters.rebase((int(last["n_forward"]), int(last["n_adjoint"])))
        self.replay_until = self.iteration

    def _save_failure(self, x: np.ndarray, what: str, error: str, tb: str = "") -> dict:
        """Write ``failed_design.json`` (the latest failure) and return its record."""
        record = {"optimizer": self.optimizer.name, "fingerprint": self.fingerprint,
                  "last_completed_iteration": self.iteration, "during": what, "error": error,
                  "x": np.array(x, dtype=float), "traceback": tb}
        st.write_failed_design(self.out_dir, record)
        return record

    def _fail(self, x: np.ndarray, what: str, error: str, tb: str = "") -> None:
        record = self._save_failure(x, what, error, tb)
        if self.log is not None:  # part of the path if the run goes on past it (backtracking)
            self.log.append({"call": what, "x": x, "failed": record})
        raise EvaluationFailed(record)

    def _solved(self, entry: dict) -> None:
        """Count one forward analysis per new ``x`` if the problem does not count itself
        (an answer from the replay of a saved run is not an analysis)."""
        if self.replay is not None and self.replay.active:
            return
        if not self.counters.native and not entry.get("solved"):
            self.counters.own_forward += 1
        entry["solved"] = True

    def f(self, x: np.ndarray) -> float:
        """Objective at ``x``."""
        entry = self._entry(x)
        if "f" not in entry:
            self._solved(entry)
            entry["f"] = float(self._call("objective", self.problem.f, x))
        return entry["f"]

    def grad(self, x: np.ndarray) -> np.ndarray:
        """Objective gradient at ``x``, shape ``(n,)``."""
        return self._sensitivity("grad", "gradient", self.problem.grad, x)

    def flip_sensitivity(self, x: np.ndarray) -> np.ndarray:
        """``problem.flip_sensitivity(x)``: predicted change of ``f`` when each variable alone
        moves to its other discrete value, shape ``(n,)``; counted as a gradient."""
        return self._sensitivity("flip", "flip sensitivity", self.problem.flip_sensitivity, x)

    def _sensitivity(self, key: str, what: str, func: Callable, x: np.ndarray) -> np.ndarray:
        """An ``(n,)`` derivative-like vector at ``x``, cached, shape-checked, counted as an adjoint."""
        entry = self._entry(x)
        if key not in entry:
            self._solved(entry)
            live = not (self.replay is not None and self.replay.active)
            g = np.asarray(self._call(what, func, x), dtype=float)
            if g.shape != (self.problem.n,):
                self._fail(x, what, f"{what} has shape {g.shape}, expected ({self.problem.n},)")
            entry[key] = g
            if not self.counters.native and live:
                self.counters.own_adjoint += 1
        return entry[key].copy()

    def cons(self, x: np.ndarray) -> np.ndarray:
        """Constraint values at ``x``, shape ``(m,)``."""
        entry = self._entry(x)
        if "cons" not in entry:
            entry["cons"] = np.array([float(self._call(f"constraint {c.name}", c.value, x))
                                      for c in self.constraints])
        return entry["cons"].copy()

    def jac(self, x: np.ndarray) -> np.ndarray:
        """Constraint Jacobian at ``x``, shape ``(m, n)``."""
        entry = self._entry(x)
        if "jac" not in entry:
            rows = [np.asarray(self._call(f"jacobian of {c.name}", c.jacobian, x), dtype=float)
                    for c in self.constraints]
            entry["jac"] = np.array(rows).reshape(len(self.constraints), self.problem.n)
        return entry["jac"].copy()

    def violation(self, x: np.ndarray) -> float:
        """Largest constraint violation at ``x``."""
        return max_violation(self.cons(x), self.c_lower, self.c_upper) if self.constraints else 0.0

    def f_many(self, X: np.ndarray) -> np.ndarray:
        """Objectives of the rows of ``X``; ``inf`` where an evaluation failed.

        Uses ``problem.f_many`` when present (one call, may run in parallel);
        if it raises, falls back to one ``f`` per row so that only the failing
        designs are lost.  Each failure is saved to ``failed_design.json``.
        """
        X = np.asarray(X, dtype=float)
        many = getattr(self.problem, "f_many", None)
        if many is not None:
            try:
                values = np.asarray(many(X), dtype=float).reshape(len(X))
            except Exception:
                # One bad design (or the parallel machinery) broke the batch: evaluate
                # the rows one by one so that only the failing designs are lost.
                values = None
            if values is not None:
                for i in np.flatnonzero(~np.isfinite(values)):
                    self._save_failure(X[i], "objective", "non-finite objective from f_many")
                if not self.counters.native:
                    self.counters.own_forward += len(X)
                return np.where(np.isfinite(values), values, np.inf)
        return np.array([self._f_or_inf(x) for x in X])

    def _f_or_inf(self, x: np.ndarray) -> float:
        try:
            return self.f(x)
        except EvaluationFailed:
            return np.inf

    # -- recording -----------------------------------------------------------
    def _is_better(self, f: float, v: float) -> bool:
        if self.f_best is None:
            return True
        feasible, best_feasible = v <= FEAS_TOL, self.v_best <= FEAS_TOL
        if feasible != best_feasible:
            return feasible
        return f < self.f_best if feasible else v < self.v_best

    def record(self, iteration: int, x: np.ndarray, objective: float, violation: float,
               status: str = "ok", optimizer_state: Mapping[str, Any] | None = None) -> dict:
        """Append one history row for ``x``, save the state, update progress; return the row.

        While a replay re-traces saved iterations their rows are already there: nothing is written.
        """
        x = np.array(x, dtype=float)
        if int(iteration) <= self.replay_until and self.replay is not None:
            self.iteration, self.x_current = int(iteration), x
            return next((r for r in self.history if r["iter"] == int(iteration)), {})
        self.iteration, self.x_current = int(iteration), x
        if self._is_better(objective, violation):
            self.x_best, self.f_best, self.v_best = x.copy(), float(objective), float(violation)
        row = {"iter": int(iteration), "objective": float(objective),
               "max_violation": float(violation),
               "greyness": greyness(x, self.lower, self.upper),
               "n_forward": self.counters.forward, "n_adjoint": self.counters.adjoint,
               "wall_time_s": round(self.wall_time_s, 6), "status": status}
        self.history.append(row)
        if optimizer_state is not None:
            self.optimizer_state = dict(optimizer_state)
        if self.log is not None:
            self._committed = self._commit_log()
        self.save("running")
        # the figures first, then the count: the bar is drawn once, with this iteration's f (it
        # showed the previous one's)
        self.pbar.set_postfix(f=f"{objective:.6g}", viol=f"{violation:.2g}", refresh=False)
        moved = max(0, self.iteration - self.pbar.n)
        if moved:
            self.pbar.update(moved)
        else:
            self.pbar.refresh()
        if self.callback is not None:
            self.callback(row)
        return row

    def save(self, status: str, at_last_iteration: bool = False) -> None:
        """Write ``state.json`` and ``history.csv`` atomically (no-op without ``out_dir``).

        ``at_last_iteration``: keep the counts and clock of the last recorded
        iteration (used on Ctrl-C: work after it is redone on resume, and must
        not be counted twice).
        """
        if self.out_dir is None:
            return
        if self.replaying:
            return  # the saved state is still the latest: nothing after it has been recorded
        last = self.history[-1] if (at_last_iteration and self.history) else None
        counts = ((last["n_forward"], last["n_adjoint"], last["wall_time_s"]) if last else
                  (self.counters.forward, self.counters.adjoint, self.wall_time_s))
        state = st.make_state(
            optimizer=self.optimizer.name, fingerprint=self.fingerprint,
            options=self.optimizer.resume_options(), iteration=self.iteration,
            x_current=self.x_current, x_best=self.x_best, objective_best=self.f_best,
            violation_best=self.v_best, history=self.history, n_forward=counts[0],
            n_adjoint=counts[1], wall_time_s=counts[2], status=status,
            optimizer_state=self.optimizer_state,
            problem_info=getattr(self.problem, "fingerprint_info", None), evaluations=self._committed)
        st.save_run(self.out_dir, state)

    def _commit_log(self) -> dict:
        """Make the logged calls durable before the state that refers to them is written."""
        try:
            return self.log.commit()
        except OSError as exc:
            raise st.output_error(self.log.path, exc, "the evaluation record",
                                  f"; the previous {st.STATE_FILE} in {self.out_dir} is intact: make room "
                                  "and continue with --resume (resume=True)") from exc

    def close(self) -> None:
        self.pbar.close()
        if self.log is not None:
            self.log.close()
