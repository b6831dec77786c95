"""Design pictures: a top-down view of the packing.

Each particle is a disc of its radius. Without a legend, grey from white
(PTFE, design value 0) to black (steel, value 1). With a :class:`Legend`
(what ``optimize`` draws), the designed particles take the colour of their
phase (an empty site pale, an intruder in a strong colour, steel dark
blue-grey, PTFE cream; values in between are blended and named "partial"),
the particles the design does not control a neutral grey, and a legend on
the right names them all. Target particles carry an orange ring; the striker
has a red ring and a red arrow along its initial velocity (+x by default);
walls are thick blue lines. The camera is a
top-down parallel projection fitted to the scene (:class:`View`), so world
coordinates map to pixels exactly (:meth:`View.to_pixel`).

:func:`render_design` draws with pyvista off-screen (no display needed: the
VTK wheel falls back to EGL or OSMesa without an X server);
:func:`render_design_mpl` draws the same picture with matplotlib and is used
when pyvista cannot render. pyvista is imported only inside the pyvista
renderer.

A 3-D scene (``scene.dim == 3``) is drawn by :func:`render_design_3d` instead, never flattened: two
panels, a perspective view of the whole packing and a cut through the impact axis (the particles
on and behind the plane through the striker's line, seen face-on), so the inner beads show.
Particles are lit spheres in the same colours; targets carry an orange halo, the striker is red
with an arrow, walls are blue outlines.
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.io.vtk import target_mask
from topopt_gran.model.materials import get_material

BACKGROUND = (0.86, 0.89, 0.93)
EDGE = (0.45, 0.45, 0.45)
TARGET = (1.0, 0.55, 0.0)
STRIKER = (0.85, 0.1, 0.1)
WALL = (0.12, 0.23, 0.45)
N_SEG = 72  # polygon vertices per disc
FIXED = (0.72, 0.72, 0.72)  # particles the design does not control
#: phase colours by material name; "empty" is a pale disc, unknown names take tab10 colours
PHASE_COLOURS = {"empty": (0.97, 0.97, 0.97), "tc": (0.80, 0.05, 0.30), "steel": (0.25, 0.25, 0.28),
                 "brass": (0.86, 0.64, 0.10), "ptfe": (0.98, 0.90, 0.68), "delrin": (0.55, 0.35, 0.20)}
LEGEND_WIDTH = 250  # pixels added on the right for the legend


@dataclass
class Legend:
    """What the colours mean: ``phases`` ``[(design value, name), ...]`` (the law's pure phases,
    e.g. ``[(0, "empty"), (1, "tc")]``), ``designed`` ``(n,)`` mask of the particles the design
    controls, ``fixed_name`` how to call the others."""

    phases: list
    designed: np.ndarray
    fixed_name: str = "fixed (not designed)"

    def colour(self, name: str, k: int):
        if name in PHASE_COLOURS:
            return PHASE_COLOURS[name]
        from matplotlib import colormaps

        return tuple(colormaps["tab10"](k % 10)[:3])

    def colours(self, value: np.ndarray) -> np.ndarray:
        """``(n, 3)`` RGB: designed particles blended between their phases' colours, others grey."""
        out = np.tile(FIXED, (len(value), 1))
        d = np.asarray(self.designed, bool)
        out[d] = self._blend(np.asarray(value, float)[d])
        return out

    def _blend(self, value: np.ndarray) -> np.ndarray:
        stops = np.array([v for v, _ in self.phases])
        rgb = np.array([self.colour(name, k) for k, (_, name) in enumerate(self.phases)])
        return np.column_stack([np.interp(value, stops, rgb[:, c]) for c in range(3)])

    def entries(self, value: np.ndarray) -> list:
        """``[(label, rgb), ...]``: each phase with its count, the "partial" (grey) values if any,
        then the particles not designed."""
        d = np.asarray(self.designed, bool)
        vd = np.asarray(value, float)[d]
        stops = np.array([v for v, _ in self.phases])
        near = np.abs(vd[:, None] - stops[None, :]) < 0.01
        kind = "intruder, " if any(name == "empty" for _, name in self.phases) else ""
        out = [(f"{'empty site' if name == 'empty' else kind + name} ({int(near[:, k].sum())})",
                self.colour(name, k)) for k, (_, name) in enumerate(self.phases)]
        grey = vd[~near.any(axis=1)]
        if grey.size:
            out.append((f"partial, in between ({grey.size})", tuple(self._blend(np.median(grey, keepdims=True))[0])))
        if np.any(~d):
            out.append((f"{self.fixed_name} ({int(np.sum(~d))})", FIXED))
        return out


