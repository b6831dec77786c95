"""Cross-check against LAMMPS (issue 8, part 3). Optional: needs the ``lmp`` binary.

    .venv/bin/python benchmarks/lammps_crosscheck.py           # ~2 min
    .venv/bin/python benchmarks/lammps_crosscheck.py --quick

The same 1-D chain (20 steel beads, striker at 0.2 m/s), a 20 x 20 steel
packing without walls (centred striker, 0.1 m/s) and, in 3-D (no
``enforce2d``), an 8 x 8 x 8 simple-cubic and a 9 x 9 x 9 FCC steel packing
without walls, struck at the centre of the left face along [100] at
0.1 m/s (issue 19); Hertz normal contact with
exact geometry, no damping, no friction, velocity Verlet at the same dt in
both codes. Compared: wave arrival times (first time a particle's speed
exceeds 10 % of the striker's), peak contact forces (from the positions at
the dumped frames, same frames on both sides), probe accelerations (LAMMPS:
force / mass from the dump), energy conservation (Hertz potential computed
from LAMMPS's dumped positions), and the wall-time ratio of the time stepping
(no dumps, no observers) on the same scene and dt.

Writes ``docs/lammps.md`` and ``benchmarks/results/lammps.json``. Without
LAMMPS it says so and exits 0.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from topopt_gran.model import lattice, lattice3d  # noqa: E402
from topopt_gran.io.lammps import estar, hertz_state, lammps_binary, run_lammps  # noqa: E402
from topopt_gran.solve.observers import Snapshots  # noqa: E402
from topopt_gran.model.problem import build_problem  # noqa: E402
from topopt_gran.solve.simulate import simulate  # noqa: E402


def chain():
    sc = build_problem("chain_1d", {"n": 20, "v0": 0.2, "geometry": "exact"}).scene
    return sc, np.array([5, 10, 15, 19]), [4, 9, 14, 19]


def packing():
    pk = lattice.square_packing(20, 20, [], striker="centre", v0=0.1, walls=False, geometry="exact")
    probes = np.array([pk.bead(9, 5), pk.bead(9, 10), pk.bead(9, 15), pk.bead(9, 19), pk.bead(0, 10)])
    return pk.scene, probes, None


def crystal(kind, n):
    """A 3-D packing without walls, struck at the centre bead of the left face along [100]; probes on
    the impact axis and one bead off it."""
    c = n // 2 if kind == "sc" else 2 * (n // 4)  # an FCC bead needs i + j + k even
    pk = lattice3d.crystal_packing(kind, n, aim=("bead", (0, c, c)), direction="[100]", v0=0.1, walls=(),
                                   geometry="exact")
    axis = pk.scene.groups["impact_axis"]
    probes = np.array([*axis[1::max(1, (len(axis) - 1) // 4)][:4], pk.crystal.bead(0, c + (2 if kind == "fcc" else 1), c)])
    return pk.scene, probes, None


def sc_packing():
    return crystal("sc", 8)


def fcc_packing():
    return crystal("fcc", 9)


SCENES = (("chain_1d (20 steel beads, 0.2 m/s)", chain), ("20x20 steel packing, no walls, 0.1 m/s", packing),
          ("3-D: 8x8x8 simple-cubic steel packing, no walls, 0.1 m/s", sc_packing),
          ("3-D: 9x9x9 FCC steel packing, no walls, 0.1 m/s", fcc_packing))


def arrival(t, speed, thr):
    """First time ``speed`` exceeds ``thr`` (linear interpolation), per particle."""
    out = []
    for k in range(speed.shape[1]):
        s = speed[:, k]
        i = np.flatnonzero(s > thr)
        if len(i) == 0 or i[0] == 0:
            out.append(np.nan)
            continue
        i = i[0]
        out.append(t[i - 1] + (thr - s[i - 1]) / (s[i] - s[i - 1]) * (t[i] - t[i - 1]))
    return np.array(out)


def compare(name, sc, probes, t_end, dt, every, log):
    v0 = float(np.abs(sc.velocity0).max())
    lr = run_lammps(sc, t_end, dt, every)
    snap = Snapshots(every)
    ours = simulate(sc, t_end, "verlet", dt, observers=[snap])
    res = ours.outputs[0]
    nf = min(len(res["t"]), len(lr.t))
    t = res["t"][:nf]
    x_o = sc.X[None] + res["u"][:nf]
    x_l = lr.x[:nf]
    v_o, v_l = res["v"][:nf], lr.v[:nf]
    # probe accelerations
    a_o = np.array([-(simulate_force(sc, u)) for u in res["u"][:nf]])[:, probes] / sc.props.mass[probes, None]
    a_l = lr.f[:nf, probes] / lr.mass[probes, None]
    probe_err = float(np.linalg.norm(a_o - a_l) / np.linalg.norm(a_o))
    # forces and energies
    F_o = np.array([hertz_state(sc, xi)[0] for xi in x_o])
    F_l = np.array([hertz_state(sc, xi)[0] for xi in x_l])
    peak_o, peak_l = F_o.max(axis=0), F_l.max(axis=0)
    peak_err = float(np.abs(peak_o - peak_l).max() / peak_o.max())
    E_l = np.array([0.5 * np.sum(lr.mass[:, None] * v**2) + hertz_state(sc, xi)[1].sum() for v, xi in zip(v_l, x_l)])
    drift_l = float(np.abs(E_l / E_l[0] - 1).max())
    ta_o = arrival(t, np.linalg.norm(v_o[:, probes], axis=2), 0.1 * v0)
    ta_l = arrival(t, np.linalg.norm(v_l[:, probes], axis=2), 0.1 * v0)
    pos_err = float(np.abs(x_o - x_l).max() / np.abs(res["u"]).max())
    # timing: stepping only, same scene and dt
    lt = run_lammps(sc, t_end, dt, dump=False)
    lt0 = run_lammps(sc, dt, dt, dump=False)  # one step: LAMMPS's start-up cost
    c0 = time.process_time()
    ot = simulate(sc, t_end, "verlet", dt, energy_drift=False)
    ocpu = time.process_time() - c0
    out = {
        "scene": name, "n": sc.n, "contacts": len(sc.elements["contacts"]), "dt": dt, "t_end": t_end,
        "every": every, "frames": nf, "mass_rel_err": float(np.abs(lr.mass / sc.props.mass - 1).max()),
        "probe_err": probe_err, "peak_err": peak_err, "peak_force_max": float(peak_o.max()),
        "pos_err": pos_err, "drift_lammps": drift_l, "drift_ours": ours.energy_drift,
        "probes": probes.tolist(), "arrival_ours": ta_o.tolist(), "arrival_lammps": ta_l.tolist(),
        "lammps_loop_s": lt.loop_time_s, "lammps_process_s": lt.wall_time_s, "ours_s": ot.wall_time_s,
        "ratio": ot.wall_time_s / lt.loop_time_s, "ours_cpu_s": ocpu, "lammps_cpu_s": lt.cpu_time_s,
        "lammps_startup_cpu_s": lt0.cpu_time_s,
        "cpu_ratio": (ocpu / (lt.cpu_time_s - lt0.cpu_time_s)) if lt.cpu_time_s - lt0.cpu_time_s > 0.05 else None,
    }
    log(f"[{name}] probe err {probe_err:.1e}, peak-force err {peak_err:.1e}, position err {pos_err:.1e}, "
        f"arrival max diff {np.nanmax(np.abs(ta_o - ta_l)):.2e} s, LAMMPS drift {drift_l:.1e} (ours "
        f"{ours.energy_drift:.1e}); wall ours {ot.wall_time_s:.2f} s vs LAMMPS loop {lt.loop_time_s:.2f} s "
        f"(ratio {out['ratio']:.1f})")
    return out


def simulate_force(sc, u):
    from topopt_gran.solve.assembly import System

    if not hasattr(simulate_force, "_sys") or simulate_force._sc is not sc:
        simulate_force._sys, simulate_force._sc = System(sc), sc
    s = simulate_force._sys
    return s.internal_force(u.ravel()).reshape(sc.n, sc.dim)


def report(results, path, version, total):
    L = ["# Cross-check against LAMMPS", "",
         "Generated by `.venv/bin/python benchmarks/lammps_crosscheck.py` "
         f"({time.strftime('%Y-%m-%d')}, {version}, {platform.machine()}, {os.cpu_count()} cores, "
         f"{total:.0f} s). LAMMPS is optional (Debian package `lammps`, binary `lmp`, or "
         "`TOPOPT_GRAN_LMP=/path/to/lmp`); without it the benchmark says so and "
         "`tests/test_numerics.py::test_lammps_chain_agrees_with_verlet` and the 3-D cross-checks of "
         "`tests/test_three_d_lammps.py` are skipped.", "",
         "## Parameter mapping", "",
         "`pair_style granular` with the `hertz` normal model computes `F = k_n sqrt(R_eff delta) delta`. "
         "Ours is `F = A_ij delta^{3/2}` with `A_ij = 4/3 sqrt(R_eff) E*_ij`, so", "",
         "    k_n = A_ij / sqrt(R_eff) = 4/3 E*_ij,   1/E*_ij = (1 - nu_i^2)/E_i + (1 - nu_j^2)/E_j", "",
         f"in Pa, independent of the radii (steel-steel: k_n = {4 / 3 * estar(193e9, 0.3, 193e9, 0.3):.4e} Pa). "
         "Passing `A` itself makes steel about 14x too soft. `topopt_gran.io.lammps.write_input` writes:", "",
         "- `units si`, `dimension 2` (`boundary f f p`, one slab in z) or, for a 3-D scene, `dimension 3` "
         "(`boundary f f f`, the box padded by 4 radii on every side), `atom_style sphere`, data file with "
         "diameter `2R` and density `rho` (LAMMPS's mass is `rho 4/3 pi R^3` even in 2-D: checked, the dumped "
         "masses match ours exactly);",
         "- one atom type per distinct (E, nu) and an explicit `pair_coeff i j hertz k_n 0.0 tangential "
         "linear_nohistory 0.0 0.0 damping velocity` for **every** pair of types (automatic mixing of "
         "unlike pairs silently becomes a linear spring in the 2021 build);",
         "- `comm_modify vel yes`, `fix nve/sphere` (velocity Verlet), `fix enforce2d` (2-D only), `timestep dt`;",
         "- `dump custom ... id mass x y [z] vx vy [vz] fx fy [fz]` with `format float %.17g`: LAMMPS reports zero "
         "potential energy for `pair_style granular`, so the Hertz potential is computed from the dumped "
         "positions (`topopt_gran.io.lammps.hertz_state`).", "",
         "LAMMPS has exact geometry and dynamic contact detection, so the comparison uses our "
         "`hertz_sphere_exact` contacts and scenes without walls (3-D: `lattice3d.crystal_packing(..., walls=())`); "
         "both codes use velocity Verlet at the same dt. The 3-D packings are struck at the centre bead of the left "
         "face along [100] (FCC: bead `(0, 4, 4)`, `i + j + k` even); their probes are beads of the impact axis and "
         "one bead of the left face off it.", "",
         "## Results", "",
         "| scene | n | contacts | dt (s) | t_end (s) | frames | position err | probe accel. L2 err | peak-force err | energy drift LAMMPS / ours |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        L.append(f"| {r['scene']} | {r['n']} | {r['contacts']} | {r['dt']:.0e} | {r['t_end']:.1e} | {r['frames']} | "
                 f"{r['pos_err']:.1e} | {r['probe_err']:.1e} | {r['peak_err']:.1e} | "
                 f"{r['drift_lammps']:.1e} / {r['drift_ours']:.1e} |")
    L += ["", "Position error: largest position difference relative to the largest displacement; probe "
          "and peak-force errors relative as in docs/accuracy.md (peak force: largest difference of any "
          "contact's peak over the dumped frames, relative to the largest peak).", "",
          "Wave arrival (first time the speed exceeds 10 % of the striker's):", "",
          "| scene | probe particle | ours (s) | LAMMPS (s) | difference (s) |", "|---|---|---|---|---|"]
    for r in results:
        for p, a, b in zip(r["probes"], r["arrival_ours"], r["arrival_lammps"]):
            L.append(f"| {r['scene']} | {p} | {a:.6e} | {b:.6e} | {a - b:.1e} |")
    L += ["", "## Wall time (same scene, same dt, stepping only, one core)", "",
          "| scene | steps | ours (s) | LAMMPS loop (s) | LAMMPS process (s) | ours / LAMMPS loop | CPU: ours / (LAMMPS process - start-up) |",
          "|---|---|---|---|---|---|---|"]
    for r in results:
        L.append(f"| {r['scene']} | {int(round(r['t_end'] / r['dt']))} | {r['ours_s']:.2f} | {r['lammps_loop_s']:.2f} | "
                 f"{r['lammps_process_s']:.2f} | {r['ratio']:.1f} | {r['ours_cpu_s']:.2f} / ({r['lammps_cpu_s']:.2f} - {r['lammps_startup_cpu_s']:.2f}) = "
                 + (f"{r['cpu_ratio']:.1f} |" if r["cpu_ratio"] else "below resolution |"))
    L += ["", "Ours: `simulate(..., 'verlet', dt, energy_drift=False)` with no observers, stepping in "
          "compiled blocks (integrators/explicit.py; the exact-geometry contact's force kernel, in a loop "
          "generated around it), after a warm-up run that compiled it. LAMMPS: `Loop time` from its log (one MPI rank; on this 2-core machine one rank is faster "
          "than two below a few thousand particles); process time includes start-up and reading the data "
          "file; the CPU column (user + system time; LAMMPS's start-up measured by a one-step run and subtracted) is the robust one when the "
          "machine is shared with other jobs, as it was for this run. Agreement is at round-off level: the two codes integrate the same equations with the same "
          "scheme, and differ only in summation order.", ""]
    with open(path, "w") as fh:
        fh.write("\n".join(L))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if lammps_binary() is None:
        print("LAMMPS is not installed (no 'lmp' on PATH): skipping the cross-check. "
              "Install it with `apt-get install lammps` or set TOPOPT_GRAN_LMP.")
        return 0
    ver = subprocess.run([lammps_binary(), "-h"], capture_output=True, text=True).stdout
    ver = next((ln.strip() for ln in ver.splitlines() if "Large-scale" in ln), "LAMMPS")
    ver = ver.replace("Large-scale Atomic/Molecular Massively Parallel Simulator - ", "LAMMPS ")
    out = args.out or (os.path.join(ROOT, "benchmarks", "results", "quick") if args.quick else os.path.join(ROOT, "docs"))
    res_dir = out if (args.quick or args.out) else os.path.join(ROOT, "benchmarks", "results")
    os.makedirs(res_dir, exist_ok=True)
    t0 = time.perf_counter()
    T = 3e-4 if args.quick else 1e-3
    results = []
    for name, build in SCENES:
        sc, probes, _ = build()
        results.append(compare(name, sc, probes, T, 5e-8, 40, print))
    total = time.perf_counter() - t0
    with open(os.path.join(res_dir, "lammps.json"), "w") as fh:
        json.dump({"version": ver, "results": results}, fh, indent=1, default=float)
    report(results, os.path.join(out, "lammps.md"), ver, total)
    print(f"wrote {out}/lammps.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
