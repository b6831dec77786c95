"""Run a problem forward: observers from its analyses, the transient, the outputs."""
from __future__ import annotations

import os

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError
from topopt_gran.io.files import load_design
from topopt_gran.io.paths import check_output_dir
from topopt_gran.reduced.functional import start_design
from topopt_gran.responses.pnorm import PeakValue
from topopt_gran.solve.observers import Snapshots
from topopt_gran.solve.simulate import simulate


def check_vtk_args(vtk_dir, vtk_every, frames=None) -> None:
    """``vtk_every >= 1``, ``frames >= 1`` (if given) and a writable ``vtk_dir`` (if given), before the
    run (CLI: --vtk, --vtk-every, --frames)."""
    check_arg("--vtk-every", vtk_every, int, Param("steps between frames of the series", "steps", 1), sep=" ")
    if frames is not None:
        check_arg("--frames", frames, int, Param("frame pictures of the series", "frames", 1, 1000), sep=" ")
    if vtk_dir is not None:
        if not isinstance(vtk_dir, (str, os.PathLike)):
            raise InputError(f"vtk_dir={vtk_dir!r} is a {type(vtk_dir).__name__}; give a path (str or pathlib.Path)")
        check_output_dir(vtk_dir, "--vtk")


class DesignEvaluation:
    """What a forward run reports of an optimisation problem at a design ``x``: the objective (as
    the optimisers see it), its parts per target, the plain peak, each target's peak, the
    constraints. Observers to add to the run; :meth:`result` after it."""

    UNITS = {"energy": "J", "force": "N"}

    def __init__(self, problem, design=None, source: str | None = None):
        spec = problem.optimization
        self.spec, self.param = spec, spec.parametrisation
        if design is None:
            x, self.source = start_design(spec), "the problem's start design (x0)"
        else:
            x = load_design(design, self.param.n_var, "--design")
            self.source = source or (os.fspath(design) if isinstance(design, (str, os.PathLike)) else "given")
        self.x = self.param.check(x)
        self.props = self.param.props(self.x, problem.scene.props)
        self.response = spec.objective()
        self.peak = spec.peak() if spec.peak is not None else None

        self.targets = [(t.name or f"target{k}", t.quantity.kind, PeakValue(t.quantity))
                        for k, t in enumerate(spec.objective().targets)]
        self.observers = [self.response] + ([self.peak] if self.peak else []) + [pv for *_, pv in self.targets]

    def result(self) -> dict:
        spec, x = self.spec, self.x
        penalty = spec.penalty.value(x) if spec.penalty is not None else 0.0
        out = {"design": {"source": self.source, "n": int(self.param.n_var), "x": x},
               "objective": self.response.value() * spec.objective_scale + penalty,
               "objective_parts": self.response.parts(),
               "targets": {name: {"peak": pv.result()["peak"], "unit": self.UNITS.get(kind, "")}
                           for name, kind, pv in self.targets}}
        if self.peak is not None:
            out.update(peak=self.peak.result()["peak"], peak_unit=spec.peak_unit, peak_quantity=spec.peak_label)
        cons = {c.name: {"value": float(c.value(x)), "lower": float(c.lower), "upper": float(c.upper)}
                for c in spec.constraints}
        if cons:
            out["constraints"] = cons
            out["constraint_violation"] = max(max(0.0, v["lower"] - v["value"], v["value"] - v["upper"])
                                              for v in cons.values())
        return out


def run_problem(problem, integrator: str = "newmark", dt: float | None = None, t_end: float | None = None,
                progress: bool = False, vtk_dir: str | None = None, vtk_every: int = 10,
                integrator_options: dict | None = None, design=None, frame_pictures: int | None = None) -> dict:
    """Simulate ``problem`` and return the run summary merged with the analyses' outputs.

    An optimisation problem runs at ``design`` (an array, a ``.npy`` file or a ``result.json``;
    default its start design) and reports what :class:`DesignEvaluation` says of it. ``frame_pictures``:
    also draw that many frames of the VTK series (``io.render.render_frames``).
    """
    check_vtk_args(vtk_dir, vtk_every, frame_pictures)
    if design is not None and problem.optimization is None:
        raise InputError(f"--design: problem {problem.name!r} declares no design (no OptimizationSpec), so a "
                         "design vector means nothing to it; drop --design")
    evaluation = DesignEvaluation(problem, design) if problem.optimization is not None else None
    props = None if evaluation is None else evaluation.props
    per_analysis = problem.observers()
    flat = [o for group in per_analysis for o in group]
    snaps = Snapshots(vtk_every) if vtk_dir else None
    run = simulate(problem.scene, problem.t_end if t_end is None else t_end, integrator, dt,
                   observers=flat + (evaluation.observers if evaluation else []) + ([snaps] if snaps else []),
                   progress=progress, integrator_options=integrator_options, props=props)
    out = {"problem": problem.name, "params": problem.params, **run.summary()}
    if integrator_options:  # what ran, where it is not the integrator's defaults (absent otherwise)
        out["integrator_options"] = dict(integrator_options)
    out.update(problem.analyse(run, per_analysis))
    if evaluation is not None:
        out.update(evaluation.result())
    if snaps is not None:
        from topopt_gran.io.vtk import write_series  # meshio only when a VTK series is asked for

        frames = snaps.result()
        scene = problem.scene if props is None else problem.scene.with_props(props)
        values = None if evaluation is None else evaluation.param.particle_values(evaluation.x, scene.n)
        out["vtk"] = write_series(vtk_dir, scene, frames["t"], frames["u"], frames["v"],
                                  frames["energy"], frames["contact_force"], design=values)
        if frame_pictures:
            from topopt_gran.io.render import render_frames  # matplotlib / pyvista only when asked

            out["frames"] = render_frames(vtk_dir, scene, frames, frame_pictures)
    return out
