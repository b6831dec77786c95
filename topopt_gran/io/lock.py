"""One writer per run directory: a lock file naming its owner.

``DIR/run.lock`` is created exclusively (``O_CREAT | O_EXCL``) by the run that
writes ``DIR`` and holds that run's pid, host, start time and command line. A
second writer is refused with that information. A lock whose process is gone
(same host, the pid is not running or is another process now) is stale, for
instance after a kill -9: the next run takes it over with a warning. A lock of
another host cannot be checked from here and is never taken over.

The lock is re-entrant within a process (``optimize`` holds it around
``Optimizer.run``, which takes it too) and released when the outermost holder
is done, also after an exception or Ctrl-C.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time
import warnings
from pathlib import Path

from topopt_gran.errors import InputError, TopoptGranWarning

LOCK_FILE = "run.lock"

#: path -> how many holders in this process
_HELD: dict[str, int] = {}


def _start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (Linux), to tell a reused pid apart."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _me() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "start_ticks": _start_ticks(os.getpid()),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv)}


def _alive(owner: dict) -> bool:
    """Whether the process that wrote ``owner`` still runs (a lock of another host counts as alive)."""
    if owner.get("host") != socket.gethostname():
        return True
    pid = owner.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    ticks = owner.get("start_ticks")
    return ticks is None or _start_ticks(pid) in (None, ticks)


def _read(path: Path) -> dict | None:
    """The owner written in ``path``; None while it is being written (retried) or unreadable."""
    for _ in range(20):
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {}
        except OSError:
            return None
        try:
            owner = json.loads(text)
            return owner if isinstance(owner, dict) else None
        except json.JSONDecodeError:
            time.sleep(0.05)  # created, not yet written
    return None


def _describe(owner: dict | None) -> str:
    if not owner:
        return "another process (its lock file cannot be read)"
    return (f"pid {owner.get('pid')} on {owner.get('host')} since {owner.get('started')} "
            f"({owner.get('command') or 'no command line'})")


def acquire(directory: str | os.PathLike, option: str = "--out") -> Path:
    """Take the lock of ``directory`` (which must exist) or raise InputError naming its owner."""
    path = Path(directory) / LOCK_FILE
    key = str(path.resolve())
    if _HELD.get(key):
        _HELD[key] += 1
        return path
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _read(path)
            if owner == {}:
                continue  # released meanwhile: try again
            if owner is None or _alive(owner):
                raise InputError(f"{directory} is in use by {_describe(owner)}: one run writes a directory at a "
                                 f"time; wait for it to finish or choose another {option} (if that process is "
                                 f"gone, delete {path})") from None
            warnings.warn(f"{directory}: taking over the lock of {_describe(owner)}, which is no longer running",
                          TopoptGranWarning, stacklevel=2)
            path.unlink(missing_ok=True)
            continue
        except OSError as exc:
            raise InputError(f"cannot create the lock file {path} ({exc.strerror}); choose a writable {option}") from None
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(json.dumps(_me()))
            fh.flush()
            os.fsync(fh.fileno())
        _HELD[key] = 1
        return path
    raise InputError(f"{directory}: could not take its lock {path} (other runs are starting there); "
                     f"choose another {option}")


def release(path: Path) -> None:
    """Give back a lock taken by :func:`acquire` (the file goes when the outermost holder releases)."""
    key = str(path.resolve())
    count = _HELD.get(key, 0)
    if count > 1:
        _HELD[key] = count - 1
        return
    _HELD.pop(key, None)
    owner = _read(path)
    if owner and owner.get("pid") == os.getpid() and owner.get("host") == socket.gethostname():
        path.unlink(missing_ok=True)


class RunLock:
    """``with RunLock(dir):`` holds the directory's lock for the block."""

    def __init__(self, directory: str | os.PathLike, option: str = "--out"):
        self.directory, self.option, self.path = directory, option, None

    def __enter__(self) -> "RunLock":
        self.path = acquire(self.directory, self.option)
        return self

    def __exit__(self, *exc) -> None:
        if self.path is not None:
            release(self.path)
            self.path = None
