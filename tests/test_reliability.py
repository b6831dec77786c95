"""Reliability: bad input gets one clear message before any simulation; long runs lose nothing.

Part 1 (``BAD_INPUTS``): every bad input of issue 9 through ``topopt_gran.cli.main``
(exit status 2, one line on stderr, no traceback) or, for inputs that only
exist in the Python API (a design vector, a material), through the API
(``InputError``). ``benchmarks/reliability_table.py`` runs the same cases and
prints the table of docs/reliability.md.

Part 2 (fault injection) on a tiny granular optimisation (``hex_min_end``,
k = 3, 11 design variables, 200 Newmark steps): SIGKILL and SIGINT of a
``topopt-gran optimize`` subprocess and ``--resume`` to the same result as an
uninterrupted run (breeder GA: resume is exact); a ConvergenceError inside the
objective at one design (gradient optimiser stops with the last good design,
the GA goes on); a full disk (a mocked ``fsync`` raising ENOSPC) while the
state is saved.
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from topopt_gran.cli import main
from topopt_gran.errors import ConvergenceError, InputError, OutputError, TopoptGranError

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / ".venv" / "bin" / "topopt-gran"

# ------------------------------------------------------------------ fixtures written to disk
BAD_SCENE_MODULE = '''
"""A 3-bead chain broken on purpose: ``build(case=...)`` (test fixture)."""
import numpy as np
from topopt_gran import lattice
from topopt_gran.materials import BEAD_RADIUS
from topopt_gran.problem import Problem


def build(case: str = "ok", t_end: float = 1e-4):
    sc = lattice.build_scene(lattice.chain_layout(3, BEAD_RADIUS, "steel"))
    sc.velocity0[0, 0] = 0.1
    p, c = sc.props, sc.elements["contacts"]
    if case == "overlap":
        sc.X[1, 0] -= 1e-5
    elif case == "detached":
        sc.X[2, 0] += 1e-4
    elif case == "radius":
        p.R[1] = 0.0
    elif case == "mass":
        p.rho[1] = -1.0
    elif case == "modulus":
        p.E[2] = 0.0
    elif case == "nu_high":
        p.nu[0] = 0.5
    elif case == "nu_low":
        p.nu[0] = -1.2
    elif case == "empty_group":
        sc.groups["targets"] = np.array([], dtype=int)
    elif case == "nan_position":
        sc.X[0, 0] = np.nan
    elif case == "wrong_shape_props":
        p.R = p.R[:2]
    elif case == "wrong_shape_velocity":
        sc.velocity0 = np.zeros(3)
    elif case == "wrong_shape_element_data":
        c.data["e"] = c.data["e"][:1]
    elif case == "string_props":
        p.E = np.array(["steel"] * 3, dtype=object)
    elif case == "node_out_of_range":
        c.nodes[0, 1] = 7
    elif case == "int_arrays":  # not an error: converted to float64
        p.E = np.full(3, 193_000_000_000, dtype=np.int64)
        c.data["delta0"] = np.zeros(2, dtype=np.int64)
        c.data["e"] = [[1, 0], [1, 0]]
    return Problem("bad_scene", sc, t_end)
'''

MODULES = {
    "bad_scene.py": BAD_SCENE_MODULE,
    "no_build.py": "x = 1\n",
    "syntax_error.py": "def build(:\n",
    "import_error.py": "import not_a_module_xyz\n\ndef build():\n    pass\n",
    "build_raises.py": "def build(n: int = 1):\n    raise ValueError('boom')\n",
    "returns_none.py": "def build(n: int = 1):\n    return None\n",
}

HEX = {"k": "3", "t_end": "4e-4", "dt": "2e-6"}  # 11 design variables, 200 Newmark steps


def sets(ov: dict) -> list[str]:
    return [a for k, v in ov.items() for a in ("--set", f"{k}={v}")]


def make_fixtures(tmp: Path) -> dict:
    """Files the bad-input cases refer to; returns the ``{name}`` substitutions."""
    tmp.mkdir(parents=True, exist_ok=True)
    for name, text in MODULES.items():
        (tmp / name).write_text(text)
    (tmp / "a_file").write_text("a regular file, not a directory\n")
    run = tmp / "run_hex_min_end"
    if not (run / "state.json").exists():
        from topopt_gran.cli_optimize import optimize

        optimize("hex_min_end", "bga", dict(HEX, t_end="1e-4"), max_iter=0, seed=0, out=run,
                 options={"population": 2}, progress=False, pictures=False)
    return {"tmp": str(tmp), "file": str(tmp / "a_file"), "run": str(run)}


# ------------------------------------------------------------------ API cases
def _rp():
    from topopt_gran.cli_optimize import reduced_problem

    return reduced_problem("hex_min_end", HEX)[1]


def design_wrong_length(tmp):
    _rp().f(np.full(5, 0.5))


def design_nan(tmp):
    rp = _rp()
    x = rp.x0.copy()
    x[3] = np.nan
    rp.f(x)


def design_out_of_bounds(tmp):
    rp = _rp()
    x = rp.x0.copy()
    x[2] = 1.5
    rp.grad(x)


def empty_target_in_objective(tmp):
    from topopt_gran.problem import build_problem
    from topopt_gran.reduced import ReducedProblem
    from topopt_gran.responses import NestedPNorm, ParticleEnergy, Target

    prob = build_problem("hex_min_end", HEX)
    prob.optimization.objective = lambda: NestedPNorm([Target(ParticleEnergy(np.array([], dtype=int)))])
    ReducedProblem(prob)


def material_poisson(tmp):
    from topopt_gran.materials import Material

    Material("rubber", rho=1100.0, E=0.01e9, nu=0.5)


def material_modulus(tmp):
    from topopt_gran.materials import Material

    Material("foam", rho=30.0, E=-1.0, nu=0.3)


def simulate_int_and_list_arrays(tmp):
    """Not an error: int-typed arrays and lists are converted before numba sees them."""
    sys.path.insert(0, str(tmp))
    try:
        import bad_scene
    finally:
        sys.path.remove(str(tmp))
    from topopt_gran.simulate import simulate

    a = simulate(bad_scene.build("int_arrays").scene, 2e-5, "verlet", 1e-8)
    b = simulate(bad_scene.build("ok").scene, 2e-5, "verlet", 1e-8)
    assert np.allclose(a.final_state.u, b.final_state.u, rtol=1e-12, atol=0)
    return "runs; arrays converted to float64 (same result as the float scene)"


def simulate_with_bad_design_props(tmp):
    from topopt_gran.simulate import simulate

    rp = _rp()
    props = rp.props(rp.x0)
    props.E[4] = -props.E[4]
    simulate(rp.scene, 1e-5, "newmark", 1e-6, props=props)


# ------------------------------------------------------------------ the cases
#: (name, what the user did, CLI argv or API function, regex the message must match)
BAD_INPUTS = [
    ("overlap", "particles overlapping where contact is expected",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=overlap"],
     r"particles 0 and 1 are declared in contact but overlap by 1\.000e-05 m"),
    ("detached", "particles detached where contact is expected",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=detached"],
     r"particles 1 and 2 are declared in contact but are detached by 1\.000e-04 m"),
    ("radius", "non-positive radius", ["simulate", "{tmp}/bad_scene.py", "--set", "case=radius"],
     r"particle 1: R=0\.0 must be positive \(radius\)"),
    ("mass", "non-positive mass (density)", ["simulate", "{tmp}/bad_scene.py", "--set", "case=mass"],
     r"particle 1: rho=-1\.0 must be positive \(density; the mass"),
    ("modulus", "non-positive Young's modulus", ["simulate", "{tmp}/bad_scene.py", "--set", "case=modulus"],
     r"particle 2: E=0\.0 must be positive \(Young's modulus\)"),
    ("nu_high", "Poisson ratio 0.5", ["simulate", "{tmp}/bad_scene.py", "--set", "case=nu_high"],
     r"particle 0: Poisson ratio nu=0\.5 must lie in \(-1, 0\.5\)"),
    ("nu_low", "Poisson ratio -1.2", ["simulate", "{tmp}/bad_scene.py", "--set", "case=nu_low"],
     r"particle 0: Poisson ratio nu=-1\.2 must lie in \(-1, 0\.5\)"),
    ("material_poisson", "a Material with nu = 0.5 (API)", material_poisson,
     r"material 'rubber': Poisson ratio nu=0\.5 must lie in \(-1, 0\.5\)"),
    ("material_modulus", "a Material with E < 0 (API)", material_modulus,
     r"material 'foam': Young's modulus E=-1\.0 must be positive"),
    ("unknown_material", "unknown material", ["simulate", "chain_1d", "--set", "material=unobtainium"],
     r"--set material='unobtainium' is out of range: material takes one of brass, delrin, ptfe, steel, tc"),
    ("unknown_problem", "unknown problem name", ["simulate", "chian_1d"],
     r"unknown problem 'chian_1d'; known problems: .*chain_1d.*hex_min_end"),
    ("unknown_set_key", "unknown --set key", ["simulate", "chain_1d", "--set", "nbeads=5"],
     r"problem 'chain_1d' has no parameter 'nbeads'; its parameters: n=20"),
    ("wrong_type", "--set value of the wrong type", ["simulate", "chain_1d", "--set", "n=twenty"],
     r"--set n=twenty: expected a value of type int \(default 20\)"),
    ("set_without_eq", "--set without '='", ["simulate", "chain_1d", "--set", "n"],
     r"--set 'n': use key=value"),
    ("design_length", "design vector of the wrong length (API)", design_wrong_length,
     r"design vector has shape \(5,\); this problem has 11 design variables"),
    ("design_bounds", "design variable outside its bounds (API)", design_out_of_bounds,
     r"design variable 2 = 1\.5 is outside \[0\.001, 1\] \(1 out of bounds\); clip it"),
    ("design_nan", "design vector with NaN (API)", design_nan,
     r"design variable 3 is nan \(1 non-finite\); give finite values"),
    ("design_props", "a design's props with E < 0 passed to simulate (API)", simulate_with_bad_design_props,
     r"particle \d+: E=-.* must be positive \(Young's modulus\)"),
    ("empty_group", "empty target group", ["simulate", "{tmp}/bad_scene.py", "--set", "case=empty_group"],
     r"particle group 'targets' is empty; give it at least one particle"),
    ("empty_target", "objective over an empty target (API)", empty_target_in_objective,
     r"problem 'hex_min_end', objective: an energy target needs at least one particle; check"),
    ("t_end_zero", "t_end = 0", ["simulate", "chain_1d", "--t-end", "0"],
     r"t_end=0\.0 must be a positive time in seconds"),
    ("t_end_negative", "t_end < 0 (--set)", ["simulate", "chain_1d", "--set", "t_end=-1e-3"],
     r"--set t_end=-0\.001 is out of range: t_end takes float in \(0, 10\] s"),
    ("t_end_optimize", "t_end = 0 for an optimisation",
     ["optimize", "hex_min_end", "--set", "k=3", "--set", "t_end=0", "--optimizer", "bga",
      "--out", "{tmp}/never"],
     r"--set t_end=0\.0 is out of range: t_end takes float in \(0, 10\] s"),
    ("dt_zero", "dt = 0", ["simulate", "chain_1d", "--dt", "0"],
     r"dt=0\.0 must be a positive time step in seconds"),
    ("dt_negative", "dt < 0 for an optimisation",
     ["optimize", "hex_min_end", "--set", "k=3", "--set", "dt=-1e-6", "--optimizer", "mma",
      "--out", "{tmp}/never"],
     r"--set dt=-1e-06 is out of range: dt takes float in \(0, 0\.001\] s"),
    ("dt_nan", "dt = nan", ["simulate", "chain_1d", "--dt", "nan"],
     r"dt=nan must be a positive time step in seconds"),
    ("dt_gt_t_end", "dt > t_end", ["simulate", "chain_1d", "--dt", "1e-3", "--t-end", "1e-4"],
     r"dt=0\.001 is larger than t_end=0\.0001; use dt <= t_end"),
    ("resume_other_params", "resume a directory of the same problem with other parameters",
     ["optimize", "hex_min_end", *sets(dict(HEX, t_end="1e-4", v0="0.2")), "--optimizer", "bga",
      "--population", "2", "--max-iter", "1", "--out", "{run}", "--resume"],
     r"cannot resume .*state\.json: it belongs to problem '[0-9a-f]+', but this problem is "
     r"'[0-9a-f]+' \(params\.v0: saved '0\.155' vs now '0\.2'\)"),
    ("resume_other_problem", "resume a directory of another problem",
     ["optimize", "hex_min_center", *sets(dict(HEX, t_end="1e-4")), "--optimizer", "bga",
      "--population", "2", "--max-iter", "1", "--out", "{run}", "--resume"],
     r"cannot resume .*problem: saved 'hex_min_end' vs now 'hex_min_center'"),
    ("resume_other_optimizer", "resume a directory with another optimiser",
     ["optimize", "hex_min_end", *sets(dict(HEX, t_end="1e-4")), "--optimizer", "mma",
      "--max-iter", "1", "--out", "{run}", "--resume"],
     r"written by optimiser 'bga', not 'mma'; resume with --optimizer bga"),
    ("resume_nothing", "--resume of an empty directory",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--out", "{tmp}/empty_run", "--resume"],
     r"nothing to resume in .*empty_run: it has no state\.json"),
    ("no_overwrite", "a fresh run into a directory that holds a run",
     ["optimize", "hex_min_end", *sets(dict(HEX, t_end="1e-4")), "--optimizer", "bga",
      "--population", "2", "--out", "{run}"],
     r"already holds the state of an optimisation run \(state\.json\); pass --resume"),
    ("json_under_file", "--json under a regular file",
     ["simulate", "chain_1d", "--json", "{file}/out.json"],
     r"output file '.*a_file/out\.json' cannot be written \(.*a_file is a file, not a directory\)"),
    ("vtk_under_file", "--vtk under a regular file", ["simulate", "chain_1d", "--vtk", "{file}/vtk"],
     r"output directory '.*a_file/vtk' cannot be written \(.*a_file is a file, not a directory\)"),
    ("out_under_file", "optimize --out under a regular file",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--out", "{file}/run"],
     r"output directory .*a_file/run cannot be written \(.*a_file is a file, not a directory\); "
     r"choose a writable directory with --out"),
    ("compare_out_is_file", "compare --out is a regular file",
     ["compare", "hex_min_end", "--set", "k=3", "--optimizers", "bga", "--out", "{file}"],
     r"output directory '.*a_file' cannot be written \(it is a file, not a directory\)"),
    ("gradcheck_json", "gradcheck --json under a regular file",
     ["gradcheck", "hex_min_end", "--set", "k=3", "--json", "{file}/g.json"],
     r"output file .* cannot be written \(.*a_file is a file, not a directory\)"),
    ("vtk_every", "--vtk-every 0", ["simulate", "chain_1d", "--vtk", "{tmp}/vtk", "--vtk-every", "0"],
     r"--vtk-every 0 is out of range: vtk-every takes int in \[1, inf\) steps"),
    ("module_missing", "problem module path that does not exist", ["simulate", "{tmp}/nope.py"],
     r"problem module file '.*nope\.py' does not exist"),
    ("module_no_build", "problem module without build()", ["simulate", "{tmp}/no_build.py"],
     r"problem module '.*no_build\.py' defines no build\(\*\*params\) function"),
    ("module_syntax", "problem module with a syntax error", ["simulate", "{tmp}/syntax_error.py"],
     r"problem module '.*syntax_error\.py' has a syntax error at line 1"),
    ("module_import", "problem module whose import fails", ["simulate", "{tmp}/import_error.py"],
     r"failed to import: ModuleNotFoundError: No module named 'not_a_module_xyz' \(at .*import_error\.py:1\)"),
    ("module_build_raises", "build() raises", ["simulate", "{tmp}/build_raises.py"],
     r"build\(\) raised ValueError: boom \(at .*build_raises\.py:2\)"),
    ("module_returns_none", "build() returns no Problem", ["simulate", "{tmp}/returns_none.py"],
     r"build\(\) returned NoneType, not a topopt_gran\.problem\.Problem"),
    ("nan_position", "NaN particle position", ["simulate", "{tmp}/bad_scene.py", "--set", "case=nan_position"],
     r"particle 0: position \[nan, 0\.0\] is not finite"),
    ("shape_props", "props array of the wrong length",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=wrong_shape_props"],
     r"particle property R \(radius R\) has shape \(2,\), expected \(3,\)"),
    ("shape_velocity", "velocity0 of the wrong shape",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=wrong_shape_velocity"],
     r"initial velocity velocity0 has shape \(3,\), expected \(3, 2\)"),
    ("shape_element_data", "element data of the wrong shape (would read past the array in numba)",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=wrong_shape_element_data"],
     r"element group 'contacts' data 'e' has shape \(1, 2\), expected \(2, 2\); give one row of 2 per element"),
    ("string_props", "non-numeric props (numba TypingError before)",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=string_props"],
     r"particle property E \(Young's modulus E\) has dtype object, not numbers"),
    ("node_index", "element node index out of range",
     ["simulate", "{tmp}/bad_scene.py", "--set", "case=node_out_of_range"],
     r"element group 'contacts' \(hertz_sphere\) nodes refers to particle 7, but there are particles 0\.\.2"),
    ("int_arrays", "int-typed arrays and lists in a scene (API)", simulate_int_and_list_arrays, None),
]


def run_case(case, subs: dict) -> tuple[int, str]:
    """Run one bad-input case; return (exit status or 0 for API, the message)."""
    name, _, spec, _ = case
    if callable(spec):
        try:
            out = spec(Path(subs["tmp"]))
        except TopoptGranError as exc:
            return 2, str(exc)
        return 0, out or ""
    argv = [a.format(**subs) for a in spec]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(argv)
    return rc, err.getvalue()


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    return make_fixtures(tmp_path_factory.mktemp("bad_inputs"))


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_gets_one_clear_message(case, fixtures):
    name, _, spec, pattern = case
    t0 = time.perf_counter()
    rc, msg = run_case(case, fixtures)
    assert time.perf_counter() - t0 < 10  # refused up front, not after a run
    if pattern is None:  # not an error
        assert rc == 0
        return
    import re

    assert rc == 2, msg
    assert "Traceback" not in msg
    if not callable(spec):
        lines = msg.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("topopt-gran: error: "), msg
    assert re.search(pattern, msg), msg


def test_bad_input_raises_before_any_output(fixtures):
    """A refused optimisation leaves no run directory behind (t_end and dt are checked first)."""
    assert not os.path.exists(os.path.join(fixtures["tmp"], "never"))


def test_api_errors_are_input_errors(fixtures):
    for fn in (design_wrong_length, design_nan, design_out_of_bounds, empty_target_in_objective):
        with pytest.raises(InputError):
            fn(Path(fixtures["tmp"]))


def test_cli_subprocess_exits_2_with_one_line_and_no_traceback(fixtures):
    for argv in (["simulate", "chian_1d"], ["simulate", f"{fixtures['tmp']}/bad_scene.py", "--set",
                                              "case=wrong_shape_element_data"]):
        p = subprocess.run([str(CLI), *argv], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("topopt-gran: error: ") and "Traceback" not in p.stderr
    env = dict(os.environ, TOPOPT_GRAN_DEBUG="1")  # the debug switch shows the traceback too
    p = subprocess.run([str(CLI), "simulate", f"{fixtures['tmp']}/build_raises.py"], capture_output=True,
                       text=True, timeout=120, env=env)
    assert p.returncode == 2 and "Traceback" in p.stderr and "ValueError: boom" in p.stderr


# ================================================================== fault injection
GA = dict(population=6, max_iter=8, seed=3)
DRIVER = '''
"""``topopt-gran`` with slowed evaluations and no pictures (test driver)."""
import sys, time
import topopt_gran.cli_optimize as co
import topopt_gran.reduced as red

_evaluate = red.ReducedProblem.evaluate


def slow(self, x, **kw):
    time.sleep(0.15)
    return _evaluate(self, x, **kw)


red.ReducedProblem.evaluate = slow
co.write_pictures = lambda *a, **k: {}
from topopt_gran.cli import main

sys.exit(main(sys.argv[1:]))
'''


def ga_argv(out) -> list[str]:
    return ["optimize", "hex_min_end", *sets(HEX), "--optimizer", "bga", "--population",
            str(GA["population"]), "--max-iter", str(GA["max_iter"]), "--seed", str(GA["seed"]),
            "--out", str(out), "--quiet"]


def ga_run(out, resume=False, max_iter=None):
    from topopt_gran.cli_optimize import optimize

    return optimize("hex_min_end", "bga", HEX, max_iter=max_iter or GA["max_iter"], seed=GA["seed"],
                    out=out, resume=resume, options={"population": GA["population"]}, progress=False,
                    pictures=False)


def same_run(a: dict, b: dict) -> bool:
    """Same design, objective, counts and history (wall times aside)."""
    strip = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in a["history"]], \
        [{k: v for k, v in r.items() if k != "wall_time_s"} for r in b["history"]]
    return (a["x"] == b["x"] and a["objective"] == b["objective"] and a["n_forward"] == b["n_forward"]
            and a["n_iter"] == b["n_iter"] and strip[0] == strip[1])


def with_history(result: dict, out: Path) -> dict:
    from topopt_gran.optim.state import load_state

    return dict(result, history=load_state(out)["history"])


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    return with_history(ga_run(out), out)


def _start(tmp_path, out):
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    return subprocess.Popen([sys.executable, str(driver), *ga_argv(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _wait_for_iteration(proc, out: Path, iteration: int, timeout=60.0) -> dict:
    """Poll state.json until it records ``iteration``; return it (the process still runs)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        try:
            state = json.loads((out / "state.json").read_text())
        except (OSError, json.JSONDecodeError):  # not there yet (it is never torn)
            time.sleep(0.02)
            continue
        if state["iteration"] >= iteration:
            return state
        time.sleep(0.02)
    proc.kill()
    raise AssertionError("the run did not reach the iteration in time")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_killed_optimisation_resumes_to_the_uninterrupted_result(tmp_path, uninterrupted, sig):
    out = tmp_path / "run"
    proc = _start(tmp_path, out)
    _wait_for_iteration(proc, out, 2)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    state = json.loads((out / "state.json").read_text())  # parses: never a torn file
    assert 2 <= state["iteration"] < GA["max_iter"]
    assert not [f for f in os.listdir(out) if f.startswith(".")]  # no temporary file left
    if sig == signal.SIGINT:
        assert proc.returncode == 130 and "Traceback" not in stderr
        assert stderr.strip().endswith(f"topopt-gran: interrupted; {out} holds the last completed iteration: "
                                       "continue with --resume"), stderr
        assert state["status"] == "interrupted"
    else:
        assert proc.returncode == -signal.SIGKILL and state["status"] == "running"
    resumed = with_history(ga_run(out, resume=True), out)
    assert same_run(resumed, uninterrupted)


