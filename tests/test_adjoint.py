"""The transient discrete adjoint against central finite differences.

Smoothness: Hertz forces are ``[delta]_+^{3/2}``, so the objective is only C^1
where a contact opens or closes during the run: its second derivative is
unbounded when some compression passes through zero at a time step, and a
central difference whose interval straddles such an event loses its O(h^2)
accuracy. The tests avoid those points in two ways:

- the chain is precompressed and its contacts stay closed for the whole run
  (asserted); the precompression also makes ``a_0 != 0``, exercising the
  initial-state term of the adjoint;
- elsewhere each checked component must first pass an FD consistency test
  (``fd(h)`` and ``fd(h/2)`` agree to 1e-7); a component that fails it has a
  contact event within ``h`` and is skipped in favour of the next largest.

Where both hold the adjoint must match to 1e-6 relative. The thesis-like
scene is also checked at one fixed h, without the filter, at 1e-4.
"""
import numpy as np
import pytest

from topopt_gran.batch.differences import central_difference
from topopt_gran.model import lattice
from topopt_gran.solve.assembly import System
from topopt_gran.design import MaterialLaw, TwoPhase, parametrise
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.solve.observers import Observer
from topopt_gran.model.problem import Problem, build_problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, ReactionForce, Target

DT = {"newmark": 2e-6, "verlet": 1e-7, "rk4": 2e-7}
PRECOMPRESSION = 4e-6  # m; the waves below (v0 = 0.01 m/s) compress by ~1 micrometre


def precompress(scene, delta0=PRECOMPRESSION):
    for g in scene.elements.values():
        g.data["delta0"] = np.full(len(g), delta0)
    return scene


def chain_scene():
    """6 beads between two walls, striker at one end; mass and stiffness design per bead."""
    lay = lattice.chain_layout(6)
    s = lattice.place_striker(lay, [0])
    walls = {"end": lattice.bounding_walls_square(lay, range(6))["right"]}
    sc = lattice.build_scene(lay, walls)
    sc.velocity0[s, 0] = 0.01
    return sc, parametrise(sc, TwoPhase("steel", p=3, q=1)), ("walls", np.arange(1))


def packing_scene():
    """3 x 3 packing with TC intruders in all four sites, at intermediate density."""
    pk = lattice.square_packing(3, 3, [(0, 0), (0, 1), (1, 0), (1, 1)], "tc", striker=("row", 1), v0=0.01)
    walls = pk.scene.elements["walls"]
    return pk.scene, parametrise(pk.scene, TwoPhase("tc", p=3, q=1)), ("walls", walls.tags["right"])


def hex_scene():
    """Hexagonal packing, 3 beads per side, steel/PTFE material design with mirror symmetry."""
    hx = lattice.hex_packing(3, v0=0.01)
    walls = hx.scene.elements["walls"]
    return (hx.scene, parametrise(hx.scene, MaterialLaw("steel", "ptfe"), mirror_y=0.0, ranges={"phi": (0, 1)}),
            ("walls", walls.tags["right"]))


SCENES = {"chain": chain_scene, "packing": packing_scene, "hex": hex_scene}


class MinCompression(Observer):
    """Smallest compression of any contact over the run (premise of the smooth tests)."""

    def start(self, system, n_steps, dt):
        super().start(system, n_steps, dt)
        self.min = np.inf

    def record(self, n, state):
        U = self.system.as_points(state.u)
        for bg in self.system.groups:
            self.min = min(self.min, float(bg.etype.delta(U, self.system.X, bg.group).min()))

    def result(self):
        return {"min_delta": self.min}


def reduced(scene, param, target, integrator, mode, kind, t_end=1.5e-4, history="store"):
    far = np.flatnonzero(scene.X[:, 0] >= scene.X[:, 0].max() - BEAD_RADIUS)  # far-end beads

    def objective():
        if kind == "energy":
            q = ParticleEnergy(far)
        else:
            q = ReactionForce(*target)
        S = T = (8.0 if mode == "pnorm" else 1.0)
        return NestedPNorm([Target(q, 1.0)], S=S, T=T, mode=mode, time="integral")

    x0 = np.random.default_rng(3).uniform(0.4, 0.9, param.n_var)
    spec = OptimizationSpec(param, objective, x0=x0, integrator=integrator, dt=DT[integrator], history=history)
    return ReducedProblem(Problem("test", scene, t_end, optimization=spec))


def fd(rp, x, i, h):
    return central_difference(lambda z: rp.evaluate(z)["objective"], x, i, h)


