"""Reliability: bad input gets one clear message before any simulation; long runs lose nothing.

Part 1 (``BAD_INPUTS``): every bad input of issue 9 through ``topopt_gran.cli.app.main``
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

from topopt_gran.cli.app import main
from topopt_gran.errors import ConvergenceError, InputError, OutputError, TopoptGranError

ROOT = Path(__file__).resolve().parents[1]
CLI = ROOT / ".venv" / "bin" / "topopt-gran"

# ------------------------------------------------------------------ fixtures written to disk
BAD_SCENE_MODULE = '''
"""A 3-bead chain broken on purpose: ``build(case=...)`` (test fixture)."""
import numpy as np
from topopt_gran.model import lattice
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.model.problem import Problem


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
    elif case == "kind":
        c.kind = "hertz_spere"
    elif case == "int_arrays":  # not an error: converted to float64
        p.E = np.full(3, 193_000_000_000, dtype=np.int64)
        c.data["delta0"] = np.zeros(2, dtype=np.int64)
        c.data["e"] = [[1, 0], [1, 0]]
    return Problem("bad_scene", sc, t_end)
'''

OVERLAP_LAYOUT_MODULE = '''
"""Three beads of a user layout, the last two overlapping (test fixture)."""
from topopt_gran.model import lattice
from topopt_gran.model.materials import BEAD_RADIUS as R
from topopt_gran.model.problem import Problem


def build(t_end: float = 1e-4):
    lay = lattice.Layout()
    for x in (0.0, 2 * R, 3.9 * R):  # 0 and 1 touch; 1 and 2 overlap by 0.1 R (no contact is made)
        lay.add((x, 0.0), R, "steel")
    sc = lattice.build_scene(lay)
    sc.velocity0[0, 0] = 0.1
    return Problem("overlap_layout", sc, t_end)
'''

KWARGS_MODULE = '''
"""``build(**params)``, the form the README shows (test fixture)."""
import numpy as np
from topopt_gran.model import lattice
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.model.problem import Problem


def build(**params):
    n = int(params.get("n", 3))
    sc = lattice.build_scene(lattice.chain_layout(n, BEAD_RADIUS, "steel"))
    sc.velocity0[0, 0] = float(params.get("v0", 0.1))
    return Problem("kwargs_chain", sc, float(params.get("t_end", 5e-5)))
'''

MODULES = {
    "bad_scene.py": BAD_SCENE_MODULE,
    "overlap_layout.py": OVERLAP_LAYOUT_MODULE,
    "kwargs_build.py": KWARGS_MODULE,
    "exits.py": "import sys\n\n\ndef build(n: int = 1):\n    sys.exit(3)\n",
    "exits_on_import.py": "import sys\nsys.exit('no')\n\n\ndef build():\n    pass\n",
    "huge_packing.py": ("from topopt_gran import lattice\n\n\ndef build(rows: int = 2000):\n"
                        "    return lattice.square_packing(rows, rows)\n"),
    "no_build.py": "x = 1\n",
    "syntax_error.py": "def build(:\n",
    "import_error.py": "import not_a_module_xyz\n\ndef build():\n    pass\n",
    "build_raises.py": "def build(n: int = 1):\n    raise ValueError('boom')\n",
    "returns_none.py": "def build(n: int = 1):\n    return None\n",
}

HEX = {"k": "3", "t_end": "4e-4", "dt": "2e-6"}  # 11 design variables, 200 Newmark steps


def sets(ov: dict) -> list[str]:
    return [a for k, v in ov.items() for a in ("--set", f"{k}={v}")]


#: the arguments of a resume of the fixture run directory (GA, population 2)
RESUME_ARGS = [*sets(dict(HEX, t_end="1e-4")), "--optimizer", "bga", "--population", "2", "--max-iter", "1",
               "--resume"]


def make_fixtures(tmp: Path) -> dict:
    """Files the bad-input cases refer to; returns the ``{name}`` substitutions."""
    tmp.mkdir(parents=True, exist_ok=True)
    for name, text in MODULES.items():
        (tmp / name).write_text(text)
    (tmp / "a_file").write_text("a regular file, not a directory\n")
    np.save(tmp / "x11.npy", np.full(11, 0.5))
    run = tmp / "run_hex_min_end"
    if not (run / "state.json").exists():
        from topopt_gran.studies.optimize import optimize

        optimize("hex_min_end", "bga", dict(HEX, t_end="1e-4"), max_iter=0, seed=0, out=run,
                 options={"population": 2}, progress=False, pictures=False)
    saved = json.loads((run / "state.json").read_text())
    for name, state in BROKEN_STATES.items():  # run directories whose state.json has the wrong shape
        broken = tmp / name
        broken.mkdir(exist_ok=True)
        (broken / "state.json").write_text(json.dumps(state(dict(saved))))
    return {"tmp": str(tmp), "file": str(tmp / "a_file"), "run": str(run)}


def _without(key):
    def state(s):
        s.pop(key)
        return s
    return state


BROKEN_STATES = {
    "state_list": lambda s: [1, 2, 3],
    "state_format_only": lambda s: {"format": 1},
    "state_no_history": _without("history"),
    "state_short_x": lambda s: dict(s, x_current=s["x_current"][:3]),
}


# ------------------------------------------------------------------ API cases
def _rp():
    from topopt_gran.studies.prepare import reduced_problem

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
    from topopt_gran.model.problem import build_problem
    from topopt_gran.reduced.functional import ReducedProblem
    from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target

    prob = build_problem("hex_min_end", HEX)
    prob.optimization.objective = lambda: NestedPNorm([Target(ParticleEnergy(np.array([], dtype=int)))])
    ReducedProblem(prob)


def dashpot_negative(tmp):
    from topopt_gran.model import lattice

    lattice.add_dashpots(lattice.build_scene(lattice.chain_layout(3)), -1.0)


def element_name_taken(tmp):
    from topopt_gran.model.element import ElementType, register

    class MyHertz(ElementType):
        name = "hertz_sphere"

    register(MyHertz())


def force_target_on_dashpot(tmp):
    from topopt_gran.model import lattice
    from topopt_gran.solve.assembly import System
    from topopt_gran.responses.pnorm import ReactionForce

    sc = lattice.add_dashpots(lattice.build_scene(lattice.chain_layout(3)), 1.0)
    ReactionForce("dashpots", [0]).bind(System(sc))


def material_poisson(tmp):
    from topopt_gran.model.materials import Material

    Material("rubber", rho=1100.0, E=0.01e9, nu=0.5)


def material_modulus(tmp):
    from topopt_gran.model.materials import Material

    Material("foam", rho=30.0, E=-1.0, nu=0.3)


def simulate_int_and_list_arrays(tmp):
    """Not an error: int-typed arrays and lists are converted before numba sees them."""
    sys.path.insert(0, str(tmp))
    try:
        import bad_scene
    finally:
        sys.path.remove(str(tmp))
    from topopt_gran.solve.simulate import simulate

    a = simulate(bad_scene.build("int_arrays").scene, 2e-5, "verlet", 1e-8)
    b = simulate(bad_scene.build("ok").scene, 2e-5, "verlet", 1e-8)
    assert np.allclose(a.final_state.u, b.final_state.u, rtol=1e-12, atol=0)
    return "runs; arrays converted to float64 (same result as the float scene)"


def design_of_strings(tmp):
    _rp().f(["0.5"] * 11)


def simulate_dt_string(tmp):
    from topopt_gran.model.problem import build_problem
    from topopt_gran.solve.simulate import simulate

    simulate(build_problem("chain_1d", {"n": 5}).scene, 1e-4, "newmark", "1e-6")


def problem_as_path(tmp):
    """Not an error: a pathlib.Path names a problem module as a str does."""
    from topopt_gran.model.problem import build_problem

    prob = build_problem(ROOT / "problems" / "chain_1d.py", {"n": 5})
    assert prob.scene.n == 6  # 5 beads and the striker
    return "accepted: the module at the Path is built"


def simulate_with_bad_design_props(tmp):
    from topopt_gran.solve.simulate import simulate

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
     r"build\(\) returned NoneType, not a topopt_gran\.model\.problem\.Problem"),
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
    # ---- issue 15: inputs a new user types
    ("chain_one_bead", "a chain of one bead (was: zero-size reduction)", ["simulate", "chain_1d", "--set", "n=1"],
     r"--set n=1 is out of range: n takes int in \[2, 1000000\] beads"),
    ("steps_overflow", "t_end/dt past any integer (was: OverflowError)",
     ["simulate", "chain_1d", "--t-end", "1e300", "--dt", "1e-10"],
     r"t_end/dt = 1e\+300 s / 1e-10 s = more than 1e308 steps, beyond the 1e\+12 steps any run can take"),
    ("steps_too_many", "t_end = 1000 s (1e9 steps: hours and GBs)", ["simulate", "chain_1d", "--t-end", "1e3"],
     r"t_end/dt = 1000 s / 1e-06 s = 1e\+09 steps, more than the bound of 1e\+08; .* pass --allow-large"),
    ("dt_tiny", "dt = 1e-300", ["simulate", "chain_1d", "--dt", "1e-300"],
     r"= more than 1e308 steps|= 1e\+297 steps, beyond the 1e\+12 steps"),
    ("packing_huge", "a 100000 x 100000 packing", ["simulate", "single_intruder", "--set", "rows=100000",
                                                   "--set", "cols=100000"],
     r"--set rows=100000 is out of range: rows takes int in \[4, 1000\] beads"),
    ("user_packing_huge", "a user module building a 2000 x 2000 packing", ["simulate", "{tmp}/huge_packing.py"],
     r"a 2000 x 2000 square packing \(beads and sites\) has 8e\+06 particles, more than the bound of 2e\+06"),
    ("dt_flag_abc", "--dt abc (argparse)", ["simulate", "chain_1d", "--dt", "abc"],
     r"topopt-gran simulate: argument --dt: invalid float value: 'abc' \(see topopt-gran simulate --help\)"),
    ("gradcheck_h_zero", "gradcheck --h 0 (was: ZeroDivisionError)",
     ["gradcheck", "hex_min_end", "--set", "k=3", "--h", "0"],
     r"h=0\.0 is out of range: h takes float in \(0, 0\.1\]"),
    ("ipopt_tol_abc", "ipopt --option tol=abc", ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "ipopt",
                                                 "--option", "tol=abc", "--out", "{tmp}/never"],
     r"ipopt option tol='abc': expected a finite number \(float in \(0, 1\]\)"),
    ("ipopt_lbfgs_abc", "ipopt --option lbfgs_memory=abc",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "ipopt", "--option", "lbfgs_memory=abc",
      "--out", "{tmp}/never"],
     r"ipopt option lbfgs_memory='abc': expected a value of type int \(int in \[1, 1000\]\)"),
    ("ipopt_options_5", "ipopt --option ipopt_options=5",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "ipopt", "--option", "ipopt_options=5",
      "--out", "{tmp}/never"],
     r"ipopt option ipopt_options=5: expected a mapping of option names to values"),
    ("ipopt_raw_bogus", "ipopt --option ipopt_options={\"mu_strategy\": \"bogus\"}",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "ipopt", "--option",
      'ipopt_options={{"mu_strategy": "bogus"}}', "--out", "{tmp}/never"],
     r"Ipopt rejected option mu_strategy = 'bogus': Setting: \"bogus\" is not a valid setting .* monotone"),
    ("bga_population_abc", "bga --option population=abc",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--option", "population=abc",
      "--out", "{tmp}/never"],
     r"bga option population='abc': expected a value of type int \(int in \[2, 100000\]\)"),
    ("bga_truncation_nan", "bga --option truncation=nan",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--option", "truncation=nan",
      "--out", "{tmp}/never"],
     r"bga option truncation='nan': expected a finite number \(float in \(0, 1\]\)"),
    ("mma_xtol_abc", "mma --option xtol_rel=abc",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "mma", "--option", "xtol_rel=abc",
      "--out", "{tmp}/never"],
     r"mma option xtol_rel='abc': expected a finite number \(float in \[0, 1\]\)"),
    ("bga_precision_zero", "bga --option mutation_precision=0 (was: after generation 0 was paid for)",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--option", "mutation_precision=0",
      "--out", "{tmp}/never"],
     r"bga option mutation_precision=0 is out of range: mutation_precision takes int in \[1, 64\]"),
    ("bga_probability_5", "bga --option mutation_probability=5 (was: accepted)",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--option", "mutation_probability=5",
      "--out", "{tmp}/never"],
     r"bga option mutation_probability=5 is out of range: mutation_probability takes float in \(0, 1\]"),
    ("option_twice", "--option given twice", ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "mma",
                                              "--option", "xtol_rel=1e-6", "--option", "xtol_rel=1e-8",
                                              "--out", "{tmp}/never"],
     r"--option xtol_rel given twice \(--option xtol_rel=1e-6 and --option xtol_rel=1e-8\)"),
    ("state_list", "a state.json that is a JSON list",
     ["optimize", "hex_min_end", *RESUME_ARGS, "--out", "{tmp}/state_list"],
     r"state\.json is not a usable optimisation state \(it holds a JSON list, not an object\)"),
    ("state_format_only", "a state.json holding only {\"format\": 1}",
     ["optimize", "hex_min_end", *RESUME_ARGS, "--out", "{tmp}/state_format_only"],
     r"state\.json is not a usable optimisation state \(it has no 'optimizer'"),
    ("state_no_history", "a state.json without history",
     ["optimize", "hex_min_end", *RESUME_ARGS, "--out", "{tmp}/state_no_history"],
     r"state\.json is not a usable optimisation state \(it has no 'history' \(the history\)\)"),
    ("state_short_x", "a state.json whose x has the wrong length",
     ["optimize", "hex_min_end", *RESUME_ARGS, "--out", "{tmp}/state_short_x"],
     r"state\.json is not a usable optimisation state \('x_current' has 3 variables, this problem 11\)"),
    ("resume_other_seed", "--resume --seed 99 of a run seeded 0 (was: recorded 99)",
     ["optimize", "hex_min_end", *RESUME_ARGS, "--seed", "99", "--out", "{run}"],
     r"--seed 99: the run saved in .*run_hex_min_end used seed 0, and a resumed run keeps it"),
    ("resume_and_overwrite", "--resume with --overwrite",
     ["optimize", "hex_min_end", *RESUME_ARGS, "--overwrite", "--out", "{run}"],
     r"--resume continues the run saved in --out and --overwrite starts it again; give one"),
    ("seed_for_ipopt", "--seed for Ipopt (no effect)", ["optimize", "hex_min_end", "--set", "k=3", "--optimizer",
                                                        "ipopt", "--seed", "3", "--out", "{tmp}/never"],
     r"--seed 3: optimiser 'ipopt' draws no random numbers, so a seed has no effect"),
    ("scheduler_for_mma", "--scheduler processes for MMA (no effect)",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "mma", "--scheduler", "processes",
      "--out", "{tmp}/never"],
     r"--scheduler processes: optimiser 'mma' evaluates one design at a time"),
    ("workers_inprocess", "--workers without a scheduler that starts workers",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--workers", "4", "--out", "{tmp}/never"],
     r"--workers 4 sets how many workers --scheduler processes or local starts; with --scheduler inprocess"),
    ("optimize_scheduler_bogus", "optimize --scheduler bogus (was: ran in-process)",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--scheduler", "bogus",
      "--out", "{tmp}/never"],
     r"--scheduler 'bogus' is not a scheduler name or host:port address"),
    ("optimize_scheduler_nothing", "optimize --scheduler tcp://127.0.0.1:9, nothing listening (was: ran in-process)",
     ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--scheduler", "tcp://127.0.0.1:9",
      "--out", "{tmp}/never"],
     r"--scheduler 'tcp://127\.0\.0\.1:9': no dask scheduler answers at 127\.0\.0\.1:9 \(Connection refused\)"),
    ("compare_population_without_bga", "compare --optimizers ipopt --population 4 (was: accepted)",
     ["compare", "hex_min_end", "--set", "k=3", "--optimizers", "ipopt", "--population", "4",
      "--out", "{tmp}/never"],
     r"--population 4 sets the genetic algorithm's population, but --optimizers ipopt has no bga"),
    ("set_twice", "--set n=5 --set n=30 (was: the last won)", ["simulate", "chain_1d", "--set", "n=5",
                                                              "--set", "n=30"],
     r"--set n given twice \(--set n=5 and --set n=30\); give each key once"),
    ("E0_ratio_negative", "E0_ratio < 0 (was: clamped)", ["simulate", "hex_min_end", "--set", "E0_ratio=-1"],
     r"--set E0_ratio=-1\.0 is out of range: E0_ratio takes float in \[0\.0065285, 1\]"),
    ("w_negative", "w < 0 (was: read as no penalty)", ["simulate", "hex_min_end", "--set", "w=-1"],
     r"--set w=-1\.0 is out of range: w takes float in \[0, 1e\+06\]"),
    ("n_max_negative", "n_max < 0 (was: read as unconstrained)", ["simulate", "dispersion", "--set", "n_max=-1"],
     r"--set n_max=-1 is out of range: n_max takes int in \[0, 1000000\] intruders"),
    ("n_max_over_sites", "n_max above the number of sites",
     ["simulate", "dispersion", "--set", "rows=4", "--set", "cols=4", "--set", "n_max=10"],
     r"--set n_max=10 is out of range: this 4 x 4 packing has 9 designed sites"),
    ("x0_two", "x0 = 2 (was: clamped)", ["simulate", "dispersion", "--set", "x0=2"],
     r"--set x0=2\.0 is out of range: x0 takes float in 0\.0 \(automatic\) or \[0\.001, 1\]"),
    ("v0_zero", "v0 = 0 (was: wave speed 'inf')", ["simulate", "chain_1d", "--set", "v0=0"],
     r"--set v0=0\.0 is out of range: v0 takes float in \(0, 1000\] m/s"),
    ("dt_flag_and_set", "--dt and --set dt disagree", ["simulate", "hex_min_end", "--set", "k=3", "--set",
                                                       "dt=1e-6", "--dt", "2e-6"],
     r"--dt 2e-06 and --set dt=1e-6 give two values of one setting; give one of them"),
    ("integrator_flag_and_set", "--integrator and --set integrator disagree",
     ["gradcheck", "hex_min_end", "--set", "k=3", "--set", "integrator=verlet", "--integrator", "newmark"],
     r"--integrator newmark and --set integrator=verlet give two values of one setting"),
    ("vtk_every_without_vtk", "--vtk-every without --vtk (no effect)",
     ["simulate", "chain_1d", "--vtk-every", "5"], r"--vtk-every 5 has no effect without --vtk DIR"),
    ("overlap_in_user_layout", "overlapping beads in a user layout (was: accepted)",
     ["simulate", "{tmp}/overlap_layout.py"],
     r"particles 1 and 2 overlap by 9\.520e-04 m \(centre distance"),
    ("module_exits", "sys.exit inside build() (was: the CLI ended silently)", ["simulate", "{tmp}/exits.py"],
     r"problem '.*exits\.py': build\(\) called sys\.exit\(3\) \(at .*exits\.py:5\); a problem module must not exit"),
    ("module_exits_on_import", "sys.exit while a problem module is imported", ["simulate", "{tmp}/exits_on_import.py"],
     r"problem module '.*exits_on_import\.py' called sys\.exit\('no'\) while being imported"),
    ("kwargs_build", "a module with build(**params), as the README shows (was: refused)",
     ["simulate", "{tmp}/kwargs_build.py", "--set", "n=4", "--quiet"], None),
    ("sweep_out_under_file", "sweep --out under a regular file (was: after every row ran)",
     ["sweep", "chain_1d", "--set", "n=4,5", "--out", "{file}/sweep"],
     r"output directory '.*a_file/sweep' cannot be written \(.*a_file is a file, not a directory\)"),
    ("sweep_out_read_only", "sweep --out in a place that cannot be written",
     ["sweep", "chain_1d", "--set", "n=4,5", "--out", "/sys/topopt_gran_sweep"],
     r"output directory '/sys/topopt_gran_sweep' cannot be written \(Operation not permitted|Read-only"),
    ("sweep_scheduler_bogus", "sweep --scheduler bogus (was: after 41 s, two tracebacks)",
     ["sweep", "chain_1d", "--set", "n=4,5", "--scheduler", "bogus", "--out", "{tmp}/never"],
     r"--scheduler 'bogus' is not a scheduler name or host:port address"),
    ("sweep_retries_negative", "sweep --retries -1 (was: accepted)",
     ["sweep", "chain_1d", "--set", "n=4,5", "--retries", "-1", "--out", "{tmp}/never"],
     r"--retries -1 is out of range: retries takes int in \[0, 100\]"),
    ("sweep_plot_unknown", "sweep --plot nope (was: refused after the run, no sweep.json)",
     ["sweep", "chain_1d", "--set", "n=4,5", "--plot", "nope", "--out", "{tmp}/never"],
     r"--plot 'nope': the problem reports no such output; it reports .*wave_speed"),
    ("sweep_value_out_of_range", "sweep --set v0=0.1,-1", ["sweep", "chain_1d", "--set", "v0=0.1,-1",
                                                          "--out", "{tmp}/never"],
     r"--set v0=-1\.0 is out of range: v0 takes float in \(0, 1000\] m/s"),
    ("design_of_strings", "a design vector of strings (API; was: read as numbers)", design_of_strings,
     r"design vector \['0\.5', .* is not an array of numbers \(dtype <U3\)"),
    ("simulate_dt_string", "simulate(..., dt='1e-6') (API)", simulate_dt_string,
     r"dt='1e-6' must be a positive time step in seconds \(a number, not a str\)"),
    ("problem_as_path", "a pathlib.Path for the problem (API; was: AttributeError)", problem_as_path, None),
    # issue 16: evaluating designs, gradcheck, elements of one's own
    ("design_no_optimisation", "simulate --design for a problem without a design",
     ["simulate", "chain_1d", "--design", "{tmp}/x11.npy"],
     r"--design: problem 'chain_1d' declares no design \(no OptimizationSpec\)"),
    ("design_wrong_length_file", "simulate --design x.npy of the wrong length",
     ["simulate", "dispersion", "--set", "rows=4", "--set", "cols=4", "--design", "{tmp}/x11.npy"],
     r"--design: the design has 11 entries; this problem has 6 design variables"),
    ("gradcheck_tol_zero", "gradcheck --tol 0", ["gradcheck", "hex_min_end", "--set", "k=3", "--tol", "0"],
     r"tol=0\.0 is out of range: tol takes float in \(0, 1\]"),
    ("gradcheck_x_missing", "gradcheck --x of a missing file",
     ["gradcheck", "hex_min_end", "--set", "k=3", "--x", "{tmp}/missing.npy"],
     r"--x .*missing\.npy: no such file; give a result\.json"),
    ("dashpot_negative", "a dashpot with c = -1 N s/m (API)", dashpot_negative,
     r"dashpot coefficient c of 'contacts'=-1\.0 is out of range"),
    ("element_name_taken", "an element type named like a built-in one (API)", element_name_taken,
     r"element type name 'hertz_sphere' is taken by topopt_gran\.elements\.hertz_sphere\.HertzSphere"),
    ("element_kind_unknown", "an element group of an unknown kind", ["simulate", "{tmp}/bad_scene.py",
                                                                     "--set", "case=kind"],
     r"unknown element type 'hertz_spere'; known: damper, dashpot, dead_load, hertz_sphere"),
    ("force_target_on_dashpot", "a reaction-force target on a dashpot group (API)", force_target_on_dashpot,
     r"reaction-force target on 'dashpots': its element type 'dashpot' depends on velocities"),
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
import topopt_gran.studies.optimize as so
import topopt_gran.reduced.functional as red

_evaluate = red.ReducedProblem.evaluate


def slow(self, x, **kw):
    time.sleep(0.15)
    return _evaluate(self, x, **kw)


red.ReducedProblem.evaluate = slow
so.write_pictures = lambda *a, **k: {}
from topopt_gran.cli.app import main

# a test run started from a background job inherits SIGINT ignored: the user's Ctrl-C is what is tested
import signal
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.exit(main(sys.argv[1:]))
'''


def ga_argv(out) -> list[str]:
    return ["optimize", "hex_min_end", *sets(HEX), "--optimizer", "bga", "--population",
            str(GA["population"]), "--max-iter", str(GA["max_iter"]), "--seed", str(GA["seed"]),
            "--out", str(out), "--quiet"]


def ga_run(out, resume=False, max_iter=None):
    from topopt_gran.studies.optimize import optimize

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
    if sig == signal.SIGINT:  # a kill -9 in the middle of a write cannot clean up: the resume does
        assert not [f for f in os.listdir(out) if f.startswith(".")]  # no temporary file left
        assert proc.returncode == 130 and "Traceback" not in stderr
        assert stderr.strip().endswith(f"topopt-gran: interrupted; {out} holds the last completed iteration: "
                                       "continue with --resume"), stderr
        assert state["status"] == "interrupted"
    else:
        assert proc.returncode == -signal.SIGKILL and state["status"] == "running"
    resumed = with_history(ga_run(out, resume=True), out)
    assert same_run(resumed, uninterrupted)
    assert not [f for f in os.listdir(out) if f.startswith(".")]


def _optimizer_run(out, name, max_iter, resume=False):
    from topopt_gran.studies.optimize import optimize

    return optimize("hex_min_end", name, HEX, max_iter=max_iter, out=out, progress=False, resume=resume,
                    pictures=False, seed=GA["seed"] if name == "bga" else None,
                    options={"population": GA["population"]} if name == "bga" else None)


def test_crash_in_objective_stops_gradient_run_with_last_good_design(tmp_path, monkeypatch):
    import topopt_gran.reduced.functional as red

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
    import topopt_gran.adjoint.gradient as gradient
    import topopt_gran.reduced.functional as red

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

    monkeypatch.setattr(red, "simulate", fails_at_one_design)  # forward-only evaluations
    monkeypatch.setattr(gradient, "simulate", fails_at_one_design)  # forward runs with the adjoint's history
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
    import topopt_gran.io.files as tio

    out = tmp_path / "run"
    # prepare_out_dir's probe (1 write), then history.csv + state.json per iteration:
    # iterations 0, 1, 2 are saved, the history.csv of iteration 3 is written, its state.json fails
    disk = DiskFull(ok=1 + 2 * 3 + 1)
    monkeypatch.setattr(tio, "os", disk)  # the state files go through topopt_gran.io.files.write_atomic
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
    import topopt_gran.io.files as tio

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
