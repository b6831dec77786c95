"""Responses recorded inside the compiled Verlet loop (``topopt_gran.solve.recording``, issue 18 item 2).

A run whose observers all describe their values (``Observer.recordings``: the p-norms, averages
and peaks of particle energies) computes them in the loop, beside the force pass, instead of
writing columns of the states. The values are the block path's sums in its order, so everything
the observers keep must be the same bits as when they read columns; and the same to round-off as
the step-by-step Python path. Where the loop cannot record (an element type with no energy
kernel, an observer without a recording, threads, RK4, Newmark), the run reads columns as before.
"""
import numpy as np
import pytest

from topopt_gran.elements.hertz_wall import HertzWall
from topopt_gran.errors import InstabilityError
from topopt_gran.model.element import CompiledKernels
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, PeakTrace, PeakValue, Target
from topopt_gran.solve import recording
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators import explicit
from topopt_gran.solve.simulate import simulate

from helpers import Reads, crystal_3d, filled_packing_2d

DT = 5e-8
T_END = 4e-5  # 800 steps: the wave crosses the 6 x 6 packing and reaches its walls


def _observers_2d():
    """The `dispersion` response (last column, with its wall contacts), a two-target p-norm over
    the integral in time, an average, and the plain peaks: every recording observer."""
    last = [r * 6 + 5 for r in range(6)]
    inner = [14, 15, 20, 21, 36, 40]  # beads and intruders (ids past 35) inside the packing
    return [NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8),
            NestedPNorm([Target(ParticleEnergy(inner), alpha=-1.0, name="in"), Target(ParticleEnergy(last[:3]))],
                        S=4, T=2.5, time="integral"),
            NestedPNorm([Target(ParticleEnergy(inner))], mode="average"),
            PeakValue(ParticleEnergy(last)), PeakTrace(ParticleEnergy(inner), every=64)]


def _observers_3d():
    return [NestedPNorm([Target(ParticleEnergy([0, 5, 21, 42, 63]))], S=8, T=8),
            PeakTrace(ParticleEnergy([1, 2, 3, 60]), every=100)]


SCENES = {"2-D, walls and intruders": (filled_packing_2d, _observers_2d), "3-D, walls": (crystal_3d, _observers_3d)}


def _kept(observers):
    """What the observers keep of a run: their results and, for the p-norms, every step's values."""
    out = []
    for o in observers:
        out.append(o.result())
        if isinstance(o, NestedPNorm):
            out.append([o.kept_steps(k) for k in range(len(o.targets))])
    return out


def _same_bits(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_bits(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same_bits(x, y) for x, y in zip(a, b))
    return np.array_equal(np.asarray(a), np.asarray(b))


def _close(a, b, rtol):
    if isinstance(a, dict):
        return all(_close(a[k], b[k], rtol) for k in a)
    if isinstance(a, (list, tuple)):
        return all(_close(x, y, rtol) for x, y in zip(a, b))
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max())


def _run(scene, observers, **kw):
    return simulate(scene, T_END, "verlet", DT, observers=observers, energy_drift=False, **kw)


def _count_values_steps(monkeypatch):
    calls = []
    real = explicit.step_values
    monkeypatch.setattr(explicit, "step_values", lambda *a: calls.append(a[4].shape[0]) or real(*a))
    return calls


@pytest.mark.parametrize("column_rows", [None, 8])
@pytest.mark.parametrize("name", list(SCENES))
def test_values_recorded_in_the_loop_are_the_column_runs_bits_and_the_python_runs_values(monkeypatch, name,
                                                                                         column_rows):
    """Blocks of 8 columns (``column_rows``): a p-norm then rescales its sums 100 times over the
    run, and the loop's 4096-step calls must hand the observers those same blocks."""
    make_scene, make_observers = SCENES[name]
    scene = make_scene()
    if column_rows is not None:
        from topopt_gran.solve import simulate as simulate_module
        monkeypatch.setattr(simulate_module, "block_rows", lambda n: column_rows)
    calls = _count_values_steps(monkeypatch)
    in_loop = make_observers()
    run = _run(scene, in_loop)
    assert sum(calls) == round(T_END / DT), "every step recorded in the loop"
    with monkeypatch.context() as m:
        m.setattr(recording, "plan", lambda system, obs: None)
        by_columns = make_observers()
        cols = _run(scene, by_columns)
    python = make_observers()
    steps = _run(scene, python, integrator_options={"compiled": False})
    assert sum(calls) == round(T_END / DT), "the other runs did not record in the loop"
    assert in_loop[0].value() > 0, "the wave reached the targets"
    assert _same_bits(_kept(in_loop), _kept(by_columns))
    assert _close(_kept(in_loop), _kept(python), 1e-12)
    for field in ("u", "v", "a"):
        assert np.array_equal(getattr(run.final_state, field), getattr(steps.final_state, field)), field
    assert run.final_state.t == steps.final_state.t


