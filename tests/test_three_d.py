"""Three-dimensional packings (issue 19; docs/three_d.md): the builders against closed-form geometry
(exact touching, coordination numbers, intruder radii that touch their whole shell), a 2-D scene
embedded in 3-D against the 2-D run, energy and momentum conservation of a free 3-D packing, the
[100] impact of a simple-cubic packing that keeps the wave on its line, the symmetry maps against
orbit counts and a symmetric response, the adjoint of ``cube_single_intruder`` against central
differences, the 3-D picture's cut (pixels), the CLI, and the bad-value matrix of the builders.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from helpers import cli, small_packing
from topopt_gran.batch.differences import central_difference
from topopt_gran.design import DesignMap
from topopt_gran.errors import InputError
from topopt_gran.model import lattice3d as L
from topopt_gran.model.element import ElementGroup
from topopt_gran.model.lattice import Layout, build_scene, touching_pairs
from topopt_gran.model.problem import build_problem
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.observers import GroupEnergy, ProbeSignals
from topopt_gran.solve.simulate import simulate

R = 9.52e-3
#: closed forms: nearest-neighbour count in the bulk, and the intruder radius / R of each site
BULK_COORDINATION = {"sc": 6, "bcc": 8, "fcc": 12, "hcp": 12}
SITE_RADIUS = {"cube": math.sqrt(3) - 1, "octahedral": math.sqrt(2) - 1, "tetrahedral": math.sqrt(1.5) - 1}
SHELL = {"cube": 8, "octahedral": 6, "tetrahedral": 4}
#: the nearest distance / R of two beads that do not touch (second neighbours)
SECOND_NEIGHBOUR = {"sc": 2 * math.sqrt(2), "bcc": 4 / math.sqrt(3), "fcc": 2 * math.sqrt(2), "hcp": 2 * math.sqrt(2)}


def beads_scene(cr, extra=()):
    """A scene of the crystal's beads (and ``extra`` ``(centre, radius)`` particles), no walls."""
    lay = Layout()
    for x in cr.X:
        lay.add(x, cr.R, "steel")
    for x, r in extra:
        lay.add(x, r, "tc", kind="intruder")
    return build_scene(lay)


# ------------------------------------------------------------------ geometry of the builders
@pytest.mark.parametrize("lattice", L.LATTICES)
def test_every_contact_touches_exactly_and_the_bulk_has_the_lattice_coordination(lattice):
    cr = L.crystal(lattice, 5, 5, 5, R)
    sc = beads_scene(cr)
    pairs = sc.elements["contacts"].nodes
    gap = np.linalg.norm(sc.X[pairs[:, 1]] - sc.X[pairs[:, 0]], axis=1) - 2 * R
    assert len(pairs) > 0 and np.abs(gap).max() <= 1e-12 * 2 * R
    degree = np.bincount(pairs.ravel(), minlength=cr.n)
    lo, hi = cr.cell.min(axis=0), cr.cell.max(axis=0)
    bulk = np.all((cr.cell > lo) & (cr.cell < hi), axis=1)  # a bead off every face of the label grid
    assert bulk.sum() >= 8
    assert np.all(degree[bulk] == BULK_COORDINATION[lattice]) and degree.max() == BULK_COORDINATION[lattice]
    # no pair that does not touch comes closer than the second neighbours
    d = np.linalg.norm(cr.X[:, None] - cr.X[None], axis=2)
    d[pairs[:, 0], pairs[:, 1]] = d[pairs[:, 1], pairs[:, 0]] = np.inf
    np.fill_diagonal(d, np.inf)
    assert d.min() == pytest.approx(SECOND_NEIGHBOUR[lattice] * R, rel=1e-12)


def test_simple_cubic_contact_count_is_the_closed_form():
    n = 4
    sc = beads_scene(L.crystal("sc", n, n, n, R))
    assert len(sc.elements["contacts"]) == 3 * n * n * (n - 1)


