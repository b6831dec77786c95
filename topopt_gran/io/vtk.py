"""ParaView-ready VTK files of a scene: one design, or a time series.

A scene becomes an unstructured grid (``.vtu``, written with meshio) whose
points are the particle centres, padded to 3-D with ``z = 0``:

- one **vertex** cell per particle, in particle order;
- one **line** cell per two-node element (the bead-bead contacts), in the
  order of :func:`contact_cells` (``scene.elements`` order, then element
  order). Wall contacts are one-node elements; they appear as the
  ``is_wall_contact`` point flag.

Point data (per particle): ``radius`` (m), ``mass`` (kg), ``material``
(integer code; the legend is field data ``material_code_<name>``, see
:data:`MATERIAL_CODES`), ``design`` (interpolated design value, default 1),
flags (``uint8``) ``is_target``, ``is_probe``, ``is_striker``,
``is_wall_contact``, ``is_intruder`` and ``group_<name>`` for every particle
group. Cell data: ``A`` (Hertz prefactor, N/m^1.5), every other parameter of
the two-node element types in the scene under its own name (e.g. ``k`` of a
linear spring, ``c`` of a dashpot; NaN on the lines of a type that does not
have it, since no value is not 0), ``element_type`` (integer code, legend as
field data ``element_type_code_<name>``) and ``peak_force`` (N); all zero on
the vertex cells.

A time series is one ``.vtu`` per written step (points displaced to
``X + u``; point data ``displacement``, ``velocity``, ``energy``; cell data
``contact_force``) plus a ``.pvd`` index that ParaView and
``pyvista.PVDReader`` open as one dataset. meshio writes no ``.pvd`` (and its
XDMF writer puts the ``.h5`` in the working directory), so the index is
written here. See ``docs/paraview.md``.
"""
from __future__ import annotations

import contextlib
import os
from xml.sax.saxutils import quoteattr

import meshio
import numpy as np

from topopt_gran.io.paths import output_error
from topopt_gran.model.element import get_element_type
from topopt_gran.model.element import element_types
from topopt_gran.model.materials import MATERIALS

#: Integer code of each material in the ``material`` point array.
MATERIAL_CODES: dict[str, int] = {name: k for k, name in enumerate(MATERIALS)}


def pad3(a: np.ndarray) -> np.ndarray:
    """``(..., d)`` vectors as ``(..., 3)``, zero-padded (VTK points are 3-D)."""
    a = np.asarray(a, dtype=float)
    pad = [(0, 0)] * (a.ndim - 1) + [(0, 3 - a.shape[-1])]
    return np.pad(a, pad)


def contact_cells(scene) -> tuple[np.ndarray, list[str]]:
    """The two-node elements written as line cells: ``(m, 2)`` node pairs and
    the element-group name of each line."""
    pairs, names = [np.zeros((0, 2), dtype=np.int64)], []
    for name, g in scene.elements.items():
        if g.nodes.shape[1] == 2:
            pairs.append(g.nodes)
            names += [name] * len(g)
    return np.concatenate(pairs), names


def contact_parameters(scene, props=None) -> dict[str, np.ndarray]:
    """Every parameter of the line cells' element types, by name: ``(m,)`` each, NaN on the lines
    of a type without it (``A`` always present: the Hertz prefactor)."""
    props = scene.props if props is None else props
    groups = [g for g in scene.elements.values() if g.nodes.shape[1] == 2]
    names = ["A"] + sorted({p for g in groups for p in get_element_type(g.kind).param_names} - {"A"})
    out = {p: [] for p in names}
    for g in groups:
        et = get_element_type(g.kind)
        values = et.parameters(g, props) if len(g) else np.zeros((0, len(et.param_names)))
        for p in names:
            out[p].append(values[:, et.param_names.index(p)] if p in et.param_names else np.full(len(g), np.nan))
    return {p: np.concatenate(v) if v else np.zeros(0) for p, v in out.items()}


def contact_prefactors(scene, props=None) -> np.ndarray:
    """Hertz prefactor ``A`` of each line cell (``(m,)``; NaN where the element type has none)."""
    return contact_parameters(scene, props)["A"]


def element_type_codes() -> dict[str, int]:
    """Integer code of each known element type in the ``element_type`` cell array."""
    return {name: k for k, name in enumerate(sorted(element_types()))}


def contact_types(scene) -> np.ndarray:
    """``element_type`` code of each line cell."""
    codes = element_type_codes()
    parts = [np.full(len(g), codes[g.kind]) for g in scene.elements.values() if g.nodes.shape[1] == 2]
    return np.concatenate(parts).astype(float) if parts else np.zeros(0)


