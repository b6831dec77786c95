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
                     logy=False, ylabel=None, title=None, size=(7, 4)) -> str:
    """Objective against cumulative transient analyses, one line per optimiser;
    write a PNG and return its path.

    ``histories``: one history (a list of row dicts with ``iter``,
    ``objective``, ...) or ``{optimiser name: history}``; ``x``: the row key of
    the analysis count (see :func:`analysis_counts`); ``benchmarks``:
    ``{name: objective}`` drawn as horizontal lines; ``best_so_far``: plot the
    running best, ``"min"`` (or True) or ``"max"`` (for a genetic algorithm's
    noisy generations).
    """
    if not isinstance(histories, dict):
        histories = {"": histories}
    fig, ax = _figure(size)
    for name, rows in histories.items():
        if not rows:
            continue
        f = np.array([r[y] for r in rows], float)
        if best_so_far:
            f = (np.maximum if best_so_far == "max" else np.minimum).accumulate(f)
        ax.plot(analysis_counts(rows, x), f, marker="o", ms=3, label=name or None)
    for k, (name, v) in enumerate((benchmarks or {}).items()):
        ax.axhline(v, color=f"C{k + len(histories)}", ls=":", lw=1.2, label=name)
    first = next((rows[0] for rows in histories.values() if rows), {})
    counted = x in ANALYSIS_KEYS or (x is None and any(k in first for k in ANALYSIS_KEYS))
    ax.set_xlabel("transient analyses (cumulative)" if counted else x or "iteration")
    ax.set_ylabel(ylabel or y)
    if logy:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    if title:
        ax.set_title(title)
    return _save(fig, path)
