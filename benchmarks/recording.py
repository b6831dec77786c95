"""The `dispersion` response recorded inside the Verlet loop against read from columns (issue 18, item 2).

A run whose observers all describe their values (``Observer.recordings``) computes them in the
loop beside the force pass (``explicit.verlet_values``, ``topopt_gran.solve.recording``); before,
and still where the loop cannot, the loop wrote the observed columns of every state and the
observer evaluated them block by block (``verlet_columns`` + ``record_block``). On `speed.py`'s
square packings, per scene and round, back to back: the bare forward, the forward with the
response recorded in the loop, and the same with the recording switched off (``recording.plan``
returning None, so the run reads columns). Printed: us/step of each (minimum over the rounds) and
each recording's cost over the bare run, the median over the rounds of the paired ratios (what
`speed.py`'s obs cost reports), with the objective of both runs (they must be the same bits).

    .venv/bin/python benchmarks/recording.py [--sizes 20,50,100,200] [--kinds none,all] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes, the response and the timed forward run)

from topopt_gran.solve import recording  # noqa: E402


def _columns_forward(system, pk, steps):
    """The forward run with the response read from columns (the recording in the loop off)."""
    real = recording.plan
    recording.plan = lambda system, observers: None
    try:
        return _forward(system, pk, steps)
    finally:
        recording.plan = real


def _forward(system, pk, steps):
    obs = speed.response(pk)
    run = speed._simulate(system, pk.scene, steps, [obs])
    return run.wall_time_s, obs.value()


def measure(n: int, kind: str, repeat: int, updates: float) -> dict:
    pk = speed.packing(n, kind)
    system = speed.System(pk.scene)
    steps = max(20, int(updates / speed.n_contacts(system)))
    speed.forward(system, pk.scene, 20)  # compile or load every loop first
    _forward(system, pk, 20)
    _columns_forward(system, pk, 20)
    times = {"bare": [], "in loop": [], "columns": []}
    values = {}
    for _ in range(repeat):
        times["bare"].append(speed.forward(system, pk.scene, steps))
        t, values["in loop"] = _forward(system, pk, steps)
        times["in loop"].append(t)
        t, values["columns"] = _columns_forward(system, pk, steps)
        times["columns"].append(t)
    bare = np.array(times["bare"])
    return {"scene": f"{n}x{n} {kind}", "steps": steps,
            **{f"{k} us": 1e6 * min(v) / steps for k, v in times.items()},
            **{f"{k} cost": float(np.median(np.array(times[k]) / bare - 1.0)) for k in ("in loop", "columns")},
            "same objective": values["in loop"] == values["columns"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,50,100,200")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--updates", type=float, default=5e7, help="contact updates per timed run (as speed.py)")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"the dispersion response in the loop vs from columns, {args.repeat} rounds; load average {load:.2f}")
    print(f"{'scene':>13} {'steps':>6} {'bare us':>8} {'loop us':>8} {'cols us':>8} {'in loop':>8} {'columns':>8}  same objective")
    for kind in args.kinds.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            r = measure(n, kind, args.repeat, args.updates)
            print(f"{r['scene']:>13} {r['steps']:>6} {r['bare us']:>8.2f} {r['in loop us']:>8.2f} {r['columns us']:>8.2f} "
                  f"{100 * r['in loop cost']:>7.1f}% {100 * r['columns cost']:>7.1f}%  {r['same objective']}", flush=True)
    print("us: minimum over the rounds; in loop, columns: the recording's cost over the bare run, median of the "
          "rounds' paired ratios (goal <= 10 %)")


if __name__ == "__main__":
    main()
