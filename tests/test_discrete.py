"""0/1 designs: the adjoint-ranked discrete search, the baseline searches and the GA's
distinct offspring, against brute force on problems small enough to enumerate.

Small scenes: the 4 x 4 square packing (3 x 3 = 9 sites, mirror symmetry: 6
variables, 3 pairs and 3 axis sites, so 64 designs) and the k = 3 hexagonal
packing (19 beads, 11 variables, 2,048 designs; slow).
"""
import itertools
import json

import numpy as np
import pytest

from topopt_gran.studies.optimize import optimize
from topopt_gran.studies.prepare import reduced_problem
from topopt_gran.optim import CountingProblem, get_optimizer
from topopt_gran.optim.binary import Archive
from topopt_gran.responses.pnorm import ParticleEnergy, PeakValue
from topopt_gran.solve.simulate import simulate

GRID = {"rows": 4, "cols": 4, "t_end": 4e-4}
HEX = {"k": 3, "t_end": 3e-4, "dt": 2e-6}


def all_designs(rp):
    """Every 0/1 design of ``rp`` (rows), at its discrete values."""
    lo, hi = rp.discrete_values
    bits = np.array(list(itertools.product([False, True], repeat=rp.n)))
    return np.where(bits, hi, lo)


def brute_force(rp):
    """The feasible design with the lowest f, and that f."""
    X = all_designs(rp)
    f = rp.f_many(X)
    feasible = np.array([all(c.violation(x) <= 1e-6 for c in rp.constraints) for x in X])
    best = np.flatnonzero(feasible)[np.argmin(f[feasible])]
    return X[best], f[best]


# ------------------------------------------------------------------ brute force
@pytest.mark.parametrize("name,overrides,criterion", [
    ("dispersion", {**GRID, "n_max": 3}, "peak"),       # volume equality + SRV: pair + axis site
    ("dispersion", {**GRID, "n_max": 3}, "objective"),
    ("deflection", GRID, "objective"),                  # unconstrained, maximised average
])
def test_discrete_search_finds_the_brute_force_optimum(name, overrides, criterion):
    prob, rp = reduced_problem(name, overrides, criterion=criterion)
    x_best, f_best = brute_force(rp)
    res = get_optimizer("discrete").run(rp, progress=False)
    assert res.objective == pytest.approx(f_best, rel=1e-12), (res.x, x_best)
    np.testing.assert_array_equal(res.x, x_best)
    assert res.greyness == 0.0 and res.constraint_violation <= 1e-6


def test_greedy_and_flip_search_end_feasible_and_no_better_than_brute_force():
    prob, rp = reduced_problem("dispersion", {**GRID, "n_max": 3}, criterion="peak")
    x_best, f_best = brute_force(rp)
    for name in ("greedy_search", "flip_search"):
        res = get_optimizer(name).run(rp, progress=False)
        assert res.constraint_violation <= 1e-6 and res.greyness == 0.0, name
        assert res.objective >= f_best - 1e-15, name
        assert res.info["distinct_designs"] == res.n_forward, name


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hex_min_end", "hex_min_center", "hex_max_sides"])
def test_discrete_search_finds_the_brute_force_optimum_hex(name):
    prob, rp = reduced_problem(name, HEX)
    x_best, f_best = brute_force(rp)
    res = get_optimizer("discrete").run(rp, progress=False)
    assert res.objective == pytest.approx(f_best, rel=1e-12)


# ------------------------------------------------------------------ sensitivities
def test_flip_sensitivity_is_the_gradient_times_the_step_for_a_linear_law():
    # p = q = 1: the properties are linear in x, so the property-space prediction of a flip
    # must equal grad f . (other - x) exactly (grad f is checked against FD in test_adjoint.py)
    prob, rp = reduced_problem("dispersion", {**GRID, "p": 1.0, "q": 1.0})
    x = np.where(np.arange(rp.n) % 2 == 0, 1.0, rp.lower)
    other = np.where(x > 0.5, rp.lower, 1.0)
    s = rp.flip_sensitivity(x)
    np.testing.assert_allclose(s, rp.grad(x) * (other - x), rtol=1e-10, atol=1e-14)
    assert rp.n_adjoint == 1  # one sweep for both


