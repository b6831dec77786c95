"""Wave physics at intruders (issue 7): energy partition balance and symmetry, the
rigid-body collision model against its series, stiffness ordering of the deflected
fraction, PTFE localisation, independent intruders, equipartition, solitary-wave shape.

Expectations come from closed forms and physics, never from earlier outputs of the code.
"""
import json
import math

import numpy as np
import pytest

from topopt_gran.cli import app as cli
from topopt_gran.model import lattice
from topopt_gran.analysis.collision_model import collision_fractions, collision_model, sphere_mass
from topopt_gran.analysis.equipartition import equal_after, run_equipartition
from topopt_gran.studies.independence import check_prescription, independence_study, line_run, required_count
from topopt_gran.analysis.solitary import FWHM_THEORY, adjacent_pulse, chain_pulse
from topopt_gran.errors import InputError
from topopt_gran.model.materials import BEAD_RADIUS, INTRUDER_RADIUS
from topopt_gran.solve.observers import ProbeSignals
from topopt_gran.model.problem import build_problem
from topopt_gran.studies.forward import run_problem
from topopt_gran.solve.simulate import simulate

MATERIALS = ("tc", "steel", "brass", "ptfe")
BALANCE = 1e-5  # |sum of partition fractions (with 'other') - 1|; Verlet's drift here is ~3e-7


# --- collision model ---------------------------------------------------------------
def direct_series(m, m_d):
    """The collision model stepped through collision by collision, in velocities."""
    v = 1.0
    E = 0.5 * m * v * v
    ke = lambda mass, w: 0.5 * mass * w * w / E  # noqa: E731
    out = {"transmitted": ke(m, m / (m + m_d) * v), "up": ke(m, m_d / (m + m_d) * v),
           "reflected": 0.0, "adjacent": 0.0, "bottom": 0.0}
    w = math.sqrt(2.0) * m / (m + m_d) * v
    forward = True
    while ke(m_d, w) > 1e-18:  # until the intruder has (numerically) nothing left
        e = ke(m, 2.0 * m_d / (m_d + m) * w)
        if forward:
            out["adjacent"] += e / 2
            out["bottom"] += e / 2
        else:
            out["up"] += e / 2
            out["reflected"] += e / 2
        w = (m - m_d) / (m_d + m) * w  # it reverses and heads for the other neighbour
        forward = not forward
    return out


MASS_CASES = [(sphere_mass("steel", BEAD_RADIUS), sphere_mass(mat, INTRUDER_RADIUS)) for mat in MATERIALS]
MASS_CASES += [(1.0, 1e-3), (1.0, 0.3), (2.0, 1.9)]


@pytest.mark.parametrize("m,m_d", MASS_CASES)
def test_collision_model_closed_form_equals_series(m, m_d):
    fr = collision_fractions(m, m_d)
    ser = direct_series(m, m_d)
    for k, v in ser.items():
        assert abs(fr[k] - v) <= 1e-12, (k, fr[k], v)
    assert abs(sum(fr[k] for k in ser) - 1.0) <= 1e-12
    assert fr["adjacent"] == fr["bottom"]
    assert abs(fr["deflected"] - (1 - fr["transmitted"] - fr["reflected"])) <= 1e-15


def test_collision_model_first_collision_conserves_momentum_and_energy():
    m, m_d, v = 0.03, 0.004, 1.0
    v_tr, v_up, v_d = m / (m + m_d) * v, m_d / (m + m_d) * v, math.sqrt(2) * m / (m + m_d) * v
    d = np.array([1.0, -1.0]) / math.sqrt(2)  # the intruder leaves along the diagonal
    p = m * np.array([v_tr, 0]) + m * np.array([0, v_up]) + m_d * v_d * d
    assert np.allclose(p, [m * v, 0.0], rtol=0, atol=1e-15)
    assert math.isclose(m * v_tr**2 + m * v_up**2 + m_d * v_d**2, m * v**2, rel_tol=1e-14)
    with pytest.raises(InputError):
        collision_fractions(1.0, 1.5)


def test_cli_collision_model(tmp_path, capsys):
    path = tmp_path / "cm.json"
    assert cli.main(["collision-model", "--intruder", "tc", "--json", str(path)]) == 0
    out = json.loads(path.read_text())
    m, m_d = out["m"], out["m_d"]
    assert math.isclose(m_d / m, 15800 / 8000 * (math.sqrt(2) - 1) ** 3, rel_tol=1e-12)
    assert math.isclose(out["fractions"]["transmitted"], (m / (m + m_d)) ** 2, rel_tol=1e-14)
    capsys.readouterr()
    assert cli.main(["collision-model", "--intruder", "unobtainium"]) == 2
    assert "unknown material" in capsys.readouterr().err


# --- energy partition at one intruder ---------------------------------------------------
@pytest.fixture(scope="module")
def single():
    return {m: run_problem(build_problem("single_intruder", {"intruder": m}), "verlet") for m in MATERIALS}


