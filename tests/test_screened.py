"""The multi-fidelity GA (screened_bga): the GA on a cheaper model, verification and polish on the problem.

Analytic problems small enough to enumerate: the answer is judged by the problem's own values only,
its counts are the designs each model ran, and a resumed run ends where the uninterrupted one does.
"""
import itertools
import json

import numpy as np
import pytest

from topopt_gran.errors import InputError
from topopt_gran.optim import CountingProblem, get_optimizer
from topopt_gran.studies.prepare import attach_screen, reduced_problem

N = 10
RNG = np.random.default_rng(3)
Q = RNG.normal(size=(N, N))
Q = 0.5 * (Q + Q.T)
B = RNG.normal(size=N)


def fine_f(x):
    return float(x @ Q @ x + B @ x)


def screen_f(x, bias):
    return fine_f(x) + bias * float(np.sin(7.0 * x).sum())  # ranks like f, not exactly


def counted(f):
    seen = set()

    def wrapped(x):
        seen.add(np.asarray(x).tobytes())
        return f(x)
    return wrapped, seen


def problem(bias=0.3, cost=0.1):
    f, fine_seen = counted(fine_f)
    s, screen_seen = counted(lambda x: screen_f(x, bias))
    args = (lambda x: np.zeros(N), np.zeros(N), np.ones(N), np.zeros(N), [])
    p = CountingProblem(f, *args, discrete_values=(0.0, 1.0))
    p.screen = CountingProblem(s, *args, discrete_values=(0.0, 1.0))
    p.screen_cost = cost
    return p, fine_seen, screen_seen


def brute_force():
    designs = np.array(list(itertools.product([0.0, 1.0], repeat=N)))
    values = np.array([fine_f(x) for x in designs])
    return designs[np.argmin(values)], values.min()


OPTS = dict(generations=6, population=12, verify=4, polish=3)


def test_finds_the_enumerated_optimum_and_counts_what_each_model_ran():
    p, fine_seen, screen_seen = problem()
    res = get_optimizer("screened_bga", **OPTS).run(p, seed=1, progress=False)
    x_opt, f_opt = brute_force()
    assert res.objective == pytest.approx(f_opt, rel=1e-12)
    np.testing.assert_array_equal(res.x, x_opt)
    info = res.info
    assert info["distinct_designs"] == len(fine_seen) == res.n_forward
    assert info["screen_analyses"] == len(screen_seen)
    assert info["equivalent_analyses"] == pytest.approx(res.n_forward + 0.1 * len(screen_seen))
    assert len(screen_seen) < 2 ** N  # the GA did not simply enumerate the screen


def test_the_answer_is_judged_by_the_problem_never_by_the_screen():
    # a screen that ranks designs exactly backwards: the answer is still a design the problem ran,
    # with the problem's value, and no worse than the start
    p, fine_seen, _ = problem()
    p.screen = CountingProblem(lambda x: -fine_f(x), lambda x: np.zeros(N), np.zeros(N), np.ones(N),
                               np.zeros(N), [], discrete_values=(0.0, 1.0))
    res = get_optimizer("screened_bga", **OPTS).run(p, seed=1, progress=False)
    assert res.objective == pytest.approx(fine_f(res.x), rel=1e-12)
    assert res.x.tobytes() in fine_seen
    assert res.objective <= fine_f(np.zeros(N))


def test_a_resumed_run_ends_where_the_uninterrupted_one_does(tmp_path):
    straight = get_optimizer("screened_bga", **OPTS).run(problem()[0], seed=2, progress=False)
    out = tmp_path / "run"
    first = get_optimizer("screened_bga", **OPTS).run(problem()[0], max_iter=1, out_dir=out, seed=2,
                                                      progress=False)
    assert first.n_iter == 1 and (out / "screen" / "state.json").exists()
    p, _, screen_seen = problem()
    resumed = get_optimizer("screened_bga", **OPTS).run(p, out_dir=out, resume=True, progress=False)
    np.testing.assert_array_equal(resumed.x, straight.x)
    assert resumed.objective == straight.objective
    assert resumed.info == straight.info
    assert resumed.n_forward == straight.n_forward
    assert json.loads((out / "state.json").read_text())["optimizer_state"]["seed"] == 2
    # the GA's finished run is not repeated: the resumed run screens only the polish's new flips
    ga_archive = json.loads((out / "screen" / "state.json").read_text())["optimizer_state"]["archive"]
    assert len(screen_seen) == resumed.info["screen_analyses"] - len(ga_archive)
    # a finished run resumed runs nothing and reports the same counts
    p, fine_seen, screen_seen = problem()
    again = get_optimizer("screened_bga", **OPTS).run(p, out_dir=out, resume=True, progress=False)
    assert not fine_seen and not screen_seen
    assert (again.n_forward, again.info, again.objective) == (straight.n_forward, straight.info, straight.objective)


