"""Speed of the explicit forward run from 20 x 20 to 200 x 200 square packings, against a plain numba loop (issue 18).

Scenes: square packings (steel beads, Delrin walls, centred striker at 0.095 m/s, linearised
Hertz contacts), each with no intruder (``none``) and with a TC intruder in every site (``all``,
the `dispersion` scene with every site on). Per scene, in one run:

- ``bare``: velocity Verlet at dt = 5e-8 s through ``simulate`` (no observer, no energy drift):
  us/step, particle-steps/s and contact updates/s (contacts x steps / s); and ``force us``, one
  call of the fused compiled force alone at the state the run ends in (what the step costs
  besides it: the body updates);
- ``obs``: the same with the `dispersion` response recorded (the nested p-norm of the
  last-column beads' energy, an observer): its cost relative to ``bare`` (goal <= 10 %), the
  median over the rounds of each round's ratio (the two runs back to back: on a shared machine
  the ratio of two minima taken in different rounds moved by +-25 %; ``obs cost of minima`` in
  the JSON rows);
- ``rows``: the same steps through the loop that writes every state row (``step_block`` in
  blocks of ``block_rows``: what recorders, whole-state observers, the energy drift and the
  gradient's recomputation step with), its cost relative to ``bare``;
- ``naive``: the same steps by the straightforward numba loop written below (one loop over the
  contacts with a branch and a scatter-add, the state updated in place, nothing recorded):
  ``bare`` / ``naive`` speed-up (goal >= 3);
- ``newmark``: the compiled Newmark step (dt = 1e-6 s) in Verlet steps (goal <= 3), over the bare
  run's steps / 50 or ``NEWMARK_STEPS`` (100) if more (the impact's first steps take more
  iterations than the run's mean); ``nm fast``: the same with Newton's extrapolated start and
  predicted stop (``integrator_options={"guess": "extrapolated", "stop": "predicted"}``,
  docs/solvers.md);
- ``gradient``: the Verlet gradient of the response (``transient_gradient``, history ``auto``)
  over its forward run with the response (goal <= 2), over the bare run's steps or
  ``GRADIENT_STEPS`` (2000) if more. Both are a
  user's one call (``simulate(scene, ...)`` for the forward): each builds its system and checks
  the step and the run's size (its ``preflight``), which at 200 x 200 with few steps costs more
  than the steps. And the gradient's peak traced memory (tracemalloc: numpy's and Python's
  allocations) against the forward run's;
- ``lammps``: LAMMPS (``pair_style granular``, Hertz, no damping; ``topopt_gran.io.lammps``, one
  rank) over ours on the same packing without walls and with exact geometry (what the export
  maps), LAMMPS's ``Loop time`` / our stepping time; null if ``lmp`` is not on PATH;
- ``threads``: the bare forward on ``--threads`` threads (``make_integrator("verlet", threads=N)``,
  integrators/explicit_threads.py) against the default one-thread run: the speed-up (goal >= 1.7
  at 200 x 200 with 2); and ``scaling``, the same partitioned loop on N threads against itself
  on one (what the second core adds, without the vectorised dof pass the threaded loop also has);
- the rate at each size relative to the smallest (goal >= 90 % at 200 x 200), in contact updates/s
  and in particle-steps/s, the unit issue 18 measured the rate's fall in (``RATES``).

Then cold vs warm for the first transient in a new process (20 x 20, all sites; the subprocess
jobs of ``benchmarks/cold_start.py``). Every time is the minimum over ``--repeat`` rounds of the
measures interleaved (the machine is shared: the minimum is the least disturbed run), and the
ratios come from the same run. Every loop runs with subnormal numbers flushed to zero, as a run
steps (``topopt_gran/solve/subnormals.py``; the plain loop and the loops called here directly
too, so that every ratio compares code, not arithmetic); ``TOPOPT_GRAN_SUBNORMALS=keep`` measures
them all with gradual underflow (``benchmarks/subnormals.py`` compares the two). A quick run
(``--sizes 20,50 --updates 1e7 --repeat 2``) takes about a minute; the default about five.

    .venv/bin/python benchmarks/speed.py [--sizes 20,50,100,200] [--kinds none,all] [--updates 5e7]
        [--repeat 3] [--threads 2] [--no-gradient] [--no-newmark] [--no-cold]
"""
import argparse
import json
import os
import sys
import tempfile
import time
import tracemalloc

