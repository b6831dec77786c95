"""The compiled recording of the responses (issue 18, item 2): ``responses.kernels``.

A compiled explicit run hands its observers blocks of steps; the nested p-norm now evaluates a
block's target values and its time sums in numba kernels. Checked here against independent
paths: the Python step loop (``compiled=False``: ``Quantity.values`` and the step-by-step sums in
numpy, state by state) gives the same objective, the same recorded values and the same adjoint
source terms ``c_{j,n}`` to 1e-12 relative (the sums run in another order), for both modes, both
time measures, energy and reaction-force targets, in 2-D and 3-D; each kernel against its closed
form; and the gradient through the compiled recording against central differences.
"""
import numpy as np
import pytest

from topopt_gran.model import lattice3d
from topopt_gran.responses import kernels, pnorm
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, ReactionForce, Target
from topopt_gran.solve import recording
from topopt_gran.solve.integrators import explicit
from topopt_gran.solve.simulate import simulate

from helpers import small_packing
from test_adjoint import SCENES as ADJOINT_SCENES, fd_check, reduced

DT = 5e-8
T_END = 4e-5  # 800 steps: the wave crosses the packings and reaches their far walls
RTOL = 1e-12


def packing_2d():
    sites = [(r, c) for r in range(5) for c in range(5)]
    return small_packing(6, 6, sites, striker="centre", v0=0.5).scene


def crystal_3d():
    return lattice3d.crystal_packing("sc", (4, 4, 4), aim=("bead", (0, 1, 1)), v0=0.5).scene


SCENES = {"2-D": packing_2d, "3-D": crystal_3d}


def _far_beads(scene):
    x = scene.X[:, 0]
    return np.flatnonzero(x >= x.max() - 1e-9)


def _response(scene, kind, mode, time):
    if kind == "energy":
        quantity = ParticleEnergy(_far_beads(scene))
    else:
        quantity = ReactionForce("walls", scene.elements["walls"].tags["right"])
    S = T = 8 if mode == "pnorm" else 1
    return NestedPNorm([Target(quantity)], S=S, T=T, mode=mode, time=time)


def _recorded(scene, kind, mode, time, **options):
    """``(objective, recorded values (n + 1, m), source terms c (n + 1, m))`` of one run."""
    resp = _response(scene, kind, mode, time)
    run = simulate(scene, T_END, "verlet", DT, observers=[resp], energy_drift=False, **options)
    resp.prepare_adjoint()
    return run.outputs[0]["objective"], resp._S[0], resp.weights_c(0, 0, run.steps + 1)


def _close(a, b):
    return np.abs(a - b).max() <= RTOL * np.abs(b).max()


@pytest.mark.parametrize("scene_name", list(SCENES))
@pytest.mark.parametrize("kind", ["energy", "force"])
@pytest.mark.parametrize("mode", ["pnorm", "average"])
@pytest.mark.parametrize("time", ["sum", "integral"])
def test_the_compiled_recording_gives_the_python_steps_values_and_source_terms(monkeypatch, scene_name, kind,
                                                                              mode, time):
    scene = SCENES[scene_name]()
    calls = {"columns": 0, "sums": 0}
    real_columns = explicit.step_columns
    real_sums = pnorm.average_accumulate if mode == "average" else pnorm.pnorm_accumulate
    sums_name = "average_accumulate" if mode == "average" else "pnorm_accumulate"

    def columns(*a, **k):
        calls["columns"] += 1
        return real_columns(*a, **k)

    def sums(*a):
        calls["sums"] += 1
        return real_sums(*a)

    monkeypatch.setattr(explicit, "step_columns", columns)
    monkeypatch.setattr(pnorm, sums_name, sums)
    # energies are recorded in the loop otherwise (tests/test_recording.py: the same bits as here)
    monkeypatch.setattr(recording, "plan", lambda system, obs: None)
    f_fast, s_fast, c_fast = _recorded(scene, kind, mode, time)
    assert calls["columns"] > 0 and calls["sums"] == calls["columns"], "the compiled column path ran"
    f_ref, s_ref, c_ref = _recorded(scene, kind, mode, time, integrator_options={"compiled": False})
    assert calls["sums"] == calls["columns"], "the reference did not use the block kernels"
    assert f_ref > 0 and s_ref.max() > 0 and np.abs(c_ref).max() > 0, "the wave reached the targets"
    assert abs(f_fast - f_ref) <= RTOL * f_ref
    assert s_fast.shape == s_ref.shape and _close(s_fast, s_ref)
    assert _close(c_fast, c_ref)


def test_a_block_split_anywhere_gives_the_direct_p_norm_sums():
    """``M^T acc = sum_n w_n s_n^T`` (the running maximum factored out exactly), whatever the
    blocks; rows of weight 0 count in neither the sum nor the maximum; the average's sums."""
    rng = np.random.default_rng(1)
    S = rng.uniform(0.0, 2.0, (300, 5)) * rng.uniform(0, 1, (300, 1)) ** 4
    S[0] = 50.0  # larger than every other row, but of weight 0
    w = rng.uniform(0.5, 1.5, 300)
    w[0] = 0.0
    for T in (8, 2.5):
        M, acc = np.zeros(5), np.zeros(5)
        for lo, hi in ((0, 1), (1, 97), (97, 98), (98, 300)):
            kernels.pnorm_accumulate(S[lo:hi], w[lo:hi], kernels.power_exponent(T), M, acc)
        assert np.array_equal(M, S[1:].max(axis=0))
        direct = (w[:, None] * S ** T).sum(axis=0) - w[0] * S[0] ** T
        assert np.allclose(M ** T * acc, direct, rtol=1e-13, atol=0)
    total = np.zeros(5)
    kernels.average_accumulate(S[:150], w[:150], total)
    kernels.average_accumulate(S[150:], w[150:], total)
    assert np.allclose(total, w @ S, rtol=1e-13, atol=0)


