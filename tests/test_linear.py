"""The linear regime of precompressed chains (issue 20 items 3-4; docs/precompression.md, "Linear regime").

Every number is checked against a closed form computed here from the materials, never from the
code under test: the contact stiffness ``k = 3/2 A^(2/3) F0^(1/3)``, ``A = 4/3 sqrt(R_eff) E*``;
the monatomic dispersion ``w = 2 sqrt(k/m) |sin(q a/2)|`` and the free-free chain's
``w_j = 2 sqrt(k/m) sin(j pi / 2N)``; the diatomic band edges ``sqrt(2k/m2)``, ``sqrt(2k/m1)``,
``sqrt(2k (1/m1 + 1/m2))`` from the finite chain's eigen-analysis and from the Bloch unit cell
(0.1 %); the transmission spectrum's gap; reciprocity of the harmonic response; the limits of
Nesterenko's speed with precompression and the solitary wave measured against it (2 %); the
errors of bad input.
"""
from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from topopt_gran.analysis.linear import (bloch_dispersion, diatomic_band_edges, diatomic_dispersion,
                                         eigenfrequencies, harmonic_response, linearise, long_wave_speed,
                                         monatomic_dispersion, transmission)
from topopt_gran.analysis.linear_chains import nesterenko_precompressed_speed
from topopt_gran.analysis.wave import nesterenko_speed
from topopt_gran.errors import InputError
from topopt_gran.model import lattice
from topopt_gran.model.loads import Force, WallMove
from topopt_gran.model.materials import BEAD_RADIUS, get_material
from topopt_gran.model.problem import build_problem
from topopt_gran.solve.assembly import System
from topopt_gran.solve.static import solve_static
from topopt_gran.studies.forward import run_problem

F0 = 10.0  # N


def hertz_k(F: float, R1: float, R2: float, mat1: str = "steel", mat2: str = "steel") -> float:
    """``dF/ddelta`` of a bead-bead Hertz contact carrying ``F`` (MODEL.md: A = 4/3 sqrt(R_eff) E*)."""
    a, b = get_material(mat1), get_material(mat2)
    E_star = 1.0 / ((1 - a.nu**2) / a.E + (1 - b.nu**2) / b.E)
    A = 4.0 / 3.0 * math.sqrt(R1 * R2 / (R1 + R2)) * E_star
    return 1.5 * A ** (2.0 / 3.0) * F ** (1.0 / 3.0)


def bead_mass(R: float, mat: str = "steel") -> float:
    return get_material(mat).rho * 4.0 / 3.0 * math.pi * R**3


def chain_model(n: int = 30, F: float = F0):
    problem = build_problem("chain_1d", {"n": n, "walls": True, "F0": F})
    return linearise(problem.scene, dofs="x"), problem.scene


