"""Integrators carry their own facts: a new one is one class and one ``register`` line.

The toy below (symplectic Euler, ``v += dt M^-1 f(u); u += dt v``) is defined and
registered here, in the test file, and nothing else is edited: ``simulate`` runs it, its
adjoint matches central differences, the reduced problem and ``gradcheck`` reach it by
name, and the stability check, cost estimate and problem parameter ``integrator`` ask it
for its facts. A scan of the package checks that no integrator name is dispatched on
outside its own file and the registry.
"""
import ast
import math
from pathlib import Path

import numpy as np
import pytest

from topopt_gran.errors import InputError, InstabilityError
from topopt_gran.model import parameters
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve import integrators
from topopt_gran.solve.integrators import Integrator, State
from topopt_gran.solve.integrators.base import acceleration
from topopt_gran.solve.integrators.sensitivity import Sensitivity, or_zero
from topopt_gran.model.limits import estimated_hours
from topopt_gran.solve.simulate import simulate
from topopt_gran.solve.stability import check_explicit_dt, explicit_dt_limit

from test_adjoint import chain_scene, fd_check, precompress

TOY = "symplectic_euler"
T_END = 1.5e-4


class SymplecticEuler(Integrator):
    """``v_{n+1} = v_n + dt a_n``, ``u_{n+1} = u_n + dt v_{n+1}``, ``a = -M^-1 S(u)`` (no dampers)."""

    name = TOY
    default_dt = 5e-8
    stability_constant = 2.0  # as the central difference: dt omega < 2
    cost_per_particle_step_s = 1e-6

    def step(self, system, s: State, dt: float) -> State:
        v = s.v + dt * s.a
        u = s.u + dt * v
        return State(s.t + dt, u, v, acceleration(system, u))

    def adjoint(self, system, history, response, dt: float) -> Sensitivity:
        """Reverse of the step: with ``(pu, pv)`` the adjoint of ``(u_{n+1}, v_{n+1})``,
        ``a_n`` gets ``dF/da_n + dt pv + dt^2 pu``, folded into ``u_n`` and the design through
        ``a_n = -M^-1 S(u_n)``; ``u_n`` gets ``pu``, ``v_n`` gets ``pv + dt pu``."""
        sens = Sensitivity.zeros(system)
        zero = np.zeros(system.ndof)
        pu = pv = zero
        for n, s in history.backward():
            P = response.step_partials(n, s)
            sens.add_partials(P)
            gu, gv, ga = or_zero(P.gu, zero), or_zero(P.gv, zero), or_zero(P.ga, zero)
            lam = (ga + dt * pv + dt * dt * pu) / system.M
            Klam, _ = sens.add_residual_term(system, lam, s.u, s.a)
            pu, pv = gu + pu - Klam, gv + pv + dt * pu
        return sens


@pytest.fixture
def toy():
    integ = integrators.register(SymplecticEuler())  # the one registry line
    yield integ
    integrators.unregister(TOY)


def _objective(scene):
    far = np.flatnonzero(scene.X[:, 0] >= scene.X[:, 0].max() - 1e-3)
    return lambda: NestedPNorm([Target(ParticleEnergy(far))], S=8.0, T=8.0, time="integral")


def _reduced(history="store", dt=1e-7):
    sc, param, _ = chain_scene()
    sc = precompress(sc)
    x0 = np.random.default_rng(3).uniform(0.4, 0.9, param.n_var)
    spec = OptimizationSpec(param, _objective(sc), x0=x0, integrator=TOY, dt=dt, history=history)
    return ReducedProblem(Problem("toy", sc, T_END, optimization=spec))


def test_the_registry_asks_the_toy_for_its_facts(toy):
    assert TOY in integrators.names() and integrators.get(TOY) is toy
    assert integrators.default_dt(TOY) == 5e-8
    assert TOY in parameters.SHARED["integrator"].choices  # --set integrator=symplectic_euler is accepted
    assert integrators.cost_per_particle_step(TOY) == 1e-6
    assert estimated_hours(1000, 3600, integrators.cost_per_particle_step(TOY)) == pytest.approx(1000 * 3600 * 1e-6 / 3600)
    sc = chain_scene()[0]
    assert explicit_dt_limit(sc, TOY).dt_crit == pytest.approx(explicit_dt_limit(sc, "verlet").dt_crit)
    assert not toy.blocked(None) and toy.has_adjoint
    with pytest.raises(NotImplementedError, match="no compiled block stepping"):
        toy.step_block(None, None, 1e-7, 3)
    with pytest.raises(InputError, match="bad option"):
        integrators.make_integrator(TOY, newton="full")


