"""Plots (matplotlib, no display needed): energy against time for a design and
its benchmarks, and optimiser convergence.

Figures are drawn on the Agg canvas directly, without pyplot, so importing
this module changes no global matplotlib state.
"""
from __future__ import annotations

import os

import numpy as np

#: History-row keys tried, in order, for the cumulative transient-analysis count.
ANALYSIS_KEYS = ("n_forward", "n_transient", "transient_analyses", "analyses")


def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig, path) -> str:
    path = os.fspath(path)
    fig.savefig(path)
    return path


def _curve(c, t):
    """``c`` as ``(t, y)``: an ``(n_t,)`` array on the shared ``t``, or a pair."""
    if isinstance(c, tuple):
        return np.asarray(c[0], float), np.asarray(c[1], float)
    return np.asarray(t, float), np.asarray(c, float)


def plot_energy(path, t, design, benchmarks=None, label="design", scale=1.0,
                ylabel="energy in the targets (J)", title=None, size=(7, 4)) -> str:
    """Energy against time of a design (thick black) and its benchmarks
    (thin coloured); write a PNG and return its path.

    ``t``: ``(n_t,)`` times in s (plotted in microseconds); ``design``:
    ``(n_t,)`` values; ``benchmarks``: ``{name: (n_t,) array or (t_b, y_b)}``;
    ``scale``: divide every curve by it (e.g. the input energy, with
    ``ylabel="fraction of input energy"``).
    """
    fig, ax = _figure(size)
    for name, c in (benchmarks or {}).items():
        tb, yb = _curve(c, t)
        ax.plot(tb * 1e6, yb / scale, lw=1.2, ls="--", label=name)
    td, yd = _curve(design, t)
    ax.plot(td * 1e6, yd / scale, color="k", lw=2.2, label=label)
    ax.set_xlabel("time (µs)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_peak_traces(path, design: dict, benchmarks: dict | None = None, t_end: float | None = None,
                     label="design", ylabel="peak quantity", title=None, size=(7, 4)) -> str:
    """The curves behind plain peaks (``responses.PeakTrace`` results ``{"t", "max", "peak"}``):
    the design thick black, benchmarks dashed, each with its peak in the legend; ``t_end`` (the
    optimisation's horizon) as a vertical line, so a design that only delays the wave past it shows."""
    fig, ax = _figure(size)
    for name, tr in (benchmarks or {}).items():
        ax.plot(np.asarray(tr["t"]) * 1e6, tr["max"], lw=1.2, ls="--", label=f"{name} (peak {tr['peak']:.3g})")
    ax.plot(np.asarray(design["t"]) * 1e6, design["max"], color="k", lw=2.2,
            label=f"{label} (peak {design['peak']:.3g})")
    if t_end is not None:
        ax.axvline(t_end * 1e6, color="0.3", ls=":", lw=1.5, label="t_end (optimised horizon)")
    ax.set_xlabel("time (µs)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return _save(fig, path)


def analysis_counts(rows, key=None) -> np.ndarray:
    """Cumulative transient analyses of each history row: ``rows[k][key]``
    (``key`` default: the first of :data:`ANALYSIS_KEYS` the rows have), or
    the iteration number ``iter`` (+1) if they have none."""
    if key is None:
        key = next((k for k in ANALYSIS_KEYS if k in rows[0]), None)
    if key is None:
        return np.array([r["iter"] for r in rows], float) + 1
    return np.array([r[key] for r in rows], float)


def plot_convergence(path, histories, y="objective", x=None, benchmarks=None, best_so_far=False,
                     logy=False, ylabel=None, title=None, size=(7, 4), feasible_tol: float = 1e-6) -> str:
    """Objective against cumulative transient analyses, one line per optimiser;
    write a PNG and return its path.

    ``histories``: one history (a list of row dicts with ``iter``,
    ``objective``, ...) or ``{optimiser name: history}``; ``x``: the row key of
    the analysis count (see :func:`analysis_counts`); ``benchmarks``:
    ``{name: objective}`` drawn as horizontal lines; ``best_so_far``: plot the
    running best, ``"min"`` (or True) or ``"max"`` (for a genetic algorithm's
    noisy generations). Iterates whose ``max_violation`` exceeds ``feasible_tol``
    are marked with open red circles; a history that goes back to ``construct``
    rows (a new pass from the start) is drawn in separate segments. ``logy``: a log axis; when every value is
    negative (a maximised quantity) the axis shows ``-y``.
    """
    if not isinstance(histories, dict):
        histories = {"": histories}
    fig, ax = _figure(size)
    values = [r[y] for rows in histories.values() for r in rows] + list((benchmarks or {}).values())
    flip = logy and values and all(v < 0 for v in values)
    sign = -1.0 if flip else 1.0
    marked = False
    for name, rows in histories.items():
        if not rows:
            continue
        f = np.array([r[y] for r in rows], float)
        if best_so_far:
            f = (np.maximum if best_so_far == "max" else np.minimum).accumulate(f)
        n = analysis_counts(rows, x)
        # a run that starts again from its start design (the discrete search's second pass: its
        # rows go back to "construct") is drawn as a new segment, not joined to the last one
        status = [r.get("status", "") for r in rows]
        cut = [k for k in range(1, len(rows)) if status[k] == "construct" and status[k - 1] != "construct"]
        colour = None
        for a, b in zip([0] + cut, cut + [len(rows)]):
            line, = ax.plot(n[a:b], sign * f[a:b], marker="o", ms=3, color=colour,
                            label=(name or None) if colour is None else None)
            colour = line.get_color()
        bad = np.array([r.get("max_violation", 0.0) > feasible_tol for r in rows])
        if bad.any():
            ax.plot(n[bad], sign * f[bad], ls="none", marker="o", ms=7, mfc="none", mec="red",
                    label=None if marked else "infeasible iterate")
            marked = True
    for k, (name, v) in enumerate((benchmarks or {}).items()):
        ax.axhline(sign * v, color=f"C{k + len(histories)}", ls=":", lw=1.2, label=name)
    first = next((rows[0] for rows in histories.values() if rows), {})
    counted = x in ANALYSIS_KEYS or (x is None and any(k in first for k in ANALYSIS_KEYS))
    ax.set_xlabel("transient analyses (cumulative)" if counted else x or "iteration")
    ax.set_ylabel(("-" if flip else "") + (ylabel or y))
    if logy and all(sign * v > 0 for v in values):
        ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return _save(fig, path)
