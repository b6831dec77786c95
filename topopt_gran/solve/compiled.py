"""A system's element kernels fused, and the compiled time loops generated around them, cached on disk.

The assembly knows no physics, and numba cannot loop over a list of
different functions; so the system-level functions are generated from the
groups' :class:`~topopt_gran.model.element.CompiledKernels`, one call per group:

    force(U, datas, out) -> pe            # out += S(U), all groups
    adjoint(U, datas, lam, out, gs)       # out += K(U) lam, gs[i] -= lam . dS/dp_i
    energies(U, edatas, offsets, out)     # element energies of the subsets a recording reads

(for threads, :func:`partition_system` splits the groups by slabs of particles:
``force_rest(U, datas, out)`` and a parallel ``force_parts(U, datas, out, energies, ...)``;
for a large serial run, :func:`chunk_system` cuts each group into chunks in its own order:
``force_chunks(U, datas, offsets, out, ...)``)
and the time loops (``integrators/explicit.py``, ``integrators/explicit_adjoint.py``,
``integrators/explicit_threads.py``) are *templates*: plain module-level functions that call ``force`` / ``adjoint``
as globals. :func:`loop_factory` copies a template's source next to the fused
functions of one set of element kernels into a generated module, compiled per
kernel set. One source, so the arithmetic is the template's whichever way it is
loaded:

- **on disk** (the default): the module is a real file, ``loops_<key>.py`` in
  :func:`cache_dir`, that imports every kernel by its module path and defines
  everything at module level with ``njit(cache=True)``; numba's on-disk cache
  then applies, so a new process loads the machine code instead of compiling it
  (seconds: issue 18). ``<key>`` hashes the generated source, numba's and
  Python's versions and the source files of every module the generated code
  reaches (the kernels', their helpers', the templates'): a changed kernel or
  template gives a new module, never a stale one;
- **in memory** (kernels that cannot be imported by name -- defined in a
  function or in ``__main__`` --, or ``TOPOPT_GRAN_CACHE_DIR=off``, or an
  unwritable cache directory): the same source is executed in a namespace that
  holds the kernel objects and compiled without cache, once per process.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.util
import inspect
import logging
import os
import sys
import tempfile
import textwrap
import types
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from numba import njit
from numba.core.errors import NumbaError

from topopt_gran.errors import TopoptGranError
from topopt_gran.model.element import ElementGroup

log = logging.getLogger(__name__)

#: Environment variable naming the directory of the generated loop modules (``off``: keep them in memory).
CACHE_ENV = "TOPOPT_GRAN_CACHE_DIR"


class ElementKernelError(TopoptGranError, TypeError):
    """An element type's compiled kernels do not fit the contract of the compiled loops."""


def cache_dir() -> Path | None:
    """Where generated loop modules (and numba's cache of them) are written: ``$TOPOPT_GRAN_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/topopt_gran/loops``, else ``~/.cache/topopt_gran/loops``; None if the
    variable is ``off`` (generated in memory, compiled in every process). Asked once per compiled
    block, so the path is made once per set of variables (``_cache_path``)."""
    env = os.environ
    return _cache_path(env.get(CACHE_ENV, ""), env.get("XDG_CACHE_HOME", ""), env.get("HOME", ""))


@functools.lru_cache(maxsize=16)
def _cache_path(chosen: str, xdg: str, home: str) -> Path | None:
    """``cache_dir`` for these values of its variables (``home``: what ``Path.home`` reads)."""
    if chosen.lower() == "off":
        return None
    if chosen:
        return Path(chosen).expanduser()
    return Path(xdg or Path.home() / ".cache") / "topopt_gran" / "loops"


@dataclass(frozen=True)
class KernelSet:
    """The element kernels of a system's groups, in group order (``adjoint``: None if a group has none)."""

    force: tuple
    adjoint: tuple | None

    def names(self) -> list[str]:
        kernels = self.force + (self.adjoint or ())
        return sorted({f"{_py(k).__module__}.{getattr(_py(k), '__qualname__', k)}" for k in kernels})


@dataclass(frozen=True)
class RecordingKernels:
    """A system's force kernels and the energy kernels of the element subsets that the responses
    recorded in the loop read (``topopt_gran.solve.recording``): the fused ``force`` and
    ``energies(U, edatas, offsets, out)``, subset ``i`` writing ``out[offsets[i]:offsets[i + 1]]``."""

    force: tuple
    energy: tuple

    def names(self) -> list[str]:
        return sorted({f"{_py(k).__module__}.{getattr(_py(k), '__qualname__', k)}" for k in self.force + self.energy})


@dataclass(frozen=True)
class PartitionedKernels:
    """The kernels of a system split for threads (:func:`partition_system`): ``rest`` per group (the
    elements between parts), ``parts[t]`` per group (part ``t``'s elements)."""

    rest: tuple
    parts: tuple
    arity: tuple  # arity[t][i]: the length of part t's data tuple of group i

    def names(self) -> list[str]:
        kernels = self.rest + tuple(k for part in self.parts for k in part)
        return sorted({f"{_py(k).__module__}.{getattr(_py(k), '__qualname__', k)}" for k in kernels})


