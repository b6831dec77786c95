"""The `dispersion` response recorded inside the Verlet loop against read from columns (issue 18, item 2).

A run whose observers all describe their values (``Observer.recordings``) computes them in the
loop beside the force pass (``explicit.verlet_values``, ``topopt_gran.solve.recording``); before,
and still where the loop cannot, the loop wrote the observed columns of every state and the
observer evaluated them block by block (``verlet_columns`` + ``record_block``). On `speed.py`'s
square packings, per scene and round, back to back: the bare forward, the forward with the
response recorded in the loop, and the same with the recording switched off (``recording.plan``
returning None, so the run reads columns), and in the loop again with the response told
``forward_only()`` (no per-step values kept for a sweep). Printed: us/step of each (minimum over the rounds) and
each recording's cost over the bare run, the median over the rounds of the paired ratios (what
`speed.py`'s obs cost reports), with the objective of both runs (they must be the same bits).

``--parts``: where the in-loop recording's time goes, per scene. The values loop is timed beside
a copy of it (``values_without``, a template compiled the same way) run three times, each time
leaving out one part -- the targets' kinetic energies at the step's end, their elements'
energies, the sharing of those out to the targets -- and the bare loop, all on the same start
for the same steps: each part's cost is the loop's time minus the copy's, per step and as a
share of the bare step. ``skeleton`` is the copy with all three skipped against the bare loop:
its parts are still compiled in, behind the switch ``skip``, and that alone costs the copy a few %
(stop 33). ``compiled out`` is the loop against ``values_none``, the same loop with the three parts
not written at all (within a few tenths of a % of the bare loop): the three parts as the loop pays
them.

    .venv/bin/python benchmarks/recording_cost.py [--sizes 20,50,100,200] [--kinds none,all] [--repeat 5] [--parts]
        [--rows N]
    .venv/bin/python benchmarks/recording_cost.py --sums [--repeat 5]
    .venv/bin/python benchmarks/recording_cost.py --drift [--sizes ...] [--kinds ...] [--repeat 5]
    .venv/bin/python benchmarks/recording_cost.py --kernels [--repeat 5]

``--sums``: the p-norm's time sums (``responses.kernels.pnorm_accumulate``) against the former
kernel, written here (``sums_per_value``), on blocks of 256 rows: ns per value, their ratio, and
whether the two give the same bits.

``--drift``: ``simulate``'s default energy drift (``EnergyDrift``, on unless a caller turns it
off), alone and beside the response: its cost over the bare run, recorded in the loop (the
system's total energy, ``explicit._total_kinetic`` plus the force pass's potential energy) and
read from whole rows as before (the recording switched off).

``--kernels``: the kernels a recording run calls every step against their former forms: the
Hertz energy kernels written out for d = 2 against the generic ones (on the `dispersion` targets'
elements; the same bits), and the drift's kinetic sum against a fixed-order copy with numba's
default error model (``kinetic_in_order``).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import numpy as np
from numba import njit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes, the response and the timed forward run)

from topopt_gran.responses import kernels  # noqa: E402
from topopt_gran.solve import recording, subnormals  # noqa: E402
from topopt_gran.solve.compiled import fixed_infinite, loop_factory  # noqa: E402
from topopt_gran.solve.integrators import explicit  # noqa: E402
from topopt_gran.solve.simulate import simulate  # noqa: E402
from topopt_gran.solve.integrators.explicit import (_ended_kinetic, _shared, _verlet_end,  # noqa: E402
                                                     _verlet_predict)


# --- the values loop less one part (a template, as explicit.verlet_values) -------------------
#: the parts the copy can leave out, by the ``skip`` it takes
VARIANTS = {"kinetic": 0, "energies": 1, "sharing": 2}
#: the copy with all three left out (``skip = 3``, a literal in the template): what is left is the
#: loop itself, the bare step plus the calls and the p-norm's sums between them
SKELETON = 3


def values_without(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, dofs, mass, edatas, offsets, ebuf,
                   pair_element, pair_item, pair_share, totals, S, skip):
    """``explicit.verlet_values`` with its part ``skip`` (``VARIANTS``) left out."""
    f = out.reshape(u.shape[0])
    Ux = u.reshape(out.shape)
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(S.shape[0]):
        force_without_energy(Ux, datas, out)  # noqa: F821  (the generated module's, as the loop's with no totals)
        if skip != 0 and skip != 3:
            _ended_kinetic(r, dofs, mass, v, f, M_inf, c_v1, S)
        if skip != 1 and skip != 3:
            energies(Ux, edatas, offsets, ebuf)  # noqa: F821
        if skip != 2 and skip != 3:
            _shared(r, pair_element, pair_item, pair_share, ebuf, S)
        _verlet_end(r == S.shape[0] - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)
    return S.shape[0]


def values_none(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, out, dofs, mass, edatas, offsets, ebuf,
                pair_element, pair_item, pair_share, totals, S):
    """``values_without`` with no part written at all (not skipped behind a switch): the loop alone."""
    f = out.reshape(u.shape[0])
    Ux = u.reshape(out.shape)
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(S.shape[0]):
        force_without_energy(Ux, datas, out)  # noqa: F821
        _verlet_end(r == S.shape[0] - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)
    return S.shape[0]


# --- the p-norm's time sums against the former kernel (``--sums``) ---------------------------
@njit(cache=True)
def sums_per_value(S, w, T, M, acc):
    """``kernels.pnorm_accumulate`` as it was to stop 29: the power taken value by value (numba's
    loop for an int exponent, inside the loop over the items, which it keeps from vectorising)."""
    m = S.shape[1]
    peak = M.copy()
    for b in range(S.shape[0]):
        if w[b] > 0.0:
            for j in range(m):
                if S[b, j] > peak[j] or S[b, j] != S[b, j]:
                    peak[j] = S[b, j]
    safe, total = np.empty(m), np.empty(m)
    for j in range(m):
        safe[j] = peak[j] if peak[j] > 0.0 else 1.0
        total[j] = acc[j] * (M[j] / safe[j]) ** T
    for b in range(S.shape[0]):
        if w[b] > 0.0:
            for j in range(m):
                total[j] += w[b] * (S[b, j] / safe[j]) ** T
    for j in range(m):
        acc[j] = total[j]
        M[j] = peak[j]


def sums(repeat: int) -> None:
    """ns per value of the p-norm's sums (blocks of 256 rows, 16 of them) for the targets of
    speed.py's scenes (20, 50, 100, 200 beads), T = 8 and 2.5, and whether they are the same bits."""
    rng = np.random.default_rng(0)
    print("the p-norm's time sums, blocks of 256 rows: ns per value (minimum of the rounds)")
    print(f"{'items':>5} {'T':>4} {'per value':>9} {'by rows':>8} {'ratio':>6}  same bits")
    for T in (8, 2.5):
        for m in (20, 50, 100, 200):
            S = rng.uniform(0, 1, (4096, m)) * rng.uniform(0, 1, (4096, 1)) ** 3
            w = np.ones(len(S))
            best, results = {}, {}
            for name, kernel in (("per value", sums_per_value), ("by rows", kernels.pnorm_accumulate)):
                for _ in range(repeat + 1):
                    M, acc = np.zeros(m), np.zeros(m)
                    t0 = time.perf_counter()
                    for lo in range(0, len(S), 256):
                        kernel(S[lo:lo + 256], w[lo:lo + 256], kernels.power_exponent(T), M, acc)
                    best[name] = min(best.get(name, np.inf), (time.perf_counter() - t0) / S.size)
                results[name] = (M, acc)
            same = all(np.array_equal(a, b) for a, b in zip(results["per value"], results["by rows"]))
            print(f"{m:>5} {T:>4} {1e9 * best['per value']:>9.2f} {1e9 * best['by rows']:>8.2f} "
                  f"{best['per value'] / best['by rows']:>6.2f}  {same}")


