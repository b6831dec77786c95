"""Gradient cost and memory on the 20 x 20 packing with TC intruders in all 361 sites at x = 0.5.

The default run is issue 18's reference case (item 5): the Verlet gradient of the `dispersion`
response over 30 000 steps (t_end 1.5e-3 s, dt 5e-8 s), 361 design variables (one per site),
on 1 core and on 2 (the process's CPU affinity), in one run: forward with the response
(``evaluate``), the gradient (``f`` + ``grad``, each history: the default ``auto`` within
58 MB, with the prefetch thread where ``prefetch_pays`` chooses it, forced on and forced off;
store-all with its buffers reused), their ratios, where a gradient's time goes (forward with history, recomputation of the checkpointed
segments, the response's block partials, the sweep's compiled kernel, the parameter vjp) and
the traced peak memory of each history. ``--table`` prints the older per-solver table below.

`dispersion` settings: centred striker at 0.095 m/s, 1.5 ms, objective the
peak (S = T = 8) total energy of the last-column beads. Per solver: forward
time (forward only, no history), gradient time (forward recording the
history + adjoint sweep) for the first gradient of a reduced problem and for
the next one (at another x: what an optimiser's later iterations cost; a
store-all history reuses the buffers of the previous evaluation, whose first
touch dominates a first gradient here), their ratios, and the peak traced
memory (numpy allocations, tracemalloc) of store-all vs checkpointed history,
with the checkpointed gradient's time relative to store-all (next gradients).
Forward and next-gradient times are the minimum over ``--repeat`` interleaved
runs (the machine is shared; the minimum is the least disturbed run).
The last line compares the Verlet gradient (30 000 steps at the default
t_end) with the JAX reference quoted in issue #3 (2 s, 0.6 GB). Ratios come
from one run.

    .venv/bin/python benchmarks/adjoint.py [--repeat 3]                # the reference case
    .venv/bin/python benchmarks/adjoint.py --partials [--repeat 9]     # where the partials go

``--partials``: the reference case's default gradient (two cores, the prefetch thread, a
checkpointed history) with the response's block partials computed by the worker beside the
recomputation for all the blocks, for every other one, and for none, the sweep after its kernel
computing the rest (``explicit_adjoint.PARTIALS_WITH_RECOMPUTATION``), interleaved round by round:
the minimum and the median of each, their ratios to all on the worker, and whether the gradients
are the same bits.
    .venv/bin/python benchmarks/adjoint.py --table [--t-end 1.5e-3] [--solvers newmark,verlet,rk4]
"""
import argparse
import os
import time
import tracemalloc

import numpy as np

from topopt_gran.adjoint.gradient import ForwardWithHistory
from topopt_gran.adjoint.history import DEFAULT_MEMORY_MB
from topopt_gran.model import lattice
from topopt_gran.solve.integrators import explicit_adjoint
from topopt_gran.solve.integrators.explicit_adjoint import explicit_newmark_adjoint
from topopt_gran.design import TwoPhase, parametrise
from topopt_gran.model.problem import Problem
from topopt_gran.reduced.functional import OptimizationSpec, ReducedProblem
from topopt_gran.responses.pnorm import NestedPNorm, ParticleEnergy, Target

from speed_3d import best_of  # benchmarks/speed_3d.py, beside this file

DT = {"newmark": 1e-6, "verlet": 5e-8, "rk4": 5e-8}


def problem(t_end, integrator, history, mirror=True):
    """The reduced problem of the all-sites packing: 190 variables (mirror symmetry) or 361."""
    sites = [(r, c) for r in range(19) for c in range(19)]
    pk = lattice.square_packing(20, 20, sites, "tc", striker="centre", v0=0.095)
    sc = pk.scene
    last = np.array([pk.bead(r, 19) for r in range(20)])
    mirror_y = sc.X[pk.bead(9, 0), 1] - lattice.BEAD_RADIUS if mirror else None
    param = parametrise(sc, TwoPhase("tc"), mirror_y=mirror_y)

    def objective():
        return NestedPNorm([Target(ParticleEnergy(last))], S=8, T=8)

    spec = OptimizationSpec(param, objective, x0=np.full(param.n_var, 0.5), integrator=integrator,
                            dt=DT[integrator], history=history)
    return ReducedProblem(Problem("bench", sc, t_end, optimization=spec))


