"""Faults of issue 15: a run killed at a random iteration resumes to exactly the uninterrupted
result, for Ipopt, MMA, SLSQP and the GA; one writer per run directory; interrupted runs are
not post-processed; full disks on the outputs; sweep outputs first.

The optimisation is ``hex_min_end`` with k = 3 (11 design variables, 200 Newmark steps per
transient). ``topopt-gran optimize`` runs as a subprocess whose evaluations are slowed down
(``DRIVER``), and gets SIGKILL, SIGINT or SIGTERM once ``state.json`` records a randomly drawn
iteration; ``--resume`` (in this process) must then give the same design, objective, analysis
counts, iterations and history (wall times aside) as the same run left alone. The iteration is
drawn from ``TOPOPT_GRAN_FAULT_SEED`` if set, else from the clock; it is part of every failure
message, so a failing draw can be rerun.
"""
from __future__ import annotations

import errno
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import cli
from test_reliability import _wait_for_iteration as wait_for_iteration

ROOT = Path(__file__).resolve().parents[1]
HEX = {"k": "3", "t_end": "4e-4", "dt": "2e-6"}
RUNS = {  # optimiser -> budget and options of the run that is interrupted
    "ipopt": {"max_iter": 10},
    "mma": {"max_iter": 10},
    "slsqp": {"max_iter": 10},
    "bga": {"max_iter": 6, "population": 6, "seed": 3},
}
SEED = int(os.environ.get("TOPOPT_GRAN_FAULT_SEED", time.time_ns() % 2**31))

DRIVER = '''
"""``topopt-gran`` with slowed evaluations and no pictures (test driver)."""
import sys, time
import topopt_gran.studies.optimize as so
import topopt_gran.reduced.functional as red

import topopt_gran.optim.context as ctx

def slowed(method, pause):
    def slow(self, *a, **kw):
        time.sleep(pause)
        return method(self, *a, **kw)
    return slow

for name in ("f", "grad", "evaluate"):
    setattr(red.ReducedProblem, name, slowed(getattr(red.ReducedProblem, name), 0.05))
# every iteration takes a while, also a GA generation whose designs are all in the archive
ctx.RunContext.record = slowed(ctx.RunContext.record, 0.1)
so.write_pictures = lambda *a, **k: {}
from topopt_gran.cli.app import main

# a test run started from a background job inherits SIGINT ignored: the user's Ctrl-C is what is tested
import signal
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.exit(main(sys.argv[1:]))
'''


def argv(name: str, out: Path) -> list[str]:
    run = RUNS[name]
    args = ["optimize", "hex_min_end", *[a for k, v in HEX.items() for a in ("--set", f"{k}={v}")],
            "--optimizer", name, "--max-iter", str(run["max_iter"]), "--out", str(out), "--quiet"]
    if name == "bga":
        args += ["--population", str(run["population"]), "--seed", str(run["seed"])]
    return args


def run_here(name: str, out: Path, resume: bool = False) -> dict:
    """The run in this process (``optimize``), with the history of its state."""
    from topopt_gran.studies.optimize import optimize
    from topopt_gran.optim.state import load_state

    run = RUNS[name]
    res = optimize("hex_min_end", name, HEX, max_iter=run["max_iter"], seed=run.get("seed"), out=out,
                   resume=resume, options={"population": run["population"]} if name == "bga" else None,
                   progress=False, pictures=False)
    return dict(res, history=load_state(out)["history"])


def comparable(r: dict) -> dict:
    return {"x": r["x"], "objective": r["objective"], "n_forward": r["n_forward"], "n_adjoint": r["n_adjoint"],
            "n_iter": r["n_iter"], "status": r["status"], "x_best": r["x_best"],
            "history": [{k: v for k, v in row.items() if k != "wall_time_s"} for row in r["history"]]}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = comparable(run_here(name, tmp_path_factory.mktemp(f"whole_{name}")))
        return cache[name]

    return get