# --- the kernels a recording run calls every step, against their former forms (``--kernels``) ----
@njit(cache=True)
def kinetic_in_order(v, f, M, free, c_v1):
    """``explicit._total_kinetic`` summed in a fixed order with numba's default error model (its
    zero-divisor test on every division): the form it would have without its two options."""
    total = 0.0
    for i in range(v.shape[0]):
        x = v[i] + c_v1 * (-(f[i] * free[i]) / M[i])
        total += M[i] * (x * x)
    return 0.5 * total


@njit
def _calls(kernel, n, U, data, out):
    """``n`` calls of an energy kernel from compiled code (as the loop calls it: no dispatch)."""
    for _ in range(n):
        kernel(U, *data, out)


def _per_call(call, calls: int, repeat: int) -> float:
    """Seconds per call of ``call()`` (the minimum of the rounds of ``calls`` calls)."""
    call()
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            call()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def kernels_table(repeat: int) -> None:
    """The energy kernels of the 20 x 20 `dispersion` targets' elements (the subsets a recording
    run evaluates every step), generic against written out for d = 2, at the state 3000 steps
    after the impact; and the energy drift's kinetic sum over every dof of the 20 x 20 packing with
    all sites, ``_total_kinetic`` against ``kinetic_in_order``."""
    from topopt_gran.elements.hertz_sphere import _lin_energies, _lin_energies_2d
    from topopt_gran.elements.hertz_wall import _wall_energies, _wall_energies_2d

    pk = speed.packing(20, "none")
    system = speed.System(pk.scene)
    obs = speed.response(pk)
    obs.start(system, 1, speed.DT["verlet"])
    plan = recording.plan(system, [obs])
    U = speed._simulate(system, pk.scene, 3000).final_state.u.reshape(system.n, system.dim)
    datas, offsets, ebuf = plan.loop_data[2], plan.loop_data[3], plan.loop_data[4]
    written = {_lin_energies_2d: _lin_energies, _wall_energies_2d: _wall_energies}
    print("energy kernels of the 20x20 none targets' elements, ns per call from compiled code (minimum of the rounds)")
    print(f"{'kernel':>18} {'elements':>8} {'generic':>8} {'d = 2':>8} {'ratio':>6}  same bits")
    for kernel, data, lo, hi in zip(plan._kernels.energy, datas, offsets[:-1], offsets[1:]):
        generic, out, ref = written[kernel], ebuf[lo:hi], np.empty(hi - lo)
        t_generic = _per_call(lambda: _calls(generic, 20000, U, data, ref), 10, repeat) / 20000
        t_2d = _per_call(lambda: _calls(kernel, 20000, U, data, out), 10, repeat) / 20000
        print(f"{kernel.__name__:>18} {hi - lo:>8} {1e9 * t_generic:>8.1f} {1e9 * t_2d:>8.1f} "
              f"{t_generic / t_2d:>6.2f}  {np.array_equal(out, ref)}")
    pk = speed.packing(20, "all")
    system = speed.System(pk.scene)
    state = speed._simulate(system, pk.scene, 3000).final_state
    f = np.random.default_rng(0).standard_normal(system.ndof)
    args = (state.v, f, system.M, system.free.astype(float), 0.5 * speed.DT["verlet"])
    fast = (state.v, f, system.M, fixed_infinite(system.M, system.free), 0.5 * speed.DT["verlet"])
    t_in_order = _per_call(lambda: kinetic_in_order(*args), 20000, repeat)
    t_fast = _per_call(lambda: explicit._total_kinetic(*fast), 20000, repeat)
    print(f"the drift's kinetic sum, 20x20 all ({system.ndof} dofs), ns per dof: in order {1e9 * t_in_order / system.ndof:.2f}, "
          f"_total_kinetic {1e9 * t_fast / system.ndof:.2f}, ratio {t_in_order / t_fast:.2f}, relative difference "
          f"{abs(kinetic_in_order(*args) / explicit._total_kinetic(*fast) - 1):.1e}")


