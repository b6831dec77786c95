"""The optimisation problems end to end: problem modules, optimisers on a tiny granular
problem, the ``optimize`` / ``compare`` / ``gradcheck`` CLI, resume, SRV.

Small scenes only (hex k = 3, square packings 4 x 4 with 3 x 3 sites):

- FD checks use one fixed h and a loose 1e-4 relative tolerance: these
  scenes start without precompression, so contacts open and close and the
  objective is only C^1 (see tests/test_adjoint.py for the smooth 1e-6 tests).
- The solver comparison uses ``hex_min_end`` with k = 3, t_end = 2 ms,
  dt = 2 us. On the 4 x 4 square packing the "all sites" benchmark is (to
  within 1 %) the optimum of ``dispersion``, so no optimiser can beat it
  there; the hexagonal problem has an interior optimum, and with t_end = 2 ms
  (about twice the time the pulse needs through an all-PTFE k = 3 packing)
  the GA's design lowers the plain peak also over 2 t_end, i.e. it is not a
  mere delay (checked below for the GA; the 8-iteration gradient designs are
  only required to beat the benchmarks' objective).
"""
import csv
import itertools
import json

import numpy as np
import pytest

from topopt_gran.cli.app import main
from topopt_gran.model.problem import build_problem
from topopt_gran.studies.compare import compare
from topopt_gran.studies.gradcheck import gradcheck
from topopt_gran.studies.optimize import optimize
from topopt_gran.studies.postprocess import n_intruders
from topopt_gran.studies.prepare import reduced_problem

GRID = {"rows": 4, "cols": 4, "t_end": 3e-4}
HEX = {"k": 3, "t_end": 5e-4, "dt": 2e-6}
TINY = {"k": 3, "t_end": 2e-3, "dt": 2e-6}  # the solver-comparison problem (hex_min_end)

MODULES = [
    ("dispersion", GRID), ("dispersion", {**GRID, "n_max": 4}), ("deflection", GRID),
    ("layered", GRID), ("layered", {**GRID, "variant": "two_phase"}),
    ("hex_min_end", HEX), ("hex_min_center", HEX), ("hex_max_sides", HEX),
]


def _set_args(ov):
    return [a for k, v in ov.items() for a in ("--set", f"{k}={v}")]


# ------------------------------------------------------------------ problem modules
def test_reference_grid_problems_match_problems_md():
    """Defaults exactly as PROBLEMS.md: 20 x 20, 361 sites, 190 symmetric variables, v0, t_end, targets."""
    for name, v0, t_end in (("dispersion", 0.095, 1.5e-3), ("deflection", 0.155, 2e-3)):
        p = build_problem(name)
        sc = p.scene
        assert (p.t_end, sc.velocity0[sc.striker, 0]) == (t_end, v0)
        assert len(sc.sites) == 361 and (sc.sites >= 0).all()
        assert p.optimization.parametrisation.n_var == 190
        # the striker is on the symmetry axis and touches the first beads of the two central rows
        assert np.isclose(sc.X[sc.striker, 1], sc.X[[9 * 20, 10 * 20], 1].mean())
        assert len(p.optimization.benchmarks) == 3
    disp = build_problem("dispersion")
    assert np.array_equal(disp.scene.groups["targets"], np.arange(19, 400, 20))
    defl = build_problem("deflection")
    assert np.array_equal(defl.scene.groups["targets"], np.r_[6:14, 386:394])
    srv = build_problem("dispersion", {"n_max": 20}).optimization
    assert [c.name for c in srv.constraints] == ["volume", "srv"]
    guess = [x for k, x in srv.benchmarks.items() if k.startswith("educated guess")][0]
    assert all(c.violation(guess) <= 1e-9 for c in srv.constraints)  # the guess holds exactly 20
    lay = build_problem("layered").optimization.parametrisation
    assert lay.n_var == 380 and set(lay.law.fields) == {"xi", "phi"}
    two = build_problem("layered", {"variant": "two_phase"})
    assert two.optimization.parametrisation.n_var == 190
    left = two.scene.groups["tc_sites"]
    assert (two.scene.props.E[left] > 0).all()