def test_a_plan_lays_the_recordings_end_to_end(monkeypatch):
    """Two observers' recordings in one plan: each gets its own items back, and the loop's values
    at a state are each quantity's ``values`` there."""
    scene = filled_packing_2d()
    system = System(scene)
    observers = _observers_2d()[:2]
    for o in observers:
        o.start(system, 10, DT)
    plan = recording.plan(system, observers)
    assert plan.n_items == 6 + 6 + 3
    S = np.empty((5, plan.n_items))
    state = _run(scene, []).final_state
    last = explicit.step_values(type("I", (), {"beta": 0.0, "gamma": 0.5})(), system, state, DT, S, plan)
    assert last is not None and last.t > state.t
    split = list(plan.split(S))
    assert [o for o, _ in split] == [0, 1] and [[v.shape[1] for v in vs] for _, vs in split] == [[6], [6, 3]]
    # the last row is the state the loop ends in: each quantity's own values there
    for (o, values), obs in zip(split, observers):
        for V, t in zip(values, obs.targets):
            ref = t.quantity.values(last)
            assert np.allclose(V[-1], ref, rtol=1e-13, atol=1e-13 * ref.max()), o


def test_an_element_type_without_an_energy_kernel_is_read_by_columns(monkeypatch):
    real = HertzWall.compiled
    monkeypatch.setattr(HertzWall, "compiled", lambda self, g, p, X: CompiledKernels(
        *(lambda k: (k.force, k.adjoint, k.data))(real(self, g, p, X))))
    calls = _count_values_steps(monkeypatch)
    scene = filled_packing_2d()
    observers = _observers_2d()[:1]  # the last column's beads touch the right wall
    run = _run(scene, observers)
    assert calls == [] and run.outputs[0]["objective"] > 0
    inner = [NestedPNorm([Target(ParticleEnergy([14, 15, 20]))])]  # no wall contact: recorded in the loop
    _run(scene, inner)
    assert sum(calls) == round(T_END / DT)


def test_an_energy_kernel_that_breaks_the_contract_is_named_with_its_signature(monkeypatch):
    from numba import njit

    from topopt_gran.solve.compiled import ElementKernelError

    @njit
    def wrong_energy(U, out):  # the contract is energy(U, *data, out)
        return 0.0

    real = HertzWall.compiled
    monkeypatch.setattr(HertzWall, "compiled", lambda self, g, p, X: CompiledKernels(
        *(lambda k: (k.force, k.adjoint, k.data))(real(self, g, p, X)), wrong_energy))
    with pytest.raises(ElementKernelError, match=r"wrong_energy.*energy\(U, \*data, out\)"):
        _run(filled_packing_2d(), _observers_2d()[:1])  # the last column's beads touch the right wall


@pytest.mark.parametrize("how", ["observer without recording", "threads", "rk4", "newmark"])
def test_runs_the_loop_cannot_record_read_columns_and_agree(monkeypatch, how):
    scene = filled_packing_2d()
    calls = _count_values_steps(monkeypatch)
    integrator, dt, kw, extra = "verlet", DT, {}, []
    if how == "observer without recording":
        extra = [Reads()]
    elif how == "threads":
        kw = {"integrator_options": {"threads": 2}}
    else:
        integrator, dt = how, (DT if how == "rk4" else 1e-6)
    observers = _observers_2d()[:1]
    run = simulate(scene, T_END, integrator, dt, observers=[*observers, *extra], energy_drift=False, **kw)
    assert calls == []
    reference = _observers_2d()[:1]
    simulate(scene, T_END, integrator, dt, observers=reference, energy_drift=False,
             integrator_options={"compiled": False} if integrator != "newmark" else None)
    assert _close(_kept(observers), _kept(reference), 1e-9)
    if extra:
        assert run.outputs[1]["rows"] == run.steps + 1


class WholeRows(NestedPNorm):
    """A p-norm that says it reads whole states (no columns), but records in the loop all the same."""

    def columns(self):
        return None