@contextlib.contextmanager
def _recording_off(off: bool = True):
    """Runs inside read columns or rows as before the recording in the loop (``recording.plan``
    finding no plan), if ``off``."""
    real = recording.plan
    if off:
        recording.plan = lambda system, observers: None
    try:
        yield
    finally:
        recording.plan = real


def _columns_forward(system, pk, steps):
    """The forward run with the response read from columns (the recording in the loop off)."""
    with _recording_off():
        return _forward(system, pk, steps)


def _forward(system, pk, steps, forward_only=False):
    obs = speed.response(pk)
    if forward_only:
        obs.forward_only()
    run = speed._simulate(system, pk.scene, steps, [obs])
    return run.wall_time_s, obs.value()


def measure(n: int, kind: str, repeat: int, updates: float) -> dict:
    pk = speed.packing(n, kind)
    system = speed.System(pk.scene)
    steps = max(20, int(updates / speed.n_contacts(system)))
    speed.forward(system, pk.scene, 20)  # compile or load every loop first
    _forward(system, pk, 20)
    _columns_forward(system, pk, 20)
    times = {"bare": [], "in loop": [], "columns": [], "forward only": []}
    values = {}
    for _ in range(repeat):
        times["bare"].append(speed.forward(system, pk.scene, steps))
        t, values["in loop"] = _forward(system, pk, steps)
        times["in loop"].append(t)
        t, values["columns"] = _columns_forward(system, pk, steps)
        times["columns"].append(t)
        t, values["forward only"] = _forward(system, pk, steps, forward_only=True)
        times["forward only"].append(t)
    bare = np.array(times["bare"])
    return {"scene": f"{n}x{n} {kind}", "steps": steps,
            **{f"{k} us": 1e6 * min(v) / steps for k, v in times.items()},
            **{f"{k} cost": float(np.median(np.array(times[k]) / bare - 1.0)) for k in ("in loop", "columns",
                                                                                         "forward only")},
            "same objective": values["in loop"] == values["columns"] == values["forward only"]}


