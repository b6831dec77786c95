"""The compiled explicit loops (forward blocks and the block adjoint) against the Python loops.

The compiled forward step does the arithmetic of ``NewmarkFamily.step``
operation for operation, so its states must be bitwise those of the Python
loop; the block adjoint (and the block response sums) reorder only sums, so
they must agree to round-off. The gradients themselves are checked against
finite differences in test_adjoint.py, which runs Verlet through these loops.
"""
import numpy as np
import pytest

from topopt_gran.model import lattice
from topopt_gran.solve.assembly import System
from topopt_gran.adjoint.history import Checkpointed, StoreAll
from topopt_gran.solve.integrators import make_integrator
from topopt_gran.solve.integrators.newmark import NewmarkFamily
from topopt_gran.solve.integrators.rk4 import RK4
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, ReactionForce, Target
from topopt_gran.responses.quantities import Quantity
from topopt_gran.solve.simulate import simulate

from test_adjoint import DT, chain_scene, fd_check, hex_scene, precompress, reduced

T_END = 3e-4


def _python_loop(monkeypatch):
    """Make every explicit run (including inside ReducedProblem) use the Python step loop."""
    monkeypatch.setattr(NewmarkFamily, "blocked", lambda self, system: False)
    monkeypatch.setattr(RK4, "blocked", lambda self, system: False)


def chain_x_only():
    """The chain with motion along x only (constrained dofs in the compiled loop)."""
    sc, param, target = chain_scene()
    return precompress(sc.restrict_dofs("x")), param, target


def _run(scene, integrator="verlet", **kw):
    return simulate(scene, T_END, integrator, DT[integrator], **kw)


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("scene_fn", [chain_scene, chain_x_only, hex_scene])
def test_compiled_forward_is_bitwise_the_python_loop(scene_fn, integrator):
    sc = scene_fn()[0]
    assert System(sc).compiled is not None, "the Hertz elements provide compiled kernels"
    fast = _run(sc, integrator)
    slow = _run(sc, integrator, integrator_options={"compiled": False})
    for f in ("u", "v", "a"):
        assert np.array_equal(getattr(fast.final_state, f), getattr(slow.final_state, f)), f
    assert fast.final_state.t == slow.final_state.t
    # the block energy sums are ordered differently: round-off only
    assert abs(fast.energy_drift - slow.energy_drift) <= 1e-9 * slow.energy_drift + 1e-15


def test_constrained_dofs_stay_fixed_in_the_compiled_loop():
    sc = chain_x_only()[0]
    assert not sc.free.all(), "the chain moves along x only"
    u = _run(sc).final_state.u
    assert np.all(u[~sc.free.ravel()] == 0.0)
    assert np.abs(u[sc.free.ravel()]).max() > 0


def test_observers_without_block_method_see_every_step():
    sc = hex_scene()[0]
    seen = []
    run = _run(sc, step_hook=lambda n, s: seen.append((n, s.t)))
    assert [n for n, _ in seen] == list(range(run.steps + 1))
    assert np.allclose([t for _, t in seen], DT["verlet"] * np.arange(run.steps + 1), rtol=1e-12, atol=0)


@pytest.mark.parametrize("kind,mode,time", [("energy", "pnorm", "sum"), ("energy", "average", "integral"),
                                            ("force", "pnorm", "integral"), ("force", "average", "sum")])
