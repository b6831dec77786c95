"""Design parametrisation: laws, maps, symmetry, constraints (issue 4)."""
import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference, fd_derivative
from topopt_gran.design import (
    SRV, X_MIN, DesignMap, MaterialLaw, ModulusLaw, Parametrisation, Penalty, ThreePhase, TwoPhase,
    Volume, greyness, local_frequency_ratio, mirror_pairs, parametrise, srv_constraints,
)
from topopt_gran.errors import InputError
from topopt_gran.model.materials import MATERIALS
from topopt_gran.model.scene import ParticleProps, scene_from_layout

GRID = np.concatenate([[X_MIN], np.linspace(0.01, 0.99, 9), [0.999, 1.0]])


def fd_field(fun, fields, name, rel=1e-4):
    """Elementwise finite difference of ``fun(fields)`` (dict of arrays) in field ``name``:
    central inside (X_MIN, 1), second-order one-sided at X_MIN (forward) and 1 (backward)."""
    v = fields[name]
    # relative step, also small near 1 so that (1 - phi)^p terms stay resolved
    h = rel * np.where((v > X_MIN) & (v < 1.0), np.minimum(v, 1.0 - v), v)
    out = {}
    def at(shift):
        f = dict(fields)
        f[name] = v + shift
        return fun(f)
    fwd = v <= X_MIN
    bwd = v >= 1.0
    s = np.where(fwd, 1.0, np.where(bwd, -1.0, 0.0))
    central = s == 0
    hc = np.where(central, h, 0.0)  # never step outside [X_MIN, 1]
    p1, m1 = at(hc), at(-hc)
    o1, o2 = at(s * h), at(2 * s * h)
    f0 = fun(fields)
    for k in f0:
        c = (p1[k] - m1[k]) / (2 * np.where(central, h, 1.0))
        one = s * (-3 * f0[k] + 4 * o1[k] - o2[k]) / (2 * h)
        out[k] = np.where(central, c, one)
    return out, h


def law_cases():
    xi, phi = np.meshgrid(GRID, GRID, indexing="ij")
    xi, phi = xi.ravel(), phi.ravel()
    yield "two-phase", TwoPhase("tc"), dict(xi=GRID.copy())
    yield "two-phase p=q=2", TwoPhase("brass", p=2, q=2), dict(xi=GRID.copy())
    yield "three-phase", ThreePhase("steel", "brass"), dict(xi=xi, phi=phi)
    yield "three-phase p=2.5", ThreePhase("tc", "ptfe", p=2.5, q=1.5), dict(xi=xi, phi=phi)
    yield "material", MaterialLaw("steel", "ptfe"), dict(phi=GRID.copy())
    yield "modulus", ModulusLaw("steel", "ptfe"), dict(e=GRID.copy())


@pytest.mark.parametrize("name,law,fields", list(law_cases()), ids=[c[0] for c in law_cases()])
def test_law_derivative_matches_fd(name, law, fields):
    g = law.grad(fields)
    val = law(fields)
    assert set(g) == {"E", "nu", "rho"}
    for f in law.fields:
        fd, h = fd_field(law, fields, f)
        for prop in ("E", "nu", "rho"):
            exact = np.broadcast_to(g[prop][f], fields[f].shape)
            scale = max(np.abs(g[prop][fl]).max() for fl in law.fields)
            # FD round-off is ~eps |prop| / h; allow 100 times that
            tol = 1e-6 * np.abs(fd[prop]) + 1e-8 * scale + 100 * 2.2e-16 * np.abs(val[prop]) / h
            bad = np.abs(exact - fd[prop]) > tol
            assert not bad.any(), (f"{name}: d{prop}/d{f} at {f}={fields[f][bad][:3]}: "
                                   f"{exact[bad][:3]} vs FD {fd[prop][bad][:3]}")