def _drift_run(system, pk, steps, response: bool, in_loop: bool) -> float:
    """Seconds of a plain ``simulate`` (its default energy drift on) with or without the response,
    the drift recorded in the loop or (``in_loop`` False) read from whole rows as before."""
    with _recording_off(not in_loop):
        return simulate(pk.scene, steps * speed.DT["verlet"], "verlet", speed.DT["verlet"],
                        observers=[speed.response(pk)] if response else [], system=system,
                        stability_check="off", preflight=False).wall_time_s


def drift(n: int, kind: str, repeat: int, updates: float) -> dict:
    """The energy drift's cost over a bare run: alone and beside the response, in the loop and by rows."""
    pk = speed.packing(n, kind)
    system = speed.System(pk.scene)
    steps = max(20, int(updates / speed.n_contacts(system)))
    runs = {"bare": lambda: speed.forward(system, pk.scene, steps),
            **{f"{what} {where}": (lambda r=(what == "with response"), i=(where == "in loop"):
                                   _drift_run(system, pk, steps, r, i))
               for what in ("alone", "with response") for where in ("in loop", "by rows")}}
    for run in runs.values():
        run()  # compile or load every loop first
    times = {k: [] for k in runs}
    for _ in range(repeat):
        for k, run in runs.items():
            times[k].append(run())
    bare = np.array(times["bare"])
    return {"scene": f"{n}x{n} {kind}", "bare us": 1e6 * min(times["bare"]) / steps,
            **{k: float(np.median(np.array(v) / bare - 1.0)) for k, v in times.items() if k != "bare"}}


def report_drift(rows) -> None:
    print("simulate's default energy drift: its cost over the bare run (median of the rounds' paired ratios)")
    keys = [k for k in rows[0] if k not in ("scene", "bare us")]
    print(f"{'scene':>13} {'bare us':>8} " + " ".join(f"{k:>22}" for k in keys))
    for r in rows:
        print(f"{r['scene']:>13} {r['bare us']:>8.2f} " + " ".join(f"{100 * r[k]:>21.1f}%" for k in keys))


