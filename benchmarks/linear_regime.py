"""The linear regime of precompressed chains: the tables and pictures of docs/precompression.md and docs/problems/.

    MPLBACKEND=Agg .venv/bin/python benchmarks/linear_regime.py [--img docs/problems/img]

Prints (1) the band edges of ``diatomic_chain`` (defaults: 100 cells, m2/m1 = 2, F0 = 10 N) from the
finite chain's eigenfrequencies, the Bloch cell and the closed forms, and its transmission
contrast (and that of a 20-cell chain); (2) ``chain_precompressed`` (60 beads, F0 = 1 N) struck at three speeds: the measured
solitary-wave speed against Nesterenko's with precompression, and ``c0``. Writes
``diatomic_chain.png`` (dispersion and transmission) and ``chain_precompressed.png`` (speed
against the force ratio) into ``--img``. About 20 s.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from topopt_gran.analysis.linear_chains import nesterenko_precompressed_speed
from topopt_gran.model.problem import build_problem
from topopt_gran.studies.forward import run_problem

SPEEDS = (0.01, 0.05, 0.2)  # m/s: f_r about 3.6, 20 and 107 at F0 = 1 N
SHORT = 20  # cells of the chain whose transmission spectrum is drawn (100 cells attenuate by 1e-25)


def diatomic(img: Path) -> None:
    problem = build_problem("diatomic_chain", {})
    out = problem.analyse(None, problem.observers())
    edges = out["band_edges"]
    print(f"diatomic_chain {problem.params}")
    print("| edge | closed form (Hz) | finite chain (Hz) | rel. diff. | Bloch cell (Hz) | rel. diff. |")
    print("|---|---|---|---|---|---|")
    for key, closed in edges["closed_form"].items():
        fin, bl = edges["finite_chain"][key], edges["bloch"][key]
        print(f"| {key} | {closed:.2f} | {fin:.2f} | {fin / closed - 1:+.2e} | {bl:.2f} | {bl / closed - 1:+.1e} |")
    print(f"edge modes (Hz): {', '.join(f'{f:.1f}' for f in edges['edge_modes_hz'])}; k = {edges['k']:.6g} N/m")
    print(f"transmission: passband median {out['transmission_pass']:.3g}, middle half of the gap max "
          f"{out['transmission_gap']:.3g}, contrast {out['transmission_contrast']:.3g}")
    short = build_problem("diatomic_chain", {"n_cells": SHORT})
    spectrum = short.analyse(None, short.observers())
    print(f"transmission, {SHORT} cells: passband median {spectrum['transmission_pass']:.3g}, middle half of the "
          f"gap max {spectrum['transmission_gap']:.3g}, contrast {spectrum['transmission_contrast']:.3g}")
    _plot_diatomic(img / "diatomic_chain.png", out, spectrum["transmission"])


def _plot_diatomic(path: Path, out: dict, T: dict) -> None:
    import matplotlib.pyplot as plt

    edges = out["band_edges"]["closed_form"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    q, hz = np.array(out["dispersion"]["q"]), np.array(out["dispersion"]["hz"]) / 1e3
    ax1.plot(q / q[-1], hz[:, 0], "C0", label="acoustic (Bloch cell)")
    ax1.plot(q / q[-1], hz[:, 1], "C1", label="optical (Bloch cell)")
    ax1.set_xlabel("q L / pi")
    ax1.set_ylabel("frequency (kHz)")
    ax2.semilogx(T["ratio"], np.array(T["hz"]) / 1e3, "k", lw=0.8)
    ax2.set_xlabel(f"transmission |U_last / U_first|, {SHORT} cells, zeta = {T['zeta']:g}")
    for ax in (ax1, ax2):
        ax.axhspan(edges["acoustic_top"] / 1e3, edges["optical_bottom"] / 1e3, color="0.9", label="gap (closed form)")
        ax.axhline(edges["optical_top"] / 1e3, color="0.6", ls="--", lw=0.8)
    ax1.legend(loc="lower right", fontsize=8)
    p = out.get("band_edges", {})
    fig.suptitle(f"diatomic chain, m2/m1 = {p['masses'][1] / p['masses'][0]:.3g}, k = {p['k']:.3g} N/m")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def solitary(img: Path) -> None:
    rows = []
    print("\nchain_precompressed, 60 beads, F0 = 1 N, verlet, dt = 2e-7 s; beads 15 to 45")
    print("| v0 (m/s) | F_m (N) | f_r | measured (m/s) | Nesterenko (m/s) | ratio | c0 (m/s) |")
    print("|---|---|---|---|---|---|---|")
    for v0 in SPEEDS:
        problem = build_problem("chain_precompressed", {"v0": v0})
        out = run_problem(problem, integrator="verlet", dt=2e-7)
        rows.append(out)
        print(f"| {v0} | {out['peak_force']:.3f} | {out['force_ratio']:.2f} | {out['wave_speed']:.2f} | "
              f"{out['nesterenko_precompressed_speed']:.2f} | {out['speed_ratio']:.4f} | {out['sound_speed']:.2f} |")
    _plot_solitary(img / "chain_precompressed.png", rows, problem)


def _plot_solitary(path: Path, rows: list, problem) -> None:
    import matplotlib.pyplot as plt

    p, F0 = problem.scene.props, problem.params["F0"]
    c0 = rows[0]["sound_speed"]
    f = np.logspace(1e-3, 3, 200)
    V = [nesterenko_precompressed_speed(p.E[0], p.nu[0], p.rho[0], p.R[0], F0, F0 * x) for x in f]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogx(f, np.array(V) / c0, "C0", label="Nesterenko with precompression")
    ax.semilogx(f, math.sqrt(8.0 / 15.0) * f ** (1.0 / 6.0), "C0:", label="uncompressed limit 0.6802 ... F_m^(1/6)")
    ax.semilogx([r["force_ratio"] for r in rows], [r["wave_speed"] / c0 for r in rows], "ko",
                label="measured (60 beads, F0 = 1 N)")
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("f_r = F_m / F0")
    ax.set_ylabel("V / c0")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--img", default="docs/problems/img", help="where the pictures go (default docs/problems/img)")
    args = parser.parse_args()
    img = Path(args.img)
    img.mkdir(parents=True, exist_ok=True)
    diatomic(img)
    solitary(img)


if __name__ == "__main__":
    main()
