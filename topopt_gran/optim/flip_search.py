"""Bit-flip local search (a baseline, not a gradient method).

PROBLEMS.md, "Baselines for 0/1 designs".  From a 0/1 start (``x0`` rounded),
apply the best single flip (the one of all ``n`` single-flip designs with the
lowest ``f``) until none improves, then the best pair of flips (all
``n (n - 1)/2``), then single flips again; stop when no single flip and no
pair improves.  Moves that break a constraint are not run.  Every candidate
is run forward; the archive counts the distinct designs.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np

from topopt_gran.optim.base import FEAS_TOL, Outcome, RunContext
from topopt_gran.optim.binary import ArchiveSearch, discrete_values, flipped, is_high, total_violation


class FlipSearch(ArchiveSearch):
    """Best-improvement single- then pair-flip descent, every candidate run forward."""

    name = "flip_search"

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        values = discrete_values(problem, ctx)
        values, archive, high, f = self.begin(problem, ctx, is_high(ctx.x_current, *values))
        status = "max_iter"
        while ctx.iteration < max_iter:
            move = self._best_move(ctx, archive, values, high, f)
            if move is None:
                status = "converged: no single or pair flip improves"
                break
            high, row = move
            f = row[0]
            self.record(ctx, ctx.iteration + 1, high, row, values, archive)
        return self.finish(ctx, high, f, values, archive, status, f"{len(archive)} distinct designs run")

    @staticmethod
    def _best_move(ctx, archive, values, high, f):
        """The best improving single flip, else the best improving pair; None if neither."""
        n = high.size
        for size in (1, 2):
            cand = [flipped(high, c) for c in combinations(range(n), size)]
            if ctx.constraints:
                cand = [h for h in cand if total_violation(ctx, h, values) <= FEAS_TOL]
            if not cand:
                continue
            rows = archive.evaluate(ctx, np.array(cand), values)
            best = int(np.argmin(rows[:, 0]))
            if rows[best, 0] < f:
                return cand[best], rows[best]
        return None