@dataclass(frozen=True)
class ChunkedKernels:
    """A system's force kernels for its groups cut into chunks (:func:`chunk_system`):
    ``sliced[i][k]`` says whether data array ``k`` of group ``i`` holds the chunks end to end (each
    chunk's slice is passed) or is one array every chunk shares (passed whole, e.g. ``X``)."""

    force: tuple
    sliced: tuple
    energy: tuple = ()  # a recording's element-subset energy kernels (``RecordingKernels``'), if any

    def names(self) -> list[str]:
        return sorted({f"{_py(k).__module__}.{getattr(_py(k), '__qualname__', k)}" for k in self.force + self.energy})


@dataclass(frozen=True)
class PartitionedChunkedKernels:
    """The kernels of a system split for threads (:class:`PartitionedKernels`' ``rest``), each
    thread's part cut into chunks (:func:`chunk_parts`): ``parts[t][i]`` the kernel of part ``t``'s
    group ``i``, ``sliced[t][i]`` its data's layout (:class:`ChunkedKernels`)."""

    rest: tuple
    parts: tuple
    sliced: tuple

    def names(self) -> list[str]:
        kernels = self.rest + tuple(k for part in self.parts for k in part)
        return sorted({f"{_py(k).__module__}.{getattr(_py(k), '__qualname__', k)}" for k in kernels})


# --- the generated source ----------------------------------------------------------------
def _py(obj):
    """The Python function behind a numba dispatcher (the object itself otherwise)."""
    return getattr(obj, "py_func", obj)


def _fused_source(name: str, args: str, call: str, kernel: str, n: int, returns: bool, jit: str = "_jit") -> str:
    """``name(args)`` calling ``<kernel>_i(<call with {i}>)`` for every group (decorated ``@<jit>``)."""
    lines = [f"@{jit}", f"def {name}({args}):", "    total = 0.0"]
    for i in range(n):
        expr = f"{kernel}_{i}({call.format(i=i)})"
        lines.append(f"    total += {expr}" if returns else f"    {expr}")
    lines.append("    return total")
    return "\n".join(lines)


def _template_source(template) -> str:
    """The template's source, decorated ``@_jit`` if it has a parallel loop, else ``@_serial``."""
    source = textwrap.dedent(inspect.getsource(template))
    if not source.startswith("def "):
        raise TypeError(f"loop template {template.__qualname__} must be an undecorated module-level function")
    return ("@_jit\n" if "prange" in _code_names(template.__code__) else "@_serial\n") + source


def _code_names(code) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def _kernel_names(kernels) -> dict[str, object]:
    if isinstance(kernels, (PartitionedKernels, PartitionedChunkedKernels)):
        names = {f"rest_kernel_{i}": k for i, k in enumerate(kernels.rest)}
        names.update({f"part_kernel_{t}_{i}": k for t, part in enumerate(kernels.parts) for i, k in enumerate(part)})
        return names
    names = {f"force_kernel_{i}": k for i, k in enumerate(kernels.force)}
    if isinstance(kernels, (RecordingKernels, ChunkedKernels)):
        names.update({f"energy_kernel_{i}": k for i, k in enumerate(kernels.energy)})
    else:
        names.update({f"adjoint_kernel_{i}": k for i, k in enumerate(kernels.adjoint or ())})
    return names


def _template_globals(templates: tuple) -> dict[str, object]:
    """The globals the templates read (helpers, numpy), but for the fused functions and each other."""
    defined = {t.__name__ for t in templates} | {"force", "force_without_energy", "adjoint", "energies", "force_rest",
                                                 "force_parts", "force_chunks", "force_parts_chunked"}
    found = {}
    for t in templates:
        for name in sorted(_code_names(t.__code__) - defined):
            if name in t.__globals__:
                found[name] = t.__globals__[name]
    return found


def _parts_source(kernels: "PartitionedKernels", then=None) -> str:
    """``force_parts(U, datas, out, energies, *extra)``: every part's force pass, part ``t`` on
    thread ``t`` (``prange``) with its data ``datas[t][i]``; ``energies[t]``: part ``t``'s potential
    energy. The data arrays are unpacked by literal indices before the loop: a parallel loop takes
    arrays and scalars, not tuples of them. ``then``: a template ``part_end(t, U, out, *extra)``
    that each thread runs right after its part (its own dofs, while they are in its cache); the
    loop that passes it (the bare one) reads no energy, so its parts sum none (``energies`` is left
    unwritten), as ``force_without_energy``. Each part's work is a serial function of its own
    (``_part_functions``)."""
    extra = list(inspect.signature(then).parameters)[3:] if then is not None else []
    bodies = []
    for t, part in enumerate(kernels.arity):
        calls = [f"part_kernel_{t}_{i}(U, {', '.join(f'd_{t}_{i}_{k}' for k in range(n))}, out)"
                 for i, n in enumerate(part)]
        if then is None:
            bodies.append(["total = 0.0", *(f"total += {c}" for c in calls), "return total"])
        else:
            bodies.append([*calls, f"{then.__name__}({', '.join([str(t), 'U', 'out', *extra])})", "return 0.0"])
    params = [[f"d_{t}_{i}_{k}" for i, n in enumerate(part) for k in range(n)] for t, part in enumerate(kernels.arity)]
    unpack = [f"    d_{t}_{i}_{k} = datas[{t}][{i}][{k}]" for t, part in enumerate(kernels.arity)
              for i, n in enumerate(part) for k in range(n)]
    store = "energies[t] = " if then is None else ""
    return _part_functions("part", params, bodies, extra, store,
                           f"force_parts({', '.join(['U', 'datas', 'out', 'energies', *extra])})", unpack)


