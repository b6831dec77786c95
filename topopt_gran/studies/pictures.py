"""The pictures and ParaView files of an optimisation run's design."""
from __future__ import annotations

import warnings
from pathlib import Path

from topopt_gran.io.plots import plot_convergence, plot_peak_traces
from topopt_gran.io.render import render_design
from topopt_gran.io.vtk import write_design, write_series
from topopt_gran.studies.postprocess import design_legend, design_values


def write_pictures(out: Path, rp, x, history, result: dict, frames: dict) -> dict:
    """``design.vtu``, ``series/*.pvd`` (the design's transient over ``2 t_end`` for ParaView),
    ``design.png``, ``energy.png`` (the peak quantity against time over ``2 t_end``, design and
    benchmarks, ``t_end`` marked), ``convergence.png``; returns their paths."""
    sc = rp.scene.with_props(rp.props(x))
    dv = design_values(rp, x)
    targets = ["targets"] if "targets" in rp.scene.groups else []
    files = {"vtu": write_design(out / "design.vtu", sc, design=dv, targets=targets)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "pyvista cannot render off-screen": matplotlib is fine
        # a 3-D scene is drawn in perspective and cut through the impact axis (io/render.py), never flattened
        files["png"] = render_design(out / "design.png", sc, design_values=dv, targets=targets,
                                     legend=design_legend(rp))
    files["series"] = write_series(out / "series", sc, frames["t"], frames["u"], frames["v"], frames["energy"],
                                   frames["contact_force"], design=dv, targets=targets)
    cache = result["cache"]
    if rp.spec.peak is not None:
        files["energy"] = plot_peak_traces(
            out / "energy.png", cache["trace"], cache["traces"], t_end=rp.t_end,
            ylabel=f"{rp.spec.peak_label} ({rp.spec.peak_unit})",
            title=f"{rp.problem.name}: design ({result['optimizer']}) vs benchmarks")
    bench = {k + (" (infeasible)" if v["max_violation"] > 1e-6 else ""): v["criterion"]
             for k, v in cache["bench"].items()}
    ylabel = "f = plain peak x objective scale" if rp.criterion == "peak" else "f = objective"
    files["convergence"] = plot_convergence(out / "convergence.png", history, benchmarks=bench, logy=True,
                                            ylabel=ylabel, title=f"{rp.problem.name}: {result['optimizer']}, "
                                                                 f"minimising the {rp.criterion}")
    return files
