"""Numerics: explicit stability estimate, NaN detection, convergence orders, LAMMPS agreement."""
import math

import numpy as np
import pytest

from topopt_gran.errors import InstabilityError
from topopt_gran.solve.integrators import make_integrator
from topopt_gran.model.problem import build_problem
from topopt_gran.solve.simulate import simulate
from topopt_gran.solve.stability import StabilityWarning, check_explicit_dt, explicit_dt_limit
from topopt_gran.io.lammps import lammps_binary

from helpers import small_packing


def chain(n=10, v0=0.2, geometry="linearised"):
    return build_problem("chain_1d", {"n": n, "v0": v0, "geometry": geometry}).scene


SCENES = {
    "chain": lambda: chain(),
    "packing_tc": lambda: small_packing(4, 4, sites=((1, 1),), intruder="tc", v0=1.0).scene,
    "packing_ptfe": lambda: small_packing(4, 4, sites=((1, 1),), intruder="ptfe", v0=1.0).scene,
}


# --- the stability-limit estimate --------------------------------------------------
def test_estimate_matches_hand_formula_for_a_chain():
    sc = chain(v0=0.2)
    est = explicit_dt_limit(sc, "verlet")
    m = sc.props.mass[0]
    A = est.stiffest["k"] / (1.5 * math.sqrt(est.stiffest["delta_max"]))
    # energy bound: 2/5 A delta^{5/2} = 1/2 m v0^2
    assert est.stiffest["delta_max"] == pytest.approx((1.25 * m * 0.2**2 / A) ** 0.4, rel=1e-12)
    # Gershgorin of a chain with every contact at k: 4 k / m
    assert est.omega_max == pytest.approx(math.sqrt(4 * est.stiffest["k"] / m), rel=1e-12)
    assert est.dt_crit == pytest.approx(2.0 / est.omega_max)
    rk = explicit_dt_limit(sc, "rk4")
    assert rk.dt_crit / est.dt_crit == pytest.approx(math.sqrt(2.0))
    # stiffer with speed: omega ~ v^(1/5)
    fast = explicit_dt_limit(chain(v0=6.4), "verlet")
    assert est.dt_crit / fast.dt_crit == pytest.approx(32 ** 0.2, rel=1e-9)


@pytest.mark.parametrize("scene", sorted(SCENES))
@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_run_just_below_the_estimate_is_stable(scene, integrator):
    sc = SCENES[scene]()
    est = explicit_dt_limit(sc, integrator)
    dt = 0.95 * est.dt_crit
    run = simulate(sc, 400 * dt, integrator, dt)  # the check passes
    assert run.energy_drift < 0.5, run.energy_drift  # bounded: no growth


@pytest.mark.parametrize("integrator", ["verlet", "rk4"])
def test_run_well_above_the_estimate_is_stopped_with_the_message(integrator):
    sc = chain()
    est = explicit_dt_limit(sc, integrator)
    dt = 4.0 * est.dt_crit
    with pytest.raises(InstabilityError) as exc:
        simulate(sc, 400 * dt, integrator, dt)
    msg = str(exc.value)
    assert "stability limit" in msg and f"{est.dt_crit:.3e}" in msg
    assert f"dt <= {est.suggested_dt:.1e}" in msg and est.suggested_dt <= 0.5 * est.dt_crit
    # warn policy: the run goes ahead, and it really diverges; the NaN check stops it
    with pytest.warns(StabilityWarning):
        with pytest.raises(InstabilityError, match="NaN/inf at step"):
            simulate(sc, 400 * dt, integrator, dt, stability_check="warn")
    # the check off: same divergence
    with pytest.raises(InstabilityError, match="NaN/inf at step"):
        simulate(sc, 400 * dt, integrator, dt, stability_check="off")


def test_implicit_newmark_is_not_checked():
    sc = chain()
    dt = 4.0 * explicit_dt_limit(sc, "verlet").dt_crit
    assert check_explicit_dt(sc, "newmark", dt) is None
    run = simulate(sc, 20 * dt, "newmark", dt)
    assert np.isfinite(run.energy_drift)


def test_near_void_intruder_lowers_the_limit():
    """q > p makes a near-void particle's stiffness-to-mass ratio blow up: the estimate sees it."""
    sc = small_packing(4, 4, sites=((1, 1),), intruder="tc", v0=0.2).scene
    base = explicit_dt_limit(sc, "verlet").dt_crit
    i = int(np.flatnonzero(sc.kind == "intruder")[0])
    props = sc.props.copy()
    x, p, q = 1e-3, 1.0, 3.0
    props.E[i] *= x**p
    props.rho[i] *= x**q
    void = explicit_dt_limit(sc, "verlet", props=props)
    assert void.dt_crit < 1e-2 * base
    assert i in void.stiffest["nodes"]


