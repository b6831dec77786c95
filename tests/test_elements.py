"""Issue 16: the element contract completed -- velocity-dependent elements (dashpot, damper) with
their adjoint terms, stability from each element's own tangent, elements of the user's own.

The dashpot's adjoint is checked against central differences on a precompressed chain whose
contacts stay closed (so the dashpots stay active and f is smooth), for every integrator; its
energy loss against the closed-form coefficient of restitution of a linear spring-dashpot
collision, and with Hertz's law against an independent high-accuracy ODE integration.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference
from topopt_gran.model import lattice
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.model.element import load_element_file
from topopt_gran.solve.observers import Observer, ProbeSignals
from topopt_gran.model.problem import Problem, build_problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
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
    from topopt_gran.adjoint.sweeps import transient_gradient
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
