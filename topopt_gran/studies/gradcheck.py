"""The gradient check of a problem: the adjoint gradient against finite differences, a verdict,
and a Taylor test."""
from __future__ import annotations

import logging
import time
import warnings

import numpy as np
from tqdm.auto import tqdm

from topopt_gran.batch.differences import fd_derivative
from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError, TopoptGranWarning
from topopt_gran.io.files import load_design
from topopt_gran.studies.defaults import GRADCHECK_H, GRADCHECK_TOL
from topopt_gran.studies.postprocess import plain
from topopt_gran.studies.prepare import reduced_problem

log = logging.getLogger(__name__)


def gradcheck(problem: str, overrides: dict | None = None, integrator: str | None = None, n_check: int = 3,
              h: float = GRADCHECK_H, taylor_eps: float = 1e-2, taylor_halvings: int = 4, seed: int = 0,
              x=None, tol: float = GRADCHECK_TOL, progress: bool = False) -> dict:
    """Adjoint gradient vs finite differences on the ``n_check`` largest-|g| components, a verdict,
    and a Taylor test.

    ``x``: the design checked (an array, a ``.npy`` file or a ``result.json``; default the
    problem's start). FD (:func:`fd_derivative`): central where ``x_i +- h`` stays in the bounds,
    second-order one-sided at a bound (a 0/1 design is checked, not skipped). Relative error
    ``|g - fd| / max(|g|, |fd|)``; ``verdict`` is ``PASS`` if every checked component is within
    ``tol``, ``FAIL`` if one is not, ``INCONCLUSIVE`` (with a warning) if the gradient and the
    differences are zero at every checked component, which shows nothing (e.g. the wave does not
    reach the targets by ``t_end``). A check that can check no component is refused. Taylor test
    along a random direction ``d`` (scaled to stay in the bounds):
    ``r(eps) = |f(x + eps d) - f(x) - eps g.d|`` for ``eps = taylor_eps / 2^k``,
    ``k = 0..taylor_halvings``; the rates ``log2(r(eps) / r(eps/2))`` are ~2 where ``f`` is smooth
    (contacts opening and closing make it only C^1: see tests/test_adjoint.py).
    """
    _check_settings(n_check, h, tol, taylor_eps, taylor_halvings, seed)
    prob, rp = reduced_problem(problem, overrides, integrator)
    x = rp.x0.copy() if x is None else rp.param.check(load_design(x, rp.n, "--x"))
    t0 = time.perf_counter()
    f0 = rp.f(x)
    t_fwd = time.perf_counter() - t0
    t0 = time.perf_counter()
    g = rp.grad(x)
    t_adj = time.perf_counter() - t0
    t0 = time.perf_counter()
    bar = tqdm(total=n_check + taylor_halvings + 1, desc="gradcheck: finite differences, Taylor test",
               unit="check", disable=not progress, leave=False, mininterval=0)
    objective = lambda xs: rp.evaluate(xs)["objective"]  # noqa: E731  (forward only, no history)
    steps = _fd_steps(objective, rp, x, g, n_check, h, bar, resolution=FD_NOISE * abs(f0) / h)
    t_fd = time.perf_counter() - t0
    errors = [s["rel_error"] for s in steps if s["rel_error"] is not None]
    max_err = max(errors) if errors else None
    verdict, run_warnings = _verdict(steps, max_err, tol)
    bar.total = len(steps) + taylor_halvings + 1
    taylor, rates = _taylor_test(objective, rp, x, f0, g, taylor_eps, taylor_halvings, seed, bar)
    bar.close()
    out = {"problem": prob.name, "params": {k: plain(v) for k, v in prob.params.items()},
           "integrator": rp.integrator, "dt": rp.dt, "n": rp.n, "f": float(f0), "h": h, "tol": tol,
           "verdict": verdict, "max_rel_error": max_err, "n_checked": len(steps), "fd_steps": steps,
           "taylor": taylor, "rates": rates, "timings": {"forward": t_fwd, "adjoint": t_adj, "fd": t_fd}}
    if run_warnings:
        out["warnings"] = run_warnings
    return out


