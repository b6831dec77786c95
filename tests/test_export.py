"""VTK export (meshio, pyvista), design pictures and plots."""
import subprocess
import sys
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest
from PIL import Image

from topopt_gran.model import lattice as L
from topopt_gran.solve.assembly import System
from topopt_gran.io.render import View, render_design
from topopt_gran.io.vtk import MATERIAL_CODES, contact_cells, write_design, write_series
from topopt_gran.io.render import picture, pyvista_can_render
from topopt_gran.io.plots import plot_convergence, plot_energy


def square_scene(ptfe=()):
    """3x3 square packing, one tungsten-carbide intruder at site (0, 0), a
    striker at the middle row behind an opening in the left wall, target group."""
    lay = L.square_layout(3, 3)
    for i in ptfe:
        lay.material[i] = "ptfe"
    L.add_intruders(lay, [(0, 0)])
    L.place_striker(lay, [3])
    scene = L.build_scene(lay, L.bounding_walls_square(lay, range(9)), no_wall_contact=[3])
    scene.groups["targets"] = np.array([5, 8])
    scene.probes = np.array([5])
    return scene


def hex_scene():
    lay = L.hex_layout(3)
    n = lay.n
    L.place_striker(lay, [n // 2 - 3])
    return L.build_scene(lay, L.bounding_walls_hex(lay, range(n)))


@pytest.fixture
def scene():
    return square_scene()


def test_design_round_trip(tmp_path, scene):
    rng = np.random.default_rng(0)
    m = len(contact_cells(scene)[0])
    design, A, peak = rng.random(scene.n), rng.random(m), rng.random(m)
    extra = {"sensitivity": rng.random(scene.n), "vec": rng.random((scene.n, 3))}
    path = write_design(tmp_path / "d.vtu", scene, design, A, peak, extra, targets=["targets"])
    mesh = meshio.read(path)
    np.testing.assert_array_equal(mesh.points[:, :2], scene.X)
    np.testing.assert_array_equal(mesh.points[:, 2], 0.0)
    assert [c.type for c in mesh.cells] == ["vertex", "line"]
    np.testing.assert_array_equal(mesh.cells[0].data[:, 0], np.arange(scene.n))
    np.testing.assert_array_equal(mesh.cells[1].data, scene.elements["contacts"].nodes)
    pd = mesh.point_data
    expected = {
        "radius": scene.props.R, "mass": scene.props.mass, "design": design,
        "material": [MATERIAL_CODES[x] for x in scene.material],
        "is_target": np.isin(np.arange(scene.n), [5, 8]), "is_probe": np.arange(scene.n) == 5,
        "is_striker": np.arange(scene.n) == scene.striker,
        "is_wall_contact": np.isin(np.arange(scene.n), [0, 1, 2, 5, 6, 7, 8]),
        "is_intruder": scene.kind == "intruder", "group_targets": np.isin(np.arange(scene.n), [5, 8]),
        **extra,
    }
    assert set(pd) == set(expected)
    for k, v in expected.items():
        np.testing.assert_array_equal(pd[k], np.asarray(v, dtype=pd[k].dtype), err_msg=k)
    for k, v in {"A": A, "peak_force": peak}.items():
        np.testing.assert_array_equal(mesh.cell_data[k][0], 0.0)
        np.testing.assert_array_equal(mesh.cell_data[k][1], v)
    from topopt_gran.io.vtk import element_type_codes

    assert {k: int(v[0]) for k, v in mesh.field_data.items()} == {
        **{f"material_code_{k}": c for k, c in MATERIAL_CODES.items()},
        **{f"element_type_code_{k}": c for k, c in element_type_codes().items()}}
    np.testing.assert_array_equal(mesh.cell_data["element_type"][1], element_type_codes()["hertz_sphere"])


def test_default_prefactors_are_the_systems(tmp_path, scene):
    mesh = meshio.read(write_design(tmp_path / "d.vtu", scene))
    A = System(scene).group("contacts").params[:, 0]
    np.testing.assert_allclose(mesh.cell_data["A"][1], A, rtol=1e-12)
    np.testing.assert_array_equal(mesh.cell_data["peak_force"][1], 0.0)
    np.testing.assert_array_equal(mesh.point_data["design"], 1.0)


def series(tmp_path, scene, n_frames=7, every=2):
    rng = np.random.default_rng(1)
    m = len(contact_cells(scene)[0])
    t = np.linspace(0.0, 6e-5, n_frames)
    U = 1e-5 * rng.standard_normal((n_frames, scene.n, 2))
    V = rng.standard_normal((n_frames, scene.n, 2))
    E, F = rng.random((n_frames, scene.n)), rng.random((n_frames, m))
    pvd = write_series(tmp_path / "run", scene, t, U, V, E, F, every=every)
    return pvd, t, U, V, E, F


def test_series_steps_times_and_arrays(tmp_path, scene):
    pvd, t, U, V, E, F = series(tmp_path, scene)
    sets = ET.parse(pvd).getroot().find("Collection").findall("DataSet")
    assert len(sets) == 4
    np.testing.assert_array_equal([float(s.get("timestep")) for s in sets], t[::2])
    for k, s in enumerate(sets):
        f = 2 * k
        mesh = meshio.read(tmp_path / "run" / s.get("file"))
        np.testing.assert_array_equal(mesh.points[:, :2], scene.X + U[f])
        np.testing.assert_array_equal(mesh.point_data["displacement"][:, :2], U[f])
        np.testing.assert_array_equal(mesh.point_data["velocity"][:, :2], V[f])
        np.testing.assert_array_equal(mesh.point_data["energy"], E[f])
        np.testing.assert_array_equal(mesh.cell_data["contact_force"][1], F[f])
        np.testing.assert_array_equal(mesh.point_data["radius"], scene.props.R)


def test_pyvista_reads_vtu_and_pvd(tmp_path, scene):
    import pyvista as pv

    m = len(contact_cells(scene)[0])
    grid = pv.read(write_design(tmp_path / "d.vtu", scene))
    assert grid.n_points == scene.n and grid.n_cells == scene.n + m
    assert {"radius", "material", "design", "is_target"} <= set(grid.point_data)
    assert {"A", "peak_force"} <= set(grid.cell_data)
    assert grid.field_data["material_code_steel"][0] == MATERIAL_CODES["steel"]
    pvd, t, U, *_ = series(tmp_path, scene)
    reader = pv.PVDReader(pvd)
    np.testing.assert_allclose(reader.time_values, t[::2])
    reader.set_active_time_value(t[4])
    frame = reader.read()[0]
    np.testing.assert_allclose(frame.points[:, :2], scene.X + U[4])
    assert "energy" in frame.point_data and "contact_force" in frame.cell_data


def test_importing_export_does_not_import_pyvista():
    code = "import sys, topopt_gran.io, topopt_gran.io.plots; print('pyvista' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def patch_mean(img, xy, half=3):
    c, r = np.round(xy).astype(int)
    return img[r - half:r + half + 1, c - half:c + half + 1, :3].astype(float).mean(axis=(0, 1))


@pytest.mark.parametrize("backend", ["pyvista", "mpl"])
def test_render_known_design(tmp_path, scene, backend):
    """Checkerboard of steel (1) and PTFE (0) beads: dark and light discs at
    the projected centres, orange target rings, exact image size."""
    size = (640, 480)
    value = np.ones(scene.n)
    value[1:9:2] = 0.0  # beads 1, 3, 5, 7 PTFE; intruder and striker steel
    path = render_design(tmp_path / "d.png", scene, value, targets=["targets"], size=size, backend=backend)
    img = np.asarray(Image.open(path))
    assert img.shape[:2] == (480, 640)
    view = picture(scene, value, ["targets"], size).view
    px = view.to_pixel(scene.X)
    for i in range(scene.n):
        grey = patch_mean(img, px[i], half=1 if scene.kind[i] == "intruder" else 3)
        if value[i] == 1:
            assert grey.max() < 60, (i, grey)
        else:
            assert grey.min() > 200, (i, grey)
    ring = patch_mean(img, view.to_pixel(scene.X[8] + [0.8 * scene.props.R[8], 0])[0], half=0)
    assert ring[0] > 200 and 80 < ring[1] < 200 and ring[2] < 80, ring
    background = patch_mean(img, (5, 5))
    assert np.all(np.abs(background - 255 * np.array([0.86, 0.89, 0.93])) < 3)


def test_render_default_values_from_material(tmp_path):
    scene = square_scene(ptfe=[0, 4, 8])
    path = render_design(tmp_path / "m.png", scene, backend="pyvista")
    img = np.asarray(Image.open(path))
    assert img.shape[:2] == (800, 800)
    px = picture(scene).view.to_pixel(scene.X)
    for i in range(9):
        grey = patch_mean(img, px[i])
        assert (grey.min() > 200) if scene.material[i] == "ptfe" else (grey.max() < 60), (i, grey)


def test_pyvista_renders_here_and_auto_uses_it(tmp_path):
    assert pyvista_can_render()
    scene = hex_scene()
    path = render_design(tmp_path / "h.png", scene, size=(300, 200))
    assert np.asarray(Image.open(path)).shape[:2] == (200, 300)


def test_view_fits_the_scene():
    scene = hex_scene()
    view = picture(scene, size=(400, 200)).view
    assert isinstance(view, View)
    lo = view.to_pixel(scene.X - scene.props.R[:, None])
    hi = view.to_pixel(scene.X + scene.props.R[:, None])
    assert np.all((lo >= 0) & (lo <= [400, 200]) & (hi >= 0) & (hi <= [400, 200]))


def test_plots_write_pngs(tmp_path):
    t = np.linspace(0, 1e-4, 50)
    p = plot_energy(tmp_path / "e.png", t, np.sin(t * 3e4) ** 2,
                    {"steel": np.ones(50) * 0.5, "ptfe": (t[::2], np.ones(25) * 0.2)}, size=(6, 3))
    hist = {name: [{"iter": k, "objective": 1 / (k + 1 + s), "n_forward": 3 * k + 1} for k in range(10)]
            for s, name in enumerate(["ipopt", "bga"])}
    q = plot_convergence(tmp_path / "c.png", hist, benchmarks={"uniform steel": 0.5}, logy=True)
    r = plot_convergence(tmp_path / "c1.png", hist["ipopt"], best_so_far="max")
    for path, shape in [(p, (300, 600)), (q, (400, 700)), (r, (400, 700))]:
        img = np.asarray(Image.open(path))
        assert img.shape[:2] == shape and img.std() > 0


def test_series_takes_system_contact_forces(tmp_path, scene):
    """Forces per element group, as ``System.contact_forces`` gives them frame by
    frame: line cells get the contact forces, particles their wall force."""
    sys_ = System(scene)
    rng = np.random.default_rng(2)
    U = 1e-6 * rng.standard_normal((3, scene.n, 2))
    per_frame = [sys_.contact_forces(u.ravel()) for u in U]
    per_group = [[f[g] for f in per_frame] for g in range(len(sys_.groups))]
    pvd = write_series(tmp_path / "run", scene, [0.0, 1.0, 2.0], U, contact_force=per_group)
    last = ET.parse(pvd).getroot().find("Collection").findall("DataSet")[-1].get("file")
    mesh = meshio.read(tmp_path / "run" / last)
    np.testing.assert_array_equal(mesh.cell_data["contact_force"][1], per_frame[2][0])
    wall = np.bincount(scene.elements["walls"].nodes[:, 0], per_frame[2][1], minlength=scene.n)
    np.testing.assert_array_equal(mesh.point_data["wall_force"], wall)


@pytest.mark.parametrize("backend", ["pyvista", "mpl"])
def test_design_picture_with_legend_shows_intruders_empty_sites_and_fixed_beads(tmp_path, backend):
    """The optimisation picture: on the 4 x 4 packing of ``dispersion``, placed intruders in the
    intruder colour, empty sites pale, fixed steel beads neutral grey; a legend strip on the right
    of the packing holding a disc of each colour."""
    from topopt_gran.studies.postprocess import design_legend, design_values
    from topopt_gran.studies.prepare import reduced_problem
    from topopt_gran.io.render import FIXED, LEGEND_WIDTH, PHASE_COLOURS

    prob, rp = reduced_problem("dispersion", {"rows": 4, "cols": 4, "t_end": 3e-4})
    x = np.where(np.arange(rp.n) % 2 == 0, 1.0, rp.lower)
    sc = rp.scene.with_props(rp.props(x))
    dv, legend = design_values(rp, x), design_legend(rp)
    size = (600, 600)
    path = render_design(tmp_path / "d.png", sc, dv, targets=["targets"], size=size, backend=backend, legend=legend)
    img = np.asarray(Image.open(path))
    assert img.shape[:2] == (600, 600 + LEGEND_WIDTH)
    px = picture(sc, dv, ["targets"], size, legend=legend).view.to_pixel(sc.X)
    sites = rp.param.particles
    on = dv[sites] > 0.5
    assert on.any() and (~on).any()
    for i in sites[on]:
        assert np.allclose(patch_mean(img, px[i], half=1), 255 * np.array(PHASE_COLOURS["tc"]), atol=12), i
    for i in sites[~on]:
        assert np.allclose(patch_mean(img, px[i], half=1), 255 * np.array(PHASE_COLOURS["empty"]), atol=12), i
    fixed = [i for i in range(sc.n) if sc.kind[i] == "bead" and i not in prob.scene.groups["targets"]]
    for i in fixed:
        assert np.allclose(patch_mean(img, px[i]), 255 * np.array(FIXED), atol=12), i
    strip = img[:, 600:, :3].reshape(-1, 3).astype(float)
    for rgb in (PHASE_COLOURS["tc"], PHASE_COLOURS["empty"], FIXED):
        assert np.min(np.abs(strip - 255 * np.array(rgb)).max(axis=1)) < 12, rgb


def test_design_picture_of_a_3d_scene_is_the_3d_one_never_the_flat_one(tmp_path):
    """render_design draws a 3-D scene in perspective and cut (two panels; tests/test_three_d.py has
    its pixel test); the flat 2-D layout itself still refuses it."""
    from PIL import Image

    lay = L.square_layout(2, 2)
    sc = L.build_scene(lay)
    X3 = np.column_stack([sc.X, np.zeros(sc.n)])
    sc3 = type(sc)(X=X3, props=sc.props, material=sc.material, velocity0=np.zeros((sc.n, 3)))
    from topopt_gran.errors import InputError

    with pytest.raises(InputError, match="3-D"):
        picture(sc3)
    path = render_design(tmp_path / "d.png", sc3, size=(200, 200), backend="mpl")
    assert Image.open(path).size == (400, 200)
