"""The element contract: every registered element type's derivatives against central differences;
velocity-dependent elements (dashpot, damper) with their adjoint terms, stability from each
element's own tangent, elements of the user's own.

``test_element_derivatives`` (scikit-fem's TestDerivatives) runs over the element registry, so a
new element type is checked by registering it. The dashpot's adjoint is checked against central
differences on a precompressed chain whose contacts stay closed (so the dashpots stay active and
f is smooth), for every integrator; its energy loss against the closed-form coefficient of
restitution of a linear spring-dashpot collision, and with Hertz's law against an independent
high-accuracy ODE integration.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference
from topopt_gran.model import lattice
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.model.element import (ElementGroup, ElementType, element_types, get_element_type,
                                      load_element_file)
from topopt_gran.model.scene import ParticleProps
from topopt_gran.solve.observers import Observer, ProbeSignals
from topopt_gran.model.problem import Problem, build_problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
LINEAR_SPRING = ROOT / "examples" / "linear_spring.py"
DT = {"newmark": 2e-6, "verlet": 1e-7, "rk4": 2e-7}
PRECOMPRESSION = 4e-6


class MinCompression(Observer):
    """Smallest compression of the Hertz contacts over the run (the dashpots stay active)."""

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.min = np.inf

    def record(self, n, state):
        bg = self.system.group("contacts")
        self.min = min(self.min, float(bg.etype.delta(self.system.as_points(state.u), self.system.X, bg.group).min()))

    def result(self):
        return {"min_delta": self.min}


def damped_chain(c_dashpot=50.0, c_damper=20.0):
    """6 precompressed beads against a wall, a dashpot in every bead-bead contact, dampers on
    beads 1 and 4; a two-phase design per bead (mass and stiffness)."""
    lay = lattice.chain_layout(6)
    s = lattice.place_striker(lay, [0])
    sc = lattice.build_scene(lay, {"end": lattice.bounding_walls_square(lay, range(6))["right"]})
    for g in sc.elements.values():
        g.data["delta0"] = np.full(len(g), PRECOMPRESSION)
    sc.velocity0[s, 0] = 0.01
    if c_dashpot:
        lattice.add_dashpots(sc, c_dashpot)
    if c_damper:
        lattice.add_dampers(sc, [1, 4], c_damper)
    return sc, parametrise(sc, TwoPhase("steel", p=3, q=1))


def reduced(scene, param, integrator, t_end=1.5e-4):
    far = np.array([5])

    def objective():
        return NestedPNorm([Target(ParticleEnergy(far), 1.0)], S=8, T=8, time="integral")

    x0 = np.random.default_rng(3).uniform(0.4, 0.9, param.n_var)
    spec = OptimizationSpec(param, objective, x0=x0, integrator=integrator, dt=DT[integrator], history="store")
    return ReducedProblem(Problem("damped", scene, t_end, optimization=spec))


# ------------------------------------------------------------------ every registered type's derivatives
def registered_element_types() -> list[str]:
    """The registry (built-in types, installed plugins) plus the user type of examples/."""
    load_element_file(LINEAR_SPRING)
    return sorted(element_types())


def _unit(rng, shape):
    x = rng.normal(size=shape)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


#: displacement scales of the sample states: every built-in contact compressed (its delta0 and
#: R_i + R_j >= 0.2 against relative motions ~0.03), or some apart (motions ~0.2)
MOTION = {"compressed": 0.02, "mixed": 0.15}


def element_sample(etype: ElementType, dim: int, motion: float, n_el: int = 6, seed: int = 0) -> dict:
    """``n_el`` elements of ``etype``, each on nodes of its own: a type's static data from its
    ``data_shapes`` (vectors unit, scalars in [0.2, 0.4]), an element's nodes 0.2 apart,
    displacements ~``motion``, velocities ~1 (no element within the differences' step of a kink:
    the seed is fixed)."""
    rng = np.random.default_rng(seed)
    k = etype.n_nodes
    n = n_el * k
    offsets = 0.2 * _unit(rng, (n_el, k, dim)) * (np.arange(k) > 0)[None, :, None]
    X = (rng.normal(size=(n_el, 1, dim)) + offsets).reshape(n, dim)
    data = {}
    for key, shape in etype.data_shapes.items():
        trail = tuple(dim if s == "d" else s for s in shape)
        data[key] = _unit(rng, (n_el,) + trail) if trail == (dim,) else rng.uniform(0.2, 0.4, (n_el,) + trail)
    group = ElementGroup(etype.name, np.arange(n).reshape(n_el, k), data)
    props = ParticleProps(*(rng.uniform(0.2, 0.4, n) for _ in range(4)))
    return {"group": group, "X": X, "props": props, "params": etype.parameters(group, props),
            "u": motion * rng.normal(size=(n, dim)), "v": rng.normal(size=(n, dim))}


def _provided(method, *args):
    """``method(*args)``, or None where the type does not provide it (NotImplementedError)."""
    try:
        return method(*args)
    except NotImplementedError:
        return None


def fd_local(f, x, h):
    """Central differences of ``f`` (values with a leading element axis) with respect to every
    column of ``x`` ``(n_el, ncol)``, all elements at once (each element has variables of its
    own): ``f(x).shape + (ncol,)``."""
    return np.stack([central_difference(f, x, (slice(None), a), h) for a in range(x.shape[1])], axis=-1)


def assert_derivative(analytic, fd, what):
    if analytic is None:  # not provided by this type
        return
    scale = max(np.abs(fd).max(initial=0.0), np.abs(analytic).max(initial=0.0), 1e-300)
    np.testing.assert_allclose(analytic, fd, rtol=1e-6, atol=1e-7 * scale, err_msg=what)


@pytest.mark.parametrize("state", sorted(MOTION))
@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("kind", registered_element_types())
def test_element_derivatives(kind, dim, state):
    """Force = dphi/du, tangent = dS/du, the scalar force's gradient, the parameter derivatives
    (and d param / d prop), and for velocity-dependent types C = dD/dv, dD/du, dD/dp, all by
    central differences; and the accumulating kernels equal their local definitions."""
    et = get_element_type(kind)
    smp = element_sample(et, dim, MOTION[state])
    g, X, p, u, v = (smp[k] for k in ("group", "X", "params", "u", "v"))
    loaded = et.damping_force(u, v, X, g, p) if et.velocity_dependent else et.local_force(u, X, g, p)
    assert np.abs(loaded).max() > 0, "the sample state loads the elements"
    assert_state_derivatives(et, smp)
    assert_parameter_derivatives(et, smp)
    if et.velocity_dependent:
        assert_damping_derivatives(et, smp)
    assert_kernels_match_their_definitions(et, smp)


H = 1e-6  # the differences' step in u and v (the sample's lengths are ~0.2)


def _local_rows(smp, field):
    """``field`` ``(n, d)`` as element-local dof rows ``(n_el, nd)`` (each element has nodes of its
    own), and the map back."""
    x = smp[field]
    return x.reshape(len(smp["group"]), -1), lambda rows: rows.reshape(x.shape)


def assert_state_derivatives(et, smp):
    g, X, p, u = (smp[k] for k in ("group", "X", "params", "u"))
    ul, at = _local_rows(smp, "u")
    assert_derivative(et.local_force(u, X, g, p), fd_local(lambda x: et.energy(at(x), X, g, p), ul, H), "S = dphi/du")
    assert_derivative(et.local_stiffness(u, X, g, p),
                      fd_local(lambda x: et.local_force(at(x), X, g, p), ul, H), "K = dS/du")
    assert_derivative(_provided(et.force_magnitude_grad, u, X, g, p),
                      fd_local(lambda x: et.force_magnitude(at(x), X, g, p), ul, H), "dF/du")


def assert_parameter_derivatives(et, smp):
    """d(phi, S, F)/dp, and dp/dprop of every node for each property the parameters depend on."""
    g, X, props, p, u = (smp[k] for k in ("group", "X", "props", "params", "u"))
    hp = H * np.abs(p).max(initial=1.0)
    for what, f, grad in (("dphi/dp", et.energy, et.energy_param_grad), ("dS/dp", et.local_force, et.force_param_grad),
                          ("dF/dp", et.force_magnitude, et.force_magnitude_param_grad)):
        analytic = _provided(grad, u, X, g, p)  # (n_el, n_par, ...): the parameter axis last, as fd_local's
        assert_derivative(None if analytic is None else np.moveaxis(analytic, 1, -1),
                          fd_local(lambda q, f=f: f(u, X, g, q), p, hp), what)
    for prop, analytic in et.param_prop_grad(g, props).items():  # (n_el, n_par, k)

        def params_at(x, prop=prop):
            return et.parameters(g, ParticleProps(**{**vars(props), prop: x.ravel()}))

        base = getattr(props, prop).reshape(len(g), -1)
        assert_derivative(analytic, fd_local(params_at, base, H * np.abs(base).max()), f"dp/d{prop}")


def assert_damping_derivatives(et, smp):
    g, X, p, u, v = (smp[k] for k in ("group", "X", "params", "u", "v"))
    (ul, at), (vl, _) = _local_rows(smp, "u"), _local_rows(smp, "v")
    assert_derivative(et.local_damping(u, v, X, g, p),
                      fd_local(lambda x: et.damping_force(u, at(x), X, g, p), vl, H), "C = dD/dv")
    assert_derivative(et.damping_stiffness(u, v, X, g, p),
                      fd_local(lambda x: et.damping_force(at(x), v, X, g, p), ul, H), "dD/du")
    assert_derivative(np.moveaxis(et.damping_param_grad(u, v, X, g, p), 1, -1),
                      fd_local(lambda q: et.damping_force(u, v, X, g, q), p, H * np.abs(p).max(initial=1.0)),
                      "dD/dp")


def _same(got, ref, what):
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max(initial=0.0), err_msg=what)


def _accumulated(method, et, *args):
    """``(returned, out)`` of an accumulating kernel ``method(et, *args, out)`` from zeros."""
    out = np.zeros_like(args[0])
    return method(et, *args, out), out


def assert_kernels_match_their_definitions(et, smp):
    """A type's own (fused) kernels give what the contract's defaults compute from its local
    force, tangent and parameter derivatives (checked above by central differences)."""
    g, X, p, u, v = (smp[k] for k in ("group", "X", "params", "u", "v"))
    rng = np.random.default_rng(1)
    w_el, lam = rng.normal(size=len(g)), rng.normal(size=u.shape)
    pe, out = _accumulated(type(et).add_force, et, u, X, g, p)
    _same(out, _accumulated(ElementType.add_force, et, u, X, g, p)[1], "add_force")
    assert pe == pytest.approx(et.energy(u, X, g, p).sum(), rel=1e-12, abs=1e-300)
    for name in ("energy_vjp", "stiffness_product", "adjoint_products"):
        args = (u, X, g, p, w_el if name == "energy_vjp" else lam)
        (mine, mine_out), (ref, ref_out) = (_accumulated(m, et, *args)
                                            for m in (getattr(type(et), name), getattr(ElementType, name)))
        _same(mine_out, ref_out, name)
        if ref is not None:
            _same(mine, ref, name + " (parameters)")
    _same(et.force_param_vjp(u, X, g, p, lam), ElementType.force_param_vjp(et, u, X, g, p, lam), "force_param_vjp")
    if et.velocity_dependent:
        power, out = _accumulated(type(et).add_damping_force, et, u, v, X, g, p)
        ref_power, ref = _accumulated(ElementType.add_damping_force, et, u, v, X, g, p)
        _same(out, ref, "add_damping_force")
        assert power == pytest.approx(ref_power, rel=1e-12)
        outs = [np.zeros_like(u) for _ in range(4)]
        gp = et.damping_adjoint_products(u, v, X, g, p, lam, outs[0], outs[1])
        gp_ref = ElementType.damping_adjoint_products(et, u, v, X, g, p, lam, outs[2], outs[3])
        for a, b, what in ((outs[0], outs[2], "dD/du^T lam"), (outs[1], outs[3], "C^T lam"), (gp, gp_ref, "dD/dp")):
            _same(a, b, "damping_adjoint_products: " + what)


@pytest.mark.parametrize("integrator", ["newmark", "verlet", "rk4"])
def test_damped_adjoint_matches_central_differences(integrator):
    """Dashpots in every contact and two dampers: the adjoint (with the C^T terms of docs/adjoint.md)
    matches central differences to 1e-6 relative, and without those terms it would not."""
    sc, param = damped_chain()
    rp = reduced(sc, param, integrator)
    obs = MinCompression()
    simulate(rp.scene, rp.t_end, integrator, rp.dt, observers=[obs], props=rp.props(rp.x0), energy_drift=False)
    assert obs.result()["min_delta"] > 0.05 * PRECOMPRESSION  # contacts, hence dashpots, stay closed
    x = rp.x0
    g = rp.grad(x)
    f = lambda z: rp.evaluate(z)["objective"]  # noqa: E731
    worst = 0.0
    for i in np.argsort(-np.abs(g))[:3]:
        d = central_difference(f, x, i, 1e-5)
        assert abs(central_difference(f, x, i, 5e-6) - d) < 1e-7 * abs(d)  # FD itself converged
        worst = max(worst, abs(d - g[i]) / abs(d))
    assert worst <= 1e-6, worst
    # the damping matters to the gradient: the undamped scene's differs by far more than 1e-6
    sc0, param0 = damped_chain(0.0, 0.0)
    g0 = reduced(sc0, param0, integrator).grad(x)
    assert np.abs(g0 - g).max() > 1e-3 * np.abs(g).max()


@pytest.mark.parametrize("integrator", ["newmark", "verlet", "rk4"])
def test_gradient_with_respect_to_the_damping_coefficients(integrator):
    """df/dc of every dashpot and damper (the elements' own parameter) against central differences."""
    from topopt_gran.adjoint.gradient import transient_gradient
    from topopt_gran.solve.assembly import System

    sc, _ = damped_chain()
    t_end = 1.5e-4

    def response():
        return NestedPNorm([Target(ParticleEnergy([5]), 1.0)], S=8, T=8, time="integral")

    res = transient_gradient(sc, response(), t_end, integrator, DT[integrator], history="store")
    names = [bg.name for bg in System(sc).groups]

    def value(group, k, c):
        old = sc.elements[group].data["c"][k]
        sc.elements[group].data["c"][k] = c
        try:
            r = response()
            simulate(sc, t_end, integrator, DT[integrator], observers=[r], energy_drift=False)
            return r.value()
        finally:
            sc.elements[group].data["c"][k] = old

    for group, k in (("dashpots", 2), ("dampers", 1)):
        c = sc.elements[group].data["c"][k]
        h = 1e-4 * c
        fd = central_difference(lambda cs: value(group, k, cs[0]), np.array([c]), 0, h)
        adj = res.sensitivity.g_params[names.index(group)][k, 0]
        assert adj == pytest.approx(fd, rel=1e-6), (group, adj, fd)


# ------------------------------------------------------------------ restitution
def linear_spring_problem(c, k=3e7, v0=0.2, t_end=1e-4):
    load_element_file(ROOT / "examples" / "linear_spring.py")
    return build_problem(str(ROOT / "examples" / "linear_spring.py"), {"k": k, "c": c, "v0": v0, "t_end": t_end})


@pytest.mark.parametrize("c", [20.0, 100.0, 400.0])
def test_linear_spring_dashpot_collision_matches_the_closed_form_restitution(c):
    """Two beads, a linear contact spring k and the dashpot c in parallel: e = exp(-zeta pi /
    sqrt(1 - zeta^2)), zeta = c / (2 sqrt(k m_eff)) (the contact ends when the compression returns
    to zero); the energy the dashpot took out is (1 - e^2) of the relative kinetic energy. The
    dashpot switches on and off with the contact inside a step: a first-order error ~ c dt / m_eff
    (6e-5 of e at zeta = 0.3, dt = 1e-8 s), hence 1e-4."""
    from topopt_gran.studies.forward import run_problem

    prob = linear_spring_problem(c)
    out = run_problem(prob, integrator="verlet", dt=1e-8)
    e, closed = out["restitution"], out["restitution_closed_form"]
    assert 0.0 < closed < 1.0 and e == pytest.approx(closed, rel=1e-4), (e, closed)
    m_eff = 1.0 / np.sum(1.0 / prob.scene.props.mass)
    assert out["dissipated_energy"] == pytest.approx((1 - closed**2) * 0.5 * m_eff * 0.2**2, rel=2e-4)
    assert out["energy_drift"] < 1e-6  # kinetic + dissipated = the initial energy


@pytest.mark.parametrize("c", [5.0, 50.0])
def test_hertz_dashpot_collision_matches_an_ode_integration(c):
    """Hertz contact + dashpot: no closed form (the stiffness varies with the compression), so the
    simulated restitution is compared with an independent ODE integration of the two-body collision
    (analysis/restitution.py; docs/elements.md quotes these numbers)."""
    from topopt_gran.analysis.restitution import collision_restitution

    r = collision_restitution(c=c)
    assert r["restitution_ode"] < 1 - 1e-3
    assert r["restitution"] == pytest.approx(r["restitution_ode"], rel=2e-5)
    assert r["dissipated_energy"] == pytest.approx(r["dissipated_energy_ode"], rel=1e-3)


def test_restitution_closed_form_and_its_domain():
    from topopt_gran.analysis.restitution import hertz_dashpot_restitution_ode, linear_dashpot_restitution

    assert linear_dashpot_restitution(1e7, 0.0, 0.01) == 1.0
    with pytest.raises(ValueError, match="underdamped"):
        linear_dashpot_restitution(1e7, 1e5, 0.01)
    # the ODE reference reproduces the closed form when its law is linear: a sanity check of the reference
    k, m, c = 3e7, 0.0145, 100.0
    from scipy.integrate import solve_ivp

    sol = solve_ivp(lambda t, y: [y[1], (-k * max(y[0], 0) - c * y[1]) / m], (0, 1), [0, 0.2], method="DOP853",
                    rtol=1e-12, atol=1e-22, events=lambda t, y: y[0] if t > 0 else 1.0)
    assert -sol.y_events[0][-1][1] / 0.2 == pytest.approx(linear_dashpot_restitution(k, c, m), rel=1e-9)
    assert hertz_dashpot_restitution_ode(1e10, m, 0.0, 0.2) == pytest.approx(1.0, abs=1e-9)


# ------------------------------------------------------------------ stability from the element's own tangent
def test_a_user_element_runs_with_every_integrator_and_its_stability_limit_is_its_own():
    """Was: verlet and rk4 died in stability.py ('LinearSpring' object has no attribute
    'gap_gradient') and took any first parameter for a Hertz prefactor. Now the estimate asks the
    element for its tangent: two beads on a spring k, omega_max = sqrt(2 k / m) exactly."""
    import math

    from topopt_gran.errors import InstabilityError
    from topopt_gran.studies.forward import run_problem
    from topopt_gran.solve.stability import explicit_dt_limit

    prob = linear_spring_problem(0.0)
    m = prob.scene.props.mass[0]
    for integrator in ("verlet", "rk4", "newmark"):
        out = run_problem(prob, integrator=integrator, dt=2e-8 if integrator != "newmark" else 1e-7)
        assert out["restitution"] == pytest.approx(1.0, abs=1e-5), integrator  # elastic, energy conserved
    est = explicit_dt_limit(prob.scene, "verlet")
    assert est.omega_max == pytest.approx(math.sqrt(2 * 3e7 / m), rel=1e-12)
    assert est.stiffest["k"] == pytest.approx(3e7, rel=1e-12) and est.stiffest["delta_max"] is None
    with pytest.raises(InstabilityError, match="stability limit"):
        simulate(prob.scene, 1e-4, "verlet", 1.5 * est.dt_crit)


@pytest.mark.parametrize("geometry,walls", [("linearised", False), ("linearised", True), ("exact", False)])
def test_default_peak_tangent_search_finds_the_hertz_closed_form(geometry, walls):
    """The contract's default (a search over the element's own energy and tangent) gives what the
    Hertz types compute in closed form."""
    from topopt_gran.solve.assembly import System
    from topopt_gran.model.element import ElementType

    sc = build_problem("chain_1d", {"n": 5, "geometry": geometry, "walls": walls}).scene
    for bg in System(sc).groups:
        E = np.geomspace(1e-9, 1e-3, len(bg.group))
        closed = bg.etype.peak_tangent(bg.group, bg.params, sc.X, E)
        search = ElementType.peak_tangent(bg.etype, bg.group, bg.params, sc.X, E)
        assert np.abs(closed).max() > 0
        np.testing.assert_allclose(search, closed, rtol=1e-8, atol=1e-10 * np.abs(closed).max())


def test_rk4_limit_with_damping_and_verlet_limit_without_it():
    """A free bead on a strong damper: RK4 is explicit in C (the real eigenvalue -c/m must stay in its
    region, which ends at -2.785), Verlet treats C implicitly (no limit from it)."""
    from topopt_gran.errors import InstabilityError
    from topopt_gran.solve.stability import RK4_LEFT_RADIUS, explicit_dt_limit, rk4_left_radius

    assert rk4_left_radius() == pytest.approx(RK4_LEFT_RADIUS, abs=1e-4) and RK4_LEFT_RADIUS < 2.785
    sc = lattice.build_scene(lattice.chain_layout(1))
    sc.velocity0[0, 0] = 0.3
    m = sc.props.mass[0]
    rate = 1e5  # c / m, 1/s
    lattice.add_dampers(sc, [0], rate * m)
    est = explicit_dt_limit(sc, "rk4")
    assert est.damping_rate == pytest.approx(rate) and est.dt_crit == pytest.approx(RK4_LEFT_RADIUS / rate)
    ok = simulate(sc, 200 * est.dt_crit, "rk4", 0.95 * est.dt_crit, observers=[ProbeSignals([0], "v")],
                  energy_drift=False)
    assert abs(ok.outputs[0]["v"][-1, 0, 0]) < 0.3 * 1e-3  # decayed
    with pytest.raises(InstabilityError, match="damping rate"):
        simulate(sc, 1e-4, "rk4", 1.1 * est.dt_crit)
    # and the estimate was right to refuse: past -2.785 on the real axis RK4 amplifies
    bad = simulate(sc, 100 * 3.0 / rate, "rk4", 3.0 / rate, stability_check="off",
                   observers=[ProbeSignals([0], "v")], energy_drift=False)
    assert abs(bad.outputs[0]["v"][-1, 0, 0]) > 1e10
    assert explicit_dt_limit(sc, "verlet").dt_crit == float("inf")  # no stiffness, implicit damping
    over = simulate(sc, 1e-3, "verlet", 10.0 / rate, observers=[ProbeSignals([0], "v")], energy_drift=False)
    # v_{n+1} = v_n (1 - z/2) / (1 + z/2), z = c dt / m = 10: |ratio| = 2/3, it decays, never amplifies
    assert over.outputs[0]["v"][-1, 0, 0] == pytest.approx(0.3 * (-2 / 3) ** 10, rel=1e-9)


# ------------------------------------------------------------------ elements of your own, and bad input
def test_registering_element_types_refuses_what_would_go_wrong_silently(tmp_path):
    from topopt_gran.model.element import ElementType, get_element_type, register
    from topopt_gran.errors import InputError

    class Impostor(ElementType):
        name = "hertz_sphere"

    with pytest.raises(InputError, match="'hertz_sphere' is taken by .*give .*Impostor another name"):
        register(Impostor())
    assert type(get_element_type("hertz_sphere")).__name__ == "HertzSphere"  # not replaced

    class Nameless(ElementType):
        pass

    with pytest.raises(InputError, match="has no name"):
        register(Nameless())
    with pytest.raises(InputError, match="instance of a topopt_gran.model.element.ElementType"):
        register(object())
    with pytest.raises(InputError, match="unknown element type 'nope'; known: .*dashpot.*entry point"):
        get_element_type("nope")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(InputError, match="registered no element type"):
        load_element_file(tmp_path / "empty.py")
    with pytest.raises(InputError, match="element module file .* does not exist"):
        load_element_file(tmp_path / "missing.py")
    (tmp_path / "broken.py").write_text("import nonexistent_module_xyz\n")
    with pytest.raises(InputError, match="element module .* failed to import: ModuleNotFoundError"):
        load_element_file(tmp_path / "broken.py")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0, "abc", None])