def test_educated_guess_is_a_symmetric_triangle_pointing_at_the_striker():
    p = build_problem("dispersion")
    idx = p.scene.groups["educated_guess"]
    X = p.scene.X[idx]
    y_axis = p.scene.X[p.scene.striker, 1]
    assert len(idx) == 20
    assert np.allclose(np.sort(X[:, 1] - y_axis), np.sort(y_axis - X[:, 1]))  # mirror-symmetric
    apex = X[np.argmin(X[:, 0])]
    assert np.isclose(apex[1], y_axis) and np.sum(X[:, 0] == apex[0]) == 1  # one apex, on the axis
    assert X[:, 0].min() > p.scene.X[p.scene.striker, 0]


@pytest.mark.parametrize("name,ov", MODULES, ids=[f"{n}-{'-'.join(f'{k}{v}' for k, v in o.items() if k in ('n_max', 'variant'))}"
                                                  for n, o in MODULES])
def test_problem_module_gradient_matches_fd(name, ov):
    r = gradcheck(name, ov, n_check=2, h=1e-5, taylor_halvings=1)
    assert len(r["fd_steps"]) == 2
    assert r["max_rel_error"] < 1e-4, r["fd_steps"]


def test_gradcheck_does_not_judge_components_below_the_differences_resolution():
    """Was: small `layered` FAILed with relative error 1.0 on variables the wave had not reached
    (adjoint ~1e-17, difference exactly 0: both rounding)."""
    ov = {"rows": 4, "cols": 4, "t_end": 5e-5, "dt": 2e-8}
    r = gradcheck("layered", ov, integrator="verlet", n_check=6, h=1e-5, taylor_halvings=1)
    unjudged = [s for s in r["fd_steps"] if s["rel_error"] is None]
    judged = [s for s in r["fd_steps"] if s["rel_error"] is not None]
    assert unjudged and judged and r["verdict"] == "PASS" and r["max_rel_error"] < 1e-6
    resolution = 100 * np.finfo(float).eps * abs(r["f"]) / r["h"]
    assert all(max(abs(s["adjoint"]), abs(s["fd"])) < resolution and "resolution" in s["reason"] for s in unjudged)
    assert all(abs(s["adjoint"]) > resolution for s in judged)


# ------------------------------------------------------------------ solver comparison
@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    return compare("hex_min_end", ["ipopt", "mma", "bga"], TINY, max_iter=8, seed=1, out=out,
                   options={"bga": {"population": 12}}, progress=False), out


def test_each_optimiser_beats_the_benchmarks_on_a_tiny_granular_problem(comparison):
    c, out = comparison
    for name, r in c["results"].items():
        assert r["objective"] < r["start"]["objective"], name
        for b, v in r["benchmarks"].items():
            assert r["objective"] < v, (name, b, r["objective"], v)
    ga = c["results"]["bga"]
    assert ga["greyness"] == 0.0
    assert ga["peak_2x"] < min(ga["benchmarks_peak_2x"].values())  # not a delay: lower over 2 t_end too


def test_compare_md_reports_fitness_and_analyses_side_by_side(comparison):
    c, out = comparison
    md = (out / "compare.md").read_text()
    assert (out / "convergence.png").stat().st_size > 0
    header = next(line for line in md.splitlines() if line.startswith("| method"))
    assert "fitness" in header and "transient analyses" in header and "adjoint analyses" in header
    for name, r in c["results"].items():
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} |"))
        cells = [s.strip() for s in row.strip("|").split("|")]
        assert float(cells[1]) == pytest.approx(r["objective"], rel=1e-5)
        assert int(cells[6]) == r["n_forward"] and int(cells[7]) == r["n_adjoint"]
    assert c["results"]["bga"]["n_adjoint"] == 0 and c["results"]["ipopt"]["n_adjoint"] > 0
    for b in c["results"]["ipopt"]["benchmarks"]:
        assert f"| {b} |" in md


