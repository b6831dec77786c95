"""A whole bare Verlet run with the state in structure-of-arrays layout and the sphere contacts in
runs of one direction, against the loops' bare run (issue 18, item 1).

The layout issue 18 asks for: the state as structure of arrays (all x, then all y), the contacts
grouped by direction so that the per-contact work has no scatter conflict. Here the sphere
contacts are sorted by the offset ``j - i`` of their particles and then by ``i``; a run is a
stretch of consecutive contacts whose ``i`` and ``j`` both count up by one (a row of horizontal
contacts, a column of vertical ones, a row of intruder contacts of one diagonal). Within a run the
particles of one end are one contiguous range, so the force pass loads ``u`` and stores ``f`` with
contiguous vector instructions and no gather: per tile of 64 contacts, the forces
(``F = A s^{3/2}`` on ``max(s, 0)``, every contact's square root, vectorised) go to a stack buffer,
then one pass subtracts them from the ``j`` ends and one adds them to the ``i`` ends. The first
pass is the end that comes first in the scalar order, so the run's sums are those of the loops'
scalar kernel on the sorted contacts, bit for bit (checked on one force pass). Two forms: ``runs``
adds every tile; ``skip`` leaves out the two passes of a tile none of whose contacts is compressed
(its forces, computed, are zeros; the scalar kernel's branch skips them per contact). The wall contacts stay a scalar
loop (few; two walls can share a corner particle). The dof pass is the loops'
(``explicit._verlet_end_start``'s expressions) over the two halves of the state.

The sort changes each particle's order of summation from the scene's contact order, so the run
differs from ours by rounding; printed: the largest difference of the end displacements
relative to the largest displacement. Times: the minimum over ``--repeat`` rounds, ours
(``speed.forward``: ``simulate`` with no observer) and this loop interleaved, both with subnormals
flushed as a run steps. Printed per scene: us a step and contact updates a second of each, our
time over theirs, the runs and their mean length.

    .venv/bin/python benchmarks/direction_runs.py [--sizes 20,50] [--kinds all,none] [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from numba import carray, njit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes and our run)
from by_particle import _stack_doubles  # noqa: E402  (a stack tile that LLVM knows aliases nothing)

from topopt_gran.elements.hertz_sphere import _lin_add_force_2d  # noqa: E402
from topopt_gran.solve import subnormals  # noqa: E402
from topopt_gran.solve.integrators import make_integrator  # noqa: E402
from topopt_gran.solve.integrators.explicit import _verlet_end, _verlet_predict, verlet_constants  # noqa: E402

TILE = 64


@njit(error_model="numpy")
def _runs_force(u0, u1, runs, ex, ey, d0, A, f0, f1, skip_open):
    """The sphere contacts' forces added to ``(f0, f1)``, run by run (``runs``: first and end
    contact, first ``i``, first ``j``, unsigned), each tile vectorised; ``skip_open``: a tile
    with no compressed contact is not added (its forces are zeros)."""
    bx = carray(_stack_doubles(64), (64,))
    by = carray(_stack_doubles(64), (64,))
    for r in range(runs.shape[0]):
        k0, k1, i0, j0 = runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3]
        for c0 in range(k0, k1, 64):
            m = min(np.uint64(64), k1 - c0)
            a0 = i0 + (c0 - k0)
            b0 = j0 + (c0 - k0)
            closed = 0
            for t in range(m):
                k = c0 + t
                s = d0[k] + (u0[a0 + t] - u0[b0 + t]) * ex[k] + (u1[a0 + t] - u1[b0 + t]) * ey[k]
                closed |= s > 0.0
                s = max(s, 0.0)
                F = A[k] * s * np.sqrt(s)
                bx[t] = F * ex[k]
                by[t] = F * ey[k]
            if skip_open and closed == 0:
                continue
            if j0 > i0:  # a particle of both ends is a j end first in the scalar order
                for t in range(m):
                    f0[b0 + t] -= bx[t]
                    f1[b0 + t] -= by[t]
                for t in range(m):
                    f0[a0 + t] += bx[t]
                    f1[a0 + t] += by[t]
            else:
                for t in range(m):
                    f0[a0 + t] += bx[t]
                    f1[a0 + t] += by[t]
                for t in range(m):
                    f0[b0 + t] -= bx[t]
                    f1[b0 + t] -= by[t]


@njit(error_model="numpy")
def _walls_force(u0, u1, wi, nx, ny, d0, A, f0, f1):
    """``hertz_wall._wall_add_force_2d``'s arithmetic on the two halves of the state."""
    for k in range(wi.shape[0]):
        i = wi[k]
        s = d0[k] + ((0.0 + u0[i] * nx[k]) + u1[i] * ny[k])
        if s > 0.0:
            F = A[k] * s * np.sqrt(s)
            f0[i] += F * nx[k]
            f1[i] += F * ny[k]


