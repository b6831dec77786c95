"""Optimiser layer: adapters on analytic problems, GA, state, resume and failures."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from topopt_gran.errors import InputError
from topopt_gran.optim import CountingProblem, FunctionConstraint, get_optimizer, optimizer_names
from topopt_gran.optim.state import FAILED_FILE, HISTORY_FILE, STATE_FILE

GRADIENT = ["ipopt", "mma", "ccsaq", "slsqp"]
# Tight enough for 1e-5 on the design: Ipopt stays ~sqrt(mu) inside active bounds,
# CCSAQ's small conservative steps trigger xtol early at the defaults.
TIGHT = {"ipopt": {"tol": 1e-10}, "ccsaq": {"xtol_rel": 1e-12, "ftol_rel": 1e-15}}

C = np.array([1.0, 2.0, 3.0, 0.5])


def quadratic(lower=-np.inf, upper=4.0, fingerprint="quadratic"):
    """min sum (x - C)^2, 0 <= x <= 2.5, lower <= sum x <= upper."""
    total = FunctionConstraint(lambda x: float(x.sum()), lambda x: np.ones(x.size),
                       lower=lower, upper=upper, name="sum")
    return CountingProblem(lambda x: float(np.sum((x - C) ** 2)), lambda x: 2.0 * (x - C),
                           np.zeros(4), np.full(4, 2.5), np.full(4, 0.5), [total],
                           fingerprint=fingerprint)


# x = clip(C - t, 0, 2.5) with t chosen so that the sum constraint is active
X_INEQ = np.array([1 / 3, 4 / 3, 7 / 3, 0.0])  # sum x <= 4   (t = 2/3)
X_EQ = np.array([2 / 3, 5 / 3, 2.5, 1 / 6])    # sum x == 5   (t = 1/3, upper bound active)


def run(name, problem, max_iter=300, **kw):
    kw.setdefault("progress", False)
    return get_optimizer(name, **TIGHT.get(name, {})).run(problem, max_iter, **kw)


def same_history(a, b):
    """Histories equal except for wall time."""
    strip = [{k: v for k, v in row.items() if k != "wall_time_s"} for row in a]
    return strip == [{k: v for k, v in row.items() if k != "wall_time_s"} for row in b]


# ----------------------------------------------------------- gradient adapters
@pytest.mark.parametrize("name", GRADIENT)
def test_inequality_quadratic(name):
    res = run(name, quadratic())
    assert res.success, res.status
    np.testing.assert_allclose(res.x, X_INEQ, atol=1e-5)
    assert res.constraint_violation < 1e-6
    assert res.n_forward > 0 and res.n_adjoint > 0
    assert res.history[-1]["n_forward"] == res.n_forward


@pytest.mark.parametrize("name", ["mma", "ccsaq"])
def test_two_sided_constraint_nlopt(name):
    res = run(name, quadratic(lower=1.0, upper=4.0))
    np.testing.assert_allclose(res.x, X_INEQ, atol=1e-5)


@pytest.mark.parametrize("name", ["ipopt", "slsqp"])
def test_equality_quadratic(name):
    res = run(name, quadratic(lower=5.0, upper=5.0))
    assert res.success, res.status
    np.testing.assert_allclose(res.x, X_EQ, atol=1e-5)


@pytest.mark.parametrize("name", ["mma", "ccsaq"])
def test_mma_refuses_equality(name):
    with pytest.raises(InputError, match="equality.*slsqp or ipopt"):
        run(name, quadratic(lower=5.0, upper=5.0))


def test_counting_problem_counts_one_forward_per_x():
    p = quadratic()
    x = np.full(4, 0.3)
    p.f(x), p.grad(x), p.f(x)
    assert (p.n_forward, p.n_adjoint) == (1, 1)
    p.grad(x + 0.1)
    assert (p.n_forward, p.n_adjoint) == (2, 2)


def test_max_iter_is_respected():
    res = run("ipopt", quadratic(), max_iter=3)
    assert res.status == "max_iter" and res.n_iter == 3
    assert [r["iter"] for r in res.history] == [0, 1, 2, 3]
    res = run("mma", quadratic(), max_iter=7)
    assert res.n_iter == 7 and len(res.history) == 7


# ----------------------------------------------------------- genetic algorithm
W = np.array([0.3, -1.0, 0.2, -0.4, -2.0, 0.1, -0.7, 0.5])
K = 3


def bits_problem(fail_when=None, fingerprint="bits"):
    """Set at most K of 8 bits to minimise sum w_i x_i: the K most negative w (4 are < 0)."""
    def f(x):
        if fail_when is not None and fail_when(x):
            raise RuntimeError("simulated Newton failure")
        return float(W @ x)

    count = FunctionConstraint(lambda x: float(x.sum()), lambda x: np.ones(x.size), upper=K, name="n_max")
    return CountingProblem(f, lambda x: W.copy(), np.zeros(W.size), np.ones(W.size),
                           np.full(W.size, 0.5), [count], discrete_values=(0.0, 1.0),
                           fingerprint=fingerprint)


BITS_OPT = np.zeros(W.size)
BITS_OPT[np.argsort(W)[:K]] = 1.0


def ga(**opts):
    opts.setdefault("population", 20)
    return get_optimizer("bga", **opts)


def test_ga_finds_discrete_optimum():
    # Default lambda = 50; this finds the optimum for 36 of seeds 0..39 (docs/optimisers.md).
    res = get_optimizer("bga").run(bits_problem(), 40, progress=False, seed=0)
    np.testing.assert_array_equal(res.x, BITS_OPT)
    assert res.objective == pytest.approx(W @ BITS_OPT)
    assert res.n_adjoint == 0 and res.n_forward > 0
    assert res.greyness == 0.0 and res.constraint_violation == 0.0


def test_ga_reproducible_with_seed():
    a = ga().run(bits_problem(), 15, progress=False, seed=11)
    b = ga().run(bits_problem(), 15, progress=False, seed=11)
    np.testing.assert_array_equal(a.x, b.x)
    assert same_history(a.history, b.history)
    c = ga().run(bits_problem(), 15, progress=False, seed=12)
    assert not same_history(a.history, c.history)


def test_ga_resume_equals_uninterrupted(tmp_path):
    whole = ga().run(bits_problem(), 10, out_dir=tmp_path / "whole", progress=False, seed=5)
    ga().run(bits_problem(), 5, out_dir=tmp_path / "split", progress=False, seed=5)
    resumed = ga().run(bits_problem(), 10, out_dir=tmp_path / "split", resume=True,
                       progress=False)
    np.testing.assert_array_equal(whole.x, resumed.x)
    assert whole.objective == resumed.objective
    assert (whole.n_forward, whole.n_iter) == (resumed.n_forward, resumed.n_iter)
    assert same_history(whole.history, resumed.history)
    saved = [json.loads((tmp_path / d / STATE_FILE).read_text()) for d in ("whole", "split")]
    assert saved[0]["optimizer_state"] == saved[1]["optimizer_state"]


def test_ga_killed_by_ctrl_c_resumes_to_same_result(tmp_path):
    whole = ga().run(bits_problem(), 10, progress=False, seed=8)
    done = {"iter": -1}

    def interrupt_after_gen2(x):
        if done["iter"] >= 2:  # Ctrl-C in the next generation that evaluates a new design
            raise KeyboardInterrupt
        return False

    with pytest.raises(KeyboardInterrupt):
        ga().run(bits_problem(interrupt_after_gen2), 10, out_dir=tmp_path, progress=False,
                 seed=8, callback=lambda row: done.update(iter=row["iter"]))
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert state["status"] == "interrupted" and 2 <= state["iteration"] < 10
    resumed = ga().run(bits_problem(), 10, out_dir=tmp_path, resume=True, progress=False)
    np.testing.assert_array_equal(whole.x, resumed.x)
    assert whole.n_forward == resumed.n_forward
    assert same_history(whole.history, resumed.history)


def test_ga_failed_individuals_get_inf_and_run_goes_on(tmp_path):
    # Every design evaluated in generation 3 fails: elites carry the run on.
    gen = {"k": None}

    def fail_in_gen3(x):
        return gen["k"] == 3

    res = ga().run(bits_problem(fail_in_gen3), 8, out_dir=tmp_path, progress=False, seed=1,
                   callback=lambda row: gen.update(k=row["iter"] + 1))
    assert res.success and res.n_iter == 8
    failed = json.loads((tmp_path / FAILED_FILE).read_text())
    assert "simulated Newton failure" in failed["error"] and failed["last_completed_iteration"] == 2
    state = json.loads((tmp_path / STATE_FILE).read_text())
    fitness = state["optimizer_state"]["population"]["fitness"]
    assert "inf" not in fitness[:1]  # the elite survived


# ----------------------------------------------------------- failures and resume
@pytest.mark.parametrize("name", GRADIENT)
def test_crash_in_objective_stops_cleanly(tmp_path, name):
    p = quadratic()
    inner = p._f
    calls = {"n": 0}

    def flaky(x):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("Newton did not converge")
        return inner(x)

    p._f = flaky
    res = run(name, p, out_dir=tmp_path)
    assert res.status.startswith("failed:") and "Newton did not converge" in res.status
    failed = json.loads((tmp_path / FAILED_FILE).read_text())
    assert "Newton did not converge" in failed["error"] and len(failed["x"]) == 4
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert state["status"].startswith("failed:")
    last = state["history"][-1]
    np.testing.assert_array_equal(res.x, state["x_current"])
    assert res.objective == last["objective"] and np.isfinite(res.objective)


@pytest.mark.parametrize("name", GRADIENT)
def test_gradient_resume_continues(tmp_path, name):
    first = run(name, quadratic(), max_iter=4, out_dir=tmp_path)
    assert first.n_iter == 4
    res = run(name, quadratic(), max_iter=300, out_dir=tmp_path, resume=True)
    np.testing.assert_allclose(res.x, X_INEQ, atol=1e-5)
    iters = [r["iter"] for r in res.history]
    assert iters == sorted(set(iters)) and iters[:len(first.history)] == [
        r["iter"] for r in first.history]
    assert res.n_forward > first.n_forward


def test_resume_with_other_fingerprint_raises(tmp_path):
    ga().run(bits_problem(), 2, out_dir=tmp_path, progress=False, seed=0)
    with pytest.raises(InputError, match="'bits'.*'other-problem'"):
        ga().run(bits_problem(fingerprint="other-problem"), 4, out_dir=tmp_path, resume=True)
    with pytest.raises(InputError, match="optimiser 'bga'"):
        run("mma", bits_problem(), out_dir=tmp_path, resume=True)
    with pytest.raises(InputError, match="population"):
        get_optimizer("bga", population=10).run(bits_problem(), 4, out_dir=tmp_path, resume=True)


def test_fresh_run_does_not_overwrite_saved_state(tmp_path):
    ga().run(bits_problem(), 2, out_dir=tmp_path, progress=False, seed=0)
    with pytest.raises(InputError, match="--resume"):
        ga().run(bits_problem(), 2, out_dir=tmp_path, progress=False, seed=0)
    with pytest.raises(InputError, match="nothing to resume"):
        ga().run(bits_problem(), 2, out_dir=tmp_path / "empty", resume=True)


@pytest.mark.parametrize("name", ["ipopt", "mma", "bga"])
def test_state_written_atomically_every_iteration(tmp_path, name):
    seen = []

    def check(row):
        files = sorted(os.listdir(tmp_path))
        # no temp file left behind; the lock of the running run, and the gradient runs' evaluation record
        record = ["evaluations.jsonl"] if name != "bga" else []
        assert files == sorted([HISTORY_FILE, STATE_FILE, "run.lock", *record]), files
        state = json.loads((tmp_path / STATE_FILE).read_text())
        assert state["iteration"] == row["iter"] and state["history"][-1] == row
        lines = (tmp_path / HISTORY_FILE).read_text().splitlines()
        assert len(lines) == len(state["history"]) + 1
        seen.append(row["iter"])

    problem = bits_problem() if name == "bga" else quadratic()
    opt = ga() if name == "bga" else get_optimizer(name)
    opt.run(problem, 5, out_dir=tmp_path, progress=False, seed=0, callback=check)
    assert len(seen) >= 5


# ----------------------------------------------------------- input checks
def test_registry_and_options():
    assert set(optimizer_names()) >= {"ipopt", "mma", "ccsaq", "slsqp", "bga"}
    with pytest.raises(InputError, match="unknown optimiser 'knitro'.*ipopt"):
        get_optimizer("knitro")
    with pytest.raises(InputError, match="no option.*popsize.*population"):
        get_optimizer("bga", popsize=10)


def test_bad_problem_input():
    p = quadratic()
    p.x0 = np.array([0.5, 0.5, 3.0, 0.5])
    with pytest.raises(InputError, match=r"x0\[2\] = 3.0 is outside"):
        run("mma", p)
    p.x0 = np.full(3, 0.5)
    with pytest.raises(InputError, match="x0 has shape"):
        run("mma", p)
    with pytest.raises(InputError, match="max_iter"):
        run("mma", quadratic(), max_iter=-1)


def overshoot_problem():
    """min (x0-3)^2 + (x1-1)^2 from 0; Ipopt's first trial step lands at x0 ~ 3.47 > 3.2."""
    def f(x):
        if x[0] > 3.2:
            raise RuntimeError("simulation diverged")
        return float((x[0] - 3) ** 2 + (x[1] - 1) ** 2)

    return CountingProblem(f, lambda x: 2 * (x - [3.0, 1.0]), [0, 0], [10, 10], [0, 0])