def particle_design(scene, design=None) -> np.ndarray:
    """Design value of every particle ``(n,)``: ``design`` given per particle,
    or per design site (``scene.sites``; particles off the sites get 1)."""
    if design is None:
        return np.ones(scene.n)
    design = np.asarray(design, dtype=float)
    if design.shape == (scene.n,):
        return design
    sites = scene.sites
    if sites is not None and design.shape == (len(sites),):
        out = np.ones(scene.n)
        on = sites >= 0
        out[sites[on]] = design[on]
        return out
    raise ValueError(f"design has shape {design.shape}; expected ({scene.n},) per particle"
                     + (f" or ({len(sites)},) per site" if sites is not None else ""))


def target_mask(scene, targets=()) -> np.ndarray:
    """``(n,)`` bool: particle is in one of the groups ``targets`` (names) or
    among the particle indices given instead of a name."""
    mask = np.zeros(scene.n, dtype=bool)
    for t in targets:
        mask[scene.group(t) if isinstance(t, str) else np.asarray(t, dtype=np.int64)] = True
    return mask


def point_data(scene, design=None, targets=()) -> dict[str, np.ndarray]:
    """The static per-particle arrays (see the module docstring)."""
    flag = lambda m: np.asarray(m, dtype=np.uint8)  # noqa: E731
    is_striker = np.zeros(scene.n, dtype=bool)
    if scene.striker is not None:
        is_striker[scene.striker] = True
    is_probe = np.zeros(scene.n, dtype=bool)
    is_probe[scene.probes] = True
    is_wall = np.zeros(scene.n, dtype=bool)
    for g in scene.elements.values():
        if g.kind == "hertz_wall":
            is_wall[g.nodes[:, 0]] = True
    data = {
        "radius": np.asarray(scene.props.R, dtype=float),
        "mass": np.asarray(scene.props.mass, dtype=float),
        "material": np.array([MATERIAL_CODES.get(m, -1) for m in scene.material], dtype=np.int32),
        "design": particle_design(scene, design),
        "is_target": flag(target_mask(scene, targets)),
        "is_probe": flag(is_probe),
        "is_striker": flag(is_striker),
        "is_wall_contact": flag(is_wall),
        "is_intruder": flag(np.asarray(scene.kind) == "intruder"),
    }
    for name, idx in scene.groups.items():
        m = np.zeros(scene.n, dtype=bool)
        m[idx] = True
        data[f"group_{name}"] = flag(m)
    return data


def _mesh(scene, points, pdata, cdata) -> meshio.Mesh:
    """Vertex cells for the particles, line cells for the contacts."""
    lines, _ = contact_cells(scene)
    cells = [("vertex", np.arange(scene.n, dtype=np.int64)[:, None])]
    if len(lines):
        cells.append(("line", lines))
    cell_data = {}
    for name, v in cdata.items():
        v = np.asarray(v, dtype=float)
        if v.shape != (len(lines),):
            raise ValueError(f"{name} has shape {v.shape}; expected ({len(lines)},), one per contact line")
        cell_data[name] = [np.zeros(scene.n), v][:len(cells)]
    return meshio.Mesh(pad3(points), cells, point_data=pdata, cell_data=cell_data)


@contextlib.contextmanager
def _writing(path):
    """A failed write (a full disk, a read-only place) as an OutputError naming the file."""
    try:
        yield
    except OSError as exc:
        raise output_error(path, exc, "the VTK file", "; make room or write elsewhere (--vtk DIR)") from exc


def _write_vtu(path, mesh) -> None:
    """meshio's ``.vtu`` writer drops field data, so the material legend is
    inserted as an ASCII ``<FieldData>`` block (which meshio and VTK read)."""
    with _writing(path):
        _write_vtu_file(path, mesh)


def _write_vtu_file(path, mesh) -> None:
    meshio.write(path, mesh, file_format="vtu")
    codes = {f"material_code_{m}": c for m, c in MATERIAL_CODES.items()}
    codes.update({f"element_type_code_{m}": c for m, c in element_type_codes().items()})
    arrays = "".join(f'<DataArray type="Int32" Name="{name}" NumberOfTuples="1" '
                     f'format="ascii">{c}</DataArray>\n' for name, c in codes.items())
    with open(path) as fh:
        text = fh.read()
    text = text.replace("<UnstructuredGrid>\n", f"<UnstructuredGrid>\n<FieldData>\n{arrays}</FieldData>\n", 1)
    with open(path, "w") as fh:
        fh.write(text)