@pytest.mark.parametrize("lattice, kind", [(lat, k) for lat in L.LATTICES for k in L.SITE_KINDS[lat]])
def test_intruders_at_every_site_touch_their_whole_shell_exactly(lattice, kind):
    cr = L.crystal(lattice, 5, 5, 5, R)
    sites = L.interstitial_sites(cr, kind)
    assert len(sites) > 0 and sites.r == pytest.approx(SITE_RADIUS[kind] * R, rel=1e-15)
    sc = beads_scene(cr, [(x, sites.r) for x in sites.X])
    sc.validate()  # nothing overlaps
    pairs = sc.elements["contacts"].nodes
    on_site = pairs[:, 1] >= cr.n  # (i < j, the intruders come after the beads)
    assert not np.any(pairs[on_site, 0] >= cr.n)  # no intruder touches another
    per_site = np.bincount(pairs[on_site, 1] - cr.n, minlength=len(sites))
    assert np.all(per_site == SHELL[kind])
    i, j = pairs[on_site, 0], pairs[on_site, 1]
    gap = np.linalg.norm(sc.X[j] - sc.X[i], axis=1) - R - sites.r
    assert np.abs(gap).max() <= 1e-12 * (R + sites.r)


def test_site_counts_are_the_closed_forms():
    n = 5
    assert len(L.interstitial_sites(L.crystal("sc", n, n, n, R), "cube")) == (n - 1) ** 3
    fcc = L.crystal("fcc", n, n, n, R)
    assert len(L.interstitial_sites(fcc, "tetrahedral")) == (n - 1) ** 3  # one per small cube
    assert len(L.interstitial_sites(fcc, "octahedral")) == ((n - 2) ** 3 + 1) // 2  # odd inner points


def test_walls_touch_each_face_and_leave_the_opening_for_the_striker():
    n = 5
    pk = L.crystal_packing("sc", (n, n, n), aim=("bead", (0, 2, 2)), v0=0.1)
    sc = pk.scene
    walls = sc.elements["walls"]
    assert set(walls.tags) == set(L.FACES)
    for face, idx in walls.tags.items():
        assert len(idx) == n * n - (face == "left")  # the opening: the struck bead has no wall contact
    target = pk.crystal.bead(0, 2, 2)
    assert pk.targets == [target] and target not in walls.nodes[walls.tags["left"], 0]
    # the striker touches its target along -x and moves along +x
    assert np.allclose(sc.X[sc.striker], sc.X[target] - [2 * R, 0, 0], rtol=0, atol=1e-15)
    assert np.allclose(sc.velocity0[sc.striker], [0.1, 0, 0])
    axis = sc.groups["impact_axis"]
    assert axis[0] == sc.striker and list(axis[1:]) == [pk.crystal.bead(i, 2, 2) for i in range(n)]


@pytest.mark.parametrize("direction, opened", [("[100]", {"left"}), ("[111]", {"left", "bottom", "back"})])
def test_the_opening_is_only_in_the_walls_the_striker_comes_through(direction, opened):
    """A corner bead struck along [100] keeps its contacts with the bottom and back walls (was: the
    struck bead lost its contact with every wall); along [111] the striker passes all three."""
    n = 4
    pk = L.crystal_packing("sc", (n, n, n), aim=("bead", (0, 0, 0)), direction=direction, v0=0.1)
    walls, corner = pk.scene.elements["walls"], pk.crystal.bead(0, 0, 0)
    assert pk.targets == [corner]
    for face, idx in walls.tags.items():
        touching = corner in walls.nodes[idx, 0]
        assert touching == (face in ("bottom", "back") and face not in opened), face
        assert len(idx) == n * n - (face in opened and face in ("left", "bottom", "back"))


