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
- ``evaluations.jsonl`` (gradient optimisers): every call of the problem
  (objective, gradient, each constraint and Jacobian) with its ``x`` and its
  value, one JSON line each, appended as they happen. ``state.json`` records
  how many bytes of it belong to the saved run (the commit point), so a
  resumed run replays exactly those calls (see :class:`EvaluationLog`).
- ``run.lock``: the owner of the directory while a run writes it (``topopt_gran.io.lock``).

JSON is strict (no ``NaN``/``Infinity`` literals): non-finite floats are
written as the strings ``"inf"``, ``"-inf"`` and ``"nan"`` and read back by
:func:`as_float_array`.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from topopt_gran.io.files import to_jsonable, write_atomic
from topopt_gran.errors import InputError
from topopt_gran.io.paths import os_reason, output_error

STATE_FILE = "state.json"
HISTORY_FILE = "history.csv"
FAILED_FILE = "failed_design.json"
EVALUATIONS_FILE = "evaluations.jsonl"
STATE_FORMAT = 1


# ---------------------------------------------------------------- atomic I/O
def write_json_atomic(path: Path | str, obj: Any) -> None:
    """Serialise ``obj`` (numpy allowed) as strict JSON and write it atomically."""
    write_atomic(path, json.dumps(to_jsonable(obj), indent=1, allow_nan=False) + "\n")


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
    write_atomic(path, buf.getvalue())


# ------------------------------------------------------------- run directory
def prepare_out_dir(out_dir: Path | str, resume: bool, overwrite: bool) -> Path:
    """Create/check the run directory before any evaluation (:func:`writable_dir`, :func:`check_presence`)."""
    out = writable_dir(out_dir)
    check_presence(out, resume, overwrite)
    return out


def writable_dir(out_dir: Path | str) -> Path:
    """Create the run directory and prove it writable (a probe file), or InputError."""
    if not isinstance(out_dir, (str, os.PathLike)):
        raise InputError(f"out_dir={out_dir!r} is a {type(out_dir).__name__}; give a path (str or pathlib.Path)")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / ".write_test", "ok\n")
        (out / ".write_test").unlink()
    except OSError as exc:
        raise InputError(
            f"output directory {out} cannot be written ({os_reason(str(out), exc)}); "
            "choose a writable directory with --out"
        ) from exc
    return out


def remove_stale_temporaries(out: Path) -> list[str]:
    """Delete the temporary files of atomic writes that a kill -9 cut short (``.state.json.xxxx.tmp``);
    call it only while holding the directory's lock (no other writer can be using them)."""
    gone = []
    for name in (STATE_FILE, HISTORY_FILE, FAILED_FILE, "result.json", ".write_test"):
        for tmp in out.glob(f".{name}.*.tmp"):
            tmp.unlink(missing_ok=True)
            gone.append(tmp.name)
    return gone


