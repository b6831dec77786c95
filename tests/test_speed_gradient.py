"""The gradient's memory budget (issue 18, item 5): ``memory_mb`` plans the history.

``"auto"`` stores every state when they fit in the budget and otherwise checkpoints at the
interval of least memory (``history.plan_history``). Checked here: the planned checkpointed
gradient equals the store-all one to round-off (Verlet and RK4, 2-D with walls and intruders,
3-D with walls) and central differences on a precompressed chain; the traced peak memory of a
gradient stays under its budget while store-all would not; the interval is the one of least
memory; a budget too small names the budget it needs; bad budgets are refused by name.
"""
import tracemalloc

import numpy as np
import pytest

from topopt_gran.adjoint import history
from topopt_gran.adjoint.gradient import transient_gradient
from topopt_gran.errors import InputError
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, ReactionForce, Target
from topopt_gran.solve.simulate import simulate

from test_adjoint import chain_scene, precompress
from helpers import crystal_3d, filled_packing_2d as packing_2d

DT = {"verlet": 5e-8, "rk4": 5e-8}
T_END = 4e-5  # 800 Verlet steps: the wave reaches the far walls of the 6 x 6 packing


def energy_of_far_beads(scene):
    far = np.flatnonzero(scene.X[:, 0] >= scene.X[:, 0].max() - 1e-9)
    return NestedPNorm([Target(ParticleEnergy(far))], S=8, T=8)


def reaction_on_walls(scene):
    walls = scene.elements["walls"]
    return NestedPNorm([Target(ReactionForce("walls", np.arange(len(walls))))], S=4, T=4)


def _flat(result):
    return np.concatenate([result.grad_props[p].ravel() for p in sorted(result.grad_props)])


def _gradient(scene, response, integrator, **kw):
    return transient_gradient(scene, response, T_END, integrator, DT[integrator], **kw)


SCENES = {"2-D, walls and intruders": packing_2d, "3-D, walls": crystal_3d}


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize("make_response", [energy_of_far_beads, reaction_on_walls])
def test_a_budgeted_gradient_equals_the_store_all_gradient(name, integrator, make_response):
    scene = SCENES[name]()
    ref = _gradient(scene, make_response(scene), integrator, history="store")
    n_steps = int(round(T_END / DT[integrator]))
    stored = history.stored_bytes(scene.X.size, n_steps)
    lean = history.checkpointed_bytes(scene.X.size, n_steps, history.checkpoint_interval(scene.X.size, n_steps))
    budget = 0.5 * (lean / (1 - history.PLAN_MARGIN) + stored) / 1e6  # store-all does not fit: "auto" checkpoints
    assert budget * 1e6 < stored
    res = _gradient(scene, make_response(scene), integrator, history="auto", memory_mb=budget)
    assert res.run.steps > 100 and 1 < res.n_stored_states < res.run.steps / 2  # checkpointed
    g, g_ref = _flat(res), _flat(ref)
    assert np.abs(g_ref).max() > 0
    np.testing.assert_allclose(g, g_ref, rtol=0, atol=1e-12 * np.abs(g_ref).max())
    assert res.value == pytest.approx(ref.value, rel=1e-13)


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_a_budgeted_gradient_matches_central_differences(integrator):
    # the precompressed chain keeps its contacts closed: f is smooth in the densities
    scene = precompress(chain_scene()[0])
    t_end, dt = 1.5e-4, {"verlet": 1e-7, "rk4": 2e-7}[integrator]

    def response():
        return NestedPNorm([Target(ParticleEnergy([len(scene.X) - 1]))], S=8, T=8)

    def f(rho):
        props = scene.props.copy()
        props.rho = rho
        resp = response()
        simulate(scene, t_end, integrator, dt, observers=[resp], props=props, energy_drift=False)
        return resp.value()

    res = transient_gradient(scene, response(), t_end, integrator, dt, memory_mb=0.2)
    assert 1 < res.n_stored_states < res.run.steps / 4  # the budget made it checkpoint
    rho = scene.props.rho.astype(float)
    d = np.random.default_rng(7).uniform(-1, 1, len(rho)) * rho
    h = 1e-5
    fd = (f(rho + h * d) - f(rho - h * d)) / (2 * h)
    assert abs(fd) > 0
    assert abs(res.grad_props["rho"] @ d - fd) <= 1e-6 * abs(fd)


def _traced_peak(job) -> int:
    tracemalloc.start()
    try:
        job()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_the_traced_peak_of_a_gradient_stays_within_its_budget():
    scene = packing_2d()
    t_end = 8000 * DT["verlet"]  # store-all: ~15 MB of states

    def gradient(**kw):
        return transient_gradient(scene, energy_of_far_beads(scene), t_end, "verlet", DT["verlet"], **kw)

    gradient(history="auto", memory_mb=4.0)  # compile (or load) the loops outside the trace
    budget_mb = 4.0
    peak_budgeted = _traced_peak(lambda: gradient(history="auto", memory_mb=budget_mb))
    peak_store = _traced_peak(lambda: gradient(history="store"))
    assert peak_store > 2 * budget_mb * 1e6  # the budget binds: store-all would exceed it
    assert peak_budgeted < budget_mb * 1e6