@dataclass
class View:
    """Parallel top-down view: ``centre`` (world), ``scale`` = half the image
    height in world units (VTK's parallel scale), ``size = (width, height)``
    in pixels."""

    centre: np.ndarray
    scale: float
    size: tuple[int, int]

    @property
    def half_width(self) -> float:
        return self.scale * self.size[0] / self.size[1]

    def to_pixel(self, xy) -> np.ndarray:
        """World ``(k, 2)`` points to image ``(k, 2)`` ``(column, row)`` pixel
        coordinates (row 0 at the top)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=float))[:, :2]
        w, h = self.size
        px = h / (2.0 * self.scale)
        return np.column_stack([w / 2 + (xy[:, 0] - self.centre[0]) * px,
                                h / 2 - (xy[:, 1] - self.centre[1]) * px])


@dataclass
class Picture:
    """What to draw, in world coordinates (shared by both renderers)."""

    X: np.ndarray  # (n, 2) centres
    R: np.ndarray  # (n,)
    rgb: np.ndarray  # (n, 3) disc colours
    targets: np.ndarray  # (n,) bool
    striker: int | None
    arrow: tuple[np.ndarray, np.ndarray] | None  # start, vector
    walls: list[tuple[np.ndarray, np.ndarray]]  # segment end points
    view: View
    legend: list = None  # [(label, rgb), ...] drawn on the right, or None


def material_value(scene) -> np.ndarray:
    """Default grey value: ``log(E / E_ptfe) / log(E_steel / E_ptfe)`` clipped
    to [0, 1] (steel and tungsten carbide 1, PTFE 0, brass ~0.9)."""
    lo, hi = get_material("ptfe").E, get_material("steel").E
    return np.clip(np.log(scene.props.E / lo) / np.log(hi / lo), 0.0, 1.0)


def wall_segments(scene) -> list[tuple[np.ndarray, np.ndarray]]:
    """One segment per wall contact: the wall line through the contact point
    ``X_i + R_i n``, ``R_i`` to either side, or up to the corner where the
    particle touches another wall. Neighbouring contacts join into a
    continuous wall; an opening (a bead left out, e.g. for the striker) stays
    open."""
    walls = [(i, n[:2]) for g in scene.elements.values() if g.kind == "hertz_wall"
             for i, n in zip(g.nodes[:, 0], g.data["n"])]
    segs = []
    for i, n in walls:
        x, r = scene.X[i, :2], scene.props.R[i]
        t = np.array([-n[1], n[0]])
        ends = [-r, r]
        for j, m in walls:  # corner with another wall touching the same particle
            if j == i and abs(t @ m) > 1e-9:
                c = r * (1 - n @ m) / (t @ m)  # (x + r n + c t - x) . m = r
                ends[int(c > 0)] = c
        segs.append((x + r * n + ends[0] * t, x + r * n + ends[1] * t))
    return segs


def picture(scene, design_values=None, targets=(), size=(800, 800), margin=0.06,
            legend: Legend | None = None) -> Picture:
    """Lay out the picture and fit the view to it (a legend is drawn in ``LEGEND_WIDTH`` more
    pixels on the right of the view)."""
    if scene.dim != 2:
        raise InputError(f"the flat design picture draws 2-D scenes; this scene is {scene.dim}-D (a top view "
                         "would hide the beads behind each other): render_design draws a 3-D scene in perspective "
                         "and cut (picture_3d); or open design.vtu in ParaView")
    X, R = scene.X[:, :2], np.asarray(scene.props.R, dtype=float)
    value = (material_value(scene) if design_values is None
             else np.clip(np.asarray(design_values, dtype=float), 0.0, 1.0))
    if value.shape != (scene.n,):
        raise ValueError(f"design_values has shape {value.shape}; expected ({scene.n},)")
    rgb = np.tile(1.0 - value[:, None], (1, 3)) if legend is None else legend.colours(value)
    walls = wall_segments(scene)
    arrow = None
    pts = [X - R[:, None], X + R[:, None]] + [np.array(s) for s in walls]
    if scene.striker is not None:
        s = scene.striker
        v = scene.velocity0[s, :2]
        d = v / np.linalg.norm(v) if np.linalg.norm(v) > 0 else np.array([1.0, 0.0])
        start = X[s] - 3.2 * R[s] * d
        arrow = (start, 1.9 * R[s] * d)
        pts.append(start[None])
    pts = np.vstack(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    w, h = size
    half = (hi - lo) / 2 * (1 + 2 * margin)
    scale = max(half[1], half[0] * h / w)
    view = View((lo + hi) / 2, float(scale), (int(w), int(h)))
    entries = None if legend is None else legend.entries(value)
    return Picture(X, R, rgb, target_mask(scene, targets), scene.striker, arrow, walls, view, entries)


def render_design(path_png, scene, design_values=None, targets=(), size=(800, 800),
                  backend="auto", legend: Legend | None = None) -> str:
    """Draw a design to ``path_png``; return the path.

    ``design_values``: ``(n,)`` grey value per particle in [0, 1] (default
    :func:`material_value`); ``targets``: group names (or index arrays) to
    outline; ``size = (width, height)`` in pixels. ``backend``: ``"pyvista"``,
    ``"mpl"`` or ``"auto"`` (pyvista if it can render off-screen here, which is
    probed once in a subprocess, else matplotlib). ``legend``: colour by phase and name the
    phases, the targets and the striker on the right (see :class:`Legend`).
    """
    if scene.dim == 3:
        return render_design_3d(path_png, scene, design_values, targets, size, backend, legend)
    pic = picture(scene, design_values, targets, size, legend=legend)
    backend = _backend(backend)
    if backend == "pyvista":
        return _render_pyvista(os.fspath(path_png), pic)
    return _render_mpl(os.fspath(path_png), pic)


def _backend(backend: str) -> str:
    """``"pyvista"`` or ``"mpl"`` (``"auto"``: pyvista if it renders off-screen here, with a warning if not)."""
    if backend == "auto":
        backend = "pyvista" if pyvista_can_render() else "mpl"
        if backend == "mpl":
            warnings.warn("pyvista cannot render off-screen here; drawing with matplotlib")
    if backend not in ("pyvista", "mpl"):
        raise ValueError(f"backend={backend!r}: use 'auto', 'pyvista' or 'mpl'")
    return backend


def render_design_mpl(path_png, scene, design_values=None, targets=(), size=(800, 800),
                      legend: Legend | None = None) -> str:
    """The same picture as :func:`render_design`, drawn with matplotlib."""
    return render_design(path_png, scene, design_values, targets, size, backend="mpl", legend=legend)


@functools.lru_cache(maxsize=1)
def pyvista_can_render() -> bool:
    """Whether pyvista renders off-screen here (tried in a subprocess: a VTK
    that finds no usable OpenGL context may crash instead of raising)."""
    code = ("import pyvista as pv; p = pv.Plotter(off_screen=True, window_size=(16, 16)); "
            "p.add_mesh(pv.Sphere()); assert p.screenshot(None).shape == (16, 16, 3)")
    try:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _circles(X, R, z, closed_faces: bool):
    """Polygon discs (``faces``) or closed polylines (``lines``) in VTK layout."""
    phi = np.linspace(0, 2 * np.pi, N_SEG, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    P = (X[:, None, :] + R[:, None, None] * ring[None]).reshape(-1, 2)
    P = np.column_stack([P, np.full(len(P), z)])
    ids = np.arange(len(P)).reshape(len(X), N_SEG)
    if closed_faces:
        return P, np.column_stack([np.full(len(X), N_SEG), ids]).ravel()
    return P, np.column_stack([np.full(len(X), N_SEG + 1), ids, ids[:, :1]]).ravel()


def _plotter(pv, **kw):
    """An off-screen plotter, its window made (VTK's "bad X server connection" silenced before EGL
    takes over when there is no display)."""
    from vtkmodules.vtkCommonCore import vtkLogger

    cutoff = vtkLogger.GetCurrentVerbosityCutoff()
    if not os.environ.get("DISPLAY"):
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    try:
        p = pv.Plotter(off_screen=True, **kw)
        p.ren_win.Render()
    finally:
        vtkLogger.SetStderrVerbosity(cutoff)
    return p


def _render_pyvista(path, pic: Picture) -> str:
    import pyvista as pv

    view, (w, h) = pic.view, pic.view.size
    lw = max(1.0, h / 500)
    eps = 1e-3 * view.scale
    p = _plotter(pv, window_size=(w, h))
    p.set_background(BACKGROUND)
    P, faces = _circles(pic.X, pic.R, 0.0, True)
    discs = pv.PolyData(P, faces=faces)
    discs.cell_data["rgb"] = (np.clip(pic.rgb, 0, 1) * 255).astype(np.uint8)
    p.add_mesh(discs, scalars="rgb", rgb=True, show_scalar_bar=False, lighting=False)

    def rings(mask, factor, z, color, width):
        if np.any(mask):
            P, lines = _circles(pic.X[mask], factor * pic.R[mask], z, False)
            p.add_mesh(pv.PolyData(P, lines=lines), color=color, line_width=width, lighting=False)

    rings(np.ones(len(pic.R), bool), 1.0, eps, EDGE, lw)
    rings(pic.targets, 0.8, 2 * eps, TARGET, 3 * lw)
    if pic.striker is not None:
        rings(np.arange(len(pic.R)) == pic.striker, 0.8, 2 * eps, STRIKER, 3 * lw)
    for a, b in pic.walls:
        p.add_mesh(pv.Line((*a, 3 * eps), (*b, 3 * eps)), color=WALL, line_width=6 * lw, lighting=False)
    if pic.arrow is not None:
        start, vec = pic.arrow
        L = float(np.linalg.norm(vec))
        arrow = pv.Arrow(start=(*start, 4 * eps), direction=(*vec, 0.0), tip_length=0.35, tip_radius=0.18,
                         shaft_radius=0.06, scale=L)
        p.add_mesh(arrow, color=STRIKER, lighting=False)
    cx, cy = view.centre
    p.camera_position = [(cx, cy, 100 * view.scale), (cx, cy, 0.0), (0.0, 1.0, 0.0)]
    p.camera.parallel_projection = True
    p.camera.parallel_scale = view.scale
    p.renderer.ResetCameraClippingRange()
    if not pic.legend:
        p.screenshot(path)
        p.close()
        return path
    image = p.screenshot(None, return_img=True)
    p.close()
    fig, ax = _legend_figure(pic.view.size, _legend_rows(pic) if pic.legend else None)
    ax.imshow(image, extent=(0, 1, 0, 1), aspect="auto", interpolation="nearest")
    fig.savefig(path, dpi=100, facecolor=BACKGROUND)
    return path


def _legend_figure(size, rows=None):
    """A figure of ``size`` pixels plus ``LEGEND_WIDTH`` pixels on the right holding the legend
    ``rows`` ``[(label, rgb), ...]`` (none: no legend); returns it and the axes of the view (axis off)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    (w, h), dpi = size, 100
    extra = LEGEND_WIDTH if rows else 0
    fig = Figure(figsize=((w + extra) / dpi, h / dpi), dpi=dpi, facecolor=BACKGROUND)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, w / (w + extra), 1))
    ax.set_axis_off()
    if rows:
        handles = [Line2D([], [], ls="none", marker="o", ms=11, mfc=rgb, mec=EDGE, label=label)
                   for label, rgb in rows]
        fig.legend(handles=handles, loc="center right", frameon=False, fontsize=10)
    return fig, ax


