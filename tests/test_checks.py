"""Every bad value a user can type, generated, not picked (issue 15), and the results that must
not be numbers the run did not compute.

- every numeric problem parameter of every registered problem x {nan, inf, -1, 0, huge, wrong
  type}, and every choice / flag parameter x a value outside its choices;
- every ``--option`` of every optimiser x {wrong type, out of range};
- the numeric flags of every command x their bad values.

Each must end with exit status 2, one line ``topopt-gran: error: ...`` naming the argument, no
traceback, and nothing written. Where 0 is a documented value (off / automatic), the test says
so in :data:`ZERO_MEANS` (written from the problems' docs, not read from the specs), and checks
that 0 is accepted there and refused everywhere else.
"""
from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from helpers import cli
from topopt_gran.cli.app import parameters_markdown
from topopt_gran.optim import optimizer_class, optimizer_names
from topopt_gran.model.parameters import specs_of
from topopt_gran.model.problem import check_overrides, known_problems, load_problem_module, problem_parameters

ROOT = Path(__file__).resolve().parents[1]

#: (problem, parameter) where 0 is a documented setting: no penalty, unconstrained, automatic start,
#: the layout's speed, an automatic end time or length (problem docstrings, PROBLEMS.md)
ZERO_MEANS = {(p, "w") for p in ("hex_min_end", "hex_min_center", "hex_max_sides", "dispersion", "deflection",
                                 "layered")} | {
    ("dispersion", "n_max"), ("deflection", "n_max"), ("dispersion", "x0"), ("deflection", "x0"),
    ("equipartition", "v0"), ("equipartition", "t_end"), ("equipartition", "damping"), ("two_intruders", "cols"),
    ("two_intruders", "t_end"), ("chain_1d", "F0"), ("cube_single_intruder", "t_end"), ("cube_single_intruder", "x0"),
    ("cube_single_intruder", "design_cells"), ("cube_dispersion", "t_end"), ("cube_dispersion", "x0"),
    ("cube_dispersion", "n_max"), ("cube_dispersion", "w"), ("fcc_material", "w")} | {
    (p, "F0") for p in ("dispersion", "deflection", "layered", "single_intruder", "hex_min_end", "hex_min_center",
                        "hex_max_sides", "cube_single_intruder", "cube_dispersion", "fcc_material", "two_intruders")}


def assert_refused(argv: list[str], names: str) -> None:
    rc, msg = cli(argv)
    lines = msg.strip().splitlines()
    assert rc == 2, (argv, msg)
    assert "Traceback" not in msg and len(lines) == 1 and lines[0].startswith("topopt-gran: error: "), (argv, msg)
    assert names in lines[0], (argv, names, msg)


def _params():
    for problem in sorted(known_problems()):
        for key, default in problem_parameters(load_problem_module(problem)).items():
            yield problem, key, default


PARAMS = list(_params())


def bad_values(default) -> list[str]:
    """What a user may type for a parameter of this default's type that cannot be right."""
    if isinstance(default, bool):
        return ["maybe", "2"]
    if isinstance(default, int):
        return ["nan", "inf", "-1", "1000000000000", "abc", "2.5"]
    if isinstance(default, float):
        return ["nan", "inf", "-inf", "-1", "1e300", "abc"]
    return ["bogus_value"]  # a string parameter: one of its choices only


@pytest.mark.parametrize("problem,key,default", PARAMS, ids=[f"{p}-{k}" for p, k, _ in PARAMS])
def test_every_bad_problem_parameter_value_is_refused(problem, key, default, tmp_path):
    """nan, inf, -1, 0, huge and the wrong type, for every parameter of every registered problem."""
    for value in bad_values(default):
        assert_refused(["simulate", problem, "--set", f"{key}={value}", "--json", str(tmp_path / "no.json")],
                       f"--set {key}=")
    if isinstance(default, (int, float)) and not isinstance(default, bool):
        zero = "0" if isinstance(default, int) else "0.0"
        if (problem, key) in ZERO_MEANS:  # a documented setting: accepted by the check, nothing built
            check_overrides(problem, load_problem_module(problem), {key: zero})
        else:
            assert_refused(["simulate", problem, "--set", f"{key}={zero}"], f"--set {key}=")
    assert not (tmp_path / "no.json").exists()


