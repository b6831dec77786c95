"""Shared builder of the intruder (topology) problems on the square packing (PROBLEMS.md).

A ``rows x cols`` steel square packing (20 x 20 by default) inside four Delrin
walls; every one of the ``(rows - 1) x (cols - 1)`` interstitial sites holds a
designed intruder particle (361 sites for 20 x 20). The striker is centred
on the horizontal symmetry axis, touching the first beads of the two central
rows, and the design is mirror-symmetric about that axis (190 variables for
20 x 20: 171 mirrored pairs plus the 19 sites on the axis).

Conventions fixed here (documented in docs/problems/):

- **Objective scale.** Energies are divided by the striker's kinetic energy
  (input energy); average objectives are additionally multiplied by the
  number of target beads, so ``mode="average"`` reads "time-averaged fraction
  of the input energy carried by the whole target group". Reaction forces are
  divided by ``F_ref``, the peak Hertz force of the striker hitting one free
  lattice bead head-on (closed form below).
- **Start design.** Unconstrained: uniform ``x0`` (default 0.5). With
  ``n_max > 0``: the uniform design on the volume equality
  (``xi = (n_max + (N - n_max) x_min) / N``), unless ``x0`` is given > 0.
- **Educated guess.** ``4 K`` intruders forming the outline of a triangle
  whose apex points at the striker: apex on the axis at site column ``c0``,
  two 45-degree arms ``(a -+ k, c0 + k)``, ``k = 1..K``, and the vertical back
  side at column ``c0 + K`` between the arm ends. ``K = 5`` (20 intruders,
  the ``n_max = 20`` budget), ``c0 = 2``; smaller packings use the largest
  ``K`` and ``c0`` that fit.
- **Precompression** (``F0``, N, default 0 = none; docs/precompression.md): every bead of the left
  (impact) face is pushed along +x by ``F0`` and every bead of the top face along -y by ``F0``,
  against the right and bottom walls, so each row and each column of beads is a chain carrying
  ``F0`` (a load along x alone leaves the rows free to slide along y where the sites are void).
  The loads stay on in the transient (dead loads), the striker hits the squeezed packing, and each
  design's run solves the static problem again (the gradient includes its adjoint).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.model import lattice
from topopt_gran.design import X_MIN, Penalty, ThreePhase, TwoPhase, Volume, parametrise, srv_constraints
from topopt_gran.errors import InputError
from topopt_gran.model.loads import Force
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, PeakValue, ReactionForce, Target
from topopt_gran.solve.static import precompress


#: ``x0`` of the intruder problems: 0 picks the start from the volume budget (module docstring).
X0_AUTO = Param("uniform start design; 0 = automatic (0.5, or the uniform design on the volume budget)",
                "", X_MIN, 1.0, auto=0.0)


#: ``F0`` of the square packings (module docstring, "Precompression").
F0_SQUARE = Param("static precompression: a force along +x on every bead of the left face and along -y on every "
                  "bead of the top face, held by the right and bottom walls; 0 = none", "N", 0.0, 1e4,
                  low_open=True, auto=0.0)


def packing(rows: int, cols: int, v0: float, geometry: str = "linearised", F0: float = 0.0):
    """The square packing with an intruder particle at every site (``scene.sites`` set), precompressed
    by ``F0`` (``pk.scene`` is then the squeezed one)."""
    if rows % 2 or rows < 4 or cols < 3:
        raise InputError(f"rows={rows}, cols={cols}: need an even rows >= 4 (centred striker) and cols >= 3")
    sites = [(r, c) for r in range(rows - 1) for c in range(cols - 1)]
    pk = lattice.square_packing(rows, cols, sites, "tc", striker="centre", v0=v0, geometry=geometry)
    pk.scene = precompress_square(pk, F0)
    return pk, sites


def precompress_square(pk, F0: float):
    """``pk.scene`` in equilibrium under ``F0`` on each bead of the left face (+x) and of the top face
    (-y), against the right and bottom walls (module docstring); ``pk.scene`` itself at ``F0 = 0``."""
    if F0 == 0:
        return pk.scene
    walls = pk.scene.elements.get("walls")
    missing = {"right", "bottom"} - set({} if walls is None else walls.tags)
    if missing:
        raise InputError(f"F0={F0:g} N presses the packing against its right and bottom walls, and it has no "
                         f"{' or '.join(sorted(missing))} wall: build it with walls (lattice.square_packing("
                         "walls=True)) or use F0=0")
    left = [pk.bead(r, 0) for r in range(pk.rows)]
    top = [pk.bead(0, c) for c in range(pk.cols)]
    return precompress(pk.scene, [Force(left, (F0 * len(left), 0.0)), Force(top, (0.0, -F0 * len(top)))])


def axis_y(pk) -> float:
    """y of the horizontal symmetry axis (between the two central bead rows)."""
    beads = [pk.bead(r, 0) for r in range(pk.rows)]
    return float(pk.scene.X[beads, 1].mean())


def triangle_sites(rows: int, cols: int, K: int = 5, c0: int = 2) -> list[tuple[int, int]]:
    """The educated guess: outline of a triangle of ``4 K`` sites pointing at the striker."""
    a = (rows - 2) // 2  # site row on the axis
    K = max(1, min(K, a, cols - 2))
    c0 = max(0, min(c0, cols - 2 - K))
    out = [(a, c0)]
    for k in range(1, K + 1):
        out += [(a - k, c0 + k), (a + k, c0 + k)]
    out += [(r, c0 + K) for r in range(a - K + 1, a + K)]
    return sorted(set(out))


def site_design(param, pk, sites, chosen, on: float = 1.0, off: float = X_MIN, field_block: int = 0) -> np.ndarray:
    """``x`` with the sites ``chosen`` at ``on`` and the others at ``off`` (existence block)."""
    chosen = set(map(tuple, chosen))
    ent = np.array([1.0 if s in chosen else 0.0 for s in sites])
    G = param.map.n_groups
    x = np.full(param.n_var, off)
    P = param.map.P[param.law.fields[field_block]]
    hit = P.T @ ent  # > 0 for variables reading a chosen site
    x[field_block * G:(field_block + 1) * G] = np.where(hit[field_block * G:(field_block + 1) * G] > 0, on, off)
    return x


def hertz_peak_force(scene, i: int, j: int) -> float:
    """Peak force of particle ``i`` hitting a free particle ``j`` head-on at the striker speed:
    ``delta_max = (5 m* v^2 / (4 A))^(2/5)``, ``F = A delta_max^(3/2)``, ``m* = m_i m_j / (m_i + m_j)``."""
    p = scene.props
    E, nu, R, m = p.E, p.nu, p.R, p.mass
    A = 4 * E[i] * E[j] * np.sqrt(R[i] * R[j] / (R[i] + R[j])) / (3 * (E[i] * (1 - nu[j]**2) + E[j] * (1 - nu[i]**2)))
    v = float(np.linalg.norm(scene.velocity0[i]))
    ms = m[i] * m[j] / (m[i] + m[j])
    dmax = (5 * ms * v**2 / (4 * A)) ** 0.4
    return float(A * dmax**1.5)


def energy_problem(name: str, targets: dict, alpha: float, *, rows: int, cols: int, v0: float, t_end: float,
                   n_max: int, S: float, T: float, mode: str, p: float, q: float, x0: float, w: float,
                   guess_k: int, integrator: str, dt: float, time: str, description: str,
                   srv: bool = True, F0: float = 0.0) -> Problem:
    """``dispersion`` / ``deflection``: TwoPhase('tc') at every site, an energy objective.

    ``targets``: ``{group name: bead indices}`` (pooled into one target of sign ``alpha``).
    """
    pk, sites = packing(rows, cols, v0, F0=F0)
    sc = pk.scene
    law = TwoPhase("tc", p=p, q=q)
    param = parametrise(sc, law, mirror_y=axis_y(pk))
    for g, idx in targets.items():
        sc.groups[g] = np.asarray(idx, dtype=np.int64)
    guess = triangle_sites(rows, cols, K=guess_k)
    spec = energy_spec(sc, param, name, targets, alpha, n_max=n_max, srv=srv, x0=x0, S=S, T=T, mode=mode,
                       time=time, w=w, integrator=integrator, dt=dt, where=f"this {rows} x {cols} packing",
                       benchmarks={f"educated guess ({len(guess)})": site_design(param, pk, sites, guess)})
    sc.groups["educated_guess"] = np.array([pk.site_particle[s] for s in guess], dtype=np.int64)
    prob = Problem(name, sc, t_end, optimization=spec, description=description + _precompressed(F0))
    prob.packing, prob.sites = pk, sites
    return prob


def energy_spec(sc, param, name: str, targets: dict, alpha: float, *, n_max: int, srv: bool, x0: float, S: float,
                T: float, mode: str, time: str, w: float, integrator: str, dt: float, where: str,
                benchmarks: dict | None = None) -> OptimizationSpec:
    """The energy objective of an intruder problem on ``param``'s sites: the nested p-norm of the
    energy of the pooled ``targets`` beads (sign ``alpha``), the ``n_max`` volume (+ SRV) budget and
    the automatic start; benchmarks: no intruders, every site, plus ``benchmarks``. Sets the
    scene's ``targets`` group. ``where`` names the packing in the ``n_max`` error."""
    tgt = np.unique(np.concatenate([np.asarray(v) for v in targets.values()]))
    sc.groups["targets"] = tgt
    N = int(param.map.designed("xi").sum())
    if n_max > N:
        raise InputError(f"--set n_max={n_max} is out of range: {where} has {N} designed "
                         f"sites; give 0 (unconstrained) .. {N}")
    constraints = (srv_constraints(n_max, param.map) if srv else [Volume(n_max, param.map, equality=True)]) \
        if n_max > 0 else []
    if x0 <= 0:  # automatic start
        x0 = (n_max + (N - n_max) * X_MIN) / N if n_max > 0 else 0.5
    x_start = np.full(param.n_var, float(x0))

    def objective():
        return NestedPNorm([Target(ParticleEnergy(tgt), alpha, name=name)], S=S, T=T, mode=mode, time=time)

    def peak():
        return PeakValue(ParticleEnergy(tgt))

    scale = (len(tgt) if mode == "average" else 1.0) / sc.input_energy()
    return OptimizationSpec(
        parametrisation=param, objective=objective, peak=peak, constraints=constraints,
        penalty=Penalty(w) if w > 0 else None, x0=x_start,
        benchmarks={"no intruders": param.lower.copy(), "all sites": np.ones(param.n_var), **(benchmarks or {})},
        integrator=integrator, dt=dt, objective_scale=scale,
        # the goal of a peak problem is the plain peak (PROBLEMS.md's baselines are stated in it);
        # an average objective is its own goal
        criterion="peak" if mode == "pnorm" else "objective", peak_sign=alpha,
    )


