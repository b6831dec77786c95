"""Checks of a scene's arrays at the boundary: types and shapes of every array a compiled kernel
will read, so that a list, a string, a wrong shape or an out-of-range index never reaches numba.

Each check raises :class:`~topopt_gran.errors.InputError` with a message that names the
offending item and the fix; the CLI prints it as one line and exits with status 2.
:func:`check_scene_arrays` is called from :meth:`Scene.validate`; :func:`real_array` and
:func:`index_array` by every stage that takes arrays from a user. The other boundary checks:
problem modules in :mod:`topopt_gran.model.loader` and :func:`topopt_gran.model.problem.build_problem`,
output locations in :mod:`topopt_gran.io.paths`, response targets in
:mod:`topopt_gran.responses.check`. See docs/reliability.md for the table of bad inputs.
"""
from __future__ import annotations

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.element import ElementGroup, get_element_type

# ----------------------------------------------------------------------------- arrays
def real_array(what: str, value, shape: tuple | None = None, per: str = "particle") -> np.ndarray:
    """``value`` as a float64 array (ints and lists are converted), or InputError.

    ``shape``: the expected shape (``None`` entries match anything).
    """
    try:
        a = np.asarray(value)
    except Exception:  # ragged lists and the like
        raise InputError(f"{what} is not an array of numbers ({type(value).__name__}); "
                         "give a numpy array of floats") from None
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise InputError(f"{what} has dtype {a.dtype}, not numbers; give a numpy array of floats")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if shape is not None and (a.ndim != len(shape)
                              or any(s is not None and s != m for s, m in zip(shape, a.shape))):
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        each = "one value" if len(shape) == 1 else f"one row of {shape[1]}"
        raise InputError(f"{what} has shape {a.shape}, expected {want}; give {each} per {per}")
    return a


def index_array(what: str, value, n: int, ndim: int = 1, allow: tuple = (), noun: str = "particle") -> np.ndarray:
    """``value`` as an int64 index array into ``0..n-1`` (values in ``allow`` also accepted)."""
    try:
        a = np.asarray(value)
    except Exception:
        raise InputError(f"{what} is not an array of {noun} indices; give a numpy integer array") from None
    if a.size == 0:
        return np.zeros(a.shape if a.ndim == ndim else (0,) * ndim, dtype=np.int64)
    if np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
        a = a.astype(np.int64)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise InputError(f"{what} has dtype {a.dtype}; {noun} indices must be integers")
    if a.ndim != ndim:
        raise InputError(f"{what} has shape {a.shape}; expected a {ndim}-D array of {noun} indices")
    bad = (a < 0) | (a >= n)
    for v in allow:
        bad &= a != v
    if np.any(bad):
        v = int(a[bad].ravel()[0])
        have = f"{noun}s 0..{n - 1}" if n else f"no {noun}s"
        raise InputError(f"{what} refers to {noun} {v}, but there are {have}; fix the index")
    return np.ascontiguousarray(a, dtype=np.int64)