def test_three_phase_with_phi_one_is_two_phase():
    for A, B, p, q in [("tc", "brass", 3, 1), ("steel", "ptfe", 2.5, 1.5)]:
        two, three = TwoPhase(A, p=p, q=q), ThreePhase(A, B, p=p, q=q)
        a = two(dict(xi=GRID))
        b = three(dict(xi=GRID, phi=np.ones_like(GRID)))
        for k in ("E", "nu", "rho"):
            np.testing.assert_allclose(b[k], a[k], rtol=1e-14, atol=0)
        ga, gb = two.grad(dict(xi=GRID)), three.grad(dict(xi=GRID, phi=np.ones_like(GRID)))
        np.testing.assert_allclose(gb["E"]["xi"], ga["E"]["xi"], rtol=1e-13)
        np.testing.assert_allclose(gb["rho"]["xi"], ga["rho"]["xi"], rtol=1e-14)


@pytest.mark.parametrize("A,B", [("steel", "brass"), ("tc", "ptfe"), ("steel", "ptfe")])
def test_pure_phases_reproduce_material_table(A, B):
    one, zero = np.ones(1), np.zeros(1)
    cases = [
        (ThreePhase(A, B)(dict(xi=one, phi=one)), A),
        (ThreePhase(A, B)(dict(xi=one, phi=zero)), B),
        (MaterialLaw(A, B)(dict(phi=one)), A),
        (MaterialLaw(A, B)(dict(phi=zero)), B),
        (ModulusLaw(A, B)(dict(e=one)), A),
        (ModulusLaw(A, B)(dict(e=zero)), B),
        (TwoPhase(A)(dict(xi=one)), A),
    ]
    for got, mat in cases:
        m = MATERIALS[mat]
        for k in ("E", "nu", "rho"):
            np.testing.assert_allclose(got[k], getattr(m, k), rtol=1e-14, atol=0, err_msg=f"{mat} {k}")


def test_per_entity_materials():
    law = TwoPhase(["tc", "brass", "tc"])
    out = law(dict(xi=np.array([1.0, 1.0, 0.5])))
    np.testing.assert_allclose(out["E"], [400e9, 103e9, 400e9 * 0.125])
    np.testing.assert_allclose(out["nu"], [0.28, 0.37, 0.28])


def test_modulus_law_inverse_and_linearity():
    law = ModulusLaw("steel", "ptfe")
    e = law.e_of_E(193e9 / 4)
    assert 0 < e < 1
    out = law(dict(e=np.array([e])))
    np.testing.assert_allclose(out["E"], 193e9 / 4, rtol=1e-14)
    # rho is linear in E: the mid-modulus design has the mid density
    mid = law(dict(e=np.array([0.5])))
    np.testing.assert_allclose(mid["rho"], (8000 + 2200) / 2, rtol=1e-14)


def test_default_exponents_keep_voids_slow():
    """sqrt(E/rho) of a near-void intruder must not exceed that of a full one."""
    for law, void, full in [
        (TwoPhase("tc"), dict(xi=np.array([X_MIN])), dict(xi=np.array([1.0]))),
        (ThreePhase("steel", "brass"), dict(xi=np.full(2, X_MIN), phi=np.array([X_MIN, 1.0])),
         dict(xi=np.ones(2), phi=np.array([X_MIN, 1.0]))),
    ]:
        assert np.all(local_frequency_ratio(law, void, full) <= 1.0)
    # and the opposite choice (q > p) does create a fast void mode: the check can fail
    assert local_frequency_ratio(TwoPhase("tc", p=1, q=3), dict(xi=np.array([X_MIN])),
                                 dict(xi=np.array([1.0])))[0] > 10


def test_exponent_validation():
    with pytest.raises(InputError, match="p="):
        ThreePhase(p=0.5)
    with pytest.raises(InputError, match="q="):
        TwoPhase(q=float("nan"))