import numba
import numpy as np
from numba import njit

from cold_start import _run as cold_start_child  # benchmarks/cold_start.py, beside this file
from topopt_gran.adjoint.gradient import transient_gradient
from topopt_gran.io.lammps import lammps_binary, run_lammps
from topopt_gran.model import lattice
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target
from topopt_gran.solve import subnormals
from topopt_gran.solve.assembly import System
from topopt_gran.solve.compiled import generated
from topopt_gran.solve.integrators import explicit, explicit_threads, make_integrator
from topopt_gran.solve.integrators.base import block_rows
from topopt_gran.solve.simulate import simulate

DT = {"verlet": 5e-8, "newmark": 1e-6}
#: the Newmark columns' steps at least
NEWMARK_STEPS = 100
#: Newton's options of the ``nm fast`` column (docs/solvers.md, "The predicted stop")
FAST_NEWTON = {"guess": "extrapolated", "stop": "predicted"}
#: the gradient column's steps at least: each call's own fixed costs (its system, the step's
#: stability check: ~0.3 s at 200 x 200) then weigh on both runs less than the steps do
GRADIENT_STEPS = 2000
GOALS = {"updates/s": 5e8, "naive ratio": 3.0, "obs cost": 0.10, "newmark steps": 3.0,
         "gradient ratio": 2.0, "rate kept": 0.90, "threads": 1.7}


# --- the scenes --------------------------------------------------------------------------
def cpu_model() -> str:
    """The CPU's model name as Linux reports it (the machine kind's CPU varies from machine to
    machine: every table says which it was measured on)."""
    try:
        with open("/proc/cpuinfo") as fh:
            head = fh.read().split("\n\n")[0]
    except OSError:
        return "unknown"
    info = dict(ln.split(":", 1) for ln in head.splitlines() if ":" in ln)
    info = {k.strip(): v.strip() for k, v in info.items()}
    vector = "avx512" if "avx512f" in info.get("flags", "").split() else "avx2" if "avx2" in info.get("flags", "") else ""
    return (f"{info.get('model name', 'unknown')}, family {info.get('cpu family', '?')} model "
            f"{info.get('model', '?')}{', ' + vector if vector else ''}")


def packing(n: int, kind: str, **options):
    """``n x n`` packing with no intruder (``none``) or one in every site (``all``)."""
    sites = [(r, c) for r in range(n - 1) for c in range(n - 1)] if kind == "all" else []
    return lattice.square_packing(n, n, sites, "tc", striker="centre", v0=0.095, **options)


def response(pk):
    """The `dispersion` objective: the peak (S = T = 8) energy of the last-column beads."""
    last = np.array([pk.bead(r, pk.cols - 1) for r in range(pk.rows)])
    return NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8)


def n_contacts(system) -> int:
    return sum(len(bg.group) for bg in system.groups)


# --- the straightforward loop ------------------------------------------------------------
@njit(cache=True)
def _naive_force(u, si, sj, se, sd, sA, wi, wn, wd, wA, f):
    """One loop over the sphere contacts and one over the wall contacts, branch and scatter-add."""
    for k in range(si.shape[0]):
        i, j = si[k], sj[k]
        s = sd[k] + (u[i, 0] - u[j, 0]) * se[k, 0] + (u[i, 1] - u[j, 1]) * se[k, 1]
        if s > 0.0:
            F = sA[k] * s * np.sqrt(s)
            f[i, 0] += F * se[k, 0]
            f[i, 1] += F * se[k, 1]
            f[j, 0] -= F * se[k, 0]
            f[j, 1] -= F * se[k, 1]
    for k in range(wi.shape[0]):
        i = wi[k]
        s = wd[k] + u[i, 0] * wn[k, 0] + u[i, 1] * wn[k, 1]
        if s > 0.0:
            F = wA[k] * s * np.sqrt(s)
            f[i, 0] += F * wn[k, 0]
            f[i, 1] += F * wn[k, 1]


