"""Regenerate the tables and figures of docs/physics.md (issue 7) in one command:

    .venv/bin/python benchmarks/physics_tables.py [--doc docs/physics.md] [--figures docs/figures]
                                                  [--json FILE]

Every table of docs/physics.md sits between ``<!-- table:NAME -->`` and
``<!-- /table:NAME -->`` markers and is rewritten in place; the prose around
them is not touched. Figures are PNG files in ``--figures``. All runs use
velocity Verlet at its default dt (5e-8 s). Takes a few minutes.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time

import numpy as np

from topopt_gran.analysis.collision_model import collision_model
from topopt_gran.analysis.equipartition import run_equipartition
from topopt_gran.studies.independence import check_prescription, independence_study, line_run
from topopt_gran.analysis.partition import TimedGroupEnergy
from topopt_gran.analysis.solitary import adjacent_pulse, chain_pulse
from topopt_gran.io.files import to_jsonable as _jsonable
from topopt_gran.model.problem import build_problem
from topopt_gran.solve.simulate import simulate

MATERIALS = ("tc", "steel", "brass", "ptfe")
CHAINS = ("reflected", "transmitted", "up", "adjacent", "bottom")
INTEGRATOR = "verlet"


def run_with_extra(prob, extra):
    per = prob.observers()
    flat = [o for g in per for o in g]
    run = simulate(prob.scene, prob.t_end, INTEGRATOR, observers=flat + list(extra))
    out = {**run.summary(), **prob.analyse(run, per)}
    return out, [o.result() for o in extra]


def fmt(x, nd=4):
    if x is None:
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.{nd}f}"


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# --- studies ----------------------------------------------------------------------------
def partition_study():
    res, series = {}, {}
    for mat in MATERIALS:
        prob = build_problem("single_intruder", {"intruder": mat})
        obs = TimedGroupEnergy({"intruder": prob.scene.group("intruder")}, sample_dt=1e-6)
        out, (ge,) = run_with_extra(prob, [obs])
        res[mat] = out
        series[mat] = (ge["t"], ge["intruder"] / prob.scene.input_energy())
    return res, series


def two_intruder_study():
    out = {}
    for name, params in (("diagonal", {"layout": "diagonal"}),
                         ("line, spacing 10", {"layout": "line", "spacing": 10})):
        prob = build_problem("two_intruders", params)
        o, _ = run_with_extra(prob, [])
        out[name] = o
    return out


def calibrate_damping(target: float, layout: str = "monomer", lo: float = 5.0, hi: float = 80.0, iters: int = 5):
    """lambda (kg/s, on the intruders) with which the 1.5-D model's leakage equals ``target``
    (regula falsi in log lambda)."""
    f = lambda lam: run_equipartition(layout, "x", damping=lam)["leakage"] - target  # noqa: E731
    a, b = math.log(lo), math.log(hi)
    fa, fb = f(lo), f(hi)
    if fa * fb > 0:
        return (lo if abs(fa) < abs(fb) else hi), []
    hist = [(lo, fa), (hi, fb)]
    for _ in range(iters):
        c = b - fb * (b - a) / (fb - fa)
        fc = f(math.exp(c))
        hist.append((math.exp(c), fc))
        if abs(fc) < 2e-3:
            break
        if fa * fc < 0:
            b, fb = c, fc
            fa *= 0.5  # Illinois step
        else:
            a, fa = c, fc
            fb *= 0.5
    return math.exp(c), hist


def equipartition_study():
    runs = {}
    for lay in ("monomer", "dimer"):
        runs[(lay, "2-D")] = run_equipartition(lay, "xy")
        runs[(lay, "1.5-D")] = run_equipartition(lay, "x")
    lam, hist = calibrate_damping(runs[("monomer", "2-D")]["leakage"])
    for lay in ("monomer", "dimer"):
        runs[(lay, "1.5-D damped")] = run_equipartition(lay, "x", damping=lam)
    return runs, lam, hist


# --- figures ----------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_intruder_energy(series, t_m, path):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for mat, (t, e) in series.items():
        ax.semilogy(t * 1e3, np.maximum(e, 1e-8), label=mat)
    ax.axvline(t_m * 1e3, color="k", lw=0.8, ls="--")
    ax.text(t_m * 1e3, 2e-2, " t_m", fontsize=8)
    ax.set_xlabel("t (ms)")
    ax.set_ylabel("intruder energy / input")
    ax.set_ylim(1e-7, 0.1)
    ax.legend()
    ax.set_title("single_intruder: energy held by the intruder")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig_equipartition(runs, path):
    plt = _plt()
    variants = ("2-D", "1.5-D", "1.5-D damped")
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex=True, sharey=True)
    for i, lay in enumerate(("monomer", "dimer")):
        for j, var in enumerate(variants):
            o, ax = runs[(lay, var)], axes[i, j]
            ex, ot = np.array(o["amplitude_excited"]), np.array(o["amplitude_other"])
            ax.plot(ex, "o-", ms=3, label="excited row")
            ax.plot(ot, "s-", ms=3, label="other row")
            if o["equal_after"] is not None:
                ax.axvline(o["equal_after"], color="k", lw=0.8, ls="--")
            ax.set_title(f"{lay}, {var}: equal_after = {o['equal_after']}", fontsize=9)
            if i == 1:
                ax.set_xlabel("bead")
            if j == 0:
                ax.set_ylabel("leading-pulse v_x (m/s)")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig_solitary(chain, adj, path):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, (name, r) in zip(axes, (("chain_1d (contact %d)" % (chain["contacts"][0] + chain["ref_contact"]), chain),
                                    ("adjacent chain after a TC intruder", adj))):
        x = r["profile_t"] * r["speed"] / (2 * 9.52e-3)
        ax.plot(x, r["profile_sim"], ".", ms=2, label="simulation")
        ax.plot(x, r["profile_theory"], "-", label="Nesterenko cos^4")
        ax.set_xlabel("V (t - t_peak) / a  (bead diameters)")
        ax.set_title(f"{name}: V = {r['speed']:.0f} m/s", fontsize=9)
    axes[0].set_ylabel("delta / delta_max")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig_independence(ind, path):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    sp = [r["spacing"] for r in ind["rows"]]
    dev = [100 * r["rel_dev"] for r in ind["rows"]]
    ax.plot(sp, dev, "o-")
    ax.axhline(100 * ind["tol"], color="k", lw=0.8, ls="--")
    ax.axhline(-100 * ind["tol"], color="k", lw=0.8, ls="--")
    ax.set_xlabel("spacing (interstices)")
    ax.set_ylabel("T12 / T1^2 - 1 (%)")
    ax.set_title("two TC intruders in a line")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- tables -----------------------------------------------------------------------------
def partition_table(single, two):
    rows = []
    for mat in MATERIALS:
        o = single[mat]
        p = o["partition"]
        rows.append([f"single, {mat}"] + [fmt(p[c]) for c in CHAINS] + ["-", "-", fmt(p["other"]),
                    fmt(o["partition_deflected"]), f"{o['partition_balance']:.1e}", f"{o['partition_settled']:.1e}"])
    for name, o in two.items():
        p = o["partition"]
        extra2 = [fmt(p.get("adjacent2")), fmt(p.get("bottom2"))]
        if name.startswith("line"):
            extra2 = [f"up2 {fmt(p['up2'])}", f"bottom2 {fmt(p['bottom2'])}, between {fmt(p['between'])}"]
        rows.append([f"two, {name}"] + [fmt(p.get(c)) for c in CHAINS] + extra2 + [
            fmt(p["other"]), fmt(o["partition_deflected"]), f"{o['partition_balance']:.1e}",
            f"{o['partition_settled']:.1e}"])
    return table(["scene"] + list(CHAINS) + ["adjacent2", "bottom2", "other", "deflected", "balance", "settled"], rows)


def collision_table(single):
    rows = []
    for mat in MATERIALS:
        cm = collision_model(mat)["fractions"]
        p = single[mat]["partition"]
        rows.append([mat] + [f"{cm[c]:.4f} / {p[c]:.4f}" for c in CHAINS]
                    + [f"{cm['deflected']:.4f} / {single[mat]['partition_deflected']:.4f}"])
    return table(["intruder"] + [f"{c} (model / sim)" for c in CHAINS] + ["deflected (model / sim)"], rows)


def localisation_table(single):
    rows = []
    for mat in MATERIALS:
        tr = single[mat]["partition_tracked"]["intruder"]
        rows.append([mat, fmt(tr["peak"]), f"{tr['late_mean']:.2e}", f"{tr['late_min']:.2e}",
                     fmt(tr["late_mean"] / tr["peak"], 3)])
    return table(["intruder", "peak energy", "mean over [t_m, t_end]", "min over [t_m, t_end]", "late mean / peak"], rows)


def independence_table(ind):
    rows = [[r["spacing"], fmt(r["T12"]), fmt(r["product"]), f"{100 * r['rel_dev']:+.2f} %",
             "yes" if abs(r["rel_dev"]) <= ind["tol"] else "no"] for r in ind["rows"]]
    return table(["spacing", "T12 (sim)", "T1^2", "T12/T1^2 - 1", f"within {100 * ind['tol']:.0f} %"], rows)


def prescription_table(checks):
    rows = []
    for c in checks:
        N = c["N"]
        rows.append([c["alpha"], fmt(c["s"]), N, c["spacing"],
                     " / ".join(f"{c['predicted'][n]:.4f}" for n in sorted(c["predicted"])),
                     " / ".join(f"{c['simulated'][n]:.4f}" for n in sorted(c["simulated"])),
                     "yes" if c["holds"] else "no"])
    return table(["alpha", "s = 1 - T1", "N", "spacing", "(1-s)^n, n = N-1 / N", "simulated, n = N-1 / N",
                  "N suffices, N-1 not"], rows)


def equipartition_table(runs, lam):
    rows = []
    for (lay, var), o in runs.items():
        rows.append([lay, var + (f" (lambda = {lam:.1f} kg/s)" if "damped" in var else ""),
                     fmt(o["equal_after"]), fmt(o["equal_after_flux"]), fmt(o["leakage"], 3),
                     fmt(o["transverse_max"], 3), fmt(o["amplitude_excited"][36], 4),
                     fmt(o["amplitude_other"][36], 4), f"{o['wall_time_s']:.1f}"])
    return table(["layout", "model", "equal_after", "equal_after_flux", "leakage", "transverse_max",
                  "a_ex(36) m/s", "a_ot(36) m/s", "wall s"], rows)


def solitary_table(chain, adj):
    rows = []
    for name, r in (("chain_1d, v0 = 0.2", chain), ("single_intruder tc: transmitted", adj["transmitted"]),
                    ("single_intruder tc: adjacent", adj["adjacent"])):
        rows.append([name, f"{r['peak_compression'] * 1e6:.3f}", f"{r['speed']:.1f}", f"{r['speed_theory']:.1f}",
                     fmt(r["speed_ratio"], 4), fmt(r["fwhm_beads"], 3), fmt(r["fwhm_theory_beads"], 3),
                     fmt(r["shape_error"], 3), fmt(r["tail_max"], 3)])
    return table(["pulse", "delta_m (um)", "V sim (m/s)", "V(xi_m) (m/s)", "ratio", "FWHM (beads)",
                  "FWHM theory", "shape error", "tail max"], rows)


def replace_tables(doc_path, tables):
    text = open(doc_path).read()
    for name, body in tables.items():
        pat = re.compile(rf"(<!-- table:{re.escape(name)} -->).*?(<!-- /table:{re.escape(name)} -->)", re.S)
        if not pat.search(text):
            print(f"warning: no marker for table {name!r} in {doc_path}", file=sys.stderr)
            continue
        text = pat.sub(lambda m: m.group(1) + "\n" + body + "\n" + m.group(2), text)
    tmp = doc_path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, doc_path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--doc", default=os.path.join("docs", "physics.md"))
    ap.add_argument("--figures", default=os.path.join("docs", "figures"))
    ap.add_argument("--json", default=None, help="also dump all numbers to this JSON file")
    args = ap.parse_args(argv)
    os.makedirs(args.figures, exist_ok=True)
    t0 = time.perf_counter()

    single, series = partition_study()
    two = two_intruder_study()
    print(f"partitions done ({time.perf_counter() - t0:.0f} s)", flush=True)
    ind = independence_study((1, 2, 3, 4, 6, 8, 10, 12, 14))
    T1 = ind["T1"]
    checks = [check_prescription(a, spacing=8, T1=T1) for a in (0.5, 0.3)]
    print(f"independence done ({time.perf_counter() - t0:.0f} s)", flush=True)
    runs, lam, hist = equipartition_study()
    print(f"equipartition done ({time.perf_counter() - t0:.0f} s)", flush=True)
    chain, adj = chain_pulse(), adjacent_pulse("tc")

    fig_intruder_energy(series, single["ptfe"]["partition_time"], os.path.join(args.figures, "intruder_energy.png"))
    fig_equipartition(runs, os.path.join(args.figures, "equipartition_amplitudes.png"))
    fig_solitary(chain, adj["adjacent"], os.path.join(args.figures, "solitary_profile.png"))
    fig_independence(ind, os.path.join(args.figures, "independence.png"))

    tables = {
        "partition": partition_table(single, two),
        "collision": collision_table(single),
        "localisation": localisation_table(single),
        "independence": independence_table(ind) + f"\n\nT1 (one TC intruder) = {T1:.4f}; independence spacing "
                        f"(tolerance {100 * ind['tol']:.0f} %): {ind['independent_spacing']}",
        "prescription": prescription_table(checks),
        "equipartition": equipartition_table(runs, lam),
        "damping": table(["lambda (kg/s)", "leakage - target"], [[f"{a:.2f}", f"{b:+.4f}"] for a, b in hist]),
        "solitary": solitary_table(chain, adj),
    }
    replace_tables(args.doc, tables)
    if args.json:
        dump = {"single": single, "two": two, "independence": ind, "prescription": checks,
                "equipartition": {f"{k[0]}/{k[1]}": v for k, v in runs.items()}, "damping_lambda": lam,
                "solitary": {"chain": chain, "adjacent": adj}}
        with open(args.json, "w") as fh:
            json.dump(_jsonable(dump), fh, indent=1)
    print(f"done in {time.perf_counter() - t0:.0f} s: {args.doc}, figures in {args.figures}")


if __name__ == "__main__":
    main()