def test_block_response_equals_the_step_response(kind, mode, time):
    sc, _, target = hex_scene()
    far = np.flatnonzero(sc.X[:, 0] >= sc.X[:, 0].max() - 1e-3)
    S = 8.0 if mode == "pnorm" else 1.0

    def response():
        q = ParticleEnergy(far) if kind == "energy" else ReactionForce(*target)
        return NestedPNorm([Target(q)], S=S, T=S, mode=mode, time=time)

    fast, slow = response(), response()
    _run(sc, observers=[fast], energy_drift=False)
    _run(sc, observers=[slow], energy_drift=False, integrator_options={"compiled": False})
    assert slow.value() > 0
    assert abs(fast.value() - slow.value()) <= 1e-12 * slow.value()


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
@pytest.mark.parametrize("history", ["store", "checkpoint"])
@pytest.mark.parametrize("kind,mode", [("energy", "pnorm"), ("force", "average")])
def test_block_adjoint_equals_the_step_adjoint(monkeypatch, history, kind, mode, integrator):
    sc, param, target = chain_x_only()
    rp = reduced(sc, param, target, integrator, mode, kind, history=history)
    g_fast = rp.grad(rp.x0)
    _python_loop(monkeypatch)
    rp = reduced(sc, param, target, integrator, mode, kind, history=history)
    g_slow = rp.grad(rp.x0)
    assert np.abs(g_slow).max() > 0
    assert np.abs(g_fast - g_slow).max() <= 1e-12 * np.abs(g_slow).max()


class _PlainEnergy(ParticleEnergy):
    """A quantity with only the per-step contract (the base's row-by-row block methods)."""

    values_block = Quantity.values_block
    vjp_block = Quantity.vjp_block


def test_quantity_without_block_methods_gives_the_same_gradient():
    from topopt_gran.model.problem import Problem
    from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem

    sc, param, _ = hex_scene()
    far = np.flatnonzero(sc.X[:, 0] >= sc.X[:, 0].max() - 1e-3)
    g = {}
    for name, cls in (("block", ParticleEnergy), ("plain", _PlainEnergy)):
        spec = OptimizationSpec(param, lambda cls=cls: NestedPNorm([Target(cls(far))], time="integral"),
                                x0=np.full(param.n_var, 0.6), integrator="verlet", dt=DT["verlet"])
        rp = ReducedProblem(Problem("t", sc, T_END, optimization=spec))
        g[name] = rp.grad(rp.x0)
    assert _PlainEnergy.vjp_block is Quantity.vjp_block is not ParticleEnergy.vjp_block
    assert np.abs(g["block"] - g["plain"]).max() <= 1e-12 * np.abs(g["plain"]).max()


def test_pooled_history_buffers_do_not_leak_between_designs():
    """Store-all buffers are reused from one evaluation to the next: results must not depend on it."""
    sc, param, target = hex_scene()
    rp = reduced(sc, param, target, "verlet", "pnorm", "energy", t_end=T_END)
    x1, x2 = rp.x0, np.clip(rp.x0[::-1].copy(), 0.1, 1.0)
    rp.grad(x1)
    assert rp.history_pool, "the first gradient left its buffers for the next"
    g_pooled = rp.grad(x2)
    fresh = reduced(sc, param, target, "verlet", "pnorm", "energy", t_end=T_END)
    assert np.array_equal(g_pooled, fresh.grad(x2))


def test_checkpointed_blocks_recompute_the_stored_states():
    sc = hex_scene()[0]
    system = System(sc)
    integ = make_integrator("verlet")
    n = int(round(T_END / DT["verlet"]))
    store, ckpt = StoreAll(), Checkpointed(every=7)
    for h in (store, ckpt):
        h.bind(system, integ, DT["verlet"], n)
    simulate(sc, T_END, "verlet", DT["verlet"], system=system, integrator_instance=integ, recorder=store)
    simulate(sc, T_END, "verlet", DT["verlet"], system=system, integrator_instance=integ, recorder=ckpt)
    ref = {blk.n0 + r: blk.u[r].copy() for blk in store.backward_blocks() for r in range(len(blk))}
    got = {}
    for blk in ckpt.backward_blocks():
        assert len(blk) <= 7
        got.update({blk.n0 + r: blk.u[r].copy() for r in range(len(blk))})
    assert sorted(got) == list(range(n + 1))
    assert all(np.array_equal(got[k], ref[k]) for k in ref)


