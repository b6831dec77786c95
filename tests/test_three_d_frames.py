"""The picture of a transient frame (issue 19 item 3; docs/outputs.md, docs/three_d.md).

``io.render.render_frame`` draws the state of a run at one time, particles coloured by their energy
on a log scale; a 3-D scene as its design picture (perspective and the cut through the impact
axis), a 2-D one top-down. ``simulate --vtk DIR --frames N`` draws N frames of the series. Checked
on the pulse of a 5 x 5 x 5 simple-cubic packing struck along [100] (without intruders it stays on
the impacted line, inside the cube): the colours follow the log scale; at an early frame the beads
near the striker are lit and the far ones dark; later the lit beads are inner ones, which the cut
shows and the perspective view hides; the CLI writes the frames and refuses bad ``--frames``.
"""
from __future__ import annotations

import re

import numpy as np
import pytest
from matplotlib import colormaps

from helpers import cli
from topopt_gran.io.render import FRAME_CMAP, energy_colours, pyvista_can_render, render_frame
from topopt_gran.model import lattice3d
from topopt_gran.solve.observers import Snapshots
from topopt_gran.solve.simulate import simulate

PANEL = 300  # pixels of each panel


@pytest.fixture(scope="module")
def pulse():
    """The 5^3 SC packing and its recorded run (every 1e-5 s up to 1.5e-4 s, Verlet)."""
    pk = lattice3d.crystal_packing("sc", (5, 5, 5), aim=("bead", (0, 2, 2)), v0=0.1)
    snaps = Snapshots(100)
    simulate(pk.scene, 1.5e-4, integrator="verlet", dt=1e-7, observers=[snaps])
    return pk, snaps.result()


def hot(image: np.ndarray) -> np.ndarray:
    """Pixels in the top ~15 % of the scale (inferno's yellows, lit or shaded): not the grey-blue
    background, not the dark or red lower part."""
    r, g, b = (image[..., c].astype(float) for c in range(3))
    return (r > 200) & (g > 150) & (b < 0.8 * g)


def frame_image(tmp_path, pk, frames, k: int, backend: str) -> np.ndarray:
    from PIL import Image

    if backend == "pyvista" and not pyvista_can_render():
        pytest.skip("pyvista cannot render off-screen here")
    path = render_frame(tmp_path / f"f{k}.png", pk.scene, frames["u"][k], frames["energy"][k], frames["t"][k],
                        size=(PANEL, PANEL), backend=backend)
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape[:2] == (PANEL, 2 * PANEL + 250)  # two panels and the legend
    return image


def test_the_colours_follow_the_log_scale():
    """top -> the colour map's top, 3 of 6 decades below -> its middle, 6 or more below and none ->
    its bottom."""
    cmap = colormaps[FRAME_CMAP]
    got = energy_colours([2.0, 2e-3, 2e-6, 2e-9, 0.0], 2.0, decades=6)
    want = cmap(np.array([1.0, 0.5, 0.0, 0.0, 0.0]))[:, :3]
    np.testing.assert_allclose(got, want, atol=1e-12)


@pytest.mark.parametrize("backend", ["pyvista", "mpl"])
def test_an_early_frame_lights_the_beads_near_the_striker_and_not_the_far_face(tmp_path, pulse, backend):
    pk, frames = pulse
    k = 5  # t = 5e-5 s: the pulse in the first bead
    line = [pk.crystal.bead(i, 2, 2) for i in range(5)]
    e = frames["energy"][k]
    assert e[line[0]] > 1e-6 * e.max() > e[line[-1]]  # the physics the picture must show
    cut = frame_image(tmp_path, pk, frames, k, backend)[:, PANEL:2 * PANEL]
    cols = np.flatnonzero(np.any(np.abs(cut.astype(float) - cut[0, 0]) > 30, axis=(0, 2)))  # the drawn span
    third = (cols.max() - cols.min()) // 3
    near, far = hot(cut[:, cols.min():cols.min() + third]).sum(), hot(cut[:, cols.max() - third:]).sum()
    print(f"\n{backend}: hot pixels near the striker {near}, at the far face {far}")
    assert near > 200 and far == 0