@pytest.mark.parametrize("mat", MATERIALS)
def test_single_intruder_partition_balance_and_symmetry(single, mat):
    out = single[mat]
    part = out["partition"]
    assert set(part) == {"reflected", "transmitted", "up", "bottom", "adjacent", "other"}
    assert abs(sum(part.values()) - 1.0) <= BALANCE
    assert out["partition_walls_reached"]
    # measured on a plateau; the PTFE intruder keeps rattling and trading energy with its
    # neighbours (see test_ptfe_intruder_localises_energy), so its chains drift a little more
    assert out["partition_settled"] <= (3e-3 if mat == "ptfe" else 1e-3)
    assert all(v >= -1e-9 for v in part.values())
    # adjacent and bottom are mirror images about the diagonal through the junction bead
    assert abs(part["adjacent"] - part["bottom"]) <= 1e-9
    # the collision model has nothing for 'other': the simulated energy left outside the chains is small
    assert abs(part["other"]) < 0.01


def test_deflected_fraction_follows_stiffness(single):
    d = [single[m]["partition_deflected"] for m in MATERIALS]
    assert d[0] > d[1] > d[2] > d[3] > 0, d


def test_ptfe_intruder_localises_energy(single):
    """Long after the transmitted pulse has left (t >= t_m), the PTFE intruder still
    rattles with a good part of its peak energy; a TC intruder has shed it."""
    ptfe, tc = single["ptfe"]["partition_tracked"]["intruder"], single["tc"]["partition_tracked"]["intruder"]
    assert ptfe["late_min"] > 1e-3  # of the input energy, all the way to t_end
    assert ptfe["late_mean"] > 0.3 * ptfe["peak"]
    assert tc["late_mean"] < 0.05 * tc["peak"]


def test_collision_model_close_to_simulation(single):
    """The rigid-body model ignores contact compliance and pulse width: it should get the
    transmitted fraction to within several percent of the input, not exactly."""
    for mat in MATERIALS:
        model = collision_model(mat)["fractions"]["transmitted"]
        assert abs(single[mat]["partition"]["transmitted"] - model) < 0.07, mat


# --- two intruders --------------------------------------------------------------------
def test_two_intruders_diagonal_via_cli(tmp_path):
    path = tmp_path / "diag.json"
    assert cli.main(["simulate", "two_intruders", "--set", "layout=diagonal", "--integrator", "verlet",
                     "--quiet", "--json", str(path)]) == 0
    out = json.loads(path.read_text())
    part = out["partition"]
    assert {"adjacent2", "bottom2", "other"} <= set(part)
    assert abs(sum(part.values()) - 1.0) <= BALANCE
    assert abs(part["adjacent"] - part["bottom"]) <= 1e-9
    assert abs(part["adjacent2"] - part["bottom2"]) <= 1e-9
    assert part["adjacent2"] > 0.005  # the second intruder does scatter


def test_line_geometry_and_errors():
    prob = build_problem("two_intruders", {"layout": "line", "spacing": 10})
    sc = prob.scene
    X = sc.X[sc.group("intruders")]
    assert math.isclose(X[1, 0] - X[0, 0], 10 * 2 * BEAD_RADIUS, rel_tol=1e-12)
    assert len(sc.group("transmitted")) == 10
    with pytest.raises(InputError):
        build_problem("two_intruders", {"layout": "line", "spacing": 10, "cols": 20})
    with pytest.raises(InputError):
        build_problem("two_intruders", {"layout": "zigzag"})


@pytest.fixture(scope="module")
def t_single_tc(single):
    return single["tc"]["partition"]["transmitted"]


def test_two_tc_intruders_in_a_line_transmit_the_product(t_single_tc):
    out = line_run(2, 4)
    assert abs(sum(out["partition"].values()) - 1.0) <= BALANCE
    T12 = out["partition"]["transmitted"]
    assert abs(T12 / t_single_tc**2 - 1.0) <= 0.01


def test_prescription_for_half_transmission(t_single_tc):
    assert required_count(0.5, 0.25) == 2 and required_count(0.2, 0.5) == 4
    res = check_prescription(0.5, spacing=10, T1=t_single_tc)
    assert res["N"] == math.ceil(math.log(0.5) / math.log(t_single_tc))
    assert res["simulated"][res["N"]] <= 0.5 < res["simulated"][res["N"] - 1]
    assert abs(res["simulated"][res["N"]] / res["predicted"][res["N"]] - 1) < 0.03


@pytest.mark.slow
def test_independence_spacing_study():
    res = independence_study((1, 2, 4, 8, 12))
    assert res["independent_spacing"] is not None and res["independent_spacing"] <= 4
    assert all(abs(r["balance"]) <= BALANCE for r in res["rows"])


@pytest.mark.slow
def test_prescription_for_thirty_percent():
    res = check_prescription(0.3, spacing=8)
    assert res["holds"], res


# --- equipartition ---------------------------------------------------------------------
def test_equal_after_definition():
    a = np.array([1.0, 0.8, 0.6, 0.52, 0.5, 0.5, 0.5, 0.9, 0.9, 0.1])
    b = np.array([0.0, 0.2, 0.4, 0.48, 0.5, 0.502, 0.499, 0.9, 0.1, 0.9])
    assert equal_after(a, b, tol=0.1, edge=3) == 3  # the last 3 are ignored
    assert equal_after(a, b, tol=0.01, edge=3) == 4
    assert equal_after(a[:9], b[:9], tol=0.1, edge=0) is None  # the last bead differs