def parts(n: int, kind: str, repeat: int, updates: float) -> dict:
    """us/step of each part of the in-loop recording (the values loop less the copy without it)."""
    pk = speed.packing(n, kind)
    system = speed.System(pk.scene)
    rows = 4096
    steps = rows * max(1, int(updates / speed.n_contacts(system)) // rows)
    obs = speed.response(pk)
    obs.start(system, steps, speed.DT["verlet"])
    plan = recording.plan(system, [obs])
    rc = plan.compiled(system)
    without = loop_factory(values_without)(rc)
    loops = {"values": explicit.values_loop(rc),
             **{k: (lambda *args, skip=skip: without(*args, skip)) for k, skip in
                {**VARIANTS, "skeleton": SKELETON}.items()},
             "none": loop_factory(values_none)(rc)}
    consts = explicit.verlet_constants(type("Verlet", (), {"beta": 0.0, "gamma": 0.5})(), system, speed.DT["verlet"])
    cs = system.compiled
    bare = explicit.bare_loop(cs)

    def run(name):
        u, a = np.zeros(system.ndof), np.zeros(system.ndof)
        v = pk.scene.velocity0.ravel().astype(float).copy()
        out, S = np.zeros((system.n, system.dim)), np.zeros((rows, plan.n_items))
        plan.loop_data[4][:] = 0.0  # the element energies a copy without them would read (no garbage, no denormals)
        t0 = time.perf_counter()
        if name == "bare":
            bare(u, v, a, system.M, *consts, cs.datas, out, steps)
        else:
            for _ in range(steps // rows):
                loops[name](u, v, a, system.M, *consts, cs.datas, out, *plan.loop_data, S)
        return time.perf_counter() - t0

    names = ["bare", *loops]
    for name in names:
        run(name)
    best = {name: float("inf") for name in names}
    for _ in range(repeat):  # interleaved rounds: each name's minimum under the same spread of load
        for name in names:
            best[name] = min(best[name], run(name) / steps)
    return {"scene": f"{n}x{n} {kind}", "items": plan.n_items, "elements": len(plan.loop_data[4]),
            "bare": 1e6 * best["bare"], "values": 1e6 * best["values"],
            **{k: 1e6 * (best["values"] - best[k]) for k in VARIANTS},
            "all three": 1e6 * (best["values"] - best["skeleton"]), "skeleton": 1e6 * (best["skeleton"] - best["bare"]),
            "compiled out": 1e6 * (best["values"] - best["none"])}


def report_parts(rows) -> None:
    print("where the in-loop recording's time goes: us/step (share of the bare step)")
    columns = [*VARIANTS, "all three", "skeleton", "compiled out"]
    print(f"{'scene':>13} {'items':>5} {'elements':>8} {'bare':>7} {'loop':>7} " + " ".join(f"{k:>15}" for k in columns))
    for r in rows:
        cells = " ".join(f"{r[k]:>6.3f} ({100 * r[k] / r['bare']:4.1f}%)" for k in columns)
        print(f"{r['scene']:>13} {r['items']:>5} {r['elements']:>8} {r['bare']:>7.2f} {r['values']:>7.2f} {cells}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,50,100,200")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--updates", type=float, default=5e7, help="contact updates per timed run (as speed.py)")
    ap.add_argument("--parts", action="store_true", help="also time each part of the in-loop recording")
    ap.add_argument("--rows", type=int, help="steps per compiled call of the in-loop recording (default: "
                                             "recording.block_rows, up to 4096; 256: the column path's)")
    ap.add_argument("--sums", action="store_true", help="only time the p-norm's sums against the former kernel")
    ap.add_argument("--kernels", action="store_true", help="only time the energy kernels and the drift's "
                                                           "kinetic sum against their former forms")
    ap.add_argument("--drift", action="store_true", help="only time simulate's default energy drift, in the "
                                                         "loop and by rows")
    args = ap.parse_args()
    if args.sums:
        sums(args.repeat)
        return
    if args.kernels:
        kernels_table(args.repeat)
        return
    if args.drift:
        report_drift([drift(n, kind, args.repeat, args.updates) for kind in args.kinds.split(",")
                      for n in (int(s) for s in args.sizes.split(","))])
        return
    if args.rows:
        recording.block_rows = lambda n_items: args.rows
    load = os.getloadavg()[0]
    print(f"the dispersion response in the loop vs from columns, {args.repeat} rounds; load average {load:.2f} ({speed.cpu_model()})")
    print(f"{'scene':>13} {'steps':>6} {'bare us':>8} {'loop us':>8} {'cols us':>8} {'in loop':>8} {'columns':>8} "
          f"{'fwd only':>8}  same objective")
    for kind in args.kinds.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            r = measure(n, kind, args.repeat, args.updates)
            print(f"{r['scene']:>13} {r['steps']:>6} {r['bare us']:>8.2f} {r['in loop us']:>8.2f} {r['columns us']:>8.2f} "
                  f"{100 * r['in loop cost']:>7.1f}% {100 * r['columns cost']:>7.1f}% {100 * r['forward only cost']:>7.1f}%  "
                  f"{r['same objective']}", flush=True)
    print("us: minimum over the rounds; in loop, columns: the recording's cost over the bare run, median of the "
          "rounds' paired ratios (goal <= 10 %); fwd only: in loop, the response told forward_only() (no per-step "
          "values kept for a sweep, as ReducedProblem.evaluate runs it)")
    if args.parts:
        import recording_cost as module  # this file by its name: the copies' templates must be importable (cached)

        report_parts([module.parts(n, kind, args.repeat, args.updates)
                      for kind in args.kinds.split(",") for n in (int(s) for s in args.sizes.split(","))])


if __name__ == "__main__":
    with subnormals.flushed():  # the arithmetic of a run (``Integrator.run_scope``)
        main()