def _render_mpl(path, pic: Picture) -> str:
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle, FancyArrow

    view, h, dpi = pic.view, pic.view.size[1], 100
    lw = max(1.0, h / 500) * 72 / dpi  # pixels -> points
    fig, ax = _legend_figure(pic.view.size, _legend_rows(pic) if pic.legend else None)
    (cx, cy), hw = view.centre, view.half_width
    ax.set_xlim(cx - hw, cx + hw)
    ax.set_ylim(cy - view.scale, cy + view.scale)
    ax.add_collection(PatchCollection([Circle(x, r) for x, r in zip(pic.X, pic.R)],
                                      facecolors=np.clip(pic.rgb, 0, 1), edgecolors=EDGE, linewidths=lw))
    ring = lambda i, c: Circle(pic.X[i], 0.8 * pic.R[i], fill=False, edgecolor=c, lw=3 * lw)  # noqa: E731
    ax.add_collection(PatchCollection([ring(i, TARGET) for i in np.flatnonzero(pic.targets)],
                                      match_original=True))
    if pic.striker is not None:
        ax.add_patch(ring(pic.striker, STRIKER))
    ax.add_collection(LineCollection([np.array(s) for s in pic.walls], colors=[WALL], linewidths=6 * lw))
    if pic.arrow is not None:
        (x, y), (dx, dy) = pic.arrow
        L = np.hypot(dx, dy)
        ax.add_patch(FancyArrow(x, y, dx, dy, width=0.12 * L, head_width=0.36 * L, head_length=0.35 * L,
                                length_includes_head=True, color=STRIKER))
    fig.savefig(path, dpi=dpi, facecolor=BACKGROUND)
    return path


