"""The 3-D design problems of issue 19, ``cube_dispersion`` and ``fcc_material``, on small versions:
the adjoint gradient against central differences, the response of a symmetric design is symmetric
under the scene's symmetries (the four-fold rotation about the impact axis and the mirror), the
variable counts are the orbit counts, and bad parameters are named (the bad-value matrix of every
parameter is in tests/test_checks.py)."""
from __future__ import annotations

import re

import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference
from topopt_gran.design import X_MIN
from topopt_gran.errors import InputError
from topopt_gran.model import lattice3d as L
from topopt_gran.model.problem import build_problem
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.solve.simulate import simulate

SMALL = {"cube_dispersion": {"n": 4, "t_end": 1.2e-4}, "fcc_material": {"n": 5, "t_end": 1.2e-4}}


@pytest.mark.parametrize("name", list(SMALL))
def test_adjoint_of_the_3d_problems_matches_central_differences(name):
    rp = ReducedProblem(build_problem(name, SMALL[name]))
    x = np.random.default_rng(3).uniform(0.3, 0.9, rp.param.n_var)
    g = rp.grad(x)
    f = lambda z: rp.evaluate(z)["objective"]  # noqa: E731
    fd = np.array([central_difference(f, x, i, 1e-5) for i in range(len(x))])
    print(name, "adjoint", g, "central differences", fd)
    assert np.abs(g).max() > 0
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def image(op, X):
    """The particle each particle is mapped onto by ``op`` (every particle has one: the scene is symmetric)."""
    d = np.linalg.norm(op(X)[:, None] - X[None], axis=2)
    img = np.argmin(d, axis=1)
    assert d[np.arange(len(X)), img].max() < 1e-9 * np.abs(X).max()
    return img


@pytest.mark.parametrize("name", list(SMALL))
def test_a_symmetric_design_gives_a_response_symmetric_under_rotation_and_mirror(name):
    prob = build_problem(name, SMALL[name])
    rp = ReducedProblem(prob)
    sc = prob.scene
    x = np.random.default_rng(4).uniform(0.2, 1.0, rp.param.n_var)  # one value per orbit: a symmetric design
    t_end = SMALL[name]["t_end"]
    run = simulate(sc, t_end, "newmark", 1e-6, props=rp.props(x), energy_drift=False,
                   observers=[ProbeSignals(np.arange(sc.n), "u", every=120)])
    u = run.outputs[0]["u"][-1]
    axis = sc.X[sc.striker]
    assert np.abs(u).max() > 0 and np.abs(u[:, 1:]).max() > 1e-6 * np.abs(u).max()  # not a 1-D response
    for op in (L.Rotation4(0, tuple(axis)), L.Mirror(1, float(axis[1]))):
        img = image(op, sc.X)
        u_img = op(u + axis) - op(axis[None])[0]  # the displacement field mapped by the operation
        assert np.abs(u_img - u[img]).max() <= 1e-10 * np.abs(u).max()


def test_an_asymmetric_design_breaks_the_symmetry_the_test_above_checks():
    """The check of the test above can fail: one site on, its rotated images off."""
    prob = build_problem("cube_dispersion", {"n": 4, "t_end": 1.2e-4, "symmetry": "none"})
    rp = ReducedProblem(prob)
    sc = prob.scene
    x = np.full(rp.param.n_var, 1e-3)
    x[0] = 1.0
    run = simulate(sc, 1.2e-4, "newmark", 1e-6, props=rp.props(x), energy_drift=False,
                   observers=[ProbeSignals(np.arange(sc.n), "u", every=120)])
    u = run.outputs[0]["u"][-1]
    axis = sc.X[sc.striker]
    op = L.Rotation4(0, tuple(axis))
    u_img = op(u + axis) - op(axis[None])[0]
    assert np.abs(u_img - u[image(op, sc.X)]).max() > 1e-6 * np.abs(u).max()


def orbit_count_d4(m: int) -> int:
    """Orbits of the square group on an m x m grid (m odd, centred): the centre, (m - 1) / 2 rings of
    an axis orbit and a diagonal orbit, and (h (h - 1) / 2) orbits of eight, h = (m - 1) / 2."""
    h = (m - 1) // 2
    return 1 + 2 * h + h * (h - 1) // 2


