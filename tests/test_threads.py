"""One large transient on several threads (issue 18, item 6): ``make_integrator("verlet" or "rk4", threads=N)``.

The threaded loop splits the elements by slabs of particles (``solve.compiled.partition_system``),
evaluates the elements joining two slabs first and every slab's on its own thread, and steps
the dofs in a parallel loop, on the particles renumbered slab by slab. The arithmetic per dof is
the serial loop's; only the order in which the elements' forces are summed into a particle
differs, so: the partition holds every element exactly once; the force equals the serial one to
rounding (1e-15 of its largest component); a run's states equal the serial run's to rounding
grown over the run (TOL below; measured below 1e-19 of the largest value), on 2-D packings with walls and
intruders, exact geometry and 3-D; a run is the same bit for bit when repeated (the partition,
not the schedule, fixes every sum's order); a blow-up is found at the serial run's step.
"""
import json
import os

import numba
import numpy as np
import pytest

from topopt_gran.errors import InputError, InstabilityError
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.assembly import System
from topopt_gran.solve.compiled import generated, partition_system
from topopt_gran.solve.integrators import make_integrator
from topopt_gran.solve.observers import Observer
from topopt_gran.solve.simulate import simulate

from helpers import FAST_PATH_SCENES, cli, filled_packing_2d

DT = 5e-8
T_END = 4e-5  # 800 steps: the wave crosses a 6 x 6 packing and reaches its walls
TOL = 1e-12  # relative to the largest |u| (|v|, |a|) of the run (measured: below 1e-19)
THREADS = 2

needs_two = pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < THREADS,
                               reason="numba sees one CPU here (NUMBA_NUM_THREADS = 1)")


packing_2d = filled_packing_2d
SCENES = FAST_PATH_SCENES


class Reads(Observer):
    """Reads every whole state: the run keeps its rows (the block loop)."""

    def start(self, system, n_steps, dt):
        self.last = None

    def record(self, n, state):
        self.last = state.u.copy()

    def record_block(self, blk):
        self.last = blk.u[-1].copy()

    def result(self):
        return {"last": self.last}


def _run(scene, threads=1, integrator="verlet", **kw):
    return simulate(scene, T_END, integrator, DT, energy_drift=False, integrator_options={"threads": threads}, **kw)


def _close(a, b, tol=TOL):
    scale = max(np.abs(a).max(), 1e-300)
    return np.abs(a - b).max() <= tol * scale