def _optimizer_run(out, name, max_iter, resume=False):
    from topopt_gran.cli_optimize import optimize

    return optimize("hex_min_end", name, HEX, max_iter=max_iter, out=out, progress=False, resume=resume,
                    pictures=False, seed=GA["seed"] if name == "bga" else None,
                    options={"population": GA["population"]} if name == "bga" else None)


def test_crash_in_objective_stops_gradient_run_with_last_good_design(tmp_path, monkeypatch):
    import topopt_gran.reduced as red

    f = red.ReducedProblem.f
    seen = []

    def newton_fails_at_third_design(self, x):
        seen.append(np.array(x, dtype=float))
        if len(seen) == 3:
            raise ConvergenceError("newmark: Newton did not converge at t = 1.2e-04 s (injected)")
        return f(self, x)

    monkeypatch.setattr(red.ReducedProblem, "f", newton_fails_at_third_design)
    out = tmp_path / "mma"
    res = _optimizer_run(out, "mma", 10)
    assert res["status"].startswith("failed: ConvergenceError: newmark: Newton did not converge")
    failed = json.loads((out / "failed_design.json").read_text())
    assert failed["during"] == "objective" and "ConvergenceError" in failed["error"]
    np.testing.assert_array_equal(failed["x"], seen[2])  # the design that failed is saved
    state = json.loads((out / "state.json").read_text())
    assert state["status"].startswith("failed:")
    np.testing.assert_array_equal(res["x"], state["x_current"])  # the last good design
    assert state["history"][-1]["objective"] == res["objective"] and np.isfinite(res["objective"])
    assert not any(np.array_equal(res["x"], s) for s in seen[2:])
    monkeypatch.undo()  # the failure was transient: the directory resumes
    again = _optimizer_run(out, "mma", 6, resume=True)
    assert again["n_iter"] == 6 > state["iteration"] and np.isfinite(again["objective"])
    assert again["status"] == "max_iter"