# ------------------------------------------------------------------ monatomic chain
def test_monatomic_bloch_dispersion_is_the_closed_form():
    model, _ = chain_model()
    a = 2.0 * BEAD_RADIUS
    q = np.linspace(-math.pi / a, math.pi / a, 41)
    w = bloch_dispersion(model, [15], 1, q)[:, 0]
    k, m = hertz_k(F0, BEAD_RADIUS, BEAD_RADIUS), bead_mass(BEAD_RADIUS)
    closed = 2.0 * math.sqrt(k / m) * np.abs(np.sin(q * a / 2.0))
    np.testing.assert_allclose(w, closed, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(monatomic_dispersion(k, m, a, q), w, rtol=1e-9, atol=1e-9)
    c0 = a * math.sqrt(k / m)
    c = long_wave_speed(model, [15], 1)
    nonzero = closed > 0
    print(f"\nmonatomic Bloch cell: max rel. difference {np.max(np.abs(w[nonzero] / closed[nonzero] - 1)):.1e}; "
          f"long-wave speed {c:.6f} m/s, c0 = {c0:.6f} m/s ({c / c0 - 1:+.1e})")
    assert c == pytest.approx(c0, rel=1e-8)


def free_chain_model(n: int):
    """``n`` beads squeezed between two walls (the right one moved 2 um), then freed of the walls:
    every contact carries the same force and the chain has one rigid mode."""
    lay = lattice.chain_layout(n)
    box = lattice.bounding_walls_square(lay, range(n))
    scene = lattice.build_scene(lay, {w: box[w] for w in ("left", "right")})
    state = solve_static(scene, [WallMove("right", 2e-6)], dofs="x")
    force = float(System(state.scene).contact_forces(np.zeros(state.u.size))[0][0])
    free = replace(state.scene, elements={"contacts": state.scene.elements["contacts"]})
    return linearise(free, dofs="x"), force


@pytest.mark.parametrize("n", [40, 300])  # dense, and the shift-invert Lanczos path (above DENSE_LIMIT)
def test_free_free_chain_has_one_rigid_mode_and_the_closed_form_frequencies(n):
    model, force = free_chain_model(n)
    modes = eigenfrequencies(model, n=6)
    assert modes.rigid == 1 and modes.omega[0] == 0.0
    k, m = hertz_k(force, BEAD_RADIUS, BEAD_RADIUS), bead_mass(BEAD_RADIUS)
    closed = 2.0 * math.sqrt(k / m) * np.sin(np.arange(6) * math.pi / (2 * n))
    print(f"\nfree-free chain of {n}: rigid modes {modes.rigid}, max rel. difference of modes 1-5 from the closed "
          f"form {np.max(np.abs(modes.omega[1:] / closed[1:] - 1)):.1e}")
    np.testing.assert_allclose(modes.omega[1:], closed[1:], rtol=1e-8)
    # the modes are M-orthonormal
    gram = modes.shapes.T @ (model.M[:, None] * modes.shapes)
    np.testing.assert_allclose(gram, np.eye(6), atol=1e-8)


def test_band_search_finds_every_mode_in_the_band():
    model, force = free_chain_model(300)
    w_max = 2.0 * math.sqrt(hertz_k(force, BEAD_RADIUS, BEAD_RADIUS) / bead_mass(BEAD_RADIUS))
    band = (0.30 * w_max, 0.42 * w_max)
    found = eigenfrequencies(model, band=band).omega
    closed = w_max * np.sin(np.arange(300) * math.pi / 600)
    expected = closed[(closed >= band[0]) & (closed <= band[1])]
    assert len(found) == len(expected) > 16  # more than the first Lanczos request: the search widened
    print(f"\nband search: {len(found)} modes, max rel. difference {np.max(np.abs(found / expected - 1)):.1e}")
    np.testing.assert_allclose(found, expected, rtol=1e-8)


def test_eigenfrequencies_of_a_squeezed_hexagonal_packing_solve_the_eigenproblem(monkeypatch):
    """A 2-D packing (61 beads, 10 N on its left face): the shift-invert Lanczos modes are the dense
    solver's, and each pair satisfies K phi = w^2 M phi."""
    from topopt_gran.analysis import linear

    packing = lattice.hex_packing(5)
    model = linearise(solve_static(packing.scene, [Force(packing.faces["left"], (10.0, 0.0))]).scene)
    dense = eigenfrequencies(model, n=8)  # 122 dofs: below DENSE_LIMIT
    monkeypatch.setattr(linear, "DENSE_LIMIT", 0)
    sparse = eigenfrequencies(model, n=8)
    residual = model.K @ sparse.shapes - (sparse.omega**2) * (model.M[:, None] * sparse.shapes)
    scale = model.rate_scale() * np.abs(model.M[:, None] * sparse.shapes).max()
    print(f"\nhexagonal packing: eigsh against dense {np.max(np.abs(sparse.omega / dense.omega - 1)):.1e}, "
          f"relative residual {np.abs(residual).max() / scale:.1e}")
    np.testing.assert_allclose(sparse.omega, dense.omega, rtol=1e-9)
    assert np.abs(residual).max() < 1e-9 * scale and sparse.rigid == 0


# ------------------------------------------------------------------ the diatomic chain
def diatomic(n_cells: int, mass_ratio: float, material2: str = "steel", F: float = F0):
    problem = build_problem("diatomic_chain", {"n_cells": n_cells, "mass_ratio": mass_ratio,
                                               "material2": material2, "F0": F})
    R2 = BEAD_RADIUS * (mass_ratio * get_material("steel").rho / get_material(material2).rho) ** (1.0 / 3.0)
    k = hertz_k(F, BEAD_RADIUS, R2, "steel", material2)
    return problem, diatomic_band_edges(k, bead_mass(BEAD_RADIUS), bead_mass(R2, material2)), k


@pytest.mark.parametrize("mass_ratio,material2", [(2.0, "steel"), (3.0, "brass")])
def test_diatomic_band_edges_from_the_finite_chain_and_the_bloch_cell_are_the_closed_forms(mass_ratio, material2):
    """A 200-cell chain pushed against a wall at one end, free at the other: the edge mode its ends
    put into the gap is recognised as one, and the bulk modes bound the bands within 0.1 %."""
    problem, closed, k = diatomic(200, mass_ratio, material2)
    out = problem.analyse(None, problem.observers())
    edges = out["band_edges"]
    assert edges["k"] == pytest.approx(k, rel=1e-9)
    hz = {key: w / (2.0 * math.pi) for key, w in closed.items()}
    for key, value in hz.items():
        assert edges["finite_chain"][key] == pytest.approx(value, rel=1e-3), key
        assert edges["bloch"][key] == pytest.approx(value, rel=1e-9), key
    print(f"\nm2/m1 = {mass_ratio}, {material2}: finite chain {out['finite_chain_error']:.2e}, Bloch cell "
          f"{out['bloch_error']:.2e} (largest relative difference from the closed forms)")
    assert out["finite_chain_error"] < 1e-3 and out["bloch_error"] < 1e-9
    assert len(edges["edge_modes_hz"]) <= 2
    for f in edges["edge_modes_hz"]:
        assert hz["acoustic_top"] < f < hz["optical_bottom"]  # an end's mode, in the gap


@pytest.mark.parametrize("mass_ratio", [1.0, 1.01])
def test_a_gap_narrower_than_the_mode_spacing_is_reported_not_invented(mass_ratio):
    """m2/m1 = 1 has no gap, 1.01 one of 25 Hz against a mode spacing of 110 Hz in 50 cells."""
    problem, closed, _ = diatomic(50, mass_ratio)
    out = problem.analyse(None, problem.observers())
    print(f"\nm2/m1 = {mass_ratio}: gap {out['gap_hz']:.3g} Hz; {out['band_edges'].get('finite_chain_reason')}")
    assert out["finite_chain_error"] is None
    assert all(v is None for v in out["band_edges"]["finite_chain"].values())
    assert "resolves no gap" in out["band_edges"]["finite_chain_reason"]
    assert out["acoustic_top_hz"] == pytest.approx(closed["acoustic_top"] / (2 * math.pi), rel=1e-9)
    if mass_ratio == 1.0:
        assert out["gap_hz"] == pytest.approx(0.0, abs=1e-9) and out["transmission_contrast"] is None


def test_diatomic_bloch_dispersion_is_the_closed_form_over_the_zone():
    problem, _, k = diatomic(20, 2.0)
    model = linearise(problem.scene, dofs="x")
    L = float(problem.scene.X[12, 0] - problem.scene.X[10, 0])
    q = np.linspace(0.0, math.pi / L, 25)
    m1, m2 = model.M[model.index(10)], model.M[model.index(11)]
    closed = diatomic_dispersion(k, m1, m2, L, q)
    found = bloch_dispersion(model, [10, 11], 2, q)
    print(f"\ndiatomic Bloch dispersion: max difference {np.abs(found - closed).max() / closed.max():.1e} of the "
          "optical top")
    # atol: w = 0 at q = 0 comes out as sqrt(round-off of K) ~ 1e-8 of the optical top
    np.testing.assert_allclose(bloch_dispersion(model, [10, 11], 2, q), closed, rtol=1e-9, atol=1e-6 * closed.max())


def test_transmission_in_the_gap_is_orders_of_magnitude_below_the_passband():
    """20 cells: in the middle half of the gap the response decays over the chain; near the gap's
    edges the decay length diverges, so they are left out."""
    problem, closed, _ = diatomic(20, 2.0)
    out = problem.analyse(None, problem.observers())
    T = np.array(out["transmission"]["ratio"])
    w = 2.0 * math.pi * np.array(out["transmission"]["hz"])  # rad/s, as closed
    lo, hi = closed["acoustic_top"], closed["optical_bottom"]
    passband = T[w < 0.9 * lo]
    mid_gap = T[np.abs(w - 0.5 * (lo + hi)) <= 0.25 * (hi - lo)]
    above = T[w > 1.02 * closed["optical_top"]]
    print(f"\npassband median {np.median(passband):.3g}, mid-gap max {mid_gap.max():.3g}, above the optical band "
          f"max {above.max():.3g}")
    assert np.median(passband) > 1e4 * mid_gap.max()  # four decades and more
    assert above.max() < mid_gap.max()  # above the optical band the decay is faster still
    # the analysis' own figure: the whole acoustic band's median over the middle half of the gap
    assert out["transmission_contrast"] == pytest.approx(np.median(T[w < lo]) / mid_gap.max(), rel=1e-12)


def test_harmonic_response_is_reciprocal_and_solves_the_equation():
    problem, closed, _ = diatomic(10, 2.0)
    model = linearise(problem.scene, dofs="x")
    w = np.array([0.5, 1.2]) * closed["acoustic_top"]
    i, j = model.index(0), model.index(15)
    Ui, Uj = harmonic_response(model, i, w, alpha=3.0, beta=1e-7), harmonic_response(model, j, w, alpha=3.0, beta=1e-7)
    A = model.K.toarray() * (1 + 1j * w[0] * 1e-7) + np.diag(model.M) * (1j * w[0] * 3.0 - w[0] ** 2)
    residual = np.abs(A @ Ui[0] - np.eye(model.size)[i]).max() / (np.abs(A).max() * np.abs(Ui[0]).max())
    print(f"\nreciprocity {np.max(np.abs(Ui[:, j] / Uj[:, i] - 1)):.1e}, relative residual {residual:.1e}")
    np.testing.assert_allclose(Ui[:, j], Uj[:, i], rtol=1e-10)  # K, M, C symmetric: Maxwell-Betti
    assert residual < 1e-9
    np.testing.assert_allclose(transmission(model, i, j, w, 3.0, 1e-7), np.abs(Ui[:, j] / Ui[:, i]), rtol=1e-12)


# ------------------------------------------------------------------ Nesterenko with precompression
def test_nesterenko_with_precompression_has_the_sound_speed_and_the_uncompressed_limits():
    s = get_material("steel")
    R, a = BEAD_RADIUS, 2.0 * BEAD_RADIUS
    c0 = a * math.sqrt(hertz_k(F0, R, R) / bead_mass(R))
    near = nesterenko_precompressed_speed(s.E, s.nu, s.rho, R, F0, F0 * (1 + 1e-6))
    F_m = 1e13 * F0
    uncompressed = nesterenko_speed(s.E, s.nu, s.rho, R, F_m)  # 0.6802 (...)^(1/3) F_m^(1/6), MODEL.md section 9
    far = nesterenko_precompressed_speed(s.E, s.nu, s.rho, R, F0, F_m)
    print(f"\nf_r = 1 + 1e-6: {near / c0 - 1:+.1e} from c0; f_r = 1e13: {far / uncompressed - 1:+.1e} from MODEL.md 9")
    assert near == pytest.approx(c0, rel=1e-6)  # h = 1 + (f_r - 1)/18 + ...: 5.6e-8 here
    assert far == pytest.approx(uncompressed, rel=1e-4)


@pytest.mark.parametrize("v0,f_r", [(0.01, 3.6), (0.05, 20.0), (0.2, 107.0)])
def test_solitary_wave_in_a_precompressed_chain_travels_at_nesterenkos_speed(v0, f_r):
    """60 beads under 1 N, struck at v0: the leading pulse between beads 15 and 45 (peak times of
    their velocity) against Nesterenko's speed with precompression at the measured F_m / F0."""
    problem = build_problem("chain_precompressed", {"v0": v0})
    out = run_problem(problem, integrator="verlet", dt=2e-7)
    print(f"\nv0 = {v0}: f_r = {out['force_ratio']:.3f}, measured {out['wave_speed']:.2f} m/s, Nesterenko "
          f"{out['nesterenko_precompressed_speed']:.2f} m/s, ratio {out['speed_ratio']:.4f}, "
          f"c0 = {out['sound_speed']:.2f} m/s")
    assert out["force_ratio"] == pytest.approx(f_r, rel=0.1)
    assert out["speed_ratio"] == pytest.approx(1.0, abs=0.02)
    assert out["wave_speed"] > out["sound_speed"]  # supersonic, as a solitary wave must be


def test_chain_precompressed_sound_speed_is_the_long_wave_limit():
    problem = build_problem("chain_precompressed", {"F0": 5.0, "n": 20})
    out = problem.analyses[0].evaluate(problem, None, [])
    k = hertz_k(5.0, BEAD_RADIUS, BEAD_RADIUS)
    assert out["contact_stiffness"] == pytest.approx(k, rel=1e-9)
    assert out["sound_speed"] == pytest.approx(2 * BEAD_RADIUS * math.sqrt(k / bead_mass(BEAD_RADIUS)), rel=1e-8)


# ------------------------------------------------------------------ bad input
def test_a_scene_without_precompression_has_no_stiffness():
    scene = build_problem("chain_1d", {"n": 10, "walls": True}).scene
    with pytest.raises(InputError, match=r"no precompression.*precompress it first"):
        linearise(scene, dofs="x")


def test_a_chain_has_no_lateral_stiffness_and_says_so():
    _, scene = chain_model(10)
    with pytest.raises(InputError, match=r"zero for bead 0 along y.*dofs='x'"):
        linearise(scene)


def test_a_touching_striker_is_left_out_unless_asked_for():
    _, scene = chain_model(10)
    assert linearise(scene, dofs="x").size == 10  # the striker (particle 10) is excluded by default
    with pytest.raises(InputError, match=r"zero for striker 10 along x"):
        linearise(scene, dofs="x", exclude=[])


BAD = [float("nan"), float("inf"), -1.0, 0.0, 1e300, "abc", True]


@pytest.fixture(scope="module")
def small():
    return chain_model(10)[0]


@pytest.mark.parametrize("n", [float("nan"), float("inf"), -1, 0, 10**9, 2.5, "abc"])
def test_bad_mode_count(small, n):
    with pytest.raises(InputError, match=r"^n="):
        eigenfrequencies(small, n=n)


@pytest.mark.parametrize("band", [(float("nan"), 1.0), (1.0, float("inf")), (-1.0, 1.0), (2.0, 1.0), (1.0, 1.0),
                                  "ab", 5.0, (1.0, "x"), (1.0, 2.0, 3.0)])
def test_bad_band(small, band):
    with pytest.raises(InputError, match=re.escape("band=")):
        eigenfrequencies(small, band=band)


def test_mode_count_and_band_together(small):
    with pytest.raises(InputError, match=r"not both"):
        eigenfrequencies(small, n=3, band=(0.0, 1.0))


@pytest.mark.parametrize("omega", [[], [float("nan")], [float("inf")], [-1.0], [0.0], "abc", [[1.0, 2.0]], None])
def test_bad_frequencies(small, omega):
    with pytest.raises(InputError, match=r"frequencies"):
        harmonic_response(small, 0, omega)


@pytest.mark.parametrize("name,value", [(n, v) for n in ("alpha", "beta") for v in BAD if not (v == 0.0)])
def test_bad_damping(small, name, value):
    with pytest.raises(InputError, match=rf"^{name}="):
        harmonic_response(small, 0, [1e3], **{name: value})


@pytest.mark.parametrize("drive", [-1, 10, 2.5, "0", None])
def test_bad_drive_dof(small, drive):
    with pytest.raises(InputError, match=r"^drive="):
        harmonic_response(small, drive, [1e3])


def test_a_dof_outside_the_model_is_named(small):
    with pytest.raises(InputError, match=r"particle 3, axis 1: this dof is not analysed"):
        small.index(3, 1)


@pytest.mark.parametrize("cell,stride,named", [([0], 1, "previous and a next cell"), ([9], 1, "not periodic there"),
                                               ([5], 0, "stride="), ([5], 2.0, "stride="), ([50], 1, "cell="),
                                               ([5.5], 1, "cell=")])
def test_bad_bloch_cell(small, cell, stride, named):
    with pytest.raises(InputError, match=re.escape(named)):
        bloch_dispersion(small, cell, stride, [0.0])


@pytest.mark.parametrize("q", [[float("nan")], [float("inf")]])
def test_bad_wavenumber(small, q):
    with pytest.raises(InputError, match=r"q="):
        bloch_dispersion(small, [5], 1, q)


@pytest.mark.parametrize("which", ["k", "m1", "m2"])
@pytest.mark.parametrize("value", BAD)
def test_bad_closed_form_arguments(which, value):
    args = {"k": 1e7, "m1": 0.02, "m2": 0.04, which: value}
    if value == 1e300:
        diatomic_band_edges(**args)  # a huge value is a valid (if absurd) chain: finite edges
        return
    with pytest.raises(InputError, match=rf"^{which}="):
        diatomic_band_edges(**args)


@pytest.mark.parametrize("F_m", [F0, 0.5 * F0, float("nan"), float("inf")])
def test_nesterenko_with_precompression_needs_a_pulse_above_the_static_force(F_m):
    s = get_material("steel")
    with pytest.raises(InputError, match=r"0 < F0 < F_m"):
        nesterenko_precompressed_speed(s.E, s.nu, s.rho, BEAD_RADIUS, F0, F_m)


@pytest.mark.parametrize("key,value", [("F0", 0.0), ("F0", -1.0), ("F0", float("nan")), ("F0", 1e9),
                                       ("mass_ratio", 0.5), ("mass_ratio", float("inf")), ("n_cells", 2),
                                       ("material2", "unobtainium")])
def test_bad_diatomic_parameters(key, value):
    with pytest.raises(InputError, match=rf"{key}"):
        build_problem("diatomic_chain", {key: value})