def test_flip_sensitivity_predicts_the_sign_of_single_flips():
    # the secant in property space, at a design with intruders, against the true change
    prob, rp = reduced_problem("dispersion", GRID)
    x = np.where(np.arange(rp.n) % 3 == 0, 1.0, rp.lower)
    s = rp.flip_sensitivity(x)
    f0 = rp.evaluate(x)["objective"]
    true = []
    for i in range(rp.n):
        xf = x.copy()
        xf[i] = rp.lower[i] if x[i] > 0.5 else 1.0
        true.append(rp.evaluate(xf)["objective"] - f0)
    big = np.abs(true) > 0.1 * np.max(np.abs(true))
    assert np.all(np.sign(s[big]) == np.sign(np.array(true)[big]))


def test_peak_criterion_has_no_gradient_and_its_f_is_the_plain_peak():
    prob, rp = reduced_problem("dispersion", GRID, criterion="peak")
    x = np.full(rp.n, 0.5)
    e = rp.evaluate(x, peak=True)
    assert rp.f(x) == pytest.approx(e["peak"] / prob.scene.input_energy(), rel=1e-12)
    with pytest.raises(Exception, match="no gradient"):
        rp.grad(x)


# ------------------------------------------------------------------ passes
def linear_problem(sign: float):
    """12 bits, f = w . x: its gradient ranks every single flip exactly (sign = 1) or exactly
    backwards (sign = -1, a deliberately wrong gradient)."""
    w = np.linspace(-1.0, 1.0, 12)
    return CountingProblem(lambda x: float(w @ x), lambda x: sign * w,
                           np.zeros(12), np.ones(12), np.zeros(12), [], discrete_values=(0.0, 1.0))


@pytest.mark.parametrize("sign,passes", [(1.0, ["small"]), (-1.0, ["small", "mixed"])])
def test_auto_passes_hedge_only_when_the_sensitivities_rank_poorly(sign, passes):
    res = get_optimizer("discrete").run(linear_problem(sign), progress=False)
    rank = res.info["rank_correlation"]
    # (not exactly +-1: a flip measured at several designs ties in its prediction, and its
    # measured changes differ in the last bits, so the tie is broken at random)
    assert rank["moves"] >= 12 and rank["spearman"] == pytest.approx(sign, abs=0.01)
    assert res.info["passes"] == passes
    assert res.objective == pytest.approx(np.linspace(-1, 1, 12)[:6].sum(), rel=1e-12)
    both = get_optimizer("discrete", passes="small+mixed").run(linear_problem(sign), progress=False)
    assert both.info["passes"] == ["small", "mixed"]  # an explicit setting runs both


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_finished_search_resumed_runs_nothing_again(tmp_path, sign):
    """Was: the last step's verified designs were not in the saved state, so resuming a finished
    run re-ran them (hex_min_end: 506 analyses fresh, 568 after a resume)."""
    first = get_optimizer("discrete").run(linear_problem(sign), out_dir=tmp_path / "run", progress=False)
    p = linear_problem(sign)
    again = get_optimizer("discrete").run(p, out_dir=tmp_path / "run", resume=True, progress=False)
    assert p.n_forward == 0 and p.n_adjoint == 0
    assert (again.n_forward, again.n_adjoint, again.objective) == (first.n_forward, first.n_adjoint, first.objective)
    np.testing.assert_array_equal(again.x, first.x)


@pytest.mark.parametrize("name", ["flip_search", "greedy_search"])
def test_a_finished_baseline_search_resumed_runs_nothing_again(tmp_path, name):
    """The baselines' last sweep (the one that found no improving move) is in the final state too."""
    first = get_optimizer(name).run(linear_problem(1.0), out_dir=tmp_path / "run", progress=False)
    p = linear_problem(1.0)
    again = get_optimizer(name).run(p, out_dir=tmp_path / "run", resume=True, progress=False)
    assert p.n_forward == 0
    assert (again.n_forward, again.objective) == (first.n_forward, first.objective)


