"""Design pictures: a top-down view of the packing.

Each particle is a disc of its radius, grey from white (PTFE, design value 0)
to black (steel, value 1); intruders are the small discs; target particles
carry an orange ring; the striker has a red ring and a red arrow along its
initial velocity (+x by default); walls are thick blue lines. The camera is a
top-down parallel projection fitted to the scene (:class:`View`), so world
coordinates map to pixels exactly (:meth:`View.to_pixel`).

:func:`render_design` draws with pyvista off-screen (no display needed: the
VTK wheel falls back to EGL or OSMesa without an X server);
:func:`render_design_mpl` draws the same picture with matplotlib and is used
when pyvista cannot render. pyvista is imported only inside the pyvista
renderer.
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass

import numpy as np

from ..materials import get_material
from .vtk import target_mask

BACKGROUND = (0.86, 0.89, 0.93)
EDGE = (0.45, 0.45, 0.45)
TARGET = (1.0, 0.55, 0.0)
STRIKER = (0.85, 0.1, 0.1)
WALL = (0.12, 0.23, 0.45)
N_SEG = 72  # polygon vertices per disc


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
    value: np.ndarray  # (n,) grey value in [0, 1]
    targets: np.ndarray  # (n,) bool
    striker: int | None
    arrow: tuple[np.ndarray, np.ndarray] | None  # start, vector
    walls: list[tuple[np.ndarray, np.ndarray]]  # segment end points
    view: View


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


def picture(scene, design_values=None, targets=(), size=(800, 800), margin=0.06) -> Picture:
    """Lay out the picture and fit the view to it."""
    X, R = scene.X[:, :2], np.asarray(scene.props.R, dtype=float)
    value = (material_value(scene) if design_values is None
             else np.clip(np.asarray(design_values, dtype=float), 0.0, 1.0))
    if value.shape != (scene.n,):
        raise ValueError(f"design_values has shape {value.shape}; expected ({scene.n},)")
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
    return Picture(X, R, value, target_mask(scene, targets), scene.striker, arrow, walls, view)


def render_design(path_png, scene, design_values=None, targets=(), size=(800, 800),
                  backend="auto") -> str:
    """Draw a design to ``path_png``; return the path.

    ``design_values``: ``(n,)`` grey value per particle in [0, 1] (default
    :func:`material_value`); ``targets``: group names (or index arrays) to
    outline; ``size = (width, height)`` in pixels. ``backend``: ``"pyvista"``,
    ``"mpl"`` or ``"auto"`` (pyvista if it can render off-screen here, which is
    probed once in a subprocess, else matplotlib).
    """
    pic = picture(scene, design_values, targets, size)
    if backend == "auto":
        backend = "pyvista" if pyvista_can_render() else "mpl"
        if backend == "mpl":
            warnings.warn("pyvista cannot render off-screen here; drawing with matplotlib")
    if backend == "pyvista":
        return _render_pyvista(os.fspath(path_png), pic)
    if backend == "mpl":
        return _render_mpl(os.fspath(path_png), pic)
    raise ValueError(f"backend={backend!r}: use 'auto', 'pyvista' or 'mpl'")


def render_design_mpl(path_png, scene, design_values=None, targets=(), size=(800, 800)) -> str:
    """The same picture as :func:`render_design`, drawn with matplotlib."""
    return render_design(path_png, scene, design_values, targets, size, backend="mpl")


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


def _render_pyvista(path, pic: Picture) -> str:
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkLogger

    view, (w, h) = pic.view, pic.view.size
    lw = max(1.0, h / 500)
    eps = 1e-3 * view.scale
    cutoff = vtkLogger.GetCurrentVerbosityCutoff()
    if not os.environ.get("DISPLAY"):  # silence VTK's "bad X server connection" before EGL takes over
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    try:
        p = pv.Plotter(off_screen=True, window_size=(w, h))
        p.ren_win.Render()
    finally:
        vtkLogger.SetStderrVerbosity(cutoff)
    p.set_background(BACKGROUND)
    P, faces = _circles(pic.X, pic.R, 0.0, True)
    discs = pv.PolyData(P, faces=faces)
    discs.cell_data["value"] = pic.value
    p.add_mesh(discs, scalars="value", cmap="gray_r", clim=(0, 1), show_scalar_bar=False, lighting=False)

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
    p.screenshot(path)
    p.close()
    return path


def _render_mpl(path, pic: Picture) -> str:
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, FancyArrow

    view, (w, h), dpi = pic.view, pic.view.size, 100
    lw = max(1.0, h / 500) * 72 / dpi  # pixels -> points
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, facecolor=BACKGROUND)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    (cx, cy), hw = view.centre, view.half_width
    ax.set_xlim(cx - hw, cx + hw)
    ax.set_ylim(cy - view.scale, cy + view.scale)
    gray = colormaps["gray_r"]
    ax.add_collection(PatchCollection([Circle(x, r) for x, r in zip(pic.X, pic.R)],
                                      facecolors=gray(pic.value), edgecolors=EDGE, linewidths=lw))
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
