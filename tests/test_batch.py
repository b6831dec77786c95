"""Batch evaluation (topopt_gran.batch) and the sweep command.

Dask tests share one LocalCluster on loopback (2 workers, 1 thread each);
the problem is the small hexagonal packing (k = 3, 11 design variables) over
0.5 ms, ~0.06 s per transient.
"""
import functools
import json
import os

import numpy as np
import pytest

from topopt_gran.batch import (BatchEvaluator, ProblemSpec, attach_batch, evaluate_many, problem_for,
                               resolve_executor)
from topopt_gran.batch.differences import central_difference, central_differences
from topopt_gran.cli.app import main
from topopt_gran.errors import InputError

SPEC = ProblemSpec("hex_min_end", {"k": 3}, t_end=5e-4)


def designs(n=6, seed=0):
    rp = problem_for(SPEC)
    rng = np.random.default_rng(seed)
    X = np.where(rng.random((n, rp.n)) < 0.5, rp.lower, rp.upper)
    X[-1] = rp.x0  # a grey design too
    return X


def reference(X, gradients=False):
    """In-process, straight through the ReducedProblem."""
    rp = problem_for(SPEC)
    if not gradients:
        return np.array([rp.evaluate(x)["objective"] for x in X]), None
    fs, gs = [], []
    for x in X:
        fs.append(rp.f(x))
        gs.append(rp.grad(x))
    return np.array(fs), np.array(gs)


def exit_once(marker, index, attempt, victim=1):
    """Fault injection: the worker running task ``victim`` dies, the first time only."""
    if index == victim and not os.path.exists(marker):
        with open(marker, "w") as fh:
            fh.write(str(os.getpid()))
        os._exit(1)


def raise_on(index, attempt, victim=2):
    if index == victim:
        raise MemoryError("injected")


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None, host="127.0.0.1",
                                       scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    c = distributed.Client(cluster, set_as_default=False)
    yield c
    c.close()
    cluster.close()


# ----------------------------------------------------------------------------- spec, in-process
def test_spec_rebuilds_the_same_problem_once_per_process():
    rp = problem_for(SPEC)
    assert problem_for(ProblemSpec("hex_min_end", {"k": 3}, t_end=5e-4)) is rp  # cached by key
    again = ProblemSpec.from_reduced(rp)
    assert again.build().fingerprint == rp.fingerprint
    assert hash(again) == hash(ProblemSpec.from_reduced(rp))
    # the integrator's options travel with the spec (a worker steps as the run does) and key it
    fast = ProblemSpec("hex_min_end", {"k": 3}, t_end=5e-4, integrator_options=(("guess", "extrapolated"),))
    rebuilt = fast.build()
    assert rebuilt.integrator_options == {"guess": "extrapolated"}
    shipped = ProblemSpec.from_reduced(rebuilt)
    assert shipped.integrator_options == (("guess", "extrapolated"),)
    assert shipped.build().fingerprint == rebuilt.fingerprint
    assert fast.key() != SPEC.key() and rebuilt.fingerprint != rp.fingerprint
    with pytest.raises(InputError, match="executor"):
        resolve_executor("threads", None)
    with pytest.raises(InputError, match="only used by the dask"):
        resolve_executor("processes", "tcp://127.0.0.1:1")
    assert resolve_executor(None, "processes") == ("processes", None)
    assert resolve_executor(None, "local") == ("dask", "local")


def test_inprocess_objectives_gradients_and_failures():
    X = designs(4)
    ref_f, ref_g = reference(X, gradients=True)
    X_bad = np.vstack([X, X[:1]])
    X_bad[-1, 0] = np.nan
    res = evaluate_many(SPEC, X_bad, gradients=True)
    assert res.executor == "inprocess" and res.status == ["ok"] * 4 + ["failed"]
    assert np.array_equal(res.objectives[:4], ref_f) and np.array_equal(res.gradients[:4], ref_g)
    assert np.isnan(res.objectives[4]) and np.isnan(res.gradients[4]).all()
    assert res.errors[4].startswith("InputError: design variable 0 is nan")
    assert res.attempts[4] == 1  # deterministic errors are not retried
    assert res.failed == [4] and np.isinf(res.objectives_or_inf()[4])
    # an unexpected exception is retried, then reported
    res = evaluate_many(SPEC, X[:3], before_task=raise_on, retries=2)
    assert res.status == ["ok", "ok", "failed"] and res.attempts[2] == 3
    assert res.errors[2] == "MemoryError: injected"