def _legend_rows(pic, marks=("orange ring", "red ring, arrow", "blue line")) -> list:
    """The phase entries, then how targets, the striker and walls are marked (``marks``)."""
    rows = list(pic.legend or [])
    if np.any(pic.targets):
        rows.append((f"target ({marks[0]})", TARGET))
    if pic.striker is not None:
        rows.append((f"striker ({marks[1]})", STRIKER))
    if pic.walls:
        rows.append((f"wall ({marks[2]})", WALL))
    return rows


# --------------------------------------------------------------------------- 3-D scenes
CUT_KEEP = 1.0  # the cut keeps particles whose centre is at most this many largest radii in front of its plane


@dataclass
class Picture3D:
    """What a 3-D design picture draws, in world coordinates (shared by both renderers)."""

    X: np.ndarray  # (n, 3) centres
    R: np.ndarray  # (n,)
    rgb: np.ndarray  # (n, 3)
    targets: np.ndarray  # (n,) bool
    striker: int | None
    arrow: tuple[np.ndarray, np.ndarray] | None  # start, vector
    walls: list  # closed outlines, (k, 3) corner points each
    cut_point: np.ndarray  # a point of the cut plane (on the impact axis)
    cut_normal: np.ndarray  # its unit normal: the cut keeps the side opposite to it, seen from it
    up: np.ndarray  # the camera's up direction in the cut panel
    size: tuple[int, int]  # pixels of each panel
    legend: list = None

    @property
    def kept(self) -> np.ndarray:
        """``(n,)`` bool: the particles the cut panel draws."""
        # the next plane of beads (2 R in front) goes; intruders between it and the cut plane stay
        return (self.X - self.cut_point) @ self.cut_normal <= CUT_KEEP * self.R.max() * (1.0 + 1e-9)


