"""Several optimisers on one problem, each in its own run directory, and the table comparing them."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.io.lock import RunLock
from topopt_gran.io.plots import plot_convergence
from topopt_gran.io.paths import check_output_dir
from topopt_gran.optim.state import load_state
from topopt_gran.studies.optimize import optimize
from topopt_gran.studies.prepare import checked_optimizer


def compare(problem: str, optimizers, overrides: dict | None = None, max_iter: int | None = None,
            seed: int | None = 0, out: str | os.PathLike = "out/compare", integrator: str | None = None,
            options: dict | None = None, progress: bool = True, resume: bool = False,
            overwrite: bool = False, pictures: bool = False) -> dict:
    """Run each optimiser on the same problem (``DIR/<name>``); write ``compare.md`` and ``convergence.png``.

    ``options``: ``{optimiser name: {option: value}}``. ``seed`` goes to the optimisers that
    draw random numbers. Every optimiser and its options are checked before the first runs.
    """
    if isinstance(optimizers, str):
        optimizers = [optimizers]
    if not isinstance(optimizers, (list, tuple)) or not all(isinstance(n, str) for n in optimizers):
        raise InputError(f"optimizers={optimizers!r}: give a list of optimiser names, e.g. ['ipopt', 'mma', 'bga']")
    optimizers = list(optimizers)
    if not optimizers or len(set(optimizers)) != len(optimizers):
        raise InputError(f"--optimizers {','.join(map(str, optimizers))}: give each optimiser once, e.g. ipopt,mma,bga")
    extra = sorted(set(options or {}) - set(optimizers))
    if extra:
        raise InputError(f"options for {', '.join(extra)}, which is not among --optimizers "
                         f"{','.join(optimizers)}: they would have no effect")
    seeds = {name: seed if checked_optimizer(name, (options or {}).get(name)).uses_seed else None
             for name in optimizers}
    out = Path(check_output_dir(out, "--out"))
    with RunLock(out):
        return _compare_locked(problem, optimizers, overrides, max_iter, seeds, out, integrator, options, progress,
                               resume, overwrite, pictures)


def _compare_locked(problem, optimizers, overrides, max_iter, seeds, out, integrator, options, progress, resume,
                    overwrite, pictures) -> dict:
    """:func:`compare` once its arguments are checked and ``out`` is locked."""
    results, cache = {}, {}
    for name in optimizers:
        results[name] = optimize(problem, name, overrides, max_iter=max_iter, seed=seeds[name], out=out / name,
                                 resume=resume, integrator=integrator, options=(options or {}).get(name),
                                 progress=progress, overwrite=overwrite, pictures=pictures, _cache=cache)
    histories = {}
    for name in optimizers:
        histories[name] = load_state(out / name)["history"]
    first = next(iter(results.values()))
    plot_convergence(out / "convergence.png", histories, benchmarks=first["benchmarks"], best_so_far=True,
                     title=f"{first['problem']}: optimisers compared")
    text = compare_markdown(results)
    (out / "compare.md").write_text(text)
    return {"results": results, "markdown": text, "files": {"md": str(out / "compare.md"),
                                                            "convergence": str(out / "convergence.png")}}


def compare_markdown(results: dict) -> str:
    """The side-by-side table of a comparison (one row per method, then the benchmarks)."""
    first = next(iter(results.values()))
    unit = f" ({first['peak_unit']})" if first.get("peak_unit") else ""
    params = ", ".join(f"{k}={v}" for k, v in first["params"].items())
    lines = [f"# {first['problem']}: optimisers compared", "",
             f"Problem parameters: {params}; integrator {first['integrator']}, dt = {first['dt']:g} s, "
             f"t_end = {first['t_end']:g} s, {first['n']} design variables.", "",
             "Fitness = objective of the returned design (minimised). Transient / adjoint analyses and wall "
             "time are those of the optimisation run (benchmarks and post-processing not counted). "
             "`rounded` = objective of the design rounded to 0/1 (the GA's designs already are).", "",
             f"| method | fitness | rounded | greyness | peak{unit} | peak (2 t_end){unit} | transient analyses | "
             "adjoint analyses | wall time (s) | iterations | status |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['objective']:.6g} | {r['objective_rounded']:.6g} | {r['greyness']:.3f} | "
                     f"{fmt(r['peak'])} | {fmt(r['peak_2x'])} | {r['n_forward']} | {r['n_adjoint']} | "
                     f"{r['wall_time_s']:.1f} | {r['n_iter']} | {r['status']} |")
    lines += ["", "Benchmark designs (same objective):", "", f"| design | fitness | peak{unit} | peak (2 t_end){unit} |",
              "|---|---|---|---|"]
    for k, v in first["benchmarks"].items():
        lines.append(f"| {k} | {v:.6g} | {fmt(first['benchmarks_peak'][k])} | "
                     f"{fmt(first['benchmarks_peak_2x'].get(k))} |")
    lines.append(f"| start design | {first['start']['objective']:.6g} | {fmt(first['start']['peak'])} | |")
    return "\n".join(lines) + "\n"


def fmt(v) -> str:
    """A number as ``%.4g``; a value the run could not measure (no peak declared) as n/a."""
    return f"{v:.4g}" if isinstance(v, (int, float)) and np.isfinite(v) else "n/a"
