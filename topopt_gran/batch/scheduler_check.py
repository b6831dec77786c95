"""Refuse a malformed or unreachable ``--scheduler`` before any evaluation."""
from __future__ import annotations

import socket
import time

from topopt_gran.errors import InputError

SCHEDULER_NAMES = ("inprocess", "processes", "local")
#: seconds a ``--scheduler`` address has to answer before it is refused
SCHEDULER_TIMEOUT_S = 5.0


def check_scheduler(scheduler, option: str = "--scheduler", timeout: float = SCHEDULER_TIMEOUT_S) -> None:
    """Refuse a malformed or unreachable scheduler before any evaluation (within ``timeout`` s).

    Accepted: ``None``, ``inprocess``, ``processes``, ``local``, a dask ``Client``, or the
    address of a running dask scheduler, ``tcp://host:port`` / ``tls://host:port`` /
    ``host:port``, which must accept a connection now.
    """
    if scheduler is None or scheduler in SCHEDULER_NAMES or not isinstance(scheduler, str):
        if scheduler is not None and not isinstance(scheduler, str) and not hasattr(scheduler, "submit"):
            raise InputError(f"{option} {scheduler!r}: give one of {', '.join(SCHEDULER_NAMES)}, a dask "
                             "scheduler address (tcp://host:port) or a dask Client")
        return
    host, port = _parse_address(scheduler, option)
    t0 = time.perf_counter()
    try:  # a plain connection first: "refused" is known at once (dask's connect retries until its timeout)
        with socket.create_connection((host, port), timeout=timeout):
            pass
        why = None
    except OSError as exc:
        why = f"timed out after {timeout:g} s" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
    if why is None:
        left = max(0.5, timeout - (time.perf_counter() - t0))
        why = _dask_handshake(scheduler if "://" in scheduler else f"tcp://{scheduler}", left)
    if why is not None:
        raise InputError(f"{option} {scheduler!r}: no dask scheduler answers at {host}:{port} ({why}); "
                         f"start one (`dask scheduler`) or use {', '.join(SCHEDULER_NAMES)}")


def _dask_handshake(address: str, timeout: float) -> str | None:
    """None if a dask scheduler at ``address`` completes dask's connection handshake within
    ``timeout`` s, else why not (refused, timed out, something else listening)."""
    import asyncio

    try:
        from distributed.comm import connect
    except ImportError:
        return "dask.distributed is not installed: pip install 'dask[distributed]'"

    async def probe():
        comm = await connect(address, timeout=timeout)
        await comm.close()

    try:
        asyncio.run(asyncio.wait_for(probe(), timeout))
    except (asyncio.TimeoutError, TimeoutError):
        return f"timed out after {timeout:.3g} s"
    except OSError as exc:
        cause = exc.__cause__ if isinstance(exc.__cause__, OSError) else exc
        return cause.strerror or str(exc)
    except Exception as exc:  # a server that does not speak dask's protocol, e.g. an HTTP proxy
        return f"the server there does not speak dask's protocol ({type(exc).__name__})"
    return None


def _parse_address(address: str, option: str) -> tuple[str, int]:
    """``(host, port)`` of ``[tcp|tls]://host:port`` or ``host:port``, or InputError saying what is wrong."""
    want = f"one of {', '.join(SCHEDULER_NAMES)}, or the address of a dask scheduler, tcp://host:port"
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in ("tcp", "tls"):
        raise InputError(f"{option} {address!r}: unknown scheme {scheme!r}; give {want}")
    host, colon, port_text = rest.rpartition(":")
    host = host.strip("[]")
    if not colon or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise InputError(f"{option} {address!r} is not a scheduler name or host:port address; give {want}")
    return host, int(port_text)
