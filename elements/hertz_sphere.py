"""Hertz sphere-sphere contact (MODEL.md section 2), two geometric variants.

``hertz_sphere`` (linearised, the reference model): compression
``delta = delta0 + (u_i - u_j) . e_ij`` with the fixed reference direction
``e_ij``; ``S_i = F e``, ``S_j = -F e``; ``K_e = k [[e e^T, -e e^T], [-e e^T, e e^T]]``.

``hertz_sphere_exact``: ``delta = delta0 + R_i + R_j - |x_j - x_i|`` with
``x = X + u``; the direction ``n = (x_j - x_i)/L`` follows the motion, and the
tangent carries the geometric term ``-F/L (I - n n^T)`` in each block.

Static data per element: ``e`` (reference unit vector i -> j), ``delta0``.
"""
from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import overload

from topopt_gran.errors import InputError
from topopt_gran.model.element import CompiledKernels, ElementType, register

from ._hertz import HertzContact, hertz_energy, hertz_force, hertz_stiffness, kernel_nodes, prefactor_and_grad


# ---------------------------------------------------------------------------
# kernels: linearised geometry
def with_overlap(delta0, k, x):
    """``delta0[k] + x``: element k's compression from its initial overlap and ``x``, the first
    term of its relative displacement; ``x`` alone where ``delta0`` is None. The compiled kernels
    of a group whose initial overlaps are all zero (no precompression) are given None (the
    ``_touch`` kernels): each contact then loads one array fewer, 1.05-1.3x a force or adjoint pass
    (``benchmarks/kernel_floor.py --overlaps``). The results are the same bits: adding a zero
    changes nothing but the sign of a zero sum, and a compression <= 0 gives no force. Defined
    here, beside its callers: numba's cache of a kernel sees the edits of its own file only."""
    return x if delta0 is None else delta0[k] + x


@overload(with_overlap, inline="always")
def _with_overlap(delta0, k, x):
    if isinstance(delta0, types.NoneType):
        return lambda delta0, k, x: x
    return lambda delta0, k, x: delta0[k] + x


@njit(cache=True, inline="always")
def _gap(u, i, j, e, k, delta0):
    """Compression of element k: ``delta0[k] + (u_i - u_j) . e_k``, summed in the order of c
    (``delta0`` None: no initial overlap, ``with_overlap``). Written out for d = 2 and 3 (the same
    sums in the same order): a loop of unknown length per element kept the generic kernels at a
    quarter (d = 2) to a half (d = 3) of this speed."""
    d = e.shape[1]
    first = with_overlap(delta0, k, (u[i, 0] - u[j, 0]) * e[k, 0])
    if d == 2:
        return first + (u[i, 1] - u[j, 1]) * e[k, 1]
    if d == 3:
        return (first + (u[i, 1] - u[j, 1]) * e[k, 1]) + (u[i, 2] - u[j, 2]) * e[k, 2]
    s = first
    for c in range(1, d):
        s += (u[i, c] - u[j, c]) * e[k, c]
    return s


@njit(cache=True)
def _lin_delta(u, nodes, e, delta0):
    n_el, d = e.shape
    out = np.empty(n_el)
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        out[k] = s
    return out


@njit(cache=True)
def _lin_add_force(u, nodes, e, delta0, A, out):
    """Accumulate S(u) into out; return the group's potential energy (phi = 2/5 F delta)."""
    n_el, d = e.shape
    energy = 0.0
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        if s > 0.0:
            F = A[k] * s * np.sqrt(s)
            energy += 0.4 * F * s
            for c in range(d):
                out[i, c] += F * e[k, c]
                out[j, c] -= F * e[k, c]
    return energy