def _part_functions(name: str, params: list, bodies: list, extra: list, store: str, signature: str,
                    unpack: list) -> str:
    """Serial functions ``<name>_t(U, *params[t], out, *extra)`` with the lines ``bodies[t]``, and
    the parallel ``signature`` that unpacks its arrays (``unpack``) and calls part ``t``'s on
    thread ``t`` (``prange``), its result stored by ``store``. The parts' work is kept out of the
    parallel loop's body: numba compiles that body into a function of its own, where the same
    force pass and dof ranges ran 6-12 % slower than in a serial function (one thread, the same
    bits; docs/solvers.md, "The parts' work in functions of their own")."""
    out = []
    for t, (mine, body) in enumerate(zip(params, bodies)):
        out.append("\n".join(["@_serial", f"def {name}_{t}({', '.join(['U', *mine, 'out', *extra])}):",
                              *(f"    {line}" for line in body)]))
    lines = ["@_jit", f"def {signature}:", *unpack, f"    for t in prange({len(params)}):"]
    for t, mine in enumerate(params):
        lines += [f"        {'if' if t == 0 else 'elif'} t == {t}:",
                  f"            {store}{name}_{t}({', '.join(['U', *mine, 'out', *extra])})"]
    lines.append("    return 0.0")
    out.append("\n".join(lines))
    return "\n\n\n".join(out)


#: ``force(U, datas, out)`` of a partitioned module, ``datas = (rest, parts, energies)``: the rest,
#: then every part on its thread, the energy summed in part order (not the schedule's), so that a
#: serial template calling ``force`` runs threaded as it stands (its ``prange`` loops parallel)
PARTITIONED_FORCE = """@_serial
def force(U, datas, out):
    total = force_rest(U, datas[0], out)
    force_parts(U, datas[1], out, datas[2])
    for t in range(datas[2].shape[0]):
        total += datas[2][t]
    return total"""


def _chunks_source(kernels: ChunkedKernels, then) -> str:
    """``force_chunks(U, datas, offsets, out, *extra)``: every group's chunks in order, chunk ``c``
    of group ``i`` its kernel on ``datas[i][k][offsets[i][k, c]:offsets[i][k, c + 1]]`` of each sliced
    array ``k`` (the shared ones whole), each chunk followed by ``then(q, U, out, *extra)``, ``q``
    counting the chunks of every group in turn. The energies are not summed (``force_without_energy``)."""
    extra = list(inspect.signature(then).parameters)[3:]
    lines = ["@_serial", f"def force_chunks({', '.join(['U', 'datas', 'offsets', 'out', *extra])}):"]
    lines += _unpack_chunks(0, kernels.sliced, "datas", "offsets", "    ")
    lines += _chunk_loops(0, kernels.sliced, lambda i: f"force_kernel_{i}",
                          f"{then.__name__}({', '.join(['q', 'U', 'out', *extra])})", "    ")
    lines.append("    return 0.0")
    return "\n".join(lines)


def _energies_source(kernels) -> str:
    """``energies(U, edatas, offsets, out)``: subset ``i``'s element energies into ``out[offsets[i]:offsets[i + 1]]``."""
    return _fused_source("energies", "U, edatas, offsets, out", "U, *edatas[{i}], out[offsets[{i}]:offsets[{i} + 1]]",
                         "energy_kernel", len(kernels.energy), False)


def _unpack_chunks(t, sliced_groups, datas: str, offsets: str, indent: str) -> list[str]:
    """Part ``t``'s data and offsets as locals ``d_t_i_k``, ``o_t_i`` (a parallel loop takes arrays,
    not tuples of them; the serial loop reads them so too)."""
    lines = []
    for i, sliced in enumerate(sliced_groups):
        lines.append(f"{indent}o_{t}_{i} = {offsets}[{i}]")
        lines += [f"{indent}d_{t}_{i}_{k} = {datas}[{i}][{k}]" for k in range(len(sliced))]
    return lines


def _chunk_loops(t, sliced_groups, kernel, then_call: str, indent: str) -> list[str]:
    """Part ``t``'s chunks group after group: ``kernel(i)`` on chunk ``c``'s slices of the locals of
    ``_unpack_chunks``, then ``then_call``; ``q`` counts the chunks."""
    lines = [f"{indent}q = 0"]
    for i, sliced in enumerate(sliced_groups):
        args = ", ".join(f"d_{t}_{i}_{k}[o_{t}_{i}[{k}, c]:o_{t}_{i}[{k}, c + 1]]" if cut else f"d_{t}_{i}_{k}"
                         for k, cut in enumerate(sliced))
        lines += [f"{indent}for c in range(o_{t}_{i}.shape[1] - 1):", f"{indent}    {kernel(i)}(U, {args}, out)",
                  f"{indent}    {then_call}", f"{indent}    q += 1"]
    return lines


