"""Small I/O helpers: atomic writes so that an interrupted run never leaves a torn file."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.io.paths import os_reason, output_error


def to_jsonable(obj: Any) -> Any:
    """Convert numpy values/arrays and non-finite floats (to "nan", "inf", "-inf") into strict-JSON values."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        if math.isfinite(value):
            return value
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return obj



def current_umask() -> int:
    """The process's file-mode creation mask (Linux: read from ``/proc``, so nothing changes it;
    elsewhere set and restored at once)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: Path | str, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temp file in the same dir + ``os.replace``).

    The temporary file lives in the same directory so that ``os.replace`` is a
    rename within one filesystem (atomic on POSIX and Windows); it gets the mode
    a plain ``open`` would give (``0666`` less the umask), not ``mkstemp``'s ``0600``. If the write
    fails (e.g. disk full) the temporary file is removed, the old ``path`` is
    left untouched and the ``OSError`` propagates (callers word the message).
    """
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        exc.filename = exc.filename or os.fspath(path)  # the message names the file meant, not a temp name
        raise
    try:
        # mkstemp makes the file 0600; an output is as readable as any file the user creates
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        # BaseException: a Ctrl-C in the middle of a write must not leave debris.
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(exc, OSError):
            exc.filename = os.fspath(path)
        raise


def atomic_write_text(path: str, text: str) -> None:
    """:func:`write_atomic` for user-named outputs (``--json`` ...), creating the directory.

    A directory that cannot be made or written is an :class:`InputError`; a
    failed write (e.g. a full disk) an :class:`OutputError`, with ``path`` left as it was.
    """
    d = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(d, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot write to {d!r} ({os_reason(path, exc)}); choose a writable output location") from None
    if not os.access(d, os.W_OK):
        raise InputError(f"cannot write to {d!r} (not writable); choose a writable output location")
    try:
        write_atomic(path, text)
    except OSError as exc:
        raise output_error(path, exc, "the file", "; it was left as it was") from exc


def write_json(path: str, data) -> None:
    """``data`` as indented strict JSON (:func:`to_jsonable`) in a user-named output (:func:`atomic_write_text`)."""
    atomic_write_text(path, json.dumps(to_jsonable(data), indent=2))


def load_design(source, n: int, what: str = "--x0") -> np.ndarray:
    """A design vector from an array, a ``.npy`` file or a ``result.json`` (its ``x``), checked to
    have ``n`` finite entries."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.is_file():
            raise InputError(f"{what} {path}: no such file; give a result.json (its x is used) or a .npy file")
        try:
            if path.suffix == ".npy":
                x = np.load(path, allow_pickle=False)
            else:
                x = json.loads(path.read_text())["x"]
        except (ValueError, KeyError, TypeError, OSError) as exc:
            raise InputError(f"{what} {path}: cannot read a design from it ({type(exc).__name__}: {exc}); "
                             "give a result.json with an 'x' list or a .npy array") from None
    else:
        x = source
    try:
        x = np.asarray(x, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(f"{what}: the design is not a list of numbers") from None
    if x.size != n or not np.isfinite(x).all():
        raise InputError(f"{what}: the design has {x.size} entries{'' if np.isfinite(x).all() else ' (not all finite)'}; "
                         f"this problem has {n} design variables")
    return x