def test_the_sums_of_blocks_in_one_call_are_those_of_the_blocks_one_by_one():
    """``pnorm_accumulate_blocks`` (a recording run's compiled call of several blocks) is
    ``pnorm_accumulate`` of each block in turn, bit for bit, a short last block included."""
    rng = np.random.default_rng(3)
    S = rng.uniform(0.0, 1.0, (1000, 6)) * rng.uniform(0, 1, (1000, 1)) ** 3
    w = rng.uniform(0.5, 1.5, 1000)
    for T, rows in ((8, 256), (3, 7), (2.5, 1000)):
        one_by_one, at_once = (np.zeros(6), np.zeros(6)), (np.zeros(6), np.zeros(6))
        for lo in range(0, 1000, rows):
            kernels.pnorm_accumulate(S[lo:lo + rows], w[lo:lo + rows], kernels.power_exponent(T), *one_by_one)
        kernels.pnorm_accumulate_blocks(S, w, kernels.power_exponent(T), *at_once, rows)
        assert all(np.array_equal(a, b) for a, b in zip(one_by_one, at_once))


def test_the_row_power_is_numbas_power_of_an_int_exponent_bit_for_bit():
    """``kernels._raise`` squares a whole row at a time; each value is numba's own ``x ** n``."""
    from numba import njit

    scalar = njit(lambda x, n: x ** n)
    x = np.random.default_rng(4).uniform(0.0, 1.5, 64)
    for n in (1, 2, 3, 7, 8, 13, 64):
        out = np.empty_like(x)
        njit(lambda x, n, out: kernels._raise(x, n, out))(x.copy(), n, out)
        assert np.array_equal(out, np.array([scalar(v, n) for v in x])), n


def test_a_nan_reaches_the_running_maximum():
    M, acc = np.zeros(2), np.zeros(2)
    kernels.pnorm_accumulate(np.array([[1.0, np.nan], [2.0, 1.0]]), np.ones(2), 8, M, acc)
    assert M[0] == 2.0 and np.isnan(M[1])


def test_power_exponent_is_an_int_only_for_whole_numbers():
    assert kernels.power_exponent(8.0) == 8 and type(kernels.power_exponent(8.0)) is int
    assert type(kernels.power_exponent(np.float64(2.0))) is int
    assert kernels.power_exponent(2.5) == 2.5 and type(kernels.power_exponent(2.5)) is float
    assert type(kernels.power_exponent(1e6)) is float  # no million multiplications


def test_the_sharing_kernels_match_the_dense_products():
    """``share_rows`` is the share matrix's product; ``kinetic_rows`` is ``m v^2 / 2``;
    ``gather_columns`` is numpy's fancy index."""
    rng = np.random.default_rng(2)
    nodes = np.array([[0, 3], [3, 5], [2, 4], [5, 0]])
    pos = np.array([-1, -1, 0, 1, -1, 2])  # particles 2, 3, 5 are the items 0, 1, 2
    E = rng.uniform(size=(7, 4))
    dense = np.zeros((3, 4))
    for e, (i, j) in enumerate(nodes):
        for p in (i, j):
            if pos[p] >= 0:
                dense[pos[p], e] += 0.5
    out = np.zeros((7, 3))
    kernels.share_rows(E, kernels.share_pairs(pos, nodes), 0.5, out)
    assert np.allclose(out, E @ dense.T, rtol=1e-15, atol=0)
    V, mass, at = rng.normal(size=(7, 8)), np.array([2.0, 3.0]), np.array([5, 1, 6, 7])
    kin = np.empty((7, 2))
    kernels.kinetic_rows(V, at, mass, 2, kin)
    assert np.array_equal(kin, 0.5 * mass * (V[:, at] ** 2).reshape(7, 2, 2).sum(axis=2))
    assert np.array_equal(kernels.gather_columns(V, at), V[:, at])


@pytest.mark.parametrize("mode,kind", [("pnorm", "energy"), ("average", "force")])
def test_the_gradient_through_the_compiled_recording_matches_central_differences(monkeypatch, mode, kind):
    """Verlet's compiled sweep reads the source terms of the compiled recording (test_adjoint's
    helpers and tolerance: 3 x 3 packing with intruders, the far beads or the right wall)."""
    sums_name = "average_accumulate" if mode == "average" else "pnorm_accumulate"
    real, calls = getattr(pnorm, sums_name), []
    monkeypatch.setattr(pnorm, sums_name, lambda *a: calls.append(1) or real(*a))
    scene, param, target = ADJOINT_SCENES["packing"]()
    rp = reduced(scene, param, target, "verlet", mode, kind, t_end=4e-4)
    worst, g = fd_check(rp, rp.x0)
    assert calls, "the gradient's forward runs recorded through the block kernels"
    assert np.abs(g).max() > 0
    assert worst <= 1e-6, worst