def _parts_chunks_source(kernels: PartitionedChunkedKernels, then) -> str:
    """``force_parts_chunked(U, datas, offsets, ptrs, runss, out, *extra)``: thread ``t`` (``prange``)
    runs its part's chunks in order, each followed by ``then(q, U, out, ptrs[t], runss[t], *extra)``
    (``_chunks_source``'s, on the part's own schedule), in a serial function of its own
    (``_part_functions``); the arrays are unpacked before the loop, as in ``_parts_source``. No
    energies."""
    after = list(inspect.signature(then).parameters)[5:]
    params, bodies, unpack = [], [], []
    for t, part in enumerate(kernels.sliced):
        params.append([f"p_{t}", f"r_{t}", *(n for i, sliced in enumerate(part)
                                             for n in (f"o_{t}_{i}", *(f"d_{t}_{i}_{k}" for k in range(len(sliced)))))])
        unpack += [f"    p_{t} = ptrs[{t}]", f"    r_{t} = runss[{t}]",
                   *_unpack_chunks(t, part, f"datas[{t}]", f"offsets[{t}]", "    ")]
        loops = _chunk_loops(t, part, lambda i, t=t: f"part_kernel_{t}_{i}",
                             f"{then.__name__}({', '.join(['q', 'U', 'out', f'p_{t}', f'r_{t}', *after])})", "")
        bodies.append(loops)
    return _part_functions("part_chunks", params, bodies, after, "",
                           f"force_parts_chunked({', '.join(['U', 'datas', 'offsets', 'ptrs', 'runss', 'out', *after])})",
                           unpack)


def _body(kernels, templates: tuple) -> str:
    """The fused functions and the templates, decorated with ``_jit`` or ``_serial`` (bound by the
    header): ``force``/``adjoint`` of a :class:`KernelSet`, ``force_rest``/``force_parts`` of
    :class:`PartitionedKernels` (the threaded loops), or ``force_chunks`` of :class:`ChunkedKernels`."""
    if isinstance(kernels, PartitionedKernels):
        parts = [_fused_source("force_rest", "U, datas, out", "U, *datas[{i}], out", "rest_kernel",
                               len(kernels.rest), True, jit="_serial"),
                 _parts_source(kernels, next((t for t in templates if t.__name__ == "part_end"), None)),
                 PARTITIONED_FORCE]
        return "\n\n\n".join(parts + [_template_source(t) for t in templates]) + "\n"
    if isinstance(kernels, ChunkedKernels):
        then = next(t for t in templates if t.__name__ == "chunk_end")
        parts = [_chunks_source(kernels, then)] + ([_energies_source(kernels)] if kernels.energy else [])
        return "\n\n\n".join(parts + [_template_source(t) for t in templates]) + "\n"
    if isinstance(kernels, PartitionedChunkedKernels):
        then = next(t for t in templates if t.__name__ == "chunk_end")
        parts = [_fused_source("force_rest", "U, datas, out", "U, *datas[{i}], out", "rest_kernel",
                               len(kernels.rest), True, jit="_serial"), _parts_chunks_source(kernels, then)]
        return "\n\n\n".join(parts + [_template_source(t) for t in templates]) + "\n"
    parts = [_fused_source("force", "U, datas, out", "U, *datas[{i}], out", "force_kernel",
                           len(kernels.force), True),
             # the same calls with the energies discarded: where a loop does not read the energy,
             # LLVM drops each kernel's serial energy sum, a chain of dependent additions that
             # costs 8-17 % of the Hertz kernel (docs/solvers.md, "The energy no one reads")
             _fused_source("force_without_energy", "U, datas, out", "U, *datas[{i}], out", "force_kernel",
                           len(kernels.force), False)]
    if isinstance(kernels, RecordingKernels):
        parts.append(_energies_source(kernels))
    elif kernels.adjoint is not None:
        parts.append(_fused_source("adjoint", "U, datas, lam, out, gs", "U, *datas[{i}], lam, out, gs[{i}]",
                                   "adjoint_kernel", len(kernels.adjoint), False))
    parts += [_template_source(t) for t in templates]
    return "\n\n\n".join(parts) + "\n"


# --- importing by name -------------------------------------------------------------------
def _import_line(name: str, obj) -> str | None:
    """``import``/``from`` line binding ``name`` to ``obj`` in a fresh process, or None if ``obj``
    cannot be found by its module path (defined in a function, in ``__main__``, ...)."""
    if isinstance(obj, types.ModuleType):
        return f"import {obj.__name__} as {name}"
    func = _py(obj)
    module_name, qualname = getattr(func, "__module__", None), getattr(func, "__qualname__", "")
    module = sys.modules.get(module_name or "")
    if module is None or module_name == "__main__" or not getattr(module, "__file__", None):
        return None
    if "." in qualname or "<" in qualname or getattr(module, qualname, None) is not obj:
        return None
    return f"from {module_name} import {qualname} as {name}"


def _source_files(objects) -> list[str]:
    """Files of the modules defining ``objects`` and, transitively, the numba functions they call:
    what the generated code is compiled from (numba itself does not see edits of a callee)."""
    files, seen, todo = set(), set(), list(objects)
    while todo:
        obj = todo.pop()
        if id(obj) in seen or isinstance(obj, types.ModuleType):
            continue
        seen.add(id(obj))
        func = _py(obj)
        module = sys.modules.get(getattr(func, "__module__", None) or "")
        if getattr(module, "__file__", None):
            files.add(module.__file__)
        if func is not obj and hasattr(func, "__code__"):  # a dispatcher: follow the ones it calls
            todo += [func.__globals__[n] for n in _code_names(func.__code__)
                     if hasattr(func.__globals__.get(n), "py_func")]
    return sorted(files)


def _key(source: str, objects) -> str:
    h = hashlib.sha256(source.encode())
    h.update(f"{numba.__version__} {sys.version}".encode())
    for path in _source_files(objects):
        h.update(Path(path).read_bytes())
    return h.hexdigest()[:24]