@njit(cache=True)
def _naive_verlet(u, v, a, minv, dt, steps, si, sj, se, sd, sA, wi, wn, wd, wA):
    """``steps`` velocity-Verlet steps in place (``minv``: free / M per dof)."""
    f = np.zeros_like(u)
    for _ in range(steps):
        for i in range(u.shape[0]):
            for c in range(2):
                v[i, c] += 0.5 * dt * a[i, c]
                u[i, c] += dt * v[i, c]
                f[i, c] = 0.0
        _naive_force(u, si, sj, se, sd, sA, wi, wn, wd, wA, f)
        for i in range(u.shape[0]):
            for c in range(2):
                a[i, c] = -f[i, c] * minv[i, c]
                v[i, c] += 0.5 * dt * a[i, c]


def naive_data(system):
    """The contact arrays of the 2-D sphere and wall groups, in the user's numbering."""
    by_type = {"hertz_sphere": None, "hertz_wall": None}
    for bg in system.groups:
        if bg.etype.name not in by_type or by_type[bg.etype.name] is not None:
            raise SystemExit(f"naive loop: unexpected element group {bg.etype.name}")
        g = bg.group
        axis = g.data["e"] if bg.etype.name == "hertz_sphere" else g.data["n"]
        by_type[bg.etype.name] = (g.nodes, np.ascontiguousarray(axis, float), g.data["delta0"].astype(float),
                                  np.ascontiguousarray(bg.params[:, 0]))
    (sn, se, sd, sA), (wn, wax, wd, wA) = by_type["hertz_sphere"], by_type["hertz_wall"]
    return (sn[:, 0].copy(), sn[:, 1].copy(), se, sd, sA, wn[:, 0].copy(), wax, wd, wA)


def naive_run(system, scene, steps: int) -> float:
    """Wall time of ``steps`` Verlet steps of the straightforward loop from the scene's start."""
    n, d = system.n, system.dim
    u, v = np.zeros((n, d)), scene.velocity0.astype(float).reshape(n, d).copy()
    data = naive_data(system)
    f = np.zeros((n, d))
    _naive_force(u, *data, f)
    minv = (system.free / system.M).reshape(n, d)
    a = -f * minv
    with subnormals.flushed():  # the arithmetic of a run (``Integrator.run_scope``): like for like
        t0 = time.perf_counter()
        _naive_verlet(u, v, a, minv, DT["verlet"], steps, *data)
        return time.perf_counter() - t0


# --- the measures ------------------------------------------------------------------------
def _simulate(system, scene, steps: int, observers=(), integrator="verlet", **options):
    return simulate(scene, steps * DT[integrator], integrator, DT[integrator], observers=observers, system=system,
                    energy_drift=False, stability_check="off", preflight=False, integrator_options=options)


def forward(system, scene, steps: int, observers=(), integrator="verlet", **options) -> float:
    return _simulate(system, scene, steps, observers, integrator, **options).wall_time_s


def partitioned_run(system, scene, steps: int, parts: int, threads: int) -> float:
    """Seconds of ``steps`` bare steps of the loop partitioned for ``parts`` threads, run on
    ``threads`` of them (its scaling, the same compiled code on 1 and N threads)."""
    integ = make_integrator("verlet", threads=parts)
    s = integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
    ps = explicit_threads.partitioned(system, parts)
    run = explicit_threads.bare_loop(ps)
    consts = explicit_threads.VERLET.args(integ, ps, DT["verlet"], True)
    u, v, a = s.u[ps.dofs], s.v[ps.dofs], s.a[ps.dofs]
    before = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        with integ.run_scope():  # a threaded run's: subnormals flushed, BLAS's spinning workers stopped
            t0 = time.perf_counter()
            run(u, v, a, ps.M, *consts, np.zeros((system.n, system.dim)), steps)
            return time.perf_counter() - t0
    finally:
        numba.set_num_threads(before)


