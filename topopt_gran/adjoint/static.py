"""The gradient through a static precompression: the static problem's adjoint, added to the transient's.

A precompressed transient starts in the equilibrium ``S(u*, p) = 0`` of its loads
(``solve.static``), which moves with the design ``p`` (the Hertz constants of E, nu, R; masses do
not enter it). With ``f`` the transient's response,

    df/dp = (df/dp at fixed u*)  -  lam^T dS/dp (u*),      K_T(u*) lam = (df/du*)^T

(docs/precompression.md, "Gradient through the static state"). The first term is the transient
sweep's; this module adds the second, with one CHOLMOD solve of the tangent at equilibrium
(``StaticState.solve_tangent``, the static solve's symbolic analysis reused).

``df/du*``: the transient starts from the scene rebased on ``u*`` (each contact's ``delta0`` is its
compression there). For contacts whose compression is linear in the displacement (the linearised
geometry; checked) a run rebased on ``u* + du`` is the run rebased on ``u*`` started from
``u_0 = du``, so ``df/du*`` is the sweep's ``df/du_0`` (``Sensitivity.g_u0``) with two additions:

- a dead load's potential ``-F n . u`` is measured from the static state in both runs, so the
  shifted run counts ``-F n . du`` more in the energy of a target particle that carries a load:
  ``+ sum_n c_{j,n} F n`` (``c`` the response's weights of that particle's energy, ``weights_c``);
- a held particle (the striker) is carried with the mean of its neighbours and slid along its
  velocity until it just touches (``solve.static._carry``): its ``du`` is that map's derivative,
  the touching contact's compression kept at zero.

The loads' own sensitivity: ``df/dF_k = (df/dF_k at fixed u*) + lam_i . n_k`` for a dead load of
magnitude ``F_k`` along ``n_k`` on particle ``i`` (``dS/dF_k = -n_k``), summed per ``Force``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.element import get_element_type
from topopt_gran.model.loads import LOAD_GROUP
from topopt_gran.responses.quantities import QuantityKind

#: Largest departure from linearity in the displacement, relative to the compression, that a
#: contact's rebase may show for ``df/du*`` to be the initial-displacement sensitivity.
LINEAR_TOL = 1e-9


@dataclass
class StaticGradient:
    """What the static problem adds to a precompressed transient's gradient."""

    props: dict  # prop -> (n,): -lam^T dS/dprop, per particle
    loads: np.ndarray  # df/d(magnitude) of each Force of the precompression (N^-1 x response unit)
    lam: np.ndarray  # the static adjoint, flat (zero off the static problem's dofs)
    du: np.ndarray  # df/du*, flat: the right-hand side it solves with


def static_gradient(state, system, sens, response) -> StaticGradient:
    """The static term of the gradient of ``response`` (swept: ``sens``) for a transient of ``system``
    that started from ``state`` (``solve.static.StaticState``)."""
    require_linear(state)
    if sens.g_u0 is None:
        raise InputError("the gradient through a static precompression needs the sweep's sensitivity to the "
                         "initial displacement (Sensitivity.g_u0), which this integrator's adjoint does not give; "
                         "use newmark, verlet or rk4")
    du = sens.g_u0 + _dead_load_energy(system, response)
    du = _fold_held(state, du)
    lam = np.zeros(system.ndof)
    idx = state.free_dofs
    lam[idx] = state.solve_tangent(du[idx])
    _, g_params = state.system.adjoint_products(state.u.ravel(), lam)
    props = state.system.props_gradient(np.zeros(state.system.n), [-g for g in g_params])
    return StaticGradient(props, _load_gradients(state, system, sens, lam), lam, du)


def require_linear(state) -> None:
    """An InputError unless every element group's rebase is affine in the displacement (then a run
    rebased on ``u* + du`` is one rebased on ``u*`` started from ``du``)."""
    U = state.u
    for name, g in state.loaded.elements.items():
        etype = get_element_type(g.kind)
        d0, d1, d2 = (etype.rebase(g, a * U, state.loaded.X).data for a in (0.0, 1.0, 2.0))
        for key, v1 in d1.items():
            if not np.issubdtype(np.asarray(v1).dtype, np.floating):
                continue
            bend = np.abs(d2[key] - 2.0 * v1 + d0[key]).max(initial=0.0)
            if bend > LINEAR_TOL * max(np.abs(v1 - d0[key]).max(initial=0.0), 1e-300):
                raise InputError(
                    f"the gradient through the static state needs contacts whose compression is linear in the "
                    f"displacement: element group {name!r} ({g.kind}) is not; build the scene with "
                    "geometry='linearised'")