def start(tmp_path: Path, args: list[str]) -> subprocess.Popen:
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    return subprocess.Popen([sys.executable, str(driver), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)


SIGNALS = {"SIGKILL": (signal.SIGKILL, -signal.SIGKILL), "SIGINT": (signal.SIGINT, 130),
           "SIGTERM": (signal.SIGTERM, 143)}


@pytest.mark.parametrize("signame", list(SIGNALS))
@pytest.mark.parametrize("name", list(RUNS))
def test_signal_at_random_iteration_then_resume_equals_uninterrupted(tmp_path, uninterrupted, name, signame):
    sig, want_rc = SIGNALS[signame]
    rng = random.Random(f"{SEED}-{name}-{signame}")
    at = rng.randint(1, RUNS[name]["max_iter"] - 2)
    why = f"{name}, {signame} at iteration {at} (TOPOPT_GRAN_FAULT_SEED={SEED})"
    out = tmp_path / "run"
    proc = start(tmp_path, argv(name, out))
    wait_for_iteration(proc, out, at)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=90)
    assert proc.returncode == want_rc, (why, stderr)
    assert "Traceback" not in stderr, (why, stderr)
    state = json.loads((out / "state.json").read_text())  # never torn
    assert at <= state["iteration"] < RUNS[name]["max_iter"], why
    assert not (out / "result.json").exists(), why  # an interrupted run is not post-processed
    if sig != signal.SIGKILL:  # a kill -9 in the middle of a write cannot clean up; the resume does
        assert not [f for f in os.listdir(out) if f.startswith(".")], why  # no temporary file left
    if sig == signal.SIGKILL:
        assert state["status"] == "running" and (out / "run.lock").exists(), why  # a stale lock stays
    else:
        what = "interrupted" if sig == signal.SIGINT else "terminated (SIGTERM)"
        assert stderr.strip().splitlines()[-1] == (f"topopt-gran: {what}; {out} holds the last completed "
                                                   "iteration: continue with --resume"), (why, stderr)
        assert state["status"] == "interrupted" and not (out / "run.lock").exists(), why
    resumed = comparable(run_here(name, out, resume=True))
    assert resumed == uninterrupted(name), why
    assert not [f for f in os.listdir(out) if f.startswith(".")], why


def test_resume_of_a_run_that_used_its_budget_returns_it_as_saved(tmp_path, uninterrupted):
    out = tmp_path / "done"
    first = comparable(run_here("mma", out))
    again = comparable(run_here("mma", out, resume=True))
    assert again == first == uninterrupted("mma")


# ------------------------------------------------------------------ one writer per directory
def test_second_writer_on_one_out_is_refused_with_the_owner(tmp_path):
    out = tmp_path / "run"
    proc = start(tmp_path, argv("bga", out))
    wait_for_iteration(proc, out, 1)
    for extra in ([], ["--overwrite"], ["--resume"]):
        rc, msg = _cli([*argv("bga", out), *extra])
        assert rc == 2 and len(msg.splitlines()) == 1, msg
        assert f"{out} is in use by pid {proc.pid} on " in msg and "one run writes a directory at a time" in msg
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr  # the first run was not disturbed
    result = json.loads((out / "result.json").read_text())
    assert result["n_iter"] == RUNS["bga"]["max_iter"] and not (out / "run.lock").exists()


def test_lock_of_a_dead_process_is_taken_over_with_a_warning(tmp_path):
    from topopt_gran.io.lock import LOCK_FILE, RunLock

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": pid, "host": os.uname().nodename, "command": "gone"}))
    with pytest.warns(UserWarning, match=rf"taking over the lock of pid {pid} .* no longer running"):
        with RunLock(tmp_path):
            owner = json.loads((tmp_path / LOCK_FILE).read_text())
            assert owner["pid"] == os.getpid()
    assert not (tmp_path / LOCK_FILE).exists()
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 1, "host": "another-host", "command": "elsewhere"}))
    from topopt_gran.errors import InputError

    with pytest.raises(InputError, match="in use by pid 1 on another-host"):  # never taken over
        with RunLock(tmp_path):
            pass


# ------------------------------------------------------------------ full disks
def _cli(argv_: list[str]) -> tuple[int, str]:
    rc, msg = cli(argv_)
    return rc, msg.strip()