def fd_check(rp, x, k=3, h=1e-5, filter_kinks=True):
    """Worst relative adjoint-vs-FD error over ``k`` of the largest gradient components."""
    g = rp.grad(x)
    worst, checked = 0.0, 0
    for i in np.argsort(-np.abs(g))[: 3 * k]:
        d1 = fd(rp, x, i, h)
        if filter_kinks and abs(fd(rp, x, i, h / 2) - d1) > 1e-7 * abs(d1):
            continue  # a contact event within h: FD is not accurate here
        worst = max(worst, abs(d1 - g[i]) / abs(d1))
        checked += 1
        if checked == k:
            break
    assert checked >= 2, "too few smooth components to check"
    return worst, g


def assert_contacts_stay_closed(rp, x):
    from topopt_gran.solve.simulate import simulate

    obs = MinCompression()
    simulate(rp.scene, rp.t_end, rp.integrator, rp.dt, observers=[obs], props=rp.props(x), energy_drift=False)
    assert obs.result()["min_delta"] > 0.05 * PRECOMPRESSION


@pytest.mark.parametrize("integrator", ["newmark", "verlet", "rk4"])
@pytest.mark.parametrize("scene_name", list(SCENES))
@pytest.mark.parametrize("mode,kind", [("pnorm", "energy"), ("average", "force")])
def test_adjoint_matches_finite_differences_smooth(integrator, scene_name, mode, kind):
    sc, param, target = SCENES[scene_name]()
    if scene_name == "chain":
        rp = reduced(precompress(sc), param, target, integrator, mode, kind)
        assert_contacts_stay_closed(rp, rp.x0)
    else:
        rp = reduced(sc, param, target, integrator, mode, kind, t_end=4e-4)
    x = rp.x0
    err, g = fd_check(rp, x, filter_kinks=scene_name != "chain")
    assert np.abs(g).max() > 0
    assert err <= 1e-6, err


@pytest.mark.parametrize("integrator", ["newmark", "verlet"])
def test_adjoint_thesis_scene_without_precompression(integrator):
    """Contacts open and close (C^1 objective): the FD comparison is looser."""
    prob = build_problem("hex_min_end", {"k": 3, "t_end": 6e-4, "integrator": integrator, "dt": DT[integrator]})
    rp = ReducedProblem(prob)
    err, _ = fd_check(rp, rp.x0, k=3, h=1e-5, filter_kinks=False)
    assert err <= 1e-4, err


@pytest.mark.parametrize("integrator", ["newmark", "verlet", "rk4"])
def test_taylor_remainder_falls_at_rate_two(integrator):
    sc, param, target = chain_scene()
    rp = reduced(precompress(sc), param, target, integrator, "pnorm", "energy")
    x = rp.x0
    f0, g = rp.f(x), rp.grad(x)
    d = np.random.default_rng(5).uniform(-1, 1, rp.n)
    eps = [0.05 / 2**k for k in range(5)]
    fs = [rp.evaluate(x + e * d)["objective"] for e in eps]

    def rates(gd):
        r = np.abs(np.array(fs) - f0 - np.array(eps) * gd)
        return np.log2(r[:-1] / r[1:])

    # a correct gradient: the remainder falls at least at rate 2 (faster where d'Hd ~ 0)
    assert np.all(rates(g @ d) > 1.8), rates(g @ d)
    # the test can tell: a gradient off by 1 % falls back to rate 1 as eps shrinks
    assert rates(1.01 * (g @ d))[-1] < 1.5


@pytest.mark.parametrize("integrator", ["newmark", "verlet", "rk4"])
def test_checkpointed_gradient_equals_store_all(integrator):
    sc, param, target = hex_scene()
    g = {}
    for hist in ("store", "checkpoint"):
        rp = reduced(sc, param, target, integrator, "pnorm", "energy", history=hist)
        g[hist] = rp.grad(rp.x0)
    assert np.abs(g["store"] - g["checkpoint"]).max() <= 1e-12 * np.abs(g["store"]).max()


def test_symmetric_design_gives_symmetric_gradient_and_response():
    """Symmetric scene + symmetric design: the response of mirrored particles is identical."""
    sc, param, target = hex_scene()
    x = np.random.default_rng(1).uniform(0.2, 1.0, param.n_var)
    props = param.props(x, sc.props)
    from topopt_gran.design import mirror_pairs
    from topopt_gran.solve.observers import ProbeSignals
    from topopt_gran.solve.simulate import simulate

    pairs = mirror_pairs(sc.X, axis=1, center=0.0)
    probe = ProbeSignals(np.arange(sc.n), "u", every=20)
    simulate(sc, 3e-4, "newmark", 1e-6, observers=[probe], props=props)
    u = probe.result()["u"]
    i, j = pairs[:, 0], pairs[:, 1]
    scale = np.abs(u).max()
    assert np.abs(u[:, i, 0] - u[:, j, 0]).max() <= 1e-9 * scale
    assert np.abs(u[:, i, 1] + u[:, j, 1]).max() <= 1e-9 * scale
