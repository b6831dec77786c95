"""The Hertz force summed by particle, vectorised with gathers, against the scatter kernel (issue 18, item 1).

The loops' hot kernel (``elements/hertz_sphere._lin_add_force_2d``) visits each contact once and
scatters its force to both particles: the scatter keeps it scalar (two contacts of one particle
in one vector would conflict), and its square root is scalar too. The formulation without a
scatter visits each particle and sums the forces of its contacts itself, so each contact is
computed at both of its ends: twice the roots, but nothing but gathers. Written here:

- ``by particle``: slots ``(W, n)`` (W = the largest number of contacts of a particle; an empty
  slot is a contact that never closes), for each slot a pass over the particles that adds the
  slot's force to theirs;
- ``in tiles``: the same in tiles of 64 particles whose sums are kept on the stack (an
  ``alloca``): numba's arrays may alias each other, so LLVM vectorises a loop that gathers only
  if it stores nowhere an argument may point to. Its machine code is checked for ``vgather`` and
  ``vsqrtpd``.

All three on the same states: 32 consecutive steps from the middle of `speed.py`'s run of the
scene (every site filled by default, subnormals flushed as in a run), each copied into one buffer
before its force pass. Printed: us a pass and ns a contact (the minimum over ``--repeat``
rounds), the ratio to the scatter kernel, the slots, and the largest difference of the forces from
the scatter kernel's, relative to the largest force (a particle's slots keep its contacts' order, so
its sum is the scatter's, term for term: none is expected). And the
floor of the formulation: its slots times the vectorised square root's throughput
(``kernel_floor.root_ns``), against the goal's 2 ns a contact with the dof pass included.

    .venv/bin/python benchmarks/by_particle.py [--size 20] [--kind all] [--repeat 7]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from llvmlite import ir
from numba import carray, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes and the run)
from kernel_floor import root_ns  # noqa: E402

from topopt_gran.elements.hertz_sphere import _lin_add_force_2d  # noqa: E402
from topopt_gran.solve import subnormals  # noqa: E402
from topopt_gran.solve.integrators import explicit, make_integrator  # noqa: E402

TILE = 64
STATES = 32
CLOSED_NEVER = -1e300  # an empty slot's gap offset: its contact stays open


@intrinsic
def _stack_doubles(typingctx, n):
    """A pointer to ``n`` (a literal int) doubles on the stack."""
    if not isinstance(n, types.IntegerLiteral):
        return None

    def codegen(context, builder, sig, args):
        return cgutils.alloca_once(builder, ir.DoubleType(), size=n.literal_value)

    return types.CPointer(types.float64)(n), codegen


@njit(error_model="numpy")
def _by_particle(u0, u1, q, ex, ey, d0, A, f0, f1):
    W, n = q.shape
    for m in range(W):
        for p in range(np.uint64(n)):
            k = q[m, p]
            s = max(d0[m, p] + (u0[p] - u0[k]) * ex[m, p] + (u1[p] - u1[k]) * ey[m, p], 0.0)
            F = A[m, p] * s * np.sqrt(s)
            f0[p] += F * ex[m, p]
            f1[p] += F * ey[m, p]


@njit(error_model="numpy")
def _in_tiles(u0, u1, q, ex, ey, d0, A, f0, f1):
    W, n = q.shape  # n a multiple of TILE
    a0 = carray(_stack_doubles(64), (64,))
    a1 = carray(_stack_doubles(64), (64,))
    for p0 in range(0, n, 64):
        for t in range(64):
            a0[t] = 0.0
            a1[t] = 0.0
        for m in range(W):
            for t in range(np.uint64(64)):
                p = p0 + t
                k = q[m, p]
                s = max(d0[m, p] + (u0[p] - u0[k]) * ex[m, p] + (u1[p] - u1[k]) * ey[m, p], 0.0)
                F = A[m, p] * s * np.sqrt(s)
                a0[t] += F * ex[m, p]
                a1[t] += F * ey[m, p]
        for t in range(64):
            f0[p0 + t] += a0[t]
            f1[p0 + t] += a1[t]


@njit
def _scatter_passes(U, nodes, e, d0, A, out, reps):
    n, d = out.shape
    ub = np.empty(U.shape[1])
    for _ in range(reps):
        for r in range(U.shape[0]):
            ub[:] = U[r]
            _lin_add_force_2d(ub.reshape(n, d), nodes, e, d0, A, out)


def _particle_passes(kernel):
    @njit
    def passes(U, q, ex, ey, d0, A, f0, f1, reps):
        n = U.shape[1] // 2
        u0, u1 = np.zeros(f0.shape[0] + 1), np.zeros(f0.shape[0] + 1)  # the last: the empty slots' particle
        for _ in range(reps):
            for r in range(U.shape[0]):
                for p in range(n):
                    u0[p] = U[r, 2 * p]
                    u1[p] = U[r, 2 * p + 1]
                kernel(u0, u1, q, ex, ey, d0, A, f0, f1)
    return passes


def slots(nodes, e, d0, A, n: int, width_multiple: int):
    """Each particle's contacts as slots ``(W, n_pad)``, the other particle and the direction seen
    from it (its force is ``F e`` with ``s = d0 + (u_p - u_q) . e``); ``n_pad``: n rounded up."""
    n_pad = -(-n // width_multiple) * width_multiple
    ends = [[] for _ in range(n)]
    for k, (i, j) in enumerate(nodes):
        ends[i].append((j, e[k, 0], e[k, 1], d0[k], A[k]))
        ends[j].append((i, -e[k, 0], -e[k, 1], d0[k], A[k]))
    W = max(len(x) for x in ends)
    q = np.full((W, n_pad), n_pad, dtype=np.uint32)
    ex, ey, dd, AA = np.zeros((W, n_pad)), np.zeros((W, n_pad)), np.full((W, n_pad), CLOSED_NEVER), np.zeros((W, n_pad))
    for p, contacts in enumerate(ends):
        for m, (other, a, b, c, s) in enumerate(contacts):
            q[m, p], ex[m, p], ey[m, p], dd[m, p], AA[m, p] = other, a, b, c, s
    return q, ex, ey, dd, AA


def states(system, scene) -> np.ndarray:
    steps = max(20, int(5e7 / speed.n_contacts(system)))
    integ = make_integrator("verlet")
    mid = speed._simulate(system, scene, steps // 2).final_state
    blk = explicit.new_block(STATES, system.ndof)
    explicit.step_block(integ, system, mid, speed.DT["verlet"], STATES, blk, 0)
    return blk.u.copy()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=20)
    ap.add_argument("--kind", default="all")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    pk = speed.packing(args.size, args.kind)
    system = speed.System(pk.scene)
    U = states(system, pk.scene)
    bg = next(bg for bg in system.groups if bg.etype.name == "hertz_sphere")
    nodes = bg.group.nodes.astype(np.uint32)
    e = np.ascontiguousarray(bg.group.data["e"], float)
    d0, A = bg.group.data["delta0"].astype(float), np.ascontiguousarray(bg.params[:, 0])
    n, nc = system.n, len(nodes)
    sl = slots(nodes, e, d0, A, n, TILE)
    n_pad = sl[0].shape[1]
    out, f0, f1 = np.zeros((n, 2)), np.zeros(n_pad), np.zeros(n_pad)
    jobs = {"scatter (the loops')": lambda reps: _scatter_passes(U, nodes, e, d0, A, out, reps),
            "by particle": lambda reps, k=_particle_passes(_by_particle): k(U, *sl, f0, f1, reps),
            "in tiles": lambda reps, k=_particle_passes(_in_tiles): k(U, *sl, f0, f1, reps)}
    for job in jobs.values():
        job(1)
    reps, best = 50, {}
    for _ in range(args.repeat):
        for name, job in jobs.items():
            t0 = time.perf_counter()
            job(reps)
            best[name] = min(best.get(name, np.inf), (time.perf_counter() - t0) / (reps * STATES))
    u = U[STATES // 2].reshape(n, 2)
    ref = np.zeros((n, 2))
    _lin_add_force_2d(u, nodes, e, d0, A, ref)
    diffs = {}
    for name, kernel in (("by particle", _by_particle), ("in tiles", _in_tiles)):
        u0, u1, g0, g1 = np.zeros(n_pad + 1), np.zeros(n_pad + 1), np.zeros(n_pad), np.zeros(n_pad)
        u0[:n], u1[:n] = u[:, 0], u[:, 1]
        kernel(u0, u1, *sl, g0, g1)
        diffs[name] = float(np.abs(np.stack([g0[:n], g1[:n]], 1) - ref).max() / np.abs(ref).max())
    asm = _in_tiles.inspect_asm(_in_tiles.signatures[0])
    _, vector_root = root_ns(args.repeat)
    W = sl[0].shape[0]
    print(f"Hertz sphere force pass, {args.size}x{args.size} {args.kind}: {nc} contacts, {n} particles, "
          f"{W} x {n_pad} slots; {STATES} states mid-run, minimum of {args.repeat} rounds ({speed.cpu_model()})")
    base = best["scatter (the loops')"]
    for name, t in best.items():
        extra = f"  forces differ by {diffs[name]:.1e} of the largest" if name in diffs else ""
        print(f"  {name:22s} {1e6 * t:7.2f} us  {1e9 * t / nc:5.2f} ns a contact  {t / base:5.2f}x the scatter{extra}")
    print(f"  in tiles' machine code: vgather {asm.count('vgather')}, vsqrtpd {asm.count('vsqrtpd')}")
    print(f"floor of the formulation without a scatter: {W * n_pad} slots x {vector_root:.2f} ns a vectorised root "
          f"= {W * n_pad * vector_root / nc:.2f} ns a contact in roots alone (goal: 2 ns a contact, "
          "the dof pass included)")


if __name__ == "__main__":
    with subnormals.flushed():  # the arithmetic of a run (``Integrator.run_scope``)
        main()
