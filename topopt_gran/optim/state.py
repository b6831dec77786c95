"""Run directory of an optimisation: atomic writes, save and resume.

Every file is written to a temporary file in the same directory, flushed,
fsync'ed and then moved over the target with ``os.replace``: a reader (or a
resumed run after a kill, a crash or a full disk) sees either the old complete
file or the new complete file, never a partial one.

Files in a run directory:

- ``state.json``: everything needed to resume (see :func:`make_state`).
- ``history.csv``: one row per iteration, same rows as ``state["history"]``.
- ``failed_design.json``: written only when an evaluation raised; the design,
  the error message and the iteration.

JSON is strict (no ``NaN``/``Infinity`` literals): non-finite floats are
written as the strings ``"inf"``, ``"-inf"`` and ``"nan"`` and read back by
:func:`as_float_array`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..io import to_jsonable, write_atomic  # noqa: F401  (to_jsonable re-exported)
from ..errors import InputError
from ..validation import _reason, output_error

STATE_FILE = "state.json"
HISTORY_FILE = "history.csv"
FAILED_FILE = "failed_design.json"
STATE_FORMAT = 1


# ---------------------------------------------------------------- atomic I/O
atomic_write_text = write_atomic  # the one implementation lives in topopt_gran.io


def write_json_atomic(path: Path | str, obj: Any) -> None:
    """Serialise ``obj`` (numpy allowed) as strict JSON and write it atomically."""
    atomic_write_text(path, json.dumps(to_jsonable(obj), indent=1, allow_nan=False) + "\n")


def as_float_array(values: Iterable) -> np.ndarray:
    """Read back a list written by :func:`to_jsonable` ("inf" strings included)."""
    return np.array([float(v) for v in np.ravel(np.asarray(values, dtype=object))], dtype=float)


def write_history_csv(path: Path | str, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write the history rows as CSV atomically (columns: union of keys, in order)."""
    columns: list[str] = []
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


