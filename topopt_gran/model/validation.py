"""Checks at the boundary: user input is refused before any simulation starts.

Each check raises :class:`~topopt_gran.errors.InputError` (or
:class:`~topopt_gran.errors.OutputError`) with a message that names the
offending item and the fix; the CLI prints it as one line and exits with
status 2. The checks are called from the entry points:

- :func:`check_scene_arrays` from :meth:`Scene.validate` (types and shapes of
  every array a compiled kernel will read, so that a list, a string, a wrong
  shape or an out-of-range index never reaches numba);
- :func:`load_module_file` and :func:`call_build` from
  :func:`topopt_gran.model.problem.build_problem` (a user's problem module that does
  not import, whose ``build`` raises, or returns something else than a
  ``Problem``);
- :func:`check_output_file` / :func:`check_output_dir` from the CLI commands
  before the run (``--json``, ``--vtk``, ``--out``);
- :func:`check_response` from :class:`topopt_gran.reduced.functional.ReducedProblem`
  (targets of an objective).

See docs/reliability.md for the full table of bad inputs and their messages.
"""
from __future__ import annotations

import errno
import importlib.util
import os
import tempfile
import traceback

import numpy as np

from topopt_gran.errors import InputError, OutputError, TopoptGranError

DEBUG_ENV = "TOPOPT_GRAN_DEBUG"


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
    from topopt_gran.model.element import ElementGroup, get_element_type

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


# ----------------------------------------------------------------------------- problem modules
def _where(exc: BaseException, path: str | None = None) -> str:
    """``file:line`` of the innermost frame (in ``path`` if given) of ``exc``'s traceback."""
    frames = traceback.extract_tb(exc.__traceback__)
    if path is not None:
        own = [f for f in frames if os.path.abspath(f.filename) == os.path.abspath(path)]
        frames = own or frames
    if not frames:
        return ""
    f = frames[-1]
    return f" (at {f.filename}:{f.lineno})"


def load_module_file(path: str, module_name: str, what: str = "problem module",
                     defines: str = "defines build(**params)"):
    """Import a problem module (or ``what``: an element module ...) from a file; a missing file or a
    failing import is an InputError."""
    if os.path.isdir(path):
        raise InputError(f"{what} {path!r} is a directory; give the path to a .py file that {defines}")
    if not os.path.isfile(path):
        hint = ", or a registered name (see `topopt-gran list`)" if what == "problem module" else ""
        raise InputError(f"{what} file {path!r} does not exist; give the path to a .py file that {defines}{hint}")
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise InputError(f"{what} {path!r} is not a Python file; give a .py file")
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except TopoptGranError:
        raise
    except SystemExit as exc:
        raise InputError(f"{what} {path!r} called sys.exit({exc.code!r}) while being imported"
                         f"{_where(exc, path)}; a {what} must not exit: raise an exception instead") from None
    except SyntaxError as exc:
        raise InputError(f"{what} {path!r} has a syntax error at line {exc.lineno}: {exc.msg}; "
                         "fix the module") from exc
    except Exception as exc:
        raise InputError(f"{what} {path!r} failed to import: {type(exc).__name__}: {exc}"
                         f"{_where(exc, path)}; fix the module (set {DEBUG_ENV}=1 for the traceback)") from exc
    return mod