def test_unregistering_removes_the_name_everywhere(toy):
    integrators.unregister(TOY)
    assert TOY not in integrators.names() and TOY not in parameters.SHARED["integrator"].choices
    with pytest.raises(InputError, match="unknown integrator"):
        integrators.make_integrator(TOY)
    integrators.register(toy)  # for the fixture's teardown
    with pytest.raises(InputError, match="already registered"):
        integrators.register(SymplecticEuler())


def test_simulate_runs_the_toy_first_order_close_to_verlet(toy):
    sc = precompress(chain_scene()[0])
    runs = {name: simulate(sc, T_END, name, 1e-7) for name in (TOY, "verlet")}
    run = runs[TOY]
    assert run.integrator == TOY and run.steps == round(T_END / 1e-7) and run.newton_iterations is None
    assert run.energy_drift < 1e-3  # symplectic: the energy error stays bounded
    u, u_ref = run.final_state.u, runs["verlet"].final_state.u
    assert np.abs(u - u_ref).max() < 1e-2 * np.abs(u_ref).max()  # first order against second order
    too_large = 2 * check_explicit_dt(sc, TOY, 1e-7).dt_crit  # its stability constant is asked
    with pytest.raises(InstabilityError, match=f"{TOY}: dt = .* above the estimated stability limit"):
        simulate(sc, 10 * too_large, TOY, too_large)


@pytest.mark.parametrize("history", ["store", "checkpoint"])
def test_the_toys_adjoint_matches_central_differences(toy, history):
    rp = _reduced(history)
    worst, g = fd_check(rp, rp.x0)
    assert np.abs(g).max() > 0
    assert worst < 1e-6, worst


def test_gradcheck_reaches_the_toy_by_name(toy):
    from topopt_gran.studies.gradcheck import gradcheck

    r = gradcheck("hex_min_end", {"k": 3, "integrator": TOY, "dt": 5e-8, "t_end": 2e-4}, n_check=2,
                  taylor_halvings=2)
    assert r["verdict"] == "PASS", r


def test_an_integrator_without_an_adjoint_is_refused_by_the_reduced_problem():
    class NoAdjoint(SymplecticEuler):
        name = "no_adjoint"
        adjoint = Integrator.adjoint

    integrators.register(NoAdjoint())
    try:
        assert not integrators.get("no_adjoint").has_adjoint
        with pytest.raises(InputError, match="'no_adjoint' has no adjoint; use one of newmark, verlet, rk4"):
            sc, param, _ = chain_scene()
            spec = OptimizationSpec(param, _objective(sc), integrator="no_adjoint", dt=1e-7)
            ReducedProblem(Problem("toy", sc, T_END, optimization=spec))
    finally:
        integrators.unregister("no_adjoint")


# --- no dispatch on an integrator name outside its own file and the registry -------------------
ROOT = Path(__file__).resolve().parents[1]
OWN_FILES = {"topopt_gran/solve/integrators/__init__.py", "topopt_gran/solve/integrators/newmark.py",
             "topopt_gran/solve/integrators/rk4.py"}
#: where a name string is a table or a test: a dict key or value, a list/tuple/set item, a comparison
DISPATCH = (ast.Dict, ast.List, ast.Tuple, ast.Set, ast.Compare, ast.Subscript)


def _dispatch_on_names(path: Path, names, root: Path = ROOT) -> list:
    tree = ast.parse(path.read_text())
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    return [f"{path.relative_to(root)}:{node.lineno}: {node.value!r}" for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and node.value in names and isinstance(parents.get(node), DISPATCH)]


def test_no_integrator_name_is_dispatched_on_outside_its_file_and_the_registry():
    """A name as a default argument or a caller's argument is a choice; as a dict key, a list item
    (``choices=[...]``) or a comparison it is dispatch, which only the registry may do."""
    names = set(integrators.names())
    found = []
    for path in sorted([*(ROOT / "topopt_gran").rglob("*.py"), *(ROOT / "problems").rglob("*.py")]):
        if str(path.relative_to(ROOT)) not in OWN_FILES:
            found += _dispatch_on_names(path, names)
    assert not found, "\n".join(found)


def test_the_scan_finds_a_dispatch_table(tmp_path):
    (tmp_path / "bad.py").write_text('DEFAULT_DT = {"newmark": 1e-6}\nok = f(integrator="rk4")\n')
    assert _dispatch_on_names(tmp_path / "bad.py", {"newmark", "rk4"}, tmp_path) == ["bad.py:1: 'newmark'"]


def test_the_stability_constants_are_the_integrators_own():
    assert integrators.get("verlet").stability_constant == 2.0
    assert integrators.get("rk4").stability_constant == pytest.approx(2 * math.sqrt(2))
    assert integrators.get("newmark").stability_constant is None and integrators.get("newmark").implicit
    assert check_explicit_dt(chain_scene()[0], "newmark", 1.0) is None  # unconditionally stable
