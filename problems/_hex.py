"""Shared builder of the hexagonal material-optimisation problems (PROBLEMS.md).

Every lattice bead is steel, PTFE or in between (``MaterialLaw``, field phi:
1 = steel, x_min -> exactly PTFE), mirror-symmetric about the horizontal axis
(33 variables for k = 5). Objective: a nested p-norm of particle total
energy over the problem's target beads, scaled by the input energy.

``F0`` (N, default 0 = none; docs/precompression.md): every bead of the left (impact) face is
pushed along +x by ``F0`` against the walls of the far side (right, upper right, lower right),
the striker hits the squeezed packing, and each design's run solves the static problem again.
"""
from __future__ import annotations

import numpy as np

from topopt_gran.model import lattice
from topopt_gran.design import MaterialLaw, Penalty, parametrise
from topopt_gran.errors import InputError
from topopt_gran.model.loads import Force
from topopt_gran.model.parameters import Param
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, PeakValue, Target
from topopt_gran.solve.static import precompress

#: ``F0`` of the hexagonal problems (module docstring).
F0_HEX = Param("static precompression: a force along +x on every bead of the left face, held by the walls of the "
               "right side; 0 = none", "N", 0.0, 1e4, low_open=True, auto=0.0)
#: The walls that hold the left face's load.
HOLDING_WALLS = ("right", "upper_right", "lower_right")


def phi_for_modulus(law: MaterialLaw, E_target: float) -> float:
    """The phase value whose interpolated Young's modulus is ``E_target`` (bisection)."""
    lo, hi = 0.0, 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        E = law({"phi": np.array([mid])})["E"][0]
        lo, hi = (mid, hi) if E < E_target else (lo, mid)
    return 0.5 * (lo + hi)


def hex_problem(name: str, targets: list[tuple[str, float]], k: int, v0: float, t_end: float,
                w: float, E0_ratio: float, p: float, S: float, T: float, mode: str,
                integrator: str, dt: float, time: str, F0: float = 0.0) -> Problem:
    """``targets``: ``[(face name or "centre", alpha), ...]``; several faces of one
    sign are one target (their beads are pooled)."""
    hx = lattice.hex_packing(k, v0=v0)
    sc = precompress_hex(hx, F0)
    for face, idx in hx.faces.items():
        sc.groups[face] = idx
    law = MaterialLaw("steel", "ptfe", p=p)
    param = parametrise(sc, law, mirror_y=0.0, ranges={"phi": (0.0, 1.0)})
    pooled = {}
    for face, alpha in targets:
        pooled.setdefault(alpha, []).append(hx.faces[face])
    tgt = {alpha: np.unique(np.concatenate(parts)) for alpha, parts in pooled.items()}
    # the adjoint ranks steel/PTFE flips poorly here, a coarser transient well (docs/optimisers.md)
    spec = material_spec(sc, param, tgt, w=w, E0_ratio=E0_ratio, S=S, T=T, mode=mode, integrator=integrator,
                         dt=dt, time=time, optimizer="screened_bga")
    return Problem(name, sc, t_end, optimization=spec,
                   description=f"hexagonal packing (k = {k}), steel/PTFE material design"
                               + (f", precompressed by F0 = {F0:g} N" if F0 else ""))


def material_spec(sc, param, tgt: dict, *, w: float, E0_ratio: float, S: float, T: float, mode: str,
                  integrator: str, dt: float, time: str, optimizer: str | None = None) -> OptimizationSpec:
    """The steel/PTFE energy objective: ``tgt`` maps a sign ``alpha`` to its target beads (one
    nested p-norm target each, scaled by the input energy); start: every bead at ``E0_ratio`` of
    steel's modulus; benchmarks: uniform steel, uniform PTFE; ``optimizer``: the recommended one
    (``OptimizationSpec.optimizer``). Sets the scene's ``targets`` group."""
    law = param.law
    sc.groups["targets"] = np.unique(np.concatenate(list(tgt.values())))

    def objective():
        return NestedPNorm([Target(ParticleEnergy(idx), alpha, name=f"alpha={alpha:+g}")
                            for alpha, idx in tgt.items()], S=S, T=T, mode=mode, time=time)

    def peak():
        return PeakValue(ParticleEnergy(sc.groups["targets"]))

    # x0: the phase whose modulus is E0_ratio * E_steel (the thesis's E = 1/4 E_steel)
    phi0 = phi_for_modulus(law, E0_ratio * law({"phi": np.array([1.0])})["E"][0])
    return OptimizationSpec(
        parametrisation=param, objective=objective, peak=peak,
        penalty=Penalty(w) if w > 0 else None, x0=param.map.x_for({"phi": phi0}),
        benchmarks={"uniform steel": np.ones(param.n_var), "uniform PTFE": param.lower.copy()},
        integrator=integrator, dt=dt, objective_scale=1.0 / sc.input_energy(),
        optimizer=optimizer,
        peak_sign=1.0 if all(alpha > 0 for alpha in tgt) else -1.0,
    )


def precompress_hex(hx, F0: float):
    """``hx.scene`` in equilibrium under ``F0`` on each bead of the left face (+x), held by the
    walls of the right side; ``hx.scene`` itself at ``F0 = 0``."""
    if F0 == 0:
        return hx.scene
    walls = hx.scene.elements.get("walls")
    missing = set(HOLDING_WALLS) - set({} if walls is None else walls.tags)
    if missing:
        raise InputError(f"F0={F0:g} N presses the packing against the walls of its right side, and it has no "
                         f"{', '.join(sorted(missing))} wall: build it with lattice.hex_packing (six walls) or "
                         "use F0=0")
    left = hx.faces["left"]
    return precompress(hx.scene, [Force(left, (F0 * len(left), 0.0))])