def call_build(mod, label: str, kwargs: dict):
    """``mod.build(**kwargs)``, checked: an exception or a non-Problem result is an InputError."""
    from topopt_gran.model.problem import Problem
    from topopt_gran.model.scene import Scene

    try:
        prob = mod.build(**kwargs)
    except TopoptGranError:
        raise
    except SystemExit as exc:
        raise InputError(f"problem {label!r}: build() called sys.exit({exc.code!r})"
                         f"{_where(exc, getattr(mod, '__file__', None))}; a problem module must not exit: "
                         "raise an exception instead") from None
    except Exception as exc:
        args = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
        path = getattr(mod, "__file__", None)
        raise InputError(f"problem {label!r}: build({args}) raised {type(exc).__name__}: {exc}"
                         f"{_where(exc, path)}; check the --set values or fix the problem module "
                         f"(set {DEBUG_ENV}=1 for the traceback)") from exc
    if not isinstance(prob, Problem):
        raise InputError(f"problem {label!r}: build() returned {type(prob).__name__}, not a "
                         "topopt_gran.model.problem.Problem; end build() with return Problem(name, scene, t_end, ...)")
    if not isinstance(prob.scene, Scene):
        raise InputError(f"problem {label!r}: Problem.scene is a {type(prob.scene).__name__}, not a "
                         "topopt_gran.model.scene.Scene; build it with topopt_gran.model.lattice or Scene(...)")
    try:
        t_end = float(prob.t_end)
    except (TypeError, ValueError):
        t_end = float("nan")
    if not (np.isfinite(t_end) and t_end > 0):
        raise InputError(f"problem {label!r}: t_end={prob.t_end!r} must be a positive time in seconds; "
                         "fix it (--set t_end=... if the problem has that parameter)")
    return prob


# ----------------------------------------------------------------------------- output locations
def _reason(path: str, exc: OSError) -> str:
    """Why ``path`` cannot be written, in words (a file in the way, read-only, full ...)."""
    head = os.path.abspath(path)
    while head and not os.path.exists(head):
        parent = os.path.dirname(head)
        if parent == head:
            break
        head = parent
    if head and os.path.exists(head) and not os.path.isdir(head) and head != os.path.abspath(path):
        return f"{head} is a file, not a directory"
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    return exc.strerror or str(exc)


def check_output_dir(path, option: str = "--out") -> str:
    """Create ``path`` if needed and prove it writable (a probe file), before any run.

    InputError names the directory, why (e.g. a file in the way) and the option to change.
    """
    path = os.fspath(path)
    try:
        if os.path.exists(path) and not os.path.isdir(path):
            raise NotADirectoryError(errno.ENOTDIR, "is a file, not a directory")
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write_test_")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        why = "it is a file, not a directory" if os.path.isfile(path) else _reason(path, exc)
        raise InputError(f"output directory {path!r} cannot be written ({why}); "
                         f"choose a writable directory with {option}") from None
    return path


def check_output_file(path, option: str = "--json") -> str:
    """Prove that the file ``path`` can be written (its directory is created if needed)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise InputError(f"output file {path!r} is a directory; give a file name with {option}")
    parent = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(parent, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".write_test_")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"output file {path!r} cannot be written ({_reason(path, exc)}); "
                         f"choose a writable location with {option}") from None
    return path


def output_error(path, exc: OSError, what: str, keep: str = "") -> OutputError:
    """An :class:`OutputError` for a failed write of ``what`` to ``path`` (e.g. a full disk)."""
    why = _reason(os.fspath(path), exc)
    return OutputError(f"cannot write {what} {os.fspath(path)!r} ({why}){keep}")


# ----------------------------------------------------------------------------- responses
def _quantities(resp):
    """The target quantities (objects with ``idx``) inside a response, depth first."""
    seen = []
    stack = [resp]
    while stack:
        o = stack.pop()
        if o is None:
            continue
        if hasattr(o, "idx"):
            seen.append(o)
        for attr in ("targets", "quantity", "quantities"):
            sub = getattr(o, attr, None)
            if isinstance(sub, (list, tuple)):
                stack.extend(sub)
            elif sub is not None:
                stack.append(sub)
    return seen


def check_response(resp, scene, label: str = "objective") -> None:
    """Particle targets of ``resp`` exist in ``scene`` (element targets are checked when bound)."""
    for q in _quantities(resp):
        if getattr(q, "group_name", None) is not None:  # element indices of a reaction target
            continue
        idx = np.asarray(q.idx)
        if idx.size == 0:
            raise InputError(f"{label}: an energy target has no particles; give the target group at "
                             "least one particle")
        index_array(f"{label}: target of {type(q).__name__}", idx, scene.n)