@njit(cache=True)
def _lin_add_force_2d(u, nodes, e, delta0, A, out):
    """``_lin_add_force`` unrolled for d = 2 (the hot loop of explicit runs; ~1.4x faster)."""
    energy = 0.0
    for k in range(nodes.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        ex, ey = e[k, 0], e[k, 1]
        s = with_overlap(delta0, k, (u[i, 0] - u[j, 0]) * ex) + (u[i, 1] - u[j, 1]) * ey
        if s > 0.0:
            F = A[k] * s * np.sqrt(s)
            energy += 0.4 * F * s
            fx, fy = F * ex, F * ey
            out[i, 0] += fx
            out[i, 1] += fy
            out[j, 0] -= fx
            out[j, 1] -= fy
    return energy


@njit(cache=True)
def _lin_stiffness(u, nodes, e, delta0, A):
    n_el, d = e.shape
    K = np.zeros((n_el, 2 * d, 2 * d))
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        kk = hertz_stiffness(A[k], s)
        if kk == 0.0:
            continue
        for a in range(d):
            for b in range(d):
                v = kk * e[k, a] * e[k, b]
                K[k, a, b] = v
                K[k, d + a, d + b] = v
                K[k, a, d + b] = -v
                K[k, d + a, b] = -v
    return K


@njit(cache=True)
def _lin_energies(u, nodes, e, delta0, A, out):
    """``out[k]``: element k's potential energy (the compiled kernels' ``energy``)."""
    for k in range(e.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        out[k] = hertz_energy(A[k], s)


@njit(cache=True)
def _lin_energies_2d(u, nodes, e, delta0, A, out):
    """``_lin_energies`` for d = 2, ``_gap``'s sums written in place: the same bits, 1.5x as fast
    (the energies a recording run computes every step; benchmarks/recording_cost.py --kernels)."""
    for k in range(nodes.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        s = with_overlap(delta0, k, (u[i, 0] - u[j, 0]) * e[k, 0]) + (u[i, 1] - u[j, 1]) * e[k, 1]
        out[k] = hertz_energy(A[k], s)


@njit(cache=True)
def _lin_stiffness_product(u, nodes, e, delta0, A, w, out):
    """out += K(u) w, element by element: k e (e . (w_i - w_j)) on i, minus on j."""
    n_el, d = e.shape
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        if s <= 0.0:
            continue
        kk = hertz_stiffness(A[k], s)
        proj = 0.0
        for c in range(d):
            proj += (w[i, c] - w[j, c]) * e[k, c]
        proj *= kk
        for c in range(d):
            out[i, c] += proj * e[k, c]
            out[j, c] -= proj * e[k, c]


@njit(cache=True)
def _lin_force_A_vjp(u, nodes, e, delta0, lam):
    """lam_e . dS_e/dA = delta^{3/2} e . (lam_i - lam_j)."""
    n_el, d = e.shape
    out = np.zeros((n_el, 1))
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        if s > 0.0:
            proj = 0.0
            for c in range(d):
                proj += (lam[i, c] - lam[j, c]) * e[k, c]
            out[k, 0] = s * np.sqrt(s) * proj
    return out


@njit(cache=True)
def _lin_stiffness_product_2d(u, nodes, e, delta0, A, w, out):
    """``_lin_stiffness_product`` unrolled for d = 2 (the adjoint's hot loop)."""
    for k in range(nodes.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        ex, ey = e[k, 0], e[k, 1]
        s = with_overlap(delta0, k, (u[i, 0] - u[j, 0]) * ex) + (u[i, 1] - u[j, 1]) * ey
        if s > 0.0:
            proj = 1.5 * A[k] * np.sqrt(s) * ((w[i, 0] - w[j, 0]) * ex + (w[i, 1] - w[j, 1]) * ey)
            out[i, 0] += proj * ex
            out[i, 1] += proj * ey
            out[j, 0] -= proj * ex
            out[j, 1] -= proj * ey


@njit(cache=True)
def _lin_energy_vjp(u, nodes, e, delta0, A, w, gu):
    """gu += w_e dphi_e/du (= w_e S_e); returns w_e dphi_e/dA = w_e 2/5 delta^{5/2}."""
    n_el, d = e.shape
    gA = np.zeros((n_el, 1))
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        if s > 0.0 and w[k] != 0.0:
            s32 = s * np.sqrt(s)
            F = w[k] * A[k] * s32
            for c in range(d):
                gu[i, c] += F * e[k, c]
                gu[j, c] -= F * e[k, c]
            gA[k, 0] = w[k] * 0.4 * s32 * s
    return gA


@njit(cache=True)
def _lin_adjoint_acc_2d(u, nodes, e, delta0, A, lam, out, g):
    """``out += K lam`` and ``g -= lam_e . dS_e/dA`` in one pass (d = 2)."""
    for k in range(nodes.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        ex, ey = e[k, 0], e[k, 1]
        s = with_overlap(delta0, k, (u[i, 0] - u[j, 0]) * ex) + (u[i, 1] - u[j, 1]) * ey
        if s > 0.0:
            sq = np.sqrt(s)
            proj = (lam[i, 0] - lam[j, 0]) * ex + (lam[i, 1] - lam[j, 1]) * ey
            g[k, 0] -= s * sq * proj
            kp = 1.5 * A[k] * sq * proj
            out[i, 0] += kp * ex
            out[i, 1] += kp * ey
            out[j, 0] -= kp * ex
            out[j, 1] -= kp * ey


@njit(cache=True)
def _lin_adjoint_acc(u, nodes, e, delta0, A, lam, out, g):
    """``_lin_adjoint_acc_2d`` for any d."""
    d = e.shape[1]
    for k in range(nodes.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        s = _gap(u, i, j, e, k, delta0)
        if s > 0.0:
            sq = np.sqrt(s)
            proj = 0.0
            for c in range(d):
                proj += (lam[i, c] - lam[j, c]) * e[k, c]
            g[k, 0] -= s * sq * proj
            kp = 1.5 * A[k] * sq * proj
            for c in range(d):
                out[i, c] += kp * e[k, c]
                out[j, c] -= kp * e[k, c]


# The compiled kernels of a group with no initial overlaps (all zero): the same kernels with
# ``delta0`` None (``with_overlap``), compiled for it; their data leave the array out.
@njit(cache=True)
def _touch_add_force_2d(u, nodes, e, A, out):
    return _lin_add_force_2d(u, nodes, e, None, A, out)


@njit(cache=True)
def _touch_add_force(u, nodes, e, A, out):
    return _lin_add_force(u, nodes, e, None, A, out)


@njit(cache=True)
def _touch_adjoint_acc_2d(u, nodes, e, A, lam, out, g):
    _lin_adjoint_acc_2d(u, nodes, e, None, A, lam, out, g)


@njit(cache=True)
def _touch_adjoint_acc(u, nodes, e, A, lam, out, g):
    _lin_adjoint_acc(u, nodes, e, None, A, lam, out, g)


@njit(cache=True)
def _touch_energies_2d(u, nodes, e, A, out):
    _lin_energies_2d(u, nodes, e, None, A, out)


@njit(cache=True)
def _touch_energies(u, nodes, e, A, out):
    _lin_energies(u, nodes, e, None, A, out)


#: the compiled kernels (force, adjoint, energy) by (d = 2, initial overlaps)
_KERNELS = {(True, True): (_lin_add_force_2d, _lin_adjoint_acc_2d, _lin_energies_2d),
            (True, False): (_touch_add_force_2d, _touch_adjoint_acc_2d, _touch_energies_2d),
            (False, True): (_lin_add_force, _lin_adjoint_acc, _lin_energies),
            (False, False): (_touch_add_force, _touch_adjoint_acc, _touch_energies)}


@njit(cache=True)
def _lin_adjoint_products_2d(u, nodes, e, delta0, A, lam, out):
    """``out += K lam`` and ``lam_e . dS_e/dA`` returned (d = 2)."""
    g = np.zeros((nodes.shape[0], 1))
    _lin_adjoint_acc_2d(u, nodes, e, delta0, A, lam, out, g)
    return -g


class HertzSphere(HertzContact):
    """Linearised Hertz sphere-sphere contact."""

    name = "hertz_sphere"
    n_nodes = 2
    energy_share = 0.5
    data_shapes = {"e": ("d",), "delta0": ()}

    # parameters -----------------------------------------------------------
    def parameters(self, group, props):
        i, j = group.nodes[:, 0], group.nodes[:, 1]
        A, _ = prefactor_and_grad(props.E[i], props.nu[i], props.R[i], props.E[j], props.nu[j], props.R[j])
        return A[:, None]

    def param_prop_grad(self, group, props):
        i, j = group.nodes[:, 0], group.nodes[:, 1]
        _, g = prefactor_and_grad(props.E[i], props.nu[i], props.R[i], props.E[j], props.nu[j], props.R[j])
        out = {p: np.stack(g[p], axis=1)[:, None, :] for p in g}
        out["rho"] = np.zeros((len(group), 1, 2))
        return out

    def check(self, group, scene, tol):
        """The particles of every contact touch in the reference configuration (both geometries)."""
        i, j = group.nodes[:, 0], group.nodes[:, 1]
        R = scene.props.R
        # reference centres touch; a precompression is the separate delta0
        gap = np.linalg.norm(scene.X[j] - scene.X[i], axis=1) - R[i] - R[j]
        bad = np.abs(gap) > tol * (R[i] + R[j])
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            what = "overlap" if gap[k] < 0 else "are detached"
            raise InputError(
                f"particles {i[k]} and {j[k]} are declared in contact but {what} by "
                f"{abs(gap[k]):.3e} m; place them touching (centre distance R_i + R_j); "
                f"a precompression goes in the contact's delta0, not in the geometry"
            )

    # kinematics -----------------------------------------------------------
    def delta(self, u, X, group):
        return _lin_delta(u, group.nodes, group.data["e"], group.data["delta0"])

    def gap_gradient(self, u, X, group):
        """``d delta / d u_e``, ``(n_el, 2d)``."""
        e = group.data["e"]
        return np.concatenate([e, -e], axis=1)

    # fused kernels --------------------------------------------------------
    def add_force(self, u, X, group, params, out):
        kernel = _lin_add_force_2d if u.shape[1] == 2 else _lin_add_force
        return kernel(u, group.nodes, group.data["e"], group.data["delta0"], params[:, 0], out)

    def local_stiffness(self, u, X, group, params):
        return _lin_stiffness(u, group.nodes, group.data["e"], group.data["delta0"], params[:, 0])

    def energy(self, u, X, group, params):
        out = np.empty(len(group.nodes))
        kernel = _lin_energies_2d if u.shape[1] == 2 else _lin_energies
        kernel(u, group.nodes, group.data["e"], group.data["delta0"], params[:, 0], out)
        return out

    def adjoint_products(self, u, X, group, params, lam, out):
        if u.shape[1] != 2:
            return ElementType.adjoint_products(self, u, X, group, params, lam, out)
        return _lin_adjoint_products_2d(u, group.nodes, group.data["e"], group.data["delta0"], params[:, 0],
                                        lam, out)

    def energy_vjp(self, u, X, group, params, w, gu_out):
        return _lin_energy_vjp(u, group.nodes, group.data["e"], group.data["delta0"], params[:, 0], w, gu_out)

    def force_param_vjp(self, u, X, group, params, lam):
        return _lin_force_A_vjp(u, group.nodes, group.data["e"], group.data["delta0"], lam)

    def stiffness_product(self, u, X, group, params, w, out):
        kernel = _lin_stiffness_product_2d if u.shape[1] == 2 else _lin_stiffness_product
        kernel(u, group.nodes, group.data["e"], group.data["delta0"], params[:, 0], w, out)

    def compiled(self, group, params, X):
        """The kernels for d = 2 or any d; with no initial overlap in the group (every ``delta0``
        zero) the ``_touch`` kernels, whose data leave ``delta0`` out (the same forces)."""
        delta0 = np.ascontiguousarray(group.data["delta0"], dtype=float)
        overlaps = bool(np.any(delta0))  # NaN counts as one (it stays in the arithmetic)
        force, adjoint, energy = _KERNELS[X.shape[1] == 2, overlaps]
        nodes, e, A = (kernel_nodes(group.nodes), np.ascontiguousarray(group.data["e"], dtype=float),
                       np.ascontiguousarray(params[:, 0]))
        return CompiledKernels(force, adjoint, (nodes, e, delta0, A) if overlaps else (nodes, e, A), energy)


# ---------------------------------------------------------------------------
# kernels: exact geometry
@njit(cache=True)
def _exact_geometry(u, X, nodes, Rsum, delta0):
    """Compression, current unit normal (i -> j) and length of every element."""
    n_el = nodes.shape[0]
    d = u.shape[1]
    delta = np.empty(n_el)
    n = np.empty((n_el, d))
    L = np.empty(n_el)
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s2 = 0.0
        for c in range(d):
            r = X[j, c] + u[j, c] - X[i, c] - u[i, c]
            n[k, c] = r
            s2 += r * r
        ln = np.sqrt(s2)
        L[k] = ln
        for c in range(d):
            n[k, c] /= ln
        delta[k] = delta0[k] + Rsum[k] - ln
    return delta, n, L


@njit(cache=True)
def _exact_add_force(u, X, nodes, Rsum, delta0, A, out):
    n_el = nodes.shape[0]
    d = u.shape[1]
    r = np.empty(d)
    energy = 0.0
    for k in range(n_el):
        i, j = nodes[k, 0], nodes[k, 1]
        s2 = 0.0
        for c in range(d):
            r[c] = X[j, c] + u[j, c] - X[i, c] - u[i, c]
            s2 += r[c] * r[c]
        ln = np.sqrt(s2)
        s = delta0[k] + Rsum[k] - ln
        if s > 0.0:
            Fk = hertz_force(A[k], s)
            energy += 0.4 * Fk * s
            F = Fk / ln
            for c in range(d):
                out[i, c] += F * r[c]
                out[j, c] -= F * r[c]
    return energy


@njit(cache=True)
def _exact_stiffness(u, X, nodes, Rsum, delta0, A):
    delta, n, L = _exact_geometry(u, X, nodes, Rsum, delta0)
    n_el, d = n.shape
    K = np.zeros((n_el, 2 * d, 2 * d))
    for k in range(n_el):
        s = delta[k]
        if s <= 0.0:
            continue
        kk = hertz_stiffness(A[k], s)
        FL = hertz_force(A[k], s) / L[k]
        for a in range(d):
            for b in range(d):
                nn = n[k, a] * n[k, b]
                v = kk * nn - FL * ((1.0 if a == b else 0.0) - nn)
                K[k, a, b] = v
                K[k, d + a, d + b] = v
                K[k, a, d + b] = -v
                K[k, d + a, b] = -v
    return K


class HertzSphereExact(HertzSphere):
    """Hertz sphere-sphere contact with exact (finite-motion) geometry."""

    name = "hertz_sphere_exact"
    data_shapes = {"Rsum": (), "delta0": ()}

    def _static(self, group):
        return group.data["Rsum"], group.data["delta0"]

    def delta(self, u, X, group):
        Rsum, d0 = self._static(group)
        return _exact_geometry(u, X, group.nodes, Rsum, d0)[0]

    def gap_gradient(self, u, X, group):
        Rsum, d0 = self._static(group)
        n = _exact_geometry(u, X, group.nodes, Rsum, d0)[1]
        return np.concatenate([n, -n], axis=1)

    def add_force(self, u, X, group, params, out):
        Rsum, d0 = self._static(group)
        return _exact_add_force(u, X, group.nodes, Rsum, d0, params[:, 0], out)

    def local_stiffness(self, u, X, group, params):
        Rsum, d0 = self._static(group)
        return _exact_stiffness(u, X, group.nodes, Rsum, d0, params[:, 0])

    # the linearised fused kernels do not apply to the curved gap: use the generic ones
    energy = HertzContact.energy
    stiffness_product = ElementType.stiffness_product
    force_param_vjp = ElementType.force_param_vjp
    energy_vjp = ElementType.energy_vjp
    adjoint_products = ElementType.adjoint_products

    def compiled(self, group, params, X):
        """The force kernel only: explicit runs step compiled, the adjoint sweeps in Python."""
        Rsum, d0 = self._static(group)
        data = (np.ascontiguousarray(X, dtype=float), kernel_nodes(group.nodes),
                np.ascontiguousarray(Rsum, dtype=float),
                np.ascontiguousarray(d0, dtype=float), np.ascontiguousarray(params[:, 0]))
        return CompiledKernels(_exact_add_force, None, data)


register(HertzSphere())
register(HertzSphereExact())
