"""Adjoint-ranked discrete search: every iterate a 0/1 design, every step verified by forward runs.

Each variable takes one of the problem's two ``discrete_values`` (intruder
absent/present, PTFE/steel).  One iteration from a feasible 0/1 design ``x``:

1. **Sensitivities** ``s_i``: the predicted change of ``f`` when variable ``i``
   alone moves to its other value.  A problem may offer
   ``flip_sensitivity(x)`` (the reduced problem does: the adjoint's
   derivatives with respect to the particle properties times the properties'
   change, so that a void site, where a SIMP law's derivative vanishes, still
   gets an informative value); otherwise ``grad f(x)_i (other_i - x_i)``.
   One forward run with history and one adjoint sweep.
2. **Candidate moves**: sets of at most ``L`` flips that keep every constraint
   satisfied, ranked by their predicted change ``sum_i s_i``.  They come from
   a small integer program (minimise ``s . d`` over binary flips ``d``,
   constraints as the sum of their exact single-flip changes, which is exact
   for separable constraints such as the volume and SRV, and
   ``1 <= sum d <= L``), solved once per move with a no-good cut after each
   solution: the step of TOBS (Sivapuram & Picelli, *Finite Elem. Anal. Des.*
   139, 2018), with a move limit and a verification added.
3. **Verification**: the candidates are run forward (one ``f_many`` call, so
   a batch engine runs them in parallel) and the best one that lowers ``f``
   is the next iterate.  Small moves (``L = 1 .. max_flips``) are verified in
   batches of ``candidates`` up to ``max_candidates`` per iterate; a "mixed"
   pass puts the best large moves (``L = large_moves * n``, halved while above
   ``max_flips``) into the first batch.  When nothing verified improves, ``x``
   is a local optimum of the verified neighbourhood.

An infeasible start (e.g. no intruders under an intruder-count equality) is
first made feasible by **construction**: single flips that reduce the total
constraint violation, ranked, the best verified one kept.

Two **passes** from the same start, sharing the archive and the
sensitivities, and the better end design is the answer: ``small`` trusts the
sensitivities; ``mixed`` hedges against poor ones (its construction ranks by
exact changes measured at earlier designs where it has them and verifies more
while the ranking misses, the lazy greedy; its improvement adds the large
moves).  By default (``passes="auto"``) the second pass runs only when the first
pass's verified moves show that the sensitivities rank poorly (Spearman's rank
correlation of predicted and measured changes below ``RANKS_WELL``).
docs/optimisers.md has the measurements behind each choice.

Every evaluated design is kept in an archive (saved with the state), so no
design is run twice and a resumed run repeats the uninterrupted one exactly:
the algorithm has no randomness.  ``n_forward`` counts the forward runs of
the verification and those with history behind each sensitivity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.stats import spearmanr

from topopt_gran.checks import Param
from topopt_gran.errors import InputError
from topopt_gran.optim.base import FEAS_TOL, Optimizer, Outcome, RunContext, violations
from topopt_gran.optim.binary import Archive, discrete_values, flipped, is_high
from topopt_gran.optim.options import Option

#: The ``passes`` option: one search (``small`` moves only, or ``mixed`` with large moves), both in
#: turn, or ``auto``: ``small``, then ``mixed`` only if the sensitivities ranked the verified moves poorly.
PASSES = ("auto", "small+mixed", "small", "mixed", "mixed+small")
#: ``auto``: the rank correlation (Spearman) between the predicted and the measured changes of the
#: first pass's verified moves at or above which the sensitivities count as ranking, so the
#: hedging pass is not run (measured: docs/optimisers.md, "Which passes").
RANKS_WELL = 0.5
#: ``auto``: fewer verified moves than this cannot show that the sensitivities rank.
MIN_RANKED = 8
#: Relative improvement of ``f`` below which a verified move does not count as better.
IMPROVE_TOL = 1e-12


class DiscreteSearch(Optimizer):
    """Adjoint-ranked flip/swap search over 0/1 designs, verified by forward runs."""

    name = "discrete"
    needs_gradient = False
    evaluates_batches = True
    default_max_iter = 200

    @dataclass(frozen=True)
    class Options:
        """Discrete search settings.

        candidates: K, designs verified per try (one f_many call each).
        max_candidates: candidates verified per iterate before it counts as a local optimum.
        max_flips: largest move (number of flipped variables) tried.
        start: "x0" (x0 rounded to the nearer discrete value) or "low" (every variable low:
        no intruders, all material B).
        budget: stop before the forward analyses exceed this (0: no limit).
        large_moves, large_candidates: the large moves of a "mixed" pass (docs/optimisers.md).
        passes: "auto" (default: "small", then "mixed" if the sensitivities ranked poorly),
        "small+mixed", "small", "mixed" or "mixed+small".
        """

        candidates: int = 16
        max_candidates: int = 48
        max_flips: int = 3
        start: str = "x0"
        budget: int = 0
        large_moves: float = 0.25
        large_candidates: int = 8
        passes: str = "auto"

    option_specs = {  # types and ranges, checked when the optimiser is made (topopt_gran.optim.options)
        "candidates": Option(int, Param("designs verified per batch", "", 1, 100_000)),
        "max_candidates": Option(int, Param("small moves verified per iterate before it is a local optimum", "",
                                            1, 1_000_000)),
        "max_flips": Option(int, Param("largest small move (flipped variables)", "", 1, 1000)),
        "start": Option(str, Param("start design: x0 rounded, or every variable low", choices=("x0", "low"))),
        "budget": Option(int, Param("forward analyses after which the search stops (0: no limit)", "", 0,
                                    10**9)),
        "large_moves": Option(float, Param("largest large move as a fraction of the variables (0: none)", "",
                                           0.0, 1.0)),
        "large_candidates": Option(int, Param("designs verified per large-move limit", "", 1, 100_000)),
        "passes": Option(str, Param("searches from the start: auto (small, then mixed where the sensitivities "
                                    "rank poorly), or in turn: small moves, or with large moves too",
                                    choices=PASSES)),
    }

    def __init__(self, **options: Any):
        super().__init__(**options)  # types and ranges first
        if self.options.max_candidates < self.options.candidates:
            raise InputError(f"discrete options candidates={self.options.candidates} > max_candidates="
                             f"{self.options.max_candidates}: max_candidates must be at least candidates")

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        return _Search(self.options, problem, ctx).solve(max_iter)

    def saved_answer(self, ctx: RunContext):
        """The best design of the passes (not necessarily the last iterate)."""
        search = _Search(self.options, ctx.problem, ctx)
        return search.answer(is_high(ctx.x_current, *search.values))


class _Search:
    """One discrete search: the current design, the archive of verified designs, the phase."""

    def __init__(self, options, problem: Any, ctx: RunContext):
        self.o, self.problem, self.ctx = options, problem, ctx
        self.values = discrete_values(problem, ctx)
        if np.any(self.values[0] == self.values[1]):
            raise InputError("the discrete search needs two different values per variable "
                             "(the problem's discrete_values or its bounds)")
        saved = ctx.optimizer_state if ctx.saved is not None else {}
        self.archive = Archive(saved.get("archive"))
        self.phase = saved.get("phase", "construct")
        self.auto = self.o.passes == "auto"
        self.passes = ["small", "mixed"] if self.auto else self.o.passes.split("+")
        self.pass_index = int(saved.get("pass", 0))
        self.best_key = saved.get("best")  # best feasible design of the finished passes
        self.found = saved.get("found")  # (f, n_forward, n_adjoint) when the best iterate was reached
        self.k_construct = int(saved.get("k_construct", self.o.candidates))
        self.stale = dict(saved.get("stale", {}))  # flip -> exact change at the last construction step
        self.calibration = float(saved.get("calibration", 1.0))
        #: (predicted, measured) change of every verified move of the first pass
        self.ranked = [tuple(r) for r in saved.get("ranked", [])]

        #: design key -> flip sensitivities: a later pass through the same designs runs no adjoint
        self.s_cache = {k: np.asarray(v, float) for k, v in saved.get("sensitivities", {}).items()}

    @property
    def lazy(self) -> bool:
        """A "mixed" pass hedges against sensitivities that rank poorly: it ranks by exact changes
        measured at earlier designs where it has them and verifies more additions when the ranking
        misses (the lazy greedy). A "small" pass trusts the sensitivities alone. Measured: on
        ``dispersion`` the trusting construction finds the better design, on ``deflection``, where
        at first no energy reaches the targets and the sensitivities are ~1e-100, the hedging one."""
        return self.passes[self.pass_index] == "mixed"

    # designs -------------------------------------------------------------------------
    def design(self, high: np.ndarray) -> np.ndarray:
        return np.where(high, self.values[1], self.values[0])

    def start(self) -> np.ndarray:
        """The start design of every pass (``problem.x0`` rounded, ties low as the GA, or all low)."""
        if self.o.start == "low":
            return np.zeros(self.problem.n, dtype=bool)
        return is_high(np.asarray(self.problem.x0, float), *self.values)

    def evaluate(self, highs: list[np.ndarray]) -> np.ndarray:
        """``(m, 3)``: objective, sum and max violation of each design (archived or run)."""
        return self.archive.evaluate(self.ctx, np.array(highs), self.values)

    # sensitivities ---------------------------------------------------------------------
    def sensitivity(self, high: np.ndarray) -> np.ndarray:
        key = Archive.key(high)
        if key not in self.s_cache:
            x = self.design(high)
            if getattr(self.problem, "flip_sensitivity", None) is not None:
                s = self.ctx.flip_sensitivity(x)
            else:
                s = self.ctx.grad(x) * (self.design(~high) - x)
            self.s_cache[key] = np.asarray(s, dtype=float)
        return self.s_cache[key]

    def flip_changes(self, high: np.ndarray) -> np.ndarray:
        """``(m, n)``: each constraint's exact change when variable i alone flips."""
        m = len(self.ctx.constraints)
        if m == 0:
            return np.zeros((0, high.size))
        g0 = self.ctx.cons(self.design(high))
        out = np.empty((m, high.size))
        for i in range(high.size):
            h = high.copy()
            h[i] = ~h[i]
            out[:, i] = self.ctx.cons(self.design(h)) - g0
        return out

    # moves -------------------------------------------------------------------------------
    def construction_moves(self, high, s, dg, total):
        """Single flips that reduce the total violation, best first by their score, and the scores:
        a flip's exact change at the previous construction step if it was verified there (the lazy
        greedy's stale gain: an intruder helps less once others are placed), else its sensitivity
        scaled by how the last verified changes compared with their predictions."""
        g0 = self.ctx.cons(self.design(high))
        lo, hi = self.ctx.c_lower, self.ctx.c_upper
        after = np.array([violations(g0 + dg[:, i], lo, hi).sum() for i in range(high.size)])
        ok = np.flatnonzero(after < total - FEAS_TOL)
        score = self.scores(high, s)
        return [np.array([i]) for i in ok[np.argsort(score[ok], kind="stable")]], score

    def scores(self, high, s) -> np.ndarray:
        """The predicted change of each single flip that ranks the additions: exact where the flipped
        design is in the archive, else the flip's exact change at an earlier design (stale: the
        lazy greedy's bound), else the sensitivity scaled by how verified changes compared with
        their predictions. Where the sensitivities rank poorly (steel/PTFE flips change E 150-fold,
        far outside their linear range), the exact changes take over as they are measured."""
        score = self.calibration * s
        if self.lazy:
            for i, gain in self.stale.items():
                score[int(i)] = gain
        f0 = self.archive[Archive.key(high)][0]
        for i in range(high.size):
            key = Archive.key(flipped(high, [i]))
            if key in self.archive and np.isfinite(self.archive[key][0]):
                score[i] = self.archive[key][0] - f0
        return score

    def learn(self, high, f, trial, values, s) -> None:
        """After a verification: the predicted and exact change of every verified move (the first
        pass keeps them: do the sensitivities rank?), the exact changes of the single flips (kept
        as stale gains) and the least-squares factor between their exact and predicted changes."""
        if self.pass_index == 0:
            self.ranked += [(float(s[t ^ high].sum()), float(v - f)) for t, v in zip(trial, values)
                            if np.isfinite(v)]
        singles = [(int(np.flatnonzero(t ^ high)[0]), v) for t, v in zip(trial, values)
                   if np.count_nonzero(t ^ high) == 1 and np.isfinite(v)]
        if not singles:
            return
        idx, vals = np.array([i for i, _ in singles]), np.array([v for _, v in singles])
        true, pred = vals - f, s[idx]
        self.stale.update({str(i): float(t) for i, t in zip(idx, true)})
        if np.dot(pred, pred) > 0:
            self.calibration = max(float(np.dot(true, pred) / np.dot(pred, pred)), 0.0) or 1.0


    def moved(self, old, new) -> None:
        """A move was accepted: the stale gains of the flipped variables no longer apply."""
        for i in np.flatnonzero(old ^ new):
            self.stale.pop(str(int(i)), None)

    def adapt_construction(self, best: int, verified: int) -> None:
        """How many additions the next construction step verifies first. Within a step the batch
        doubles while the best verified addition ranked in its second half (the sensitivities rank
        poorly, e.g. when no energy reaches the targets yet); the next step starts from twice the
        last size in that case, and goes back towards ``candidates`` when the best ranked in the
        first quarter."""
        if best >= verified / 2:
            self.k_construct = 2 * self.k_construct
        elif best < verified / 4:
            self.k_construct = max(self.o.candidates, self.k_construct // 2)

    def ranked_moves(self, high, s, dg, limit: int):
        """Feasible moves of at most ``limit`` flips, lowest predicted change first (a generator:
        one integer program per move, each solution cut off before the next)."""
        n = high.size
        g0 = self.ctx.cons(self.design(high)) if dg.shape[0] else np.zeros(0)
        rows, lbs, ubs = [np.ones(n)], [1.0], [float(limit)]
        for j in range(dg.shape[0]):
            lo, hi = self.ctx.c_lower[j], self.ctx.c_upper[j]
            # equalities hold to round-off only: allow a relative 1e-9
            tol = 1e-9 * max([1.0] + [abs(b) for b in (lo, hi) if np.isfinite(b)])
            rows.append(dg[j])
            lbs.append(lo - g0[j] - tol if np.isfinite(lo) else -np.inf)
            ubs.append(hi - g0[j] + tol if np.isfinite(hi) else np.inf)
        while True:
            res = milp(s, integrality=np.ones(n), bounds=Bounds(0, 1),
                       constraints=LinearConstraint(np.array(rows), lbs, ubs))
            if res.status != 0 or res.x is None:
                return
            d = res.x > 0.5
            rows.append(np.where(d, 1.0, -1.0))  # no-good cut: not this move again
            lbs.append(-np.inf)
            ubs.append(float(d.sum()) - 1.0)
            yield np.flatnonzero(d)

    # one iteration ---------------------------------------------------------------------
    def step(self, high: np.ndarray, f: float):
        """The next iterate ``(design, f)``, or None when no verified move improves."""
        s = self.sensitivity(high)
        dg = self.flip_changes(high)
        total = self.evaluate([high])[0, 1]
        if total > FEAS_TOL:
            self.phase = "construct"
            ranked, score = self.construction_moves(high, s, dg, total)
            if not ranked:
                return None
            f_here = float(self.evaluate([high])[0, 0])
            k = self.k_construct
            while True:
                moves = ranked[:k]
                trial = [flipped(high, m) for m in moves]
                values = self.evaluate(trial)[:, 0]
                best = int(np.argmin(values))
                # a "mixed" pass verifies more while the best verified addition ranked in the second
                # half (the sensitivities rank poorly here) or an unverified one scores better than
                # it does (the lazy greedy's test: its stale gain may still hold); a "small" pass
                # trusts the ranking
                if not self.lazy or len(moves) == len(ranked) or self.over_budget():
                    break
                rest = score[[m[0] for m in ranked[k:]]]
                if best < len(moves) / 2 and not np.any(rest < values[best] - f_here):
                    break
                k *= 2
            if self.lazy:
                self.adapt_construction(best, len(moves))
            self.stale = {}  # construction: only this step's gains carry to the next
            self.learn(high, f_here, trial, values, s)
            self.moved(high, trial[best])
            return trial[best], float(values[best])
        self.phase = "improve"
        # moves rank by the sensitivities themselves: measured gains helped the construction (the
        # lazy greedy) but steered the improvement of hex_min_end into a worse basin (0.0305 vs 0.0213)
        tried: set[str] = set()
        trial = []  # the large moves of a "mixed" pass go with the first batch of small ones
        for limit in (self.large_limits(high.size) if self.passes[self.pass_index] == "mixed" else []):
            trial += self._take_new(self.ranked_moves(high, s, dg, limit), high, tried, self.o.large_candidates)
        n_small = 0
        for ranked in [self.ranked_moves(high, s, dg, limit) for limit in range(1, self.o.max_flips + 1)]:
            while n_small < self.o.max_candidates and not self.over_budget():
                more = self._take_new(ranked, high, tried, min(self.o.candidates, self.o.max_candidates - n_small))
                if not more:
                    break
                n_small += len(more)
                better = self._verify(trial + more, f, high, s)
                trial = []
                if better is not None:
                    return better
        return self._verify(trial, f, high, s)  # large moves only, if no small move was left

    def _verify(self, trial: list[np.ndarray], f: float, high, s):
        """The best feasible trial design if it lowers ``f``, as ``(design, f)``; else None. The
        exact changes of its single flips are learnt (:meth:`learn`)."""
        if not trial or self.over_budget():
            return None
        rows = self.evaluate(trial)
        values = np.where(rows[:, 2] <= FEAS_TOL, rows[:, 0], np.inf)
        self.learn(high, f, trial, rows[:, 0], s)
        best = int(np.argmin(values))
        if values[best] < f - IMPROVE_TOL * abs(f):
            self.moved(high, trial[best])
            return trial[best], float(values[best])
        return None

    def large_limits(self, n: int) -> list[int]:
        """Move limits of the large moves tried first at each iterate: ``large_moves * n`` flips,
        halved while above ``max_flips`` (a TOBS-like move limit that shrinks when it fails)."""
        out, limit = [], int(self.o.large_moves * n)
        while limit > self.o.max_flips:
            out.append(limit)
            limit //= 2
        return out

    def _take_new(self, ranked, high, tried: set, want: int) -> list[np.ndarray]:
        """The next ``want`` designs from the ranked moves not tried at this iterate."""
        out = []
        for move in ranked:
            h = flipped(high, move)
            key = Archive.key(h)
            if key not in tried:
                tried.add(key)
                out.append(h)
                if len(out) >= want:
                    break
        return out

    def over_budget(self) -> bool:
        return bool(self.o.budget) and self.ctx.counters.forward >= self.o.budget

    # driver ------------------------------------------------------------------------------
    def state(self) -> dict:
        return {"archive": self.archive.to_state(), "phase": self.phase, "pass": self.pass_index,
                "best": self.best_key, "sensitivities": self.s_cache, "k_construct": self.k_construct, "found": self.found,
                "stale": self.stale, "calibration": self.calibration, "ranked": self.ranked}

    def record(self, iteration: int, high: np.ndarray, f: float) -> None:
        viol = self.archive[Archive.key(high)][2]
        if viol <= FEAS_TOL and (self.found is None or f < self.found[0]):
            # the analyses spent when the best design so far was first reached
            self.found = (float(f), self.ctx.counters.forward, self.ctx.counters.adjoint)
        status = "construct" if viol > FEAS_TOL else self.passes[self.pass_index]
        self.ctx.record(iteration, self.design(high), f, viol, status=status, optimizer_state=self.state())

    def keep_best(self, high: np.ndarray) -> None:
        key = Archive.key(high)
        row = self.archive[key]
        if row[2] <= FEAS_TOL and (self.best_key is None or row[0] < self.archive[self.best_key][0]):
            self.best_key = key

    def solve(self, max_iter: int) -> Outcome:
        """The passes in turn, each from the start design; the best feasible end design wins."""
        if self.ctx.saved is None:
            high = self.start()
            f = float(self.evaluate([high])[0, 0])
            self.record(0, high, f)
        else:
            high = is_high(self.ctx.x_current, *self.values)
            f = self.archive[Archive.key(high)][0]
        status = "max_iter"
        while self.pass_index < len(self.passes):
            status, high, f = self.one_pass(high, f, max_iter)
            self.keep_best(high)
            if not status.startswith("converged") or self.pass_index == len(self.passes) - 1:
                break
            if self.auto and self.sensitivities_rank():
                break
            self.pass_index += 1
            # the next pass constructs afresh (its own ranking; designs already run cost nothing)
            self.k_construct, self.stale, self.calibration = self.o.candidates, {}, 1.0
            high = self.start()
            f = float(self.evaluate([high])[0, 0])
        # the last step verified designs after the last record: keep them with the final state, so a
        # resumed finished run finds them (and runs nothing again)
        self.ctx.optimizer_state = self.state()
        x, f, info = self.answer(high)
        return Outcome(x, f, status, f"{self.ctx.iteration} moves in {self.pass_index + 1} pass(es), "
                       f"{len(self.archive)} distinct designs verified", info)

    def answer(self, high: np.ndarray):
        """``(x, f, info)``: the best feasible end design of the passes, else ``high``."""
        self.keep_best(high)
        if self.best_key is not None:
            high = Archive.high_of(self.best_key, high.size)
        f = self.archive[Archive.key(high)][0]
        info = {"distinct_designs": len(self.archive), "phase": self.phase,
                "passes": self.passes[:self.pass_index + 1]}
        rho = self.rank_correlation()
        info["rank_correlation"] = {"spearman": rho, "moves": len(self.ranked)} if rho is not None else {
            "spearman": None, "moves": len(self.ranked),
            "reason": f"fewer than {MIN_RANKED} verified moves, or all of one predicted or measured value"}
        if self.found is not None:
            info["best_found_after"] = {"n_forward": int(self.found[1]), "n_adjoint": int(self.found[2])}
        return self.design(high), float(f), info

    def rank_correlation(self) -> float | None:
        """Spearman's rank correlation between the predicted and the measured changes of the first
        pass's verified moves; None if too few (or all of one value) to say."""
        if len(self.ranked) < MIN_RANKED:
            return None
        pred, true = np.array(self.ranked).T
        if np.ptp(pred) == 0 or np.ptp(true) == 0:
            return None
        return float(spearmanr(pred, true)[0])

    def sensitivities_rank(self) -> bool:
        """``auto``: skip the hedging pass when the sensitivities ranked the first pass's moves."""
        rho = self.rank_correlation()
        return rho is not None and rho >= RANKS_WELL

    def one_pass(self, high, f, max_iter: int):
        """Moves from ``high`` until no verified move improves: ``(status, design, f)``."""
        while self.ctx.iteration < max_iter:
            if self.over_budget():
                return "stopped: forward-analysis budget used", high, f
            nxt = self.step(high, f)
            if nxt is None:
                return ("converged: no improving move among the verified candidates" if self.phase == "improve"
                        else "failed: no flip reduces the constraint violation"), high, f
            high, f = nxt
            self.record(self.ctx.iteration + 1, high, f)
        return "max_iter", high, f