# --- loading -----------------------------------------------------------------------------
def _write_once(path: Path, text: str) -> None:
    """``text`` into ``path`` unless it is there, through a temporary file, so that a reader never
    sees half a file when two processes write it at once (same key, same text). The file is
    published with ``os.link``, which never replaces one a process may have imported already:
    numba's index remembers the source's mtime, and a replaced file would cost a recompile."""
    if path.exists():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide the module from other users of a shared cache
        try:
            os.link(tmp, path)
        except FileExistsError:  # another process was first: its file is this one
            pass
        except OSError:  # no hard links here (some network or FAT file systems)
            os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _from_file(directory: Path, header: str, body: str, objects) -> types.ModuleType:
    key = _key(header + body, objects)
    path = directory / f"loops_{key}.py"
    _write_once(path, f'"""Generated by topopt_gran.solve.compiled (key {key}); do not edit."""\n'
                      f"{header}\n\n{body}")
    name = f"topopt_gran_loops_{key}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


#: the ``njit`` options of generated functions with no parallel loop (see ``_jit_options``)
SERIAL = {"nogil": True, "error_model": "numpy"}


def _jit_options(kernels) -> dict:
    """The ``njit`` options of the generated functions: the threaded loops' ``prange`` compiles
    parallel; the others release the GIL (the adjoint's prefetch thread recomputes segments).
    ``error_model="numpy"``: a division by zero gives inf/NaN as numpy does, instead of numba's
    default test-and-raise per division, which keeps LLVM from vectorising the dof loops
    (``-(f free)/M``; docs/solvers.md, "Both cores for one transient"); the masses are checked
    positive, so no run divides by zero and every result is the same, bit for bit."""
    parallel = isinstance(kernels, (PartitionedKernels, PartitionedChunkedKernels))
    return {"parallel": True, "error_model": "numpy"} if parallel else SERIAL


def _decorators(options: dict) -> str:
    """The generated module's ``_jit`` (its loops) and ``_serial`` (functions with no parallel loop)."""
    def call(opts):
        return "njit(" + ", ".join([f"{k}={v!r}" for k, v in opts.items()] + ["cache=True"]) + ")"

    return f"_jit = {call(options)}\n_serial = " + ("_jit" if options == SERIAL else call(SERIAL))


def _in_memory(body: str, names: dict, options: dict) -> types.SimpleNamespace:
    ns = {"_jit": njit(**options), "_serial": njit(**SERIAL), "prange": numba.prange, **names}
    exec(compile(body, "<topopt_gran generated loops>", "exec"), ns)  # noqa: S102  (from fixed templates)
    return types.SimpleNamespace(**ns)


_GENERATED: dict = {}


def generated(kernels, templates: tuple = ()):
    """The module (or namespace) holding ``force``, ``adjoint`` and the ``templates`` compiled for
    ``kernels``: from :func:`cache_dir` when every name is importable, else in memory."""
    directory = cache_dir()
    memo = (kernels, templates, directory)
    if memo not in _GENERATED:
        _GENERATED[memo] = _generate(kernels, templates, directory)
    return _GENERATED[memo]


def _generate(kernels, templates: tuple, directory: Path | None):
    names = {**_template_globals(templates), **_kernel_names(kernels)}
    body = _body(kernels, templates)
    imports = [_import_line(n, obj) for n, obj in names.items()]
    if directory is not None and None not in imports:
        header = "\n".join(["from numba import njit, prange", *imports, "", _decorators(_jit_options(kernels))])
        try:
            return _from_file(directory, header, body, list(names.values()))
        except (OSError, ImportError) as exc:  # e.g. a read-only home: compile in memory instead
            log.warning("compiled loops not cached in %s (%s); compiling in memory", directory, exc)
    return _in_memory(body, names, _jit_options(kernels))


# --- what the integrators ask ------------------------------------------------------------
def loop_factory(*templates):
    """``get(compiled_system) -> loop``: the last of ``templates`` (the others: functions it calls)
    compiled for the system's kernels, memoised; guarded so that kernels that do not fit the
    contract are named, not traced."""
    cache: dict = {}

    def get(cs: CompiledSystem):
        memo = (cs.kernels, cache_dir())
        if memo not in cache:
            loop = getattr(generated(cs.kernels, templates), templates[-1].__name__)
            cache[memo] = _guarded(loop, cs.kernels)
        return cache[memo]

    return get


def potential_rows(U, datas, out, PE):
    """``PE[r]``: the potential energy of row r of ``U`` as the fused force returns it (the forces
    themselves are discarded: ``out`` comes in zeroed and is left so). A template, as the loops'."""
    f = out.reshape(out.shape[0] * out.shape[1])
    for r in range(U.shape[0]):
        PE[r] = force(U[r].reshape(out.shape), datas, out)
        for i in range(f.shape[0]):
            f[i] = 0.0


#: ``System.potential_energies``: the rows of a block whose loop kept no potential energy
potential_rows_loop = loop_factory(potential_rows)


def _guarded(loop, kernels: KernelSet):
    def call(*args):
        try:
            return loop(*args)
        except NumbaError as exc:
            first = _gist(str(exc))
            raise ElementKernelError(
                f"the compiled element kernels {', '.join(kernels.names())} do not fit the compiled-loop "
                f"contract (force(U, *data, out) -> float, adjoint(U, *data, lam, out, g), energy(U, *data, out); see "
                f"topopt_gran.model.element.CompiledKernels): numba says: {first}. Fix the element type's "
                f"compiled(), or let it return None (its scenes then step in Python)"
            ) from None

    call.dispatcher = loop  # for its compile/cache statistics (tests/test_cold_start.py)
    return call