def measure(t_end, integrator, history, repeat):
    warm = problem(40 * DT[integrator], integrator, history)  # compile the kernels and loops
    warm.f(warm.x0)
    warm.grad(warm.x0)
    rp = problem(t_end, integrator, history)
    x = rp.x0
    t0 = time.perf_counter()
    rp.f(x)
    g_first = rp.grad(x)
    first = time.perf_counter() - t0
    fwd, nxt = [], []
    for k in range(repeat):  # forward-only and next gradients interleaved; the minimum of each
        t0 = time.perf_counter()
        rp.evaluate(x)
        fwd.append(time.perf_counter() - t0)
        xk = (0.98 - 0.01 * k) * x  # another design each time: no cached transient
        t0 = time.perf_counter()
        rp.f(xk)
        rp.grad(xk)
        nxt.append(time.perf_counter() - t0)
    fwd, times = min(fwd), [first, min(nxt)]
    # memory in a second, traced run (tracing slows numpy allocations, so it is not timed)
    rp = problem(t_end, integrator, history)
    tracemalloc.start()
    rp.f(x)
    rp.grad(x)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return fwd, times, peak, g_first


# --- issue 18's reference case ------------------------------------------------------------
REF_T_END = 1.5e-3


def _gradient_job(rp, count):
    """``f`` + ``grad`` at a new design each call (no cached transient)."""
    def job():
        count[0] += 1
        x = (0.98 - 0.003 * count[0]) * rp.x0
        rp.f(x)
        rp.grad(x)
    return job


def _timed(fn, clock, key):
    """``fn`` whose calls add their seconds to ``clock[key]``."""
    def timed(*args):
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            clock[key] += time.perf_counter() - t0
    return timed


def _timed_blocks(history, clock):
    """``history.backward_blocks`` whose own time (a segment's recomputation) goes to the clock."""
    blocks = history.backward_blocks

    def timed(n_buffers=1):
        it = blocks(n_buffers)
        while (blk := _timed(next, clock, "recompute")(it, None)) is not None:
            yield blk
    return timed


def split(rp, history):
    """Seconds of each part of one gradient with ``history``, measured in one sweep without the
    prefetch thread: forward with history, recomputation, block partials, sweep kernel (the
    rest of the sweep), parameter vjp."""
    x = rp.x0
    fwd = ForwardWithHistory(rp.scene, rp.spec.objective(), rp.t_end, "verlet", DT["verlet"], rp.props(x),
                             history, pool=rp.history_pool)
    fwd.response.prepare_adjoint()
    clock = {"recompute": 0.0, "partials": 0.0}
    fwd.hist.backward_blocks = _timed_blocks(fwd.hist, clock)
    fwd.response.block_partials = _timed(fwd.response.block_partials, clock, "partials")
    with fwd.integ.run_scope():  # the sweep's arithmetic in a gradient (``Integrator.adjoint``)
        t0 = time.perf_counter()
        sens = explicit_newmark_adjoint(fwd.system, fwd.integ, fwd.hist, fwd.response, DT["verlet"], pipeline=False)
        sweep = time.perf_counter() - t0
    t0 = time.perf_counter()
    rp.param.props_grad_to_x(x, fwd.props_gradient(sens))
    return {"forward+history": fwd.forward_time_s, **clock, "kernel": sweep - clock["recompute"] - clock["partials"],
            "param vjp": time.perf_counter() - t0}