def write_design(path, scene, design=None, contact_A=None, peak_force=None,
                 extra_point_data=None, targets=()) -> str:
    """Write one design as a ``.vtu`` file; return its path.

    ``design``: ``(n,)`` per particle or ``(n_sites,)`` per design site
    (default 1). ``contact_A``, ``peak_force``: ``(m,)`` per line cell
    (:func:`contact_cells` order); ``contact_A`` defaults to the prefactors of
    ``scene.props`` and ``peak_force`` to zero. ``extra_point_data``: more
    ``(n,)`` or ``(n, k)`` arrays. ``targets``: group names (or index arrays)
    flagged ``is_target``.
    """
    pdata = point_data(scene, design, targets)
    for name, v in (extra_point_data or {}).items():
        pdata[name] = np.asarray(v)
    m = len(contact_cells(scene)[0])
    cdata = contact_parameters(scene)
    if contact_A is not None:
        cdata["A"] = contact_A
    cdata["element_type"] = contact_types(scene)
    cdata["peak_force"] = np.zeros(m) if peak_force is None else peak_force
    path = os.fspath(path)
    _write_vtu(path, _mesh(scene, scene.X, pdata, cdata))
    return path


def write_pvd(path, files, times) -> str:
    """A ParaView ``.pvd`` collection indexing ``files`` (paths relative to the
    ``.pvd``) at ``times``."""
    rows = "\n".join(f'    <DataSet timestep="{float(t)!r}" group="" part="0" file={quoteattr(f)}/>'
                     for t, f in zip(times, files))
    with _writing(path), open(path, "w") as fh:
        fh.write('<?xml version="1.0"?>\n'
                 '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
                 f"  <Collection>\n{rows}\n  </Collection>\n</VTKFile>\n")
    return os.fspath(path)


def split_forces(scene, contact_force, n_frames):
    """Contact forces as ``(F, m)`` per line cell and ``(F, n)`` wall force per
    particle (``None`` if not given).

    ``contact_force``: ``(F, m)`` per line cell, or one ``(F, n_el)`` entry per
    non-empty element group in ``scene.elements`` order (``System.contact_forces``
    stacked over frames); then the wall contacts' forces are summed per
    particle into the second result.
    """
    m = len(contact_cells(scene)[0])
    try:
        a = np.asarray(contact_force, dtype=float)
        if a.shape == (n_frames, m):
            return a, None
    except ValueError:
        pass
    groups = [g for g in scene.elements.values() if len(g)]
    if len(contact_force) != len(groups):
        raise ValueError(f"contact_force: expected ({n_frames}, {m}) per line cell or one "
                         f"(F, n_el) array per element group ({len(groups)} groups)")
    lines, wall = [np.zeros((n_frames, 0))], np.zeros((n_frames, scene.n))
    for g, f in zip(groups, contact_force):
        f = np.asarray(f, dtype=float).reshape(n_frames, len(g))
        if g.nodes.shape[1] == 2:
            lines.append(f)
        elif g.kind == "hertz_wall":
            for k in range(n_frames):
                wall[k] += np.bincount(g.nodes[:, 0], weights=f[k], minlength=scene.n)
    has_walls = any(g.kind == "hertz_wall" for g in groups)
    return np.concatenate(lines, axis=1), (wall if has_walls else None)


def write_series(directory, scene, times, U, V=None, energy=None, contact_force=None,
                 every=1, name="series", design=None, targets=()) -> str:
    """Write every ``every``-th frame as ``directory/name_NNNNN.vtu`` plus the
    index ``directory/name.pvd``; return the ``.pvd`` path.

    Shapes (``F`` frames): ``times (F,)``, ``U`` and ``V`` ``(F, n, d)``,
    ``energy`` (particle total energy) ``(F, n)``, ``contact_force`` ``(F, m)``
    per line cell or per element group (see :func:`split_forces`; then the
    point data ``wall_force`` is written too). Points are displaced to
    ``X + U``; the static arrays of :func:`point_data` are written in every
    frame too.
    """
    times, U = np.asarray(times, dtype=float), np.asarray(U, dtype=float)
    if U.shape != (len(times), scene.n, scene.dim):
        raise ValueError(f"U has shape {U.shape}; expected ({len(times)}, {scene.n}, {scene.dim})")
    with _writing(directory):
        os.makedirs(directory, exist_ok=True)
    static = point_data(scene, design, targets)
    lines, wall = (None, None) if contact_force is None else split_forces(scene, contact_force, len(times))
    frames = range(0, len(times), every)
    files = []
    for k, f in enumerate(frames):
        pdata = dict(static, displacement=pad3(U[f]))
        if V is not None:
            pdata["velocity"] = pad3(V[f])
        if energy is not None:
            pdata["energy"] = np.asarray(energy[f], dtype=float)
        if wall is not None:
            pdata["wall_force"] = wall[f]
        cdata = {} if lines is None else {"contact_force": lines[f]}
        fname = f"{name}_{k:05d}.vtu"
        _write_vtu(os.path.join(directory, fname), _mesh(scene, scene.X + U[f], pdata, cdata))
        files.append(fname)
    return write_pvd(os.path.join(directory, f"{name}.pvd"), files, times[list(frames)])