# --- NaN detection ----------------------------------------------------------------------
class _PoisonAt:
    """Verlet that returns a NaN state at one chosen step."""

    implicit = False
    name = "verlet"

    def __init__(self, bad_step):
        self.inner = make_integrator("verlet")
        self.bad, self.n = bad_step, 0
        self.newton_iterations = 0

    def init(self, system, u0, v0):
        self.n = 0
        return self.inner.init(system, u0, v0)

    def step(self, system, s, dt):
        self.n += 1
        out = self.inner.step(system, s, dt)
        if self.n == self.bad:
            out.v = out.v.copy()
            out.v[3] = np.nan
        return out


def test_nan_stops_the_run_at_the_first_bad_step():
    sc = chain()
    seen = []
    with pytest.raises(InstabilityError, match=r"NaN/inf at step 7 \(t = 3\.500000e-07 s") as exc:
        simulate(sc, 1e-4, "verlet", 5e-8, integrator_instance=_PoisonAt(7),
                 step_hook=lambda n, s: seen.append(n))
    assert seen == list(range(7))  # steps 0..6 were seen, step 7 never reached the observers
    assert "dt = 5.000e-08" in str(exc.value)


def test_real_divergence_stops_at_the_first_nonfinite_step():
    sc = chain()
    dt = 5.0 * explicit_dt_limit(sc, "verlet").dt_crit
    seen = []
    with pytest.raises(InstabilityError) as exc:
        simulate(sc, 1000 * dt, "verlet", dt, stability_check="off", step_hook=lambda n, s: seen.append(n))
    n_bad = int(str(exc.value).split("at step ")[1].split()[0])
    assert n_bad == seen[-1] + 1 and n_bad < 100


# --- convergence orders on a smooth case ----------------------------------------------------
def _precompressed_chain():
    """Every contact precompressed by 1e-5 m; over 40 us none opens, so the motion is smooth."""
    sc = chain(n=8, v0=0.05)
    sc.elements["contacts"].data["delta0"][:] = 1e-5
    return sc


def _orders(integrator, dts, t_end=4e-5):
    sc = _precompressed_chain()
    opts = {"rtol": 1e-13} if integrator == "newmark" else None
    sol = []
    for dt in dts:
        st = simulate(sc, t_end, integrator, dt, integrator_options=opts, energy_drift=False).final_state
        sol.append(np.concatenate([st.u / 1e-5, st.v / 0.05]))
        # the contacts stay closed: no Hertz kink at delta = 0 on the way
    g = sc.elements["contacts"]
    delta = g.data["delta0"] + (st.u.reshape(-1, 2)[g.nodes[:, 0]] - st.u.reshape(-1, 2)[g.nodes[:, 1]]) @ [1, 0]
    assert delta.min() > 0
    d = [np.linalg.norm(sol[k] - sol[k + 1]) for k in range(len(sol) - 1)]
    return [math.log2(d[k] / d[k + 1]) for k in range(len(d) - 1)]


@pytest.mark.parametrize("integrator,order,dts", [
    ("verlet", 2, [4e-7, 2e-7, 1e-7, 5e-8]),
    ("newmark", 2, [4e-7, 2e-7, 1e-7, 5e-8]),
    ("rk4", 4, [2e-6, 1e-6, 5e-7, 2.5e-7]),
])
def test_convergence_order(integrator, order, dts):
    slopes = _orders(integrator, dts)
    assert all(abs(s - order) < 0.3 for s in slopes), slopes


# --- LAMMPS ---------------------------------------------------------------------------------------
@pytest.mark.skipif(lammps_binary() is None, reason="LAMMPS (lmp) is not installed")
def test_lammps_chain_agrees_with_verlet():
    from topopt_gran.io.lammps import hertz_state, run_lammps
    from topopt_gran.solve.observers import Snapshots

    sc = chain(n=12, v0=0.2, geometry="exact")
    dt, t_end, every = 5e-8, 1.5e-4, 100
    lr = run_lammps(sc, t_end, dt, every)
    np.testing.assert_allclose(lr.mass, sc.props.mass, rtol=1e-12)
    snap = Snapshots(every)
    run = simulate(sc, t_end, "verlet", dt, observers=[snap])
    res = run.outputs[0]
    x = sc.X[None] + res["u"]
    assert np.abs(x - lr.x).max() < 1e-6 * np.abs(res["u"]).max()
    F_ours = np.array([hertz_state(sc, xi)[0] for xi in x])
    F_lmp = np.array([hertz_state(sc, xi)[0] for xi in lr.x])
    assert np.abs(F_ours - F_lmp).max() < 1e-6 * F_ours.max()
    # a wrong mapping (passing A itself as k_n) would be ~14x off; energy is conserved
    E = [0.5 * np.sum(lr.mass[:, None] * v**2) + hertz_state(sc, xi)[1].sum() for v, xi in zip(lr.v, lr.x)]
    assert abs(E[-1] / E[0] - 1) < 1e-3