def test_bad_damping_coefficients_are_refused(value):
    from topopt_gran.errors import InputError

    sc = lattice.build_scene(lattice.chain_layout(3))
    with pytest.raises(InputError, match="dashpot coefficient c"):
        lattice.add_dashpots(sc, value)
    with pytest.raises(InputError, match="damper coefficient c"):
        lattice.add_dampers(sc, [0], value)
    # set behind the builder's back: Scene.validate refuses it before any run
    lattice.add_dashpots(sc, 1.0)
    sc.elements["dashpots"].data["c"][1] = -1.0
    with pytest.raises(InputError, match="'dashpots' \\(dashpot\\) data 'c' of element 1 is -1.0; a damping "
                                         "coefficient \\(N s/m\\) must be >= 0"):
        simulate(sc, 1e-5, "newmark")


def test_vtk_writes_every_element_parameter_under_its_name_and_nan_where_absent(tmp_path):
    """Was: design.vtu wrote A = 0 for a user's element type."""
    import meshio

    from topopt_gran.io.vtk import element_type_codes, write_design

    prob = linear_spring_problem(30.0)
    mesh = meshio.read(write_design(tmp_path / "d.vtu", prob.scene))
    lines = {k: v[1] for k, v in mesh.cell_data.items()}
    # line 0: the user's spring (k = 3e7, no A, no c); line 1: the dashpot in parallel (c = 30)
    np.testing.assert_array_equal(lines["k"], [3e7, np.nan])
    np.testing.assert_array_equal(lines["c"], [np.nan, 30.0])
    assert np.isnan(lines["A"]).all()
    codes = element_type_codes()
    np.testing.assert_array_equal(lines["element_type"], [codes["linear_spring"], codes["dashpot"]])
    assert int(mesh.field_data["element_type_code_dashpot"][0]) == codes["dashpot"]