@pytest.mark.parametrize("backend", ["pyvista", "mpl"])
def test_the_cut_shows_the_inner_beads_of_the_wave_that_the_perspective_view_hides(tmp_path, pulse, backend):
    pk, frames = pulse
    k = 15  # t = 1.5e-4 s: the pulse in beads 1 and 2 of the impacted line, inside the cube
    e = frames["energy"][k]
    inner = [pk.crystal.bead(i, 2, 2) for i in (1, 2)]
    assert e[inner].min() > 0.3 * e.max()
    image = frame_image(tmp_path, pk, frames, k, backend)
    perspective, cut = hot(image[:, :PANEL]).sum(), hot(image[:, PANEL:2 * PANEL]).sum()
    print(f"\n{backend}: hot pixels perspective {perspective}, cut {cut}")
    assert cut > 300 and perspective < 0.05 * cut


def test_a_frame_with_the_wrong_shapes_is_refused(pulse):
    pk, frames = pulse
    with pytest.raises(ValueError, match=r"a frame needs energy \(126,\) and u \(126, 3\)"):
        render_frame("never.png", pk.scene, frames["u"][1], frames["energy"][1][:-1], 0.0)


# ------------------------------------------------------------------ the CLI
def test_simulate_draws_the_frames_next_to_the_series(tmp_path):
    from PIL import Image

    out = tmp_path / "vtk"
    rc, err = cli(["simulate", "cube_single_intruder", "--set", "n=5", "--t-end", "6e-5", "--vtk", str(out),
                   "--vtk-every", "20", "--frames", "2", "--quiet"])
    assert rc == 0, err
    pngs = sorted(out.glob("frame_*.png"))
    assert [p.name for p in pngs] == ["frame_000.png", "frame_001.png"] and (out / "series.pvd").is_file()
    w, h = Image.open(pngs[0]).size
    assert w > 2 * h  # two panels side by side (and the legend): the 3-D frame, not a flat one


@pytest.mark.parametrize("value", ["0", "-1", "1000000", "abc", "2.5"])
def test_bad_frames_are_refused_before_the_run(tmp_path, value):
    rc, msg = cli(["simulate", "chain_1d", "--set", "n=5", "--vtk", str(tmp_path / "never"), "--frames", value])
    assert rc == 2 and "Traceback" not in msg and len(msg.strip().splitlines()) == 1, msg
    assert re.search(r"--frames", msg), msg
    assert not (tmp_path / "never").exists()


def test_frames_without_vtk_are_refused():
    rc, msg = cli(["simulate", "chain_1d", "--set", "n=5", "--frames", "2"])
    assert rc == 2 and re.search(r"--frames 2 writes its pictures next to the series: add --vtk DIR", msg), msg


def test_a_2d_frame_colours_each_bead_by_its_energy(tmp_path):
    """The top-down frame of a 2-D packing, whose view maps world to pixels exactly (matplotlib:
    flat colours): the pixel at each bead's centre has that bead's colour on the scale."""
    from PIL import Image

    from topopt_gran.io.render import picture
    from topopt_gran.model import lattice

    pk = lattice.square_packing(4, 6, [], striker="centre", v0=0.1)
    snaps = Snapshots(250)
    simulate(pk.scene, 5e-5, integrator="verlet", dt=1e-7, observers=[snaps])
    fr = snaps.result()
    u, e = fr["u"][-1], fr["energy"][-1]
    path = render_frame(tmp_path / "f.png", pk.scene, u, e, fr["t"][-1], size=(400, 400), backend="mpl")
    image = np.asarray(Image.open(path).convert("RGB")).astype(float) / 255
    beads = [pk.bead(r, c) for r in (1, 2) for c in range(6)]  # the two struck rows, near to far
    view = picture(pk.scene, size=(400, 400)).view
    col, row = np.round(view.to_pixel(pk.scene.X[beads] + u[beads])).astype(int).T
    want = energy_colours(e[beads], e.max())
    assert e[beads[0]] > 1e3 * e[beads[5]]  # the pulse is near the striker
    np.testing.assert_allclose(image[row, col], want, atol=3 / 255)
