"""The explicit fast path (issue 18, item 1) against the reference paths.

A run that nobody reads (no observer, recorder or hook) steps without writing state rows
(``Integrator.advance``), and a run whose observers read a few columns (``Observer.columns``)
keeps only those: the states must be bitwise those of the observed compiled run and of the
Python step loop, since the arithmetic is the same, operation for operation; the responses
agree with the step-by-step ones to round-off (sums in another order, 1e-12 relative). The compiled
kernels index with unsigned 32-bit connectivity (``elements/_hertz.kernel_nodes``): the same
arithmetic again, so the same forces and adjoint products bit for bit, in 2-D and 3-D, with walls
and intruders.
"""
import numpy as np
import pytest

from topopt_gran.errors import InputError, InstabilityError
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, ReactionForce, Target
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators import explicit
from topopt_gran.solve.simulate import simulate
from topopt_gran.elements._hertz import KERNEL_INDEX, kernel_nodes

from helpers import FAST_PATH_SCENES, Reads, filled_packing_2d

DT = 5e-8
T_END = 4e-5  # 800 steps: the wave crosses a 6 x 6 packing and reaches its walls


packing_2d = filled_packing_2d
SCENES = FAST_PATH_SCENES


def _run(scene, integrator="verlet", dt=DT, **kw):
    return simulate(scene, T_END, integrator, dt, energy_drift=False, **kw)


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("name", list(SCENES))
def test_a_run_nobody_reads_gives_the_states_of_the_observed_and_the_python_runs(monkeypatch, name, integrator):
    scene = SCENES[name]()
    assert System(scene).compiled is not None
    calls = []
    name_bare = "advance_bare" if integrator == "verlet" else "rk4_advance_bare"
    real = getattr(explicit, name_bare)
    monkeypatch.setattr(explicit, name_bare, lambda *a: calls.append(a[-1]) or real(*a))
    bare = _run(scene, integrator).final_state
    assert sum(calls) == round(T_END / DT), "the run took the bare loop"
    reads = Reads()
    observed = _run(scene, integrator, observers=[reads])
    python = _run(scene, integrator, integrator_options={"compiled": False}).final_state
    assert observed.outputs[0]["rows"] == observed.steps + 1  # the observer saw every state
    assert np.abs(bare.u).max() > 1e-9, "the wave moved the packing"
    for other in (observed.final_state, python):
        for field in ("u", "v", "a"):
            assert np.array_equal(getattr(bare, field), getattr(other, field)), (name, field)
        assert bare.t == other.t


def test_the_verlet_dof_pass_divides_by_inf_on_fixed_dofs_as_python_multiplies_by_free():
    """``a = -f / M_inf`` (``fixed_infinite``: inf on the fixed dofs) in the compiled dof passes is
    the Python step's ``-(f free) / M`` value for value: the same numbers on free dofs, a zero of
    the same sign on fixed ones, NaN where that is NaN (finite, zero, signed zero, inf, NaN, tiny
    and huge forces)."""
    from numba import njit

    from topopt_gran.solve.compiled import fixed_infinite

    @njit(error_model="numpy")
    def accelerations(f, M_inf):
        v, a = np.zeros_like(f), np.empty_like(f)
        for i in range(f.shape[0]):
            explicit._verlet_correct(i, v, a, f, M_inf, 1.0)
        return a

    values = np.array([3.0, -3.0, 0.0, -0.0, np.inf, -np.inf, np.nan, 1e-310, -1e300, 7.25e-3])
    f = np.concatenate([values, values])
    free = np.repeat([True, False], len(values))
    M = np.random.default_rng(3).uniform(1e-3, 1.0, len(f))
    with np.errstate(invalid="ignore"):  # inf * 0
        python = -(f * free) / M
    compiled = accelerations(f, fixed_infinite(M, free))
    assert np.array_equal(compiled, python, equal_nan=True)
    assert np.array_equal(np.signbit(compiled[~np.isnan(python)]), np.signbit(python[~np.isnan(python)]))
    assert (compiled[~free][~np.isnan(python[~free])] == 0).all()


@pytest.mark.parametrize("bare_steps", [8, 4096])
def test_a_bare_run_that_blows_up_stops_at_the_observed_runs_step(monkeypatch, bare_steps):
    """No per-step check in the bare loop: the block that ends NaN/inf is stepped again with rows,
    so the error names the same first bad step as the observed run's (in the third block of 8, or
    in the first and only one)."""
    from topopt_gran.solve import simulate as simulate_module

    monkeypatch.setattr(simulate_module, "BARE_STEPS", bare_steps)
    scene = packing_2d()
    messages = []
    for observers in ((), (Reads(),)):
        with pytest.raises(InstabilityError, match="NaN/inf at step") as err:
            simulate(scene, 4e-2, "verlet", 2e-5, observers=observers, energy_drift=False, stability_check="off")
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "at step 1 " not in messages[0]


