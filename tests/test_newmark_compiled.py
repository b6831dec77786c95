"""Implicit Newmark in compiled blocks and its compiled backward sweep, against the Python paths;
and the two faults of the implicit integrator (restricted dofs, a scene at rest).

The compiled forward loop does the element-wise arithmetic of ``NewmarkFamily.step`` (diagonal
Newton) operation for operation and hands the steps the diagonal Newton gives up on to the
Python step (CHOLMOD), so its states must be bitwise the Python loop's, with the same Newton
iterations; only its two convergence norms are summed in another order, which could flip a
decision within round-off of the tolerance (none does in these runs). The compiled sweep solves
``K2 lam = rhs`` by the same CG but sums its dot products in another order: its gradient must
agree with the step-by-step sweep to 1e-12 relative. The gradients themselves are checked
against central differences here and in test_adjoint.py (which runs Newmark through these loops).
"""
import numpy as np
import pytest

from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.errors import ConvergenceError, InputError
from topopt_gran.model.problem import build_problem
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.assembly import System
from topopt_gran.solve.compiled import CACHE_ENV
from topopt_gran.solve.integrators import make_integrator, newmark_compiled
from topopt_gran.solve.integrators.newmark import NewmarkFamily
from topopt_gran.solve.simulate import simulate

from test_adjoint import DT, chain_scene, fd_check, hex_scene, precompress, reduced
from test_compiled import _in_3d, chain_x_only

T_END = 3e-4
DT_N = DT["newmark"]
GRADIENT_RTOL = 1e-12  # compiled sweep vs step-by-step sweep: CG's dot products summed in another order


def precompressed_chain():
    sc, param, target = chain_scene()
    return precompress(sc), param, target


def chain_3d():
    """The precompressed chain in d = 3 (the general, not the d = 2 unrolled, kernels)."""
    sc2, _, target = chain_scene()
    sc = _in_3d(precompress(sc2))
    return sc, parametrise(sc, TwoPhase("steel", p=3, q=1)), target


SCENES = {"chain": precompressed_chain, "chain_x_only": chain_x_only, "hex": hex_scene, "chain_3d": chain_3d}


def _python_loop(monkeypatch):
    """Every Newmark run (including inside ReducedProblem) steps and sweeps in Python."""
    monkeypatch.setattr(NewmarkFamily, "blocked", lambda self, system: False)


def _runs(scene, dt=DT_N, t_end=T_END, **options):
    fast = simulate(scene, t_end, "newmark", dt, integrator_options=options, stability_check="off")
    slow = simulate(scene, t_end, "newmark", dt, integrator_options={**options, "compiled": False})
    return fast, slow


def _assert_same_states(fast, slow):
    for f in ("u", "v", "a"):
        np.testing.assert_array_equal(getattr(fast.final_state, f), getattr(slow.final_state, f), err_msg=f)
    assert fast.final_state.t == slow.final_state.t
    assert fast.newton_iterations == slow.newton_iterations > 0


@pytest.mark.parametrize("stop", ["residual", "predicted"])
@pytest.mark.parametrize("guess", ["previous", "extrapolated"])
@pytest.mark.parametrize("scene", list(SCENES))
def test_compiled_newmark_is_bitwise_the_python_loop(scene, guess, stop):
    """With ``stop="predicted"`` the blocks whose rows were accepted unevaluated carry no potential
    energy: the drift then comes from ``System.potential_energies`` of the rows."""
    sc = SCENES[scene]()[0]
    assert make_integrator("newmark").blocked(System(sc)), "the Hertz elements step Newmark compiled"
    fast, slow = _runs(sc, guess=guess, stop=stop)
    _assert_same_states(fast, slow)
    # the block energy sums are ordered differently: round-off only
    assert abs(fast.energy_drift - slow.energy_drift) <= 1e-9 * slow.energy_drift + 1e-15


