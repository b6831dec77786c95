"""The explicit bases of what a run records and differentiates (issue 17): observers and quantities
fall back to their per-step methods for blocks, responses to their step partials; modes are enums
that still take the user's strings; element-specific scene checks and the mass derivative come from
the element type and the body model, not from the generic scene and assembly."""
import numpy as np
import pytest

from topopt_gran.errors import InputError
from topopt_gran.model import lattice
from topopt_gran.model import element
from topopt_gran.model.element import ElementGroup, ElementType
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses import (Aggregate, NestedPNorm, ParticleEnergy, QuantityKind, ReactionForce, Response,
                                   Target, TimeMeasure)
from topopt_gran.solve.observers import Observer, ProbeSignals, StateField
from topopt_gran.solve.simulate import simulate

from test_adjoint import DT, hex_scene

T_END = 2e-4


class StepTimes(Observer):
    """Only the per-step contract: ``record``."""

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.seen = []

    def record(self, n, state):
        self.seen.append((n, state.t))

    def result(self):
        return {}


def test_an_observer_with_only_record_sees_every_step_of_a_compiled_run():
    sc = hex_scene()[0]
    obs, hooked = StepTimes(), []
    simulate(sc, T_END, "verlet", DT["verlet"], observers=[obs], step_hook=lambda n, s: hooked.append((n, s.t)))
    assert obs.seen == hooked and len(hooked) > 256  # more than one compiled block


class StepPartialsOnly(NestedPNorm):
    """A response whose block partials are the base's, made from its step partials."""

    block_partials = Response.block_partials


def test_a_response_without_block_partials_gives_the_same_gradient():
    sc, param, _ = hex_scene()
    far = np.flatnonzero(sc.X[:, 0] >= sc.X[:, 0].max() - 1e-3)
    g = {}
    for cls in (NestedPNorm, StepPartialsOnly):
        spec = OptimizationSpec(param, lambda cls=cls: cls([Target(ParticleEnergy(far))], time="integral"),
                                x0=np.full(param.n_var, 0.6), integrator="verlet", dt=DT["verlet"])
        rp = ReducedProblem(Problem("t", sc, T_END, optimization=spec))
        g[cls] = rp.grad(rp.x0)
    assert np.abs(g[NestedPNorm]).max() > 0
    assert np.abs(g[NestedPNorm] - g[StepPartialsOnly]).max() <= 1e-12 * np.abs(g[NestedPNorm]).max()


# ------------------------------------------------------------------ modes: enums, strings at the boundary
def test_objective_modes_are_enums_and_take_their_strings():
    r = NestedPNorm([Target(ParticleEnergy([0]))], mode="average", time="integral")
    assert r.mode is Aggregate.AVERAGE and r.time is TimeMeasure.INTEGRAL
    assert NestedPNorm([Target(ParticleEnergy([0]))], mode=Aggregate.PNORM).mode is Aggregate.PNORM
    with pytest.raises(InputError, match=r"^objective mode 'max': use 'pnorm' or 'average'$"):
        NestedPNorm([Target(ParticleEnergy([0]))], mode="max")
    with pytest.raises(InputError, match=r"^objective time measure 'mean': use 'sum' or 'integral'$"):
        NestedPNorm([Target(ParticleEnergy([0]))], time="mean")


def test_probe_fields_are_enums_and_take_their_strings():
    sc = lattice.build_scene(lattice.chain_layout(2))
    sc.velocity0[0, 0] = 0.1
    for field in ("v", StateField.V):
        probe = ProbeSignals([0], field)
        simulate(sc, 1e-6, "verlet", 1e-7, observers=[probe], energy_drift=False)
        assert probe.quantity is StateField.V and probe.result()["v"][0, 0, 0] == 0.1
    with pytest.raises(ValueError, match=r"^probe quantity 'x': use 'u', 'v' or 'a'$"):
        ProbeSignals([0], "x")


def test_quantity_kinds_read_as_their_names():
    """``studies.forward`` keys its units by the plain names."""
    assert ParticleEnergy([0]).kind is QuantityKind.ENERGY and ReactionForce("walls", [0]).kind == "force"
    assert {"energy": "J", "force": "N"}[QuantityKind.ENERGY] == "J" and str(QuantityKind.FORCE) == "force"


# ------------------------------------------------------------------ physics where it belongs
class Picky(ElementType):
    """A user's type whose law refuses any scene (the ``check`` hook)."""

    name, n_nodes, param_names = "picky_test_element", 1, ("c",)

    def check(self, group, scene, tol):
        raise InputError(f"picky: {len(group)} element(s), tol {tol}")


def test_scene_validate_asks_each_element_type_for_its_own_checks(monkeypatch):
    monkeypatch.setitem(element._REGISTRY, Picky.name, Picky())  # registered for this test only
    sc = lattice.build_scene(lattice.chain_layout(3))
    sc.validate()  # the Hertz contacts touch: their check passes
    sc.elements["picky"] = ElementGroup("picky_test_element", [[0], [2]])
    with pytest.raises(InputError, match=r"picky: 2 element\(s\), tol 1e-09"):
        sc.validate()
    del sc.elements["picky"]
    sc.X[2, 0] += 1e-5  # detached from bead 1: the Hertz sphere's own check
    with pytest.raises(InputError, match="particles 1 and 2 are declared in contact but are detached"):
        sc.validate()


def test_the_mass_derivatives_come_from_the_body_model():
    props = lattice.build_scene(lattice.chain_layout(3)).props
    g_mass = np.array([1.0, -2.0, 0.5])
    vjp = props.mass_vjp(g_mass)
    for prop in ("rho", "R"):
        h = 1e-7 * getattr(props, prop)
        plus, minus = props.copy(), props.copy()
        getattr(plus, prop)[:] += h
        getattr(minus, prop)[:] -= h
        fd = g_mass * (plus.mass - minus.mass) / (2 * h)
        np.testing.assert_allclose(vjp[prop], fd, rtol=1e-8)
    assert set(vjp) == {"rho", "R"}  # E and nu do not change a mass
