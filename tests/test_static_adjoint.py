"""The gradient through the static state, and F0 on the square and hexagonal problems (issue 20
item 2; docs/precompression.md).

A precompressed transient starts in the equilibrium of its loads, which moves with the design
(the Hertz constants), so ``df/dp`` includes ``-lam^T dS/dp`` with ``K_T(u*) lam = df/du*``
(``topopt_gran.adjoint.static``). Checked against central differences of the whole pipeline
(each design solved again, then its transient): material designs on a precompressed chain (with a
target bead that carries the load, whose potential enters ``df/du*``) for every integrator with an
adjoint, ``df/dF0``, and the square and hexagonal problems with ``--set F0``; without the static
term the gradient is wrong by O(1). ``F0 = 0`` leaves the problems bitwise as they were; bad
values of ``F0`` and packings without the walls that hold the load are refused by name.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from helpers import assert_stays_at_rest
from topopt_gran.adjoint.gradient import transient_gradient
from topopt_gran.batch.differences import central_difference
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.errors import InputError
from topopt_gran.model import lattice
from topopt_gran.model.loads import Force
from topopt_gran.model.problem import build_problem
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.problems._grid import precompress_square
from topopt_gran.problems._hex import precompress_hex
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.assembly import System
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.solve.simulate import simulate
from topopt_gran.solve.static import solve_static

F0 = 10.0  # N
T_END = 1.5e-4
DT = {"verlet": 1e-7, "newmark": 2e-6, "rk4": 2e-7}


def chain(n: int = 6, F: float = F0):
    """``n`` steel beads against a wall, a striker at 0.01 m/s, ``F`` on bead 0 (the static state)."""
    lay = lattice.chain_layout(n)
    lattice.place_striker(lay, [0])
    scene = lattice.build_scene(lay, {"right": lattice.bounding_walls_square(lay, range(n))["right"]})
    scene.velocity0[scene.striker, 0] = 0.01
    return solve_static(scene, [Force(0, (F, 0.0))], dofs="x").scene


def energy_of(beads):
    """The response: a p-norm of the energy of ``beads`` (bead 0 carries the load)."""
    return NestedPNorm([Target(ParticleEnergy(np.array(beads)), 1.0)], S=8, T=8, time="integral")


TARGETS = [0, 5]  # the loaded bead (its dead load's potential is in its energy) and the far one


def value(scene, integrator, props=None) -> float:
    response = energy_of(TARGETS)
    simulate(scene, T_END, integrator, DT[integrator], observers=[response], props=props, energy_drift=False)
    return response.value()


def design_gradients(integrator):
    """``(adjoint, its static term, central differences)`` of the chain's response in a two-phase
    steel design ``x``."""
    scene = chain()
    param = parametrise(scene, TwoPhase("steel", p=3, q=1))
    x = np.random.default_rng(3).uniform(0.4, 0.9, param.n_var)
    res = transient_gradient(scene, energy_of(TARGETS), T_END, integrator, DT[integrator],
                             props=param.props(x, scene.props), history="store")
    g = param.props_grad_to_x(x, res.grad_props)
    static = param.props_grad_to_x(x, res.static.props)

    def f(xi):
        return value(scene, integrator, param.props(xi, scene.props))

    fd = np.array([central_difference(f, x, i, 1e-6) for i in range(param.n_var)])
    return g, static, fd


@pytest.mark.parametrize("integrator", ["verlet", "newmark", "rk4"])
def test_gradient_through_the_static_state_matches_central_differences(integrator):
    """And without the static term it is wrong by O(1) (printed with -s)."""
    g, static, fd = design_gradients(integrator)
    scale = np.abs(fd).max()
    print(f"\n{integrator}: max |adjoint - FD| / max |FD| = {np.abs(g - fd).max() / scale:.1e}; without the "
          f"static term {np.abs(g - static - fd).max() / scale:.2f}")
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * scale)
    assert np.abs(g - static - fd).max() > 0.1 * scale


def test_df_dF0_matches_central_differences():
    scene = chain()
    res = transient_gradient(scene, energy_of(TARGETS), T_END, "verlet", DT["verlet"], history="store")
    h = 1e-4 * F0
    fd = (value(chain(F=F0 + h), "verlet") - value(chain(F=F0 - h), "verlet")) / (2 * h)
    # the load's entry into the transient alone (u* held) misses how the load moves u*
    loads = [bg.name for bg in System(scene).groups].index("loads")
    explicit = res.sensitivity.g_params[loads][0, 0]
    print(f"\ndf/dF0: adjoint {res.static.loads[0]:.6e}, FD {fd:.6e}, rel. difference "
          f"{abs(res.static.loads[0] / fd - 1):.1e}; u* held: {explicit:.3e}")
    assert res.static.loads.shape == (1,)
    assert abs(res.static.loads[0] - fd) <= 1e-6 * abs(fd)
    assert abs(explicit - fd) > 1e-2 * abs(fd)


# ------------------------------------------------------------------ the square and hexagonal problems
SMALL = {"dispersion": {"rows": 4, "cols": 4}, "deflection": {"rows": 4, "cols": 4},
         "hex_min_end": {"k": 3}}


@pytest.mark.parametrize("problem", list(SMALL))
def test_optimisation_problems_with_F0_have_exact_gradients(problem):
    """dispersion (the striker between two loaded beads), deflection (its targets in the loaded top
    row) and hex_min_end, at F0 = 1 N, Verlet: the reduced problem's gradient, every component."""
    prob = build_problem(problem, {**SMALL[problem], "F0": 1.0, "t_end": 5e-5})
    rp = ReducedProblem(prob, integrator="verlet", dt=2e-8, history="store")
    x = np.random.default_rng(1).uniform(0.3, 0.9, rp.n)
    g = rp.grad(x)
    fd = np.array([central_difference(rp.f, x, i, 1e-5) for i in range(rp.n)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


AT_REST = {**SMALL, "two_intruders": {"rows": 6, "cols": 14}}


@pytest.mark.parametrize("problem", ["dispersion", "hex_min_end", "two_intruders"])
def test_a_precompressed_packing_at_rest_stays_in_its_static_state(problem):
    """The load on two faces (square) or one (hex) with every wall and contact: an equilibrium of
    the 2-D transient, not only of the static problem's dofs."""
    assert_stays_at_rest(build_problem(problem, {**AT_REST[problem], "F0": 1.0, "t_end": 1e-4}).scene, problem)


def todays_scene(problem):
    """The packing as the problems built it before F0 existed."""
    if problem == "dispersion":
        sites = [(r, c) for r in range(3) for c in range(3)]
        return lattice.square_packing(4, 4, sites, "tc", striker="centre", v0=0.095).scene
    if problem == "two_intruders":
        return lattice.square_packing(6, 14, [(2, 9), (3, 10)], "tc", striker=("row", 2), v0=0.19).scene
    return lattice.hex_packing(3, v0=0.155).scene


@pytest.mark.parametrize("problem", ["dispersion", "hex_min_end", "two_intruders"])
def test_F0_zero_leaves_the_problems_bitwise_unchanged(problem):
    new = build_problem(problem, {**AT_REST[problem], "F0": 0.0}).scene
    old = todays_scene(problem)
    assert new.precompression is None and sorted(new.elements) == sorted(old.elements)
    runs = [simulate(sc, 5e-5, integrator="verlet", observers=[ProbeSignals(np.arange(old.n), "u")])
            for sc in (new, old)]
    assert np.array_equal(runs[0].outputs[0]["u"], runs[1].outputs[0]["u"])
    assert np.array_equal(runs[0].final_state.v, runs[1].final_state.v)


@pytest.mark.parametrize("problem", ["dispersion", "deflection", "layered", "single_intruder", "hex_min_end",
                                     "hex_min_center", "hex_max_sides"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0, 1e9, "strong", True])
def test_bad_F0_is_refused_by_name(problem, bad):
    with pytest.raises(InputError, match=r"F0"):
        build_problem(problem, {"F0": bad})


def test_a_square_packing_without_walls_cannot_be_precompressed():
    pk = lattice.square_packing(4, 4, [], striker="centre", walls=False)
    with pytest.raises(InputError, match=r"F0=1 N presses .* no bottom or right wall: build it with walls"):
        precompress_square(pk, 1.0)


def test_a_hexagonal_packing_without_its_far_walls_cannot_be_precompressed():
    hx = lattice.hex_packing(3)
    hx.scene = replace(hx.scene, elements={"contacts": hx.scene.elements["contacts"]})
    with pytest.raises(InputError, match=r"no lower_right, right, upper_right wall"):
        precompress_hex(hx, 1.0)


def test_the_exact_geometry_is_refused_by_the_static_gradient():
    """Its rebase keeps the reference directions: a run rebased on u* + du is then not the run
    rebased on u* started from du, which the gradient relies on."""
    sites = [(r, c) for r in range(3) for c in range(3)]
    pk = lattice.square_packing(4, 4, sites, "tc", striker="centre", v0=0.095, geometry="exact")
    scene = precompress_square(pk, 1.0)
    with pytest.raises(InputError, match=r"linear in the displacement.*geometry='linearised'"):
        transient_gradient(scene, energy_of([3]), 1e-5, "verlet", 2e-8)