@pytest.fixture(scope="module")
def equi():
    return {lay: run_equipartition(lay, "xy") for lay in ("monomer", "dimer")}


def test_monomer_equalises_in_fewer_beads_than_dimer(equi):
    mo, di = equi["monomer"]["equal_after"], equi["dimer"]["equal_after"]
    assert mo is not None and di is not None
    assert mo < di
    for out in equi.values():
        a_ex, a_ot = np.array(out["amplitude_excited"]), np.array(out["amplitude_other"])
        assert a_ot[0] < 0.05 * a_ex[0]  # the pulse starts in the excited row only
        assert 0 < out["leakage"] < 1 and out["transverse_max"] > 0


def test_one_and_a_half_d_model_monomer_before_dimer():
    mo, di = run_equipartition("monomer", "x"), run_equipartition("dimer", "x")
    assert mo["transverse_max"] == 0.0
    assert mo["equal_after"] < di["equal_after"]


@pytest.mark.slow
def test_damping_removes_energy_from_the_rows():
    free, damped = run_equipartition("monomer", "x"), run_equipartition("monomer", "x", damping=20.0)
    assert damped["leakage"] > free["leakage"] + 0.05
    assert run_equipartition("dimer", "x", damping=20.0)["equal_after"] > damped["equal_after"]


def test_damper_element_decay_matches_exponential():
    """A free sphere with a linear damper c (the 1.5-D model's damping, now an element):
    v(t) = v0 exp(-c t / m). (Was: the analysis module's DampedVerlet, replaced by the element.)"""
    lay = lattice.chain_layout(1)
    sc = lattice.build_scene(lay)
    sc.velocity0[0, 0] = 0.3
    m = sc.props.mass[0]
    lattice.add_dampers(sc, [0], m / 1e-4)  # decay time 0.1 ms
    for integrator, dt, tol in (("verlet", 1e-6, 1e-5), ("newmark", 1e-6, 1e-5), ("rk4", 1e-6, 1e-9)):
        probe = ProbeSignals([0], "v")
        run = simulate(sc, 3e-4, integrator, dt, observers=[probe])
        rec = probe.result()
        exact = 0.3 * np.exp(-rec["t"] / 1e-4)
        assert np.max(np.abs(rec["v"][:, 0, 0] - exact)) < tol * 0.3, integrator
        # the energy balance: kinetic energy + dissipated work = the initial energy
        assert run.energy_drift < 1e-4 and run.dissipated_energy == pytest.approx(
            0.5 * m * (0.3**2 - rec["v"][-1, 0, 0] ** 2), rel=1e-4)


def test_damped_verlet_step_is_central_differences_treatment():
    """Velocity Verlet with a damper: v_{n+1} = (v_p + dt/2 f) / (1 + dt c / (2 m)), f = -S/M, as the
    former DampedVerlet stepped it (to the Newton tolerance)."""
    from topopt_gran.solve.assembly import System
    from topopt_gran.solve.integrators import make_integrator

    prob = build_problem("equipartition", {"n": 6, "dofs": "x", "damping": 50.0})
    system = System(prob.scene)
    integ = make_integrator("verlet")
    dt = 5e-8
    s = integ.init(system, np.zeros(system.ndof), prob.scene.velocity0.ravel())
    for _ in range(200):
        s_next = integ.step(system, s, dt)
        c = np.zeros((system.n, system.dim))
        c[prob.scene.group("intruders")] = 50.0
        c = c.ravel()
        u = s.u + dt * s.v + 0.5 * dt * dt * s.a
        f = -system.internal_force(u) / system.M
        v = (s.v + 0.5 * dt * s.a + 0.5 * dt * f) / (1.0 + 0.5 * dt * c / system.M) * system.free
        assert np.allclose(s_next.u, u, rtol=0, atol=1e-20)
        assert np.allclose(s_next.v, v, rtol=0, atol=1e-9 * np.abs(v).max())
        s = s_next


# --- solitary wave --------------------------------------------------------------------
def test_chain_pulse_matches_nesterenko():
    res = chain_pulse()
    assert abs(res["speed_ratio"] - 1.0) < 0.03  # speed vs V(xi_m)
    assert abs(res["fwhm_beads"] / FWHM_THEORY - 1.0) < 0.08  # ~1.8 bead diameters
    assert res["shape_error"] < 0.08 and res["tail_max"] < 0.02


def test_scattered_pulse_is_a_slower_solitary_wave():
    res = adjacent_pulse("tc")
    adj, tr = res["adjacent"], res["transmitted"]
    assert adj["peak_compression"] < 0.5 * tr["peak_compression"]
    assert adj["speed"] < tr["speed"]
    # a solitary wave of its own amplitude: Nesterenko's speed and width hold for it too
    assert abs(adj["speed_ratio"] - 1.0) < 0.03
    assert abs(adj["fwhm_beads"] / FWHM_THEORY - 1.0) < 0.08
    assert adj["shape_error"] < 0.1