def _no_space(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_full_disk_on_vtk_output_is_one_message(tmp_path, monkeypatch):
    import meshio

    monkeypatch.setattr(meshio, "write", _no_space)
    rc, msg = _cli(["simulate", "chain_1d", "--set", "n=5", "--quiet", "--vtk", str(tmp_path / "vtk")])
    assert rc == 2 and len(msg.splitlines()) == 1 and "Traceback" not in msg, msg
    assert msg.startswith("topopt-gran: error: cannot write the VTK file") and "no space left on the device" in msg


class _FullForResult:
    """``tempfile`` for topopt_gran.io.files whose temporary file for result.json cannot be made (ENOSPC)."""

    def __getattr__(self, name):
        import tempfile

        return getattr(tempfile, name)

    def mkstemp(self, *a, prefix="", **k):
        import tempfile

        if prefix.startswith(".result.json"):
            _no_space()
        return tempfile.mkstemp(*a, prefix=prefix, **k)


def test_full_disk_on_result_json_is_one_message_and_the_state_is_kept(tmp_path, monkeypatch):
    import topopt_gran.io.files as tio

    monkeypatch.setattr(tio, "tempfile", _FullForResult())
    rc, msg = _cli(argv("bga", tmp_path / "run"))
    assert rc == 2 and len(msg.splitlines()) == 1 and "Traceback" not in msg, msg
    assert "result.json" in msg and "No space left on device" in msg
    state = json.loads((tmp_path / "run" / "state.json").read_text())
    assert state["status"] == "max_iter" and not (tmp_path / "run" / "run.lock").exists()


# ------------------------------------------------------------------ schedulers
@pytest.mark.parametrize("scheduler,reason", [
    ("tcp://127.0.0.1:9", r"no dask scheduler answers at 127\.0\.0\.1:9 \(Connection refused\)"),
    ("bogus", r"'bogus' is not a scheduler name or host:port address"),
    ("udp://127.0.0.1:8786", r"unknown scheme 'udp'"),
])
def test_bad_scheduler_refused_within_5_s_before_any_evaluation(tmp_path, scheduler, reason):
    import re

    for args in (argv("bga", tmp_path / "run"),
                 ["sweep", "chain_1d", "--set", "n=4,5", "--out", str(tmp_path / "sweep")]):
        t0 = time.perf_counter()
        rc, msg = _cli([*args, "--scheduler", scheduler])
        assert time.perf_counter() - t0 < 5.0
        assert rc == 2 and re.search(reason, msg), msg
    assert not (tmp_path / "run").exists() and not (tmp_path / "sweep").exists()  # nothing evaluated or written


# ------------------------------------------------------------------ sweep outputs
def test_sweep_writes_each_row_as_it_finishes(tmp_path):
    from topopt_gran.studies.sweep import RowWriter, sweep
    from topopt_gran.studies.sweep_report import write_outputs

    out = tmp_path / "sweep"
    out.mkdir()
    axes = [("n", [4, 5, 6])]
    writer = RowWriter(out, "chain_1d", axes, {"t_end": 2e-4}, "newmark")
    seen = []

    def on_row(rows):
        writer(rows)
        seen.append(json.loads((out / "sweep.json").read_text()))

    result = sweep("chain_1d", axes, fixed={"t_end": 2e-4}, on_row=on_row)
    assert [s["n_done"] for s in seen] == [1, 2, 3] and all(not s["complete"] for s in seen)
    assert [r["params"]["n"] for r in seen[-1]["rows"]] == [4, 5, 6]
    write_outputs(result, out)
    final = json.loads((out / "sweep.json").read_text())
    assert final["complete"] and [r["status"] for r in final["rows"]] == ["ok"] * 3


def test_sweep_whose_every_row_failed_exits_1(tmp_path):
    (tmp_path / "fails.py").write_text("def build(n: int = 1):\n    raise RuntimeError('no scene for n')\n")
    rc, msg = _cli(["sweep", str(tmp_path / "fails.py"), "--set", "n=1,2", "--out", str(tmp_path / "sw")])
    assert rc == 1 and "every one of the 2 rows failed" in msg and "no scene for n" in msg, msg
    rows = json.loads((tmp_path / "sw" / "sweep.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["failed", "failed"]


def test_sweep_plot_of_an_unknown_output_is_refused_before_the_rows_run(tmp_path):
    t0 = time.perf_counter()
    rc, msg = _cli(["sweep", "chain_1d", "--set", "n=400,500", "--set", "t_end=5e-3", "--plot", "nope",
                    "--out", str(tmp_path / "sw")])
    assert rc == 2 and "--plot 'nope': the problem reports no such output" in msg and "wave_speed" in msg
    assert time.perf_counter() - t0 < 5.0 and not (tmp_path / "sw").exists()


# ------------------------------------------------------------------ replay
def test_replay_that_leaves_the_recorded_path_warns_and_evaluates_on(tmp_path):
    """A record that does not match what the solver asks for (here: edited) is not trusted."""
    from topopt_gran.optim import get_optimizer
    from test_optim import quadratic

    get_optimizer("mma").run(quadratic(), 6, out_dir=tmp_path, progress=False)
    log = tmp_path / "evaluations.jsonl"
    state = json.loads((tmp_path / "state.json").read_text())
    lines = log.read_text().splitlines()[:state["evaluations"]["events"]]  # the committed calls
    third = json.loads(lines[2])
    third["x"][0] += 1e-3  # the record now holds a point the solver will not ask for
    lines[2] = json.dumps(third)
    text = "\n".join(lines) + "\n"
    log.write_text(text)
    state["evaluations"]["bytes"] = len(text.encode())
    (tmp_path / "state.json").write_text(json.dumps(state))
    with pytest.warns(UserWarning, match="left the recorded path at iteration"):
        res = get_optimizer("mma").run(quadratic(), 10, out_dir=tmp_path, resume=True, progress=False)
    whole = get_optimizer("mma").run(quadratic(), 10, out_dir=tmp_path / "whole", progress=False)
    np.testing.assert_array_equal(res.x, whole.x)  # it evaluated on from where it left the record
    assert [r["iter"] for r in res.history] == list(range(1, 11))