def test_a_striker_aimed_at_a_site_touches_the_four_beads_around_it():
    cr = L.crystal("sc", 4, 4, 4, R)
    pk = L.crystal_packing("sc", (4, 4, 4), site_kind="cube", aim=("site", 0), direction="[100]")
    assert len(pk.targets) == 4 and all(pk.crystal.cell[t][0] == 0 for t in pk.targets)
    s = pk.scene.X[pk.scene.striker]
    assert np.allclose(s[1:], L.interstitial_sites(cr, "cube").X[0][1:], atol=1e-15)
    # along [111] at a corner bead: one target, the striker on the body diagonal
    pk = L.crystal_packing("sc", (3, 3, 3), aim=("bead", (0, 0, 0)), direction="[111]", walls=())
    assert pk.targets == [0]
    assert np.allclose(pk.scene.X[pk.scene.striker], -2 * R / math.sqrt(3) * np.ones(3), atol=1e-15)


def test_groups_faces_and_layers():
    cr = L.crystal("fcc", 5, 5, 5, R)
    faces = L.face_groups(cr.X, cr.R)
    for name, (axis, side) in L.FACES.items():
        c = cr.X[:, axis]
        assert np.array_equal(faces[name], np.flatnonzero(np.isclose(c, c.max() if side > 0 else c.min())))
    layers = L.layers(cr.X, 2, cr.R)
    assert len(layers) == 5 and sum(len(x) for x in layers) == cr.n
    assert all(np.ptp(cr.X[x, 2]) == 0 for x in layers)