def traced_peak(rp) -> int:
    """Peak traced bytes (tracemalloc) of one ``f`` + ``grad`` of ``rp``."""
    tracemalloc.start()
    _gradient_job(rp, [100])()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def reference(repeat, t_end=REF_T_END):
    """Issue 18 item 5, on 1 and 2 cores in one run (ratios within the same core count)."""
    rps = {h: problem(t_end, "verlet", h, mirror=False) for h in ("auto", "store")}
    for h, rp in rps.items():  # compile the loops; the store-all pool fills
        warm = problem(40 * DT["verlet"], "verlet", h, mirror=False)
        _gradient_job(warm, [0])()
    _gradient_job(rps["store"], [0])()
    print(f"issue 18 reference: 20 x 20, all 361 sites, Verlet, {round(t_end / DT['verlet'])} steps, "
          f"{rps['auto'].n} design variables; "
          f"load average at the start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'cores':>5} {'forward s':>9} {'auto s':>7} {'auto/fwd':>8} {'prefetch':>8} {'on/fwd':>6} "
          f"{'off/fwd':>7} {'store s':>7} {'store/fwd':>9}   split of a gradient (one sweep, no prefetch), s")
    full, count = os.sched_getaffinity(0), [0]  # count: a new design for every gradient
    for cores in (1, 2):
        os.sched_setaffinity(0, set(sorted(full)[:cores]))
        chosen = "on" if explicit_adjoint.prefetch_pays() else "off"
        jobs = {"forward": lambda: rps["auto"].evaluate(rps["auto"].x0), "auto": _gradient_job(rps["auto"], count),
                "on": _prefetch_forced(rps["auto"], count, True), "off": _prefetch_forced(rps["auto"], count, False),
                "store": _gradient_job(rps["store"], count)}
        best = {name: float("inf") for name in jobs}
        parts = {h: {} for h in ("auto", "store")}
        for _ in range(repeat):  # the jobs interleaved, the minimum of each
            for name, job in jobs.items():
                best[name] = min(best[name], best_of(1, job))
            for h in parts:
                for k, v in split(rps[h], h).items():
                    parts[h][k] = min(parts[h].get(k, float("inf")), v)
        fwd = best["forward"]
        text = "; ".join(f"{h}: " + ", ".join(f"{k} {v:.3f}" for k, v in p.items()) for h, p in parts.items())
        print(f"{cores:5d} {fwd:9.3f} {best['auto']:7.3f} {best['auto'] / fwd:8.2f} {chosen:>8} {best['on'] / fwd:6.2f} "
              f"{best['off'] / fwd:7.2f} {best['store']:7.3f} {best['store'] / fwd:9.2f}   {text}")
    os.sched_setaffinity(0, full)
    peaks = {h: traced_peak(problem(t_end, "verlet", h, mirror=False)) / 1e6 for h in ("auto", "store")}
    print(f"peak traced memory of a gradient: auto (budget {DEFAULT_MEMORY_MB:g} MB) {peaks['auto']:.1f} MB, "
          f"store-all {peaks['store']:.1f} MB; load average at the end {os.getloadavg()[0]:.2f}")


def _prefetch_forced(rp, count, on: bool):
    """A gradient job whose sweep runs with the prefetch thread (``on``) or without, whatever
    ``prefetch_pays`` would choose."""
    job = _gradient_job(rp, count)

    def forced():
        real = explicit_adjoint.prefetch_pays
        explicit_adjoint.prefetch_pays = lambda: on
        try:
            job()
        finally:
            explicit_adjoint.prefetch_pays = real
    return forced


