"""The bare Verlet loop with its force pass in chunks (``integrators/explicit_chunked.py``).

Each particle is stepped right after the chunk that holds the last of its elements. Every force
is then summed in the serial order and every dof's arithmetic is the serial loop's, so the states
must be the plain bare loop's bit for bit, and so the Python step loop's, whatever the chunk size.
The schedule must step every dof exactly once a step, and never before its force is complete.
"""
import dataclasses

import numpy as np
import pytest

from topopt_gran.errors import InstabilityError
from topopt_gran.solve import compiled
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators import explicit, explicit_chunked, explicit_threads, make_integrator
from topopt_gran.solve.simulate import simulate

from helpers import FAST_PATH_SCENES, filled_packing_2d

DT = 5e-8
STEPS = 800  # the wave crosses the 6 x 6 packing and reaches its walls


def _start(scene, threads=1):
    system = System(scene)
    integ = make_integrator("verlet", threads=threads)
    return system, integ, integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))


def _same_bits(x, y):
    return np.array_equal(np.asarray(x).view(np.int64), np.asarray(y).view(np.int64))


@pytest.mark.parametrize("chunk", [1, 7, 64])
@pytest.mark.parametrize("name", list(FAST_PATH_SCENES))
def test_the_chunked_bare_loop_gives_the_bare_loops_states_bit_for_bit(name, chunk):
    system, integ, s = _start(FAST_PATH_SCENES[name]())
    serial, n = explicit.advance_bare(integ, system, s, DT, STEPS)
    chunked, m = explicit_chunked.advance_bare(integ, system, s, DT, STEPS, chunk=chunk)
    assert n == m == STEPS and np.abs(serial.u).max() > 1e-9, "the wave moved the packing"
    cs = explicit_chunked.chunked(system, chunk)
    assert cs is not None and cs.n_chunks > 1
    for field in ("u", "v", "a"):
        assert _same_bits(getattr(serial, field), getattr(chunked, field)), (name, chunk, field)
    assert serial.t == chunked.t


@pytest.mark.parametrize("chunk", [1, 7, 64])
@pytest.mark.parametrize("name", list(FAST_PATH_SCENES))
def test_each_threads_part_in_chunks_gives_the_threaded_loops_states_bit_for_bit(name, chunk):
    """The threaded bare loop with each thread's part in chunks: its sums are the threaded loop's
    (the rest first, then each part in its order), so its states are that loop's bits."""
    system, integ, s = _start(FAST_PATH_SCENES[name](), threads=2)
    threaded, n = explicit_threads.threads_advance_bare(integ, system, s, DT, STEPS)
    chunked, m = explicit_chunked.threads_advance_bare(integ, system, s, DT, STEPS, chunk=chunk)
    assert n == m == STEPS and np.abs(threaded.u).max() > 1e-9
    pc = explicit_chunked.chunked_parts(system, 2, chunk)
    assert pc is not None and all(len(ptr) > 2 for ptr in pc.ptrs), "every part in several chunks"
    for field in ("u", "v", "a"):
        assert _same_bits(getattr(threaded, field), getattr(chunked, field)), (name, chunk, field)


