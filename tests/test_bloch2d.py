"""Bloch dispersion of 2-D periodic cells (issue 20 item 3; docs/precompression.md, "Linear regime").

Closed forms, derived here and not taken from the code under test. Square lattice (spacing
``a = 2R``), one bead, central springs ``k`` to the four neighbours: ``D(q) = 2k diag(1 - cos q_x a,
1 - cos q_y a)``, so ``w_x^2 = (4k/m) sin^2(q_x a/2)``, ``w_y^2 = (4k/m) sin^2(q_y a/2)``.
Triangular lattice (bonds ``a n_j``, ``n_j`` at 0, 60, 120 degrees): ``D(q) = 2k sum_j (1 - cos(a q.n_j))
n_j n_j^T``. At K = (4 pi / 3a, 0) every ``a q.n_j = +-2 pi/3``, ``1 - cos = 3/2`` and ``sum_j n_j n_j^T
= (3/2) I``: ``w^2 = 9k/(2m)`` twice. At M = (0, 2 pi / (sqrt 3 a)): ``a q.n_1 = 0``, ``a q.n_{2,3} = +-pi``,
``D = 4k (n_2 n_2^T + n_3 n_3^T) = 4k diag(1/2, 3/2)``: ``w^2 = 2k/m, 6k/m``. Long waves along x:
``D ~ k a^2 q^2 sum_j n_jx^2 n_j n_j^T = k a^2 q^2 diag(1 + 2/16, 2 * 3/16)``, so ``c_L^2 = (9/8) k a^2/m``,
``c_T^2 = (3/8) k a^2/m``. ``k = (3/2) A^(2/3) F^(1/3)`` comes from :func:`test_linear.hertz_k`.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from topopt_gran.analysis.bloch2d import (cell_from_model, dispersion, dynamical_matrix, hex_corners,
                                          hex_lattice_cell, lattice_path, spring_cell, square_corners,
                                          square_lattice_cell)
from topopt_gran.analysis.linear import bloch_dispersion, linearise
from topopt_gran.errors import InputError
from topopt_gran.model import lattice
from topopt_gran.model.materials import BEAD_RADIUS
from topopt_gran.model.problem import build_problem
from topopt_gran.problems._grid import precompress_square

from test_linear import bead_mass, hertz_k

F0 = 10.0  # N per contact
A_SQ = 2.0 * BEAD_RADIUS


@pytest.fixture(scope="module")
def square_packing_cell():
    """The cell of one interior bead of an 8 x 8 square packing precompressed by F0 on each face bead:
    every contact carries F0, the blocks are the element tangent at equilibrium."""
    pk = lattice.square_packing(8, 8, walls=True)
    model = linearise(precompress_square(pk, F0))
    return cell_from_model(model, [pk.bead(3, 3)], A_SQ * np.eye(2))


def square_closed_form(q: np.ndarray, k: float, m: float) -> np.ndarray:
    wx = np.sqrt(4.0 * k / m) * np.abs(np.sin(0.5 * q[:, 0] * A_SQ))
    wy = np.sqrt(4.0 * k / m) * np.abs(np.sin(0.5 * q[:, 1] * A_SQ))
    return np.sort(np.stack([wx, wy], axis=1), axis=1)


def test_square_packing_cell_is_the_closed_form_along_gamma_x_m_gamma(square_packing_cell):
    q, _ = lattice_path(square_corners(A_SQ), "GXMG", 20)
    w = dispersion(square_packing_cell, q)
    closed = square_closed_form(q, hertz_k(F0, BEAD_RADIUS, BEAD_RADIUS), bead_mass(BEAD_RADIUS))
    scale = np.max(closed)
    err = np.max(np.abs(w - closed)) / scale
    print(f"\nsquare packing cell (8 x 8, F0 = {F0:g} N) vs (4k/m) sin^2(q a/2) on G-X-M-G: "
          f"max |w - closed| / w_max = {err:.1e}")
    assert err < 1e-10
    np.testing.assert_allclose(w[closed > 1e-3 * scale], closed[closed > 1e-3 * scale], rtol=1e-10)


def test_square_spring_cell_is_the_closed_form():
    k, m = 2.5e6, 0.03
    q = np.random.default_rng(1).uniform(-math.pi / A_SQ, math.pi / A_SQ, size=(25, 2))
    w = dispersion(square_lattice_cell(k, m, A_SQ), q)
    np.testing.assert_allclose(w, square_closed_form(q, k, m), rtol=1e-12, atol=1e-9)


def test_square_cell_along_x_is_the_chain_bloch_dispersion(square_packing_cell):
    """Along x the longitudinal branch is the 1-D chain's (same F0, same element tangent)."""
    chain = build_problem("chain_1d", {"n": 30, "walls": True, "F0": F0})
    model = linearise(chain.scene, dofs="x")
    qx = np.linspace(0.0, math.pi / A_SQ, 15)
    w1 = bloch_dispersion(model, [15], 1, qx)[:, 0]
    w2 = dispersion(square_packing_cell, np.stack([qx, np.zeros_like(qx)], axis=1))[:, 1]
    print(f"\nsquare cell along x vs the chain's bloch_dispersion: max |w2 - w1| / w_max = "
          f"{np.max(np.abs(w2 - w1)) / w1.max():.1e}")
    np.testing.assert_allclose(w2, w1, rtol=1e-10, atol=1e-9 * w1.max())


