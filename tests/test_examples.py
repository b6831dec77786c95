"""Every example in examples/ runs, as a user runs it, on a small setting, and its output is checked
(docs/tutorial.md walks through the first)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
CLI = [sys.executable, "-m", "topopt_gran.cli"]


def run(argv, cwd, timeout=300):
    r = subprocess.run(argv, capture_output=True, text=True, cwd=cwd, timeout=timeout,
                       env={**os.environ, "MPLBACKEND": "Agg"})
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def test_every_example_is_tested_here():
    tested = {"ptfe_chain.py", "linear_spring.py", "scipy_optimize.py", "dask_sweep.py", "paraview_screenshot.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} == tested


def test_own_problem_optimised_and_its_design_evaluated(tmp_path):
    """examples/ptfe_chain.py: the discrete search returns a 0/1 design that beats both benchmarks,
    and ``simulate --design`` gives back its objective."""
    problem = str(EXAMPLES / "ptfe_chain.py")
    sets = ["--set", "n=6", "--set", "t_end=1e-3"]
    run([*CLI, "optimize", problem, *sets, "--max-iter", "4", "--out", str(tmp_path / "run"), "--quiet"], tmp_path)
    r = json.loads((tmp_path / "run" / "result.json").read_text())
    assert r["optimizer"] == "discrete" and r["greyness"] == 0.0
    assert r["objective"] < min(r["benchmarks"].values()) and r["beats_benchmarks"]
    assert r["peak_unit"] == "J" and r["peak"] < min(r["benchmarks_peak"].values())
    for f in ("design.png", "design.vtu", "energy.png", "convergence.png", "series/series.pvd"):
        assert (tmp_path / "run" / f).is_file(), f
    s = json.loads(run([*CLI, "simulate", problem, *sets, "--design", str(tmp_path / "run" / "result.json"),
                        "--quiet"], tmp_path).stdout)
    assert s["objective"] == r["objective"] and s["peak"] == r["peak"]


def test_own_element_linear_spring_then_dashpot(tmp_path):
    """examples/linear_spring.py: elastic (e = 1), then with the built-in dashpot in parallel
    (e = exp(-zeta pi / sqrt(1 - zeta^2)))."""
    problem = str(EXAMPLES / "linear_spring.py")
    base = [*CLI, "simulate", problem, "--integrator", "verlet", "--dt", "1e-8", "--set", "t_end=1e-4", "--quiet"]
    elastic = json.loads(run(base, tmp_path).stdout)
    assert elastic["restitution"] == pytest.approx(1.0, abs=1e-6) and elastic["energy_drift"] < 1e-6
    damped = json.loads(run([*base, "--set", "c=100"], tmp_path).stdout)
    assert damped["restitution"] == pytest.approx(damped["restitution_closed_form"], rel=1e-4)
    assert 0.7 < damped["restitution"] < 0.9 and damped["dissipated_energy"] > 0


def test_scipy_drives_the_reduced_problem(tmp_path):
    """examples/scipy_optimize.py: L-BFGS-B with the adjoint gradient lowers the objective."""
    out = json.loads(run([sys.executable, str(EXAMPLES / "scipy_optimize.py"), "--n", "6", "--t-end", "1e-3",
                          "--max-iter", "10"], tmp_path).stdout)
    assert out["f_final"] < 0.5 * out["f_start"] and out["peak_final_J"] < out["peak_start_J"]
    assert out["n_adjoint"] >= 1 and all(0.001 <= v <= 1.0 for v in out["x"])


def test_sweep_on_dask(tmp_path):
    """examples/dask_sweep.py: one row per intruder material on two Dask workers; a heavier, stiffer
    intruder scatters more of the pulse, so less is transmitted (tc < steel < brass < ptfe)."""
    out = json.loads(run([sys.executable, str(EXAMPLES / "dask_sweep.py"), "--size", "8", "--t-end", "4e-4",
                          "--out", str(tmp_path / "sw")], tmp_path).stdout)
    t = out["transmitted"]
    assert out["executor"] == "dask" and len(out["workers"]) == 2
    assert t["tc"] < t["steel"] < t["brass"] < t["ptfe"] < 1.0
    assert (tmp_path / "sw" / "sweep.png").is_file()
    assert json.loads((tmp_path / "sw" / "sweep.json").read_text())["plot"] == "partition.transmitted"


def _series(tmp_path):
    run([*CLI, "simulate", "single_intruder", "--set", "rows=8", "--set", "cols=8", "--set", "t_end=4e-4",
         "--vtk", str(tmp_path / "vtk"), "--vtk-every", "20", "--quiet"], tmp_path)
    return tmp_path / "vtk" / "series.pvd"


def _check_picture(png, info):
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[:2] == (600, 800)
    colours = np.unique((img[..., :3] * 255).astype(int).reshape(-1, 3), axis=0)
    assert len(colours) > 50  # spheres shaded and coloured, not a blank frame
    assert info["particles"] == 66 and info["time"] == pytest.approx(2e-4) and info["energy_max_J"] > 0


def test_paraview_screenshot_with_pyvista(tmp_path):
    """examples/paraview_screenshot.py under plain python (no ParaView): the same picture by pyvista."""
    pvd = _series(tmp_path)
    info = json.loads(run([sys.executable, str(EXAMPLES / "paraview_screenshot.py"), str(pvd),
                           str(tmp_path / "frame.png"), "--time", "2e-4"], tmp_path).stdout)
    assert info["engine"] == "pyvista"
    _check_picture(tmp_path / "frame.png", info)


@pytest.mark.skipif(shutil.which("pvpython") is None, reason="ParaView's pvpython is not installed")
def test_paraview_screenshot_with_pvpython(tmp_path):
    pvd = _series(tmp_path)
    display = [] if os.environ.get("DISPLAY") or shutil.which("xvfb-run") is None else ["xvfb-run", "-a"]
    r = run([*display, "pvpython", str(EXAMPLES / "paraview_screenshot.py"), str(pvd),
             str(tmp_path / "frame.png"), "--time", "2e-4"], tmp_path)
    info = json.loads(r.stdout.strip().splitlines()[-1])
    assert info["engine"] == "paraview"
    _check_picture(tmp_path / "frame.png", info)