@pytest.mark.parametrize("block_rows", [8, 4096])
@pytest.mark.parametrize("response", [NestedPNorm, WholeRows])
def test_a_recording_run_that_blows_up_stops_at_the_column_runs_step_with_its_values(monkeypatch, block_rows,
                                                                                     response):
    """No per-step check in the loop: the block that ends NaN/inf is stepped again by columns, so
    the error names the same first bad step and the observers keep the same steps before it. Blocks
    of 8 in both runs: the bad step is the first of its block (an empty block for the observers).
    A response without columns is stepped again by whole rows, a block of them at a time."""
    from topopt_gran.solve import simulate as simulate_module
    monkeypatch.setattr(recording, "block_rows", lambda n: block_rows)
    monkeypatch.setattr(simulate_module, "block_rows", lambda n: block_rows)
    scene = filled_packing_2d()
    calls = _count_values_steps(monkeypatch)
    kept, messages = [], []
    for in_loop in (True, False):
        with monkeypatch.context() as m:
            if not in_loop:
                m.setattr(recording, "plan", lambda system, obs: None)
            observers = [response([Target(ParticleEnergy([r * 6 + 5 for r in range(6)]))], S=8, T=8)]
            with pytest.raises(InstabilityError, match="NaN/inf at step") as err:
                simulate(scene, 4e-2, "verlet", 2e-5, observers=observers, energy_drift=False, stability_check="off")
        messages.append(str(err.value))
        kept.append([observers[0].kept_steps(k) for k in range(len(observers[0].targets))])
    assert calls, "the first run recorded in the loop"
    assert messages[0] == messages[1] and "at step 1 " not in messages[0]
    assert _same_bits(kept[0], kept[1]) and len(kept[0][0]) > 1
    from topopt_gran.errors import TopoptGranError
    with pytest.raises(TopoptGranError, match=r"recorded \d+ of the run's \d+ states"):
        observers[0].prepare_adjoint()  # its rows after the bad step were never written


def test_a_forward_only_response_keeps_no_steps_and_refuses_a_sweep():
    """``forward_only`` (what ``ReducedProblem.evaluate`` tells its response): the same value,
    no per-step values kept, and a clear refusal to prepare an adjoint sweep."""
    from topopt_gran.errors import TopoptGranError

    scene = filled_packing_2d()
    kept, light = _observers_2d()[0], _observers_2d()[0]
    light.forward_only()
    _run(scene, [kept])
    _run(scene, [light])
    assert light.value() == kept.value() > 0
    assert sum(len(s) for s in kept._s) > 0 and all(len(s) == 0 for s in light._s)
    with pytest.raises(TopoptGranError, match="forward only"):
        light.prepare_adjoint()
    kept.prepare_adjoint()  # the other one still can


def test_the_reduced_problems_forward_only_evaluation_keeps_no_steps(monkeypatch):
    from topopt_gran.responses import pnorm
    from topopt_gran.reduced import functional

    made = []
    real = pnorm.NestedPNorm.start
    monkeypatch.setattr(pnorm.NestedPNorm, "start", lambda self, *a: made.append(self) or real(self, *a))
    rp = functional.ReducedProblem(_small_problem())
    f_eval = rp.evaluate(rp.x0)["objective"]
    assert made and all(len(s) == 0 for s in made[-1]._s), "evaluate's response kept no steps"
    f_hist = rp.f(rp.x0)  # a run with history: its response keeps them, for grad
    assert all(len(s) > 0 for s in made[-1]._s)
    assert abs(f_eval - f_hist) <= 1e-12 * abs(f_hist)


def _small_problem():
    import numpy as np

    from topopt_gran.design import TwoPhase, parametrise
    from topopt_gran.model import lattice
    from topopt_gran.model.problem import Problem
    from topopt_gran.reduced.functional import OptimizationSpec

    pk = lattice.square_packing(6, 6, [(r, c) for r in range(5) for c in range(5)], "tc", striker="centre", v0=0.5)
    last = [pk.bead(r, 5) for r in range(6)]
    param = parametrise(pk.scene, TwoPhase("tc"))
    spec = OptimizationSpec(param, lambda: NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8),
                            x0=np.full(param.n_var, 0.5), integrator="verlet", dt=DT)
    return Problem("forward_only", pk.scene, T_END, optimization=spec)


