"""Small I/O helpers: atomic writes so that an interrupted run never leaves a torn file."""
from __future__ import annotations

import os
import tempfile

from .errors import InputError


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same directory, then rename.

    A directory that cannot be made is an :class:`InputError`; a failed write
    (e.g. a full disk) an :class:`OutputError`, with ``path`` left as it was.
    """
    from .validation import _reason, output_error

    d = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(d, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=os.path.basename(path))
    except OSError as exc:
        raise InputError(f"cannot write to {d!r} ({_reason(path, exc)}); choose a writable output location") from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise output_error(path, exc, "the file", "; it was left as it was") from exc
        raise