@pytest.mark.parametrize("integrator", ["newmark", "verlet", "rk4"])
def test_damped_checkpointed_gradient_equals_store_all(integrator):
    """The checkpointed history recomputes damped segments with the same steps (bitwise states)."""
    sc, param = damped_chain()
    g = {}
    for hist in ("store", "checkpoint"):
        rp = reduced(sc, param, integrator)
        rp.history = hist
        g[hist] = rp.grad(rp.x0)
    assert np.abs(g["store"] - g["checkpoint"]).max() <= 1e-12 * np.abs(g["store"]).max()


@pytest.mark.parametrize("d", [1, 2, 3, 4])
def test_the_hertz_gaps_written_out_per_dimension_sum_in_the_loops_order(d):
    """``hertz_sphere._gap`` and ``hertz_wall._project`` are written out for d = 2 and 3 (speed);
    every element kernel's results depend on them, so they must be the generic loop's sums, in
    its order, bit for bit (and the loop itself for other d)."""
    from numba import njit

    from topopt_gran.elements.hertz_sphere import _gap
    from topopt_gran.elements.hertz_wall import _project

    @njit
    def gaps(u, nodes, e, delta0):
        return np.array([_gap(u, nodes[k, 0], nodes[k, 1], e, k, delta0) for k in range(len(nodes))])

    @njit
    def gaps_touching(u, nodes, e):  # no initial overlap (the ``_touch`` kernels' form)
        return np.array([_gap(u, nodes[k, 0], nodes[k, 1], e, k, None) for k in range(len(nodes))])

    @njit
    def projections(u, nodes, n):
        return np.array([_project(u, nodes[k, 0], n, k) for k in range(len(nodes))])

    rng = np.random.default_rng(d)
    n_el = 2000
    u = rng.standard_normal((50, d)) * 10.0 ** rng.integers(-9, 1, (50, 1))
    nodes = rng.integers(0, 50, (n_el, 2)).astype(np.uint32)
    e = rng.standard_normal((n_el, d))
    delta0 = rng.standard_normal(n_el) * 1e-6
    loop = delta0.copy()
    proj = np.zeros(n_el)
    for c in range(d):  # the generic loops' order, one term at a time
        loop = loop + (u[nodes[:, 0], c] - u[nodes[:, 1], c]) * e[:, c]
        proj = proj + u[nodes[:, 0], c] * e[:, c]
    assert np.array_equal(gaps(u, nodes, e, delta0), loop)
    assert np.array_equal(projections(u, nodes, e), proj)
    assert np.array_equal(gaps_touching(u, nodes, e), gaps(u, nodes, e, np.zeros(n_el)))  # == : +0 and -0 alike