@pytest.mark.parametrize("integrator, dt", [("verlet", 2e-5), ("rk4", 4e-5)])
def test_the_rows_loop_stops_at_the_python_loops_first_bad_step(integrator, dt):
    """The rows loop tests its block's rows once, at the end (``explicit._finite_rows``: a NaN or
    inf stays in every later row), and searches back only if the last row is bad: the step the
    error names is still the Python step loop's, which tests every state."""
    scene = packing_2d()
    messages = []
    for compiled in (True, False):
        with pytest.raises(InstabilityError, match="NaN/inf at step") as err:
            simulate(scene, 4e-2, integrator, dt, observers=(Reads(),), energy_drift=False, stability_check="off",
                     integrator_options={"compiled": compiled})
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "at step 1 " not in messages[0]


def test_the_first_bad_step_is_found_a_few_rows_at_a_time(monkeypatch):
    """The search for the first bad step re-steps ``block_rows`` rows at a time (a normal block's
    memory; was: all the bare chunk's 4096 rows at once, GBs on a large scene): the same step over
    several small blocks, and never a block larger than that."""
    from topopt_gran.solve import simulate as simulate_module

    sizes = []
    new_block = explicit.new_block
    monkeypatch.setattr(explicit, "new_block", lambda n, ndof: sizes.append(n) or new_block(n, ndof))
    scene = packing_2d()
    with pytest.raises(InstabilityError, match="NaN/inf at step") as whole:
        simulate(scene, 4e-2, "verlet", 2e-5, observers=(Reads(),), energy_drift=False, stability_check="off")
    monkeypatch.setattr(simulate_module, "BARE_STEPS", 4096)
    monkeypatch.setattr(explicit, "block_rows", lambda ndof: 8)
    sizes.clear()
    with pytest.raises(InstabilityError, match="NaN/inf at step") as bare:
        simulate(scene, 4e-2, "verlet", 2e-5, energy_drift=False, stability_check="off")
    assert str(bare.value) == str(whole.value)
    step = int(str(whole.value).split("NaN/inf at step ")[1].split()[0])
    assert step > 16 and sizes == [8]  # found past two small blocks, in one buffer of 8 rows


@pytest.mark.parametrize("name", list(SCENES))
def test_compiled_kernels_take_unsigned_connectivity_and_give_the_reference_force(name):
    scene = SCENES[name]()
    system = System(scene)
    cs = system.compiled
    for data in cs.datas:
        nodes = [a for a in data if a.dtype.kind in "iu"]
        assert nodes and all(a.dtype == KERNEL_INDEX for a in nodes)
    rng = np.random.default_rng(1)
    u = 1e-6 * rng.standard_normal((system.n, system.dim))  # about half the contacts compressed
    out = np.zeros_like(u)
    pe = cs.force(u, cs.datas, out)
    ref = np.zeros_like(u)
    ref_pe = sum(bg.etype.add_force(u, system.X, bg.group, bg.params, ref) for bg in system.groups)
    assert np.abs(ref).max() > 0
    assert np.array_equal(out, ref) and pe == ref_pe


def test_compiled_adjoint_products_are_the_reference_ones():
    scene = packing_2d()
    system = System(scene)
    cs = system.compiled
    rng = np.random.default_rng(2)
    u = 1e-6 * rng.standard_normal((system.n, 2))
    lam = rng.standard_normal((system.n, 2))
    out = np.zeros_like(u)
    gs = tuple(np.zeros((len(bg.group), bg.params.shape[1])) for bg in system.groups)
    cs.adjoint(u, cs.datas, lam, out, gs)
    ref = np.zeros_like(u)
    for bg, g in zip(system.groups, gs):
        g_ref = bg.etype.adjoint_products(u, system.X, bg.group, bg.params, lam, ref)
        assert np.allclose(-g, g_ref, rtol=1e-14, atol=0)
    assert np.abs(ref).max() > 0 and np.allclose(out, ref, rtol=1e-14, atol=1e-14 * np.abs(ref).max())


@pytest.mark.parametrize("bad", [np.array([[0, 2**32 - 1]]), np.array([[0, 2**40]])])
def test_more_particles_than_the_kernels_index_are_refused(bad):
    with pytest.raises(InputError, match="split the scene"):
        kernel_nodes(bad)


def test_kernel_nodes_keeps_the_indices():
    nodes = np.array([[0, 5], [7, 2**31]])
    out = kernel_nodes(nodes)
    assert out.dtype == KERNEL_INDEX and out.flags.c_contiguous and np.array_equal(out.astype(np.int64), nodes)


# --- observers that read a few columns (issue 18, item 2, first part) -------------------------
def _dispersion_response(scene):
    """The `dispersion` objective on the 6 x 6 packing: energy of the last column's beads."""
    last = [r * 6 + 5 for r in range(6)]
    return NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8)


