"""Property-based tests (hypothesis) over random small scenes and designs.

Scenes: square packings of 2..4 x 2..4 steel beads, intruders (tc, brass, steel
or PTFE) at a random subset of the sites, walls or not, the striker on a
random row at 1e-3..1 m/s. Short runs (about 2e-4 s). Properties:

- **no NaN**: every state of the run is finite (``simulate`` raises
  ``InstabilityError`` otherwise) and the final state is finite.
- **energy drift bounded** (largest ``|E(t) - E(0)| / E(0)`` over the run):
  velocity Verlet at dt = 5e-8 s (its default) or 1e-7 s: below
  ``1e-5 (dt / 5e-8)^2``; Newmark (average acceleration) at dt = 1e-6 s (its
  default) or 5e-7 s: below ``2e-3 (dt / 1e-6)^2``. Observed maxima over
  random scenes: about 5e-7 and 3.2e-4 at the defaults (both second order),
  so the bounds hold with a margin of about 6 to 20.
- **action = reaction**: at any displacement ``u``, the internal forces of the
  particle-particle contacts sum to zero over all particles, and the total
  internal force equals the sum of the wall contact forces ``F_k n_k`` (the
  force the particles push the walls with; the walls' reaction is its
  negative).
- **gradient finite**: ``ReducedProblem.grad`` of the hexagonal material
  problems (k = 3, 11 variables) at a random design in the bounds, random
  impact speed, Newmark or Verlet, is finite and has one entry per variable.
"""
from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from topopt_gran.model import lattice
from topopt_gran.solve.assembly import System
from topopt_gran.solve.simulate import simulate

#: ``TOPOPT_GRAN_EXAMPLES=300`` runs every property on that many fresh random examples (a stress run);
#: by default a fixed (derandomised) set of 20-30 examples keeps the suite fast and repeatable.
STRESS = int(os.environ.get("TOPOPT_GRAN_EXAMPLES", "0"))
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=not STRESS)


def examples(n: int) -> int:
    return STRESS or n

#: Energy-drift bound at each integrator's default step; it scales with dt^2.
DRIFT_BOUND = {"verlet": (5e-8, 1e-5), "newmark": (1e-6, 2e-3)}


@st.composite
def packings(draw):
    rows, cols = draw(st.integers(2, 4)), draw(st.integers(2, 4))
    all_sites = [(r, c) for r in range(rows - 1) for c in range(cols - 1)]
    sites = draw(st.lists(st.sampled_from(all_sites), unique=True, max_size=len(all_sites)))
    material = draw(st.sampled_from(["tc", "brass", "steel", "ptfe"]))
    v0 = draw(st.floats(1e-3, 1.0))
    row = draw(st.integers(0, rows - 1))
    walls = draw(st.booleans())
    pk = lattice.square_packing(rows, cols, sites, material, striker=("row", row), v0=v0, walls=walls)
    return pk.scene


@settings(max_examples=examples(25), **SETTINGS)
@given(scene=packings(), integrator=st.sampled_from(["verlet", "newmark"]), other_dt=st.booleans())
def test_runs_stay_finite_and_conserve_energy(scene, integrator, other_dt):
    dt0, bound0 = DRIFT_BOUND[integrator]
    dt = dt0 * ((0.5 if integrator == "newmark" else 2.0) if other_dt else 1.0)
    run = simulate(scene, 2e-4, integrator, dt)
    s = run.final_state
    assert np.isfinite(s.u).all() and np.isfinite(s.v).all() and np.isfinite(s.a).all()
    assert run.energy_drift < bound0 * (dt / dt0) ** 2, (integrator, dt, run.energy_drift)


@settings(max_examples=examples(30), **SETTINGS)
@given(scene=packings(), seed=st.integers(0, 2**32 - 1), scale=st.floats(1e-8, 1e-5))
def test_contact_forces_are_action_reaction(scene, seed, scale):
    rng = np.random.default_rng(seed)
    u = rng.normal(scale=scale, size=scene.n * scene.dim)  # compresses some contacts, opens others
    scene.validate()
    system = System(scene)
    total = system.internal_force(u).reshape(scene.n, scene.dim).sum(axis=0)
    pp = dict(scene.elements)
    pp.pop("walls", None)
    from dataclasses import replace

    S_pp = System(replace(scene, elements=pp)).internal_force(u).reshape(scene.n, scene.dim)
    size = np.abs(S_pp).sum() + 1e-300
    assert np.all(np.abs(S_pp.sum(axis=0)) <= 1e-12 * size)  # particle-particle: sums to zero
    wall = np.zeros(scene.dim)
    for bg, F in zip(system.groups, system.contact_forces(u)):
        if bg.name == "walls":
            wall = (F[:, None] * bg.group.data["n"]).sum(axis=0)
    ref = np.abs(system.internal_force(u)).sum() + 1e-300
    assert np.allclose(total, wall, rtol=0, atol=1e-12 * ref)  # the rest is what the walls take


@settings(max_examples=examples(20), **SETTINGS)
@given(name=st.sampled_from(["hex_min_end", "hex_max_sides"]), integrator=st.sampled_from(["newmark", "verlet"]),
       v0=st.floats(1e-3, 1.0), seed=st.integers(0, 2**32 - 1))
def test_gradient_is_finite_at_random_designs(name, integrator, v0, seed):
    from topopt_gran.model.problem import build_problem
    from topopt_gran.reduced.functional import ReducedProblem

    prob = build_problem(name, {"k": 3, "v0": v0, "t_end": 1e-4})
    dt = 2e-6 if integrator == "newmark" else 5e-8
    rp = ReducedProblem(prob, integrator=integrator, dt=dt)
    x = rp.lower + np.random.default_rng(seed).random(rp.n) * (rp.upper - rp.lower)
    f, g = rp.f(x), rp.grad(x)
    assert np.isfinite(f) and g.shape == (rp.n,) and np.isfinite(g).all()
    assert np.abs(g).max() > 0  # the design matters