# ------------------------------------------------------------------ symmetry maps
def test_four_fold_and_mirror_orbits_of_the_simple_cubic_sites_are_the_closed_forms():
    n = 5
    pk = L.crystal_packing("sc", (n, n, n), site_kind="cube", aim=("bead", (0, 2, 2)), walls=())
    X = pk.sites.X
    axis = tuple(pk.scene.X[pk.scene.striker])
    c4, my = L.Rotation4(0, axis), L.Mirror(1, axis[1])
    n_sites = (n - 1) ** 3
    m = (n - 1) // 2  # sites per half-line across the axis in one slice
    for ops, orbits in (([c4], n_sites // 4), ([my], n_sites // 2), ([c4, my], (n - 1) * (m + m * (m - 1) // 2))):
        dm = DesignMap.build(len(X), pairs=L.symmetry_pairs(X, ops))
        assert dm.n_groups == orbits
    # an orbit is closed under the operation: the design read through the map is invariant
    dm = DesignMap.build(len(X), pairs=L.symmetry_pairs(X, [c4]))
    xi = dm(np.random.default_rng(0).uniform(0.1, 1, dm.n_var))["xi"]
    img = np.argmin(np.linalg.norm(c4(X)[:, None] - X[None], axis=2), axis=1)
    assert np.array_equal(xi[img], xi)


def test_an_asymmetric_design_region_is_refused():
    cr = L.crystal("sc", 4, 4, 4, R)
    with pytest.raises(InputError, match="has no image under Rotation4"):
        L.symmetry_pairs(cr.X[:5], [L.Rotation4(0, (0.0, 3 * R, 3 * R))])


def test_a_four_fold_symmetric_design_gives_a_four_fold_symmetric_response():
    prob = build_problem("cube_single_intruder", {"n": 5, "design_cells": 2, "t_end": 1.5e-4})
    rp = ReducedProblem(prob)
    x = np.array([0.9, 0.4])
    sc = prob.scene
    axis = sc.X[sc.striker]
    run = simulate(sc, 1.5e-4, "newmark", 1e-6, props=rp.props(x), energy_drift=False,
                   observers=[ProbeSignals(np.arange(sc.n), "u", every=150)])
    u = run.outputs[0]["u"][-1]
    rot = L.Rotation4(0, tuple(axis))
    img = np.argmin(np.linalg.norm(rot(sc.X)[:, None] - sc.X[None], axis=2), axis=1)
    u_rot = rot(u + axis) - axis  # the displacement field turned by a quarter
    assert np.abs(u).max() > 0
    assert np.abs(u_rot - u[img]).max() <= 1e-10 * np.abs(u).max()


# ------------------------------------------------------------------ dynamics
def embed_in_3d(scene):
    """The 2-D scene in the plane z = 0 of a 3-D one (every dof free, nothing pushes along z)."""
    def pad(a):
        return np.hstack([a, np.zeros((len(a), 1), dtype=a.dtype)])

    elements = {name: ElementGroup(g.kind, g.nodes.copy(), {k: pad(v) if v.ndim == 2 else v.copy()
                                                            for k, v in g.data.items()}, dict(g.tags))
                for name, g in scene.elements.items()}
    return replace(scene, X=pad(scene.X), elements=elements, velocity0=pad(scene.velocity0),
                   free=np.ones((scene.n, 3), dtype=bool))


@pytest.mark.parametrize("integrator, dt", [("verlet", 5e-8), ("newmark", 1e-6)])
def test_a_2d_scene_embedded_in_3d_reproduces_the_2d_run(integrator, dt):
    sc2 = small_packing(4, 4, sites=((1, 1),), striker=("row", 1), v0=0.15).scene
    sc3 = embed_in_3d(sc2)
    groups = {"all": np.arange(sc2.n)}
    runs = [simulate(s, 2e-4, integrator, dt, observers=[GroupEnergy(groups, every=20)]) for s in (sc2, sc3)]
    u2, u3 = runs[0].final_state.u.reshape(-1, 2), runs[1].final_state.u.reshape(-1, 3)
    assert np.abs(u2).max() > 1e-7
    assert np.abs(u3[:, :2] - u2).max() <= 1e-10 * np.abs(u2).max()
    assert np.abs(u3[:, 2]).max() == 0.0
    e2, e3 = runs[0].outputs[0]["all"], runs[1].outputs[0]["all"]
    assert np.abs(e3 - e2).max() <= 1e-10 * e2.max()


def free_fcc_cluster():
    """A 14-bead FCC cluster, no walls: beads driven towards its centre plus a common drift."""
    cr = L.crystal("fcc", 3, 3, 3, R)
    sc = beads_scene(cr)
    w = cr.X - cr.X.mean(axis=0)
    rng = np.random.default_rng(1)
    sc.velocity0[:] = -0.05 * w / R + 0.02 * rng.standard_normal(w.shape) + np.array([0.03, -0.01, 0.02])
    return sc


def conservation_errors(dt: float) -> tuple[float, float]:
    """Largest relative change of the total energy and of the momentum over a run of ``dt``."""
    sc = free_fcc_cluster()
    obs = [GroupEnergy({"all": np.arange(sc.n)}, every=max(1, int(round(1e-6 / dt)))),
           ProbeSignals(np.arange(sc.n), "v", every=max(1, int(round(1e-6 / dt))))]
    run = simulate(sc, 1.5e-4, "verlet", dt, observers=obs, energy_drift=False)
    E = run.outputs[0]["all"]
    p = np.einsum("i,tij->tj", sc.props.mass, run.outputs[1]["v"])
    return float(np.abs(E / E[0] - 1).max()), float(np.abs(p - p[0]).max() / np.linalg.norm(p[0]))


def test_a_free_3d_packing_conserves_energy_to_second_order_and_momentum_exactly():
    e1, p1 = conservation_errors(4e-8)
    e2, p2 = conservation_errors(2e-8)
    print(f"energy error {e1:.3e} (dt 4e-8), {e2:.3e} (dt 2e-8); momentum {p1:.3e}, {p2:.3e}")
    assert e1 <= 1e-5 and 3.0 <= e1 / e2 <= 5.0  # velocity Verlet: O(dt^2)
    assert p1 <= 1e-12 and p2 <= 1e-12


def test_the_100_impact_of_a_simple_cubic_packing_stays_on_the_impacted_line():
    from topopt_gran.analysis import EnergyPartition
    from topopt_gran.model.problem import Problem

    n = 5
    pk = L.crystal_packing("sc", (n, n, n), aim=("bead", (0, 2, 2)), v0=0.19)
    sc = pk.scene
    line = sc.groups["impact_axis"]
    sc.groups.update({"reflected": line[:3], "transmitted": line[3:],
                      "off_axis": np.setdiff1d(np.arange(sc.n), line)})
    prob = Problem("sc_line", sc, 3e-4, analyses=[EnergyPartition(("reflected", "transmitted"))])
    obs = prob.observers()
    run = simulate(sc, prob.t_end, "verlet", 5e-8, observers=[o for group in obs for o in group]
                   + [GroupEnergy({"off_axis": sc.groups["off_axis"]}, every=50)])
    out = prob.analyse(run, obs)
    assert out["partition_walls_reached"]
    # the energy off the line; partition_deflected (1 - transmitted - reflected) adds the run's drift
    print(f"off the line: {out['partition_other']:.3e}, deflected {out['partition_deflected']:.3e}, "
          f"drift {out['partition_balance']:.3e}")
    assert abs(out["partition_other"]) < 1e-12
    assert abs(out["partition_deflected"]) <= out["partition_balance"] + 1e-12
    assert run.outputs[-1]["off_axis"].max() < 1e-12 * sc.input_energy()


@pytest.mark.parametrize("integrator, dt", [("newmark", 1e-6), ("verlet", 5e-8), ("rk4", 1e-7)])
def test_adjoint_of_cube_single_intruder_matches_central_differences(integrator, dt):
    prob = build_problem("cube_single_intruder", {"n": 5, "design_cells": 2, "symmetry": "mirror_y",
                                                  "t_end": 1.2e-4})
    rp = ReducedProblem(prob, integrator=integrator, dt=dt)
    x = np.random.default_rng(2).uniform(0.3, 0.9, rp.param.n_var)
    g = rp.grad(x)
    f = lambda z: rp.evaluate(z)["objective"]  # noqa: E731
    fd = np.array([central_difference(f, x, i, 1e-5) for i in range(len(x))])
    print("adjoint", g, "central differences", fd)
    assert np.abs(g).max() > 0
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


# ------------------------------------------------------------------ the problem and the CLI
def test_cube_single_intruder_partition_adds_up_and_deflects_through_the_intruder():
    prob = build_problem("cube_single_intruder", {"n": 5})
    obs = prob.observers()
    run = simulate(prob.scene, prob.t_end, "verlet", 5e-8, observers=[o for group in obs for o in group])
    out = prob.analyse(run, obs)
    part = out["partition"]
    assert out["partition_walls_reached"] and out["partition_balance"] <= 1e-5
    assert part["side_y"] == pytest.approx(part["side_z"], rel=1e-9)  # the intruder's cell is symmetric in y, z
    assert 0.01 < out["partition_deflected"] < 0.5 and part["transmitted"] > 0.5


def test_simulate_a_3d_problem_from_the_cli(tmp_path):
    rc, err = cli(["simulate", "cube_single_intruder", "--set", "n=5", "--integrator", "verlet",
                   "--json", str(tmp_path / "s.json"), "--quiet"])
    assert rc == 0, err
    out = json.loads((tmp_path / "s.json").read_text())
    assert out["partition_walls_reached"] and out["peak"] > 0


@pytest.mark.slow  # ~20 s: most of it pyvista's start and the post-processing runs over 2 t_end
def test_optimize_a_3d_problem_from_the_cli_with_its_peak_and_picture(tmp_path):
    out = tmp_path / "opt"
    rc, err = cli(["optimize", "cube_single_intruder", "--set", "n=5", "--set", "design_cells=2",
                   "--max-iter", "1", "--out", str(out), "--quiet"])
    assert rc == 0, err
    result = json.loads((out / "result.json").read_text())
    assert result["peak"] > 0 and len(result["x"]) == 2 and (out / "design.png").is_file()


# ------------------------------------------------------------------ the picture
def tc_pixels(image: np.ndarray) -> int:
    """Pixels of the intruder (tc) colour, lit or shaded: red and blue well above green."""
    r, g, b = (image[..., c].astype(float) for c in range(3))
    return int(np.sum((r > 2.0 * g + 20) & (b > 1.8 * g + 10)))


@pytest.mark.parametrize("backend", ["pyvista", "mpl"])
def test_the_3d_picture_cut_shows_the_inner_beads_the_perspective_view_hides(tmp_path, backend):
    from PIL import Image

    from topopt_gran.io.render import Legend, pyvista_can_render, render_design

    if backend == "pyvista" and not pyvista_can_render():
        pytest.skip("pyvista cannot render off-screen here")
    n = 5
    sc = L.crystal_packing("sc", (n, n, n), aim=("bead", (0, 2, 2))).scene
    cell = (sc.X - sc.X[:n ** 3].min(axis=0)) / (2 * R)
    inner = np.zeros(sc.n, bool)
    inner[:n ** 3] = np.all((cell[:n ** 3] > 0.5) & (cell[:n ** 3] < n - 1.5), axis=1)  # no bead of a face
    legend = Legend([(0.0, "empty"), (1.0, "tc")], inner)
    path = render_design(tmp_path / "d.png", sc, design_values=inner.astype(float), size=(300, 300),
                         backend=backend, legend=legend)
    image = np.asarray(Image.open(path).convert("RGB"))
    h, w = image.shape[:2]
    assert w == 2 * 300 + 250 and h == 300  # two panels and the legend: not the flat 2-D picture
    left, right = tc_pixels(image[:, :300]), tc_pixels(image[:, 300:600])
    print(f"{backend}: tc pixels perspective {left}, cut {right}")
    assert right > 1500 and left < 0.05 * right


# ------------------------------------------------------------------ bad input
BAD_BUILDER_INPUTS = {  # case -> (call, a word the message must name)
    "n zero": (lambda: L.crystal("sc", 0, 3, 3), "n_x"),
    "n negative": (lambda: L.crystal("sc", 3, -1, 3), "n_y"),
    "n nan": (lambda: L.crystal("sc", 3, 3, float("nan")), "n_z"),
    "n inf": (lambda: L.crystal("sc", float("inf"), 3, 3), "n_x"),
    "n float": (lambda: L.crystal("sc", 2.5, 3, 3), "n_x"),
    "n text": (lambda: L.crystal("sc", "3", 3, 3), "n_x"),
    "n bool": (lambda: L.crystal("sc", True, 3, 3), "n_x"),
    "n huge": (lambda: L.crystal("sc", 10 ** 6, 3, 3), "n_x"),
    "n too many particles": (lambda: L.crystal("sc", 5000, 5000, 5000), "particles"),
    "R nan": (lambda: L.crystal("sc", 3, 3, 3, float("nan")), "R="),
    "R inf": (lambda: L.crystal("sc", 3, 3, 3, float("inf")), "R="),
    "R negative": (lambda: L.crystal("sc", 3, 3, 3, -R), "R="),
    "R zero": (lambda: L.crystal("sc", 3, 3, 3, 0.0), "R="),
    "R huge": (lambda: L.crystal("sc", 3, 3, 3, 1e3), "R="),
    "R text": (lambda: L.crystal("sc", 3, 3, 3, "big"), "R="),
    "R bool": (lambda: L.crystal("sc", 3, 3, 3, True), "R="),
    "lattice unknown": (lambda: L.crystal("diamond", 3, 3, 3), "lattice='diamond'"),
    "lattice not text": (lambda: L.crystal(3, 3, 3, 3), "lattice=3"),
    "site kind of bcc": (lambda: L.interstitial_sites(L.crystal("bcc", 3, 3, 3), "cube"), "no interstitial sites"),
    "site kind unknown": (lambda: L.interstitial_sites(L.crystal("fcc", 3, 3, 3), "cube"), "octahedral"),
    "face unknown": (lambda: L.face_walls(np.zeros((1, 3)), R, ["side"]), "face='side'"),
    "direction unknown": (lambda: L.lattice_direction("north"), "direction='north'"),
    "direction too many digits": (lambda: L.lattice_direction("[1000]"), "direction='[1000]'"),
    "direction zero": (lambda: L.lattice_direction((0, 0, 0)), "not all zero"),
    "direction nan": (lambda: L.lattice_direction((float("nan"), 0, 0)), "finite"),
    "direction two numbers": (lambda: L.lattice_direction((1, 0)), "three numbers"),
    "aim misses": (lambda: L.crystal_packing("sc", 3, aim=(1.0, 1.0, 1.0)), "meets no particle"),
    "aim nan": (lambda: L.crystal_packing("sc", 3, aim=(float("nan"), 0, 0)), "aim="),
    "aim unknown bead": (lambda: L.crystal_packing("sc", 3, aim=("bead", (7, 0, 0))), "no bead labelled"),
    "aim site without sites": (lambda: L.crystal_packing("sc", 3, aim=("site", 0)), "no such site"),
    "intruder outside the sites": (lambda: L.crystal_packing("sc", 3, site_kind="cube", intruders=[8],
                                                             aim=("bead", (0, 1, 1))), "outside the 8 cube sites"),
    "intruders without sites": (lambda: L.crystal_packing("sc", 3, intruders=[0], aim=("bead", (0, 1, 1))),
                                "site_kind"),
    "v0 nan": (lambda: L.crystal_packing("sc", 3, aim=("bead", (0, 1, 1)), v0=float("nan")), "v0="),
    "v0 negative": (lambda: L.crystal_packing("sc", 3, aim=("bead", (0, 1, 1)), v0=-1.0), "v0="),
    "v0 huge": (lambda: L.crystal_packing("sc", 3, aim=("bead", (0, 1, 1)), v0=1e6), "v0="),
    "v0 text": (lambda: L.crystal_packing("sc", 3, aim=("bead", (0, 1, 1)), v0="fast"), "v0="),
    "material unknown": (lambda: L.crystal_packing("sc", 3, aim=("bead", (0, 1, 1)), material="cheese"), "cheese"),
    "symmetry operation": (lambda: L.symmetry_pairs(np.zeros((2, 3)), ["mirror"]), "Mirror(axis, at)"),
    "symmetry axis": (lambda: L.symmetry_pairs(np.zeros((2, 3)), [L.Mirror(3, 0.0)]), "axis 0, 1 or 2"),
    "symmetry plane nan": (lambda: L.symmetry_pairs(np.zeros((2, 3)), [L.Mirror(1, float("nan"))]), "finite at"),
    "symmetry centre short": (lambda: L.symmetry_pairs(np.zeros((2, 3)), [L.Rotation4(0, (0.0, 0.0))]),
                              "through a point"),
    "symmetry 2-D points": (lambda: L.symmetry_pairs(np.zeros((2, 2)), [L.Mirror(1, 0.0)]), "3-D points"),
    "counts two": (lambda: L.crystal_packing("sc", (3, 3)), "counts=(3, 3)"),
    "face as text": (lambda: L.face_walls(np.zeros((1, 3)), R, "side"), "face='side'"),
    "layers axis": (lambda: L.layers(np.zeros((2, 3)), 3, R), "axis=3"),
}


@pytest.mark.parametrize("case", list(BAD_BUILDER_INPUTS))
def test_bad_builder_input_is_an_input_error_that_names_it(case):
    call, named = BAD_BUILDER_INPUTS[case]
    with pytest.raises(InputError, match=re.escape(named)):
        call()


@pytest.mark.parametrize("params, named", [
    ({"n": 6}, "odd n"), ({"n": 3}, "n=3"), ({"n": float("nan")}, "n="), ({"design_cells": 9}, "design_cells=9"),
    ({"design_cells": -1}, "design_cells=-1"), ({"symmetry": "c6"}, "symmetry='c6'"), ({"t_end": -1.0}, "t_end"),
    ({"intruder": "cheese"}, "intruder"), ({"x0": 2.0}, "x0"),
])
def test_bad_cube_single_intruder_parameters_are_named(params, named):
    with pytest.raises(InputError, match=re.escape(named)):
        build_problem("cube_single_intruder", params)