def _impact_frame(scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A point on the impact axis, its direction and the cut plane's normal (the coordinate axis
    most perpendicular to the direction, z first, made exactly perpendicular)."""
    X = scene.X
    if scene.striker is not None and np.linalg.norm(scene.velocity0[scene.striker]) > 0:
        p, d = X[scene.striker], scene.velocity0[scene.striker] / np.linalg.norm(scene.velocity0[scene.striker])
    else:
        p, d = X.mean(axis=0), np.array([1.0, 0.0, 0.0])
    e = np.eye(3)[[2, 1, 0]][int(np.argmin(np.abs(np.eye(3)[[2, 1, 0]] @ d) > 0.9))]
    n = e - (e @ d) * d
    return p, d, n / np.linalg.norm(n)


def wall_outlines(scene) -> list[np.ndarray]:
    """One closed rectangle per planar wall (the wall contacts sharing a normal): the wall plane
    through the contact points, as far as they reach along the plane's two axes (plus a radius)."""
    out = []
    for g in scene.elements.values():
        if g.kind != "hertz_wall" or len(g) == 0:
            continue
        i, n = g.nodes[:, 0], g.data["n"]
        for nrm in np.unique(np.round(n, 12), axis=0):
            on = np.all(np.isclose(n, nrm), axis=1)
            P = scene.X[i[on]] + scene.props.R[i[on], None] * nrm
            axis = int(np.argmax(np.abs(nrm)))
            a, b = [c for c in range(3) if c != axis]
            r = float(scene.props.R[i[on]].max())
            lo, hi = P.min(axis=0) - r, P.max(axis=0) + r
            corners = []
            for ua, ub in ((lo[a], lo[b]), (hi[a], lo[b]), (hi[a], hi[b]), (lo[a], hi[b]), (lo[a], lo[b])):
                q = np.empty(3)
                q[axis], q[a], q[b] = P[0, axis], ua, ub
                corners.append(q)
            out.append(np.array(corners))
    return out


