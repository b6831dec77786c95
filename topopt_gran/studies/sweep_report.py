"""What a sweep writes: ``sweep.json``, the markdown table of the scalar outputs, the plot."""
from __future__ import annotations

import math
from pathlib import Path

from topopt_gran.errors import InputError
from topopt_gran.io.files import atomic_write_text, write_json
from topopt_gran.io.plots import _figure, _save


#: run-summary keys left out of the table (the same in every row) and of the default plot choice
_CONSTANT = ("problem", "params", "integrator", "dt", "t_end", "steps")


_RUN_KEYS = ("wall_time_s", "newton_iterations", "energy_drift")


def _is_scalar(v) -> bool:
    return isinstance(v, (int, float, str, bool)) or v is None


def flat_outputs(outputs: dict | None, prefix: str = "") -> dict:
    """A row's scalar outputs with nested ones under dotted keys (``partition.transmitted``)."""
    flat = {}
    for k, v in (outputs or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(flat_outputs(v, key + "."))
        elif _is_scalar(v):
            flat[key] = v
    return flat


def output(row: dict, key: str):
    """The value of a (possibly dotted) output key in a row, or None."""
    return flat_outputs(row["outputs"]).get(key)


def scalar_outputs(result: dict) -> list[str]:
    """Scalar output keys (nested ones dotted: ``partition.transmitted``), in the order the first
    successful rows report them."""
    keys = []
    for row in result["rows"]:
        for k in flat_outputs(row["outputs"]):
            if k.split(".", 1)[0] not in _CONSTANT and k not in keys:
                keys.append(k)
    return keys


def default_plot_key(result: dict) -> str | None:
    keys = scalar_outputs(result)
    numeric = [k for k in keys if any(isinstance(output(r, k), (int, float)) and not isinstance(output(r, k), bool)
                                      for r in result["rows"])]
    physics = [k for k in numeric if k not in _RUN_KEYS]
    return (physics or numeric or [None])[0]


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v).replace("|", "\\|")


def markdown_table(result: dict) -> str:
    swept = result["swept"]
    outs = scalar_outputs(result)
    head = swept + ["status"] + outs
    lines = [f"# sweep of `{result['problem']}` ({len(result['rows'])} rows, {result['executor']}, "
             f"{result['total_wall_time_s']:.1f} s)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in result["rows"]:
        o = flat_outputs(row["outputs"])
        status = row["status"] if row["status"] == "ok" else f"failed: {row['error']}"
        cells = [_fmt(row["params"][k]) for k in swept] + [_fmt(status)] + [_fmt(o.get(k)) for k in outs]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_sweep(path, result: dict, key: str) -> str:
    """``key`` against the first swept parameter; one line per combination of the other swept values."""
    swept = result["swept"]
    first, others = swept[0], swept[1:]
    xs_all = []
    for row in result["rows"]:
        if row["params"][first] not in xs_all:
            xs_all.append(row["params"][first])
    numeric_x = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs_all)
    fig, ax = _figure((7, 4))
    groups: dict = {}
    for row in result["rows"]:
        label = ", ".join(f"{k}={row['params'][k]}" for k in others)
        groups.setdefault(label, []).append(row)
    for label, rows in groups.items():
        pts = []
        for row in rows:
            y = output(row, key)
            if isinstance(y, (int, float)) and not isinstance(y, bool) and math.isfinite(y):
                x = row["params"][first]
                pts.append((x if numeric_x else xs_all.index(x), float(y)))
        if pts:
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=label or None)
    if not numeric_x:
        ax.set_xticks(range(len(xs_all)), [str(x) for x in xs_all])
    ax.set_xlabel(first)
    ax.set_ylabel(key)
    ax.set_title(f"{result['problem']}: {key} across the sweep")
    if others:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def write_outputs(result: dict, out_dir, plot_key: str | None = None, json_file: str | None = None) -> dict:
    """``sweep.json``, ``sweep.md`` and ``sweep.png`` in ``out_dir``; returns the paths written.

    The JSON goes first: a ``--plot`` that the rows do not report is refused after it is written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"json": str(out / "sweep.json"), "md": str(out / "sweep.md")}
    if json_file:
        files["json_file"] = str(json_file)
    bad_plot = plot_key is not None and plot_key not in scalar_outputs(result)
    key = None if bad_plot else (plot_key or default_plot_key(result))
    result["plot"] = key
    if key is not None:
        files["plot"] = str(out / "sweep.png")
    result["files"] = files
    write_json(files["json"], result)
    if json_file:
        write_json(json_file, result)
    atomic_write_text(files["md"], markdown_table(result))
    if bad_plot:
        raise InputError(f"--plot {plot_key!r}: not a scalar output of the rows (sweep.json and sweep.md are "
                         f"written); scalar outputs: {', '.join(scalar_outputs(result)) or 'none'}")
    if key is not None:
        plot_sweep(out / "sweep.png", result, key)
    return files