def check_presence(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse ``resume`` of a directory without a state, and a fresh run over an earlier run's state
    (long runs are not thrown away by a missing ``--resume``)."""
    if resume and overwrite:
        raise InputError("--resume continues the run saved in --out and --overwrite starts it again; give one")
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
    evaluations: Mapping[str, int] | None = None,
) -> dict:
    """Assemble the ``state.json`` dictionary (the single resume contract).

    ``problem_info``: what the fingerprint was made of (problem name, parameters
    ...), if the problem says (``fingerprint_info``); a refused resume names the
    entries that differ. ``evaluations``: ``{"bytes": b, "events": k}``, the
    committed part of ``evaluations.jsonl`` (gradient optimisers).
    """
    extra = {} if problem_info is None else {"problem_info": dict(problem_info)}
    if evaluations is not None:
        extra["evaluations"] = {"bytes": int(evaluations["bytes"]), "events": int(evaluations["events"])}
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
    keep = f"; the previous {STATE_FILE} in {out_dir} is intact: make room and continue with --resume (resume=True)"
    _write_or_report(out_dir / HISTORY_FILE, write_history_csv, state["history"], "the optimisation state", keep)
    _write_or_report(out_dir / STATE_FILE, write_json_atomic, state, "the optimisation state", keep)


def _write_or_report(path: Path, write, data, what: str, keep: str) -> None:
    """``write(path, data)``; an OSError (a full disk ...) becomes one :class:`OutputError` that says
    what was kept."""
    try:
        write(path, data)
    except OSError as exc:
        raise output_error(path, exc, what, keep) from exc


def load_state(out_dir: Path | str) -> dict:
    """Read ``state.json``; a file that does not parse or has the wrong shape is reported, not guessed at."""
    path = Path(out_dir) / STATE_FILE
    try:
        state = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the saved state {path}: {exc}; start a new run "
                         "(--overwrite) or use another --out") from exc
    if not isinstance(state, dict):
        raise _unusable(path, f"it holds a JSON {type(state).__name__}, not an object")
    if state.get("format") != STATE_FORMAT:
        raise InputError(
            f"{path} has state format {state.get('format')!r}, this version reads "
            f"{STATE_FORMAT}; start a new run in another directory"
        )
    _check_shape(state, path)
    return state


def _unusable(path: Path, why: str) -> InputError:
    return InputError(f"{path} is not a usable optimisation state ({why}); it was edited or written by "
                      "something else: start a new run (--overwrite) or use another --out")


#: key -> (accepted JSON types, what it is); None is accepted where listed
_STATE_KEYS = {
    "optimizer": ((str,), "the optimiser's name"), "fingerprint": ((str,), "the problem's fingerprint"),
    "options": ((dict,), "the options"), "iteration": ((int,), "the iteration"),
    "x_current": ((list,), "the current design"), "x_best": ((list, type(None)), "the best design"),
    "objective_best": ((int, float, str, type(None)), "the best objective"),
    "violation_best": ((int, float, str, type(None)), "the best violation"),
    "n_forward": ((int,), "the transient count"), "n_adjoint": ((int,), "the adjoint count"),
    "wall_time_s": ((int, float), "the wall time"), "status": ((str,), "the status"),
    "history": ((list,), "the history"), "optimizer_state": ((dict,), "the optimiser's own state"),
}


def _check_shape(state: Mapping[str, Any], path: Path) -> None:
    """Every entry a resume reads is there and of the right JSON type (numbers of a design checked too)."""
    for key, (types, what) in _STATE_KEYS.items():
        if key not in state:
            raise _unusable(path, f"it has no {key!r} ({what})")
        value = state[key]
        if isinstance(value, bool) or not isinstance(value, types):
            raise _unusable(path, f"{key!r} ({what}) is {value!r:.60}")
    if state["iteration"] < 0 or state["n_forward"] < 0 or state["n_adjoint"] < 0:
        raise _unusable(path, "a negative iteration or count")
    for key in ("x_current", "x_best"):
        if state[key] is not None:
            try:
                as_float_array(state[key])
            except (TypeError, ValueError):
                raise _unusable(path, f"{key!r} is not a list of numbers") from None
    if not all(isinstance(r, dict) and isinstance(r.get("iter"), int) for r in state["history"]):
        raise _unusable(path, "'history' is not a list of rows with an 'iter'")
    ev = state.get("evaluations")
    if ev is not None and not (isinstance(ev, dict) and all(isinstance(ev.get(k), int) and ev[k] >= 0
                                                          for k in ("bytes", "events"))):
        raise _unusable(path, f"'evaluations' is {ev!r:.60}")


def check_design_length(state: Mapping[str, Any], n: int, path: Path) -> None:
    """The saved designs have this problem's ``n`` variables."""
    for key in ("x_current", "x_best"):
        if state[key] is not None and len(as_float_array(state[key])) != n:
            raise _unusable(path, f"{key!r} has {len(as_float_array(state[key]))} variables, this problem {n}")


class EvaluationLog:
    """``evaluations.jsonl``: the problem calls of a gradient run, appended in order.

    One line per call: ``{"call": "objective", "x": [...], "value": ...}`` or,
    for a failed call, ``"failed": <failed_design record>`` instead of a value.
    Floats are written with ``repr`` (JSON), which reads back bit for bit.
    :meth:`commit` makes the lines so far durable and returns the
    ``{"bytes", "events"}`` that ``state.json`` records; on resume
    :meth:`open` drops anything after the committed part (calls of an
    iteration that was not finished) and returns the committed calls.
    """

    def __init__(self, path: Path, events: int, size: int):
        self.path, self.events, self.size = path, events, size
        self._fh = None

    @classmethod
    def start(cls, out_dir: Path) -> "EvaluationLog":
        """A new, empty log (a fresh run)."""
        path = Path(out_dir) / EVALUATIONS_FILE
        path.write_bytes(b"")
        return cls(path, 0, 0)

    @classmethod
    def open(cls, out_dir: Path, committed: Mapping[str, int]) -> tuple["EvaluationLog", list[dict], list[int]]:
        """The committed calls of a saved run and their sizes in bytes; the file is cut back to them."""
        path = Path(out_dir) / EVALUATIONS_FILE
        n_bytes, n_events = int(committed["bytes"]), int(committed["events"])
        try:
            with open(path, "rb") as fh:
                data = fh.read(n_bytes)
        except OSError as exc:
            raise InputError(f"cannot read {path} ({exc.strerror}), the record of the saved run's evaluations; "
                             "start a new run (--overwrite)") from None
        lines = data.splitlines(keepends=True)
        if len(data) != n_bytes or len(lines) != n_events or (lines and not lines[-1].endswith(b"\n")):
            raise InputError(f"{path} holds {len(lines)} evaluations ({len(data)} bytes), the state says "
                             f"{n_events} ({n_bytes} bytes): the file was changed; start a new run (--overwrite)")
        try:
            events = [json.loads(line) for line in lines]
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path} is damaged ({exc}); start a new run (--overwrite)") from None
        os.truncate(path, n_bytes)
        return cls(path, n_events, n_bytes), events, [len(line) for line in lines]

    def cut(self, events: int, size: int) -> None:
        """Keep only the first ``events`` calls (``size`` bytes): a replay that diverged there."""
        self.close()
        os.truncate(self.path, size)
        self.events, self.size = events, size

    def append(self, event: Mapping[str, Any]) -> None:
        line = (json.dumps(to_jsonable(dict(event)), allow_nan=False) + "\n").encode()
        if self._fh is None:
            self._fh = open(self.path, "ab")
        self._fh.write(line)
        self.events += 1
        self.size += len(line)

    def commit(self) -> dict:
        """Flush and fsync what was appended; the ``{"bytes", "events"}`` to record in the state."""
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
        return {"bytes": self.size, "events": self.events}

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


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

    a, b = flat(_without_defaults(saved)), flat(to_jsonable(_without_defaults(current)))
    diffs = [f"{k}: saved {a.get(k)!r} vs now {b.get(k)!r}" for k in sorted(set(a) | set(b))
             if a.get(k) != b.get(k)]
    return f" ({', '.join(diffs)})" if diffs else ""