def test_one_record_shape_and_one_retry_policy_for_every_outcome():
    """A task that returns, raises or loses its worker gives the same record; the one policy retries
    only what may pass on another attempt (not a TopoptGranError), as long as retries are left."""
    from topopt_gran.batch.results import lost_record
    from topopt_gran.batch.retry import RetryPolicy
    from topopt_gran.batch.worker import run_task

    def refuse():
        raise InputError("bad input")

    ok = run_task(sum, ((1, 2),), None, 0, 1)
    flaky = run_task(sum, ((1, 2),), raise_on, 2, 1)
    wrong = run_task(refuse, (), None, 3, 1)
    lost = lost_record(4, 1, OSError("gone"))
    assert set(ok) == set(flaky) == set(wrong) == set(lost)
    assert ok["status"] == "ok" and ok["value"] == 3 and ok["error"] is None
    assert flaky["error"] == "MemoryError: injected" and wrong["error"] == "InputError: bad input"
    assert lost["error"] == "lost worker: OSError: gone" and lost["worker"] is None
    policy = RetryPolicy(retries=1)
    assert not policy.again(ok, 1) and not policy.again(wrong, 1)
    assert policy.again(flaky, 1) and policy.again(lost, 1)
    assert not policy.again(flaky, 2) and not policy.again(lost, 2)  # the one retry is spent


def test_central_differences_of_a_batch_equal_one_at_a_time():
    f = lambda x: float(np.sin(x).sum() + x[0] * x[1])  # noqa: E731
    x = np.array([0.3, -1.2, 2.0])
    calls = []

    def f_many(X):
        calls.append(len(X))
        return np.array([f(row) for row in X])

    got = central_differences(f_many, x, [0, 2], 1e-4)
    assert calls == [4]  # every point in one call
    assert np.array_equal(got, [central_difference(f, x, i, 1e-4) for i in (0, 2)])
    assert np.allclose(got, [np.cos(0.3) - 1.2, np.cos(2.0)], rtol=1e-7)


# ----------------------------------------------------------------------------- processes
def test_processes_identical_and_survive_a_killed_worker(tmp_path):
    X = designs(6)
    ref, _ = reference(X)
    X_bad = X.copy()
    X_bad[3, 2] = np.nan
    with BatchEvaluator(SPEC, executor="processes", n_workers=2) as ev:
        res = ev.evaluate(X_bad)
        assert res.executor == "processes" and res.n_workers == 2
        assert res.failed == [3] and "design variable 2 is nan" in res.errors[3]
        ok = [0, 1, 2, 4, 5]
        assert np.array_equal(res.objectives[ok], ref[ok])  # bitwise: same code, same inputs
        # ran in worker processes, not here (how many of the two took tasks depends on load)
        assert os.getpid() not in {int(w.split(":")[1]) for w in res.workers}
        # task 1's worker dies (os._exit) on its first attempt: the pool restarts, the batch completes
        marker = tmp_path / "died"
        res = ev.evaluate(X, before_task=functools.partial(exit_once, str(marker)))
    assert marker.exists()
    assert res.status == ["ok"] * 6 and np.array_equal(res.objectives, ref)
    assert res.attempts[1] == 2


def test_processes_lost_worker_reported_when_retries_spent(tmp_path):
    X = designs(3)
    res = evaluate_many(SPEC, X, executor="processes", retries=0,
                        before_task=functools.partial(exit_once, str(tmp_path / "died")))
    assert res.status[1] == "failed" and res.errors[1].startswith("lost worker")
    # a task in flight beside the victim is lost with it (which one depends on timing);
    # every other task is kept
    others = [i for i in (0, 2) if res.status[i] != "ok"]
    assert all(res.errors[i].startswith("lost worker") for i in others)
    assert len(others) <= 1


# ----------------------------------------------------------------------------- dask
def test_dask_identical_to_inprocess(client):
    X = designs(6)
    ref_f, ref_g = reference(X, gradients=True)
    res = evaluate_many(SPEC, X, executor="dask", scheduler=client)
    assert res.executor == "dask" and res.n_workers == 2 and res.status == ["ok"] * 6
    assert np.array_equal(res.objectives, reference(X)[0])
    assert np.array_equal(res.objectives, ref_f)  # forward-only and history runs agree too
    res = evaluate_many(SPEC, X[:4], gradients=True, scheduler=client)
    assert np.array_equal(res.objectives, ref_f[:4]) and np.array_equal(res.gradients, ref_g[:4])
    assert len(set(res.workers)) >= 1 and np.all(res.wall_time_s > 0)


def test_dask_failed_task_reported_others_kept(client):
    X = designs(5)
    ref, _ = reference(X)
    X[1, 4] = np.nan
    res = evaluate_many(SPEC, X, scheduler=client)
    assert res.failed == [1] and res.errors[1].startswith("InputError: design variable 4 is nan")
    assert np.array_equal(res.objectives[[0, 2, 3, 4]], ref[[0, 2, 3, 4]])
    assert res.summary()["failures"] == {1: res.errors[1]}


def test_dask_survives_a_killed_worker(client, tmp_path):
    X = designs(6)
    ref, _ = reference(X)
    marker = tmp_path / "died"
    res = evaluate_many(SPEC, X, scheduler=client, before_task=functools.partial(exit_once, str(marker)))
    assert marker.exists()  # a worker did die (the nanny restarts it, the scheduler reschedules)
    assert res.status == ["ok"] * 6 and np.array_equal(res.objectives, ref)
    assert int(marker.read_text()) not in {int(w.split(":")[1]) for w in res.workers}