@pytest.mark.parametrize("every", [1, 3, 64])
def test_a_peak_trace_fed_in_any_blocks_gives_the_direct_windows(every):
    """``PeakTrace``'s windows (numpy over a block) against a direct loop over the steps: each
    point the largest value of its window of ``every`` steps, stamped with the window's last time,
    whatever the blocks it is fed in (a block of one row: the step-by-step ``record``)."""
    rng = np.random.default_rng(5)
    n = 500
    values, t = rng.uniform(size=(n, 4)), np.arange(n) * 1e-7
    trace = PeakTrace(ParticleEnergy([0]), every=every)
    trace.peak, trace.t, trace.max, trace._window, trace._t_last = 0.0, [], [], -np.inf, 0.0
    cuts = np.unique(np.concatenate([[0, 1, n], rng.integers(1, n, 12)]))
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        trace.record_values(int(lo), t[lo:hi], [values[lo:hi]], block=256)
    got = trace.result()
    item_max = values.max(axis=1)
    ends = [k for k in range(n) if k % every == 0] + ([n - 1] if (n - 1) % every else [])
    starts = [0] + [k + 1 for k in ends[:-1]]
    assert np.array_equal(got["t"], t[ends])
    assert np.array_equal(got["max"], [item_max[a:b + 1].max() for a, b in zip(starts, ends)])
    assert got["peak"] == item_max.max() == got["max"].max()


@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize("with_response", [False, True])
def test_the_energy_drift_is_recorded_in_the_loop_and_is_the_column_runs(monkeypatch, name, with_response):
    """``simulate``'s default energy drift (``EnergyDrift``: the system's total energy, the force
    pass's potential plus every dof's kinetic energy) is computed in the loop. Its kinetic sum runs
    in another order than ``(v v) @ M``, so the drift equals the column run's (and the Python
    step loop's) to round-off of the energy; the states and a response beside it are the column
    run's bits."""
    scene_fn, observers_fn = SCENES[name]
    scene = scene_fn()

    def run(**kw):
        obs = observers_fn()[:1] if with_response else []
        return simulate(scene, T_END, "verlet", DT, observers=obs, **kw), obs

    calls = _count_values_steps(monkeypatch)
    (loop, obs_loop) = run()
    assert sum(calls) == round(T_END / DT), "the whole run recorded in the loop"
    monkeypatch.setattr(recording, "plan", lambda system, observers: None)
    (cols, obs_cols) = run()
    (python, _) = run(integrator_options={"compiled": False})
    assert loop.energy_drift > 1e-9  # Verlet's drift, well above round-off
    for ref in (cols, python):
        assert abs(loop.energy_drift - ref.energy_drift) <= 1e-12, (loop.energy_drift, ref.energy_drift)
    assert np.array_equal(loop.final_state.u, cols.final_state.u)
    assert np.array_equal(loop.final_state.v, cols.final_state.v)
    assert _same_bits(_kept(obs_loop), _kept(obs_cols))


def test_a_drift_with_dissipated_work_is_not_recorded_in_the_loop():
    """With dampers the drift adds the dissipated work row by row: it offers no recording."""
    from topopt_gran.solve.observers import EnergyDrift
    from test_elements import damped_chain

    scene, _ = damped_chain()
    drift = EnergyDrift()
    drift.start(System(scene), 10, DT)
    assert drift.system.velocity_dependent and drift.recordings() is None
    undamped = EnergyDrift()
    undamped.start(System(filled_packing_2d()), 10, DT)
    assert [type(r).__name__ for r in undamped.recordings()] == ["TotalEnergy"]


def test_sampled_observers_read_only_their_sampled_rows_and_get_the_python_loops_samples(monkeypatch):
    """A sampled observer (``every`` k steps: probes, group energies) takes from a compiled block
    only its sampled rows, the same samples at the same times as the Python step loop's."""
    from topopt_gran.solve.observers import GroupEnergy, ProbeSignals

    def observers():
        return [ProbeSignals([3, 14, 40], "v", every=7), GroupEnergy({"last": [5, 11, 17], "in": [14, 15]}, every=5)]

    scene = filled_packing_2d()
    fast, slow = observers(), observers()
    calls = []
    real = ProbeSignals.record
    monkeypatch.setattr(ProbeSignals, "record", lambda self, n, state: calls.append(n) or real(self, n, state))
    simulate(scene, T_END, "verlet", DT, observers=fast, energy_drift=False)
    steps = round(T_END / DT)
    assert calls == list(range(0, steps + 1, 7)), "step 0, then only the sampled rows"
    simulate(scene, T_END, "verlet", DT, observers=slow, energy_drift=False, integrator_options={"compiled": False})
    for a, b in zip(fast, slow):
        assert _same_bits(a.result(), b.result())
    assert len(fast[1].result()["t"]) == steps // 5 + 1