def test_hex_cell_is_the_closed_form_at_m_and_k_and_in_the_long_wave_limit():
    k, m, a = hertz_k(F0, BEAD_RADIUS, BEAD_RADIUS), bead_mass(BEAD_RADIUS), A_SQ
    cell = hex_lattice_cell(k, m, a)
    c = hex_corners(a)
    wM, wK = dispersion(cell, c["M"])[0], dispersion(cell, c["K"])[0]
    np.testing.assert_allclose(wM ** 2, [2.0 * k / m, 6.0 * k / m], rtol=1e-12)
    np.testing.assert_allclose(wK ** 2, [4.5 * k / m, 4.5 * k / m], rtol=1e-12)
    h = 1e-3 / a  # (qa)^2 / 24 ~ 4e-8 dispersion: extrapolated from h and 2h
    ratio = dispersion(cell, [[h, 0.0], [2 * h, 0.0]]) / np.array([[h], [2 * h]])
    cT, cL = (4.0 * ratio[0] - ratio[1]) / 3.0
    cL0, cT0 = math.sqrt(9.0 / 8.0 * k * a * a / m), math.sqrt(3.0 / 8.0 * k * a * a / m)
    errM = np.max(np.abs(wM ** 2 / [2.0 * k / m, 6.0 * k / m] - 1))
    errK = np.max(np.abs(wK ** 2 / (4.5 * k / m) - 1))
    print(f"\nhex cell: w^2 at M vs (2k/m, 6k/m) {errM:.1e}, at K vs 9k/2m {errK:.1e}; "
          f"c_L = {cL:.6f} m/s vs sqrt(9/8 k a^2/m) = {cL0:.6f} ({cL / cL0 - 1:+.1e}); "
          f"c_T = {cT:.6f} vs sqrt(3/8 k a^2/m) = {cT0:.6f} ({cT / cT0 - 1:+.1e})")
    assert cL == pytest.approx(cL0, rel=1e-8) and cT == pytest.approx(cT0, rel=1e-8)


def test_hex_cell_is_isotropic_in_the_long_wave_limit_and_has_the_zone_symmetry():
    cell = hex_lattice_cell(1.0, 1.0, 1.0)
    q = 1e-3 * np.array([[math.cos(t), math.sin(t)] for t in np.linspace(0.0, math.pi, 7)])
    w = dispersion(cell, q)
    # isotropic at O(q^2); what differs with direction is below (qa)^2 = 1e-6 of w (measured 2e-8)
    np.testing.assert_allclose(w, np.broadcast_to(w[0], w.shape), rtol=1e-6)
    rot = np.array([[0.5, -0.5 * math.sqrt(3.0)], [0.5 * math.sqrt(3.0), 0.5]])  # 60 degrees
    p = np.random.default_rng(2).normal(size=(10, 2)) * 3.0
    np.testing.assert_allclose(dispersion(cell, p @ rot.T), dispersion(cell, p), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("make", ["packing", "hex"])
def test_dynamical_matrix_is_hermitian_and_rigid_translation_costs_nothing(make, square_packing_cell):
    cell = square_packing_cell if make == "packing" else hex_lattice_cell(3.0, 2.0, 0.5)
    q = np.random.default_rng(3).normal(size=2) * 50.0
    D = dynamical_matrix(cell, q)
    np.testing.assert_allclose(D, D.conj().T, rtol=0, atol=1e-12 * np.max(np.abs(D)))
    D0 = dynamical_matrix(cell, [0.0, 0.0])
    scale = np.max(np.abs(cell.blocks[(0, 0)]))  # D(0) itself is ~0: compare with a spring's stiffness
    for axis in range(2):  # a rigid translation of every bead along x (then y)
        shift = np.zeros(cell.size)
        shift[axis::2] = 1.0
        assert np.max(np.abs(D0 @ shift)) < 1e-12 * scale
    np.testing.assert_allclose(dispersion(cell, [0.0, 0.0]), 0.0, atol=1e-6 * math.sqrt(scale / cell.mass.max()))


def test_a_two_particle_cell_equals_the_one_particle_cell_folded():
    """The square lattice described by a 2-bead cell (a1 = (2a, 0)): its bands at q are the 1-bead
    bands at q and at q + (pi/a, 0) (zone folding)."""
    k, m, a = 1.0, 1.0, 1.0
    two = spring_cell([[2 * a, 0.0], [0.0, a]], [[0.0, 0.0], [a, 0.0]], [m, m],
                      [[0, 1, 0, 0], [1, 0, 1, 0], [0, 0, 0, 1], [1, 1, 0, 1]], k)
    one = square_lattice_cell(k, m, a)
    q = np.random.default_rng(4).uniform(-1.5, 1.5, size=(8, 2))
    folded = np.sort(np.hstack([dispersion(one, q), dispersion(one, q + [math.pi / a, 0.0])]), axis=1)
    np.testing.assert_allclose(dispersion(two, q), folded, rtol=1e-12, atol=1e-12)


def test_a_non_periodic_cell_is_refused():
    """A bead next to the wall of a packing precompressed from two faces only: its couplings differ."""
    pk = lattice.square_packing(6, 6, walls=True)
    model = linearise(precompress_square(pk, F0))
    with pytest.raises(InputError, match="not periodic|lattice translate"):
        dispersion(cell_from_model(model, [pk.bead(0, 0)], A_SQ * np.eye(2)), [0.3, 0.1])


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0, 0.0, "abc", True])
@pytest.mark.parametrize("name", ["k", "m", "a"])
def test_bad_lattice_parameters(name, value):
    args = {"k": 1.0, "m": 1.0, "a": 1.0, name: value}
    with pytest.raises(InputError, match=f"{name}="):
        square_lattice_cell(**args)
    with pytest.raises(InputError, match=f"{name}="):
        hex_lattice_cell(**args)