def check_scene_arrays(scene) -> None:
    """Types and shapes of the arrays of ``scene`` (normalised in place: ints/lists -> float64).

    Called by :meth:`Scene.validate` before the physical checks, so that the
    compiled kernels only ever see float64 arrays of the right shapes.
    """
    X = real_array("particle positions X", scene.X)
    if X.ndim != 2 or X.shape[0] == 0 or not 1 <= X.shape[1] <= 3:
        raise InputError(f"particle positions X have shape {X.shape}; expected (n, d) with n >= 1 "
                         "particles and d = 1, 2 or 3 coordinates")
    bad = np.flatnonzero(~np.all(np.isfinite(X), axis=1))
    if bad.size:
        i = int(bad[0])
        raise InputError(f"particle {i}: position {X[i].tolist()} is not finite; give finite coordinates")
    scene.X = X
    n, d = X.shape
    p = scene.props
    for name in ("E", "nu", "rho", "R"):
        what = {"E": "Young's modulus E", "nu": "Poisson ratio nu", "rho": "density rho", "R": "radius R"}[name]
        setattr(p, name, real_array(f"particle property {name} ({what})", getattr(p, name), (n,)))
    scene.velocity0 = real_array("initial velocity velocity0", scene.velocity0, (n, d))
    if not np.all(np.isfinite(scene.velocity0)):
        i = int(np.flatnonzero(~np.all(np.isfinite(scene.velocity0), axis=1))[0])
        raise InputError(f"particle {i}: initial velocity {scene.velocity0[i].tolist()} is not finite")
    free = np.asarray(scene.free)
    if free.shape != (n, d):
        raise InputError(f"scene.free has shape {free.shape}, expected ({n}, {d}): one flag per particle "
                         "and coordinate (True = the dof moves)")
    if free.dtype != bool:
        if not np.all(np.isin(free, (0, 1))):
            raise InputError("scene.free must hold booleans (True = the dof moves)")
        free = free.astype(bool)
    scene.free = free
    scene.probes = index_array("scene.probes", scene.probes, n)
    for gname, g in list(scene.groups.items()):
        scene.groups[gname] = index_array(f"particle group {gname!r}", g, n)
    if scene.striker is not None:
        if not isinstance(scene.striker, (int, np.integer)) or not 0 <= scene.striker < n:
            raise InputError(f"scene.striker = {scene.striker!r} is not a particle index 0..{n - 1}")
    if scene.sites is not None:
        scene.sites = index_array("scene.sites", scene.sites, n, allow=(-1,))
    if len(np.asarray(scene.material)) != n:
        raise InputError(f"scene.material has {len(np.asarray(scene.material))} labels for {n} particles")
    for gname, g in scene.elements.items():
        if not isinstance(g, ElementGroup):
            raise InputError(f"element group {gname!r} is a {type(g).__name__}; build it with "
                             "topopt_gran.model.element.ElementGroup(kind, nodes, data)")
        et = get_element_type(g.kind)  # InputError listing the known kinds
        nodes = np.asarray(g.nodes)
        if nodes.size == 0:
            nodes = np.zeros((0, et.n_nodes), dtype=np.int64)
        nodes = index_array(f"element group {gname!r} ({g.kind}) nodes", nodes, n, ndim=2)
        if nodes.shape[1] != et.n_nodes:
            raise InputError(f"element group {gname!r} ({g.kind}) has nodes of shape {nodes.shape}; "
                             f"a {g.kind} element has {et.n_nodes} node(s): shape (n_el, {et.n_nodes})")
        if et.n_nodes == 2 and np.any(nodes[:, 0] == nodes[:, 1]):
            k = int(np.flatnonzero(nodes[:, 0] == nodes[:, 1])[0])
            raise InputError(f"element group {gname!r}: element {k} connects particle {nodes[k, 0]} to itself")
        g.nodes = nodes
        m = nodes.shape[0]
        shapes = et.data_shapes  # declared by each element type (topopt_gran/model/element.py)
        missing = [k for k in shapes if k not in g.data]
        if missing:
            raise InputError(f"element group {gname!r} ({g.kind}) lacks data {', '.join(missing)}; "
                             f"a {g.kind} group needs {', '.join(shapes)}")
        for key, value in list(g.data.items()):
            trail = tuple(d if s == "d" else s for s in shapes.get(key, (None,) * (np.ndim(value) - 1)))
            a = real_array(f"element group {gname!r} data {key!r}", value, (m,) + trail, per="element")
            if not np.all(np.isfinite(a)):
                k = int(np.flatnonzero(~np.isfinite(a.reshape(m, -1)).all(axis=1))[0])
                raise InputError(f"element group {gname!r} data {key!r} of element {k} is not finite")
            g.data[key] = a
        et.check_data(gname, g)  # the element type's own ranges (e.g. a damping coefficient >= 0)
        for tag, idx in list(g.tags.items()):
            g.tags[tag] = index_array(f"element group {gname!r} tag {tag!r}", idx, m, noun="element")