# --- the partition ---------------------------------------------------------------------------
@pytest.mark.parametrize("threads", [2, 3])
@pytest.mark.parametrize("name", list(SCENES))
def test_the_partition_holds_every_element_once_and_each_part_on_its_own_particles(name, threads):
    system = System(SCENES[name]())
    ps = partition_system(system, threads)
    new_to_old = ps.dofs[:: system.dim] // system.dim
    assert np.array_equal(np.sort(ps.dofs), np.arange(system.ndof))  # a renumbering
    assert np.array_equal(ps.new_dofs[ps.dofs], np.arange(system.ndof))  # and its inverse
    assert np.array_equal(ps.M, system.M[ps.dofs]) and np.array_equal(ps.free, system.free[ps.dofs])
    assert np.all(np.diff(ps.owner[new_to_old]) >= 0), "each thread's particles are one range"
    for t in range(threads):  # ... and ``bounds`` says which (in dofs)
        assert np.all(ps.owner[new_to_old[ps.bounds[t] // system.dim: ps.bounds[t + 1] // system.dim]] == t)
    assert ps.bounds[0] == 0 and ps.bounds[-1] == system.ndof
    for g, bg in enumerate(system.groups):
        pieces = [ps.rest_datas[g]] + [ps.part_datas[t][g] for t in range(threads)]
        nodes = [new_to_old[np.asarray([a for a in d if a.dtype.kind in "iu"][0], dtype=np.int64)] for d in pieces]
        got = sorted(map(tuple, np.concatenate(nodes)))
        assert got == sorted(map(tuple, bg.group.nodes)), "every element exactly once"
        for t in range(threads):
            assert np.all(ps.owner[nodes[t + 1]] == t), "a part's elements join its own particles only"
        owners = ps.owner[nodes[0]]
        assert np.all(owners.min(axis=1) != owners.max(axis=1)), "the rest joins two threads"
    assert ps.n_rest < 0.5 * ps.n_elements  # slabs, not a scatter: most elements are inside one


@pytest.mark.parametrize("name", list(SCENES))
def test_the_partitioned_force_is_the_serial_one_to_rounding(name):
    system = System(SCENES[name]())
    cs = system.compiled
    ps = partition_system(system, THREADS)
    module = generated(ps.kernels)
    rng = np.random.default_rng(3)
    u = 2e-6 * rng.standard_normal(system.ndof)  # many contacts compressed
    serial = np.zeros((system.n, system.dim))
    pe = cs.force(u.reshape(system.n, system.dim), cs.datas, serial)
    out = np.zeros((system.n, system.dim))
    energies = np.empty(THREADS)
    pe_threads = module.force(u[ps.dofs].reshape(system.n, system.dim), (ps.rest_datas, ps.part_datas, energies),
                              out)
    back = np.empty(system.ndof)
    back[ps.dofs] = out.ravel()
    assert np.abs(serial).max() > 0
    assert _close(serial.ravel(), back, 1e-15)
    assert pe_threads == pytest.approx(pe, rel=1e-14)


# --- runs ---------------------------------------------------------------------------------------
@needs_two
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("name", list(SCENES))
def test_a_threaded_run_gives_the_serial_states_to_rounding_and_repeats_bit_for_bit(name, integrator):
    scene = SCENES[name]()
    serial = _run(scene, integrator=integrator).final_state
    threaded = _run(scene, THREADS, integrator=integrator).final_state
    again = _run(scene, THREADS, integrator=integrator).final_state
    assert np.abs(serial.u).max() > 1e-9, "the wave moved the packing"
    for field in ("u", "v", "a"):
        assert _close(getattr(serial, field), getattr(threaded, field)), field
        assert np.array_equal(getattr(threaded, field), getattr(again, field)), field
    assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS  # the thread count is restored


@needs_two
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_the_threaded_rows_and_columns_loops_record_what_the_serial_ones_do(integrator):
    """Observers that read whole states (rows) and the response that reads a few columns."""
    scene = packing_2d()
    system = System(scene)
    last = np.array([j for j in range(system.n) if scene.X[j, 0] > scene.X[:, 0].max() - 1e-9])

    def response():
        return NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8)

    runs = {}
    for threads in (1, THREADS):
        runs[threads] = _run(scene, threads, integrator, observers=[Reads(), response()])
        alone = _run(scene, threads, integrator, observers=[response()])  # columns only (no whole-state reader)
        assert alone.outputs[0]["objective"] == pytest.approx(runs[threads].outputs[1]["objective"], rel=1e-13)
    assert _close(runs[1].outputs[0]["last"], runs[THREADS].outputs[0]["last"])
    assert runs[THREADS].outputs[1]["objective"] == pytest.approx(runs[1].outputs[1]["objective"], rel=1e-9)
    assert _close(runs[1].final_state.u, runs[THREADS].final_state.u)


@needs_two
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_a_threaded_blow_up_is_found_at_the_serial_step(integrator):
    scene = packing_2d()
    messages = []
    for threads in (1, THREADS):
        for observers in ((), (Reads(),)):
            with pytest.raises(InstabilityError, match="NaN/inf at step") as err:
                simulate(scene, 4e-2, integrator, {"verlet": 2e-5, "rk4": 5e-5}[integrator], observers=observers,
                         energy_drift=False, stability_check="off", integrator_options={"threads": threads})
            messages.append(str(err.value))
    assert len(set(messages)) == 1, messages


# --- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("bad", [0, -1, 10**9, float("nan"), float("inf"), 2.0, "2", True, None, [2]])
def test_a_bad_thread_count_is_refused_with_the_range(bad, integrator):
    with pytest.raises(InputError, match=r"threads=.*(whole number of threads|this process runs 1 \.\.)"):
        make_integrator(integrator, threads=bad)


def test_threads_on_an_integrator_that_steps_on_one_thread_is_refused():
    with pytest.raises(InputError, match="implicit newmark steps on one thread"):
        make_integrator("newmark", threads=2)
    for name in ("verlet", "rk4"):
        with pytest.raises(InputError, match="compiled=False"):
            make_integrator(name, threads=2, compiled=False)
    assert make_integrator("newmark", threads=1).threads == 1  # one thread is every integrator's


@pytest.mark.parametrize("argv, says", [
    (["--threads", "0", "--integrator", "verlet"], "--threads 0: this process runs 1 .."),
    (["--threads", "100000", "--integrator", "verlet"], "--threads 100000: this process runs 1 .."),
    (["--threads", "2"], "--threads 2: the newmark integrator steps on one thread"),
    (["--threads", "2", "--integrator", "newmark"], "--threads 2: the newmark integrator steps on one thread"),
    (["--threads", "two", "--integrator", "verlet"], "argument --threads: invalid int value"),
])
def test_the_command_line_refuses_threads_it_cannot_use(argv, says):
    code, text = cli(["simulate", "single_intruder", "--quiet", *argv])
    assert code == 2 and says in text, text


@needs_two
def test_simulate_on_two_threads_reports_what_one_thread_does(tmp_path):
    outs = {}
    for threads in ("1", "2"):
        path = tmp_path / f"{threads}.json"
        code, text = cli(["simulate", "single_intruder", "--integrator", "verlet", "--threads", threads,
                          "--quiet", "--json", str(path)])
        assert code == 0, text
        outs[threads] = json.loads(path.read_text())
    one, two = outs["1"]["partition"], outs["2"]["partition"]  # shares of the energy, summing to 1
    assert set(one) == set(two) and one["transmitted"] > 0.1
    for key, value in one.items():
        assert two[key] == pytest.approx(value, rel=1e-8, abs=1e-12), key


@needs_two
def test_the_threaded_loops_are_cached_module_files(tmp_path, monkeypatch):
    """Item 3 for the threaded loops too: generated as files, so numba's disk cache applies."""
    from topopt_gran.solve.compiled import CACHE_ENV

    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    _run(packing_2d(), THREADS)
    files = [p for p in tmp_path.glob("loops_*.py") if "def verlet_threads_bare(" in p.read_text()]
    assert len(files) == 1
    source = files[0].read_text()
    assert "_jit = njit(parallel=True, error_model='numpy', cache=True)" in source
    assert "@_jit\ndef verlet_threads_bare(" in source and "@_serial\ndef part_end(" in source
    # each part's work is a serial function of its own, called from the parallel loop
    assert "@_serial\ndef part_0(" in source and "@_serial\ndef part_1(" in source
    assert "    part_end(1, U, out, bounds, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more)" in source
    assert "            part_1(U, " in source
    if not os.environ.get("NUMBA_CACHE_DIR"):  # numba's index beside it
        assert list((tmp_path / "__pycache__").glob(f"{files[0].stem}.verlet_threads_bare-*.nbi"))


@needs_two
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("history", ["store", "checkpoint"])
def test_a_gradient_on_threads_is_the_serial_gradient_to_rounding(history, integrator):
    """The adjoint replays the threaded forward (its checkpointed segments recomputed by the
    threaded rows loop, on the prefetch thread where there are two CPUs): the same gradient."""
    from topopt_gran.adjoint.gradient import transient_gradient

    scene = packing_2d()
    far = np.flatnonzero(scene.X[:, 0] >= scene.X[:, 0].max() - 1e-9)
    results = [transient_gradient(scene, NestedPNorm([Target(ParticleEnergy(far))], S=8, T=8), T_END, integrator,
                                  DT, history=history, integrator_options={"threads": threads})
               for threads in (1, THREADS)]
    flat = [np.concatenate([r.grad_props[p].ravel() for p in sorted(r.grad_props)]) for r in results]
    assert np.abs(flat[0]).max() > 0
    np.testing.assert_allclose(flat[1], flat[0], rtol=0, atol=1e-10 * np.abs(flat[0]).max())
    assert results[1].value == pytest.approx(results[0].value, rel=1e-10)


class BlasThreads(Observer):
    """Records how many threads BLAS may use while the run hands it blocks."""

    def start(self, system, n_steps, dt):
        self.seen = set()

    def record(self, n, state):
        from threadpoolctl import threadpool_info

        self.seen |= {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}

    def record_block(self, blk):
        self.record(blk.n0, None)

    def result(self):
        return {"blas threads": self.seen}


@needs_two
def test_blas_stays_on_one_thread_while_a_threaded_run_steps():
    """Observers' small products run between the threaded blocks; OpenBLAS's own threads would
    fight numba's workers for the cores (the energy drift's product doubled a step's time)."""
    from threadpoolctl import threadpool_info

    before = {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}
    if not before or max(before) < 2:
        pytest.skip("BLAS runs one thread here already")
    threaded = _run(packing_2d(), THREADS, observers=[BlasThreads()]).outputs[0]["blas threads"]
    serial = _run(packing_2d(), 1, observers=[BlasThreads()]).outputs[0]["blas threads"]
    again = _run(packing_2d(), THREADS, observers=[BlasThreads()]).outputs[0]["blas threads"]  # one controller
    assert threaded == {1} and serial == before and again == {1}
    assert {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"} == before


@needs_two
def test_threads_on_a_scene_that_steps_in_python_are_named_in_the_run_warnings():
    from topopt_gran.errors import TopoptGranWarning
    from topopt_gran.model import lattice

    scene = packing_2d()
    lattice.add_dashpots(scene, 50.0)  # velocity-dependent: no compiled loop
    with pytest.warns(TopoptGranWarning, match="threads=2 asked, but this scene steps in Python on one thread"):
        run = simulate(scene, 2e-6, "verlet", DT, energy_drift=False, integrator_options={"threads": THREADS})
    assert any("steps in Python on one thread" in w for w in run.warnings)