def partials_side(repeat, t_end=REF_T_END):
    """``--partials``: the default gradient with the partials on either side (see the docstring)."""
    rp = problem(t_end, "verlet", "auto", mirror=False)
    count = [0]
    _gradient_job(problem(40 * DT["verlet"], "verlet", "auto", mirror=False), [0])()
    shares = (1.0, 0.5, 0.0)
    times, grads = {share: [] for share in shares}, {}
    real = explicit_adjoint.PARTIALS_WITH_RECOMPUTATION
    try:
        for r in range(repeat + 1):  # the first round warms up and gives the gradients compared
            for side in shares:
                explicit_adjoint.PARTIALS_WITH_RECOMPUTATION = side
                t0 = time.perf_counter()
                if r == 0:
                    rp.f(rp.x0)
                    grads[side] = rp.grad(rp.x0)
                    continue
                _gradient_job(rp, count)()
                times[side].append(time.perf_counter() - t0)
    finally:
        explicit_adjoint.PARTIALS_WITH_RECOMPUTATION = real
    print(f"issue 18 reference gradient ({round(t_end / DT['verlet'])} Verlet steps, {rp.n} variables, "
          f"prefetch {'on' if explicit_adjoint.prefetch_pays() else 'off'}), {repeat} interleaved rounds, s:")
    for side in shares:
        name = f"{side:.1f} of the blocks on the worker (beside the recomputation), the rest on the sweep"
        print(f"  partials: {name:75s} min {min(times[side]):.3f}  median {np.median(times[side]):.3f}")
    for side in shares[1:]:
        print(f"  {side:.1f} / 1.0: min {min(times[side]) / min(times[1.0]):.3f}, median "
              f"{np.median(times[side]) / np.median(times[1.0]):.3f}")
    print(f"  same gradient bits: {all(np.array_equal(grads[1.0], grads[side]) for side in shares)}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--table", action="store_true", help="the per-solver table instead of the reference case")
    ap.add_argument("--t-end", type=float, default=1.5e-3)
    ap.add_argument("--solvers", default="newmark,verlet,rk4")
    ap.add_argument("--repeat", type=int, default=3, help="forward and next-gradient runs (minimum taken)")
    ap.add_argument("--partials", action="store_true", help="only the partials' side, worker against sweep")
    args = ap.parse_args()
    if args.partials:
        partials_side(args.repeat)
        return
    if not args.table:
        reference(args.repeat, args.t_end)
        return
    print(f"20 x 20 packing, 361 TC sites at x = 0.5, t_end = {args.t_end:g} s, 190 design variables")
    print(f"{'solver':8s} {'history':10s} {'forward s':>9s} {'grad 1st s':>10s} {'grad next s':>11s} "
          f"{'1st/fwd':>7s} {'next/fwd':>8s} {'peak MB':>8s}")
    rows = {}
    for integ in args.solvers.split(","):
        for hist in ("store", "checkpoint"):
            fwd, (g1, g2), mem, g = rows[integ, hist] = measure(args.t_end, integ, hist, args.repeat)
            print(f"{integ:8s} {hist:10s} {fwd:9.3f} {g1:10.3f} {g2:11.3f} {g1 / fwd:7.2f} {g2 / fwd:8.2f} "
                  f"{mem / 1e6:8.1f}")
        s, c = rows[integ, "store"], rows[integ, "checkpoint"]
        diff = np.abs(s[3] - c[3]).max() / np.abs(s[3]).max()
        print(f"{integ:8s} checkpoint/store: memory {c[2] / s[2]:.3f}, time (next) {c[1][1] / s[1][1]:.2f}, "
              f"gradients agree to {diff:.1e}")
    if ("verlet", "store") in rows:
        steps = int(round(args.t_end / DT["verlet"]))
        for hist in ("store", "checkpoint"):
            _, (g1, g2), mem, _ = rows["verlet", hist]
            print(f"verlet {steps} steps, {hist}: gradient {g2:.2f} s (first {g1:.2f} s), {mem / 1e9:.3f} GB; "
                  f"JAX reference 2 s, 0.6 GB: {2.0 / g2:.1f}x faster, {0.6e9 / mem:.1f}x leaner")


if __name__ == "__main__":
    main()