# ------------------------------------------------------------- run directory
def prepare_out_dir(out_dir: Path | str, resume: bool, overwrite: bool) -> Path:
    """Create/check the run directory before any evaluation.

    Raises InputError if the directory cannot be written, if ``resume`` is asked
    for a directory without a state, or if a fresh run would overwrite the
    state of an earlier run (long runs are not thrown away by a missing
    ``--resume``).
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / ".write_test", "ok\n")
        (out / ".write_test").unlink()
    except OSError as exc:
        raise InputError(
            f"output directory {out} cannot be written ({_reason(str(out), exc)}); "
            "choose a writable directory with --out"
        ) from exc
    has_state = (out / STATE_FILE).exists()
    if resume and not has_state:
        raise InputError(
            f"nothing to resume in {out}: it has no {STATE_FILE}; "
            "run without --resume to start a new optimisation there"
        )
    if not resume and has_state and not overwrite:
        raise InputError(
            f"{out} already holds the state of an optimisation run ({STATE_FILE}); "
            "pass --resume to continue it, or choose another --out directory "
            "(or delete it / pass overwrite=True to start again)"
        )
    return out


def make_state(
    *,
    optimizer: str,
    fingerprint: str,
    options: Mapping[str, Any],
    iteration: int,
    x_current: np.ndarray,
    x_best: np.ndarray | None,
    objective_best: float | None,
    violation_best: float | None,
    history: Sequence[Mapping[str, Any]],
    n_forward: int,
    n_adjoint: int,
    wall_time_s: float,
    status: str,
    optimizer_state: Mapping[str, Any] | None = None,
    problem_info: Mapping[str, Any] | None = None,
) -> dict:
    """Assemble the ``state.json`` dictionary (the single resume contract).

    ``problem_info``: what the fingerprint was made of (problem name, parameters
    ...), if the problem says (``fingerprint_info``); a refused resume names the
    entries that differ.
    """
    extra = {} if problem_info is None else {"problem_info": dict(problem_info)}
    return {
        "format": STATE_FORMAT,
        "optimizer": optimizer,
        "fingerprint": fingerprint,
        "options": dict(options),
        "iteration": int(iteration),
        "x_current": x_current,
        "x_best": x_best,
        "objective_best": objective_best,
        "violation_best": violation_best,
        "n_forward": int(n_forward),
        "n_adjoint": int(n_adjoint),
        "wall_time_s": float(wall_time_s),
        "status": status,
        "history": list(history),
        "optimizer_state": dict(optimizer_state or {}),
        **extra,
    }


def save_run(out_dir: Path, state: Mapping[str, Any]) -> None:
    """Write ``history.csv`` then ``state.json`` (state last: it is the commit point).

    A failed write (e.g. a full disk) raises :class:`OutputError`; the previous
    ``state.json`` is intact (atomic writes), so the run can be resumed from it.
    """
    for name, write, data in ((HISTORY_FILE, write_history_csv, state["history"]),
                              (STATE_FILE, write_json_atomic, state)):
        try:
            write(out_dir / name, data)
        except OSError as exc:
            raise output_error(out_dir / name, exc, "the optimisation state",
                               f"; the previous {STATE_FILE} in {out_dir} is intact: make room and continue "
                               "with --resume (resume=True)") from exc


def load_state(out_dir: Path | str) -> dict:
    """Read ``state.json``; a file that does not parse is reported, not guessed at."""
    path = Path(out_dir) / STATE_FILE
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read the saved state {path}: {exc}; start a new run") from exc
    if state.get("format") != STATE_FORMAT:
        raise InputError(
            f"{path} has state format {state.get('format')!r}, this version reads "
            f"{STATE_FORMAT}; start a new run in another directory"
        )
    return state


def _info_diff(saved: Mapping[str, Any] | None, current: Mapping[str, Any] | None) -> str:
    """`` (params.v0: saved '0.155' vs now '0.2', ...)`` for two ``problem_info`` dicts."""
    if not saved or not current:
        return ""

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, Mapping):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    a, b = flat(saved), flat(to_jsonable(dict(current)))
    diffs = [f"{k}: saved {a.get(k)!r} vs now {b.get(k)!r}" for k in sorted(set(a) | set(b))
             if a.get(k) != b.get(k)]
    return f" ({', '.join(diffs)})" if diffs else ""


def check_resumable(state: Mapping[str, Any], optimizer: str, fingerprint: str,
                    options: Mapping[str, Any], path: Path, info: Mapping[str, Any] | None = None) -> None:
    """Raise InputError unless ``state`` belongs to this optimiser, problem and options.

    ``info``: the current problem's ``fingerprint_info``; with the saved one it
    names what differs when the fingerprints do.
    """
    if state["optimizer"] != optimizer:
        raise InputError(
            f"cannot resume {path}: it was written by optimiser {state['optimizer']!r}, "
            f"not {optimizer!r}; resume with --optimizer {state['optimizer']} or use another --out"
        )
    if state["fingerprint"] != fingerprint:
        raise InputError(
            f"cannot resume {path}: it belongs to problem {state['fingerprint']!r}, "
            f"but this problem is {fingerprint!r}{_info_diff(state.get('problem_info'), info)}; "
            "use another --out directory (or the saved problem settings)"
        )
    saved = state.get("options", {})
    current = to_jsonable(dict(options))
    changed = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
    if changed:
        diffs = ", ".join(f"{k}: saved {saved.get(k)!r} vs now {current.get(k)!r}" for k in changed)
        raise InputError(
            f"cannot resume {path}: optimiser options differ ({diffs}); "
            "resume with the saved options or start a new run"
        )


def write_failed_design(out_dir: Path | None, record: Mapping[str, Any]) -> None:
    """Save the design at which an evaluation raised, with its error message."""
    if out_dir is not None:
        try:
            write_json_atomic(out_dir / FAILED_FILE, record)
        except OSError as exc:
            raise output_error(out_dir / FAILED_FILE, exc, "the failed design",
                               f" after: {record.get('error')}; the previous {STATE_FILE} is intact: "
                               "make room and continue with --resume") from exc