def test_ga_with_fixed_seed_is_reproducible(tmp_path):
    runs = [optimize("dispersion", "bga", GRID, max_iter=3, seed=7, out=tmp_path / f"r{i}", progress=False,
                     options={"population": 8}, pictures=False) for i in range(2)]
    assert runs[0]["x"] == runs[1]["x"] and runs[0]["objective"] == runs[1]["objective"]
    assert runs[0]["n_forward"] == runs[1]["n_forward"]
    h = [(tmp_path / f"r{i}" / "history.csv").read_text().splitlines() for i in range(2)]
    strip = lambda rows: [",".join(r.split(",")[:6]) for r in rows]  # noqa: E731 (wall time differs)
    assert strip(h[0]) == strip(h[1])


# ------------------------------------------------------------------ CLI
def test_optimize_cli_writes_all_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["optimize", "dispersion", *_set_args(GRID), "--optimizer", "ipopt", "--max-iter", "3",
               "--out", str(out), "--quiet"])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    for key in ("objective", "x", "greyness", "n_forward", "n_adjoint", "wall_time_s", "benchmarks", "peak",
                "peak_2x", "benchmarks_peak", "status"):
        assert key in r, key
    assert len(r["x"]) == 6 and set(r["benchmarks"]) == set(r["benchmarks_peak"])
    assert r["n_forward"] >= 1 and r["n_adjoint"] >= 1 and r["peak_2x"] >= r["peak"] > 0
    rows = list(csv.DictReader(open(out / "history.csv")))
    assert len(rows) == r["n_iter"] + 1 and {"objective", "n_forward", "n_adjoint"} <= set(rows[0])
    for f in ("design.vtu", "design.png", "energy.png", "convergence.png"):
        assert (out / f).stat().st_size > 0, f
    # the design's transient as a ParaView series: the index lists every frame written
    import pyvista

    pvd = out / "series" / "series.pvd"
    frames = sorted((out / "series").glob("series_*.vtu"))
    assert len(frames) > 10 and pvd.read_text().count("<DataSet") == len(frames)
    assert len(pyvista.PVDReader(str(pvd)).time_values) == len(frames)
    assert "benchmark no intruders" in capsys.readouterr().out


def test_optimize_cli_user_errors_are_plain_messages(tmp_path, capsys):
    assert main(["optimize", "chain_1d", "--optimizer", "ipopt", "--out", str(tmp_path / "a")]) == 2
    assert "declares no optimisation" in capsys.readouterr().err
    assert main(["optimize", "dispersion", "--set", "nope=1", "--optimizer", "mma", "--out", str(tmp_path)]) == 2
    assert "no parameter 'nope'" in capsys.readouterr().err


def _pretend_saved_before(run, param: str) -> None:
    """Make ``run``'s state look as if it was saved before the problem had ``param``."""
    path = run / "state.json"
    state = json.loads(path.read_text())
    del state["problem_info"]["params"][param]
    state["problem_info"].pop("defaults")
    state["fingerprint"] = "0123456789abcdef"  # what the older parameter set hashed to
    path.write_text(json.dumps(state))


