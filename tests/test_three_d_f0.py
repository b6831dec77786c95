"""F0 on the 3-D problems (issue 20 item 1 "and 3-D ones where present"; docs/three_d.md,
"Precompression").

``--set F0`` on cube_single_intruder, cube_dispersion and fcc_material pushes every bead of the
left, top and front faces against the right, bottom and back walls (``lattice3d.SQUEEZE``).
Checked: in a simple-cubic packing every x-, y- and z-line is then a chain carrying F0, so every
contact has the closed-form overlap ``(F0 / A)^(2/3)``; a load along x alone leaves a free mode,
which the static solve names; the precompressed packings at rest stay in their static state
under the 3-D transient; the reduced gradient with F0 > 0 (through the static adjoint) matches
central differences on a small version of each problem; F0 = 0 leaves each problem bitwise as it
was built before F0 existed; bad values and a packing without the holding walls are refused by
name.
"""
from __future__ import annotations

import math
import numpy as np
import pytest

from helpers import assert_stays_at_rest
from topopt_gran.batch.differences import central_difference
from topopt_gran.errors import InputError
from topopt_gran.model import lattice3d
from topopt_gran.model.loads import Force
from topopt_gran.model.materials import get_material
from topopt_gran.model.problem import build_problem
from topopt_gran.problems.cube_single_intruder import cell_site, precompress_crystal
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.solve.simulate import simulate
from topopt_gran.solve.static import solve_static

F0 = 1.0  # N
SMALL = {"cube_single_intruder": {"n": 5, "design_cells": 1, "symmetry": "none"},
         "cube_dispersion": {"n": 4}, "fcc_material": {"n": 5}}


def hertz_A(a: str, b: str, R_eff: float) -> float:
    """Closed-form Hertz constant ``(4/3) E* sqrt(R*)`` of materials ``a`` on ``b``, effective
    radius ``R_eff`` (two spheres of radius R: R / 2; a sphere on a wall: R)."""
    ma, mb = get_material(a), get_material(b)
    E_star = 1.0 / ((1 - ma.nu ** 2) / ma.E + (1 - mb.nu ** 2) / mb.E)
    return 4.0 / 3.0 * E_star * math.sqrt(R_eff)


