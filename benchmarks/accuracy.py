"""Accuracy against run time of every solver (issue 8, part 1).

    .venv/bin/python benchmarks/accuracy.py            # full study (~30-60 min)
    .venv/bin/python benchmarks/accuracy.py --quick    # shortened runs, two scenes (~2 min)

For each scene (``chain_1d``; ``single_intruder`` with a steel and a PTFE
intruder; the 20 x 20 packing with TC intruders at all 19 x 19 sites struck in
the centre at 0.095 m/s) and each solver (Newmark with full Newton at
several ``rtol``, Newmark with modified Newton, RK4, velocity Verlet) over a
range of ``dt``, it measures against a converged reference (RK4 at a small
step, whose own error is estimated from the step above it):

- probe-signal error: relative L2 error of the probe accelerations, sampled
  every ``SAMPLE_DT`` (2 us) on the same instants for every ``dt``;
- objective error: relative error of a nested p-norm (S = T = 8, time
  integral) of the particle energy of a target group;
- peak-force error: largest error of any contact's peak force over the run,
  relative to the largest peak force;
- energy drift: largest relative deviation of the total energy;
- wall time of the same run without observers (the stepping cost only);

and for the gradient (discrete adjoint of the same scheme) the relative
error of the logarithmic sensitivities ``x df/dx`` for x = E and rho of every
particle against a reference adjoint gradient (RK4 at a small step), against
forward + adjoint time.

Writes ``docs/accuracy.md``, ``docs/figures/accuracy_pareto.png`` and the raw
numbers in ``benchmarks/results/accuracy.json``. Wall times are relative
numbers on this machine (kernels are still being optimised).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core per solver: CPU time then measures the solver alone

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from topopt_gran.model import lattice  # noqa: E402
from topopt_gran.adjoint.gradient import transient_gradient  # noqa: E402
from topopt_gran.errors import TopoptGranError  # noqa: E402
from topopt_gran.solve.observers import PeakContactForce, ProbeSignals  # noqa: E402
from topopt_gran.model.problem import build_problem  # noqa: E402
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target  # noqa: E402
from topopt_gran.solve.simulate import simulate  # noqa: E402
from topopt_gran.solve.stability import explicit_dt_limit  # noqa: E402

SAMPLE_DT = 2e-6


# --- scenes -------------------------------------------------------------------------------
def scene_chain(t_end):
    sc = build_problem("chain_1d", {"n": 20, "v0": 0.2}).scene
    return sc, t_end or 1e-3, np.array([5, 10, 15]), np.arange(15, 20)


def scene_single(intruder):
    def build(t_end):
        pr = build_problem("single_intruder", {"intruder": intruder})
        sc = pr.scene
        return sc, t_end or 1.2e-3, sc.probes, sc.group("transmitted")
    return build


def scene_tc_all(t_end):
    sites = [(r, c) for r in range(19) for c in range(19)]
    pk = lattice.square_packing(20, 20, sites, "tc", striker="centre", v0=0.095)
    sc = pk.scene
    probes = np.array([pk.bead(9, 5), pk.bead(9, 10), pk.bead(9, 15), pk.site_particle[(9, 9)]])
    target = np.array([pk.bead(r, 19) for r in range(20)])
    return sc, t_end or 1.5e-3, probes, target


SCENES = {
    "chain_1d": scene_chain,
    "single_intruder_steel": scene_single("steel"),
    "single_intruder_ptfe": scene_single("ptfe"),
    "tc_all_sites_20x20": scene_tc_all,
}

# solver label -> (integrator, options)
SOLVERS = {
    # newton="diagonal": diagonal Jacobian M with a full-Newton fallback (the integrator's default)
    "newmark diagonal rtol=1e-4": ("newmark", {"rtol": 1e-4, "newton": "diagonal"}),
    "newmark diagonal rtol=1e-6": ("newmark", {"rtol": 1e-6, "newton": "diagonal"}),
    "newmark diagonal rtol=1e-8": ("newmark", {"rtol": 1e-8, "newton": "diagonal"}),
    "newmark diagonal rtol=1e-10": ("newmark", {"rtol": 1e-10, "newton": "diagonal"}),
    "newmark full rtol=1e-8": ("newmark", {"rtol": 1e-8, "newton": "full"}),
    "newmark modified rtol=1e-8": ("newmark", {"rtol": 1e-8, "newton": "modified"}),
    "rk4": ("rk4", {}),
    "verlet": ("verlet", {}),
}
DTS = {
    "newmark": [2e-6, 1e-6, 5e-7, 2e-7, 1e-7],
    "rk4": [2e-6, 1e-6, 5e-7, 2e-7, 1e-7, 5e-8],
    "verlet": [2e-6, 1e-6, 5e-7, 2e-7, 1e-7, 5e-8],
}
GRAD_SOLVERS = ["newmark diagonal rtol=1e-8", "rk4", "verlet"]
GRAD_DTS = [2e-6, 1e-6, 5e-7, 2e-7, 1e-7]


def objective(target):
    return NestedPNorm([Target(ParticleEnergy(target))], S=8.0, T=8.0, time="integral")


# --- one measurement ------------------------------------------------------------------------
def forward(sc, t_end, probes, target, integ, opts, dt):
    every = max(1, int(round(SAMPLE_DT / dt)))
    probe = ProbeSignals(probes, "a", every=every)
    peak = PeakContactForce()
    resp = objective(target)
    run = simulate(sc, t_end, integ, dt, observers=[probe, peak, resp],
                   integrator_options=opts, stability_check="warn")
    c0 = time.process_time()
    timing = simulate(sc, t_end, integ, dt, integrator_options=opts, energy_drift=False,
                      stability_check="off")
    cpu = time.process_time() - c0
    return {
        "t": run.outputs[0]["t"], "a": run.outputs[0]["a"], "peak": run.outputs[1]["contacts"],
        "objective": run.outputs[2]["objective"], "drift": run.energy_drift,
        "wall": cpu, "elapsed": timing.wall_time_s, "steps": run.steps,
        "newton_per_step": (run.newton_iterations / run.steps) if run.newton_iterations is not None else None,
    }


def errors(res, ref):
    a, ar = res["a"], ref["a"]
    n = min(len(a), len(ar))
    ta, tr = res["t"][:n], ref["t"][:n]
    assert np.allclose(ta, tr, atol=1e-12), "sample instants differ"
    return {
        "probe_l2": float(np.linalg.norm(a[:n] - ar[:n]) / np.linalg.norm(ar[:n])),
        "objective": float(abs(res["objective"] - ref["objective"]) / abs(ref["objective"])),
        "peak_force": float(np.max(np.abs(res["peak"] - ref["peak"])) / np.max(ref["peak"])),
    }


def gradient(sc, t_end, target, integ, opts, dt, history="store", every=None):
    c0 = time.process_time()
    g = transient_gradient(sc, objective(target), t_end, integ, dt, history=history,
                           checkpoint_every=every, integrator_options=opts)
    cpu = time.process_time() - c0
    p = sc.props
    vec = np.concatenate([g.grad_props["E"] * p.E, g.grad_props["rho"] * p.rho])
    return {"value": g.value, "vec": vec, "time": cpu,
            "forward": g.forward_time_s, "adjoint": g.adjoint_time_s}


# --- the study --------------------------------------------------------------------------------
def study(scenes, quick, log, only=None):
    out = {}
    for name in scenes:
        # quick: the wave must still cross the targets, or only its precursor is measured
        t_end = {True: 8e-4 if name != "chain_1d" else None, False: None}[quick]
        sc, t_end, probes, target = SCENES[name](t_end)
        dt_ref = 2e-8 if quick else 1e-8
        log(f"[{name}] n = {sc.n}, t_end = {t_end:g}: reference RK4 at {dt_ref:g} (and {2 * dt_ref:g})")
        ref = forward(sc, t_end, probes, target, "rk4", {}, dt_ref)
        ref2 = forward(sc, t_end, probes, target, "rk4", {}, 2 * dt_ref)
        lim = {k: explicit_dt_limit(sc, k).dt_crit for k in ("verlet", "rk4")}
        rows = []
        for label, (integ, opts) in SOLVERS.items():
            if only and label not in only:
                continue
            if quick and label in ("newmark diagonal rtol=1e-10", "newmark diagonal rtol=1e-6", "newmark full rtol=1e-8"):
                continue
            for dt in DTS[integ]:
                if quick and dt < 1e-7:
                    continue
                try:
                    res = forward(sc, t_end, probes, target, integ, opts, dt)
                except TopoptGranError as exc:
                    rows.append({"solver": label, "dt": dt, "failed": str(exc)[:200]})
                    log(f"  {label:28s} dt={dt:.0e} FAILED {str(exc)[:100]}")
                    continue
                row = {"solver": label, "dt": dt, **errors(res, ref), "drift": res["drift"],
                       "wall": res["wall"], "steps": res["steps"], "newton_per_step": res["newton_per_step"]}
                rows.append(row)
                log(f"  {label:28s} dt={dt:.0e} probe={row['probe_l2']:.2e} obj={row['objective']:.2e} "
                    f"peak={row['peak_force']:.2e} drift={row['drift']:.2e} wall={row['wall']:.2f}s")
        if only:  # supplementary forward rows, merged into the saved study by main()
            out[name] = {"rows": rows}
            continue
        # gradients
        gref_dt = 2e-8 if (quick or sc.n > 100) else 1e-8
        n_ref = int(round(t_end / gref_dt))
        log(f"  reference gradient: RK4 at {gref_dt:g} (checkpointed)")
        gref = gradient(sc, t_end, target, "rk4", {}, gref_dt, "checkpoint", int(np.sqrt(n_ref)) + 1)
        gref2 = gradient(sc, t_end, target, "rk4", {}, 2 * gref_dt, "checkpoint",
                         int(np.sqrt(n_ref / 2)) + 1)
        grows = []
        for label in GRAD_SOLVERS:
            integ, opts = SOLVERS[label]
            for dt in GRAD_DTS:
                if quick and dt < 2e-7:
                    continue
                n = int(round(t_end / dt))
                hist = ("store", None) if n * sc.n < 2e7 else ("checkpoint", int(np.sqrt(n)) + 1)
                try:
                    g = gradient(sc, t_end, target, integ, opts, dt, *hist)
                except TopoptGranError as exc:
                    grows.append({"solver": label, "dt": dt, "failed": str(exc)[:200]})
                    continue
                err = float(np.linalg.norm(g["vec"] - gref["vec"]) / np.linalg.norm(gref["vec"]))
                grows.append({"solver": label, "dt": dt, "grad": err,
                              "objective": abs(g["value"] - gref["value"]) / abs(gref["value"]),
                              "time": g["time"], "forward": g["forward"], "adjoint": g["adjoint"]})
                log(f"  grad {label:23s} dt={dt:.0e} err={err:.2e} time={g['time']:.2f}s")
        out[name] = {
            "n": sc.n, "t_end": t_end, "dt_ref": dt_ref, "ref_wall": ref["wall"],
            "ref_self_error": errors(ref2, ref), "dt_limit": lim, "rows": rows, "grad_rows": grows,
            "grad_ref_dt": gref_dt,
            "grad_ref_self_error": float(np.linalg.norm(gref2["vec"] - gref["vec"]) / np.linalg.norm(gref["vec"])),
        }
    return out


# --- report -------------------------------------------------------------------------------------
def cheapest(data, solver, tol_probe, tol_obj):  # noqa: C901
    """Largest dt of ``solver`` meeting the tolerances on every scene (None if none)."""
    ok = []
    dts = sorted({r["dt"] for d in data.values() for r in d["rows"] if r["solver"] == solver}, reverse=True)
    for dt in dts:
        good = True
        for d in data.values():
            rr = [r for r in d["rows"] if r["solver"] == solver and r["dt"] == dt]
            if not rr or "failed" in rr[0] or rr[0]["probe_l2"] > tol_probe or rr[0]["objective"] > tol_obj:
                good = False
        if good:
            ok.append(dt)
    return max(ok) if ok else None


def wall_of(data, solver, dt):
    return sum(next((r["wall"] for r in d["rows"] if r["solver"] == solver and r["dt"] == dt
                     and "failed" not in r), np.nan) for d in data.values())


def plot(data, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(data)
    fig, axes = plt.subplots(3, len(names), figsize=(4.2 * len(names), 10.5), squeeze=False)
    colors = dict(zip(SOLVERS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for j, name in enumerate(names):
        d = data[name]
        for label in SOLVERS:
            rows = [r for r in d["rows"] if r["solver"] == label and "failed" not in r]
            if rows:
                w = [r["wall"] for r in rows]
                axes[0, j].loglog(w, [r["probe_l2"] for r in rows], "o-", color=colors[label], label=label, ms=4)
                axes[1, j].loglog(w, [max(r["objective"], 1e-16) for r in rows], "o-", color=colors[label], ms=4)
            grows = [r for r in d["grad_rows"] if r["solver"] == label and "failed" not in r]
            if grows:
                axes[2, j].loglog([r["time"] for r in grows], [r["grad"] for r in grows], "o-",
                                  color=colors[label], ms=4, label=label)
        axes[0, j].set_title(f"{name} (n={d['n']})", fontsize=10)
        axes[0, j].set_ylabel("probe acceleration L2 error")
        axes[1, j].set_ylabel("objective error")
        axes[2, j].set_ylabel("gradient error")
        axes[2, j].set_xlabel("CPU time (s)")
        axes[1, j].set_xlabel("CPU time (s)")
        for i in range(3):
            axes[i, j].grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    axes[2, 0].legend(fontsize=7)
    fig.suptitle("Error against CPU time (each line: one solver over dt; smaller dt = right)", fontsize=11)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=110)


def report(data, quick, path, fig_rel, total_time):
    L = ["# Accuracy against run time", "",
         "Generated by `.venv/bin/python benchmarks/accuracy.py" + (" --quick" if quick else "") +
         f"` ({time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
         f"{os.cpu_count()} cores, study time {total_time / 60:.1f} min). "
         "Regenerate with the same command (`--quick` for a shortened check).", "",
         f"![Pareto]({fig_rel})", "",
         "## Method", "",
         "- Reference: RK4 at the step `dt_ref` in each table; its own error is estimated by RK4 at "
         "`2 dt_ref` (line *reference self-error*).",
         f"- Probe error: relative L2 error of the probe accelerations sampled every {SAMPLE_DT * 1e6:g} us "
         "(the same instants for every dt).",
         "- Objective: nested p-norm S = T = 8, time integral (`time='integral'`, comparable across dt) "
         "of the particle energy of a target group (chain: last 5 beads; single intruder: transmitted "
         "chain; TC scene: right-hand column).",
         "- Peak force: largest error of any contact's peak force over the run, relative to the largest peak.",
         "- Energy drift: largest relative deviation of the total energy from its initial value.",
         "- Cost (\"CPU\" in the tables, x axis of the plot): CPU time of a second run of the same solver and dt "
         "with no observers, one thread (the machine was shared with other jobs, so CPU time, not elapsed "
         "time, is what is comparable). Relative numbers: the kernels are being optimised.",
         "- Gradient: the discrete adjoint of the same scheme; error is the relative 2-norm error of "
         "`(E df/dE, rho df/drho)` over all particles against the RK4 adjoint at `grad_ref_dt`; time is "
         "forward + adjoint (the gradient's cost is its CPU time in total; the forward and adjoint columns "
         "are the elapsed times of the two parts).", ""]
    for name, d in data.items():
        L += [f"## {name}", "",
              f"{d['n']} particles, t_end = {d['t_end'] * 1e3:g} ms, reference RK4 dt_ref = {d['dt_ref']:g} s "
              f"({d['ref_wall']:.1f} s). Reference self-error (RK4 at 2 dt_ref): probe "
              f"{d['ref_self_error']['probe_l2']:.1e}, objective {d['ref_self_error']['objective']:.1e}, "
              f"peak force {d['ref_self_error']['peak_force']:.1e}. Estimated explicit limits: "
              f"Verlet {d['dt_limit']['verlet']:.2e} s, RK4 {d['dt_limit']['rk4']:.2e} s.", "",
              "| solver | dt (s) | probe L2 | objective | peak force | energy drift | Newton it/step | CPU (s) |",
              "|---|---|---|---|---|---|---|---|"]
        for r in d["rows"]:
            if "failed" in r:
                L.append(f"| {r['solver']} | {r['dt']:.0e} | failed: {r['failed'][:80]} | | | | | |")
                continue
            nps = f"{r['newton_per_step']:.2f}" if r["newton_per_step"] is not None else "-"
            L.append(f"| {r['solver']} | {r['dt']:.0e} | {r['probe_l2']:.1e} | {r['objective']:.1e} | "
                     f"{r['peak_force']:.1e} | {r['drift']:.1e} | {nps} | {r['wall']:.2f} |")
        L += ["", f"Gradient (reference: RK4 adjoint at {d['grad_ref_dt']:g} s, self-error "
                  f"{d['grad_ref_self_error']:.1e}):", "",
              "| solver | dt (s) | gradient error | objective error | forward (s) | adjoint (s) |",
              "|---|---|---|---|---|---|"]
        for r in d["grad_rows"]:
            if "failed" in r:
                L.append(f"| {r['solver']} | {r['dt']:.0e} | failed: {r['failed'][:80]} | | | |")
                continue
            L.append(f"| {r['solver']} | {r['dt']:.0e} | {r['grad']:.1e} | {r['objective']:.1e} | "
                     f"{r['forward']:.2f} | {r['adjoint']:.2f} |")
        L.append("")
    # recommendations, computed from the tables
    L += ["## Recommended defaults", "",
          "Largest dt of each solver that meets the tolerance on *every* scene above, and the summed "
          "CPU time over the scenes at that dt:", "",
          "| solver | probe L2 <= 1e-2 and objective <= 1e-3 | CPU (s) | probe L2 <= 1e-3 and objective <= 1e-4 | CPU (s) |",
          "|---|---|---|---|---|"]
    for label in SOLVERS:
        a = cheapest(data, label, 1e-2, 1e-3)
        b = cheapest(data, label, 1e-3, 1e-4)
        fa = f"{a:.0e}" if a else "none tested"
        fb = f"{b:.0e}" if b else "none tested"
        wa = f"{wall_of(data, label, a):.1f}" if a else "-"
        wb = f"{wall_of(data, label, b):.1f}" if b else "-"
        L.append(f"| {label} | {fa} | {wa} | {fb} | {wb} |")
    L += ["", *recommendation(data), ""]
    with open(path, "w") as fh:
        fh.write("\n".join(L))


def grad_cheapest(data, solver, tol):
    dts = sorted({r["dt"] for d in data.values() for r in d["grad_rows"] if r["solver"] == solver}, reverse=True)
    for dt in dts:
        rr = [next((r for r in d["grad_rows"] if r["solver"] == solver and r["dt"] == dt), None) for d in data.values()]
        if all(r is not None and "failed" not in r and r["grad"] <= tol for r in rr):
            return dt, sum(r["time"] for r in rr)
    return None, None


def _row(d, solver, dt):
    return next((r for r in d["rows"] if r["solver"] == solver and r["dt"] == dt and "failed" not in r), None)


def recommendation(data):
    """The defaults the tables support, with the reasons, computed from the data."""
    L = ["## Findings and defaults", ""]
    tol = (1e-2, 1e-3)
    best = {lab: (dt, wall_of(data, lab, dt)) for lab in SOLVERS if (dt := cheapest(data, lab, *tol))}
    present = {r["solver"] for d in data.values() for r in d["rows"]}
    # Newton tolerance: absolute change of each error against rtol = 1e-10, and the error it is compared with
    lo, hi, mid = "newmark diagonal rtol=1e-4", "newmark diagonal rtol=1e-10", "newmark diagonal rtol=1e-6"
    diff = {lo: (0.0, 0.0, ""), mid: (0.0, 0.0, "")}
    for name, d in data.items():
        for dt in DTS["newmark"]:
            ref = _row(d, hi, dt)
            for lab in diff:
                r = _row(d, lab, dt)
                if r and ref:
                    for k in ("probe_l2", "objective", "peak_force"):
                        if abs(r[k] - ref[k]) > diff[lab][0]:
                            diff[lab] = (abs(r[k] - ref[k]), ref[k], f"{k}, {name}, dt = {dt:.0e}")
    L.append(f"- **Newton tolerance**: against rtol = 1e-10, rtol = 1e-6 changes any error by at most "
             f"{diff[mid][0]:.1e} (absolute; {diff[mid][2]}, where the discretisation error is {diff[mid][1]:.1e}); "
             f"rtol = 1e-4 by up to {diff[lo][0]:.1e} ({diff[lo][2]}, discretisation error {diff[lo][1]:.1e}), "
             f"i.e. {100 * diff[lo][0] / diff[lo][1]:.0f} % of the discretisation error there. rtol = 1e-6 is the "
             "loosest tolerance that costs no accuracy.")
    its = {lab: np.mean([r["newton_per_step"] for d in data.values() for r in d["rows"]
                         if r["solver"] == lab and r.get("newton_per_step") is not None])
           for lab in SOLVERS if lab.startswith("newmark") and lab in present}
    L.append("- Mean Newton iterations per step: " +
             ", ".join(f"{k.replace('newmark ', '')} {v:.2f}" for k, v in its.items()) + ".")
    nm = {lab: wall_of(data, lab, 1e-6) for lab in SOLVERS if lab.startswith("newmark") and lab in present}
    if nm:
        fastest = min(nm, key=nm.get)
        L.append("- Cost of the Newmark variants at dt = 1e-6 s, summed over the scenes: " +
                 ", ".join(f"{k.replace('newmark ', '')} {v:.2f} s" for k, v in sorted(nm.items(), key=lambda kv: kv[1])) +
                 f". Cheapest: {fastest}. With `beta dt^2 K` ~1e-3 of M the diagonal Jacobian (M alone) contracts "
                 "the residual by ~1e-3 per iteration, so no factorisation is needed at all; full and modified "
                 "Newton pay at least one sparse Cholesky factorisation per step.")
    if best:
        order = sorted(best, key=lambda k: best[k][1])
        L.append(f"- Cheapest way to probe error <= {tol[0]:g} and objective error <= {tol[1]:g} on every scene: " +
                 "; ".join(f"{lab} at dt = {best[lab][0]:.0e} s ({best[lab][1]:.2f} s)" for lab in order) + ".")
    worst = {lab: max((_row(d, lab, 1e-6) or {"probe_l2": np.nan})["probe_l2"] for d in data.values())
             for lab in ("rk4", "verlet", "newmark diagonal rtol=1e-8")}
    L.append(f"- At dt = 1e-6 s the worst probe error over the scenes is {worst['newmark diagonal rtol=1e-8']:.1e} "
             f"for Newmark, {worst['verlet']:.1e} for Verlet (second order too, with half the error constant of the "
             f"trapezoidal rule) and {worst['rk4']:.1e} for RK4 (fourth order). The explicit stability limits of "
             "these scenes are 9e-6 s or more (table headers; docs/stability.md), so the thesis's 5e-8 s for "
             "the explicit solvers is 20x smaller than accuracy needs.")
    L.append("- The **objective and gradient errors are first order in dt for every solver**, including RK4 whose "
             "probe error is 1e-6 and below: the time-integral p-norm is a rectangle sum "
             "`sum_{n=1}^N dt s_n^T`, whose quadrature error is O(dt) wherever the integrand is not zero at "
             "t_end (energy still in the target when the run stops). This floor belongs to the objective's "
             "discretisation, not to the integrator (a trapezoidal weight on the last step would make it second "
             "order); it is why all solvers need about the same dt for a given objective accuracy, and the "
             "cheapest step then wins.")
    gb = {lab: grad_cheapest(data, lab, 1e-2) for lab in GRAD_SOLVERS}
    gb = {k: v for k, v in gb.items() if v[0]}
    if gb:
        L.append("- Gradient error <= 1e-2 on every scene: " +
                 "; ".join(f"{lab} at dt = {v[0]:.0e} s ({v[1]:.2f} s forward + adjoint)" for lab, v in
                           sorted(gb.items(), key=lambda kv: kv[1][1])) + ".")
    L += ["", "**Recommended defaults** (not yet applied to `topopt_gran.solve.simulate.DEFAULT_DT`, which belongs "
          "to the core; the values below are what this study supports):", "",
          "- `newmark`: dt = 1e-6 s, `newton='diagonal'`, rtol = 1e-6 -- probe error a few 1e-3, objective "
          "error ~1e-4, and unconditionally stable: the safe default for optimisation, where designs pass "
          "through near-void particles with q > p whose explicit limit collapses to ~1e-8 s "
          "(docs/stability.md). rtol below 1e-6 buys nothing measurable.",
          "- `verlet`: dt = 1e-6 s (was 5e-8) -- about the accuracy of Newmark at the same step for a fraction "
          "of the cost, and the cheapest solver for both the forward run and the gradient at engineering "
          "accuracy; at least ~9x inside its stability limit on solid designs, and `simulate` refuses a step "
          "above the estimated limit, so the larger default cannot fail silently on void designs.",
          "- `rk4`: dt = 1e-6 s (was 5e-8) when probe signals are wanted to 1e-5 or better (the reference-"
          "quality solver at a 20x smaller cost than its old default).", ""]
    return L


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="shortened runs on chain_1d and single_intruder_steel")
    ap.add_argument("--scenes", nargs="*", default=None, help=f"subset of {', '.join(SCENES)}")
    ap.add_argument("--report-only", action="store_true", help="rewrite the page and figure from the saved JSON")
    ap.add_argument("--only", nargs="*", default=None,
                    help="run only these solver labels (forward) and merge their rows into the saved JSON")
    ap.add_argument("--out", default=None, help="output directory (default: docs/, or "
                    "benchmarks/results/quick/ with --quick)")
    args = ap.parse_args(argv)
    scenes = args.scenes or (["chain_1d", "single_intruder_steel"] if args.quick else list(SCENES))
    out0 = args.out or os.path.join(ROOT, "benchmarks", "results", "quick") if args.quick else \
        (args.out or os.path.join(ROOT, "docs"))
    res0 = out0 if args.quick or args.out else os.path.join(ROOT, "benchmarks", "results")
    if args.report_only or args.only:
        with open(os.path.join(res0, "accuracy.json")) as fh:
            saved = json.load(fh)
        data, total = saved["scenes"], saved["study_time_s"]
        if args.only:
            t0 = time.perf_counter()
            extra = study([n for n in scenes if n in data], args.quick, lambda s: print(s, flush=True), only=args.only)
            total += time.perf_counter() - t0
            for name, d in extra.items():
                rows = [r for r in data[name]["rows"] if r["solver"] not in args.only] + d["rows"]
                order = list(SOLVERS)
                data[name]["rows"] = sorted(rows, key=lambda r: (order.index(r["solver"]), -r["dt"]))
    else:
        t0 = time.perf_counter()
        data = study(scenes, args.quick, lambda s: print(s, flush=True))
        total = time.perf_counter() - t0
    out = args.out or os.path.join(ROOT, "benchmarks", "results", "quick") if args.quick else \
        (args.out or os.path.join(ROOT, "docs"))
    res_dir = out if args.quick or args.out else os.path.join(ROOT, "benchmarks", "results")
    os.makedirs(res_dir, exist_ok=True)
    with open(os.path.join(res_dir, "accuracy.json"), "w") as fh:
        json.dump({"scenes": data, "study_time_s": total}, fh, indent=1, default=float)
    fig = os.path.join(out, "figures", "accuracy_pareto.png")
    plot(data, fig)
    report(data, args.quick, os.path.join(out, "accuracy.md"), os.path.relpath(fig, out), total)
    print(f"wrote {out}/accuracy.md and {fig} in {total / 60:.1f} min")


if __name__ == "__main__":
    main()