def _check_settings(n_check, h, tol, taylor_eps, taylor_halvings, seed) -> None:
    """Every setting of :func:`gradcheck` in its range, before the problem is built."""
    for label, value, kind, spec in (
            ("n_check", n_check, int, Param("gradient components checked (--n-check)", "", 1, 100_000)),
            ("h", h, float, Param("finite-difference step in design units (--h)", "", 0.0, 0.1, low_open=True)),
            ("tol", tol, float, Param("largest relative error that passes (--tol)", "", 0.0, 1.0, low_open=True)),
            ("taylor_eps", taylor_eps, float, Param("first Taylor step", "", 0.0, 1.0, low_open=True)),
            ("taylor_halvings", taylor_halvings, int, Param("Taylor step halvings", "", 1, 40)),
            ("seed", seed, int, Param("seed of the Taylor direction", "", 0, None))):
        check_arg(label, value, kind, spec)


#: A difference of f at step h cannot resolve a derivative below ~eps |f| / h (f's own rounding);
#: components whose gradient and difference are both below FD_NOISE times that are not judged.
FD_NOISE = 100 * np.finfo(float).eps


def _fd_steps(objective, rp, x, g, n_check: int, h: float, bar, resolution: float = 0.0) -> list[dict]:
    """The finite difference of each of the ``n_check`` largest-|g| components that has room for
    a stencil between its bounds, against the adjoint's; InputError if none has. A component whose
    adjoint and difference are both below ``resolution`` gets ``rel_error`` None and the reason."""
    steps = []
    for i in np.argsort(-np.abs(g)):
        if len(steps) >= n_check:
            break
        scheme, fd = fd_derivative(objective, x, int(i), h, rp.lower, rp.upper)
        if scheme is None:
            continue
        den = max(abs(g[i]), abs(fd))
        step = {"index": int(i), "x": float(x[i]), "scheme": scheme, "adjoint": float(g[i]), "fd": float(fd),
                "rel_error": float(abs(g[i] - fd) / den) if den > 0 else 0.0}
        if 0 < den < resolution:
            step["rel_error"] = None
            step["reason"] = (f"|adjoint| and |fd| below the differences' resolution 100 eps |f| / h = "
                              f"{resolution:.2e}: not judged")
        steps.append(step)
        log.info("gradcheck: x[%d] = %g: adjoint %.10g, %s difference %.10g, relative error %s", i, x[i],
                 g[i], scheme, fd, step["rel_error"])
        bar.update(1)
    if not steps:
        raise InputError(f"gradcheck checked no component: no design variable has room for a step of 2 h = "
                         f"{2 * h:g} between its bounds; use a smaller --h")
    return steps


def _verdict(steps: list[dict], max_err: float, tol: float) -> tuple[str, list[str]]:
    """``PASS`` / ``FAIL`` against ``tol``, or ``INCONCLUSIVE`` (warned) if every checked component is zero."""
    if all(s["rel_error"] is None or (s["adjoint"] == 0.0 and s["fd"] == 0.0) for s in steps):
        message = (f"gradcheck: the gradient and the finite differences are zero at all {len(steps)} "
                   "checked components (or below the differences' resolution), which checks nothing "
                   "(does the wave reach the targets by "
                   "t_end?); check another design (--x) or a longer t_end")
        warnings.warn(message, TopoptGranWarning, stacklevel=3)  # at gradcheck's caller
        return "INCONCLUSIVE", [message]
    return ("PASS" if max_err is not None and max_err <= tol else "FAIL"), []


def _taylor_test(objective, rp, x, f0: float, g, taylor_eps: float, taylor_halvings: int, seed: int, bar):
    """``({"eps", "remainder", "g_dot_d"}, rates)`` along a random direction scaled to stay in the bounds."""
    rng = np.random.default_rng(seed)
    d = rng.standard_normal(rp.n)
    room = np.where(d > 0, rp.upper - x, x - rp.lower)
    scale = min(1.0, float(np.min(room / (np.abs(d) * taylor_eps + 1e-300))))
    d *= scale
    gd = float(g @ d)
    eps_list = [taylor_eps / 2**k for k in range(taylor_halvings + 1)]
    rem = []
    for eps in eps_list:
        rem.append(abs(objective(np.clip(x + eps * d, rp.lower, rp.upper)) - f0 - eps * gd))
        bar.update(1)
    rates = [float(np.log2(a / b)) if a > 0 and b > 0 else None for a, b in zip(rem[:-1], rem[1:])]
    return {"eps": eps_list, "remainder": [float(r) for r in rem], "g_dot_d": gd}, rates