def _dead_load_energy(system, response) -> np.ndarray:
    """``sum_n c_{j,n} F n`` on the particles whose energy the response weighs and that carry a dead
    load: what a run started from ``du`` counts less than one rebased on ``u* + du``."""
    out = np.zeros((system.n, system.dim))
    loads = [bg for bg in system.groups if bg.etype.name == "dead_load"]
    if not loads:
        return out.ravel()
    targets = getattr(response, "targets", None)
    if targets is None or not hasattr(response, "weights_c"):
        raise InputError(f"the gradient through the static state needs the response's per-step weights of "
                         f"its targets (NestedPNorm.weights_c); {type(response).__name__} has none")
    for k, target in enumerate(targets):
        q = target.quantity
        if q.kind is not QuantityKind.ENERGY:
            continue  # a force quantity does not count the loads' potential
        weight = np.zeros(system.n)
        weight[q.idx] = response.weights_c(k, 0, response.n_steps + 1).sum(axis=0)
        for bg in loads:
            i = bg.group.nodes[:, 0]
            np.add.at(out, i, (bg.etype.energy_share * weight[i] * bg.params[:, 0])[:, None] * bg.group.data["n"])
    return out.ravel()


def _fold_held(state, du: np.ndarray) -> np.ndarray:
    """``du`` with each held particle's share handed to the particles it is carried with (the
    transpose of the carry's derivative), and zero on the held particles."""
    n, d = state.u.shape
    G = du.reshape(n, d).copy()
    held = set(int(h) for h in state.held)
    for h in state.held:
        g_h = G[h].copy()
        G[h] = 0.0
        for j, share in _carry_derivative(state, int(h), held).items():
            G[j] += share.T @ g_h
    return G.ravel()


def _carry_derivative(state, h: int, held: set) -> dict:
    """``{j: d U_h / d U_j}`` (``(d, d)`` blocks) of the carry of held particle ``h``:
    ``U_h = mean(U_N) + t d`` (``N`` its neighbours, ``d`` its velocity's direction), ``t`` such that
    the touching contact's compression ``delta_c`` stays zero: ``dt = -(b_h . dmean + b_o . dU_o) / (b_h . d)``."""
    scene, X, U = state.loaded, state.loaded.X, state.u
    dim = X.shape[1]
    rows = [(g, k) for g in scene.elements.values() for k in np.flatnonzero((g.nodes == h).any(axis=1))
            if g.nodes.shape[1] > 1]
    neighbours = sorted({int(i) for g, k in rows for i in g.nodes[k] if int(i) not in held})
    if not neighbours:
        return {}
    mean = np.eye(dim) / len(neighbours)
    J = {j: mean.copy() for j in neighbours}
    speed = np.linalg.norm(scene.velocity0[h])
    touching = _touching_contact(rows, U, X, h, state.system.props.R[h]) if speed > 0 else None
    if touching is None:
        return J
    g, k = touching
    b = get_element_type(g.kind).gap_gradient(U, X, g.subset(np.array([k])))[0].reshape(-1, dim)
    nodes = [int(i) for i in g.nodes[k]]
    b_h = b[nodes.index(h)]
    direction = scene.velocity0[h] / speed
    along = direction[:, None] / float(b_h @ direction)  # dU_h = mean dU_N - along (b . dU)
    for j in neighbours:
        J[j] -= along @ (b_h[None, :] @ mean)
    for o, b_o in zip(nodes, b):
        if o != h and o not in held:
            J.setdefault(o, np.zeros((dim, dim)))
            J[o] -= along @ b_o[None, :]
    return J


def _touching_contact(rows, U, X, h: int, R_h: float):
    """The contact of ``h`` that closes first along its slide (the largest compression, within
    1e-9 of its radius of zero), or None when the slide found nothing to touch."""
    best, best_delta = None, -np.inf
    for g, k in rows:
        etype = get_element_type(g.kind)
        if not hasattr(etype, "delta"):
            continue
        delta = float(etype.delta(U, X, g.subset(np.array([k])))[0])
        if delta > best_delta:
            best, best_delta = (g, k), delta
    return best if best_delta > -1e-9 * R_h else None


def _load_gradients(state, system, sens, lam: np.ndarray) -> np.ndarray:
    """``df/d|F|`` of each ``Force`` of the precompression: per dead load ``(df/dF_k at fixed u*) +
    lam_i . n_k``, averaged over the particles a Force shares its magnitude among."""
    pre = state.scene.precompression
    forces = pre.forces()
    gi = next((i for i, bg in enumerate(system.groups) if bg.name == LOAD_GROUP), None)
    if gi is None:
        return np.zeros(len(forces))
    bg = system.groups[gi]
    L = lam.reshape(system.n, system.dim)
    per_element = sens.g_params[gi][:, 0] + np.einsum("kc,kc->k", L[bg.group.nodes[:, 0]], bg.group.data["n"])
    before = pre.base.elements.get(LOAD_GROUP)  # dead loads the scene had already come first
    out, start = np.zeros(len(forces)), 0 if before is None else len(before)
    for i, force in enumerate(forces):
        if not np.any(force.vector):
            continue  # a zero force adds no element
        m = len(force.particles(state.loaded))
        out[i] = per_element[start:start + m].mean()
        start += m
    return out


__all__ = ["StaticGradient", "require_linear", "static_gradient"]