# --------------------------------------------------------------------------- maps
def mirrored_points(rng, y0=0.3):
    """Points symmetric about y = y0: pairs plus some on the axis, shuffled."""
    upper = rng.uniform(size=(7, 2)) + [0.0, y0 + 0.05]
    lower = upper * [1, -1] + [0, 2 * y0]
    axis = np.column_stack([rng.uniform(size=3), np.full(3, y0)])
    X = np.vstack([upper, lower, axis])
    perm = rng.permutation(len(X))
    return X[perm], y0


def test_mirror_pairs_on_symmetric_set():
    rng = np.random.default_rng(1)
    X, y0 = mirrored_points(rng)
    pairs = mirror_pairs(X, axis=1, center=y0)
    assert pairs.shape == (7, 2)
    np.testing.assert_allclose(X[pairs[:, 0], 0], X[pairs[:, 1], 0])
    np.testing.assert_allclose(X[pairs[:, 0], 1] + X[pairs[:, 1], 1], 2 * y0)
    on_axis = np.setdiff1d(np.arange(len(X)), pairs.ravel())
    np.testing.assert_allclose(X[on_axis, 1], y0)


def test_mirror_pairs_errors_on_asymmetric_set():
    rng = np.random.default_rng(2)
    X, y0 = mirrored_points(rng)
    X[4, 0] += 1e-4
    with pytest.raises(InputError, match="point 4 .* no mirror image"):
        mirror_pairs(X, axis=1, center=y0)
    with pytest.raises(InputError, match="no mirror image"):
        mirror_pairs(X, axis=1, center=y0 + 0.01)


def random_map(rng, n=15, fields=("xi", "phi")):
    X, y0 = mirrored_points(rng)
    n = len(X)
    design = np.ones(n, dtype=bool)
    pairs = mirror_pairs(X, axis=1, center=y0)
    design[pairs[0]] = False  # one fixed pair
    on_axis = np.setdiff1d(np.arange(n), pairs.ravel())
    design[on_axis[0]] = False
    m = DesignMap.build(n, fields, design=design, pairs=pairs,
                        fixed={f: 0.7 for f in fields}, ranges={"phi": (0.0, 1.0)})
    return m, pairs, design


def test_map_structure_symmetry_and_fixed_values():
    rng = np.random.default_rng(3)
    m, pairs, design = random_map(rng)
    # 17 entities: 7 pairs (one fixed) + 3 on axis (one fixed) -> 6 + 2 groups per field
    assert m.n_groups == 8 and m.n_var == 16
    x = rng.uniform(X_MIN, 1, m.n_var)
    f = m(x)
    for a, b in pairs:
        assert f["xi"][a] == f["xi"][b] and f["phi"][a] == f["phi"][b]
    np.testing.assert_array_equal(f["xi"][~design], 0.7)
    np.testing.assert_array_equal(m.designed("xi"), design)
    # ranges: x = x_min -> phi = 0 exactly, x = 1 -> phi = 1
    lo = m(np.full(m.n_var, X_MIN))
    hi = m(np.ones(m.n_var))
    np.testing.assert_allclose(lo["phi"][design], 0.0, atol=1e-16)
    np.testing.assert_allclose(hi["phi"][design], 1.0, rtol=1e-15)
    np.testing.assert_array_equal(lo["xi"][design], X_MIN)
    x0 = m.x_for(dict(xi=0.5, phi=0.25))
    np.testing.assert_allclose(m(x0)["phi"][design], 0.25, rtol=1e-14)


def test_map_transpose_is_adjoint():
    rng = np.random.default_rng(4)
    m, _, _ = random_map(rng)
    x = rng.standard_normal(m.n_var)
    g = {f: rng.standard_normal(m.n_entities) for f in m.fields}
    Px = m(x)
    lhs = sum(np.dot(Px[f] - m.c[f], g[f]) for f in m.fields)  # linear part of the affine map
    rhs = np.dot(x, m.transpose(g))
    assert abs(lhs - rhs) <= 1e-12 * (abs(lhs) + 1)
    # and the transpose is not trivially zero or the identity
    assert np.linalg.norm(m.transpose(g)) > 0