@pytest.mark.parametrize("chunk", [1, 5, 64, 10**6])
@pytest.mark.parametrize("name", list(FAST_PATH_SCENES))
def test_every_dof_is_stepped_once_after_the_last_chunk_that_touches_it(name, chunk):
    system = System(FAST_PATH_SCENES[name]())
    cs = compiled.chunk_system(system, chunk)
    stepped_at = np.full(system.ndof, -1)
    for q in range(cs.n_chunks):
        for lo, hi in cs.runs[cs.ptr[q]:cs.ptr[q + 1]]:
            assert (stepped_at[lo:hi] == -1).all(), "a dof stepped twice"
            stepped_at[lo:hi] = q
    assert (stepped_at >= 0).all(), "a dof never stepped"
    last, q0 = np.zeros(system.n, dtype=int), 0
    for bg in system.groups:
        n_chunks = -(-len(bg.group) // chunk)
        for k, nodes in enumerate(bg.group.nodes):
            last[nodes] = np.maximum(last[nodes], q0 + k // chunk)
        q0 += n_chunks
    assert q0 == cs.n_chunks
    assert np.array_equal(stepped_at, np.repeat(last, system.dim))  # at once, and not before


@pytest.mark.parametrize("name", list(FAST_PATH_SCENES))
def test_the_chunks_data_are_the_groups_data_in_order(name):
    """Laid end to end, each group's sliced chunk data is the whole group's; shared arrays are passed whole."""
    system = System(FAST_PATH_SCENES[name]())
    cs = compiled.chunk_system(system, 7)
    for datas, offsets, sliced, group_data in zip(cs.datas, cs.offsets, cs.kernels.sliced, system.compiled.datas):
        assert len(datas) == len(group_data)
        for k, cut in enumerate(sliced):
            assert np.array_equal(datas[k], group_data[k])
            if cut:
                assert offsets[k, -1] == len(datas[k]) and (np.diff(offsets[k]) > 0).all()


def _chunks_of(monkeypatch, elements: int) -> None:
    """Chunks of ``elements`` for every scene of more than that (the test scenes are far below
    ``CHUNKED_ABOVE``)."""
    monkeypatch.setattr(explicit_chunked, "CHUNK", elements)
    monkeypatch.setattr(explicit_chunked, "CHUNKED_ABOVE", elements)


def test_a_large_scene_steps_in_chunks_and_a_small_one_does_not(monkeypatch):
    calls = []
    real = explicit_chunked.chunked_loop
    monkeypatch.setattr(explicit_chunked, "chunked_loop", lambda cs: calls.append(cs) or real(cs))
    scene = filled_packing_2d()
    n_elements = sum(len(bg.group) for bg in System(scene).groups)
    bare = simulate(scene, STEPS * DT, "verlet", DT, energy_drift=False).final_state
    assert calls == [], "a scene of one chunk steps with the plain loop"
    _chunks_of(monkeypatch, n_elements // 4)
    chunked = simulate(scene, STEPS * DT, "verlet", DT, energy_drift=False).final_state
    assert len(calls) >= 1 and calls[0].n_chunks >= 4
    python = simulate(scene, STEPS * DT, "verlet", DT, energy_drift=False,
                      integrator_options={"compiled": False}).final_state
    for field in ("u", "v", "a"):
        assert _same_bits(getattr(bare, field), getattr(chunked, field))
        assert _same_bits(getattr(python, field), getattr(chunked, field))


def test_each_threads_chunks_step_its_own_dofs_once_after_their_last_chunk():
    system = System(filled_packing_2d())
    ps = explicit_threads.partitioned(system, 2)
    pc = explicit_chunked.chunked_parts(system, 2, 5)
    new_to_old = ps.dofs[::system.dim] // system.dim
    old_to_new = np.argsort(new_to_old)
    groups = [[g for _, t, _, g in compiled._split_groups(system, ps.owner, old_to_new, 2) if t == part]
              for part in range(2)]
    for t, (ptr, runs) in enumerate(zip(pc.ptrs, pc.runs)):
        stepped = np.zeros(system.ndof, dtype=int)
        last, q0 = np.zeros(system.n, dtype=int), 0
        for group in groups[t]:
            for k, nodes in enumerate(group.nodes):
                last[nodes] = np.maximum(last[nodes], q0 + k // 5)
            q0 += -(-len(group) // 5)
        for q in range(len(ptr) - 1):
            for lo, hi in runs[ptr[q]:ptr[q + 1]]:
                stepped[lo:hi] += 1
                assert (np.repeat(last, system.dim)[lo:hi] == q).all()
        mine = np.zeros(system.ndof, dtype=int)
        mine[ps.bounds[t]:ps.bounds[t + 1]] = 1
        assert np.array_equal(stepped, mine), "each of its dofs once, and no other thread's"


def test_a_large_scene_on_threads_steps_each_part_in_chunks(monkeypatch):
    calls = []
    real = explicit_chunked.threads_chunked_loop
    monkeypatch.setattr(explicit_chunked, "threads_chunked_loop", lambda pc: calls.append(pc) or real(pc))
    scene = filled_packing_2d()
    run = dict(integrator_options={"threads": 2}, energy_drift=False)
    plain = simulate(scene, STEPS * DT, "verlet", DT, **run).final_state
    assert calls == []
    monkeypatch.setattr(explicit_chunked, "CHUNKED_ABOVE", 16)
    chunked = simulate(scene, STEPS * DT, "verlet", DT, **run).final_state
    assert len(calls) == 1
    for field in ("u", "v", "a"):
        assert _same_bits(getattr(plain, field), getattr(chunked, field))


def test_a_chunked_run_that_blows_up_stops_at_the_plain_runs_step(monkeypatch):
    scene = filled_packing_2d()
    messages = []
    for chunk in (10**9, 16):
        _chunks_of(monkeypatch, chunk)
        with pytest.raises(InstabilityError, match="NaN/inf at step") as err:
            simulate(scene, 4e-2, "verlet", 2e-5, energy_drift=False, stability_check="off")
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "at step 1 " not in messages[0]


def test_a_group_whose_element_type_hands_out_other_kernels_per_chunk_is_not_chunked(monkeypatch):
    """The chunks are the element type's own compiled subsets; where one chunk gets another kernel
    than the others, or data that is not arrays, the system is not chunked (the plain loop runs)."""
    system = System(filled_packing_2d())
    etype = type(system.groups[0].etype)
    real = etype.compiled
    calls = []

    def other_kernel_for_the_second_chunk(self, group, params, X):
        calls.append(1)
        got = real(self, group, params, X)
        return dataclasses.replace(got, force=lambda *a: 0.0) if len(calls) == 2 else got

    def a_scalar_in_the_data(self, group, params, X):
        got = real(self, group, params, X)
        return dataclasses.replace(got, data=got.data + (1.0,))

    assert compiled.chunk_system(system, 7) is not None
    for patch in (other_kernel_for_the_second_chunk, a_scalar_in_the_data):
        monkeypatch.setattr(etype, "compiled", patch)
        assert compiled.chunk_system(system, 7) is None, patch.__name__


def _energy_response(system, moved=None):
    """The peak energy of a few particles: those that ``moved`` most (a state), else the last ones."""
    from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target

    if moved is None:
        targets = np.arange(system.n - 6, system.n - 1)
    else:
        targets = np.sort(np.argsort(np.abs(moved.u.reshape(system.n, system.dim)).sum(axis=1))[-5:])
    return NestedPNorm([Target(ParticleEnergy(targets))], S=8, T=8)


#: the fast-path scenes whose element types hand out energy kernels (the exact geometry's do not,
#: so its responses are read from columns, not recorded in the loop)
RECORDED_SCENES = [name for name in FAST_PATH_SCENES if "exact" not in name]


@pytest.mark.parametrize("chunk", [1, 7, 64])
@pytest.mark.parametrize("name", RECORDED_SCENES)
def test_the_chunked_values_loop_records_the_plain_loops_values_bit_for_bit(name, chunk):
    """The responses recorded in the loop with the force pass in chunks: the particles the
    recording reads are stepped after it has read them, so the values and the states are the
    plain values loop's bits."""
    from topopt_gran.solve import recording

    system, integ, s = _start(FAST_PATH_SCENES[name]())
    obs = _energy_response(system, explicit.advance_bare(integ, system, s, DT, STEPS)[0])
    obs.start(system, STEPS, DT)
    plan = recording.plan(system, [obs])
    assert plan is not None and plan.reads is not None and not plan.has_totals
    S_plain, S_cut = np.empty((STEPS, plan.n_items)), np.empty((STEPS, plan.n_items))
    plain = explicit.step_values(integ, system, s, DT, S_plain, plan)
    cut = explicit_chunked.step_values(integ, system, s, DT, S_cut, plan, chunk=chunk)
    assert S_plain.max() > 0, "the targets moved"
    assert _same_bits(S_plain, S_cut)
    for field in ("u", "v", "a"):
        assert _same_bits(getattr(plain, field), getattr(cut, field)), field
    cs = explicit_chunked.chunked(system, chunk, plan.reads)
    last = cs.runs[cs.ptr[-2]:cs.ptr[-1]]
    assert sum(int(hi - lo) for lo, hi in last) == len(plan.reads) * system.dim
    assert set(plan.reads) >= set(np.asarray(obs.columns()) // system.dim)  # what the column path reads


def test_a_large_scene_records_in_chunks_unless_a_total_energy_is_recorded(monkeypatch):
    calls = []
    real = explicit_chunked.values_loop
    monkeypatch.setattr(explicit_chunked, "values_loop", lambda cs: calls.append(cs) or real(cs))
    scene = filled_packing_2d()
    system = System(scene)

    def objective(**kw):
        run = simulate(scene, STEPS * DT, "verlet", DT, observers=[_energy_response(system)], **kw)
        return run.outputs[0]["objective"], run.final_state

    plain = objective(energy_drift=False)
    assert calls == []
    _chunks_of(monkeypatch, 16)
    cut = objective(energy_drift=False)
    assert len(calls) >= 1
    assert plain[0] == cut[0] and _same_bits(plain[1].u, cut[1].u)
    calls.clear()
    objective()  # with the energy drift: its kinetic sum reads every dof, so the plain loop
    assert calls == []