def rows_run(system, scene, steps: int) -> float:
    """Seconds of ``steps`` Verlet steps through the rows loop (every state written, block by block
    into one reused buffer) from the scene's start."""
    integ = make_integrator("verlet")
    s = integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
    rows = min(block_rows(system.ndof), steps)
    buffers = explicit.new_block(rows, system.ndof)
    with subnormals.flushed():
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            m = min(rows, steps - done)
            _, s, _ = explicit.step_block(integ, system, s, DT["verlet"], m, buffers.rows(0, m), done)
            done += m
        return time.perf_counter() - t0


@njit
def _repeat_force(force, u, datas, out, calls):
    """``calls`` evaluations of ``force`` inside numba (a call from Python unboxes every array)."""
    pe = 0.0
    for _ in range(calls):
        pe += force(u, datas, out)
    return pe


def force_pass(system, u: np.ndarray, calls: int) -> float:
    """Seconds per evaluation of the system's fused compiled force at ``u``, the force alone, as
    the loops that read no energy call it (``force_without_energy``: the bare loop, Newmark and
    the rows loop in a run no observer reads the energy of)."""
    cs = system.compiled
    U, out = u.reshape(system.n, system.dim), np.zeros((system.n, system.dim))
    with subnormals.flushed():
        t0 = time.perf_counter()
        _repeat_force(generated(cs.kernels).force_without_energy, U, cs.datas, out, calls)
        return (time.perf_counter() - t0) / calls


def user_forward(pk, steps: int) -> float:
    """Seconds of a user's forward call with the response: its own system, the step and preflight
    checked (what ``transient_gradient`` does before its run too)."""
    t0 = time.perf_counter()
    simulate(pk.scene, steps * DT["verlet"], "verlet", DT["verlet"], observers=[response(pk)], energy_drift=False)
    return time.perf_counter() - t0


def gradient(pk, steps: int) -> float:
    """Seconds of a user's gradient call (``transient_gradient``) of the response."""
    t0 = time.perf_counter()
    transient_gradient(pk.scene, response(pk), steps * DT["verlet"], "verlet", DT["verlet"])
    return time.perf_counter() - t0


def gradient_memory(pk, steps: int) -> tuple[int, int]:
    """Peak traced bytes of the gradient and of the forward run with the response."""
    peaks = []
    for job in (lambda: gradient(pk, steps), lambda: user_forward(pk, steps)):
        tracemalloc.start()
        job()
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    return peaks[0], peaks[1]


def warm_up(system, pk, args):
    """Short runs of every job: compile (or load) the loops outside the timings."""
    forward(system, pk.scene, 20)
    forward(system, pk.scene, 20, [response(pk)])
    naive_run(system, pk.scene, 20)
    rows_run(system, pk.scene, 20)
    if args.newmark:
        forward(system, pk.scene, 5, integrator="newmark")
        forward(system, pk.scene, 5, integrator="newmark", **FAST_NEWTON)
    if args.gradient:
        transient_gradient(pk.scene, response(pk), 20 * DT["verlet"], "verlet", DT["verlet"])
    if args.threads > 1:
        forward(system, pk.scene, 20, threads=args.threads)
        partitioned_run(system, pk.scene, 20, args.threads, 1)