def exact_hex():
    from topopt_gran.design import MaterialLaw, parametrise

    sc = lattice.hex_packing(3, v0=0.01, geometry="exact").scene
    param = parametrise(sc, MaterialLaw("steel", "ptfe"), mirror_y=0.0, ranges={"phi": (0, 1)})
    return sc, param, ("walls", sc.elements["walls"].tags["right"])


def test_exact_geometry_steps_compiled_and_sweeps_back_in_python(monkeypatch):
    """The exact-geometry contact has a compiled force but no compiled adjoint kernel."""
    sc, param, target = exact_hex()
    cs = System(sc).compiled
    assert cs is not None and cs.adjoint is None
    fast = _run(sc).final_state
    slow = _run(sc, integrator_options={"compiled": False}).final_state
    assert np.array_equal(fast.u, slow.u) and np.array_equal(fast.v, slow.v)
    g = {}
    for name in ("compiled forward", "python"):
        if name == "python":
            _python_loop(monkeypatch)
        rp = reduced(sc, param, target, "verlet", "pnorm", "energy", t_end=T_END, history="checkpoint")
        g[name] = rp.grad(rp.x0)
    assert np.abs(g["python"]).max() > 0
    # the compiled forward records its blocks through responses.kernels, whose sums run in another
    # order than the step-by-step ones: the same gradient to round-off (tests/test_speed_observers.py)
    assert np.abs(g["compiled forward"] - g["python"]).max() <= 1e-12 * np.abs(g["python"]).max()


def _sweep(history_kind, pipeline, response_hook=None):
    """Forward run with a history, then the compiled sweep (pipelined or not)."""
    from topopt_gran.solve.integrators.explicit_adjoint import explicit_newmark_adjoint
    from topopt_gran.adjoint.history import make_history

    sc = hex_scene()[0]
    far = np.flatnonzero(sc.X[:, 0] >= sc.X[:, 0].max() - 1e-3)
    system, integ = System(sc), make_integrator("verlet")
    resp = NestedPNorm([Target(ParticleEnergy(far))], time="integral")
    hist = make_history(history_kind, every=50)
    hist.bind(system, integ, DT["verlet"], int(round(T_END / DT["verlet"])))
    simulate(sc, T_END, "verlet", DT["verlet"], observers=[resp], system=system, recorder=hist,
             integrator_instance=integ, energy_drift=False)
    resp.prepare_adjoint()
    if response_hook is not None:
        response_hook(resp)
    sens = explicit_newmark_adjoint(system, integ, hist, resp, DT["verlet"], pipeline=pipeline)
    return np.concatenate([sens.g_mass, *[g.ravel() for g in sens.g_params]])


@pytest.mark.parametrize("partials_with_recomputation", [1.0, 0.5, 0.0])
@pytest.mark.parametrize("history", ["store", "checkpoint"])
def test_pipelined_sweep_is_bitwise_the_sequential_one(monkeypatch, history, partials_with_recomputation):
    """Wherever the worker thread computes the partials (beside a recomputation or not), the
    gradient is the sequential sweep's, bit for bit."""
    from topopt_gran.solve.integrators import explicit_adjoint

    monkeypatch.setattr(explicit_adjoint, "PARTIALS_WITH_RECOMPUTATION", partials_with_recomputation)
    a, b = _sweep(history, True), _sweep(history, False)
    assert np.abs(a).max() > 0
    assert np.array_equal(a, b)


def test_an_error_in_the_prefetch_thread_reaches_the_caller():
    import threading

    def poison(resp):
        calls = {"n": 0}
        real = resp.block_partials

        def block_partials(blk):
            calls["n"] += 1
            if calls["n"] == 3:
                raise RuntimeError("partials failed")
            return real(blk)

        resp.block_partials = block_partials

    with pytest.raises(RuntimeError, match="partials failed"):
        _sweep("checkpoint", True, poison)
    assert not any(t.name == "adjoint-prefetch" for t in threading.enumerate())