def test_map_errors():
    with pytest.raises(InputError, match="fixed value of field 'xi'"):
        DesignMap.build(4, design=np.array([True, True, False, True]))
    with pytest.raises(InputError, match="one is designed and the other fixed"):
        DesignMap.build(4, design=np.array([True, True, False, True]), pairs=[[1, 2]], fixed=dict(xi=1.0))


# --------------------------------------------------------------------------- parametrisation
def small_scene(rng):
    X, y0 = mirrored_points(rng)
    beads = np.column_stack([np.linspace(0, 1, 4), np.full(4, -2.0)])
    Xall = np.vstack([beads, X])
    kind = np.array(["bead"] * 4 + ["intruder"] * len(X), dtype=object)
    sc = scene_from_layout(Xall, 0.01, "steel", kind=kind)
    sc.sites = np.arange(4, len(Xall))
    return sc, y0


def make_param(rng, law=None):
    sc, y0 = small_scene(rng)
    law = law or ThreePhase("tc", "brass")
    return sc, parametrise(sc, law, mirror_y=y0, ranges={"phi": (0.0, 1.0)})


def test_props_and_symmetric_design_gives_symmetric_props():
    rng = np.random.default_rng(5)
    sc, par = make_param(rng)
    x = rng.uniform(X_MIN, 1, par.n_var)
    pr = par.props(x, sc.props)
    np.testing.assert_array_equal(pr.E[:4], sc.props.E[:4])  # beads untouched
    assert np.all(sc.props.E[4:] == MATERIALS["steel"].E)  # base not modified
    pairs = mirror_pairs(sc.X[sc.sites], center=0.3)  # small_scene mirrors about y = 0.3
    for a, b in sc.sites[pairs]:
        for k in ("E", "nu", "rho"):
            assert getattr(pr, k)[a] == getattr(pr, k)[b]
    assert not np.allclose(pr.E[4:], pr.E[4])  # the design actually changed things


@pytest.mark.parametrize("law", [ThreePhase("tc", "brass"), TwoPhase("tc"), ModulusLaw("steel", "ptfe")],
                         ids=["three", "two", "modulus"])