def test_crash_in_objective_at_one_design_ga_goes_on(tmp_path, monkeypatch):
    import topopt_gran.reduced as red

    real = red.simulate
    calls, bad = [], {}

    def fails_at_one_design(scene, *a, props=None, **kw):
        """Newton fails at the 3rd design simulated, and at it again whenever it comes back."""
        key = (props if props is not None else kw["system"].props).E.tobytes()
        calls.append(key)
        if len(calls) == 3:
            bad["key"] = key
        if key == bad.get("key"):
            raise ConvergenceError("newmark: Newton did not converge (injected at one design)")
        return real(scene, *a, props=props, **kw)

    monkeypatch.setattr(red, "simulate", fails_at_one_design)
    out = tmp_path / "ga"
    res = _optimizer_run(out, "bga", 4)
    assert res["status"] == "max_iter" and res["n_iter"] == 4 and np.isfinite(res["objective"])
    failed = json.loads((out / "failed_design.json").read_text())
    assert "injected at one design" in failed["error"] and failed["last_completed_iteration"] == 0
    state = json.loads((out / "state.json").read_text())
    archive = state["optimizer_state"]["archive"]
    assert sum(v[0] == "inf" for v in archive.values()) == 1  # that design only, with fitness inf
    assert len(archive) > 6 and calls.count(bad["key"]) == 2  # tried in the batch, then alone


