"""Core physics and numerics: Hertz collision, tangents, conservation, symmetry, solver agreement."""
import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference
from topopt_gran.solve.assembly import System
from topopt_gran.model.element import get_element_type
from topopt_gran.model.materials import BEAD_RADIUS, MATERIALS
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.model.problem import build_problem
from topopt_gran.studies.forward import run_problem
from topopt_gran.solve.simulate import simulate

from helpers import mirror_pairs, small_packing, two_spheres

SOLVERS = [("newmark", 2e-8), ("verlet", 2e-8), ("rk4", 5e-8)]


def hertz_contact_time(m1, m2, R1, R2, mat1, mat2, v):
    """Hertz: t_c = 2.868 (m_eff^2 / (R_eff E*^2 v))^(1/5)."""
    meff = m1 * m2 / (m1 + m2)
    Reff = R1 * R2 / (R1 + R2)
    Estar = 1.0 / ((1 - mat1.nu**2) / mat1.E + (1 - mat2.nu**2) / mat2.E)
    return 2.868 * (meff**2 / (Reff * Estar**2 * v)) ** 0.2


def crossing_times(t, y):
    """Times where y changes sign, by linear interpolation."""
    s = np.flatnonzero(np.sign(y[:-1]) != np.sign(y[1:]))
    return t[s] - y[s] * (t[s + 1] - t[s]) / (y[s + 1] - y[s])


@pytest.mark.parametrize("integrator,dt", SOLVERS)
def test_two_sphere_collision_matches_hertz(integrator, dt):
    v = 0.2
    sc = two_spheres(v)
    m = sc.props.mass
    steel = MATERIALS["steel"]
    tc = hertz_contact_time(m[0], m[1], BEAD_RADIUS, BEAD_RADIUS, steel, steel, v)
    probe = ProbeSignals([0, 1], "u")
    run = simulate(sc, 1.5 * tc, integrator, dt, observers=[probe])
    rec = probe.result()
    gap = rec["u"][:, 1, 0] - rec["u"][:, 0, 0]  # > 0: separated, < 0: compressed
    # shift by a tiny amount so the initial touching state counts as "open"
    times = crossing_times(rec["t"], gap + 1e-15)
    assert len(times) == 2, times
    assert abs((times[1] - times[0]) - tc) / tc < 5e-3
    vel = run.final_state.v.reshape(2, 2)
    # equal masses exchange velocities
    assert abs(vel[1, 0] - v) / v < 1e-6
    assert abs(vel[0, 0]) / v < 1e-6


def test_internal_force_is_energy_gradient_and_global_tangent_symmetric():
    rng = np.random.default_rng(1)
    pk = small_packing(3, 3, sites=[(0, 0)])
    s = System(pk.scene)
    u = rng.normal(scale=2e-6, size=s.ndof)
    f = s.internal_force(u)
    h = 1e-11
    for i in rng.choice(s.ndof, 8, replace=False):
        fd = central_difference(s.potential_energy, u, i, h)
        assert abs(fd - f[i]) <= 1e-5 * np.abs(f).max()
    K = s.tangent(u)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()


def test_chain_wave_speed_matches_nesterenko():
    out = run_problem(build_problem("chain_1d"), integrator="rk4")
    assert abs(out["wave_speed"] - out["nesterenko_speed"]) / out["nesterenko_speed"] < 0.02


def test_single_intruder_energy_drift_at_default_settings():
    # default settings: velocity Verlet at its default dt = 5e-8 s (docs/solvers.md)
    out = run_problem(build_problem("single_intruder"), integrator="verlet")
    assert out["energy_drift"] < 1e-6
    assert out["dt"] == 5e-8


def test_solvers_agree_when_converged():
    pk = small_packing(3, 3, sites=[(0, 0)], v0=0.1)
    t_end = 2e-4
    sig = {}
    for integ, dt in [("newmark", 1e-8), ("verlet", 1e-8), ("rk4", 5e-8)]:
        probe = ProbeSignals(np.arange(pk.scene.n), "v", every=int(round(1e-6 / dt)))
        simulate(pk.scene, t_end, integ, dt, observers=[probe])
        sig[integ] = probe.result()["v"]
    ref = sig["rk4"]
    for integ in ("newmark", "verlet"):
        err = np.linalg.norm(sig[integ] - ref) / np.linalg.norm(ref)
        assert err < 1e-3, (integ, err)


def test_mirror_symmetric_scene_responds_symmetrically():
    pk = small_packing(4, 4, sites=[(0, 1), (2, 1)], striker="centre", v0=0.1)
    sc = pk.scene
    j = mirror_pairs(sc.X)
    probe = ProbeSignals(np.arange(sc.n), "u", every=50)
    simulate(sc, 2e-4, "verlet", 5e-8, observers=[probe])
    u = probe.result()["u"]
    scale = np.abs(u).max()
    assert np.abs(u[:, :, 0] - u[:, j, 0]).max() <= 1e-9 * scale
    assert np.abs(u[:, :, 1] + u[:, j, 1]).max() <= 1e-9 * scale
    assert np.abs(u[:, :, 1]).max() > 1e-3 * scale  # there is transverse motion to check


@pytest.mark.parametrize("integrator,dt", [("newmark", 1e-6), ("verlet", 5e-8), ("rk4", 5e-8)])
def test_free_scene_conserves_momentum(integrator, dt):
    pk = small_packing(3, 3, sites=[(0, 0), (1, 1)], walls=False, v0=0.2)
    probe = ProbeSignals(np.arange(pk.scene.n), "v", every=20)
    simulate(pk.scene, 2e-4, integrator, dt, observers=[probe])
    v = probe.result()["v"]
    p = np.einsum("i,tid->td", pk.scene.props.mass, v)
    p0 = p[0]
    assert np.abs(p - p0).max() <= 1e-10 * np.abs(p0).max()


@pytest.mark.parametrize("geometry", ["linearised", "exact"])
def test_hertz_energy_is_two_fifths_force_times_compression(geometry):
    """phi = 2/5 F delta for every Hertz contact of a packing (their derivatives and fused kernels
    are checked for every registered element type in test_elements.py)."""
    rng = np.random.default_rng(7)
    pk = small_packing(3, 3, sites=[(0, 0), (1, 1)], geometry=geometry)
    s = System(pk.scene)
    u = rng.normal(scale=2e-6, size=(s.n, s.dim))
    for bg in s.groups:
        et, g, p = bg.etype, bg.group, bg.params
        assert (et.delta(u, s.X, g) > 0).any()
        assert np.allclose(et.energy(u, s.X, g, p), 0.4 * et.force_magnitude(u, s.X, g, p)
                           * np.maximum(et.delta(u, s.X, g), 0), rtol=1e-12, atol=0)