def picture_3d(scene, design_values=None, targets=(), size=(800, 800), legend: Legend | None = None) -> Picture3D:
    """Lay out a 3-D design picture (colours as :func:`picture`)."""
    if scene.dim != 3:
        raise InputError(f"picture_3d draws 3-D scenes; this scene is {scene.dim}-D (use picture)")
    R = np.asarray(scene.props.R, dtype=float)
    value = (material_value(scene) if design_values is None
             else np.clip(np.asarray(design_values, dtype=float), 0.0, 1.0))
    if value.shape != (scene.n,):
        raise ValueError(f"design_values has shape {value.shape}; expected ({scene.n},)")
    rgb = np.tile(1.0 - value[:, None], (1, 3)) if legend is None else legend.colours(value)
    p, d, n = _impact_frame(scene)
    arrow = None
    if scene.striker is not None:
        s = scene.striker
        arrow = (scene.X[s] - 3.2 * R[s] * d, 1.9 * R[s] * d)
    entries = None if legend is None else legend.entries(value)
    return Picture3D(scene.X.copy(), R, rgb, target_mask(scene, targets), scene.striker, arrow, wall_outlines(scene),
                     p, n, np.cross(n, d), (int(size[0]), int(size[1])), entries)


def render_design_3d(path_png, scene, design_values=None, targets=(), size=(800, 800), backend="auto",
                     legend: Legend | None = None) -> str:
    """Draw a 3-D design to ``path_png`` as two panels of ``size`` pixels each: a perspective view and
    the cut through the impact axis (module docstring); arguments as :func:`render_design`."""
    pic = picture_3d(scene, design_values, targets, size, legend)
    if _backend(backend) == "pyvista":
        return _render3d_pyvista(os.fspath(path_png), pic)
    return _render3d_mpl(os.fspath(path_png), pic)


def _legend_rows_3d(pic: Picture3D) -> list:
    return _legend_rows(pic, ("orange halo", "red, arrow", "blue outline")) + [
        ("right: cut (impact axis)", BACKGROUND)]


def _spheres(pv, X, R, rgb):
    """One mesh of spheres of radii ``R`` coloured ``rgb`` (per point of the glyphs)."""
    cloud = pv.PolyData(np.asarray(X, float))
    cloud["scale"] = 2.0 * np.asarray(R, float)  # pv.Sphere() has radius 0.5
    cloud["rgb"] = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    return cloud.glyph(scale="scale", orient=False, geom=pv.Sphere(theta_resolution=20, phi_resolution=20))