def test_the_2d_wall_force_and_adjoint_kernels_are_the_generic_ones_bit_for_bit():
    """The wall's d = 2 force and adjoint kernels (the compiled loops' for 2-D scenes) write
    ``_project``'s sums and the loops over c in place: the same forces, energy, ``K lam`` and
    parameter products, bit for bit, with contacts compressed and open, nodes repeated."""
    from topopt_gran.elements.hertz_wall import (_wall_adjoint_acc, _wall_adjoint_acc_2d, _wall_add_force,
                                                 _wall_add_force_2d)

    rng = np.random.default_rng(11)
    n_el = 2000
    u, lam = rng.standard_normal((50, 2)) * 1e-6, rng.standard_normal((50, 2))
    nodes = rng.integers(0, 50, (n_el, 1)).astype(np.uint32)
    normal = rng.standard_normal((n_el, 2))
    delta0, A = rng.standard_normal(n_el) * 1e-6, rng.uniform(1e9, 1e10, n_el)
    assert 0.2 < np.mean(delta0 + np.einsum("kc,kc->k", u[nodes[:, 0]], normal) > 0) < 0.8  # both branches
    # from zero: an initial value would round a last-bit difference of the terms away
    ref, out = np.zeros((50, 2)), np.zeros((50, 2))
    assert _wall_add_force_2d(u, nodes, normal, delta0, A, out) == _wall_add_force(u, nodes, normal, delta0, A, ref)
    assert np.array_equal(out, ref)
    ref_g, g = np.zeros((n_el, 1)), np.zeros((n_el, 1))
    ref, out = np.zeros((50, 2)), np.zeros((50, 2))
    _wall_adjoint_acc(u, nodes, normal, delta0, A, lam, ref, ref_g)
    _wall_adjoint_acc_2d(u, nodes, normal, delta0, A, lam, out, g)
    assert np.array_equal(out, ref) and np.array_equal(g, ref_g)
    assert np.count_nonzero(ref_g) > n_el // 5