def test_auto_stores_what_fits_and_checkpoints_at_the_interval_of_least_memory():
    ndof, n_steps = 1524, 30000  # the 20 x 20 all-sites packing, 30 000 Verlet steps
    assert history.plan_history("auto", ndof, 100) == ("store", None)
    kind, k = history.plan_history("auto", ndof, n_steps)
    assert kind == "checkpoint"
    memory = [history.checkpointed_bytes(ndof, n_steps, j) for j in range(1, 2000)]
    best = 1 + int(np.argmin(memory))
    assert abs(k - best) <= 1  # the closed form is the brute-force minimum
    assert history.checkpointed_bytes(ndof, n_steps, k) <= 0.9 * 58e6  # issue 18's goal for this case
    assert history.plan_history("store", ndof, n_steps) == ("store", None)  # as asked
    assert history.plan_history("checkpoint", ndof, n_steps, every=300) == ("checkpoint", 300)


def test_checkpoints_that_keep_accelerations_are_planned_with_them():
    """Newmark's extrapolated guess: each checkpoint keeps a_(n-1), a_(n-2) (``steps_back`` = 2),
    counted in the plan; its interval of least memory is again the brute-force minimum."""
    ndof, n_steps, back = 1524, 30000, 2
    k = history.checkpoint_interval(ndof, n_steps, back)
    memory = [history.checkpointed_bytes(ndof, n_steps, j, back) for j in range(1, 2000)]
    assert abs(k - (1 + int(np.argmin(memory)))) <= 1
    assert k > history.checkpoint_interval(ndof, n_steps)  # dearer checkpoints: fewer of them
    extra = history.checkpointed_bytes(ndof, n_steps, k, back) - history.checkpointed_bytes(ndof, n_steps, k)
    assert extra == (n_steps // k + 1) * back * 8 * ndof
    need = history.checkpointed_bytes(ndof, n_steps, k, back) / (1 - history.PLAN_MARGIN) / 1e6
    with pytest.raises(InputError, match="memory_mb"):
        history.plan_history("checkpoint", ndof, n_steps, memory_mb=0.99 * need, back=back)
    assert history.plan_history("checkpoint", ndof, n_steps, memory_mb=1.01 * need, back=back) == ("checkpoint", k)


def test_the_default_budget_is_a_target_and_a_given_one_a_bound():
    # 800 steps of the 200 x 200 all-sites packing: neither history fits in the default 256 MB
    ndof, n_steps = 159204, 800
    lean = history.checkpointed_bytes(ndof, n_steps, history.checkpoint_interval(ndof, n_steps))
    assert lean < history.stored_bytes(ndof, n_steps) and lean > 0.9 * history.STORE_LIMIT_BYTES
    assert history.plan_history("auto", ndof, n_steps)[0] == "checkpoint"  # the leaner one, no error
    assert history.plan_history("auto", ndof, 3) == ("store", None)  # 4 states fit
    with pytest.raises(InputError, match=r"memory_mb=256"):
        history.plan_history("auto", ndof, n_steps, memory_mb=256)


def test_a_budget_too_small_names_the_budget_it_needs():
    with pytest.raises(InputError, match=r"memory_mb=1.0: .*30000 steps of 1524 dofs.*needs about 30.3 MB; "
                                         r"raise memory_mb to at least 31"):
        history.plan_history("auto", 1524, 30000, memory_mb=1.0)
    with pytest.raises(InputError, match=r"a checkpoint every 3000 steps"):
        history.plan_history("checkpoint", 1524, 30000, memory_mb=58.0, every=3000)  # 2 x 3000 rows


BAD_BUDGETS = {"nan": float("nan"), "inf": float("inf"), "negative": -5.0, "zero": 0.0, "huge": 1e9,
               "text": "58", "bool": True, "list": [58.0]}  # None is the default budget


@pytest.mark.parametrize("case", list(BAD_BUDGETS))
def test_a_bad_budget_is_refused_by_name(case):
    scene = precompress(chain_scene()[0])
    resp = NestedPNorm([Target(ParticleEnergy([1]))])
    with pytest.raises(InputError, match=r"memory_mb=.*(expected a finite number|out of range).*MB"):
        transient_gradient(scene, resp, 1e-6, "verlet", 1e-7, memory_mb=BAD_BUDGETS[case])
    with pytest.raises(InputError, match=r"memory_mb="):
        history.check_memory_mb(BAD_BUDGETS[case])


@pytest.mark.parametrize("kind", ["store", "checkpoint"])
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_prefetched_sweeps_are_bitwise_the_sequential_ones(integrator, kind):
    # checkpointed: the worker recomputes and the sweep's side takes the partials; store-all:
    # the worker takes the partials. Either way the same numbers in the same order.
    from topopt_gran.adjoint.gradient import ForwardWithHistory
    from topopt_gran.solve.integrators.explicit_adjoint import explicit_newmark_adjoint, rk4_compiled_adjoint

    sweep = {"verlet": explicit_newmark_adjoint, "rk4": rk4_compiled_adjoint}[integrator]
    scene = packing_2d()
    out = []
    for pipeline in (True, False):
        fwd = ForwardWithHistory(scene, energy_of_far_beads(scene), T_END, integrator, DT[integrator],
                                 history=kind, every=37)
        fwd.response.prepare_adjoint()
        sens = sweep(fwd.system, fwd.integ, fwd.hist, fwd.response, DT[integrator], pipeline=pipeline)
        out.append(np.concatenate([sens.g_mass, sens.g_u0, *[g.ravel() for g in sens.g_params]]))
    assert np.abs(out[1]).max() > 0
    assert np.array_equal(out[0], out[1])


def test_the_prefetch_thread_runs_only_with_a_second_cpu(monkeypatch):
    from topopt_gran.solve.integrators import explicit_adjoint

    def machine(cpus):
        monkeypatch.setattr(explicit_adjoint.os, "sched_getaffinity", lambda pid: set(range(cpus)))
        return explicit_adjoint.prefetch_pays()

    assert not machine(1)  # one CPU: the two threads would take turns
    assert machine(2)


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("make_response", [energy_of_far_beads, reaction_on_walls])
def test_a_checkpointed_forward_steps_in_column_blocks_and_gives_the_same_gradient(monkeypatch, integrator,
                                                                                  make_response):
    """A checkpointed history keeps only every k-th state (``Recorder.states_every``), so the
    gradient's forward runs the observers' column blocks, or records the energy in the loop
    (Verlet), and hands it just those states (no whole row is written): the same checkpoints, so
    the same gradient bit for bit as the forward that writes whole rows, and store-all's to round-off."""
    from topopt_gran.solve import recording
    from topopt_gran.solve import simulate as simulate_module
    from topopt_gran.solve.integrators import explicit

    scene = packing_2d()
    whole_rows, in_loop = [], []
    record_block = history.Checkpointed.record_block
    monkeypatch.setattr(history.Checkpointed, "record_block",
                        lambda self, blk, copy=True: whole_rows.append(len(blk)) or record_block(self, blk, copy))
    step_values = explicit.step_values
    monkeypatch.setattr(explicit, "step_values", lambda *a: in_loop.append(a[4].shape[0]) or step_values(*a))
    fast = _gradient(scene, make_response(scene), integrator, history="checkpoint", checkpoint_every=37)
    assert not whole_rows  # the column path, or the values recorded in the loop
    in_loop_expected = integrator == "verlet" and make_response is energy_of_far_beads
    assert (sum(in_loop) == fast.run.steps) if in_loop_expected else not in_loop
    observed_columns = simulate_module._observed_columns
    monkeypatch.setattr(simulate_module, "_observed_columns", lambda obs, hook, rec: None)
    plan = recording.plan
    monkeypatch.setattr(recording, "plan", lambda system, obs: None)
    rows = _gradient(scene, make_response(scene), integrator, history="checkpoint", checkpoint_every=37)
    assert sum(whole_rows) == rows.run.steps  # the reference handed over every row
    monkeypatch.setattr(simulate_module, "_observed_columns", observed_columns)
    monkeypatch.setattr(recording, "plan", plan)
    assert np.array_equal(_flat(fast), _flat(rows)) and fast.value == rows.value
    ref = _gradient(scene, make_response(scene), integrator, history="store")
    np.testing.assert_allclose(_flat(fast), _flat(ref), rtol=0, atol=1e-12 * np.abs(_flat(ref)).max())


def test_a_reduced_problem_runs_the_preflight_once_not_per_gradient(monkeypatch):
    """The run's time and memory estimate and the Hertz validity warning: once when the reduced
    problem is built, not again in its forward runs with history (as in its ``evaluate``); a single
    ``transient_gradient`` still runs it."""
    from topopt_gran.solve import simulate as simulate_module
    from test_adjoint import hex_scene, reduced

    calls = []
    real = simulate_module.hertz_validity_warning
    monkeypatch.setattr(simulate_module, "hertz_validity_warning", lambda system: calls.append(1) or real(system))
    sc, param, target = hex_scene()
    rp = reduced(sc, param, target, "verlet", "pnorm", "energy", t_end=2e-6)
    for x in (rp.x0, 0.9 * rp.x0):
        rp.f(x), rp.grad(x), rp.evaluate(x)
    assert calls == []
    transient_gradient(sc, energy_of_far_beads(sc), 2e-6, "verlet", DT["verlet"])
    assert calls == [1]