def measure_scene(n: int, kind: str, args) -> dict:
    pk = packing(n, kind)
    system = System(pk.scene)
    contacts = n_contacts(system)
    steps = max(20, int(args.updates / contacts))
    jobs = {"bare": lambda: forward(system, pk.scene, steps),
            "obs": lambda: forward(system, pk.scene, steps, [response(pk)]),
            "rows": lambda: rows_run(system, pk.scene, steps),
            "naive": lambda: naive_run(system, pk.scene, steps)}
    nm_steps = max(NEWMARK_STEPS, steps // 50)
    if args.newmark:
        jobs["newmark"] = lambda: forward(system, pk.scene, nm_steps, integrator="newmark")
        jobs["nm fast"] = lambda: forward(system, pk.scene, nm_steps, integrator="newmark", **FAST_NEWTON)
    if args.threads > 1:
        jobs["threads"] = lambda: forward(system, pk.scene, steps, threads=args.threads)
        jobs["partitioned 1"] = lambda: partitioned_run(system, pk.scene, steps, args.threads, 1)
        jobs["partitioned N"] = lambda: partitioned_run(system, pk.scene, steps, args.threads, args.threads)
    gsteps = max(steps, GRADIENT_STEPS)
    if args.gradient:
        jobs["fwd+resp"] = lambda: user_forward(pk, gsteps)
        jobs["gradient"] = lambda: gradient(pk, gsteps)
    warm_up(system, pk, args)
    u_end = _simulate(system, pk.scene, steps).final_state.u  # the state a bare run ends in
    force_pass(system, u_end, 1)  # compile (or load) the fused force for a call from Python
    jobs["force"] = lambda: force_pass(system, u_end, steps) * steps
    best = {name: float("inf") for name in jobs}
    paired = []  # obs / bare - 1 of each round: the two runs back to back, under the same load
    for _ in range(args.repeat):
        times = {name: job() for name, job in jobs.items()}
        best = {name: min(best[name], t) for name, t in times.items()}
        paired.append(times["obs"] / times["bare"] - 1.0)
    row = {"n": n, "kind": kind, "bodies": system.n, "contacts": contacts, "steps": steps,
           **{f"{k} s": v for k, v in best.items()}}
    row["bare us/step"] = 1e6 * best["bare"] / steps
    row["particle-steps/s"] = system.n * steps / best["bare"]
    row["updates/s"] = contacts * steps / best["bare"]
    row["naive updates/s"] = contacts * steps / best["naive"]
    row["force us"] = 1e6 * best["force"] / steps
    row["naive ratio"] = best["naive"] / best["bare"]
    row["obs cost"] = float(np.median(paired))
    row["obs cost of minima"] = best["obs"] / best["bare"] - 1.0
    row["rows cost"] = best["rows"] / best["bare"] - 1.0
    if args.newmark:
        row["newmark steps"] = (best["newmark"] / nm_steps) / (best["bare"] / steps)
        row["fast newmark steps"] = (best["nm fast"] / nm_steps) / (best["bare"] / steps)
    if args.threads > 1:
        row["threads"] = best["bare"] / best["threads"]
        row["scaling"] = best["partitioned 1"] / best["partitioned N"]
        ps = explicit_threads.partitioned(system, args.threads)
        row["rest share"] = ps.n_rest / ps.n_elements
    if args.gradient:
        peak_grad, peak_fwd = gradient_memory(pk, gsteps)
        row["gradient ratio"] = best["gradient"] / best["fwd+resp"]
        row["gradient MB"], row["forward MB"] = peak_grad / 1e6, peak_fwd / 1e6
        row["gradient steps"] = gsteps
    row["threads used"] = args.threads
    row["lammps"] = lammps_ratio(n, kind, steps, args.repeat) if lammps_binary() else None
    return row


def lammps_ratio(n: int, kind: str, steps: int, repeat: int) -> float:
    """LAMMPS's loop time over ours, same wall-less exact-geometry packing, same steps and dt."""
    sc = packing(n, kind, walls=False, geometry="exact").scene
    system = System(sc)
    forward(system, sc, 20)
    ours = min(forward(system, sc, steps) for _ in range(repeat))
    theirs = min(run_lammps(sc, steps * DT["verlet"], DT["verlet"], dump=False).loop_time_s for _ in range(repeat))
    return theirs / ours


def lammps_note() -> str:
    found = lammps_binary()
    if found is None:
        return "lammps: null (no `lmp` on PATH, nor $TOPOPT_GRAN_LMP: LAMMPS is not installed)"
    return (f"lammps ({found}, one rank): its loop time / ours on the same packing without walls, exact "
            "geometry (> 1: ours faster)")


def cold_vs_warm(steps: int) -> dict:
    """First transient in a new process on an empty and on a filled loop cache, and warm, for the
    Verlet forward run and gradient (the child jobs of benchmarks/cold_start.py)."""
    out = {}
    for job in ("forward", "gradient"):
        with tempfile.TemporaryDirectory(prefix="topopt_gran_loops_") as cache:
            args = ["--child", "verlet", job, "--steps", str(steps), "--warm", "2"]
            cold, cached = cold_start_child(args, cache), cold_start_child(args, cache)
        out[job] = (cold["first"], cached["first"], min(cold["warm"], cached["warm"]))
    return out


# --- the report --------------------------------------------------------------------------
def _verdict(value, goal, larger_is_better: bool) -> str:
    return "met" if (value >= goal if larger_is_better else value <= goal) else "missed"


def report(rows, args):
    print(f"explicit speed, minimum of {args.repeat} rounds; load average at the start: "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores ({cpu_model()})")
    head = (f"{'scene':>12} {'bodies':>7} {'contacts':>8} {'steps':>6} {'us/step':>8} {'part-st/s':>9} "
            f"{'updates/s':>9} {'force us':>8} {'vs naive':>8} {'obs cost':>8} {'rows':>6} {'newmark':>7} {'nm fast':>7} {'grad/fwd':>8} "
            f"{'grad MB':>7} {'fwd MB':>6} {'lammps':>6} {'threads':>7} {'scaling':>7}")
    print(head)
    for r in rows:
        def opt(key, fmt):
            return format(r[key], fmt) if key in r else "-"
        print(f"{str(r['n']) + 'x' + str(r['n']) + ' ' + r['kind']:>12} {r['bodies']:>7} {r['contacts']:>8} "
              f"{r['steps']:>6} {r['bare us/step']:>8.2f} {r['particle-steps/s']:>9.3g} {r['updates/s']:>9.3g} "
              f"{r['force us']:>8.2f} {r['naive ratio']:>8.2f} {100 * r['obs cost']:>7.1f}% {100 * r['rows cost']:>5.0f}% {opt('newmark steps', '7.2f'):>7} {opt('fast newmark steps', '7.2f'):>7} "
              f"{opt('gradient ratio', '8.2f'):>8} {opt('gradient MB', '7.1f'):>7} {opt('forward MB', '6.1f'):>6} "
              f"{'null' if r['lammps'] is None else format(r['lammps'], '.2f'):>6} {opt('threads', '7.2f'):>7} "
              f"{opt('scaling', '7.2f'):>7}")
    print("us/step, part-st/s (particle-steps/s), updates/s (contact updates/s): the bare Verlet forward; "
          "force us: the fused force alone (its energy discarded, as the bare loop does) at the state the run ends in; "
          "vs naive: the straightforward numba loop's time / ours; obs cost: the `dispersion` response's "
          "extra time, the median over the rounds of (run with it / bare run of the same round - 1); "
          "rows: the loop writing every state row (recorders, whole-state observers, the gradient's "
          "recomputation) over the bare one - 1; "
          "newmark: a Newmark step (dt 1e-6) in Verlet steps; nm fast: the same with guess=extrapolated, "
          "stop=predicted; grad/fwd: Verlet gradient / "
          "forward with the response, each a user's one call over the bare run's steps, at least 2000 (grad MB, fwd MB: "
          "their peak traced memory); "
          f"threads: the bare forward on {args.threads} threads, speed-up over the default one-thread run; "
          f"scaling: the partitioned loop on {args.threads} threads over the same loop on one "
          f"(numba threading layer: {_layer()})")
    print(lammps_note())
    print("obs cost as min(with it) / min(bare) - 1: " + ", ".join(
        f"{r['n']}x{r['n']} {r['kind']} {100 * r['obs cost of minima']:.1f}%" for r in rows))
    _rate_kept(rows)
    _goals(rows, args)


def _layer() -> str:
    try:
        return numba.threading_layer()
    except ValueError:  # no parallel region ran
        return "none used"


#: the rates the size goal is checked in: contact updates/s, and particle-steps/s, the unit issue 18
#: measured the rate's fall in ("95 / 72 M particle-steps/s ... rate falls 25 % at 200 x 200").
#: They differ by the walls' share: 840 contacts for 401 bodies on 20 x 20, 80,400 for 40,001 on
#: 200 x 200 with no intruder, so a contact rate that holds per body reads 4 % lower at 200 x 200.
RATES = (("updates/s", "contact updates/s"), ("particle-steps/s", "particle-steps/s"))


def _rate_kept(rows):
    for kind in sorted({r["kind"] for r in rows}):
        mine = [r for r in rows if r["kind"] == kind]
        if len(mine) > 1:
            first = mine[0]
            for key, unit in RATES:
                kept = ", ".join(f"{r['n']}x{r['n']} {r[key] / first[key]:.0%}" for r in mine[1:])
                print(f"rate ({kind}, {unit}) relative to {first['n']}x{first['n']}: {kept}")


def _goals(rows, args):
    big = [r for r in rows if r["kind"] == "all"] or rows
    checks = [("bare forward >= 5e8 contact updates/s (all sites)", min(r["updates/s"] for r in big),
               GOALS["updates/s"], True),
              (">= 3x the straightforward loop (all sites)", min(r["naive ratio"] for r in big),
               GOALS["naive ratio"], True),
              ("observers <= 10 % of a bare run", max(r["obs cost"] for r in rows), GOALS["obs cost"], False)]
    if all("newmark steps" in r for r in rows):
        checks.append(("Newmark step <= 3 Verlet steps", max(r["newmark steps"] for r in rows),
                       GOALS["newmark steps"], False))
        checks.append(("Newmark step <= 3 Verlet steps, extrapolated start and predicted stop",
                       max(r["fast newmark steps"] for r in rows), GOALS["newmark steps"], False))
    if all("gradient ratio" in r for r in rows):
        checks.append(("Verlet gradient <= 2x forward", max(r["gradient ratio"] for r in rows),
                       GOALS["gradient ratio"], False))
    for kind in sorted({r["kind"] for r in rows}):
        mine = [r for r in rows if r["kind"] == kind]
        if len(mine) > 1:
            checks += [(f"rate at {mine[-1]['n']}x{mine[-1]['n']} >= 90 % of {mine[0]['n']}x{mine[0]['n']} "
                        f"({kind}, {unit})", mine[-1][key] / mine[0][key], GOALS["rate kept"], True)
                       for key, unit in RATES]
    largest = max(r["n"] for r in rows)
    if all("threads" in r for r in rows):
        checks.append((f"{largest}x{largest} on {args.threads} threads >= 1.7x one core",
                       min(r["threads"] for r in rows if r["n"] == largest), GOALS["threads"], True))
    for name, value, goal, larger in checks:
        print(f"goal: {name}: worst {value:.3g} -> {_verdict(value, goal, larger)}")


def report_cold(cold, steps):
    print(f"cold vs warm, 20x20 all sites, {steps} Verlet steps, seconds (first transient in a new process)")
    for job, (no_cache, cached, warm) in cold.items():
        extra = cached - warm
        print(f"  {job:<8} cold, no cache {no_cache:.3f}  cold, cached {cached:.3f}  warm {warm:.3f}  "
              f"cached - warm {extra:.3f} -> {_verdict(extra, 0.3, False)} (goal <= 0.3 s)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,50,100,200", help="packing sizes n (n x n beads), comma-separated")
    ap.add_argument("--kinds", default="none,all", help="none (no intruder) and/or all (every site filled)")
    ap.add_argument("--updates", type=float, default=5e7,
                    help="contact updates per timed run: sets the steps per scene (default 5e7)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds; the minimum counts (default 3)")
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1),
                    help="threads of the threaded forward (1: skip it; default: 2 where there are 2 CPUs)")
    ap.add_argument("--no-gradient", dest="gradient", action="store_false", help="skip the gradient columns")
    ap.add_argument("--no-newmark", dest="newmark", action="store_false", help="skip the Newmark column")
    ap.add_argument("--no-cold", dest="cold", action="store_false", help="skip cold vs warm")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    kinds = args.kinds.split(",")
    if any(n % 2 or n < 4 for n in sizes) or set(kinds) - {"none", "all"}:
        ap.error("sizes must be even numbers >= 4 (centred striker); kinds: none, all")
    rows = []
    for kind in kinds:
        for n in sizes:
            rows.append(measure_scene(n, kind, args))
            print(f"{n}x{n} {kind} done", file=sys.stderr)
    report(rows, args)
    if args.cold:
        report_cold(cold_vs_warm(200), 200)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