def test_props_grad_to_x_matches_fd(law):
    rng = np.random.default_rng(6)
    sc, par = make_param(rng, law)
    n = sc.n
    w = dict(E=rng.standard_normal(n) / 1e11, rho=rng.standard_normal(n) / 1e4, nu=rng.standard_normal(n))

    def f(x):
        p = par.props(x, sc.props)
        return sum(np.sum(w[k] * getattr(p, k)) for k in w)

    for x in [rng.uniform(0.05, 0.95, par.n_var), np.r_[np.full(par.n_var // 2, X_MIN), np.ones(par.n_var - par.n_var // 2)]]:
        g = par.props_grad_to_x(x, w)
        fd = np.empty(par.n_var)
        for i in range(par.n_var):  # central inside the bounds, one-sided at X_MIN and 1
            fd[i] = fd_derivative(f, x, i, 1e-6, np.full(par.n_var, X_MIN), np.ones(par.n_var))[1]
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_x_validation():
    rng = np.random.default_rng(7)
    sc, par = make_param(rng)
    x = np.full(par.n_var, 0.5)
    with pytest.raises(InputError, match="design variables"):
        par.props(x[:-1], sc.props)
    bad = x.copy()
    bad[2] = np.nan
    with pytest.raises(InputError, match="design variable 2 is nan"):
        par.props(bad, sc.props)
    bad[2] = 0.0
    with pytest.raises(InputError, match=r"design variable 2 = 0\.0 is outside"):
        par.props(bad, sc.props)
    bad[2] = 1.5
    with pytest.raises(InputError, match="outside"):
        par.props_grad_to_x(bad, dict(E=np.zeros(sc.n)))


def test_greyness():
    x = np.array([X_MIN, 1.0, 0.005, 0.995, 0.5, 0.02])
    assert greyness(x, X_MIN, 1.0) == pytest.approx(2 / 6)
    assert greyness(np.array([X_MIN, 1.0]), X_MIN, 1.0) == 0.0


# --------------------------------------------------------------------------- constraints
def fd_grad(fun, x, h=1e-7):
    g = np.empty_like(x)
    for i in range(len(x)):
        g[i] = central_difference(fun, x, i, h)
    return g


def test_constraint_jacobians_match_fd():
    rng = np.random.default_rng(8)
    m, _, _ = random_map(rng)
    x = rng.uniform(0.05, 0.95, m.n_var)
    cons = [Volume(3, m), *srv_constraints(3, m), Volume(2, N=m.n_var), SRV(2, N=m.n_var)]
    for c in cons:
        np.testing.assert_allclose(c.jacobian(x), fd_grad(c.value, x), rtol=1e-6, atol=1e-8, err_msg=c.name)
    pen = Penalty(2.5)
    np.testing.assert_allclose(pen.gradient(x), fd_grad(pen.value, x), rtol=1e-6, atol=1e-10)
    assert pen.value(np.array([0.0, 1.0])) == 0.0


def test_constraint_bounds_and_symmetry_weights():
    rng = np.random.default_rng(9)
    m, pairs, design = random_map(rng)
    N = int(design.sum())
    v, s = srv_constraints(4, m)
    assert v.N == N and v.is_equality
    assert v.upper == pytest.approx(4 + (N - 4) * X_MIN)
    assert s.lower == pytest.approx(0.999 * (4 + (N - 4) / X_MIN)) and s.upper == np.inf
    # a paired variable counts two sites
    x = np.full(m.n_var, X_MIN)
    j = v.jacobian(x)
    assert sorted(set(j[: m.n_groups])) == [1.0, 2.0]
    assert np.all(j[m.n_groups:] == 0)  # phi does not enter the volume


def test_srv_largest_at_01_designs():
    rng = np.random.default_rng(10)
    N, n_max = 30, 6
    v, s = srv_constraints(n_max, N=N)
    x01 = np.full(N, X_MIN)
    x01[rng.choice(N, n_max, replace=False)] = 1.0
    assert v.value(x01) == pytest.approx(v.upper, rel=1e-14)
    assert s.value(x01) >= s.lower and s.violation(x01) == 0.0
    target = v.upper
    for _ in range(200):
        x = rng.uniform(X_MIN, 1, N)
        for _ in range(100):  # rescale to the same sum, staying inside the bounds
            x = np.clip(X_MIN + (x - X_MIN) * (target - N * X_MIN) / (x.sum() - N * X_MIN), X_MIN, 1)
        assert x.sum() == pytest.approx(target, rel=1e-9)
        if greyness(x, X_MIN, 1.0) > 0:
            assert s.value(x) < s.value(x01)
            assert s.violation(x) > 0


def test_square_packing_sites_give_190_variables():
    """20 x 20 packing: 361 sites mirrored about the horizontal centre line -> 190 variables."""
    from topopt_gran.model.lattice import square_site_centre
    from topopt_gran.model.materials import BEAD_RADIUS as R
    X = np.array([square_site_centre(r, c) for r in range(19) for c in range(19)])
    y0 = 0.5 * (X[:, 1].min() + X[:, 1].max())
    pairs = mirror_pairs(X, axis=1, center=y0)
    m = DesignMap.build(len(X), ("xi",), pairs=pairs)
    assert pairs.shape == (171, 2) and m.n_var == 190
    with pytest.raises(InputError, match="no mirror image"):
        mirror_pairs(X, axis=1, center=y0 + 0.5 * R)  # off by a quarter spacing