def test_zero_settings_named_here_exist():
    """The list of documented zeros names real parameters (a renamed one would make the test vacuous)."""
    known = {(p, k) for p, k, _ in PARAMS}
    assert ZERO_MEANS <= known


def test_every_registered_parameter_has_a_spec():
    """Every parameter of a registered problem has a range or choices that list and the docs show."""
    for problem, key, default in PARAMS:
        spec = specs_of(load_problem_module(problem)).get(key)
        assert spec is not None, (problem, key)
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            assert spec.high is not None and math.isfinite(spec.high), (problem, key)  # "huge" is refused
        if isinstance(default, str):
            assert spec.choices and default in spec.choices, (problem, key)
        if not isinstance(default, bool):
            assert spec.accepts(default), (problem, key, default)  # the default itself is valid


def test_docs_parameters_md_is_generated_from_the_specs():
    text = (ROOT / "docs" / "parameters.md").read_text()
    assert text.strip() == parameters_markdown().strip(), "regenerate: topopt-gran list --markdown > docs/parameters.md"


# ------------------------------------------------------------------ optimiser options
def _options():
    for name in optimizer_names():
        cls = optimizer_class(name)
        for key, option in cls.option_specs.items():
            yield name, key, option


OPTIONS = list(_options())


def wrong_type(option) -> list[str]:
    kind = option.kind
    return {int: ["abc", "2.5", "true"], float: ["abc", "nan", "[1]"], bool: ["abc", "2"], str: ["5"],
            dict: ["5", "abc", "[1, 2]"]}[kind]


def out_of_range(option) -> list[str]:
    spec = option.spec
    if spec.choices is not None:
        return ["not_a_choice"]
    if option.kind not in (int, float):
        return []
    values = []
    if spec.low is not None:
        values.append(repr(spec.low) if spec.low_open else repr(spec.low - 1))
    if spec.high is not None:
        values.append(repr(spec.high * 10 + 1) if option.kind is float else str(spec.high + 1))
    return values


@pytest.mark.parametrize("name,key,option", OPTIONS, ids=[f"{n}-{k}" for n, k, _ in OPTIONS])
def test_every_bad_option_value_is_refused_before_any_evaluation(name, key, option, tmp_path):
    values = wrong_type(option) + out_of_range(option)
    assert values
    for value in values:
        assert_refused(["optimize", "hex_min_end", "--set", "k=3", "--optimizer", name, "--option", f"{key}={value}",
                        "--out", str(tmp_path / "run")], f"{name} option {key}=")
    assert not (tmp_path / "run").exists()


def test_every_option_has_a_spec():
    """A new option of an optimiser must declare its type and range (so the matrix above covers it)."""
    import dataclasses

    for name in optimizer_names():
        cls = optimizer_class(name)
        fields = {f.name for f in dataclasses.fields(cls.Options)}
        assert fields == set(cls.option_specs), (name, fields ^ set(cls.option_specs))


# ------------------------------------------------------------------ flags
OUT = "{tmp}/never"
FLAGS = [  # (command line without the flag, flag, bad values)
    (["simulate", "chain_1d", "--set", "n=5"], "--dt", ["nan", "inf", "-1", "0", "1e300", "abc"]),
    (["simulate", "chain_1d", "--set", "n=5"], "--t-end", ["nan", "inf", "-1", "0", "1e300", "abc"]),
    (["simulate", "chain_1d", "--set", "n=5", "--vtk", OUT], "--vtk-every", ["-1", "0", "abc", "2.5"]),
    (["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--out", OUT], "--max-iter",
     ["-1", "abc", "2.5"]),
    (["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--out", OUT], "--seed", ["-1", "abc"]),
    (["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--out", OUT], "--population",
     ["-1", "0", "1", "abc", "1000000000000"]),
    (["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--scheduler", "processes", "--out", OUT],
     "--workers", ["-1", "0", "abc", "100000"]),
    (["gradcheck", "hex_min_end", "--set", "k=3"], "--n-check", ["-1", "0", "abc"]),
    (["gradcheck", "hex_min_end", "--set", "k=3"], "--h", ["nan", "inf", "-1", "0", "1e300", "abc"]),
    (["gradcheck", "hex_min_end", "--set", "k=3"], "--tol", ["nan", "inf", "-1", "0", "2", "1e300", "abc"]),
    (["gradcheck", "hex_min_end", "--set", "k=3"], "--x", ["{tmp}/missing.npy", "{tmp}/never"]),
    (["sweep", "chain_1d", "--set", "n=4,5", "--out", OUT], "--retries", ["-1", "abc", "1000"]),
    (["sweep", "chain_1d", "--set", "n=4,5", "--scheduler", "processes", "--out", OUT], "--workers",
     ["-1", "0", "abc"]),
    (["compare", "hex_min_end", "--set", "k=3", "--optimizers", "bga", "--out", OUT], "--population",
     ["0", "abc"]),
]