def _panel_3d(pv, p, pic: Picture3D, mask: np.ndarray):
    """Draw the particles ``mask``, the targets' halos, the striker, its arrow and the walls."""
    p.set_background(BACKGROUND)
    if np.any(mask):
        p.add_mesh(_spheres(pv, pic.X[mask], pic.R[mask], pic.rgb[mask]), scalars="rgb", rgb=True,
                   show_scalar_bar=False, smooth_shading=True)
    halo = mask & pic.targets
    if np.any(halo):
        p.add_mesh(_spheres(pv, pic.X[halo], 1.12 * pic.R[halo], np.tile(TARGET, (int(halo.sum()), 1))),
                   color=TARGET, opacity=0.35)
    if pic.striker is not None and mask[pic.striker]:
        p.add_mesh(_spheres(pv, pic.X[[pic.striker]], pic.R[[pic.striker]], np.array([STRIKER])), color=STRIKER)
    if pic.arrow is not None:
        start, vec = pic.arrow
        L = float(np.linalg.norm(vec))
        p.add_mesh(pv.Arrow(start=start, direction=vec, tip_length=0.35, tip_radius=0.18, shaft_radius=0.06,
                            scale=L), color=STRIKER)
    for w in pic.walls:
        p.add_mesh(pv.lines_from_points(w), color=WALL, line_width=4)


def _render3d_pyvista(path, pic: Picture3D) -> str:
    import pyvista as pv

    w, h = pic.size
    p = _plotter(pv, window_size=(2 * w, h), shape=(1, 2), border=False)
    centre = pic.X.mean(axis=0)
    extent = float(np.ptp(pic.X, axis=0).max() + 2 * pic.R.max())
    p.subplot(0, 0)
    _panel_3d(pv, p, pic, np.ones(len(pic.R), bool))
    eye = np.array([-1.1, 0.9, 1.6]) / np.linalg.norm([-1.1, 0.9, 1.6])
    p.camera_position = [tuple(centre + 3.0 * extent * eye), tuple(centre), (0.0, 1.0, 0.0)]
    p.reset_camera()
    p.subplot(0, 1)
    kept = pic.kept
    _panel_3d(pv, p, pic, kept)
    mid = pic.X[kept].mean(axis=0)
    p.camera_position = [tuple(mid + 3.0 * extent * pic.cut_normal), tuple(mid), tuple(pic.up)]
    p.camera.parallel_projection = True
    p.reset_camera()
    image = p.screenshot(None, return_img=True)
    p.close()
    fig, ax = _legend_figure((2 * w, h), _legend_rows_3d(pic) if pic.legend else None)
    ax.imshow(image, extent=(0, 1, 0, 1), aspect="auto", interpolation="nearest")
    fig.savefig(path, dpi=100, facecolor=BACKGROUND)
    return path


def _render3d_mpl(path, pic: Picture3D) -> str:
    """The fallback: a 3-D scatter per panel (markers scaled by radius, depth-shaded by matplotlib)."""
    w, h = pic.size
    fig, _ = _legend_figure((2 * w, h), _legend_rows_3d(pic) if pic.legend else None)
    frac = 2 * w / (2 * w + (LEGEND_WIDTH if pic.legend else 0))
    for k, mask in enumerate((np.ones(len(pic.R), bool), pic.kept)):
        ax = fig.add_axes((k * frac / 2, 0, frac / 2, 1), projection="3d", facecolor=BACKGROUND)
        ax.set_axis_off()
        X, rgb = pic.X[mask], np.clip(pic.rgb, 0, 1)
        if pic.striker is not None:
            rgb[pic.striker] = STRIKER
        ax.scatter(X[:, 0], X[:, 1], X[:, 2], s=(pic.R[mask] / pic.R.max() * 0.45 * h / np.cbrt(len(X) + 1)) ** 2,
                   c=rgb[mask], edgecolors=np.where(pic.targets[mask, None], TARGET, EDGE), depthshade=True)
        if k == 1:  # face-on: the cut normal towards the viewer
            n = pic.cut_normal
            azim = -90.0 if abs(n[2]) > 0.99 else float(np.degrees(np.arctan2(n[1], n[0])))
            ax.view_init(elev=float(np.degrees(np.arcsin(np.clip(n[2], -1, 1)))), azim=azim)
        ax.set_box_aspect(np.ptp(pic.X, axis=0) + 1e-12)
    fig.savefig(path, dpi=100, facecolor=BACKGROUND)
    return path