@pytest.mark.parametrize("n", [4, 6, 10])
def test_cube_dispersion_has_one_variable_per_orbit(n):
    """(n - 1) layers of (n - 1) x (n - 1) sites, centred on the axis: the closed-form orbit counts."""
    m = n - 1
    counts = {"c4_mirror": m * orbit_count_d4(m), "c4": m * (1 + (m * m - 1) // 4), "none": m ** 3}
    for sym, expected in counts.items():
        prob = build_problem("cube_dispersion", {"n": n, "symmetry": sym})
        assert prob.optimization.parametrisation.n_var == expected, (n, sym)
    if n == 10:  # the 729 sites: 135 and 189 variables (docs/three_d.md)
        assert (counts["c4_mirror"], counts["c4"]) == (135, 189)


def test_cube_dispersion_targets_the_far_face_and_budgets_intruders():
    prob = build_problem("cube_dispersion", {"n": 4, "n_max": 5})
    sc = prob.scene
    far = sc.groups["far_face"]
    assert len(far) == 16 and np.allclose(sc.X[far, 0], sc.X[:, 0][np.asarray(sc.kind) == "bead"].max())
    np.testing.assert_array_equal(sc.groups["targets"], np.sort(far))
    spec = prob.optimization
    assert [c.name for c in spec.constraints][:1] == ["volume"] and len(spec.constraints) == 2
    N = 27  # the start is the uniform design on the volume budget
    np.testing.assert_allclose(spec.x0, (5 + (N - 5) * X_MIN) / N, rtol=1e-15)


@pytest.mark.parametrize("n, K", [(10, 3), (8, 2), (6, 2)])
def test_cube_dispersion_educated_guess_is_a_symmetric_pyramid_pointing_at_the_striker(n, K):
    prob = build_problem("cube_dispersion", {"n": n, "guess_k": K})
    sc = prob.scene
    idx = sc.groups["educated_guess"]
    X, axis = sc.X[idx], sc.X[sc.striker]
    assert len(idx) == 8 * K - 2
    for op in (L.Rotation4(0, tuple(axis)), L.Mirror(1, float(axis[1]))):  # the guess maps onto itself
        d = np.linalg.norm(op(X)[:, None] - X[None], axis=2)
        assert d.min(axis=1).max() < 1e-9 * np.abs(X).max()
    on_axis = np.linalg.norm(X[:, 1:] - axis[1:], axis=1) < 1e-9
    apex = X[np.argmin(X[:, 0])]
    assert on_axis[np.argmin(X[:, 0])] and np.sum(np.isclose(X[:, 0], apex[0])) == 1  # one apex, on the axis
    assert apex[0] > axis[0]  # in front of the striker
    assert on_axis.sum() == 2  # the apex and the centre of the back side
    spec = prob.optimization
    x = spec.benchmarks[f"educated guess ({8 * K - 2})"]
    placed = sc.sites[spec.parametrisation.map.P["xi"] @ x > 0.5]  # the design holds exactly these sites
    np.testing.assert_array_equal(np.sort(placed), np.sort(idx))
    assert set(np.unique(x)) <= {1.0, X_MIN}


def test_fcc_material_centre_is_the_centre_bead_and_its_12_neighbours():
    prob = build_problem("fcc_material", {"n": 5, "target": "centre"})
    sc = prob.scene
    c = sc.groups["centre"]
    assert len(c) == 13
    mid = sc.X[c].mean(axis=0)
    d = np.sort(np.linalg.norm(sc.X[c] - mid, axis=1))
    R = sc.props.R[c[0]]
    assert d[0] < 1e-12 and np.allclose(d[1:], 2 * R, rtol=1e-12)  # the 12 touching neighbours


@pytest.mark.parametrize("name, params, named", [
    ("cube_dispersion", {"n": 5}, "even n"), ("cube_dispersion", {"n": 2}, "n=2"),
    ("cube_dispersion", {"n": 4, "n_max": 28}, "n_max=28"), ("cube_dispersion", {"symmetry": "c6"}, "symmetry"),
    ("cube_dispersion", {"x0": 2.0}, "x0"), ("cube_dispersion", {"t_end": float("nan")}, "t_end"),
    ("fcc_material", {"n": 7}, "n = 1 (mod 4)"), ("fcc_material", {"n": 1}, "n=1"),
    ("fcc_material", {"target": "edge"}, "target"), ("fcc_material", {"E0_ratio": -1.0}, "E0_ratio"),
])
def test_bad_3d_problem_parameters_are_named(name, params, named):
    with pytest.raises(InputError, match=re.escape(named)):
        build_problem(name, params)


@pytest.mark.parametrize("name, sets", [("cube_dispersion", ["n=4", "t_end=1e-4"]),
                                        ("fcc_material", ["n=5", "t_end=1e-4", "target=centre"])])
def test_simulate_a_3d_design_problem_from_the_cli(name, sets, tmp_path):
    import json

    from helpers import cli

    args = ["simulate", name, "--json", str(tmp_path / "s.json"), "--quiet"]
    for s in sets:
        args += ["--set", s]
    rc, err = cli(args)
    assert rc == 0, err
    out = json.loads((tmp_path / "s.json").read_text())
    assert out["problem"] == name and out["steps"] == 100
    assert 0 < out["objective"] < np.inf and out["peak"] > 0  # the start design's objective and peak


@pytest.mark.slow  # ~20 s: the post-processing runs over 2 t_end and the 3-D picture
def test_optimize_cube_dispersion_from_the_cli_keeps_the_intruder_budget(tmp_path):
    import json

    from helpers import cli

    out = tmp_path / "opt"
    rc, err = cli(["optimize", "cube_dispersion", "--set", "n=4", "--set", "t_end=2e-4", "--set", "n_max=4",
                   "--max-iter", "3", "--out", str(out), "--quiet"])
    assert rc == 0, err
    result = json.loads((out / "result.json").read_text())
    assert result["n_intruders"] == 4 and len(result["x"]) == 9 and (out / "design.png").is_file()
    assert result["peak"] < result["benchmarks_peak"]["no intruders"]