def test_a_sweep_abandoned_midway_stops_its_prefetch_thread():
    import threading

    from topopt_gran.solve.integrators.explicit_adjoint import _blocks_ahead
    from topopt_gran.adjoint.history import make_history

    sc = hex_scene()[0]
    system, integ = System(sc), make_integrator("verlet")
    resp = NestedPNorm([Target(ParticleEnergy([0, 1]))], time="integral")
    hist = make_history("checkpoint", every=20)
    hist.bind(system, integ, DT["verlet"], int(round(T_END / DT["verlet"])))
    simulate(sc, T_END, "verlet", DT["verlet"], observers=[resp], system=system, recorder=hist,
             integrator_instance=integ, energy_drift=False)
    resp.prepare_adjoint()
    sweep = _blocks_ahead(hist, resp, pipeline=True)
    for k, _ in zip(range(2), sweep):
        pass
    sweep.close()  # e.g. the caller raised (KeyboardInterrupt) in the middle of the sweep
    assert not any(t.name == "adjoint-prefetch" for t in threading.enumerate())


def test_auto_history_stores_small_runs_and_checkpoints_large_ones():
    from topopt_gran.errors import InputError
    from topopt_gran.adjoint.history import STORE_LIMIT_BYTES, resolve_history
    from topopt_gran.reduced.functional import ReducedProblem

    fits = STORE_LIMIT_BYTES // (3 * 8 * 1000) - 1  # steps of a 1000-dof scene that fit
    assert resolve_history("auto", 1000, fits) == "store"
    assert resolve_history("auto", 1000, fits + 2) == "checkpoint"
    assert resolve_history("store", 1000, 10**9) == "store"
    sc, param, target = hex_scene()
    rp = reduced(sc, param, target, "verlet", "pnorm", "energy", t_end=T_END, history="auto")
    rp.grad(rp.x0)
    assert rp._pending.history_kind == "store"  # a few MB
    with pytest.raises(InputError, match="history='stor': use 'store', 'checkpoint' or 'auto'"):
        ReducedProblem(rp.problem, history="stor")


def test_kernels_that_break_the_contract_are_named_in_the_error(monkeypatch):
    from numba import njit

    from topopt_gran.solve.compiled import ElementKernelError
    from topopt_gran.model.element import CompiledKernels
    from topopt_gran.elements.hertz_wall import HertzWall

    @njit
    def wrong_arity(U, out):  # the contract is force(U, *data, out)
        return 0.0

    monkeypatch.setattr(HertzWall, "compiled", lambda self, group, params, X: CompiledKernels(
        wrong_arity, None, (group.nodes,)))
    sc = hex_scene()[0]
    with pytest.raises(ElementKernelError, match=r"wrong_arity.* do not fit the compiled-loop contract.*"
                                                 r"numba says: .*return None") as exc:
        _run(sc)
    assert "hertz_sphere._touch_add_force_2d" in str(exc.value)  # every kernel of the scene is named (no overlaps)