@njit(error_model="numpy")
def _force(u, f, n, skip_open, runs, ex, ey, d0, A, wi, nx, ny, wd, wA):
    u0, u1, f0, f1 = u[:n], u[n:], f[:n], f[n:]
    _runs_force(u0, u1, runs, ex, ey, d0, A, f0, f1, skip_open)
    _walls_force(u0, u1, wi, nx, ny, wd, wA, f0, f1)


@njit(error_model="numpy")
def _verlet(u, v, a, M_inf, c_a, c_v0, c_v1, dt, steps, n, skip_open, *data):
    """``explicit.verlet_bare``'s steps on the structure-of-arrays state (``u = [x..., y...]``)."""
    f = np.zeros_like(u)
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(steps):
        _force(u, f, n, skip_open, *data)
        _verlet_end(r == steps - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


def direction_runs(nodes: np.ndarray):
    """``(order, runs)``: the sphere contacts sorted by ``j - i`` then ``i``, and their runs."""
    offset = nodes[:, 1].astype(np.int64) - nodes[:, 0]
    order = np.lexsort((nodes[:, 0], offset))
    sn = nodes[order].astype(np.int64)
    cut = np.flatnonzero((np.diff(sn[:, 0]) != 1) | (np.diff(sn[:, 1]) != 1)) + 1
    starts, ends = np.r_[0, cut], np.r_[cut, len(sn)]
    return order, np.stack([starts, ends, sn[starts, 0], sn[starts, 1]], 1).astype(np.uint64)


def soa_data(system):
    """The loop's arrays: runs and sorted sphere data, then the walls' (their own order)."""
    spheres = next(bg for bg in system.groups if bg.etype.name == "hertz_sphere")
    walls = next(bg for bg in system.groups if bg.etype.name == "hertz_wall")
    if len(system.groups) != 2 or system.dim != 2:
        raise SystemExit("direction_runs: a 2-D scene of Hertz spheres and walls only")
    order, runs = direction_runs(spheres.group.nodes)
    e, n = spheres.group.data["e"][order], walls.group.data["n"]
    c = np.ascontiguousarray
    sphere = (runs, c(e[:, 0]), c(e[:, 1]), c(spheres.group.data["delta0"][order], float),
              c(spheres.params[order, 0]))
    wall = (c(walls.group.nodes[:, 0]).astype(np.uint32), c(n[:, 0]), c(n[:, 1]),
            c(walls.group.data["delta0"], float), c(walls.params[:, 0]))
    return order, sphere + wall, spheres


def soa(x: np.ndarray, n: int) -> np.ndarray:
    return np.ascontiguousarray(x.reshape(n, 2).T).ravel()


def run_soa(system, scene, steps: int, data, skip_open: bool) -> tuple[float, np.ndarray]:
    """Seconds of ``steps`` steps from the scene's start, and the end displacements (particle-major)."""
    n = system.n
    integ = make_integrator("verlet")
    s = integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
    M_inf, c_a, c_v0, c_v1, dt = verlet_constants(integ, system, speed.DT["verlet"])
    u, v, a = soa(s.u, n), soa(s.v, n), soa(s.a, n)
    with subnormals.flushed():
        t0 = time.perf_counter()
        _verlet(u, v, a, soa(M_inf, n), c_a, c_v0, c_v1, dt, steps, n, skip_open, *data)
        seconds = time.perf_counter() - t0
    return seconds, u.reshape(2, n).T.ravel()


def same_bits_as_scalar(system, order, spheres, data) -> bool:
    """One force pass at a random compressed state: the runs give the scalar kernel's sums on
    the sorted contacts, bit for bit."""
    n = system.n
    u = np.random.default_rng(0).normal(0.0, 1e-7, (n, 2))
    g = spheres.group
    ref = np.zeros((n, 2))
    _lin_add_force_2d(u, np.ascontiguousarray(g.nodes[order]).astype(np.uint32), np.ascontiguousarray(g.data["e"][order]),
                      np.ascontiguousarray(g.data["delta0"][order], float), np.ascontiguousarray(spheres.params[order, 0]), ref)
    same = True
    for skip_open in (False, True):
        f0, f1 = np.zeros(n), np.zeros(n)
        _runs_force(np.ascontiguousarray(u[:, 0]), np.ascontiguousarray(u[:, 1]), *data[:5], f0, f1, skip_open)
        same &= bool(np.array_equal(np.stack([f0, f1], 1), ref))
    return same


def measure(size: int, kind: str, repeat: int) -> dict:
    pk = speed.packing(size, kind)
    system = speed.System(pk.scene)
    steps = max(20, int(5e7 / speed.n_contacts(system)))
    order, data, spheres = soa_data(system)
    speed.forward(system, pk.scene, 20)
    for skip_open in (False, True):
        run_soa(system, pk.scene, 20, data, skip_open)
    best, ends = {"ours": np.inf, "runs": np.inf, "skip": np.inf}, {}
    for _ in range(repeat):
        best["ours"] = min(best["ours"], speed.forward(system, pk.scene, steps))
        for name, skip_open in (("runs", False), ("skip", True)):
            t, ends[name] = run_soa(system, pk.scene, steps, data, skip_open)
            best[name] = min(best[name], t)
    ref = speed._simulate(system, pk.scene, steps).final_state.u
    runs, nc = data[0], speed.n_contacts(system)
    return {"scene": f"{size}x{size} {kind}", "contacts": nc, "steps": steps,
            **{f"{k} us": 1e6 * t / steps for k, t in best.items()},
            **{f"{k} updates/s": nc * steps / t for k, t in best.items()},
            "n runs": len(runs), "mean run": float(np.mean(runs[:, 1] - runs[:, 0])),
            "end difference": max(float(np.abs(e - ref).max() / np.abs(ref).max()) for e in ends.values()),
            "same bits": same_bits_as_scalar(system, order, spheres, data)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20,50")
    ap.add_argument("--kinds", default="all,none")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rows = [measure(int(n), kind, args.repeat) for kind in args.kinds.split(",") for n in args.sizes.split(",")]
    print(f"bare Verlet run, ours against the direction runs on the state as structure of arrays; minimum of "
          f"{args.repeat} rounds ({speed.cpu_model()}; load average {os.getloadavg()[0]:.2f})")
    print(f"{'scene':>12} {'contacts':>8} {'steps':>6} {'ours us':>8} {'runs us':>8} {'skip us':>8} "
          f"{'ours upd/s':>10} {'runs upd/s':>10} {'skip upd/s':>10} {'runs x':>6} {'skip x':>6} {'runs':>5} "
          f"{'mean len':>8} {'end diff':>8} {'same bits':>9}")
    for r in rows:
        print(f"{r['scene']:>12} {r['contacts']:8d} {r['steps']:6d} {r['ours us']:8.2f} {r['runs us']:8.2f} "
              f"{r['skip us']:8.2f} {r['ours updates/s']:10.3g} {r['runs updates/s']:10.3g} "
              f"{r['skip updates/s']:10.3g} {r['ours us'] / r['runs us']:6.2f} {r['ours us'] / r['skip us']:6.2f} "
              f"{r['n runs']:5d} {r['mean run']:8.1f} {r['end difference']:8.1e} {str(r['same bits']):>9}")
    print("runs: every tile's forces added; skip: a tile with no compressed contact not added (its forces are zero); "
          "x: ours / theirs (> 1: faster than ours); same bits: one force pass of each against the scalar kernel "
          "on the sorted contacts; end diff: the largest difference of their end displacements from ours over "
          "the largest displacement")


if __name__ == "__main__":
    main()