def test_ga_generation_through_attached_batch(client, tmp_path):
    from topopt_gran.optim.bga import BreederGA

    def run(batch):
        rp = SPEC.build()
        if batch:
            with attach_batch(rp, scheduler=client) as ev:
                assert rp.batch is ev
                r = BreederGA(population=8).run(rp, 2, progress=False, seed=3)
            assert rp.batch is None and ev.last_result is not None
        else:
            r = BreederGA(population=8).run(rp, 2, progress=False, seed=3)
        return r, rp

    plain, rp0 = run(False)
    par, rp1 = run(True)
    assert [h["objective"] for h in par.history] == [h["objective"] for h in plain.history]
    assert np.array_equal(par.x, plain.x) and par.n_forward == plain.n_forward == rp1.n_forward


def test_central_differences_in_one_batch(client):
    rp = SPEC.build()
    x = rp.x0.copy()
    h = 1e-4
    want = [central_difference(lambda z: rp.evaluate(z)["objective"], x, i, h) for i in (0, 5)]  # one at a time
    with attach_batch(rp, scheduler=client):
        got = central_differences(rp.f_many, x, [0, 5], h)
    assert np.array_equal(got, want)


# ----------------------------------------------------------------------------- sweep CLI
def test_sweep_cli_rows_table_and_plot(tmp_path):
    out, js = tmp_path / "sw", tmp_path / "rows.json"
    code = main(["sweep", "chain_1d", "--set", "n=10,12", "--set", "t_end=3e-4,1e-3", "--set", "v0=0.2",
                 "--scheduler", "processes", "--json", str(js), "--out", str(out)])
    assert code == 0
    data = json.loads(js.read_text())
    assert [r["params"] for r in data["rows"]] == [
        {"n": 10, "t_end": 3e-4, "v0": 0.2}, {"n": 10, "t_end": 1e-3, "v0": 0.2},
        {"n": 12, "t_end": 3e-4, "v0": 0.2}, {"n": 12, "t_end": 1e-3, "v0": 0.2}]
    assert [r["status"] for r in data["rows"]] == ["ok"] * 4
    for r in data["rows"][0::2]:  # 0.3 ms: the pulse has not passed the chain, so no speed (null + reason)
        assert r["outputs"]["wave_speed"] is None and "has not passed" in r["outputs"]["wave_speed_reason"]
    for r in data["rows"][1::2]:
        assert r["outputs"]["wave_speed"] > 0 and r["outputs"]["params"]["n"] == r["params"]["n"]
    assert data["n_failed"] == 0
    assert data["plot"] == "wave_speed" and (out / "sweep.png").stat().st_size > 0
    md = (out / "sweep.md").read_text()
    assert "| n | t_end | v0 | status |" in md and "failed" not in md
    assert json.loads((out / "sweep.json").read_text())["rows"] == data["rows"]


def test_sweep_cli_local_cluster_and_errors(tmp_path, capsys):
    js = tmp_path / "rows.json"
    code = main(["sweep", "chain_1d", "--set", "material=steel,brass", "--fix", "n=8", "--scheduler", "local",
                 "--json", str(js), "--out", str(tmp_path / "sw")])
    assert code == 0
    data = json.loads(js.read_text())
    assert data["executor"] == "dask" and [r["params"]["material"] for r in data["rows"]] == ["steel", "brass"]
    assert all(r["status"] == "ok" for r in data["rows"])
    capsys.readouterr()
    assert main(["sweep", "chain_1d", "--set", "speed=1,2"]) == 2
    assert "no parameter 'speed'" in capsys.readouterr().err
    assert main(["sweep", "chain_1d", "--set", "n=a,b"]) == 2


def test_optimize_cli_scheduler_runs_the_ga_populations_on_workers(tmp_path):
    """`optimize --scheduler processes`: the same GA run as in-process (history, design, counts)."""
    from topopt_gran.cli.app import main
    from topopt_gran.studies.optimize import optimize

    common = dict(overrides={"k": 3, "t_end": 5e-4}, max_iter=2, seed=3, options={"population": 6},
                  progress=False, pictures=False)
    plain = optimize("hex_min_end", "bga", out=tmp_path / "plain", **common)
    par = optimize("hex_min_end", "bga", out=tmp_path / "par", scheduler="processes", workers=2, **common)
    assert par["objective"] == plain["objective"] and np.array_equal(par["x"], plain["x"])
    assert par["n_forward"] == plain["n_forward"]
    # the option is on the command line and checked before any run
    assert main(["optimize", "hex_min_end", "--optimizer", "bga", "--scheduler", "processes", "--workers", "0",
                 "--set", "k=3", "--max-iter", "1", "--out", str(tmp_path / "bad")]) == 2