@pytest.mark.parametrize("base,flag,values", FLAGS, ids=[f"{b[0]}{f}" for b, f, _ in FLAGS])
def test_every_bad_flag_value_is_refused(base, flag, values, tmp_path):
    argv = [a.format(tmp=tmp_path) for a in base]
    name = flag.lstrip("-").replace("-", "_")
    for value in values:
        rc, msg = cli([*argv, flag, value.format(tmp=tmp_path)])
        assert rc == 2 and "Traceback" not in msg and len(msg.strip().splitlines()) == 1, (flag, value, msg)
        # the message names the flag or its API name (population is the GA's option)
        assert re.search(rf"{flag}|\b{name}\b|option population", msg), (flag, value, msg)
    assert not (tmp_path / "never").exists()


# every Newmark option x {nan, inf, negative, zero, huge, wrong type}, on both commands that run transients
BAD_NEWTON = {"rtol": ["nan", "inf", "-1e-10", "0", "1e300", "abc", "true"],
              "atol_factor": ["nan", "inf", "-1e-14", "1e300", "abc", "true"],
              "max_iter": ["nan", "inf", "-1", "0", "1000000000", "2.5", "abc", "true"],
              "guess": ["nan", "-1", "0", "abc", "true", "[1]"],
              "stop": ["nan", "-1", "0", "abc", "true", "[1]"],
              "newton": ["0", "abc", "true"],
              "compiled": ["0", "1", "abc"],
              "threads": ["2"],  # Newmark steps on one thread
              "no_such_option": ["1"]}
