"""Breeder GA on a cheaper model of the problem, its best designs verified and polished on the
problem itself: a multi-fidelity search (not a gradient method).

The problem offers a **screening model** ``problem.screen``: the same design problem (same
variables, bounds, constraints and objective) whose analyses cost ``problem.screen_cost`` of one
of its own (``topopt-gran optimize`` builds it as the same transient at a time step
``screen_factor`` times larger, so ``screen_cost`` is the ratio of time steps). Then:

1. **Screen**: the breeder GA (:mod:`.bga`, the thesis's algorithm, every offspring a new design)
   runs ``generations`` generations of ``population`` on the screening model. With an output
   directory it is a run of its own in ``OUT/screen`` (state saved every generation, resumed).
2. **Verify**: the ``verify`` designs of the screening run's archive with the best screening
   fitness are run on the problem; the best of them and the start is the first iterate.
3. **Polish**: from the iterate, every single flip that keeps the constraints is run on the
   screening model, the ``polish`` best of them on the problem, and the best that lowers ``f``
   is the next iterate, until none does (or ``max_iter`` iterations).

A coarse model ranks designs well where the fine and coarse transients differ smoothly with the
design (Spearman over archived designs at a quarter of the steps: 0.9999 on ``hex_min_end``,
0.9988 on ``hex_min_center``, where the adjoint's flip sensitivities rank them with -0.03 and
0.07; ``benchmarks/screen_fidelity.py``, docs/optimisers.md); the verification and the polish
judge designs only by the problem's own analyses, so a screening error costs analyses, never a
wrong answer.

``info``: ``screen_analyses`` (distinct designs run on the screening model), ``screen_cost``,
``equivalent_analyses`` (``n_forward + screen_cost * screen_analyses``: the cost in analyses of
the problem), ``verified``, ``distinct_designs`` (run on the problem), ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from topopt_gran.checks import Param
from topopt_gran.errors import InputError
from topopt_gran.optim import state as st
from topopt_gran.optim.base import FEAS_TOL, Outcome, RunContext
from topopt_gran.optim.bga import BreederGA
from topopt_gran.optim.binary import Archive, ArchiveSearch, discrete_values, flipped, is_high, total_violation
from topopt_gran.optim.options import Option

SCREEN_DIR = "screen"


class ScreenedGA(ArchiveSearch):
    """Breeder GA on the problem's screening model, then verification and a screened flip polish."""

    name = "screened_bga"
    uses_seed = True
    #: ``topopt-gran optimize`` attaches ``problem.screen`` (a time step ``screen_factor`` times larger)
    needs_screen = True

    @dataclass(frozen=True)
    class Options:
        """generations, population: the GA's budget on the screening model. verify: its best designs
        run on the problem. polish: screened flips verified per polish step. screen_factor: the
        screening model's time step over the problem's (read by ``topopt-gran optimize``)."""

        generations: int = 40
        population: int = 50
        verify: int = 10
        polish: int = 4
        screen_factor: float = 4.0

    option_specs = {
        "generations": Option(int, Param("GA generations on the screening model", "", 0, 100_000)),
        "population": Option(int, Param("GA individuals per generation", "", 2, 100_000)),
        "verify": Option(int, Param("best screened designs run on the problem", "", 1, 100_000)),
        "polish": Option(int, Param("screened single flips run on the problem per polish step", "", 1,
                                    100_000)),
        "screen_factor": Option(float, Param("time step of the screening model over the problem's", "", 1.0,
                                             1e4)),
    }

    def check_problem(self, problem: Any) -> None:
        screen = getattr(problem, "screen", None)
        if screen is None or not np.isfinite(getattr(problem, "screen_cost", np.nan)):
            raise InputError("screened_bga needs a cheaper model of the problem (problem.screen and its cost "
                             "problem.screen_cost); `topopt-gran optimize` builds it at a time step "
                             "screen_factor times larger: run it from there, or attach both")
        if int(screen.n) != int(problem.n):
            raise InputError(f"problem.screen has {screen.n} design variables, the problem {problem.n}: the "
                             "screening model must be the same design problem")

    # -- the run -------------------------------------------------------------------
    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        values = discrete_values(problem, ctx)
        fine = Archive((ctx.optimizer_state if ctx.saved is not None else {}).get("archive"))
        coarse = Archive((ctx.optimizer_state if ctx.saved is not None else {}).get("screen_archive"))
        seed = self._seed(ctx, seed)
        if ctx.saved is None:  # the start, run on the problem: iteration 0, so the run can resume from here
            start = is_high(ctx.x_current, *values)
            self._record(ctx, 0, start, fine.evaluate(ctx, start[None], values)[0], values, fine, coarse, seed)
        ga_archive = self._screen_run(problem.screen, ctx, seed)
        coarse.table.update(ga_archive.table)
        if ctx.iteration == 0:
            high, row = self._verify(ctx, is_high(ctx.x_current, *values), ga_archive, fine, values)
            self._record(ctx, 1, high, row, values, fine, coarse, seed)
        high = is_high(ctx.x_current, *values)
        f = fine[Archive.key(high)][0]
        status = "max_iter"
        while ctx.iteration < max_iter:
            move = self._polish_step(problem.screen, ctx, high, f, values, fine, coarse)
            if move is None:
                status = f"converged: none of the {self.options.polish} best screened flips improves"
                break
            high, row = move
            f = row[0]
            self._record(ctx, ctx.iteration + 1, high, row, values, fine, coarse, seed)
        # the last polish step ran designs after the last record: keep them with the final state, so a
        # resumed finished run finds them (and runs nothing again)
        ctx.optimizer_state = {"seed": seed, "archive": fine.to_state(), "screen_archive": coarse.to_state()}
        return Outcome(np.where(high, values[1], values[0]), float(f), status,
                       f"{len(ga_archive)} designs screened by the GA, {len(fine)} run on the problem",
                       self._info(problem, ctx, seed, fine, coarse))

    def _seed(self, ctx: RunContext, seed) -> int:
        """The run's seed: the saved one on resume, else ``seed`` or one drawn (and saved)."""
        if ctx.saved is not None:
            return int(ctx.optimizer_state["seed"])
        return int(np.random.SeedSequence().entropy) % 2**63 if seed is None else int(seed)

    def _screen_run(self, screen: Any, ctx: RunContext, seed: int) -> Archive:
        """The GA on the screening model (a resumable run in ``OUT/screen``); its archive."""
        ga = BreederGA(population=self.options.population)
        out = None if ctx.out_dir is None else Path(ctx.out_dir) / SCREEN_DIR
        # a resumed run continues its own screening run; a new run starts a new one over any left there
        resume = ctx.saved is not None and out is not None and (out / st.STATE_FILE).exists()
        ga.run(screen, max_iter=self.options.generations, out_dir=out, resume=resume,
               progress=not ctx.pbar.disable, seed=seed, overwrite=not resume)
        return Archive(ga.last_archive)

    def _verify(self, ctx: RunContext, start, ga_archive: Archive, fine: Archive, values):
        """Run the ``verify`` best screened designs (by GA fitness) on the problem; the best of them
        and the start (so a misleading screen cannot make the answer worse than the start)."""
        penalty = BreederGA.Options().penalty  # the GA's own fitness
        keys = sorted(ga_archive.table, key=lambda k: ga_archive[k][0] + penalty * ga_archive[k][1])
        highs = np.array([start] + [Archive.high_of(k, ctx.lower.size) for k in keys[:self.options.verify]])
        rows = fine.evaluate(ctx, highs, values)
        best = int(np.lexsort((rows[:, 0], rows[:, 2] > FEAS_TOL))[0])  # feasible first, then lowest f
        return highs[best], rows[best]

    def _polish_step(self, screen, ctx: RunContext, high, f: float, values, fine: Archive, coarse: Archive):
        """The best improving one of the ``polish`` best-screened feasible single flips; None if none."""
        cand = [flipped(high, [i]) for i in range(high.size)]
        if ctx.constraints:
            cand = [h for h in cand if total_violation(ctx, h, values) <= FEAS_TOL]
        if not cand:
            return None
        screened = coarse.evaluate(ctx, np.array(cand), values, f_many=screen_values(screen))
        order = np.argsort(screened[:, 0], kind="stable")[:self.options.polish]
        chosen = np.array([cand[i] for i in order])
        rows = fine.evaluate(ctx, chosen, values)
        best = int(np.argmin(rows[:, 0]))
        return (chosen[best], rows[best]) if rows[best, 0] < f else None

    # -- records -------------------------------------------------------------------
    @staticmethod
    def _record(ctx, iteration, high, row, values, fine: Archive, coarse: Archive, seed) -> None:
        ctx.record(iteration, np.where(high, values[1], values[0]), float(row[0]), float(row[2]),
                   optimizer_state={"seed": seed, "archive": fine.to_state(), "screen_archive": coarse.to_state()})

    @staticmethod
    def _info(problem, ctx: RunContext, seed, fine: Archive, coarse: Archive) -> dict:
        cost = float(problem.screen_cost)
        return {"seed": seed, "distinct_designs": len(fine), "screen_analyses": len(coarse), "screen_cost": cost,
                "equivalent_analyses": ctx.counters.forward + cost * len(coarse)}

    def saved_answer(self, ctx: RunContext):
        x, f, _ = super().saved_answer(ctx)
        state = ctx.optimizer_state
        fine, coarse = Archive(state["archive"]), Archive(state["screen_archive"])
        return x, f, self._info(ctx.problem, ctx, state["seed"], fine, coarse)


def screen_values(screen: Any):
    """``f_many`` of the screening model, ``inf`` for a design whose screening run fails (a screen
    only ranks: a failure there must not end the run)."""
    def many(X: np.ndarray) -> np.ndarray:
        try:
            values = np.asarray(screen.f_many(X), dtype=float).reshape(len(X))
        except Exception:  # one bad design broke the batch: run them one by one
            values = np.array([_value_or_inf(screen, x) for x in X])
        return np.where(np.isfinite(values), values, np.inf)
    return many


def _value_or_inf(screen: Any, x: np.ndarray) -> float:
    try:
        return float(screen.f(x))
    except Exception:
        return np.inf