class DiskFull:
    """``os`` for the state module whose ``fsync`` fails with ENOSPC after ``ok`` calls."""

    def __init__(self, ok: int):
        self.ok, self.calls = ok, 0

    def __getattr__(self, name):
        return getattr(os, name)

    def fsync(self, fd):
        self.calls += 1
        if self.calls > self.ok:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return os.fsync(fd)


def test_full_disk_while_saving_state_keeps_previous_state(tmp_path, monkeypatch, uninterrupted):
    import topopt_gran.io as tio

    out = tmp_path / "run"
    # prepare_out_dir's probe (1 write), then history.csv + state.json per iteration:
    # iterations 0, 1, 2 are saved, the history.csv of iteration 3 is written, its state.json fails
    disk = DiskFull(ok=1 + 2 * 3 + 1)
    monkeypatch.setattr(tio, "os", disk)  # the state files go through topopt_gran.io.write_atomic
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(ga_argv(out))
    monkeypatch.undo()
    msg = err.getvalue().strip()
    assert rc == 2 and len(msg.splitlines()) == 1 and "Traceback" not in msg
    assert "cannot write the optimisation state" in msg and "no space left on the device" in msg
    assert "previous state.json" in msg and "is intact" in msg and "--resume" in msg
    state = json.loads((out / "state.json").read_text())
    assert state["iteration"] == 2  # the last complete save
    assert sorted(os.listdir(out)) == ["history.csv", "state.json"]  # temporary file removed
    resumed = with_history(ga_run(out, resume=True), out)
    assert same_run(resumed, uninterrupted)


def test_full_disk_on_json_output_leaves_old_file(tmp_path, monkeypatch):
    import topopt_gran.io as tio

    target = tmp_path / "out.json"
    target.write_text('{"old": true}')
    monkeypatch.setattr(tio, "os", DiskFull(ok=0))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["simulate", "chain_1d", "--set", "n=5", "--quiet", "--json", str(target)])
    monkeypatch.undo()
    assert rc == 2 and "no space left on the device" in err.getvalue()
    assert target.read_text() == '{"old": true}' and os.listdir(tmp_path) == ["out.json"]
    monkeypatch.setattr(tio, "os", DiskFull(ok=0))
    with pytest.raises(OutputError, match="No space|no space"):
        tio.atomic_write_text(str(target), "new")
