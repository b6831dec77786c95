"""The LAMMPS export of 3-D scenes (issue 19): the input's content without LAMMPS, and, when ``lmp``
is installed, agreement of the positions with our velocity Verlet to 1e-6 of the largest
displacement on a simple-cubic and an FCC packing (the measure of the 2-D cross-check)."""
from __future__ import annotations

import os

import numpy as np
import pytest

from topopt_gran.errors import InputError
from topopt_gran.io.lammps import lammps_binary, read_dump, write_input
from topopt_gran.model import lattice, lattice3d as L


def free_crystal(kind: str, n: int, v0: float = 0.1):
    """An ``n^3`` packing without walls, struck at the centre bead of the left face along [100]."""
    c = n // 2 if kind == "sc" else 2 * (n // 4)  # an FCC bead has i + j + k even
    return L.crystal_packing(kind, n, aim=("bead", (0, c, c)), v0=v0, walls=(), geometry="exact").scene


def data_rows(path: str, section: str, count: int) -> np.ndarray:
    lines = open(path).read().split("\n")
    k = lines.index(section) + 2
    return np.array([[float(w) for w in ln.split()] for ln in lines[k:k + count]])


def test_a_3d_input_is_three_dimensional_without_enforce2d(tmp_path):
    sc = free_crystal("fcc", 5)
    text = write_input(sc, 1e-6, 5e-8, 10, str(tmp_path))
    assert "dimension 3" in text and "boundary f f f" in text and "enforce2d" not in text
    assert "dump d all custom 10 dump.gran id mass x y z vx vy vz fx fy fz" in text
    data = open(tmp_path / "data.gran").read()
    pad = 4.0 * sc.props.R.max()
    for a, c in enumerate("xyz"):  # the box holds every sphere with 4 radii to spare on each side
        lo, hi = (float(w) for w in next(ln for ln in data.splitlines() if ln.endswith(f"{c}lo {c}hi")).split()[:2])
        assert lo == pytest.approx(sc.X[:, a].min() - pad, rel=1e-15)
        assert hi == pytest.approx(sc.X[:, a].max() + pad, rel=1e-15)
    atoms = data_rows(str(tmp_path / "data.gran"), "Atoms # sphere", sc.n)
    np.testing.assert_array_equal(atoms[:, 0], np.arange(1, sc.n + 1))
    np.testing.assert_array_equal(atoms[:, 2], 2 * sc.props.R)  # diameters, written with 17 digits
    np.testing.assert_array_equal(atoms[:, 4:7], sc.X)
    vel = data_rows(str(tmp_path / "data.gran"), "Velocities", sc.n)
    np.testing.assert_array_equal(vel[:, 1:4], sc.velocity0)
    assert np.abs(vel[:, 4:]).max() == 0.0  # no spin
    assert np.count_nonzero(np.linalg.norm(vel[:, 1:4], axis=1)) == 1  # only the striker moves


def test_a_2d_input_keeps_its_slab_and_enforce2d(tmp_path):
    sc = lattice.square_packing(4, 4, [], striker="centre", v0=0.1, walls=False, geometry="exact").scene
    text = write_input(sc, 1e-6, 5e-8, 10, str(tmp_path))
    assert "dimension 2" in text and "boundary f f p" in text and "fix twod all enforce2d" in text
    assert "id mass x y vx vy fx fy\n" in text
    atoms = data_rows(str(tmp_path / "data.gran"), "Atoms # sphere", sc.n)
    np.testing.assert_array_equal(atoms[:, 4:6], sc.X)
    assert np.abs(atoms[:, 6]).max() == 0.0


def test_a_3d_dump_is_read_back_into_its_columns(tmp_path):
    """A hand-written two-frame dump of 2 atoms: x, v, f land in their own (n, 3) blocks."""
    rows = [[1, 7.0, 1, 2, 3, 4, 5, 6, 7, 8, 9], [2, 7.0, 11, 12, 13, 14, 15, 16, 17, 18, 19]]
    frames = []
    for step, shift in ((0, 0.0), (10, 100.0)):
        frames += ["ITEM: TIMESTEP", str(step), "ITEM: NUMBER OF ATOMS", "2",
                   "ITEM: ATOMS id mass x y z vx vy vz fx fy fz"]
        frames += [" ".join(str(v + (shift if k >= 2 else 0)) for k, v in enumerate(r)) for r in rows]
    (tmp_path / "dump.gran").write_text("\n".join(frames) + "\n")
    steps, arr = read_dump(str(tmp_path / "dump.gran"), 2)
    np.testing.assert_array_equal(steps, [0, 10])
    d = 3
    x, v, f = (arr[:, :, 2 + k * d:2 + (k + 1) * d] for k in range(3))
    np.testing.assert_array_equal(x[1, 1], [111, 112, 113])
    np.testing.assert_array_equal(v[0, 0], [4, 5, 6])
    np.testing.assert_array_equal(f[0, 1], [17, 18, 19])


def test_a_3d_scene_with_walls_is_refused_with_the_fix(tmp_path):
    sc = L.crystal_packing("sc", 3, aim=("bead", (0, 1, 1)), geometry="exact").scene
    with pytest.raises(InputError, match=r"walls=\(\)"):
        write_input(sc, 1e-6, 5e-8, 10, str(tmp_path))
    assert not os.path.exists(tmp_path / "in.gran")


@pytest.mark.skipif(lammps_binary() is None, reason="LAMMPS (lmp) is not installed")
@pytest.mark.parametrize("kind, n", [("sc", 5), ("fcc", 5)])
def test_lammps_3d_positions_agree_with_our_verlet(kind, n):
    from topopt_gran.io.lammps import hertz_state, run_lammps
    from topopt_gran.solve.observers import Snapshots
    from topopt_gran.solve.simulate import simulate

    sc = free_crystal(kind, n)
    dt, t_end, every = 5e-8, 1.2e-4, 200
    lr = run_lammps(sc, t_end, dt, every)
    np.testing.assert_allclose(lr.mass, sc.props.mass, rtol=1e-12)
    res = simulate(sc, t_end, "verlet", dt, observers=[Snapshots(every)]).outputs[0]
    x = sc.X[None] + res["u"]
    assert lr.x.shape == x.shape
    if kind == "fcc":  # the [100] pulse spreads over the close-packed neighbours: y and z move too
        assert np.abs(res["u"][:, :, 1:]).max() > 1e-2 * np.abs(res["u"]).max()
    assert np.abs(x - lr.x).max() <= 1e-6 * np.abs(res["u"]).max()
    F_ours = np.array([hertz_state(sc, xi)[0] for xi in x])
    F_lmp = np.array([hertz_state(sc, xi)[0] for xi in lr.x])
    assert np.abs(F_ours - F_lmp).max() <= 1e-6 * F_ours.max()
