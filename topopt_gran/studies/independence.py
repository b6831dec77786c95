"""Independent intruders (MODEL.md section 9): spacing study and the ``N >= log(alpha)/log(1-s)`` rule.

A line of TC intruders in the impacted row (``two_intruders``, ``layout =
line``). With ``T1`` the fraction one intruder transmits (``count = 1``: the
``single_intruder`` scene), two intruders act *independently* when their joint
transmission ``T12`` equals ``T1^2``: ``|T12 / T1^2 - 1| <= tol`` (default
``tol = 0.01``). The *independence spacing* of a study is the smallest spacing
from which every larger studied spacing satisfies this.

The prescription: if one intruder lets ``1 - s`` through (``s = 1 - T1``:
everything that does not continue down the impacted row, reflected energy
included), ``N`` independent intruders let ``(1 - s)^N`` through, so
``N = ceil(log(alpha) / log(1 - s))`` leave at most ``alpha``.
:func:`check_prescription` simulates lines of ``N`` and ``N - 1`` well
separated intruders to check both that ``N`` suffices and that ``N - 1`` does not.
"""
from __future__ import annotations

import math

from topopt_gran.errors import InputError
from topopt_gran.model.problem import build_problem
from topopt_gran.studies.forward import run_problem


def line_run(count: int, spacing: int = 10, integrator: str = "verlet", dt: float | None = None,
             **params) -> dict:
    """Outputs of ``two_intruders`` with ``count`` intruders in a line."""
    prob = build_problem("two_intruders", {"layout": "line", "count": count, "spacing": spacing, **params})
    return run_problem(prob, integrator=integrator, dt=dt)


def required_count(s: float, alpha: float) -> int:
    """Smallest ``N`` with ``(1 - s)^N <= alpha``: ``ceil(log(alpha) / log(1 - s))``."""
    if not (0.0 < s < 1.0):
        raise InputError(f"deflected fraction s={s} must lie in (0, 1)")
    if not (0.0 < alpha < 1.0):
        raise InputError(f"alpha={alpha} must lie in (0, 1)")
    x = math.log(alpha) / math.log(1.0 - s)
    n = math.ceil(x - 1e-12)
    return max(1, n)


def independence_study(spacings=(1, 2, 3, 4, 6, 8, 10, 12, 14), tol: float = 0.01, **kw) -> dict:
    """Joint transmission of two intruders against ``T1^2`` for each spacing."""
    T1 = line_run(1, **kw)["partition"]["transmitted"]
    rows = []
    for sp in spacings:
        out = line_run(2, sp, **kw)
        T12 = out["partition"]["transmitted"]
        rows.append({"spacing": int(sp), "T12": T12, "product": T1**2, "rel_dev": T12 / T1**2 - 1.0,
                     "balance": out["partition_balance"], "wall_time_s": out["wall_time_s"]})
    ok = [abs(r["rel_dev"]) <= tol for r in rows]
    s_star = None
    for k in range(len(rows)):
        if all(ok[k:]):
            s_star = rows[k]["spacing"]
            break
    return {"T1": T1, "tol": tol, "rows": rows, "independent_spacing": s_star}


def check_prescription(alpha: float = 0.5, spacing: int = 10, T1: float | None = None, **kw) -> dict:
    """``N`` from the rule for ``s = 1 - T1``, and the simulated transmission of ``N`` and ``N - 1``."""
    if T1 is None:
        T1 = line_run(1, **kw)["partition"]["transmitted"]
    s = 1.0 - T1
    N = required_count(s, alpha)
    sim = {}
    for n in sorted({N - 1, N} - {0}):
        sim[n] = line_run(n, spacing, **kw)["partition"]["transmitted"]
    return {"alpha": alpha, "s": s, "T1": T1, "N": N, "spacing": spacing,
            "predicted": {n: (1.0 - s) ** n for n in sim}, "simulated": sim,
            "holds": sim[N] <= alpha and (N == 1 or sim[N - 1] > alpha)}