def _gist(message: str) -> str:
    """The lines of a numba typing error that say what is wrong (not which pass failed)."""
    skip = ("Failed in", "During:", "File ", "<source", "^", "-")
    lines = [ln.strip() for ln in message.splitlines()]
    useful = [ln for ln in lines if ln and not ln.startswith(skip)]
    return " / ".join(useful[:2]) if useful else lines[0]


@dataclass
class CompiledSystem:
    """The kernels of a system's groups and the arrays they read (one tuple per group)."""

    kernels: KernelSet
    datas: tuple

    @property
    def force(self):
        """The fused ``force(U, datas, out) -> pe``."""
        return generated(self.kernels).force

    @property
    def adjoint(self):
        """The fused ``adjoint(U, datas, lam, out, gs)``; None if some group has no adjoint kernel."""
        return None if self.kernels.adjoint is None else generated(self.kernels).adjoint

    # called from Python (``System``'s global quantities): a kernel that breaks the contract is
    # named, as in the loops (``_guarded``), not a numba traceback
    def add_force(self, U: np.ndarray, out: np.ndarray) -> float:
        """``out += S(U)``; returns the potential energy."""
        return _guarded(self.force, self.kernels)(U, self.datas, out)

    def add_adjoint(self, U: np.ndarray, lam: np.ndarray, out: np.ndarray, gs: tuple) -> None:
        """``out += K(U) lam`` and ``gs[i] -= lam . dS/dp`` of group i."""
        _guarded(self.adjoint, self.kernels)(U, self.datas, lam, out, gs)


def fixed_infinite(M: np.ndarray, free: np.ndarray) -> np.ndarray:
    """The dof masses ``M`` with ``inf`` on the fixed dofs (``free`` False), what the Verlet loops
    take as ``M_inf``: their ``a_i = -f_i / M_inf_i`` is ``-(f_i free_i) / M_i`` value for value
    (a zero of the same sign on a fixed dof, NaN where that is NaN), and reads one array a dof
    instead of two (``benchmarks/kernel_floor.py``, "dof pass")."""
    return np.where(np.asarray(free, dtype=bool), M, np.inf)


def compile_system(system) -> CompiledSystem | None:
    """The kernels of ``system``'s groups, or None if a group has none."""
    if system.velocity_dependent:  # the compiled loops have no velocity argument
        return None
    parts = [bg.etype.compiled(bg.group, bg.params, system.X) for bg in system.groups]
    if not parts or any(p is None for p in parts):
        return None
    adjoints = tuple(p.adjoint for p in parts)
    kernels = KernelSet(tuple(p.force for p in parts), None if any(a is None for a in adjoints) else adjoints)
    return CompiledSystem(kernels, tuple(p.data for p in parts))


@dataclass
class PartitionedSystem:
    """A system's elements split for ``T`` threads (:func:`partition_system`), its particles renumbered.

    Thread ``t`` owns the particles of a slab of space (sorted along the scene's longest extent,
    cut where each slab holds about the same number of element ends: the work of a force pass)
    and the elements all of whose particles it owns (``part_datas[t]``, a data tuple per group):
    the threads' force passes then write disjoint rows of ``out``. The elements that join two
    slabs (``rest_datas``) are evaluated first, by one thread. Every element is in exactly one
    place, so the force is the serial one summed in another order (equal to rounding).

    The threaded loops run on the particles renumbered slab by slab (``dofs``: new dof -> the
    system's; the data of every part and of the rest are in the new numbering): each thread's
    particles are then one range of indices, which a parallel loop over the dofs, split evenly,
    hands to about the thread that wrote their forces (their cache lines stay on its core).
    ``M``, ``free``: the system's, renumbered; ``M_inf``: ``M`` with ``inf`` on the fixed dofs (what the
    Verlet loops divide by, ``fixed_infinite``).
    """

    kernels: PartitionedKernels
    rest_datas: tuple
    part_datas: tuple
    owner: np.ndarray  # (n,) the thread owning each particle (the system's numbering)
    bounds: np.ndarray  # (T + 1,) thread t's dofs are bounds[t] .. bounds[t + 1] - 1 (new numbering)
    dofs: np.ndarray  # (n d,) new dof -> the system's dof
    new_dofs: np.ndarray  # (n d,) the system's dof -> new dof (``dofs`` inverted)
    M: np.ndarray
    free: np.ndarray
    M_inf: np.ndarray
    n_rest: int  # elements in ``rest`` (the serial share)
    n_elements: int


