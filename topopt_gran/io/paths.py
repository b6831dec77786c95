"""Output locations proved writable before a run, and why a write failed, in words."""
from __future__ import annotations

import errno
import os
import tempfile

from topopt_gran.errors import InputError, OutputError


def os_reason(path: str, exc: OSError) -> str:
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
        why = "it is a file, not a directory" if os.path.isfile(path) else os_reason(path, exc)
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
        raise InputError(f"output file {path!r} cannot be written ({os_reason(path, exc)}); "
                         f"choose a writable location with {option}") from None
    return path


def output_error(path, exc: OSError, what: str, keep: str = "") -> OutputError:
    """An :class:`OutputError` for a failed write of ``what`` to ``path`` (e.g. a full disk)."""
    why = os_reason(os.fspath(path), exc)
    return OutputError(f"cannot write {what} {os.fspath(path)!r} ({why}){keep}")