def test_auto_passes_say_why_no_rank_correlation_was_measured():
    # 2 bits, 4 designs: fewer verified single flips than the rule needs, so it hedges (runs
    # both passes)
    w = np.array([-1.0, 0.5])
    prob = CountingProblem(lambda x: float(w @ x), lambda x: w.copy(), np.zeros(2), np.ones(2),
                           np.zeros(2), [], discrete_values=(0.0, 1.0))
    res = get_optimizer("discrete").run(prob, progress=False)
    assert res.info["rank_correlation"]["spearman"] is None and "fewer than" in res.info["rank_correlation"]["reason"]
    assert res.info["passes"] == ["small", "mixed"] and res.objective == -1.0


# ------------------------------------------------------------------ resume
def test_discrete_search_resumes_to_the_uninterrupted_result(tmp_path):
    prob, rp = reduced_problem("dispersion", {**GRID, "n_max": 3}, criterion="peak")
    whole = get_optimizer("discrete").run(rp, progress=False, out_dir=tmp_path / "whole")
    get_optimizer("discrete").run(rp, 1, progress=False, out_dir=tmp_path / "split")
    resumed = get_optimizer("discrete").run(rp, progress=False, out_dir=tmp_path / "split", resume=True)
    np.testing.assert_array_equal(whole.x, resumed.x)
    assert whole.objective == resumed.objective and whole.n_forward == resumed.n_forward
    assert [r["objective"] for r in whole.history] == [r["objective"] for r in resumed.history]
    # a finished run resumed again returns its answer (the best of the passes, not the last
    # iterate) and its facts, without an evaluation
    again = get_optimizer("discrete").run(rp, progress=False, out_dir=tmp_path / "whole", resume=True)
    np.testing.assert_array_equal(again.x, whole.x)
    assert again.objective == whole.objective and again.info == whole.info
    assert again.n_forward == whole.n_forward


# ------------------------------------------------------------------ the GA
def test_ga_offspring_are_all_new_designs():
    # 12 bits, 4096 designs: every child of every generation is a design not seen before,
    # so each generation adds exactly population - elites analyses
    w = np.linspace(-1.0, 1.0, 12)
    prob = CountingProblem(lambda x: float(w @ x), lambda x: w.copy(), np.zeros(12), np.ones(12),
                           np.full(12, 0.5), [], discrete_values=(0.0, 1.0))
    res = get_optimizer("bga", population=20).run(prob, 30, progress=False, seed=4)
    counts = [r["n_forward"] for r in res.history]
    assert counts[0] == 20 and np.all(np.diff(counts) == 19)
    assert res.info["distinct_designs"] == res.n_forward == counts[-1]
    assert res.info["duplicates"] == 0 and res.info["seed"] == 4


def test_ga_counts_duplicates_when_the_design_space_is_exhausted():
    # 4 bits = 16 designs, population 10 for 5 generations: 10 + 45 > 16 children
    prob = CountingProblem(lambda x: float(x.sum()), lambda x: np.ones(4), np.zeros(4), np.ones(4),
                           np.full(4, 0.5), [], discrete_values=(0.0, 1.0))
    res = get_optimizer("bga", population=10).run(prob, 5, progress=False, seed=0)
    assert res.n_forward == res.info["distinct_designs"] == 16
    assert res.info["duplicates"] == 10 + 5 * 9 - 16
    assert res.objective == 0.0