def _in_3d(scene):
    """The same scene embedded in 3-D (z = 0 everywhere; a small z velocity so z moves)."""
    from dataclasses import replace

    from topopt_gran.model.element import ElementGroup

    def pad(a, fill=0.0):
        return np.hstack([a, np.full((len(a), 1), fill, dtype=a.dtype)])

    elements = {}
    for name, g in scene.elements.items():
        data = {k: (pad(v) if v.ndim == 2 else v.copy()) for k, v in g.data.items()}
        elements[name] = ElementGroup(g.kind, g.nodes.copy(), data, dict(g.tags))
    v0 = pad(scene.velocity0)
    v0[scene.velocity0[:, 0] != 0, 2] = 1e-3 * scene.velocity0[scene.velocity0[:, 0] != 0, 0]
    return replace(scene, X=pad(scene.X), elements=elements, velocity0=v0, free=pad(scene.free, True))


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_three_dimensional_scene_runs_the_general_kernels(monkeypatch, integrator):
    """d = 3 takes the general (not d = 2 unrolled) kernels: the same checks as above."""
    sc2, _, target = chain_scene()
    sc = _in_3d(precompress(sc2))
    assert sc.dim == 3 and System(sc).compiled is not None
    fast = _run(sc, integrator).final_state
    slow = _run(sc, integrator, integrator_options={"compiled": False}).final_state
    assert np.array_equal(fast.u, slow.u) and np.abs(fast.u.reshape(-1, 3)[:, 2]).max() > 0
    from topopt_gran.design import TwoPhase, parametrise

    param = parametrise(sc, TwoPhase("steel", p=3, q=1))
    rp = reduced(sc, param, target, integrator, "pnorm", "energy")
    g_fast = rp.grad(rp.x0)
    _python_loop(monkeypatch)
    g_slow = reduced(sc, param, target, integrator, "pnorm", "energy").grad(rp.x0)
    assert np.abs(g_slow).max() > 0
    assert np.abs(g_fast - g_slow).max() <= 1e-12 * np.abs(g_slow).max()
    err, _ = fd_check(rp, rp.x0, filter_kinks=False)  # contacts stay closed: smooth
    assert err <= 1e-6, err


@pytest.mark.parametrize("scene_fn", [hex_scene, chain_x_only, exact_hex])
def test_global_quantities_take_the_fused_kernels_once_built_with_the_groups_bits(monkeypatch, scene_fn):
    """Once a run has built the fused kernels, ``System.internal_force`` and ``adjoint_products`` make
    one compiled call for the groups' several (what a new process then loads: one function, not
    each group's kernels): the same arithmetic in the same order, so the same values (an open wall
    contact's parameter term may be a zero of the other sign, which ``array_equal`` counts equal); the potential
    energy is the force pass's, equal to the element energies' sum to round-off. A system nobody
    built keeps the group loop and is not built by it."""
    from topopt_gran.solve.compiled import CompiledSystem

    calls = []
    for name in ("add_force", "add_adjoint"):
        real = getattr(CompiledSystem, name)
        monkeypatch.setattr(CompiledSystem, name,
                            lambda self, *args, name=name, real=real: calls.append(name) or real(self, *args))
    sc = scene_fn()[0]
    by_groups, fused = System(sc), System(sc)
    rng = np.random.default_rng(5)
    u = rng.standard_normal(by_groups.ndof) * 1e-7
    lam = rng.standard_normal(by_groups.ndof)
    f_groups, (Klam_groups, g_groups) = by_groups.internal_force(u), by_groups.adjoint_products(u, lam)
    e_groups = float(sum(e.sum() for e in by_groups.element_energies(u)))
    assert by_groups._compiled is False and not calls  # not built by those calls
    assert fused.compiled is not None
    assert np.array_equal(fused.internal_force(u), f_groups) and np.abs(f_groups).max() > 0
    Klam, g = fused.adjoint_products(u, lam)
    assert np.array_equal(Klam, Klam_groups)
    assert all(np.array_equal(a, b) for a, b in zip(g, g_groups))
    assert fused.potential_energy(u.copy()) == pytest.approx(e_groups, rel=1e-13) and e_groups > 0
    # the fused calls were made: force, potential energy, and the adjoint where every group has one
    fused_adjoint = fused.compiled.adjoint is not None  # the exact geometry has none: the group loop
    assert calls == (["add_force", "add_adjoint", "add_force"] if fused_adjoint else ["add_force", "add_force"])


@pytest.mark.parametrize("share", [0.0, 0.25, 0.5, 1.0])
def test_the_worker_takes_its_share_of_the_blocks_partials_spread_evenly(share):
    from topopt_gran.solve.integrators.explicit_adjoint import _worker_takes

    takes = [_worker_takes(k, share) for k in range(1000)]
    assert sum(takes) == round(1000 * share)
    runs = "".join("1" if t else "0" for t in takes)
    assert ("11" not in runs) if share <= 0.5 else ("00" not in runs)  # never two in a row on one side