def sc_cube(n: int = 4):
    return lattice3d.crystal_packing("sc", (n, n, n), aim=("bead", (0, n // 2, n // 2)), v0=0.1)


# ------------------------------------------------------------------ the static state against closed forms
def test_every_contact_of_a_squeezed_simple_cubic_packing_has_the_closed_form_overlap():
    pk = sc_cube()
    state = solve_static(pk.scene, lattice3d.squeeze_loads(pk.scene, F0))
    R = pk.crystal.R
    held = np.isin(state.scene.elements["contacts"].nodes, state.held).any(axis=1)
    beads = state.scene.elements["contacts"].data["delta0"][~held]
    closed = (F0 / hertz_A("steel", "steel", R / 2)) ** (2.0 / 3.0)
    assert len(beads) == 3 * 4 * 4 * 3  # every bead-bead contact of the 4^3 packing
    print(f"\n{len(beads)} bead contacts: max |delta0 / (F0 / A)^(2/3) - 1| = {np.abs(beads / closed - 1).max():.1e}")
    np.testing.assert_allclose(beads, closed, rtol=1e-10, atol=0.0)
    walls = state.scene.elements["walls"]
    for wall in ("right", "bottom", "back"):  # the holding walls carry F0 per bead
        np.testing.assert_allclose(walls.data["delta0"][walls.tags[wall]],
                                   (F0 / hertz_A("steel", "delrin", R)) ** (2.0 / 3.0), rtol=1e-10, atol=0.0)
    for wall in ("top", "front"):  # the loaded faces move off their walls
        assert np.all(walls.data["delta0"][walls.tags[wall]] < 0)


def test_a_load_along_x_alone_leaves_the_beads_free_sideways():
    """Why SQUEEZE loads three faces: Hertz contacts have no stiffness across their normal."""
    pk = sc_cube(3)
    left = pk.scene.groups["face_left"]
    with pytest.raises(InputError, match=r"free"):
        solve_static(pk.scene, [Force(left, (F0 * len(left), 0.0, 0.0))])


@pytest.mark.parametrize("problem", list(SMALL))
def test_a_precompressed_3d_packing_at_rest_stays_in_its_static_state(problem):
    """The static state is an equilibrium of the 3-D transient (every dof, wall and contact), not
    only of the static problem: no motion without the striker."""
    assert_stays_at_rest(build_problem(problem, {**SMALL[problem], "F0": F0}).scene, problem)


@pytest.mark.parametrize("problem", list(SMALL))
def test_3d_problems_with_F0_have_exact_gradients(problem):
    """The reduced problem's gradient at F0 = 1 N (Verlet), every component, against central
    differences of the whole pipeline (each design's static state solved again)."""
    prob = build_problem(problem, {**SMALL[problem], "F0": F0, "t_end": 4e-5})
    assert prob.scene.precompression is not None
    rp = ReducedProblem(prob, integrator="verlet", dt=1e-7, history="store")
    x = np.random.default_rng(1).uniform(0.3, 0.9, rp.n)
    g = rp.grad(x)
    fd = np.array([central_difference(rp.f, x, i, 1e-5) for i in range(rp.n)])
    print(f"\n{problem}: {rp.n} variables, max |adjoint - FD| / max |FD| = "
          f"{np.abs(g - fd).max() / np.abs(fd).max():.1e}")
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


# ------------------------------------------------------------------ F0 = 0 and bad input
def todays_scene(problem):
    """The packing as each problem built it before F0 existed (its small version)."""
    if problem == "cube_single_intruder":
        cells = [(1, j, k) for j in (1, 2) for k in (1, 2)]
        return lattice3d.crystal_packing("sc", (5, 5, 5), site_kind="cube", intruders=[cell_site(5, *m) for m in cells],
                                         intruder_material="tc", aim=("bead", (0, 2, 2)), v0=0.19).scene
    if problem == "cube_dispersion":
        return lattice3d.crystal_packing("sc", (4, 4, 4), site_kind="cube", intruders=range(27),
                                         intruder_material="tc", aim=("site", cell_site(4, 0, 1, 1)),
                                         v0=0.095).scene
    return lattice3d.crystal_packing("fcc", (5, 5, 5), aim=("bead", (0, 2, 2)), v0=0.155).scene


@pytest.mark.parametrize("problem", list(SMALL))
def test_F0_zero_leaves_the_3d_problems_bitwise_unchanged(problem):
    new = build_problem(problem, {**SMALL[problem], "F0": 0.0}).scene
    old = todays_scene(problem)
    assert new.precompression is None and sorted(new.elements) == sorted(old.elements)
    for name, g in old.elements.items():
        assert all(np.array_equal(g.data[k], new.elements[name].data[k]) for k in g.data), name
    runs = [simulate(sc, 3e-5, integrator="verlet", observers=[ProbeSignals(np.arange(old.n), "u")])
            for sc in (new, old)]
    assert np.array_equal(runs[0].outputs[0]["u"], runs[1].outputs[0]["u"])
    assert np.array_equal(runs[0].final_state.v, runs[1].final_state.v)


@pytest.mark.parametrize("problem", list(SMALL))
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0, 1e9, "strong", True])
def test_bad_F0_is_refused_by_name(problem, bad):
    with pytest.raises(InputError, match=r"F0"):
        build_problem(problem, {**SMALL[problem], "F0": bad})


@pytest.mark.parametrize("walls", [("left", "right", "top", "bottom", "front"), ()])
def test_a_3d_packing_without_its_holding_walls_cannot_be_precompressed(walls):
    pk = lattice3d.crystal_packing("sc", (3, 3, 3), aim=("bead", (0, 1, 1)), walls=walls)
    missing = "back" if walls else "back, bottom, right"
    with pytest.raises(InputError, match=rf"F0=1 N presses .* right, bottom, back walls, .* no {missing} wall: "
                                         r"build it with walls"):
        precompress_crystal(pk, 1.0)


def test_a_huge_F0_is_refused_as_past_the_hertz_regime():
    """In range for the parameter, but the overlap it makes is past the small-strain regime: the
    static solve names it instead of running."""
    with pytest.raises(InputError, match=r"cannot be held within the elastic Hertz model.*past the small-strain "
                                         r"limit.*reduce the load"):
        build_problem("cube_dispersion", {"n": 4, "F0": 9e3})


def test_the_loads_are_on_every_bead_of_the_three_faces():
    pk = sc_cube(3)
    loads = lattice3d.squeeze_loads(pk.scene, 2.0)
    got = {tuple(np.sort(f.particles(pk.scene))): np.asarray(f.vector) / len(f.particles(pk.scene))
           for f in loads}
    want = {tuple(pk.scene.groups[f"face_{face}"]): 2.0 * np.asarray(d) for face, d, _ in lattice3d.SQUEEZE}
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])
    assert all(len(k) == 9 for k in want)
