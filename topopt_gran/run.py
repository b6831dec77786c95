"""Run a problem forward: observers from its analyses, the transient, the outputs."""
from __future__ import annotations

import os

from .errors import InputError
from .observers import Snapshots
from .simulate import simulate


def check_vtk_args(vtk_dir, vtk_every) -> None:
    """``vtk_every >= 1`` and a writable ``vtk_dir`` (if given), before the run (CLI: --vtk, --vtk-every)."""
    from .checks import Param, check_arg
    from .validation import check_output_dir

    check_arg("--vtk-every", vtk_every, int, Param("steps between frames of the series", "steps", 1), sep=" ")
    if vtk_dir is not None:
        if not isinstance(vtk_dir, (str, os.PathLike)):
            raise InputError(f"vtk_dir={vtk_dir!r} is a {type(vtk_dir).__name__}; give a path (str or pathlib.Path)")
        check_output_dir(vtk_dir, "--vtk")


def run_problem(problem, integrator: str = "newmark", dt: float | None = None, t_end: float | None = None,
                progress: bool = False, vtk_dir: str | None = None, vtk_every: int = 10,
                integrator_options: dict | None = None) -> dict:
    """Simulate ``problem`` and return the run summary merged with the analyses' outputs."""
    check_vtk_args(vtk_dir, vtk_every)
    per_analysis = problem.observers()
    flat = [o for group in per_analysis for o in group]
    snaps = Snapshots(vtk_every) if vtk_dir else None
    run = simulate(problem.scene, problem.t_end if t_end is None else t_end, integrator, dt,
                   observers=flat + ([snaps] if snaps else []), progress=progress,
                   integrator_options=integrator_options)
    out = {"problem": problem.name, "params": problem.params, **run.summary()}
    out.update(problem.analyse(run, per_analysis))
    if snaps is not None:
        from .export.vtk import write_series

        frames = snaps.result()
        out["vtk"] = write_series(vtk_dir, problem.scene, frames["t"], frames["u"], frames["v"],
                                  frames["energy"], frames["contact_force"])
    return out