INTEGRATOR_OPTION_RUNS = [["simulate", "chain_1d", "--set", "n=5"],
                          ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--out", OUT]]


@pytest.mark.parametrize("base", INTEGRATOR_OPTION_RUNS, ids=["simulate", "optimize"])
def test_every_bad_integrator_option_is_refused_before_any_run(base, tmp_path):
    argv = [a.format(tmp=tmp_path) for a in base]
    for key, values in BAD_NEWTON.items():
        for value in values:
            rc, msg = cli([*argv, "--integrator-option", f"{key}={value}"])
            assert rc == 2 and "Traceback" not in msg and len(msg.strip().splitlines()) == 1, (key, value, msg)
            assert key in msg, (key, value, msg)
    rc, msg = cli([*argv, "--integrator-option", "stop"])  # no '='
    assert rc == 2 and "--integrator-option" in msg, msg
    assert not (tmp_path / "never").exists()


def test_integrator_options_reach_the_run(tmp_path):
    """``--integrator-option guess=extrapolated --integrator-option stop=predicted``: fewer Newton
    iterations, the same transient to the Newton tolerance."""
    base = ["simulate", "chain_1d", "--set", "n=8"]
    plain, _ = run_json(base, tmp_path)
    fast, _ = run_json([*base, "--integrator-option", "guess=extrapolated", "--integrator-option", "stop=predicted"],
                       tmp_path)
    assert fast["newton_iterations"] < 0.9 * plain["newton_iterations"]
    assert fast["integrator_options"] == {"guess": "extrapolated", "stop": "predicted"}
    assert "integrator_options" not in plain
    for key in ("wave_speed", "peak_force", "energy_drift"):
        assert fast[key] == pytest.approx(plain[key], rel=1e-6), key


def test_an_optimisation_records_its_integrator_options_and_resumes_only_under_them(tmp_path):
    out = tmp_path / "run"
    base = ["optimize", "hex_min_end", "--set", "k=3", "--optimizer", "bga", "--population", "4", "--seed", "1",
            "--out", str(out), "--quiet"]
    rc, msg = cli([*base, "--max-iter", "1", "--integrator-option", "guess=extrapolated"])
    assert rc == 0, msg
    assert json.loads((out / "result.json").read_text())["integrator_options"] == {"guess": "extrapolated"}
    rc, msg = cli([*base, "--max-iter", "2", "--resume"])  # the options left out: another problem
    assert rc == 2 and "integrator_options.guess" in msg, msg


# ------------------------------------------------------------------ results that were not computed
def run_json(argv: list[str], tmp_path: Path) -> tuple[dict, str]:
    out = tmp_path / "out.json"
    rc, msg = cli([*argv, "--quiet", "--json", str(out)])
    assert rc == 0, msg
    return json.loads(out.read_text()), msg


def test_a_problem_s_time_step_is_the_one_run(tmp_path):
    """``--set dt=1e-5`` on a problem that declares its step runs at 1e-5 (was: 1e-6, params said 1e-5)."""
    out, _ = run_json(["simulate", "hex_min_end", "--set", "k=3", "--set", "t_end=1e-4", "--set", "dt=1e-5"],
                      tmp_path)
    assert out["dt"] == 1e-5 and out["params"]["dt"] == 1e-5 and out["steps"] == 10


def test_newmark_with_a_far_too_large_step_warns_and_marks_the_result(tmp_path):
    out, msg = run_json(["simulate", "chain_1d", "--set", "n=5", "--dt", "1e-4"], tmp_path)
    assert out["energy_drift"] > 0.01
    warn = [ln for ln in msg.splitlines() if ln.startswith("topopt-gran: warning: newmark: the total energy drifted")]
    assert len(warn) == 1 and "reduce dt" in warn[0], msg
    assert out["warnings"] == [warn[0].removeprefix("topopt-gran: warning: ")]
    good, msg = run_json(["simulate", "chain_1d", "--set", "n=5"], tmp_path)  # the default step: no warning
    assert good["energy_drift"] < 1e-3 and "warnings" not in good and "warning" not in msg


def test_an_impact_past_the_hertz_regime_warns(tmp_path):
    out, msg = run_json(["simulate", "chain_1d", "--set", "n=5", "--set", "v0=1e3", "--set", "t_end=2e-5"], tmp_path)
    assert "past the elastic small-strain Hertz regime" in msg and len(out["warnings"]) == 1
    # the estimate: two equal steel beads, delta = (5 m_eff v^2 / (4 A))^(2/5) (MODEL.md section 2)
    from topopt_gran.model.materials import BEAD_RADIUS as R, MATERIALS

    s = MATERIALS["steel"]
    A = 4 * s.E * s.E * math.sqrt(R / 2) / (3 * 2 * s.E * (1 - s.nu**2))
    m = s.rho * 4 / 3 * math.pi * R**3
    ratio = (5 * (m / 2) * 1e6 / (4 * A)) ** 0.4 / R
    assert f"about {100 * ratio:.3g} % of the bead radius" in out["warnings"][0]
    slow, msg = run_json(["simulate", "chain_1d", "--set", "n=5", "--set", "v0=0.2", "--set", "t_end=2e-5"], tmp_path)
    assert "warnings" not in slow and "Hertz" not in msg


def test_wave_speed_that_cannot_be_measured_is_null_with_a_reason(tmp_path):
    out, _ = run_json(["simulate", "chain_1d", "--set", "n=10", "--set", "t_end=5e-5"], tmp_path)
    assert out["wave_speed"] is None and out["nesterenko_speed"] is None
    assert "has not passed bead" in out["wave_speed_reason"] and "increase t_end" in out["wave_speed_reason"]
    from topopt_gran.analysis.wave import WaveSpeed

    w = WaveSpeed("chain", first=0, last=0)  # one bead: no distance to time
    assert "two distinct beads" in w._unmeasurable(np.arange(3), 0, 0, np.zeros(3), np.zeros((3, 3)), 1.0)
    assert "no pulse" in w._unmeasurable(np.arange(3), 0, 2, np.arange(3.0), np.zeros((3, 3)), 0.0)
    ok, _ = run_json(["simulate", "chain_1d", "--set", "n=10"], tmp_path)
    assert ok["wave_speed"] > 0 and "wave_speed_reason" not in ok


def test_allow_large_lifts_the_step_bound_only_when_asked():
    from topopt_gran.errors import InputError
    from topopt_gran.model.limits import ALLOW_ENV, MAX_STEPS, check_steps

    with pytest.raises(InputError, match="pass --allow-large"):
        check_steps(2.0, 1e-8)
    old = os.environ.get(ALLOW_ENV)
    os.environ[ALLOW_ENV] = "1"
    try:
        assert check_steps(2.0, 1e-8) == 2 * MAX_STEPS
        with pytest.raises(InputError, match="beyond the 1e\\+12 steps"):  # not lifted
            check_steps(1e5, 1e-8)
    finally:
        os.environ.pop(ALLOW_ENV) if old is None else os.environ.__setitem__(ALLOW_ENV, old)


def test_memory_estimate_refuses_what_the_machine_cannot_hold(monkeypatch):
    import topopt_gran.model.limits as lim
    from topopt_gran.errors import InputError
    from topopt_gran.solve.observers import ProbeSignals
    from topopt_gran.model.problem import build_problem
    from topopt_gran.solve.simulate import simulate

    monkeypatch.setattr(lim, "available_memory", lambda: 10**6)  # a machine with 1 MB free
    sc = build_problem("chain_1d", {"n": 5}).scene
    with pytest.raises(InputError, match=r"would hold about .* GiB of records, more than the .* available"):
        simulate(sc, 1e-2, "newmark", 1e-6, observers=[ProbeSignals(np.arange(6), "v")])  # 10^4 rows of 6 x 2
    simulate(sc, 1e-4, "newmark", 1e-6, observers=[ProbeSignals(np.arange(6), "v", every=100)])  # 2 rows: fine


def test_wave_speed_of_a_pulse_that_has_not_reached_the_far_bead_is_null_with_the_t_end_it_needs(tmp_path):
    """Issue 16: ``chain_1d --set n=60`` reported -853.68 m/s with status ok (the argmax of a bead the
    pulse had not reached). Now: null, with the t_end the pulse needs; at that t_end the speed is
    measured and within 2 % of Nesterenko's (the continuum long-wave value, MODEL.md section 9)."""
    out, _ = run_json(["simulate", "chain_1d", "--set", "n=60"], tmp_path)
    assert out["wave_speed"] is None and out["nesterenko_speed"] is None
    m = re.search(r"has not passed bead 45 .* increase t_end \(the pulse needs about ([0-9.e-]+) s", out["wave_speed_reason"])
    assert m, out["wave_speed_reason"]
    needed = float(m.group(1))
    assert 1.5e-3 < needed < 4e-3
    ok, _ = run_json(["simulate", "chain_1d", "--set", "n=60", "--t-end", str(needed)], tmp_path)
    assert ok["wave_speed"] > 0 and "wave_speed_reason" not in ok
    assert abs(ok["wave_speed"] / ok["nesterenko_speed"] - 1) < 0.02


def test_wave_speed_takes_the_leading_pulse_not_a_larger_later_peak():
    """A later, larger velocity peak (a reflection, a rebound) at either bead is not the leading pulse."""
    from topopt_gran.analysis.wave import WaveSpeed

    t = np.linspace(0.0, 1.0, 1001)
    pulse = lambda t0, a=1.0: a * np.exp(-((t - t0) / 0.02) ** 2)  # noqa: E731
    v = np.stack([pulse(0.2) + pulse(0.8, 3.0), pulse(0.4) + pulse(0.9, 5.0)], axis=1)
    w = WaveSpeed("chain", first=0, last=1)
    assert w._unmeasurable(np.arange(2), 0, 1, t, v, 1.0) is None
    t1, t2 = w._pulse_times(t, v, 0, 1)
    assert t1 == pytest.approx(0.2, abs=1e-4) and t2 == pytest.approx(0.4, abs=1e-4)
    cut = t < 0.3  # the pulse at bead 1 has not come, only noise-free rest
    assert "has not passed bead 1" in w._unmeasurable(np.arange(2), 0, 1, t[cut], v[cut], 1.0)