def _particle_owner(system, threads: int) -> np.ndarray:
    """The thread owning each particle: slabs along the scene's longest extent holding about equal
    numbers of element ends."""
    ends = np.zeros(system.n)
    for bg in system.groups:
        np.add.at(ends, bg.group.nodes.ravel(), 1.0)
    X = np.asarray(system.X, dtype=float)
    axis = int(np.argmax(X.max(axis=0) - X.min(axis=0))) if len(X) else 0
    order = np.argsort(X[:, axis], kind="stable")
    cumulative = np.cumsum(ends[order])
    total = cumulative[-1] if len(cumulative) else 0.0
    owner = np.empty(system.n, dtype=np.int64)
    owner[order] = np.minimum((threads * (cumulative - 0.5 * ends[order])) // max(total, 1.0), threads - 1)
    return owner


def _split_groups(system, owner: np.ndarray, old_to_new: np.ndarray, threads: int):
    """Per group: ``(bg, t, idx, group)`` for the elements that join two slabs (``t`` None) and for
    those inside each thread ``t``'s slab: their indices in the group and the subset, renumbered."""
    for bg in system.groups:
        ends = owner[bg.group.nodes]  # (n_el, k) the thread of each end
        inside = (ends == ends[:, :1]).all(axis=1)
        for t, sel in [(None, ~inside)] + [(t, inside & (ends[:, 0] == t)) for t in range(threads)]:
            idx = np.flatnonzero(sel)
            sub = bg.group.subset(idx)
            yield bg, t, idx, ElementGroup(sub.kind, old_to_new[sub.nodes], sub.data)


def partition_system(system, threads: int) -> PartitionedSystem | None:
    """``system``'s compiled elements split over ``threads`` slabs of particles, renumbered slab by
    slab (see :class:`PartitionedSystem`); None if the system has no compiled kernels. Each subset
    is handed to its element type's ``compiled`` as a group of its own (on the new numbering): the
    fast path stays the element's."""
    if system.compiled is None:
        return None
    owner = _particle_owner(system, threads)
    new_to_old = np.argsort(owner, kind="stable")  # slab by slab, the system's order within a slab
    old_to_new = np.empty_like(new_to_old)
    old_to_new[new_to_old] = np.arange(system.n)
    X = np.ascontiguousarray(np.asarray(system.X, dtype=float)[new_to_old])
    rest, rest_datas = [], []
    parts, part_datas = [[] for _ in range(threads)], [[] for _ in range(threads)]
    n_rest = 0
    for bg, t, idx, group in _split_groups(system, owner, old_to_new, threads):
        part = bg.etype.compiled(group, bg.params[idx], X)
        (rest if t is None else parts[t]).append(part.force)
        (rest_datas if t is None else part_datas[t]).append(part.data)
        n_rest += len(idx) if t is None else 0
    n_elements = sum(len(bg.group) for bg in system.groups)
    dofs = (new_to_old[:, None] * system.dim + np.arange(system.dim)).ravel()
    bounds = system.dim * np.searchsorted(owner[new_to_old], np.arange(threads + 1)).astype(np.int64)
    kernels = PartitionedKernels(tuple(rest), tuple(tuple(p) for p in parts),
                                 tuple(tuple(len(d) for d in datas) for datas in part_datas))
    new_dofs = np.empty_like(dofs)
    new_dofs[dofs] = np.arange(len(dofs))
    return PartitionedSystem(kernels, tuple(rest_datas), tuple(tuple(d) for d in part_datas), owner, bounds, dofs,
                             new_dofs, np.ascontiguousarray(system.M[dofs]),
                             np.ascontiguousarray(system.free[dofs].astype(float)),
                             fixed_infinite(system.M[dofs], system.free[dofs]), n_rest, n_elements)


@dataclass
class ChunkedSystem:
    """A system's groups cut into chunks of consecutive elements (:func:`chunk_system`), and what
    the chunked loop needs to step each particle as soon as its force is complete.

    Chunk ``q`` (counting every group's chunks in group order) is the last to touch the particles
    whose dofs are the ranges ``runs[ptr[q]:ptr[q + 1]]`` (``[lo, hi)``, unsigned, so that their
    loops vectorise). After chunk ``q`` those particles' forces are the serial force pass's, summed
    in its order, so they can be stepped at once, while they are still in the cache: a bare
    Verlet step then reads each particle's state about once, where the force pass and the dof pass
    each stream every array (docs/solvers.md, "The force pass in chunks").
    ``datas[i][k]``: group ``i``'s data array ``k`` of every chunk end to end (or shared),
    ``offsets[i][k]`` where each chunk's rows start in it.
    """

    kernels: ChunkedKernels
    datas: tuple
    offsets: tuple
    ptr: np.ndarray
    runs: np.ndarray
    n_chunks: int


def _chunk_bounds(n_el: int, chunk: int) -> np.ndarray:
    return np.unique(np.minimum(np.arange(0, n_el + chunk, chunk), n_el))


def _chunk_group(etype, group, params, X, bounds):
    """A group's chunks as its element type compiles them (the fast path stays the element's):
    ``(kernel, data arrays laid end to end or shared, their offsets, which are sliced)``, or None
    if a chunk gets another kernel or its data is not arrays of at least one axis."""
    pieces = []
    for c in range(len(bounds) - 1):
        idx = np.arange(bounds[c], bounds[c + 1])
        pieces.append(etype.compiled(group.subset(idx), params[idx], X))
    first = pieces[0].data
    if any(p.force is not pieces[0].force or len(p.data) != len(first) for p in pieces):
        return None  # the element type hands out another kernel for some chunk: keep the group whole
    if not all(isinstance(d, np.ndarray) and d.ndim >= 1 for p in pieces for d in p.data):
        return None
    # shared: the same array in every chunk (X, passed through). With one chunk only X is taken
    # for shared, so that a group gets the same layout, and the same generated source, whether
    # it is cut into one chunk or many (slicing a single chunk's array whole is right either way)
    sliced = tuple(not (all(p.data[k] is first[k] for p in pieces) and (len(pieces) > 1 or first[k] is X))
                   for k in range(len(first)))
    datas, offsets = [], np.zeros((len(first), len(pieces) + 1), dtype=np.int64)
    for k, cut in enumerate(sliced):
        if cut:
            datas.append(np.ascontiguousarray(np.concatenate([p.data[k] for p in pieces])))
            offsets[k, 1:] = np.cumsum([len(p.data[k]) for p in pieces])
        else:
            datas.append(first[k])
    return pieces[0].force, tuple(datas), offsets, sliced


def _completed_runs(particles: np.ndarray, last: np.ndarray, n_chunks: int, dim: int):
    """``(ptr, runs)``: the dof ranges of ``particles`` (sorted) whose last chunk is each ``q``."""
    ptr, runs = [0], []
    order = particles[np.argsort(last[particles], kind="stable")]
    starts = np.searchsorted(last[order], np.arange(n_chunks + 1))
    for q in range(n_chunks):
        ps = np.sort(order[starts[q]:starts[q + 1]])
        if len(ps):
            for seg in np.split(ps, np.flatnonzero(np.diff(ps) != 1) + 1):
                runs.append((seg[0] * dim, (seg[-1] + 1) * dim))
        ptr.append(len(runs))
    return np.array(ptr, dtype=np.int64), np.array(runs, dtype=np.uint64).reshape(-1, 2)


def _chunks(groups, X, particles: np.ndarray, n: int, dim: int, chunk: int,
            deferred: np.ndarray | None = None) -> ChunkedSystem | None:
    """``groups`` (``(etype, group, params)`` of particles ``0 .. n - 1``) cut into chunks, and the
    schedule that steps ``particles`` (those the loop owns, sorted) after their last chunk; the
    ``deferred`` ones go in a last range list of their own (``ptr[n_chunks]:ptr[n_chunks + 1]``),
    stepped once the loop has read them (a recording's particles)."""
    last = np.zeros(n, dtype=np.int64)  # the last chunk touching each particle (0: none)
    kernels, datas, offsets, sliced, q0 = [], [], [], [], 0
    for etype, group, params in groups:
        bounds = _chunk_bounds(len(group), chunk)
        if len(bounds) < 2:  # an empty group: no chunk, nothing to add
            continue
        got = _chunk_group(etype, group, params, X, bounds)
        if got is None:
            return None
        chunk_of = q0 + np.searchsorted(bounds, np.arange(len(group)), side="right") - 1
        for col in range(group.nodes.shape[1]):
            np.maximum.at(last, group.nodes[:, col], chunk_of)
        kernels.append(got[0])
        datas.append(got[1])
        offsets.append(got[2])
        sliced.append(got[3])
        q0 += len(bounds) - 1
    if q0 == 0:
        return None
    if deferred is not None:
        last[deferred] = q0
    ptr, runs = _completed_runs(particles, last, q0 + (deferred is not None), dim)
    return ChunkedSystem(ChunkedKernels(tuple(kernels), tuple(sliced)), tuple(datas), tuple(offsets), ptr, runs, q0)


def chunk_system(system, chunk: int, deferred: np.ndarray | None = None) -> ChunkedSystem | None:
    """``system``'s groups cut into chunks of ``chunk`` consecutive elements (see
    :class:`ChunkedSystem`); None if it has no compiled kernels, no elements, or an element type
    whose data is not arrays. Each chunk is handed to its element type's ``compiled`` as a group
    of its own, as the partition's subsets are. ``deferred`` (particles): stepped last, in a range
    list of their own."""
    if system.compiled is None:
        return None
    groups = [(bg.etype, bg.group, bg.params) for bg in system.groups]
    return _chunks(groups, system.X, np.arange(system.n), system.n, system.dim, chunk, deferred)


@dataclass
class PartitionedChunks:
    """A partitioned system's parts each cut into chunks (:func:`chunk_parts`): thread ``t`` runs
    ``parts[t]``'s chunks and steps its own particles (its range of the new numbering) after their
    last chunk, the rest's forces being complete before the parts start."""

    kernels: PartitionedChunkedKernels
    datas: tuple  # per thread, its ChunkedSystem's datas
    offsets: tuple
    ptrs: tuple
    runs: tuple


def chunk_parts(system, ps: PartitionedSystem, chunk: int) -> PartitionedChunks | None:
    """Each thread's part of ``ps`` (``system`` partitioned) cut into chunks of ``chunk`` elements
    (``_chunks``), the runs of its particles only; None where a part has no chunk or cannot be
    chunked. The parts' subsets are made again here, so a threaded run that is not chunked keeps none."""
    dim, n, threads = system.dim, system.n, len(ps.bounds) - 1
    new_to_old = ps.dofs[::dim] // dim
    old_to_new = np.empty_like(new_to_old)
    old_to_new[new_to_old] = np.arange(n)
    X = np.ascontiguousarray(np.asarray(system.X, dtype=float)[new_to_old])
    groups = [[] for _ in range(threads)]
    for bg, t, idx, group in _split_groups(system, ps.owner, old_to_new, threads):
        if t is not None:
            groups[t].append((bg.etype, group, bg.params[idx]))
    cut = []
    for t in range(threads):
        mine = np.arange(ps.bounds[t] // dim, ps.bounds[t + 1] // dim)
        cs = _chunks(groups[t], X, mine, n, dim, chunk)
        if cs is None:
            return None
        cut.append(cs)
    kernels = PartitionedChunkedKernels(ps.kernels.rest, tuple(cs.kernels.force for cs in cut),
                                        tuple(cs.kernels.sliced for cs in cut))
    return PartitionedChunks(kernels, tuple(cs.datas for cs in cut), tuple(cs.offsets for cs in cut),
                             tuple(cs.ptr for cs in cut), tuple(cs.runs for cs in cut))