def _reaction_response(scene):
    walls = scene.elements["walls"]
    return NestedPNorm([Target(ReactionForce("walls", walls.tags["right"]))], S=4, T=4)


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("make", [_dispersion_response, _reaction_response])
def test_a_response_reading_a_few_columns_gives_the_whole_row_and_step_values(monkeypatch, make, integrator):
    scene = packing_2d()
    from topopt_gran.solve import recording
    monkeypatch.setattr(recording, "plan", lambda system, obs: None)  # the energy is recorded in the loop otherwise
    calls = []
    name, n_arg = ("step_columns", 4) if integrator == "verlet" else ("rk4_step_columns", 3)
    real = getattr(explicit, name)
    monkeypatch.setattr(explicit, name, lambda *a, **k: calls.append(a[n_arg]) or real(*a, **k))
    cols = _run(scene, integrator, observers=[make(scene)])
    assert sum(calls) == round(T_END / DT), "the run kept only the response's columns"
    whole = _run(scene, integrator, observers=[make(scene), Reads()])  # Reads needs whole rows
    steps = _run(scene, integrator, observers=[make(scene)], integrator_options={"compiled": False})
    f_cols, f_whole, f_steps = (r.outputs[0]["objective"] for r in (cols, whole, steps))
    assert f_steps > 0
    assert abs(f_cols - f_steps) <= 1e-12 * f_steps and abs(f_whole - f_steps) <= 1e-12 * f_steps
    for field in ("u", "v", "a"):
        assert np.array_equal(getattr(cols.final_state, field), getattr(steps.final_state, field)), field


def test_a_column_run_that_blows_up_stops_at_the_whole_row_runs_step(monkeypatch):
    scene = packing_2d()
    from topopt_gran.solve import recording
    monkeypatch.setattr(recording, "plan", lambda system, obs: None)  # columns, not values recorded in the loop
    messages = []
    for extra in ((), (Reads(),)):
        with pytest.raises(InstabilityError, match="NaN/inf at step") as err:
            simulate(scene, 4e-2, "verlet", 2e-5, observers=[_dispersion_response(scene), *extra],
                     energy_drift=False, stability_check="off")
        messages.append(str(err.value))
    assert messages[0] == messages[1] and "at step 1 " not in messages[0]


def test_a_block_of_columns_maps_dofs_and_has_no_whole_states():
    blk = explicit.new_column_block(3, np.array([1, 4, 7]))
    assert np.array_equal(blk.at(np.array([7, 1])), [2, 0])
    assert blk.rows(1, 2).cols is blk.cols and blk.copy().cols is blk.cols
    with pytest.raises(TypeError, match="Block.at"):
        blk.state(0)
    whole = explicit.new_block(3, 9)
    assert np.array_equal(whole.at(np.array([7, 1])), [7, 1])


class _SeesEnergy(Reads):
    """Counts the rows whose potential energy the loop handed over (finite ``pe``)."""

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.with_pe = self.pe_rows = 0

    def record_block(self, blk):
        super().record_block(blk)
        self.pe_rows += len(blk)
        self.with_pe += int(np.isfinite(blk.pe).sum()) if blk.pe is not None else 0

    def result(self):
        return {"rows": self.rows, "with pe": self.with_pe, "pe rows": self.pe_rows}


class _ReadsEnergy(_SeesEnergy):
    reads_energy = True


@pytest.mark.parametrize("integrator, dt", [("verlet", DT), ("newmark", 1e-6)])
def test_a_run_whose_observers_read_no_energy_gets_the_same_states_without_it(integrator, dt):
    """``Block.energies``: the rows loop and compiled Newmark leave each row's potential energy out
    (NaN) when no observer reads it (``Observer.reads_energy``), with the states unchanged bit for
    bit; an observer that reads it gets every row's, equal to the system's potential energy."""
    scene = packing_2d()
    t_end = 40 * dt
    runs = {}
    for obs in (_SeesEnergy(), _ReadsEnergy()):
        runs[type(obs).__name__] = simulate(scene, t_end, integrator, dt, observers=[obs], energy_drift=False)
    blind, sees = runs["_SeesEnergy"], runs["_ReadsEnergy"]
    assert blind.outputs[0]["pe rows"] == blind.steps and blind.outputs[0]["with pe"] == 0
    assert sees.outputs[0]["with pe"] == sees.steps
    for field in ("u", "v", "a"):
        assert np.array_equal(getattr(blind.final_state, field), getattr(sees.final_state, field))


@pytest.mark.parametrize("integrator, dt", [("verlet", DT), ("newmark", 1e-6)])
def test_the_energies_a_block_asks_for_are_the_systems_potential_energies(integrator, dt):
    from topopt_gran.solve.integrators import make_integrator

    scene = packing_2d()
    system = System(scene)
    integ = make_integrator(integrator)
    s = integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
    blocks = {}
    for energies in (True, False):
        buf = explicit.new_block(30, system.ndof)
        buf.energies = energies
        blocks[energies], _, n_ok = integ.step_block(system, s, dt, 30, buf)
        assert n_ok == 30
    on, off = blocks[True], blocks[False]
    assert np.isnan(off.pe).all() and np.isfinite(on.pe).all()
    expected = [system.potential_energy(u) for u in on.u]
    assert np.allclose(on.pe, expected, rtol=1e-12, atol=0) and max(expected) > 0
    for field in ("u", "v", "a"):
        assert np.array_equal(getattr(on, field), getattr(off, field))
