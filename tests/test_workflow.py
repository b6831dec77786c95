"""Issue 16: the researcher's workflow (own problems, evaluating a design, CLI conventions) and
the outputs that were silently wrong or crashed."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import cli

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE_PROBLEM = ROOT / "examples" / "ptfe_chain.py"


def no_peak_problem(tmp_path) -> Path:
    """The example chain problem with no ``peak`` in its OptimizationSpec (documented as optional)."""
    text = EXAMPLE_PROBLEM.read_text()
    line = "        peak=lambda: PeakValue(ParticleEnergy([n - 1])),"
    assert line in text
    path = tmp_path / "no_peak_chain.py"
    path.write_text(text.replace(line, ""))
    return path


def test_optimize_a_problem_without_peak_writes_every_file_and_reports_no_peak(tmp_path):
    """Was: ``ValueError: Unknown format code 'g' for object of type 'str'`` after the files were
    written (and ``Snapshots`` never started: no series). Now the run ends, result.json holds null
    peaks (no number the run did not compute), the summary prints none, the series is written."""
    from topopt_gran.cli.optimize import summary_text
    from topopt_gran.studies.compare import compare_markdown
    from topopt_gran.studies.optimize import optimize

    out = tmp_path / "run"
    r = optimize(str(no_peak_problem(tmp_path)), "discrete", {"n": 6, "t_end": 6e-4}, max_iter=2, out=out,
                 progress=False)
    for key in ("peak", "peak_2x", "peak_rounded", "peak_unit", "peak_quantity"):
        assert r[key] is None, key
    assert r["start"]["peak"] is None and set(r["benchmarks_peak"].values()) == {None}
    on_disk = json.loads((out / "result.json").read_text())
    assert on_disk["peak"] is None and on_disk["objective"] == pytest.approx(r["objective"])
    for f in ("design.png", "design.vtu", "convergence.png", "series/series.pvd"):
        assert (out / f).is_file(), f
    assert not (out / "energy.png").exists()  # nothing to plot: no peak quantity
    text = summary_text(r)
    assert "peak" not in text and "objective" in text
    assert "n/a" in compare_markdown({"discrete": r})
    rc, err = cli(["optimize", str(no_peak_problem(tmp_path)), "--set", "n=6", "--set", "t_end=6e-4",
                   "--max-iter", "1", "--out", str(tmp_path / "cli"), "--quiet"])
    assert rc == 0, err


# ------------------------------------------------------------------ gradcheck
def strict_json(text: str):
    """``json.loads`` that refuses NaN and Infinity (what the JSON standard does)."""
    def refuse(token):
        raise ValueError(f"not strict JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def run_cli(argv, capsys):
    from topopt_gran.cli.app import main

    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_gradcheck_of_a_0_1_design_checks_components_at_the_bounds_and_prints_strict_json(tmp_path, capsys):
    """Was: every component on a bound skipped, ``"max_rel_error": NaN`` (not JSON) and no verdict.
    Now one-sided second-order differences at the bounds, PASS/FAIL against ``--tol``, strict JSON."""
    x = np.ones(11)
    x[[3, 4, 5]] = 0.001
    np.save(tmp_path / "x.npy", x)
    (tmp_path / "result.json").write_text(json.dumps({"x": x.tolist(), "objective": 1.0}))
    base = ["gradcheck", "hex_min_end", "--set", "k=3", "--n-check", "3", "--h", "1e-7"]
    for source in ("x.npy", "result.json"):
        rc, out, err = run_cli([*base, "--x", str(tmp_path / source)], capsys)
        r = strict_json(out)
        assert rc == 0 and r["verdict"] == "PASS", (out, err)
        assert {s["scheme"] for s in r["fd_steps"]} <= {"forward", "backward"} and len(r["fd_steps"]) == 3
        assert all(s["x"] in (0.001, 1.0) for s in r["fd_steps"])
        assert r["max_rel_error"] < 1e-5 and "PASS" in err and "tolerance 1e-05" in err
    rc, out, err = run_cli([*base, "--x", str(tmp_path / "x.npy"), "--tol", "1e-12"], capsys)
    assert rc == 1 and strict_json(out)["verdict"] == "FAIL" and "FAIL" in err


def test_gradcheck_one_sided_differences_are_second_order():
    from topopt_gran.batch.differences import fd_derivative

    f = lambda x: float(np.exp(3 * x[0]))  # noqa: E731
    lo, hi = np.zeros(1), np.ones(1)
    for x0, scheme in ((0.0, "forward"), (1.0, "backward"), (0.5, "central")):
        errs = []
        for h in (1e-2, 5e-3):
            s, d = fd_derivative(f, np.array([x0]), 0, h, lo, hi)
            assert s == scheme
            errs.append(abs(d - 3 * np.exp(3 * x0)))
        assert 3.5 < errs[0] / errs[1] < 4.5  # h halved: error / 4
    assert fd_derivative(f, np.array([0.5]), 0, 0.6, lo, hi)[0] is None


def test_gradcheck_with_a_zero_gradient_is_inconclusive_not_a_pass(capsys):
    """A wave that has not reached the targets: g = fd = 0 everywhere; a PASS would check nothing.
    (Explicit steps move the wave one contact per step: 4 steps do not reach the far face.)"""
    rc, out, err = run_cli(["gradcheck", "hex_min_end", "--set", "k=3", "--set", "integrator=verlet",
                            "--set", "dt=5e-8", "--set", "t_end=2e-7", "--n-check", "2"], capsys)
    r = strict_json(out)
    assert rc == 1 and r["verdict"] == "INCONCLUSIVE" and "checks nothing" in r["warnings"][0]
    assert "topopt-gran: warning: gradcheck" in err


def test_gradcheck_x_file_of_the_wrong_length_or_content_is_refused(tmp_path):
    np.save(tmp_path / "short.npy", np.ones(3))
    (tmp_path / "nox.json").write_text('{"objective": 1}')
    (tmp_path / "out.npy").write_text("not numpy")
    bounds = np.full(11, 2.0)
    np.save(tmp_path / "outside.npy", bounds)
    for name, words in (("short.npy", "3 entries; this problem has 11"), ("nox.json", "cannot read a design"),
                        ("out.npy", "cannot read a design"), ("outside.npy", "outside [0.001, 1]")):
        rc, msg = cli(["gradcheck", "hex_min_end", "--set", "k=3", "--x", str(tmp_path / name)])
        assert rc == 2 and words in msg and "--x" in msg or words in msg, (name, msg)


# ------------------------------------------------------------------ file modes
@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_outputs_are_as_readable_as_the_umask_allows(tmp_path, umask):
    """Was: result.json, history.csv, sweep.json, state.json written 0600 (mkstemp's mode), so
    colleagues could not read them. Now ``0666 & ~umask``, as a plain ``open`` gives."""
    import os
    import stat

    from topopt_gran.io.files import atomic_write_text, current_umask, write_atomic
    from topopt_gran.optim.state import write_json_atomic

    old = os.umask(umask)
    try:
        assert current_umask() == umask
        write_atomic(tmp_path / "a.txt", "x")
        atomic_write_text(str(tmp_path / "sub" / "b.json"), "{}")
        write_json_atomic(tmp_path / "state.json", {"a": 1})
        rc, msg = cli(["simulate", "chain_1d", "--set", "n=4", "--set", "t_end=1e-5", "--quiet",
                       "--json", str(tmp_path / "sim.json")])
        assert rc == 0, msg
    finally:
        os.umask(old)
    for name in ("a.txt", "sub/b.json", "state.json", "sim.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name


# ------------------------------------------------------------------ evaluate a design
def test_simulate_a_design_reports_what_result_json_says_of_it(tmp_path):
    """``simulate PROBLEM --design result.json|x.npy`` runs that design and reports its objective,
    plain peak, constraints and target energies: the numbers optimize wrote, bit for bit; result.json
    says what each design variable controls."""
    from topopt_gran.studies.optimize import optimize

    r = optimize(str(EXAMPLE_PROBLEM), "discrete", {"n": 6, "t_end": 1e-3}, max_iter=2, out=tmp_path / "run",
                 progress=False, pictures=False)
    dv = r["design_variables"]
    assert [d["index"] for d in dv] == list(range(r["n"])) and [d["particles"] for d in dv] == [[2], [3], [4]]
    assert dv[0]["lower"]["phase"] == "ptfe" and dv[0]["upper"]["phase"] == "steel" and dv[0]["field"] == "phi"
    np.save(tmp_path / "x.npy", np.asarray(r["x"]))
    for source in ("run/result.json", "x.npy"):
        out = tmp_path / "sim.json"
        rc, msg = cli(["simulate", str(EXAMPLE_PROBLEM), "--set", "n=6", "--set", "t_end=1e-3", "--design",
                       str(tmp_path / source), "--quiet", "--json", str(out), "--vtk", str(tmp_path / "vtk")])
        assert rc == 0, msg
        s = json.loads(out.read_text())
        assert s["objective"] == r["objective"] and s["peak"] == r["peak"] and s["peak_unit"] == "J"
        assert s["design"]["x"] == r["x"] and s["design"]["source"].endswith(source.split("/")[-1])
        assert s["targets"]["target0"]["unit"] == "J" and s["targets"]["target0"]["peak"] == r["peak"]
        assert set(s["objective_parts"]) == {"target0"}
    import meshio

    frame = meshio.read(sorted((tmp_path / "vtk").glob("*.vtu"))[0])
    np.testing.assert_array_equal(frame.point_data["design"][2:5], np.where(np.asarray(r["x"]) > 0.5, 1.0, 0.0))
    # without --design: the start design, and the objective is reported too
    rc, msg = cli(["simulate", str(EXAMPLE_PROBLEM), "--set", "n=6", "--quiet", "--json", str(tmp_path / "s0.json")])
    s0 = json.loads((tmp_path / "s0.json").read_text())
    assert rc == 0 and "start design" in s0["design"]["source"] and s0["objective"] > 0


def test_simulate_design_reports_constraints_of_a_constrained_problem(tmp_path):
    x = np.full(6, 0.001)
    x[:2] = 1.0
    np.save(tmp_path / "x.npy", x)
    out = tmp_path / "s.json"
    rc, msg = cli(["simulate", "dispersion", "--set", "rows=4", "--set", "cols=4", "--set", "n_max=2",
                   "--set", "t_end=2e-4", "--design", str(tmp_path / "x.npy"), "--quiet", "--json", str(out)])
    assert rc == 0, msg
    s = json.loads(out.read_text())
    assert set(s["constraints"]) >= {"volume"} and s["constraint_violation"] >= 0
    assert s["constraints"]["volume"]["value"] == pytest.approx(4 * 1.0 + 5 * 0.001)  # mirrored sites count twice


@pytest.mark.parametrize("argv,words", [
    (["simulate", "chain_1d", "--design", "{tmp}/x.npy"], "declares no design"),
    (["simulate", "hex_min_end", "--set", "k=3", "--design", "{tmp}/missing.npy"], "--design"),
    (["simulate", "hex_min_end", "--set", "k=3", "--design", "{tmp}/x.npy"], "3 entries; this problem has 11"),
    (["simulate", "hex_min_end", "--set", "k=3", "--design", "{tmp}/bad.json"], "cannot read a design"),
    (["simulate", "hex_min_end", "--set", "k=3", "--design", "{tmp}/nan.npy"], "not all finite"),
    (["simulate", "hex_min_end", "--set", "k=3", "--design", "{tmp}/big.npy"], "outside [0.001, 1]"),
])
def test_bad_designs_are_refused_with_the_reason(tmp_path, argv, words):
    np.save(tmp_path / "x.npy", np.ones(3))
    np.save(tmp_path / "nan.npy", np.full(11, np.nan))
    np.save(tmp_path / "big.npy", np.full(11, 2.0))
    (tmp_path / "bad.json").write_text("[1, 2")
    rc, msg = cli([a.format(tmp=tmp_path) for a in argv] + ["--quiet"])
    assert rc == 2 and words in msg and len(msg.strip().splitlines()) == 1, msg


# ------------------------------------------------------------------ progress
def test_the_optimiser_progress_bar_shows_the_iteration_it_counts(capsys):
    """Was: the bar drew iteration k with iteration k-1's objective (set_postfix after update, and
    tqdm's 0.1 s throttle). Every frame now shows the objective recorded for the count it shows."""
    import re

    from topopt_gran.optim import CountingProblem, get_optimizer

    def f(x):
        return float(np.sum((x - 0.3) ** 2))

    prob = CountingProblem(f, lambda x: 2 * (x - 0.3), np.zeros(3), np.ones(3), np.full(3, 0.9))
    res = get_optimizer("mma").run(prob, max_iter=6, progress=True)
    err = capsys.readouterr().err
    frames = re.findall(r"(\d+)/6 \[[^\]]*f=([0-9.e+-]+)", err)
    assert len(frames) >= 3, err
    by_iter = {r["iter"]: r["objective"] for r in res.history}
    for n, shown in frames:
        assert float(shown) == pytest.approx(by_iter[int(n)], rel=1e-5), (n, shown, by_iter)


# ------------------------------------------------------------------ CLI conventions
def _subparsers():
    import argparse

    from topopt_gran.cli.app import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    return ap, sub.choices


def test_every_option_of_every_command_has_help_and_says_its_default():
    from topopt_gran.cli.app import HelpFormatter

    fmt = HelpFormatter("topopt-gran")
    _, commands = _subparsers()
    assert set(commands) >= {"list", "simulate", "optimize", "compare", "gradcheck", "sweep", "collision-model"}
    for name, p in commands.items():
        assert p.description or name, name
        for a in p._actions:
            if not a.option_strings or a.dest == "help":
                continue
            text = fmt._get_help_string(a)
            assert a.help, (name, a.option_strings)
            if a.nargs != 0 and not a.required:  # an option with a value: what happens without it
                assert "default" in text, (name, a.option_strings, text)
        # every command has --quiet and --verbose
        assert {"--quiet", "--verbose"} <= {o for a in p._actions for o in a.option_strings}, name


def test_version_flag_and_attribute():
    from importlib.metadata import version

    import topopt_gran

    assert topopt_gran.__version__ == version("topopt_gran") and topopt_gran.__version__[0].isdigit()
    from topopt_gran.cli.app import main

    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["--version"]) == 0
    assert out.getvalue().strip() == f"topopt-gran {topopt_gran.__version__}"