def layered_problem(name: str, *, rows: int, cols: int, v0: float, t_end: float, variant: str, S: float, T: float,
                    mode: str, p: float, q: float, x0: float, w: float, integrator: str, dt: float,
                    time: str, F0: float = 0.0) -> Problem:
    """``layered``: reaction forces on the walls; three-phase (empty/steel/brass) or two-phase
    (left-half sites TC, right-half brass)."""
    pk, sites = packing(rows, cols, v0, F0=F0)
    sc = pk.scene
    walls = sc.elements["walls"]
    ya = axis_y(pk)
    if variant == "three_phase":
        law = ThreePhase("steel", "brass", p=p, q=q)
        param = parametrise(sc, law, mirror_y=ya, ranges={"phi": (0.0, 1.0)})
        G = param.map.n_groups
        bench = {"no intruders": param.lower.copy(),
                 "all steel": np.ones(param.n_var),
                 "all brass": np.concatenate([np.ones(G), np.full(G, X_MIN)])}
    elif variant == "two_phase":
        xs = sc.X[sc.sites, 0]
        x_mid = 0.5 * (xs.min() + xs.max())
        left = xs < x_mid - 1e-9 * abs(x_mid)
        law = TwoPhase(np.where(left, "tc", "brass").tolist(), p=p, q=q)
        param = parametrise(sc, law, mirror_y=ya)
        bench = {"no intruders": param.lower.copy(), "all sites": np.ones(param.n_var)}
        sc.groups["tc_sites"] = sc.sites[left]
        sc.groups["brass_sites"] = sc.sites[~left]
    else:
        raise InputError(f"variant={variant!r}: use 'three_phase' or 'two_phase'")
    nodes = walls.nodes[:, 0]
    tb = np.concatenate([walls.tags["top"], walls.tags["bottom"]])
    end = np.asarray(walls.tags["right"])
    sc.groups["top_bottom"] = np.unique(nodes[tb])
    sc.groups["end"] = np.unique(nodes[end])
    sc.groups["targets"] = np.unique(nodes[np.concatenate([tb, end])])
    sc.groups["energy"] = sc.groups["end"]  # the energy curve shown for this problem: end-wall beads
    f_ref = hertz_peak_force(sc, sc.striker, pk.bead(rows // 2, 0))

    def objective():
        return NestedPNorm([Target(ReactionForce("walls", tb), -1.0, name="top+bottom"),
                            Target(ReactionForce("walls", end), 1.0, name="end")],
                           S=S, T=T, mode=mode, time=time)

    def peak():  # the plain peak reported: the end-wall reaction force (N)
        return PeakValue(ReactionForce("walls", end))

    x_start = np.full(param.n_var, float(x0))
    spec = OptimizationSpec(
        parametrisation=param, objective=objective, peak=peak, penalty=Penalty(w) if w > 0 else None,
        x0=x_start, benchmarks=bench, integrator=integrator, dt=dt, objective_scale=1.0 / f_ref,
        peak_label="end-wall contact force, max over the contacts", peak_unit="N",
    )
    desc = ("square packing, wall reaction forces: max top+bottom, min end; "
            + ("each site empty/steel/brass" if variant == "three_phase" else "left sites TC, right sites brass"))
    prob = Problem(name, sc, t_end, optimization=spec, description=desc + _precompressed(F0))
    prob.packing, prob.sites, prob.force_ref = pk, sites, f_ref
    return prob


def _precompressed(F0: float) -> str:
    return f", precompressed by F0 = {F0:g} N" if F0 else ""


def central(n: int, k: int = 8) -> np.ndarray:
    """The ``min(k, n)`` central indices of ``0..n-1``."""
    k = min(k, n)
    s = (n - k) // 2
    return np.arange(s, s + k)


__all__ = ["F0_SQUARE", "axis_y", "central", "energy_problem", "energy_spec", "hertz_peak_force", "layered_problem",
           "packing", "precompress_square", "site_design", "triangle_sites"]
