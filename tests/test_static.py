"""The static solve and the precompressed chain (issue 20, first part; docs/precompression.md).

The equilibrium of a chain pushed by F0 against a wall against the closed-form overlap of every
contact, delta0 = (F0 / A)^(2/3) (bead-bead and bead-wall contacts each with their own A), and
of a chain squeezed between two walls by a wall moved into it; the solve's residual and the
tangent it factorises against central differences of the residual; the transient from the static
state (at rest it stays there; a small pulse travels at the linear-regime sound speed
c0 = 2R sqrt(k/m), k = 3/2 A^(2/3) F0^(1/3); the adjoint with the dead load in it); the errors of
bad loads; ``chain_1d --set F0`` checked like every parameter, and bitwise unchanged at F0 = 0.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.errors import ConvergenceError, InputError
from topopt_gran.model import lattice
from topopt_gran.model.loads import Force, WallMove
from topopt_gran.model.problem import Problem, build_problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.assembly import System
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.solve.simulate import simulate
from topopt_gran.solve.static import solve_static

F0 = 10.0  # N


def walled_chain(n: int, striker: bool = True, walls=("right",)):
    """``n`` steel beads along x, a striker touching bead 0 and walls named ``walls``."""
    lay = lattice.chain_layout(n)
    if striker:
        lattice.place_striker(lay, [0])
    box = lattice.bounding_walls_square(lay, range(n))
    return lattice.build_scene(lay, {w: box[w] for w in walls})


def closed_form_overlaps(state, force: float):
    """``(delta0 of the rebased scene, (force / A)^(2/3))`` for every loaded contact (the striker's
    excluded), per group."""
    system = System(state.loaded)
    out = {}
    for name in ("contacts", "walls"):
        g = state.scene.elements[name]
        keep = ~np.isin(g.nodes, state.held).any(axis=1)
        A = system.group(name).params[keep, 0]
        out[name] = (g.data["delta0"][keep], (force / A) ** (2.0 / 3.0))
    return out


# ------------------------------------------------------------------ the equilibrium against closed forms
def test_chain_under_F0_has_the_closed_form_overlap_in_every_contact():
    state = solve_static(walled_chain(30), [Force(0, (F0, 0.0))], dofs="x")
    for name, (delta0, closed) in closed_form_overlaps(state, F0).items():
        assert len(delta0) == (29 if name == "contacts" else 1)
        np.testing.assert_allclose(delta0, closed, rtol=1e-10, atol=0.0, err_msg=name)
    A = System(state.loaded).group("contacts").params[:, 0]
    assert not np.allclose(A[0], System(state.loaded).group("walls").params[0, 0])  # the wall's own A
    striker_contact = np.isin(state.scene.elements["contacts"].nodes, state.held).any(axis=1)
    assert np.all(state.scene.elements["contacts"].data["delta0"][striker_contact] == 0.0)  # carried, touching


def test_wall_moved_into_a_chain_between_walls_compresses_every_contact_equally():
    s = 2e-6  # m: the right wall moved 2 um into a chain of 10 beads between two walls
    state = solve_static(walled_chain(10, striker=False, walls=("left", "right")), [WallMove("right", s)], dofs="x")
    forces = np.concatenate(System(state.scene).contact_forces(np.zeros(state.u.size)))
    np.testing.assert_allclose(forces, forces[0], rtol=1e-10)
    total = sum(g.data["delta0"].sum() for g in state.scene.elements.values())
    assert total == pytest.approx(s, rel=1e-10)  # the overlaps take up the wall's travel
    assert state.u[0, 0] + state.u[-1, 0] == pytest.approx(-s, rel=1e-10)  # symmetric about the middle


def test_a_striker_between_two_targets_is_placed_touching_the_squeezed_packing():
    """A square packing squeezed by its right and top walls: the centred striker's two targets
    move apart in y; carried to their mean it would overlap them, slid back it just touches."""
    scene = lattice.square_packing(6, 6).scene
    state = solve_static(scene, [WallMove("right", 1e-6), WallMove("top", 1e-6)])
    g = state.scene.elements["contacts"]
    mine = (g.nodes == scene.striker).any(axis=1)
    assert mine.sum() == 2 and np.abs(g.data["delta0"][mine]).max() <= 1e-12 * g.data["delta0"].max()
    assert g.data["delta0"][~mine].min() > 0.0  # the packing itself is compressed everywhere


def test_residual_is_zero_and_newton_tangent_is_the_residual_derivative():
    state = solve_static(walled_chain(12), [Force(0, (F0, 0.0))], dofs="x", load_steps=3)
    system, idx = state.system, state.free_dofs
    r0 = np.linalg.norm(system.internal_force(np.zeros(system.ndof))[idx])
    assert np.linalg.norm(system.internal_force(state.u.ravel())[idx]) <= 1e-12 * r0
    assert state.residual <= 1e-12 and len(state.iterations) == 3
    K = state.tangent().toarray()
    u = state.u.ravel()
    h = 1e-4 * np.abs(u).max()

    def residual(x):
        w = u.copy()
        w[idx] = x
        return system.internal_force(w)[idx]

    fd = np.stack([central_difference(residual, u[idx].copy(), a, h) for a in range(len(idx))], axis=1)
    np.testing.assert_allclose(K, fd, rtol=1e-6, atol=1e-7 * np.abs(K).max())


# ------------------------------------------------------------------ the transient from the static state
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_precompressed_chain_at_rest_stays_in_its_static_state(integrator):
    prob = build_problem("chain_1d", {"n": 20, "F0": F0, "walls": True, "t_end": 2e-4})
    prob.scene.velocity0[:] = 0.0  # no striker speed: nothing may move
    run = simulate(prob.scene, prob.t_end, integrator=integrator)
    delta0 = prob.scene.elements["contacts"].data["delta0"].max()
    assert delta0 > 1e-7
    assert np.abs(run.final_state.u).max() <= 1e-12 * delta0
    assert np.abs(run.final_state.v).max() <= 1e-9


def leading_edge_time(t: np.ndarray, v: np.ndarray, level: float) -> float:
    """When ``v`` first reaches ``level`` of its first peak (linear interpolation)."""
    above = np.flatnonzero(v > 0.3 * v.max())[0]
    peak = above + int(np.argmax(np.diff(v[above:]) < 0))  # the first maximum past 30 % of the largest
    target = level * v[peak]
    j = int(np.flatnonzero(v[: peak + 1] < target)[-1])
    return float(t[j] + (target - v[j]) / (v[j + 1] - v[j]) * (t[j + 1] - t[j]))


#: The Airy head of a pulse in a monatomic chain: at the long-wavelength front ``t = x / c0`` the
#: velocity is ``Ai(0)`` and its first peak ``max Ai(-z) = 0.5357`` in the same scale, so the
#: leading edge passes ``Ai(0) / 0.5357`` of the first peak at the front (the peak itself lags it by
#: ~1.02 n^(1/3) / omega_max at bead n, ~1 % of the travel time here).
AIRY_FRONT = 0.35503 / 0.53566


def sound_speed(n: int = 200, F0: float = F0, v0: float = 1e-3, beads=(50, 150)):
    """``(measured, c0)``: the speed of a small pulse between ``beads`` of an ``n``-bead chain
    precompressed by ``F0``, and the closed-form long-wavelength speed."""
    prob = build_problem("chain_1d", {"n": n, "F0": F0, "walls": True, "v0": v0})
    system = System(prob.scene)
    A, m, R = system.group("contacts").params[2, 0], system.mass[0], system.props.R[0]
    k = 1.5 * A ** (2.0 / 3.0) * F0 ** (1.0 / 3.0)
    c0 = 2.0 * R * np.sqrt(k / m)
    t_end = (beads[1] + 20) * 2.0 * R / c0  # the pulse past the second bead, its reflection far away
    probe = ProbeSignals(np.array(beads), "v")
    run = simulate(prob.scene, t_end, integrator="verlet", dt=5e-7, observers=[probe])
    t, v = run.outputs[0]["t"], run.outputs[0]["v"][:, :, 0]
    assert np.sqrt(k * m) * v.max() < 0.05 * F0  # a small pulse: its force (impedance x speed) << F0
    times = [leading_edge_time(t, v[:, b], AIRY_FRONT) for b in range(2)]
    return (beads[1] - beads[0]) * 2.0 * R / (times[1] - times[0]), c0


def test_small_pulse_in_a_precompressed_chain_travels_at_the_linear_sound_speed():
    measured, c0 = sound_speed()
    print(f"sound speed: measured {measured:.3f} m/s, c0 = {c0:.3f} m/s, relative error {measured / c0 - 1:+.2e}")
    assert measured == pytest.approx(c0, rel=1e-2)


@pytest.mark.parametrize("integrator", ["verlet", "newmark"])
def test_adjoint_of_a_precompressed_transient_with_its_dead_load_matches_central_differences(integrator):
    """The dead load's kernels in the backward sweep (compiled for Verlet, step by step for Newmark):
    the gradient of a precompressed chain's far-bead energy with respect to a two-phase design, each
    design solved again and the static adjoint included (tests/test_static_adjoint.py has more)."""
    scene = walled_chain(6)
    scene.velocity0[scene.striker, 0] = 0.01
    scene = solve_static(scene, [Force(0, (F0, 0.0))], dofs="x").scene
    param = parametrise(scene, TwoPhase("steel", p=3, q=1))
    spec = OptimizationSpec(param, lambda: NestedPNorm([Target(ParticleEnergy(np.array([5])), 1.0)], S=8, T=8,
                                                       time="integral"),
                            integrator=integrator, dt={"verlet": 1e-7, "newmark": 2e-6}[integrator], history="store")
    rp = ReducedProblem(Problem("precompressed", scene, 1.5e-4, optimization=spec))
    x = np.random.default_rng(3).uniform(0.4, 0.9, param.n_var)
    fd = np.array([central_difference(rp.f, x, i, 1e-6) for i in range(param.n_var)])
    np.testing.assert_allclose(rp.grad(x), fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


# ------------------------------------------------------------------ bad loads
def test_a_bead_free_along_y_is_named():
    with pytest.raises(InputError, match=r"free rigid-body mode: bead \d+ .*can move along -?y.*add a wall"):
        solve_static(walled_chain(5), [Force(0, (F0, 0.0))])  # every dof free: nothing holds y


def test_a_chain_without_a_wall_is_free_along_x():
    with pytest.raises(InputError, match=r"bead \d+ \(and 4 more particles.*along -?x.*no equilibrium"):
        solve_static(walled_chain(5, walls=()), [Force(0, (F0, 0.0))], dofs="x")


def test_a_load_pulling_a_bead_off_its_contact_is_tension():
    with pytest.raises(InputError, match=r"pulls bead 0 along -x.*particles \[0, 1\].* would have to carry tension"):
        solve_static(walled_chain(5), [Force(0, (-F0, 0.0))], dofs="x")


def test_a_load_past_the_elastic_hertz_regime_cannot_be_held():
    with pytest.raises(InputError, match=r"cannot be held within the elastic Hertz model.*reduce the load"):
        build_problem("chain_1d", {"F0": 1e4, "walls": True})


def test_no_equilibrium_within_the_iterations_is_a_convergence_error():
    with pytest.raises(ConvergenceError, match=r"load step 1/1: Newton did not reach .*no equilibrium found"):
        solve_static(walled_chain(30), [Force(0, (F0, 0.0))], dofs="x", load_steps=1, max_iter=1)


BAD_STATIC_INPUTS = {  # argument of solve_static -> (value, a word the message must name)
    "Force vector nan": ({"loads": [Force(0, (float("nan"), 0.0))]}, "Force vector"),
    "Force vector inf": ({"loads": [Force(0, (float("inf"), 0.0))]}, "Force vector"),
    "Force vector text": ({"loads": [Force(0, "big")]}, "Force vector"),
    "Force vector shape": ({"loads": [Force(0, (F0,))]}, "Force vector"),
    "Force on negative": ({"loads": [Force(-1, (F0, 0.0))]}, "Force on"),
    "Force on huge": ({"loads": [Force(10**9, (F0, 0.0))]}, "Force on"),
    "Force on float": ({"loads": [Force(0.5, (F0, 0.0))]}, "Force on"),
    "Force on empty": ({"loads": [Force([], (F0, 0.0))]}, "Force on"),
    "Force on bool": ({"loads": [Force(True, (F0, 0.0))]}, "Force on"),
    "Force on unknown group": ({"loads": [Force("nope", (F0, 0.0))]}, "no particle group 'nope'"),
    "WallMove nan": ({"loads": [WallMove("right", float("nan"))]}, "WallMove amount"),
    "WallMove inf": ({"loads": [WallMove("right", float("inf"))]}, "WallMove amount"),
    "WallMove text": ({"loads": [WallMove("right", "far")]}, "WallMove amount"),
    "WallMove huge": ({"loads": [WallMove("right", 1.0)]}, "elastic Hertz model"),
    "WallMove unknown wall": ({"loads": [WallMove("left", 1e-6)]}, "no such wall"),
    "not a load": ({"loads": [3.0]}, "Force or WallMove"),
    "load_steps zero": ({"load_steps": 0}, "load_steps"),
    "load_steps nan": ({"load_steps": float("nan")}, "load_steps"),
    "load_steps huge": ({"load_steps": 10**7}, "load_steps"),
    "load_steps text": ({"load_steps": "4"}, "load_steps"),
    "rtol zero": ({"rtol": 0.0}, "rtol"),
    "rtol negative": ({"rtol": -1e-12}, "rtol"),
    "rtol nan": ({"rtol": float("nan")}, "rtol"),
    "rtol huge": ({"rtol": 1.0}, "rtol"),
    "rtol text": ({"rtol": "1e-12"}, "rtol"),
    "max_iter zero": ({"max_iter": 0}, "max_iter"),
    "max_iter negative": ({"max_iter": -3}, "max_iter"),
    "max_iter text": ({"max_iter": "9"}, "max_iter"),
    "hold negative": ({"hold": -1}, "hold"),
    "hold huge": ({"hold": 10**6}, "hold"),
    "hold float": ({"hold": 1.5}, "hold"),
    "hold text": ({"hold": "striker"}, "hold"),
}


@pytest.mark.parametrize("case", list(BAD_STATIC_INPUTS))
def test_bad_static_input_is_an_input_error_that_names_it(case):
    # the matrix of each argument x {nan, inf, negative, zero, huge, wrong type}, where it applies
    kwargs, named = BAD_STATIC_INPUTS[case]
    kwargs = {"loads": [Force(0, (F0, 0.0))], "dofs": "x", **kwargs}
    with pytest.raises(InputError, match=re.escape(named)):
        solve_static(walled_chain(5), **kwargs)


def test_an_unholdable_force_is_a_convergence_error_that_says_so():
    # 1e12 N on a 5-bead chain: far past anything Newton can reach from the Hertz start
    with pytest.raises(ConvergenceError, match=r"no equilibrium found for this load.*smaller load"):
        solve_static(walled_chain(5), [Force(0, (1e12, 0.0))], dofs="x")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0, 1e9, "strong", True])
def test_F0_is_checked_like_every_parameter(value):
    with pytest.raises(InputError, match=r"F0"):
        build_problem("chain_1d", {"F0": value, "walls": True})


def test_F0_needs_the_wall_that_holds_the_chain():
    with pytest.raises(InputError, match=r"walls=true"):
        build_problem("chain_1d", {"F0": F0})


# ------------------------------------------------------------------ F0 = 0 is today's chain
def todays_chain_1d(n=20, v0=0.2, walls=False):
    """chain_1d's scene as its build made it before F0 existed."""
    lay = lattice.chain_layout(n)
    s = lattice.place_striker(lay, [0])
    wall_set = {"end": lattice.bounding_walls_square(lay, range(n))["right"]} if walls else None
    scene = lattice.build_scene(lay, wall_set)
    scene.velocity0[s, 0] = v0
    return scene


@pytest.mark.parametrize("walls", [False, True])
def test_F0_zero_leaves_chain_1d_bitwise_unchanged(walls):
    new = build_problem("chain_1d", {"F0": 0.0, "walls": walls, "t_end": 2e-4}).scene
    old = todays_chain_1d(walls=walls)
    assert sorted(new.elements) == sorted(old.elements) and new.free.all()
    runs = [simulate(sc, 2e-4, integrator="verlet", observers=[ProbeSignals(np.arange(21), "u")]) for sc in (new, old)]
    assert np.array_equal(runs[0].outputs[0]["u"], runs[1].outputs[0]["u"])
    assert np.array_equal(runs[0].final_state.v, runs[1].final_state.v)