def test_optimize_needs_no_optimizer_flag(tmp_path):
    rc, msg = cli(["optimize", str(EXAMPLE_PROBLEM), "--set", "n=5", "--set", "t_end=4e-4", "--max-iter", "1",
                   "--out", str(tmp_path / "run"), "--quiet"])
    assert rc == 0, msg
    assert json.loads((tmp_path / "run" / "result.json").read_text())["optimizer"] == "discrete"


def test_quiet_and_verbose_go_through_logging(tmp_path, capsys):
    from topopt_gran.cli.app import main

    base = ["simulate", "chain_1d", "--set", "n=4", "--set", "t_end=2e-5"]
    assert main([*base, "--quiet"]) == 0
    quiet = capsys.readouterr().err
    assert quiet == ""  # no bar, no info
    assert main([*base, "-v"]) == 0
    info = capsys.readouterr().err
    assert "topopt-gran: info: " in info and "debug" not in info
    assert main([*base, "-vv"]) == 0
    debug = capsys.readouterr().err
    assert "topopt-gran: debug: " in debug and "topopt-gran: info: " in debug


def test_sweep_selects_and_plots_nested_outputs_with_a_progress_bar(tmp_path, capsys):
    """``partition.transmitted``, the main result of the single-intruder study, is a column of the
    table and a --plot key (was: nested outputs could not be selected); rows move a bar."""
    from topopt_gran.cli.app import main

    out = tmp_path / "sw"
    rc = main(["sweep", "single_intruder", "--set", "intruder=tc,ptfe", "--fix", "rows=8", "--fix", "cols=8",
               "--fix", "t_end=4e-4", "--out", str(out), "--plot", "partition.transmitted"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    data = json.loads((out / "sweep.json").read_text())
    assert data["plot"] == "partition.transmitted" and (out / "sweep.png").is_file()
    md = (out / "sweep.md").read_text()
    head = md.splitlines()[2]
    assert "partition.transmitted" in head and "params." not in head
    for row in data["rows"]:
        t = row["outputs"]["partition"]["transmitted"]
        assert f"{t:.6g}" in md
    assert "2/2" in cap.err and "row" in cap.err  # the bar
    rc = main(["sweep", "single_intruder", "--set", "intruder=tc,ptfe", "--fix", "rows=8", "--fix", "cols=8",
               "--out", str(tmp_path / "never"), "--plot", "nope.transmitted", "--quiet"])
    assert rc == 2 and "no such output" in capsys.readouterr().err and not (tmp_path / "never").exists()


# ------------------------------------------------------------------ 3-D
def test_optimize_a_3d_problem_writes_everything_with_a_3d_picture(tmp_path):
    """A 3-D user problem (and one without a peak): the run writes result.json, a 3-D design.png
    (perspective view and cut, twice as wide as high: never the flattened 2-D picture) and a
    design.vtu that keeps the three coordinates."""
    import meshio
    from PIL import Image

    from topopt_gran.studies.optimize import optimize

    r = optimize(str(ROOT / "tests" / "data" / "chain3d.py"), "discrete", max_iter=1, out=tmp_path, progress=False)
    assert (tmp_path / "result.json").is_file() and r["files"]["png"] == str(tmp_path / "design.png")
    w, h = Image.open(tmp_path / "design.png").size
    assert w >= 2 * h and r["peak"] is None
    pts = meshio.read(tmp_path / "design.vtu").points
    assert pts.shape[1] == 3 and np.ptp(pts[:, 0]) > 0


def test_planar_builders_refuse_a_3d_layout():
    from topopt_gran.model import lattice
    from topopt_gran.errors import InputError

    lay = lattice.Layout()
    for i in range(3):
        lay.add((0.02 * i, 0.0, 0.0), 0.01, "steel")
    for build in (lambda: lattice.place_striker(lay, [0]), lambda: lattice.bounding_walls_square(lay, range(3)),
                  lambda: lattice.bounding_walls_hex(lay, range(3))):
        with pytest.raises(InputError, match="builds in the x-y plane; this layout is 3-D"):
            build()
    with pytest.raises(InputError, match="has 2 coordinates, the layout's first has 3"):
        lattice.add_intruders(lay, [(0, 0)])


# ------------------------------------------------------------------ documented outputs
def documented_keys(section: str) -> set:
    """The backticked keys of the first column of docs/outputs.md's tables under ``section``."""
    import re

    text = (ROOT / "docs" / "outputs.md").read_text()
    part = text.split(section, 1)[1].split("\n# ", 1)[0]
    keys = set()
    for line in part.splitlines():
        if line.startswith("| `"):
            keys |= set(re.findall(r"`([a-z_0-9]+)`", line.split("|")[1]))
    return keys


def test_every_result_json_and_simulate_key_is_documented(tmp_path):
    """Was: five result.json keys documented nowhere. Every key optimize and simulate write is in
    docs/outputs.md (a key added without its line fails here)."""
    from topopt_gran.studies.optimize import optimize

    r = optimize(str(EXAMPLE_PROBLEM), "discrete", {"n": 5, "t_end": 4e-4}, max_iter=1, out=tmp_path / "run",
                 progress=False)
    assert set(r) <= documented_keys("## `result.json`"), set(r) - documented_keys("## `result.json`")
    simulated = {}
    for argv in (["simulate", str(EXAMPLE_PROBLEM), "--set", "n=5", "--set", "t_end=4e-4"],
                 ["simulate", "chain_1d", "--set", "n=8"], ["simulate", "single_intruder", "--set", "rows=6",
                                                            "--set", "cols=6", "--set", "t_end=2e-4"],
                 ["simulate", str(ROOT / "examples" / "linear_spring.py"), "--set", "c=10"]):
        out = tmp_path / "s.json"
        rc, msg = cli([*argv, "--quiet", "--json", str(out), "--vtk", str(tmp_path / "vtk")])
        assert rc == 0, msg
        simulated.update(json.loads(out.read_text()))
    documented = documented_keys("# `topopt-gran simulate` output")
    analyses_own = {"restitution", "restitution_closed_form", "zeta"}  # the example's own analysis
    assert set(simulated) - analyses_own <= documented, set(simulated) - analyses_own - documented
    from topopt_gran.studies.gradcheck import gradcheck

    g = gradcheck(str(EXAMPLE_PROBLEM), {"n": 5, "t_end": 4e-4}, n_check=1, taylor_halvings=1)
    assert set(g) <= documented_keys("# `topopt-gran gradcheck` output"), set(g)


def test_an_unseeded_ga_records_the_seed_it_drew_and_that_seed_repeats_the_run(tmp_path):
    """Was: unseeded GA runs differed and recorded ``"seed": null``."""
    from topopt_gran.studies.optimize import optimize

    kw = dict(overrides={"n": 5, "t_end": 4e-4}, max_iter=2, progress=False, pictures=False,
              options={"population": 4})
    first = optimize(str(EXAMPLE_PROBLEM), "bga", out=tmp_path / "a", **kw)
    assert isinstance(first["seed"], int) and first["seed"] == first["info"]["seed"]
    again = optimize(str(EXAMPLE_PROBLEM), "bga", out=tmp_path / "b", seed=first["seed"], **kw)
    assert again["x"] == first["x"] and again["objective"] == first["objective"]
    assert again["seed"] == first["seed"]
