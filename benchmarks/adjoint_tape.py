"""The gradient's two backward parts with a tape of the compressed contacts in place of state rows
(issue 18, item 5: a probe of what bounds the Verlet gradient).

A checkpointed gradient steps every segment again (the recomputation, writing each step's ``u``,
``v``, ``a`` row) and then sweeps it back, where the adjoint kernels read each row's ``u`` to find
each contact's compression again. The adjoint needs less than that from a step: only the compressed
contacts matter, and for each only its compression ``s`` and ``sqrt(s)``. Here the recomputation
writes that instead: a tape of ``(contact, s, sqrt s)`` per step, sphere and wall contacts, and the
sweep's kernels read the tape, with no gather of ``u`` and no square root. Both are compared with
today's parts on the reference case's scene and steps (the 20 x 20 packing with every site at
x = 0.5, 30,000 Verlet steps, segments of the default history's length):

- ``bare``: the forward with nothing kept (``explicit.advance_bare``), the floor of any recomputation;
- ``rows``: the recomputation as the history does it (``step_block`` segment by segment into one
  reused buffer); ``tape``: the tape loop over the same segments (each call one segment);
- ``kernel rows`` / ``kernel tape``: the sweep's element kernels over every segment's rows / tape
  (``hertz_sphere._lin_adjoint_acc_2d``, ``hertz_wall._wall_adjoint_acc_2d``, and their tape forms
  below) with a fixed random adjoint state, last row first, as the sweep visits them.

The tape's products are the rows' bit for bit (the same ``s``, ``sqrt s``), and the tape loop
ends in the rows loop's state bit for bit (both checked). Not counted here: the sweep's dof pass and
the response's partials, which do not change, and the accelerations that the mass term
(``g_mass_dof``) reads, which the tape would still have to keep. Times: the minimum over
``--repeat`` interleaved rounds, subnormals flushed as in a gradient.

    .venv/bin/python benchmarks/adjoint_tape.py [--repeat 5]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from numba import njit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import adjoint as reference  # noqa: E402  (the reference case)
import speed  # noqa: E402

from topopt_gran.adjoint.gradient import ForwardWithHistory  # noqa: E402
from topopt_gran.elements._hertz import kernel_nodes  # noqa: E402
from topopt_gran.elements.hertz_sphere import _lin_adjoint_acc_2d  # noqa: E402
from topopt_gran.elements.hertz_wall import _wall_adjoint_acc_2d  # noqa: E402
from topopt_gran.solve import subnormals  # noqa: E402
from topopt_gran.solve.integrators import explicit, make_integrator  # noqa: E402
from topopt_gran.solve.integrators.explicit import _verlet_end, _verlet_predict, verlet_constants  # noqa: E402


# --- the tape: the forces of the loops' 2-D kernels, each compressed contact written down ---------
@njit(error_model="numpy", inline="always")
def _sphere_taped(U, nodes, e, d0, A, out, tk, ts, tq, p):
    for k in range(nodes.shape[0]):
        i, j = nodes[k, 0], nodes[k, 1]
        ex, ey = e[k, 0], e[k, 1]
        s = d0[k] + (U[i, 0] - U[j, 0]) * ex + (U[i, 1] - U[j, 1]) * ey
        if s > 0.0:
            sq = np.sqrt(s)
            F = A[k] * s * sq
            fx, fy = F * ex, F * ey
            out[i, 0] += fx
            out[i, 1] += fy
            out[j, 0] -= fx
            out[j, 1] -= fy
            tk[p], ts[p], tq[p] = k, s, sq
            p += 1
    return p


@njit(error_model="numpy", inline="always")
def _wall_taped(U, nodes, n, d0, A, out, tk, ts, tq, p):
    for k in range(nodes.shape[0]):
        i = nodes[k, 0]
        s = d0[k] + ((0.0 + U[i, 0] * n[k, 0]) + U[i, 1] * n[k, 1])
        if s > 0.0:
            sq = np.sqrt(s)
            F = A[k] * s * sq
            out[i, 0] += F * n[k, 0]
            out[i, 1] += F * n[k, 1]
            tk[p], ts[p], tq[p] = k, s, sq
            p += 1
    return p


@njit(error_model="numpy")
def _taped_segment(u, v, a, M_inf, c_a, c_v0, c_v1, dt, steps, sphere, wall, tape, wtape):
    """``steps`` Verlet steps (``explicit.verlet_bare``'s arithmetic), step r's compressed contacts at
    ``tape[ptr[r]:ptr[r + 1]]``, ``tape = (k, s, sqrt s, ptr)``; the state left ended."""
    n_dof = u.shape[0]
    out = np.zeros((n_dof // 2, 2))
    f, U = out.reshape(n_dof), u.reshape(out.shape)
    tk, ts, tq, ptr = tape
    wk, ws, wq, wptr = wtape
    nodes, e, d0, A = sphere
    wn, nn, wd, wA = wall
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    ptr[0] = wptr[0] = 0
    for r in range(steps):
        ptr[r + 1] = _sphere_taped(U, nodes, e, d0, A, out, tk, ts, tq, ptr[r])
        wptr[r + 1] = _wall_taped(U, wn, nn, wd, wA, out, wk, ws, wq, wptr[r])
        _verlet_end(r == steps - 1, u, v, a, f, M_inf, c_a, c_v0, c_v1, dt)


# --- the sweep's kernels ---------------------------------------------------------------------------
@njit(error_model="numpy")
def _sweep_rows(U, sphere, wall, lam, out, gs, gw):
    nodes, e, d0, A = sphere
    wn, nn, wd, wA = wall
    for r in range(U.shape[0] - 1, -1, -1):
        u = U[r].reshape(out.shape)
        _lin_adjoint_acc_2d(u, nodes, e, d0, A, lam, out, gs)
        _wall_adjoint_acc_2d(u, wn, nn, wd, wA, lam, out, gw)


@njit(error_model="numpy")
def _sweep_tape(rows, sphere, wall, lam, out, gs, gw, tape, wtape):
    """``_sweep_rows`` from the tape: the same products (the kernels' expressions on the same values)."""
    nodes, e, A = sphere[0], sphere[1], sphere[3]
    wn, nn, wA = wall[0], wall[1], wall[3]
    tk, ts, tq, ptr = tape
    wk, ws, wq, wptr = wtape
    for r in range(rows - 1, -1, -1):
        for p in range(ptr[r], ptr[r + 1]):
            k = tk[p]
            i, j = nodes[k, 0], nodes[k, 1]
            ex, ey = e[k, 0], e[k, 1]
            s, sq = ts[p], tq[p]
            proj = (lam[i, 0] - lam[j, 0]) * ex + (lam[i, 1] - lam[j, 1]) * ey
            gs[k, 0] -= s * sq * proj
            kp = 1.5 * A[k] * sq * proj
            out[i, 0] += kp * ex
            out[i, 1] += kp * ey
            out[j, 0] -= kp * ex
            out[j, 1] -= kp * ey
        for p in range(wptr[r], wptr[r + 1]):
            k = wk[p]
            i = wn[k, 0]
            s, sq = ws[p], wq[p]
            proj = (0.0 + lam[i, 0] * nn[k, 0]) + lam[i, 1] * nn[k, 1]
            gw[k, 0] -= s * sq * proj
            kp = 1.5 * wA[k] * sq * proj
            out[i, 0] += kp * nn[k, 0]
            out[i, 1] += kp * nn[k, 1]


def _tape(n_el: int, rows: int):
    return (np.empty(rows * n_el, np.uint32), np.empty(rows * n_el), np.empty(rows * n_el), np.zeros(rows + 1, np.int64))


class Case:
    """The reference case's system at x0 and the history's segments."""

    def __init__(self):
        rp = reference.problem(reference.REF_T_END, "verlet", "auto", mirror=False)
        fwd = ForwardWithHistory(rp.scene, rp.spec.objective(), rp.t_end, "verlet", reference.DT["verlet"],
                                 rp.props(rp.x0), "auto", pool=rp.history_pool)
        self.system, self.scene, self.k = fwd.system, rp.scene, fwd.hist.k
        self.steps = round(rp.t_end / reference.DT["verlet"])
        self.integ = make_integrator("verlet")
        self.dt = reference.DT["verlet"]
        by = {bg.etype.name: bg for bg in self.system.groups}
        if set(by) != {"hertz_sphere", "hertz_wall"} or self.system.dim != 2:
            raise SystemExit("adjoint_tape: the reference scene's 2-D spheres and walls only")
        sphere = by["hertz_sphere"]  # the data of the kernels with delta0 (stop 34's, which the tape forms copy)
        self.sphere = (kernel_nodes(sphere.group.nodes), np.ascontiguousarray(sphere.group.data["e"], dtype=float),
                       np.ascontiguousarray(sphere.group.data["delta0"], dtype=float),
                       np.ascontiguousarray(sphere.params[:, 0]))
        self.wall = by["hertz_wall"].etype.compiled(by["hertz_wall"].group, by["hertz_wall"].params, self.system.X).data
        self.tape, self.wtape = _tape(len(self.sphere[0]), self.k), _tape(len(self.wall[0]), self.k)
        self.consts = verlet_constants(self.integ, self.system, self.dt)
        self.rows = explicit.new_block(self.k, self.system.ndof)
        self.rows.energies = False  # the recomputation reads no energy

    def start(self):
        return self.integ.init(self.system, np.zeros(self.system.ndof), self.scene.velocity0.ravel().astype(float))

    def segments(self):
        done = 0
        while done < self.steps:
            m = min(self.k, self.steps - done)
            yield done, m
            done += m

    def bare(self) -> float:
        with subnormals.flushed():
            t0 = time.perf_counter()
            explicit.advance_bare(self.integ, self.system, self.start(), self.dt, self.steps)
            return time.perf_counter() - t0

    def recompute_rows(self, kernels=None):
        """Seconds of the rows' recomputation (and of the sweep's kernels over each segment, if given)."""
        s, spent, swept = self.start(), 0.0, 0.0
        with subnormals.flushed():
            for done, m in self.segments():
                t0 = time.perf_counter()
                _, s, _ = explicit.step_block(self.integ, self.system, s, self.dt, m, self.rows.rows(0, m), done)
                spent += time.perf_counter() - t0
                if kernels is not None:
                    t0 = time.perf_counter()
                    _sweep_rows(self.rows.u[:m], self.sphere, self.wall, *kernels)
                    swept += time.perf_counter() - t0
        return spent, swept, s.u

    def recompute_tape(self, kernels=None):
        s, spent, swept = self.start(), 0.0, 0.0
        u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
        with subnormals.flushed():
            for _, m in self.segments():
                t0 = time.perf_counter()
                _taped_segment(u, v, a, *self.consts, m, self.sphere, self.wall, self.tape, self.wtape)
                spent += time.perf_counter() - t0
                if kernels is not None:
                    t0 = time.perf_counter()
                    _sweep_tape(m, self.sphere, self.wall, *kernels, self.tape, self.wtape)
                    swept += time.perf_counter() - t0
        return spent, swept, u

    def kernels(self):
        lam = np.random.default_rng(0).normal(size=(self.system.n, 2))
        return lam, np.zeros_like(lam), np.zeros((len(self.sphere[0]), 1)), np.zeros((len(self.wall[0]), 1))

    def compressed_share(self) -> float:
        """The compressed contacts' share over the run, from the tape."""
        s, total = self.start(), 0
        u, v, a = s.u.copy(), s.v.copy(), s.a.copy()
        with subnormals.flushed():
            for _, m in self.segments():
                _taped_segment(u, v, a, *self.consts, m, self.sphere, self.wall, self.tape, self.wtape)
                total += self.tape[3][m] + self.wtape[3][m]
        return total / self.steps / (len(self.sphere[0]) + len(self.wall[0]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    case = Case()
    case.bare()
    best = {}
    for _ in range(args.repeat):
        for name, job in (("bare", lambda: (case.bare(), 0.0)),
                          ("rows", lambda: case.recompute_rows(case.kernels())[:2]),
                          ("tape", lambda: case.recompute_tape(case.kernels())[:2])):
            t, k = job()
            best[name] = min(best.get(name, np.inf), t)
            if name != "bare":
                best[f"kernel {name}"] = min(best.get(f"kernel {name}", np.inf), k)
    _, _, u_rows = case.recompute_rows()
    _, _, u_tape = case.recompute_tape()
    same_state = bool(np.array_equal(u_rows, u_tape))
    # one segment's products both ways, from the same start
    last = list(case.segments())[-1][1]
    lam, o1, g1, h1 = case.kernels()
    _, o2, g2, h2 = case.kernels()
    _sweep_rows(case.rows.u[:last], case.sphere, case.wall, lam, o1, g1, h1)
    _sweep_tape(last, case.sphere, case.wall, lam, o2, g2, h2, case.tape, case.wtape)
    same_products = all(np.array_equal(x, y) for x, y in ((o1, o2), (g1, g2), (h1, h2)))
    print(f"Verlet gradient's backward parts, reference case ({case.steps} steps, segments of {case.k}); minimum of "
          f"{args.repeat} rounds ({speed.cpu_model()}; load average {os.getloadavg()[0]:.2f})")
    print(f"compressed contacts over the run: {100 * case.compressed_share():.1f} % of {len(case.sphere[0]) + len(case.wall[0])}")
    print(f"  bare forward           {best['bare']:.3f} s")
    print(f"  recomputation  rows    {best['rows']:.3f} s   tape {best['tape']:.3f} s   rows / tape {best['rows'] / best['tape']:.2f}")
    print(f"  sweep's kernels rows   {best['kernel rows']:.3f} s   tape {best['kernel tape']:.3f} s   rows / tape "
          f"{best['kernel rows'] / best['kernel tape']:.2f}")
    print(f"tape loop ends in the rows loop's state bit for bit: {same_state}; the tape's products are the rows' bit for bit: "
          f"{same_products}")


if __name__ == "__main__":
    main()
