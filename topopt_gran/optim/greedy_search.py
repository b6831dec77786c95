"""Greedy unit search (a baseline, not a gradient method): the first search a reviewer would try.

PROBLEMS.md, "Baselines for 0/1 designs".  Start with every variable low (no
intruders).  Each iteration runs every design that sets one more variable high
(a mirrored pair of sites, or one site on the axis, under a symmetric map) and
keeps the one with the lowest ``f``.  Under constraints (an intruder count)
only additions that reduce the total violation are candidates, and the search
stops once the design is feasible: with the volume equality of ``n_max``
intruders, a pair is not a candidate when one intruder is left to place.
Without constraints it stops when no addition lowers ``f``.  About ``n/2``
forward runs per intruder unit: ~1,900 for 20 intruders on the 20 x 20 packing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from topopt_gran.optim.base import FEAS_TOL, Outcome, RunContext
from topopt_gran.optim.binary import ArchiveSearch, flipped, total_violation


class GreedySearch(ArchiveSearch):
    """Greedy forward selection of units, every candidate run forward."""

    name = "greedy_search"

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        values, archive, high, f = self.begin(problem, ctx, np.zeros(problem.n, dtype=bool))
        status = "max_iter"
        while ctx.iteration < max_iter:
            total = total_violation(ctx, high, values)
            cand = [flipped(high, [i]) for i in np.flatnonzero(~high)]
            if total > FEAS_TOL:
                cand = [h for h in cand if total_violation(ctx, h, values) < total - FEAS_TOL]
            if not cand:
                status = "converged: no addition left" if total <= FEAS_TOL else \
                    "failed: no addition reduces the constraint violation"
                break
            rows = archive.evaluate(ctx, np.array(cand), values)
            best = int(np.argmin(rows[:, 0]))
            if total <= FEAS_TOL and rows[best, 0] >= f:
                status = "converged: no addition lowers f"
                break
            high, f = cand[best], rows[best, 0]
            self.record(ctx, ctx.iteration + 1, high, rows[best], values, archive)
            if total_violation(ctx, high, values) <= FEAS_TOL and ctx.constraints:
                status = "converged: feasible"
                break
        return self.finish(ctx, high, f, values, archive, status,
                           f"{int(high.sum())} units high, {len(archive)} distinct designs run")