@pytest.mark.parametrize("n", [0, 1, 3, 4, 5, 17, 802])
def test_the_residual_pass_gives_the_python_iterate_and_the_norms_in_any_order_to_round_off(n):
    """The loop's residual pass (``fastmath`` reassoc for its two sums) against numpy, every tail
    length: the next iterate bit for bit (the Python step's expressions), the forces cleared, the two
    norms to round-off; a NaN or an inf in the forces or the iterate must reach the test (it then
    fails, and the step falls back)."""
    rng = np.random.default_rng(n)
    a, f, up = rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n)
    M, free, c = rng.random(n) + 0.5, (rng.random(n) > 0.2).astype(float), 2.5e-13

    def run(a, f):
        an, un, f = np.empty(n), np.empty(n), f.copy()
        squares, scaled = newmark_compiled._residual(a, f, M, free, up, c, an, un)
        return an, un, f, squares, scaled

    an, un, cleared, squares, scaled = run(a, f)
    R = M * a + f * free
    assert np.array_equal(an, a - R / M) and np.array_equal(un, up + c * (a - R / M))
    assert not cleared.any()
    assert squares == pytest.approx(np.sum(R * R), rel=1e-13, abs=0.0)
    assert scaled == pytest.approx(np.sum((M * a) ** 2), rel=1e-13, abs=0.0)
    assert newmark_compiled._squares(f) == pytest.approx(np.sum(f * f), rel=1e-13, abs=0.0)
    if n:
        for bad in (np.nan, np.inf):
            y = f.copy()
            y[n // 2] = bad
            assert not np.isfinite(run(a, y)[3])  # inf * 0 on a fixed dof is NaN too
            assert not np.isfinite(run(np.where(np.arange(n) == n // 2, bad, a), f)[4])
            assert not np.isfinite(newmark_compiled._squares(y))


def test_the_extrapolated_guess_saves_iterations_and_converges_to_the_same_states():
    """Both starts converge to |R| <= rtol |M a| + atol: the same trajectory to ~rtol."""
    sc = precompressed_chain()[0]
    runs = {g: simulate(sc, T_END, "newmark", DT_N, integrator_options={"guess": g})
            for g in ("previous", "extrapolated")}
    old, new = runs["previous"], runs["extrapolated"]
    assert new.newton_iterations < 0.9 * old.newton_iterations
    for f in ("u", "v"):
        ref = getattr(old.final_state, f)
        assert np.abs(getattr(new.final_state, f) - ref).max() <= 1e-8 * np.abs(ref).max(), f


@pytest.mark.parametrize("guess", ["previous", "extrapolated"])
@pytest.mark.parametrize("scene", ["chain", "hex"])
def test_the_predicted_stop_saves_the_evaluation_that_shows_convergence(scene, guess):
    """``stop="predicted"`` accepts the next iterate once ``theta |R_k| <= tol / 2``: about one force
    evaluation fewer a step, the accepted residuals (evaluated afresh here) still at the tolerance
    (at most a few times it, on few steps: an estimate), and the states those of the residual stop
    to the tolerance's order."""
    sc = SCENES[scene]()[0]
    runs, steps = {}, {}
    for stop in ("residual", "predicted"):
        integ = make_integrator("newmark", guess=guess, stop=stop, compiled=False)
        integ.newton_log = []  # (force evaluations, |R| / tol of the accepted iterate) per step
        runs[stop] = simulate(sc, T_END, "newmark", DT_N, integrator_instance=integ)
        steps[stop] = np.array(integ.newton_log)
    n = len(steps["residual"])
    assert n == runs["residual"].steps
    saved = (steps["residual"][:, 0].sum() - steps["predicted"][:, 0].sum()) / n
    assert saved >= 0.5, saved
    assert steps["residual"][:, 1].max() <= 1.0  # the residual stop: every accepted iterate evaluated
    above = steps["predicted"][:, 1] > 1.0
    assert above.mean() <= 0.1 and steps["predicted"][:, 1].max() <= 5.0, (above.mean(), steps["predicted"][:, 1].max())
    for f in ("u", "v"):
        ref = getattr(runs["residual"].final_state, f)
        assert np.abs(getattr(runs["predicted"].final_state, f) - ref).max() <= 1e-8 * np.abs(ref).max(), f


def test_rows_accepted_unevaluated_have_a_nan_energy_that_the_drift_computes():
    """The compiled loop leaves NaN in ``pe`` where it accepted a state unevaluated; the energy
    drift computes those rows' energies (``System.potential_energies``) and comes out the drift of
    the Python loop, which evaluates every state's energy itself."""
    from topopt_gran.solve.observers import Observer

    class NaNRows(Observer):
        def start(self, system, n_steps, dt):
            super().start(system, n_steps, dt)
            self.rows = self.unknown = 0

        def record(self, n, state):  # step 0
            self.rows += 1

        def record_block(self, blk):
            self.rows += len(blk)
            self.unknown += int(np.isnan(blk.pe).sum())

        def result(self):
            return {}

    sc = precompressed_chain()[0]
    seen = NaNRows()
    fast = simulate(sc, T_END, "newmark", DT_N, observers=[seen], integrator_options={"stop": "predicted"})
    slow = simulate(sc, T_END, "newmark", DT_N, integrator_options={"stop": "predicted", "compiled": False})
    assert seen.rows == fast.steps + 1 and 0.5 * seen.rows < seen.unknown < seen.rows
    assert abs(fast.energy_drift - slow.energy_drift) <= 1e-9 * slow.energy_drift


@pytest.mark.parametrize("bad", [np.nan, np.inf, -1.0, 0, 1e300, None, True, "Predicted", "", ("predicted",)])
def test_a_bad_newton_stop_is_refused_with_the_choices(bad):
    with pytest.raises(InputError, match=r"stop=.*use residual .* or predicted"):
        make_integrator("newmark", stop=bad)


def test_potential_energies_of_rows_are_the_per_state_sums():
    """``System.potential_energies`` (the fused compiled force's energy of each row) against the
    element energies summed state by state, on a compressed chain's states."""
    sc = precompressed_chain()[0]
    system = System(sc)
    run = simulate(sc, T_END, "newmark", DT_N, observers=[], system=system, energy_drift=False)
    rng = np.random.default_rng(0)
    U = run.final_state.u + rng.normal(0.0, 1e-8, (5, system.ndof)) * system.free
    pe = system.potential_energies(U)
    ref = np.array([float(sum(e.sum() for e in system.element_energies(u))) for u in U])
    assert ref.min() > 0
    np.testing.assert_allclose(pe, ref, rtol=1e-12, atol=0.0)


def _history_states(scene, history, compiled: bool, **options) -> dict:
    """``step -> (u, v, a)`` as the sweep gets them from ``history`` after a Newmark run with ``options``."""
    system = System(scene)
    integ = make_integrator("newmark", compiled=compiled, **options)
    n_steps = round(T_END / DT_N)
    history.bind(system, integ, DT_N, n_steps)
    simulate(scene, T_END, "newmark", DT_N, system=system, recorder=history, integrator_instance=integ,
             energy_drift=False)
    if compiled:
        return {blk.n0 + r: (blk.u[r].copy(), blk.v[r].copy(), blk.a[r].copy())
                for blk in history.backward_blocks() for r in range(len(blk))}
    return {n: (s.u, s.v, s.a) for n, s in history.backward()}


@pytest.mark.parametrize("stop", ["residual", "predicted"])
@pytest.mark.parametrize("compiled", [True, False])
def test_with_the_extrapolated_guess_checkpointed_segments_recompute_the_runs_states_bitwise(compiled, stop):
    """A checkpoint keeps the two accelerations before it (``Integrator.steps_back``), and the
    recomputation resumes the extrapolation with them: every recomputed state is the stored one."""
    from topopt_gran.adjoint.history import Checkpointed, StoreAll

    sc = precompressed_chain()[0]
    options = {"guess": "extrapolated", "stop": stop}
    stored = _history_states(sc, StoreAll(), compiled, **options)
    again = _history_states(sc, Checkpointed(every=7), compiled, **options)
    assert sorted(again) == sorted(stored) == list(range(round(T_END / DT_N) + 1))
    for n, state in stored.items():
        for f, x, y in zip("uva", state, again[n]):
            np.testing.assert_array_equal(x, y, err_msg=f"step {n}, {f}")


def test_with_the_extrapolated_guess_checkpointed_gradients_equal_store_all():
    """As test_adjoint.py::test_checkpointed_gradient_equals_store_all for the default guess."""
    sc, param, target = hex_scene()
    g = {}
    for h in ("store", "checkpoint"):
        rp = reduced(sc, param, target, "newmark", "pnorm", "energy", history=h)
        rp.spec.integrator_options = {"guess": "extrapolated"}
        g[h] = ReducedProblem(rp.problem).grad(rp.x0)
    assert np.abs(g["store"] - g["checkpoint"]).max() <= 1e-12 * np.abs(g["store"]).max()


def test_steps_the_diagonal_newton_gives_up_on_go_to_cholmod_with_the_same_states(monkeypatch):
    """At dt = 2e-5 s the diagonal iteration contracts too slowly on some steps: those are redone
    by the Python step (full Newton), the others stay compiled; the states are the Python loop's."""
    fallbacks = []
    real = NewmarkFamily.newton_step
    monkeypatch.setattr(NewmarkFamily, "newton_step", lambda self, *a: fallbacks.append(1) or real(self, *a))
    sc = precompressed_chain()[0]
    with pytest.warns(Warning, match="drifted"):
        fast = simulate(sc, 2e-3, "newmark", 2e-5)
    n_fallbacks = len(fallbacks)
    assert 0 < n_fallbacks < fast.steps / 2
    with pytest.warns(Warning, match="drifted"):
        slow = simulate(sc, 2e-3, "newmark", 2e-5, integrator_options={"compiled": False})
    assert len(fallbacks) - n_fallbacks == slow.steps  # the Python loop: every step
    _assert_same_states(fast, slow)


def test_a_step_that_does_not_converge_raises_the_python_steps_error():
    sc = precompressed_chain()[0]
    for compiled in (True, False):
        with pytest.raises(ConvergenceError, match=r"newmark: Newton did not converge at t = 2\.000000e-06 s .* "
                                                   r"after 1 iterations"):
            simulate(sc, T_END, "newmark", DT_N, integrator_options={"max_iter": 1, "compiled": compiled})


# --- the compiled sweep -----------------------------------------------------------------------
def _gradients(monkeypatch, scene, history):
    """The gradient of the compiled and of the Python sweep; their objectives must agree."""
    sc, param, target = SCENES[scene]()
    g, f = {}, {}
    for path in ("compiled", "python"):
        if path == "python":
            _python_loop(monkeypatch)
        rp = reduced(sc, param, target, "newmark", "pnorm", "energy", t_end=T_END, history=history)
        f[path], g[path] = rp.f(rp.x0), rp.grad(rp.x0)
    assert abs(f["compiled"] - f["python"]) <= 1e-12 * abs(f["python"])  # block response sums: round-off
    return g["compiled"], g["python"]


@pytest.mark.parametrize("history", ["store", "checkpoint"])
@pytest.mark.parametrize("scene", list(SCENES))
def test_compiled_sweep_gives_the_step_by_step_gradient(monkeypatch, scene, history):
    fast, slow = _gradients(monkeypatch, scene, history)
    assert np.abs(slow).max() > 0
    assert np.abs(fast - slow).max() <= GRADIENT_RTOL * np.abs(slow).max()


def test_rows_cg_cannot_solve_go_to_cholmod(monkeypatch):
    """With no CG iteration allowed every row's ``K2 lam = rhs`` is CHOLMOD's (on the restricted
    scene: the free block): the gradient is still the step-by-step sweep's."""
    monkeypatch.setattr(newmark_compiled, "PCG_MAX_ITER", 0)
    solved = []
    real = NewmarkFamily.cholesky_K2
    monkeypatch.setattr(NewmarkFamily, "cholesky_K2", lambda self, *a: solved.append((self, a)) or real(self, *a))
    fast, slow = _gradients(monkeypatch, "chain_x_only", "checkpoint")
    assert len(solved) == round(T_END / DT_N)  # every step but n = 0 (whose matrix is M)
    # not the run's factor, which a checkpointed segment recomputed on the prefetch thread may use
    assert all(a[-1] is not None and a[-1] is not integ._solver for integ, a in solved)
    assert np.abs(fast - slow).max() <= 1e-10 * np.abs(slow).max()  # CHOLMOD against CG: round-off


@pytest.mark.parametrize("guess, stop", [("previous", "residual"), ("extrapolated", "residual"),
                                         ("previous", "predicted"), ("extrapolated", "predicted")])
def test_compiled_newmark_gradient_matches_central_differences_on_restricted_dofs(guess, stop):
    rp = reduced(*chain_x_only(), "newmark", "pnorm", "energy")
    rp.spec.integrator_options = {"guess": guess, "stop": stop}
    rp = ReducedProblem(rp.problem)  # the options from the spec, for every run and gradient
    assert rp.integrator_options == {"guess": guess, "stop": stop}
    err, g = fd_check(rp, rp.x0)
    assert np.abs(g).max() > 0
    assert err <= 1e-6, err


def test_the_optimisation_specs_integrator_options_reach_every_run_and_the_fingerprint():
    """``OptimizationSpec.integrator_options``: the forward evaluation and the run with history step
    with them (the objective moves within the Newton tolerance, not bitwise), a bad one is refused
    when the reduced problem is built, and a resume across a change of them is told apart."""
    base = reduced(*chain_x_only(), "newmark", "pnorm", "energy")
    base.spec.integrator_options = {"guess": "extrapolated", "stop": "predicted"}
    fast = ReducedProblem(base.problem)
    base.spec.integrator_options = {}
    plain = ReducedProblem(base.problem)
    x = plain.x0
    for what in (lambda rp: rp.evaluate(x)["objective"], lambda rp: rp.f(x)):
        a, b = what(fast), what(plain)
        assert a != b and abs(a - b) <= 1e-8 * abs(b)
    assert fast.fingerprint != plain.fingerprint == base.fingerprint
    for bad in ({"stop": "never"}, {"guess": 3}, {"no_such_option": 1}):
        base.spec.integrator_options = bad
        with pytest.raises(InputError, match="stop=|guess=|bad option"):
            ReducedProblem(base.problem)


@pytest.mark.slow  # compiles the forward loop and the sweep twice, on disk and in memory (~50 s)
def test_the_cached_newmark_loops_are_bitwise_the_in_memory_ones(tmp_path, monkeypatch):
    """One source: the loops loaded from the cache directory and those compiled in memory
    (``TOPOPT_GRAN_CACHE_DIR=off``) give bitwise the same states and gradient."""
    sc, param, target = hex_scene()
    results = {}
    for where in (str(tmp_path), "off"):
        monkeypatch.setenv(CACHE_ENV, where)
        state = simulate(sc, T_END, "newmark", DT_N).final_state
        rp = reduced(sc, param, target, "newmark", "pnorm", "energy", t_end=T_END)
        results[where] = (state, rp.grad(rp.x0))
        origin = newmark_compiled.newmark_block_loop(System(sc).compiled).dispatcher.py_func.__code__.co_filename
        assert origin.startswith("<") == (where == "off"), origin
    (s_disk, g_disk), (s_mem, g_mem) = results.values()
    for f in ("u", "v", "a"):
        np.testing.assert_array_equal(getattr(s_disk, f), getattr(s_mem, f))
    np.testing.assert_array_equal(g_disk, g_mem)


# --- the faults -------------------------------------------------------------------------------
@pytest.mark.parametrize("newton", ["full", "modified"])
def test_cholmod_newton_runs_a_restricted_dof_scene(newton):
    """The tangent pattern drops the constrained dofs' rows and columns, diagonal included
    ("Factor is exactly singular" before): CHOLMOD now factorises the free block. Full and
    modified Newton converge to the diagonal one's states, and the constrained dofs stay put."""
    sc = chain_x_only()[0]
    assert not sc.free.all()
    ref = simulate(sc, T_END, "newmark", DT_N).final_state
    run = simulate(sc, T_END, "newmark", DT_N, integrator_options={"newton": newton})
    assert run.newton_iterations > 0
    fixed = ~sc.free.ravel()
    assert np.all(run.final_state.u[fixed] == 0.0) and np.all(run.final_state.v[fixed] == 0.0)
    for f in ("u", "v"):
        assert np.abs(getattr(run.final_state, f) - getattr(ref, f)).max() <= 1e-8 * np.abs(getattr(ref, f)).max()


def test_cholesky_solver_on_restricted_dofs_solves_k2():
    """``K2 x = b`` with ``K2 = M + c K`` on the free block and ``M`` on the constrained dofs,
    against a dense solve of the same matrix."""
    sc = chain_x_only()[0]
    system = System(sc)
    integ = make_integrator("newmark")
    u = np.random.default_rng(0).normal(0, 1e-7, system.ndof) * system.free
    b = np.random.default_rng(1).normal(0, 1.0, system.ndof)
    x = integ.cholesky_K2(system, u, DT_N, b)
    K = system.tangent(u).toarray()
    K2 = np.diag(system.M) + 0.25 * DT_N**2 * K
    np.testing.assert_allclose(K2 @ x, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())


def test_the_transposed_lu_solve_on_restricted_dofs_solves_k2_transposed():
    """The adjoint's solve for a tangent that is not symmetric (LU of ``K2^T``) on the free block:
    a non-symmetric perturbation of ``K2``'s data, against a dense solve of the same matrix."""
    sc = chain_x_only()[0]
    system = System(sc)
    solver = make_integrator("newmark").cholesky(system)
    u = np.random.default_rng(0).normal(0, 1e-7, system.ndof) * system.free
    data = system.tangent_data(u, 0.25 * DT_N**2, diag=system.M)
    data[: system.pattern.nnz] *= np.random.default_rng(2).uniform(0.9, 1.1, system.pattern.nnz)
    A = system.pattern.matrix(data).toarray()
    fixed = np.flatnonzero(~system.free)
    A[fixed, fixed] = system.M[fixed]  # K2 is M on the constrained dofs
    assert np.abs(A - A.T).max() > 0, "the test matrix is not symmetric"
    b = np.random.default_rng(1).normal(0, 1.0, system.ndof)
    x = solver.transposed_lu_solve(data, b)
    np.testing.assert_allclose(A.T @ x, b, rtol=1e-10, atol=1e-12 * np.abs(b).max())


@pytest.mark.parametrize("compiled", [True, False])
def test_a_precompressed_chain_at_rest_stays_in_its_static_state_under_newmark(compiled):
    """No striker: the Newton floor follows the largest element force (zero speed gave a zero floor,
    which round-off never met: ConvergenceError)."""
    prob = build_problem("chain_1d", {"n": 20, "F0": 10.0, "walls": True, "t_end": 2e-4})
    prob.scene.velocity0[:] = 0.0
    assert make_integrator("newmark", compiled=compiled).blocked(System(prob.scene)) == compiled
    run = simulate(prob.scene, prob.t_end, "newmark", integrator_options={"compiled": compiled})
    delta0 = prob.scene.elements["contacts"].data["delta0"].max()
    assert delta0 > 1e-7
    assert np.abs(run.final_state.u).max() <= 1e-12 * delta0
    assert np.abs(run.final_state.v).max() <= 1e-9


def test_a_scene_at_rest_with_no_load_takes_no_newton_iteration():
    sc = chain_scene()[0]
    sc.velocity0[:] = 0.0
    for compiled in (True, False):
        run = simulate(sc, T_END, "newmark", DT_N, integrator_options={"compiled": compiled})
        assert run.newton_iterations == 0
        assert not run.final_state.u.any() and not run.final_state.v.any()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0, 0, 1e300, None, 1, ["previous"], "quadratic", ""])
def test_a_bad_guess_is_refused_with_the_choices(bad):
    with pytest.raises(InputError, match=r"guess=.*: use previous .* or extrapolated"):
        make_integrator("newmark", guess=bad)
    with pytest.raises(InputError, match=r"guess="):
        simulate(chain_scene()[0], T_END, "newmark", DT_N, integrator_options={"guess": bad})


class _Columns:
    """A response-like observer that reads the columns of a few dofs (and counts the blocks of
    columns it gets): the loop then keeps only those (``Block.cols``)."""

    def __init__(self, dofs):
        from topopt_gran.solve.observers import Observer

        class Probe(Observer):
            def start(inner, system, n_steps, dt):
                super(Probe, inner).start(system, n_steps, dt)
                inner.rows, inner.column_blocks = [], 0

            def columns(inner):
                return np.asarray(dofs)

            def record(inner, n, state):
                inner.rows.append(np.concatenate([state.u[dofs], state.v[dofs], state.a[dofs]]))

            def record_block(inner, blk):
                at = blk.at(np.asarray(dofs))
                inner.column_blocks += blk.cols is not None
                for r in range(len(blk)):
                    inner.rows.append(np.concatenate([blk.u[r, at], blk.v[r, at], blk.a[r, at]]))

            def result(inner):
                return {"rows": np.array(inner.rows), "column blocks": inner.column_blocks}

        self.observer = Probe()


@pytest.mark.parametrize("guess, stop", [("previous", "residual"), ("extrapolated", "predicted")])
@pytest.mark.parametrize("scene", ["chain", "hex"])
def test_compiled_newmark_keeps_only_the_columns_a_response_reads_with_the_same_values(scene, guess, stop):
    sc = SCENES[scene]()
    sc = sc[0] if isinstance(sc, tuple) else sc
    dofs = [0, 3, 5]
    options = {"guess": guess, "stop": stop}
    runs = {}
    for compiled in (True, False):
        probe = _Columns(dofs).observer
        runs[compiled] = simulate(sc, T_END, "newmark", DT_N, observers=[probe], energy_drift=False,
                                  integrator_options={**options, "compiled": compiled})
    fast, slow = runs[True], runs[False]
    assert fast.outputs[0]["column blocks"] > 0, "the compiled run handed over blocks of columns"
    assert np.array_equal(fast.outputs[0]["rows"], slow.outputs[0]["rows"])
    _assert_same_states(fast, slow)


def test_a_block_of_columns_where_the_diagonal_newton_gives_up_is_stepped_again_by_rows(monkeypatch):
    """A column block cannot hand CHOLMOD the whole state before the row it gives up on: the block
    is stepped again by rows and its columns copied, the same values as the Python loop's."""
    again = []
    real = newmark_compiled._columns_of
    monkeypatch.setattr(newmark_compiled, "_columns_of", lambda done, blk: again.append(1) or real(done, blk))
    sc = precompressed_chain()[0]
    runs = {}
    for compiled in (True, False):
        probe = _Columns([0, 1, 4]).observer
        runs[compiled] = simulate(sc, 2e-3, "newmark", 2e-5, observers=[probe], energy_drift=False,
                                  integrator_options={"compiled": compiled})
    assert len(again) > 0
    assert np.array_equal(runs[True].outputs[0]["rows"], runs[False].outputs[0]["rows"])
    _assert_same_states(runs[True], runs[False])


@pytest.mark.parametrize("guess, stop", [("previous", "residual"), ("extrapolated", "predicted")])
@pytest.mark.parametrize("scene", ["chain", "hex", "chain_3d"])
def test_a_newmark_run_nobody_reads_stores_no_row_and_gets_the_python_loops_states(monkeypatch, scene, guess, stop):
    """``Integrator.advance`` for the implicit members (``newmark_advance_bare``): blocks of no
    column, so no row is stored; the states and the Newton iterations are the Python loop's, over
    several blocks (the extrapolated guess carried across them)."""
    sc = SCENES[scene]()
    sc = sc[0] if isinstance(sc, tuple) else sc
    calls = []
    real = newmark_compiled.newmark_advance_bare
    monkeypatch.setattr(newmark_compiled, "newmark_advance_bare", lambda *a: calls.append(a[-1]) or real(*a))
    from topopt_gran.solve import simulate as simulate_module

    monkeypatch.setattr(newmark_compiled, "block_rows", lambda ndof: 16)  # several blocks a call
    monkeypatch.setattr(simulate_module, "BARE_STEPS", 40)  # and several calls a run
    options = {"guess": guess, "stop": stop}
    fast = simulate(sc, T_END, "newmark", DT_N, energy_drift=False, integrator_options=options)
    assert sum(calls) == fast.steps and len(calls) > 1, "the run took the bare path"
    slow = simulate(sc, T_END, "newmark", DT_N, energy_drift=False, integrator_options={**options, "compiled": False})
    _assert_same_states(fast, slow)


def test_a_bare_newmark_run_where_the_diagonal_newton_gives_up_gets_the_python_loops_states():
    sc = precompressed_chain()[0]
    fast = simulate(sc, 2e-3, "newmark", 2e-5, energy_drift=False)
    slow = simulate(sc, 2e-3, "newmark", 2e-5, energy_drift=False, integrator_options={"compiled": False})
    _assert_same_states(fast, slow)
