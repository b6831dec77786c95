"""What subnormal arithmetic cost the explicit loop, and what flushing it gains (issue 18).

Ahead of the wave in a packing without precompression the gaps, forces and velocities that the
front reaches shrink super-exponentially, so every step a few dozen of them are subnormal (below
2.2e-308), and an x86 core handles each operation on one in a microcode assist. Runs now step with
FTZ and DAZ on (``topopt_gran/solve/subnormals.py``); ``TOPOPT_GRAN_SUBNORMALS=keep`` steps with
IEEE gradual underflow. For `speed.py`'s packings this prints, in one sitting:

- ``subnormal/step``: the subnormal values in the states (u, v, a) a step holds, on average, with
  them kept (a rows run over the same steps);
- the bare Verlet forward in us/step with them kept and flushed (rounds interleaved, minimum of
  ``--repeat``), and the ratio kept / flushed;
- the same for a user's forward with the `dispersion` response (the values loop);
- ``max |d|``: the largest difference between the two runs' end states (u, v, a), and the largest
  value, for scale.

    .venv/bin/python benchmarks/subnormals.py [--sizes 20,50] [--kinds none,all] [--repeat 5]
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes, the runs and the CPU's name)

from topopt_gran.solve import subnormals  # noqa: E402

TINY = np.finfo(float).tiny


@contextlib.contextmanager
def setting(value: str):
    before = os.environ.get(subnormals.ENV)
    os.environ[subnormals.ENV] = value
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(subnormals.ENV)
        else:
            os.environ[subnormals.ENV] = before


def subnormals_per_step(system, scene, steps: int) -> float:
    count = [0]

    def hook(n, s):
        count[0] += sum(int(((x != 0) & (np.abs(x) < TINY)).sum()) for x in (s.u, s.v, s.a))

    with setting("keep"):
        speed.simulate(scene, steps * speed.DT["verlet"], "verlet", speed.DT["verlet"], system=system, step_hook=hook,
                       energy_drift=False, stability_check="off", preflight=False)
    return count[0] / steps


def measure(n: int, kind: str, args) -> dict:
    pk = speed.packing(n, kind)
    system = speed.System(pk.scene)
    steps = max(20, int(args.updates / speed.n_contacts(system)))
    jobs = {"bare": lambda: speed.forward(system, pk.scene, steps),
            "response": lambda: speed.forward(system, pk.scene, steps, [speed.response(pk)])}
    best = {}
    for value in ("keep", "flush"):  # compile and warm both
        with setting(value):
            for job in jobs.values():
                job()
    for _ in range(args.repeat):
        for value in ("keep", "flush"):
            with setting(value):
                for name, job in jobs.items():
                    best[name, value] = min(best.get((name, value), np.inf), job())
    ends = {}
    for value in ("keep", "flush"):
        with setting(value):
            ends[value] = speed._simulate(system, pk.scene, steps).final_state
    diff = max(np.abs(getattr(ends["keep"], f) - getattr(ends["flush"], f)).max() for f in ("u", "v", "a"))
    scale = max(np.abs(getattr(ends["keep"], f)).max() for f in ("u", "v", "a"))
    return {"scene": f"{n}x{n} {kind}", "steps": steps, "subnormal/step": subnormals_per_step(system, pk.scene, steps),
            **{f"{name} {value} us": 1e6 * t / steps for (name, value), t in best.items()},
            "max |d|": diff, "max |value|": scale}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="20,50")
    ap.add_argument("--kinds", default="none,all")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--updates", type=float, default=5e7, help="contact updates a run (its steps: this / contacts)")
    args = ap.parse_args()
    print(f"subnormals kept vs flushed, minimum of {args.repeat} interleaved rounds ({speed.cpu_model()})")
    print(f"{'scene':>12} {'steps':>6} {'subn/step':>9} {'bare keep':>9} {'flush':>7} {'ratio':>6} "
          f"{'resp keep':>9} {'flush':>7} {'ratio':>6} {'max |d|':>9} {'max |x|':>9}")
    for n in (int(s) for s in args.sizes.split(",")):
        for kind in args.kinds.split(","):
            r = measure(n, kind, args)
            print(f"{r['scene']:>12} {r['steps']:>6} {r['subnormal/step']:>9.1f} {r['bare keep us']:>9.2f} "
                  f"{r['bare flush us']:>7.2f} {r['bare keep us'] / r['bare flush us']:>6.2f} "
                  f"{r['response keep us']:>9.2f} {r['response flush us']:>7.2f} "
                  f"{r['response keep us'] / r['response flush us']:>6.2f} {r['max |d|']:>9.2g} {r['max |value|']:>9.2g}",
                  flush=True)
    print("us/step: the bare Verlet forward (bare) and a forward with the dispersion response (resp); ratio: kept / "
          "flushed; subn/step: subnormal values in a step's u, v, a when kept; max |d|: the end states' largest "
          "difference")


if __name__ == "__main__":
    main()