@pytest.mark.parametrize("w,resumes", [(None, True), ("0.0", True), ("0.5", False)])
def test_a_run_saved_before_a_parameter_was_added_resumes_only_at_its_default(tmp_path, w, resumes, capsys):
    """Was: adding F0 to the problems made every earlier run directory unresumable (a new parameter
    changes the fingerprint), though its default reproduces the earlier runs bitwise."""
    common = ["optimize", "dispersion", *_set_args(GRID), "--optimizer", "bga", "--population", "4",
              "--seed", "3", "--quiet", "--out", str(tmp_path / "run")]
    assert main([*common, "--max-iter", "1"]) == 0
    _pretend_saved_before(tmp_path / "run", "w")
    later = [*common, "--max-iter", "2", "--resume"] + ([] if w is None else ["--set", f"w={w}"])
    assert main(later) == (0 if resumes else 2)
    if resumes:
        assert json.loads((tmp_path / "run" / "result.json").read_text())["n_iter"] == 2
    else:
        assert "params.w: saved None vs now '0.5'" in capsys.readouterr().err


def test_resume_continues_an_interrupted_ga_run(tmp_path):
    common = ["optimize", "dispersion", *_set_args(GRID), "--optimizer", "bga", "--population", "8",
              "--seed", "3", "--quiet"]
    assert main([*common, "--max-iter", "4", "--out", str(tmp_path / "once")]) == 0
    assert main([*common, "--max-iter", "2", "--out", str(tmp_path / "split")]) == 0  # "interrupted"
    first = json.loads((tmp_path / "split" / "result.json").read_text())
    assert first["n_iter"] == 2
    assert main([*common, "--max-iter", "4", "--out", str(tmp_path / "split"), "--resume"]) == 0
    a, b = (json.loads((tmp_path / d / "result.json").read_text()) for d in ("once", "split"))
    assert a["x"] == b["x"] and a["objective"] == b["objective"]
    assert (a["n_iter"], a["n_forward"]) == (b["n_iter"], b["n_forward"]) == (4, b["n_forward"])
    ha = list(csv.DictReader(open(tmp_path / "once" / "history.csv")))
    hb = list(csv.DictReader(open(tmp_path / "split" / "history.csv")))
    assert [(r["objective"], r["n_forward"]) for r in ha] == [(r["objective"], r["n_forward"]) for r in hb]


def test_gradcheck_cli_json(tmp_path):
    path = tmp_path / "g.json"
    assert main(["gradcheck", "hex_min_end", *_set_args(HEX), "--n-check", "2", "--json", str(path)]) == 0
    r = json.loads(path.read_text())
    assert r["max_rel_error"] < 1e-4 and len(r["fd_steps"]) == 2 and len(r["rates"]) == 4
    assert set(r["timings"]) == {"forward", "adjoint", "fd"}


# ------------------------------------------------------------------ SRV
def test_srv_variant_admits_exactly_n_max_intruders_at_0_1_designs():
    """Every 0/1 design of the 4 x 4 packing (6 variables, 9 sites): feasible <=> exactly n_max intruders."""
    n_max = 4
    prob, rp = reduced_problem("dispersion", {**GRID, "n_max": n_max})
    feasible = []
    for bits in itertools.product([0, 1], repeat=rp.n):
        x = np.where(np.array(bits) == 1, 1.0, rp.lower)
        ok = all(c.violation(x) <= 1e-9 for c in rp.constraints)
        if ok:
            feasible.append(n_intruders(rp, x))
        else:
            assert n_intruders(rp, x) != n_max
    assert feasible and set(feasible) == {n_max}
    # a grey design with the right volume is excluded by the SRV bound
    srv = rp.constraints[1]
    assert srv.violation(rp.x0) > 0


def test_cli_parser_loads_no_solver_batch_or_study_stack():
    """cli/ imports a command's study when the command runs (its function-local imports have that
    one reason): building the parser, as ``topopt-gran --help`` does, loads none of them."""
    import subprocess
    import sys

    heavy = ("topopt_gran.reduced", "topopt_gran.batch", "topopt_gran.studies.optimize",
             "topopt_gran.studies.gradcheck", "topopt_gran.studies.sweep", "topopt_gran.analysis")
    code = ("import sys; from topopt_gran.cli.app import build_parser; build_parser(); "
            f"print(sorted(m for m in sys.modules if m.startswith({heavy!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