def test_ipopt_backtracks_over_failed_trial_point(tmp_path):
    res = get_optimizer("ipopt", on_failure="backtrack").run(
        overshoot_problem(), 50, out_dir=tmp_path / "bt", progress=False)
    assert res.status == "converged"
    np.testing.assert_allclose(res.x, [3.0, 1.0], atol=1e-6)
    assert "simulation diverged" in json.loads((tmp_path / "bt" / FAILED_FILE).read_text())["error"]
    stopped = get_optimizer("ipopt").run(overshoot_problem(), 50, progress=False)
    assert stopped.status.startswith("failed:")


@pytest.mark.parametrize("name", ["ipopt", "mma"])
def test_ctrl_c_in_gradient_run_leaves_resumable_state(tmp_path, name):
    p = quadratic()
    inner, calls = p._f, {"n": 0}

    def interrupted(x):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return inner(x)

    p._f = interrupted
    with pytest.raises(KeyboardInterrupt):
        run(name, p, out_dir=tmp_path)
    state = json.loads((tmp_path / STATE_FILE).read_text())
    assert state["status"] == "interrupted" and state["history"]
    res = run(name, quadratic(), out_dir=tmp_path, resume=True)
    np.testing.assert_allclose(res.x, X_INEQ, atol=1e-5)


def test_ga_uses_f_many_and_survives_its_failures(tmp_path):
    p = bits_problem()
    batches = []

    def f_many(X):
        batches.append(len(X))
        p.n_forward += len(X)  # a real problem counts its own transient analyses
        values = X @ W
        values[X[:, 0] == 1] = np.nan  # these designs "failed" in a parallel worker
        return values

    p.f_many = f_many
    res = ga().run(p, 10, out_dir=tmp_path, progress=False, seed=2)
    assert res.success and len(batches) >= 2 and sum(batches) == res.n_forward
    assert res.x[0] == 0.0 and res.n_adjoint == 0
    assert "non-finite" in json.loads((tmp_path / FAILED_FILE).read_text())["error"]