def test_archive_runs_each_design_once():
    calls = []
    prob = CountingProblem(lambda x: calls.append(x.copy()) or float(x.sum()), lambda x: np.ones(3),
                           np.zeros(3), np.ones(3), np.zeros(3), [])
    from topopt_gran.optim.base import RunContext

    ctx = RunContext(optimizer=get_optimizer("discrete"), problem=prob, fingerprint="t", out_dir=None,
                     max_iter=1, progress=False, callback=None, saved=None)
    archive = Archive()
    values = (np.zeros(3), np.ones(3))
    highs = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 1]], dtype=bool)
    rows = archive.evaluate(ctx, highs, values)
    rows2 = archive.evaluate(ctx, highs[::-1], values)
    assert len(calls) == 2 and list(rows[:, 0]) == [1.0, 1.0, 2.0] and list(rows2[:, 0]) == [2.0, 1.0, 1.0]


# ------------------------------------------------------------------ optimize end to end
def test_optimize_default_returns_a_0_1_design_whose_peak_a_fresh_simulation_confirms(tmp_path):
    r = optimize("dispersion", None, {**GRID, "n_max": 3}, out=tmp_path, progress=False)
    assert r["optimizer"] == "discrete" and r["criterion"] == "peak"
    prob, rp = reduced_problem("dispersion", {**GRID, "n_max": 3})
    x = np.asarray(r["x"])
    lo, hi = rp.discrete_values
    assert np.all((x == lo) | (x == hi)) and r["greyness"] == 0.0 and r["n_intruders"] == 3
    # a fresh simulation of the design, independent of the reduced problem's evaluation
    pk = PeakValue(ParticleEnergy(prob.scene.groups["targets"]))
    simulate(prob.scene, prob.t_end, rp.integrator, rp.dt, observers=[pk], props=rp.props(x))
    assert r["peak"] == pytest.approx(pk.result()["peak"], rel=1e-12)
    assert r["criterion_value"] == pytest.approx(pk.result()["peak"] / prob.scene.input_energy(), rel=1e-12)
    saved = json.loads((tmp_path / "result.json").read_text())
    assert saved["x"] == r["x"] and saved["peak_unit"] == "J"
    assert (tmp_path / "design.png").exists() and (tmp_path / "energy.png").exists()


def test_energy_picture_curve_peaks_at_the_reported_peak_2x(tmp_path):
    from topopt_gran.studies.postprocess import peak_trace

    prob, rp = reduced_problem("hex_min_end", HEX)
    tr = peak_trace(rp, rp.x0, 2 * rp.t_end, n_samples=37)
    e = rp.evaluate(rp.x0, t_end=2 * rp.t_end, peak=True)
    assert np.max(tr["max"]) == tr["peak"] == pytest.approx(e["peak"], rel=1e-12)
    assert tr["t"][-1] == pytest.approx(2 * rp.t_end, rel=1e-9)


# ------------------------------------------------------------------ MMA on the intruder problems
def test_reference_magnitudes_scale_only_large_constraints():
    from topopt_gran.optim.nlopt_opt import reference_magnitudes

    lo, hi = np.array([3.4e5, -np.inf, 1.0]), np.array([np.inf, 20.3, 4.0])
    np.testing.assert_array_equal(reference_magnitudes(lo, hi, np.array([10.0, 5.0, 2e3])), [3.4e5, 1.0, 2e3])


def test_mma_on_the_relaxed_intruder_problem_uses_the_volume_budget():
    # volume <= n_max alone (srv=false, the equality stated as an upper bound): MMA must place
    # intruders (objective well below the empty design's), not jump to the empty design
    prob, rp = reduced_problem("dispersion", {**GRID, "n_max": 3, "srv": "false"})
    res = get_optimizer("mma", equalities="upper").run(rp, 40, progress=False)
    empty = rp.evaluate(rp.lower)["objective"]
    assert res.constraint_violation <= 1e-6
    assert rp.constraints[0].value(res.x) == pytest.approx(rp.constraints[0].upper, rel=1e-3)
    assert res.objective < 0.8 * empty


def test_mma_refuses_an_equality_with_advice():
    prob, rp = reduced_problem("dispersion", {**GRID, "n_max": 3})
    with pytest.raises(Exception, match="equalities=upper"):
        get_optimizer("mma").run(rp, 2, progress=False)