def _without_defaults(info: Mapping[str, Any]) -> dict:
    return {k: v for k, v in info.items() if k != "defaults"}


def only_new_parameters_at_default(saved: Mapping[str, Any] | None, current: Mapping[str, Any] | None) -> bool:
    """True if the saved problem and this one differ only by parameters the saved run did not have,
    each at its default here: the saved run predates them, and a parameter's default reproduces the
    behaviour from before it was added (every added parameter is tested so)."""
    if not saved or not current or "params" not in saved or "params" not in current:
        return False
    old, new, defaults = saved["params"], current["params"], current.get("defaults", {})
    added = set(new) - set(old)
    if not added or set(old) - set(new) or any(new[k] != defaults.get(k) for k in added):
        return False
    rest = lambda info: {k: v for k, v in _without_defaults(info).items() if k != "params"}  # noqa: E731
    return (to_jsonable(rest(saved)) == to_jsonable(rest(current))
            and all(old[k] == new[k] for k in old))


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
    if state["fingerprint"] != fingerprint and not only_new_parameters_at_default(state.get("problem_info"), info):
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
        _write_or_report(out_dir / FAILED_FILE, write_json_atomic, record, "the failed design",
                         f" after: {record.get('error')}; the previous {STATE_FILE} is intact: "
                         "make room and continue with --resume")
