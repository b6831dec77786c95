"""Loading a user's module from a file: a missing file, a failing import or an exit while
importing is an :class:`~topopt_gran.errors.InputError` naming the file, the line and the fix."""
from __future__ import annotations

import importlib.util
import os
import traceback

from topopt_gran.errors import InputError, TopoptGranError

DEBUG_ENV = "TOPOPT_GRAN_DEBUG"


def where(exc: BaseException, path: str | None = None) -> str:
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
                         f"{where(exc, path)}; a {what} must not exit: raise an exception instead") from None
    except SyntaxError as exc:
        raise InputError(f"{what} {path!r} has a syntax error at line {exc.lineno}: {exc.msg}; "
                         "fix the module") from exc
    except Exception as exc:
        raise InputError(f"{what} {path!r} failed to import: {type(exc).__name__}: {exc}"
                         f"{where(exc, path)}; fix the module (set {DEBUG_ENV}=1 for the traceback)") from exc
    return mod