def test_without_a_screening_model_it_says_how_to_get_one():
    p, _, _ = problem()
    del p.screen
    with pytest.raises(InputError, match="problem.screen"):
        get_optimizer("screened_bga").run(p, progress=False)


def test_the_screening_model_is_the_problem_at_a_larger_time_step():
    prob, rp = reduced_problem("hex_min_end", {"k": 3, "t_end": 2e-3, "dt": 2e-6})
    x = np.full(rp.n, 1.0)
    attach_screen(rp, prob, 1.0)
    assert rp.screen.f(x) == rp.f(x) and rp.screen_cost == 1.0  # the same problem
    attach_screen(rp, prob, 4.0)
    assert rp.screen.dt == pytest.approx(4 * rp.dt, rel=1e-12) and rp.screen.n == rp.n
    assert rp.screen_cost == pytest.approx(0.25, rel=1e-3)
    rp.x0 = np.linspace(0.0, 1.0, rp.n)
    attach_screen(rp, prob, 4.0)
    np.testing.assert_array_equal(rp.screen.x0, rp.x0)  # a run's --x0 starts the screening GA too
    coarse = reduced_problem("hex_min_end", {"k": 3, "t_end": 2e-3, "dt": 8e-6})[1]
    assert rp.screen.f(x) == pytest.approx(coarse.f(x), rel=1e-12)  # what --set dt=8e-6 computes


def test_an_unstable_screen_for_an_explicit_integrator_is_refused():
    prob, rp = reduced_problem("dispersion", {"rows": 4, "cols": 4, "t_end": 4e-4}, integrator="verlet")
    with pytest.raises(InputError, match="screen_factor"):
        attach_screen(rp, prob, 1e4)


def test_the_hexagonal_problems_recommend_it_and_optimize_runs_it_when_none_is_named(tmp_path):
    from topopt_gran.studies.optimize import optimize

    tiny = {"k": 3, "t_end": 3e-4, "dt": 2e-6}
    r = optimize("hex_min_end", None, tiny, max_iter=1, seed=0, out=tmp_path, progress=False, pictures=False,
                 options={"generations": 1, "population": 4, "verify": 2})
    assert r["optimizer"] == "screened_bga" and r["greyness"] == 0.0
    assert r["info"]["screen_analyses"] >= 4 and r["info"]["screen_cost"] == pytest.approx(0.25, rel=0.02)
    assert (tmp_path / "screen" / "state.json").exists()
    assert optimize("dispersion", None, {"rows": 4, "cols": 4, "t_end": 4e-4, "n_max": 3}, max_iter=1,
                    out=tmp_path / "d", progress=False, pictures=False)["optimizer"] == "discrete"


@pytest.mark.parametrize("name", ["hex_min_end", "hex_min_center", "hex_max_sides", "fcc_material"])
def test_the_material_problems_recommend_it(name):
    """The steel/PTFE problems, whose flips the adjoint does not rank (docs/optimisers.md); the
    intruder problems keep the discrete search."""
    from topopt_gran.model.problem import build_problem

    assert build_problem(name).optimization.optimizer == "screened_bga"
    for other in ("dispersion", "deflection", "cube_dispersion"):
        assert build_problem(other).optimization.optimizer in (None, "discrete")


def test_the_command_line_runs_the_recommended_optimiser_with_its_options(tmp_path, capsys):
    from topopt_gran.cli.app import main

    args = ["optimize", "hex_min_end", "--set", "k=3", "--set", "t_end=3e-4", "--set", "dt=2e-6", "--seed", "0",
            "--option", "generations=1", "--option", "population=4", "--option", "verify=2", "--max-iter", "1",
            "--out", str(tmp_path / "run"), "--quiet"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "hex_min_end with screened_bga" in out and "on the screening model (each 0.25" in out