# --------------------------------------------------------------------------- transient frames
FRAME_DECADES = 6  # the energy colour scale spans this many decades below its top
FRAME_CMAP = "inferno"  # dark (no energy) to bright yellow (the top of the scale)


def energy_colours(energy, top: float, decades: int = FRAME_DECADES) -> np.ndarray:
    """``(n, 3)`` RGB of particle energies on a log scale: ``top`` the brightest, ``decades`` below
    it (and no energy) the darkest."""
    from matplotlib import colormaps

    e = np.asarray(energy, dtype=float)
    level = np.log10(np.maximum(e, top * 10.0 ** -decades) / top) / decades + 1.0  # 0 .. 1
    return colormaps[FRAME_CMAP](np.clip(level, 0.0, 1.0))[:, :3]


def _frame_legend(t: float, top: float, decades: int) -> list:
    """The legend of a frame: its time, then the colour of every second decade of the scale."""
    rows = [(f"t = {t:.3e} s", BACKGROUND), ("particle energy (log):", BACKGROUND)]
    for k in range(0, decades + 1, 2):
        rows.append((f"{top * 10.0 ** -k:.1e} J" + (" or less" if k == decades else ""),
                     tuple(energy_colours([top * 10.0 ** -k], top, decades)[0])))
    return rows


def render_frame(path_png, scene, u, energy, t: float, top: float | None = None, size=(800, 800),
                 backend="auto", decades: int = FRAME_DECADES) -> str:
    """Draw the state of a run at time ``t``: the particles at ``X + u`` (``u`` ``(n, d)``) coloured by
    ``energy`` ``(n,)`` (J, log scale from ``top``, default the largest, down ``decades``), the time
    and the scale in a legend. A 3-D scene is drawn as its design picture is (perspective and the cut
    through the impact axis, :func:`render_design_3d`), a 2-D one top-down; the striker is coloured
    by its energy like the rest. Returns the path."""
    energy = np.asarray(energy, dtype=float)
    if energy.shape != (scene.n,) or np.shape(u) != scene.X.shape:
        raise ValueError(f"a frame needs energy ({scene.n},) and u {scene.X.shape}; got {energy.shape}, "
                         f"{np.shape(u)}")
    top = float(energy.max()) if top is None else float(top)
    top = top if np.isfinite(top) and top > 0 else 1.0  # a scene at rest: everything at the bottom
    pic = picture_3d(scene, size=size) if scene.dim == 3 else picture(scene, size=size)
    pic.X = pic.X + np.asarray(u, dtype=float)[:, :pic.X.shape[1]]
    pic.rgb, pic.striker, pic.arrow = energy_colours(energy, top, decades), None, None
    pic.legend = _frame_legend(t, top, decades)
    path, backend = os.fspath(path_png), _backend(backend)
    if scene.dim == 3:
        return _render3d_pyvista(path, pic) if backend == "pyvista" else _render3d_mpl(path, pic)
    return _render_pyvista(path, pic) if backend == "pyvista" else _render_mpl(path, pic)


def render_frames(directory, scene, frames: dict, count: int, backend="auto") -> list[str]:
    """``count`` frames of a recorded run (``solve.observers.Snapshots.result()``) evenly spaced in
    time, the last the run's end, as ``directory/frame_<k>.png``, on one colour scale (its top: the
    largest particle energy of the frames drawn); returns the paths."""
    times = np.asarray(frames["t"])
    picks = np.unique(np.round(np.linspace(0, len(times) - 1, count + 1)[1:]).astype(int))
    top = float(np.max(np.asarray(frames["energy"])[picks]))
    os.makedirs(directory, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "pyvista cannot render off-screen": matplotlib is fine
        return [render_frame(os.path.join(os.fspath(directory), f"frame_{k:03d}.png"), scene, frames["u"][i],
                             frames["energy"][i], float(times[i]), top=top, backend=backend)
                for k, i in enumerate(picks)]