@pytest.mark.parametrize("k", [0.0, -1.0, float("nan"), float("inf"), "abc", [1.0, 2.0, 3.0]])
def test_bad_spring_stiffness(k):
    with pytest.raises(InputError, match="k="):
        spring_cell(np.eye(2), [[0.0, 0.0]], [1.0], [[0, 0, 1, 0], [0, 0, 0, 1]], k)


@pytest.mark.parametrize("springs", [[[0, 0, 1]], [[0, 1, 1, 0]], [[0, 0, 1.5, 0]], [[-1, 0, 1, 0]], [[0, 0, True, 0]],
                                     "abc"])
def test_bad_springs(springs):
    with pytest.raises(InputError, match="springs="):
        spring_cell(np.eye(2), [[0.0, 0.0]], [1.0], springs, 1.0)


def test_a_spring_to_itself_is_refused():
    with pytest.raises(InputError, match="itself"):
        spring_cell(np.eye(2), [[0.0, 0.0]], [1.0], [[0, 0, 0, 0]], 1.0)


@pytest.mark.parametrize("positions, masses", [([[0.0, 0.0, 0.0]], [1.0]), ([[0.0, 0.0]], [1.0, 1.0]),
                                               ([[float("nan"), 0.0]], [1.0]), ([[0.0, 0.0]], [0.0]),
                                               ([[0.0, 0.0]], [-1.0]), ([[0.0, 0.0]], ["abc"])])
def test_bad_particles(positions, masses):
    with pytest.raises(InputError, match="positions|masses"):
        spring_cell(np.eye(2), positions, masses, [[0, 0, 1, 0]], 1.0)


@pytest.mark.parametrize("lat", [np.eye(3), [[1.0, 0.0], [2.0, 0.0]], [[float("nan"), 0.0], [0.0, 1.0]], "abc",
                                 np.zeros((2, 2))])
def test_bad_lattice_vectors(lat):
    with pytest.raises(InputError, match="lattice="):
        spring_cell(lat, [[0.0, 0.0]], [1.0], [[0, 0, 1, 0]], 1.0)


@pytest.mark.parametrize("q", [[float("nan"), 0.0], [[0.0, float("inf")]], [1.0, 2.0, 3.0], np.zeros((2, 2, 2)),
                               "abc", np.zeros((0, 2))])
def test_bad_wavevectors(q):
    with pytest.raises(InputError, match="q"):
        dispersion(square_lattice_cell(1.0, 1.0, 1.0), q)


def test_dynamical_matrix_takes_one_wavevector():
    with pytest.raises(InputError, match="one"):
        dynamical_matrix(square_lattice_cell(1.0, 1.0, 1.0), np.zeros((3, 2)))


@pytest.mark.parametrize("names, n", [("G", 10), ("GZ", 10), ("GX", 0), ("GX", 2.5), ("GX", float("nan"))])
def test_bad_path(names, n):
    with pytest.raises(InputError, match="names=|n="):
        lattice_path(square_corners(1.0), names, n)