def test_the_2d_energy_kernels_are_the_generic_ones_bit_for_bit():
    """The d = 2 energy kernels (a recording run's, every step) write ``_gap``'s and ``_project``'s
    sums in place; the generic kernels call them. Same energies, bit for bit, compressed and open."""
    from topopt_gran.elements.hertz_sphere import _lin_energies, _lin_energies_2d
    from topopt_gran.elements.hertz_wall import _wall_energies, _wall_energies_2d

    rng = np.random.default_rng(7)
    n_el = 2000
    u = rng.standard_normal((50, 2)) * 1e-6
    nodes = rng.integers(0, 50, (n_el, 2)).astype(np.uint32)
    e = rng.standard_normal((n_el, 2))
    delta0, A = rng.standard_normal(n_el) * 1e-6, rng.uniform(1e9, 1e10, n_el)
    for generic, written_out in ((_lin_energies, _lin_energies_2d), (_wall_energies, _wall_energies_2d)):
        ref, out = np.empty(n_el), np.empty(n_el)
        generic(u, nodes, e, delta0, A, ref)
        written_out(u, nodes, e, delta0, A, out)
        assert 0.2 < np.mean(ref > 0) < 0.8  # both branches taken
        assert np.array_equal(out, ref)


# ------------------------------------------------------------------ no initial overlap: the _touch kernels
@pytest.mark.parametrize("scene_of", ["2-D", "3-D"])
def test_a_group_with_no_initial_overlap_gets_the_touch_kernels_and_the_same_bits(scene_of):
    """``HertzSphere.compiled`` hands a group whose ``delta0`` are all zero the ``_touch`` kernels,
    which leave the array out of their data; they give the kernels' forces, energy, element
    energies, adjoint products and design derivatives with zero overlaps bit for bit, on a state
    where some contacts are compressed. A group with an overlap keeps the kernels with ``delta0``."""
    from helpers import crystal_3d, filled_packing_2d

    from topopt_gran.elements import hertz_sphere as hs
    from topopt_gran.elements._hertz import kernel_nodes
    from topopt_gran.solve.assembly import System

    system = System(filled_packing_2d() if scene_of == "2-D" else crystal_3d())
    bg = next(bg for bg in system.groups if bg.etype.name == "hertz_sphere")
    touch = bg.etype.compiled(bg.group, bg.params, system.X)
    d2 = system.dim == 2
    assert touch.force is (hs._touch_add_force_2d if d2 else hs._touch_add_force) and len(touch.data) == 3
    nodes, e, A = touch.data
    zeros = (kernel_nodes(bg.group.nodes), e, np.zeros(len(bg.group)), A)
    full = hs._KERNELS[d2, True]
    rng = np.random.default_rng(5)
    u = rng.standard_normal((system.n, system.dim)) * 1e-6  # about half the contacts compressed
    lam = rng.standard_normal(u.shape)

    def bits(x):
        return np.asarray(x, dtype=float).view(np.int64)

    def outputs(kernels, data):
        force, adjoint, energy = kernels
        out, g, adj, en = np.zeros_like(u), np.zeros((len(bg.group), 1)), np.zeros_like(u), np.zeros(len(bg.group))
        pe = force(u, *data, out)
        adjoint(u, *data, lam, adj, g)
        energy(u, *data, en)
        return [pe, out, adj, g, en]

    got, ref = outputs((touch.force, touch.adjoint, touch.energy), touch.data), outputs(full, zeros)
    assert 0.2 < np.mean(ref[4] > 0) < 0.8, "the state compresses some contacts, not all"
    for a, b in zip(got, ref):
        assert np.array_equal(bits(a), bits(b))
    overlapping = bg.group.subset(np.arange(len(bg.group)))
    overlapping.data["delta0"] = np.full(len(bg.group), 1e-9)
    kept = bg.etype.compiled(overlapping, bg.params, system.X)
    assert kept.force is full[0] and len(kept.data) == 4


def test_a_run_with_the_touch_kernels_is_the_run_with_zero_overlaps_bit_for_bit(monkeypatch):
    """The whole explicit run, bare and recording a response in the loop: the states and the
    objective with the ``_touch`` kernels (the default here) and with the kernels given zero
    ``delta0`` arrays are the same bits."""
    from helpers import filled_packing_2d

    from topopt_gran.elements import hertz_sphere as hs
    from topopt_gran.elements._hertz import kernel_nodes
    from topopt_gran.model.element import CompiledKernels

    scene = filled_packing_2d()

    def run():
        resp = NestedPNorm([Target(ParticleEnergy([5, 11, 17]))], S=8, T=8)
        out = simulate(scene, 2e-3, "verlet", 2e-6, observers=[resp], energy_drift=False)
        bare = simulate(scene, 2e-3, "verlet", 2e-6, energy_drift=False)
        return out.outputs[0]["objective"], out.final_state, bare.final_state

    touch = run()
    monkeypatch.setattr(hs.HertzSphere, "compiled", lambda self, group, params, X: CompiledKernels(
        hs._lin_add_force_2d, hs._lin_adjoint_acc_2d,
        (kernel_nodes(group.nodes), np.ascontiguousarray(group.data["e"], dtype=float), np.zeros(len(group)),
         np.ascontiguousarray(params[:, 0])), hs._lin_energies_2d))
    full = run()
    assert touch[0] == full[0] > 0
    for a, b in zip(touch[1:], full[1:]):
        for field in ("u", "v", "a"):
            assert np.array_equal(getattr(a, field).view(np.int64), getattr(b, field).view(np.int64))
