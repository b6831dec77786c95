"""What bounds the explicit force pass on this CPU: the square root of every compressed contact (issue 18).

The goal of >= 5e8 contact updates/s on one core (2 ns a contact, step included) and of >= 3x
the straightforward loop were set for a vectorised kernel. This benchmark measures what the
scalar kernel numba builds here costs, and why:

- ``clock``: the CPU's rate from a chain of dependent double additions (3-cycle latency on this
  AMD EPYC; the machine does not report its frequency);
- ``sqrt``: the throughput of independent scalar square roots (``vsqrtsd``) and, beside it, of
  the same roots in a loop LLVM vectorises (``vsqrtpd``);
- the linearised Hertz sphere kernel itself (``elements/hertz_sphere._lin_add_force_2d``, the
  hot loop of explicit runs) on the 20 x 20 packing with an intruder in every site, at three
  states of its contacts: none compressed (the scene at rest), the state a `speed.py` run ends in,
  and every contact compressed (its gaps shifted by 1e-7 m): nanoseconds and cycles per contact,
  with the energy the kernel returns summed (as ``force``) and discarded (as
  ``force_without_energy``, which the loops that read no energy call: LLVM drops the serial sum);
- a two-state model, cost = open + compressed share x (compressed - open), and its prediction
  at the run's end state (if what a compressed contact adds -- its root, force and four
  scatters -- explains the cost, the prediction is the measurement);
- the dof pass of a Verlet step (this step's end and the next one's start, ``explicit.py``) in its
  three forms: the step's end then the next one's start (what the loops did to stop 28), both in
  one pass with each array read once (stops 29 and 30), both written here as they were, and
  ``explicit._verlet_end_start`` (stop 31: one array ``M_inf`` instead of ``M`` and ``free``, and
  ``a`` not stored), compiled as the generated loops are (``error_model="numpy"``), at the dof
  counts of `speed.py`'s scenes: ns a dof, the ratios to the last form, and whether ``u``, ``v``
  and ``f`` come out the same bits;
- whether the kernels LLVM builds here hold vector gathers (``vgather``) or vector roots: in the
  hot kernel, and in a gap loop written to vectorise (structure of arrays, no scatter).

    .venv/bin/python benchmarks/kernel_floor.py [--repeat 5]
    .venv/bin/python benchmarks/kernel_floor.py --walls [--repeat 5]

``--walls``: the Hertz wall's force and adjoint kernels written out for d = 2 against the generic
ones (``elements/hertz_wall.py``), on the wall contacts of `speed.py`'s 20 x 20 packings at the
state 3000 steps after the impact: ns a contact from compiled code, the ratio, and whether the
two give the same bits.

``--overlaps``: the Hertz sphere's kernels for d = 2 with the initial overlaps ``delta0`` in their data
(all zero) against the ``_touch`` kernels a group with no overlap is given (``hertz_sphere.compiled``:
one array fewer to load a contact), force and adjoint, on `speed.py`'s packings at the state a run
of its length ends in: ns a contact from compiled code, the ratio, and whether the two give the same
bits (the forces and energy; the adjoint's products and design derivatives).

    .venv/bin/python benchmarks/kernel_floor.py --overlaps [--repeat 5]

Every figure is the minimum over ``--repeat`` rounds.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from numba import njit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed  # noqa: E402  (the scenes and the run the end state comes from)

from topopt_gran.elements.hertz_sphere import _lin_add_force_2d  # noqa: E402
from topopt_gran.solve import subnormals  # noqa: E402
from topopt_gran.solve.compiled import fixed_infinite  # noqa: E402
from topopt_gran.solve.integrators.explicit import _verlet_end_start  # noqa: E402

#: latency of a dependent double add (cycles) on AMD Zen 2/3 (Agner Fog's tables: 3 on Zen 2 and
#: Zen 3); the clock is measured against it. On a core with another latency the clock printed is
#: off by the ratio (Intel's Golden Cove adds in 2 cycles: the clock printed is then 3/2 of the
#: true one), and so are the cycle counts; the nanoseconds are not. The CPU is printed first.
ADD_LATENCY = 3
CHAIN = 200_000_000


@njit
def _add_chain(n):
    x = 0.0
    for _ in range(n):
        x = x + 1e-9
    return x


@njit
def _roots_scalar(s, idx, out, calls):
    """Independent square roots through a permutation (a scatter: LLVM keeps it scalar)."""
    for _ in range(calls):
        for k in range(s.shape[0]):
            q = idx[k]
            out[q] = np.sqrt(s[q])


@njit
def _roots_vector(s, out, calls):
    for _ in range(calls):
        for k in range(s.shape[0]):
            out[k] = np.sqrt(s[k])


@njit
def _gaps_soa(ux, uy, i, j, ex, ey, d, out):
    """The gaps of every contact, structure of arrays, no scatter: the form a vectoriser takes."""
    for k in range(i.shape[0]):
        out[k] = d[k] + (ux[i[k]] - ux[j[k]]) * ex[k] + (uy[i[k]] - uy[j[k]]) * ey[k]


@njit
def _repeat_kernel(u, nodes, e, delta0, A, out, calls):
    total = 0.0
    for _ in range(calls):
        out[:] = 0.0
        total += _lin_add_force_2d(u, nodes, e, delta0, A, out)
    return total


@njit
def _repeat_kernel_forces(u, nodes, e, delta0, A, out, calls):
    """``_repeat_kernel`` with the energy the kernel returns discarded (as ``force_without_energy``
    in the loops that read no energy): LLVM then drops the kernel's serial energy sum."""
    for _ in range(calls):
        out[:] = 0.0
        _lin_add_force_2d(u, nodes, e, delta0, A, out)
    return 0.0


@njit(error_model="numpy")
def _dofs_two_calls(u, v, a, f, M, free, c_a, c_v0, c_v1, dt, steps):
    """The step's end, then the next one's start, each from the arrays (to stop 28)."""
    for _ in range(steps):
        for i in range(u.shape[0]):
            a[i] = -(f[i] * free[i]) / M[i]
            v[i] = v[i] + c_v1 * a[i]
            u[i] = (u[i] + dt * v[i]) + c_a * a[i]
            v[i] = v[i] + c_v0 * a[i]
            f[i] = 0.0


@njit(error_model="numpy")
def _dofs_one_pass(u, v, a, f, M, free, c_a, c_v0, c_v1, dt, steps):
    """Both in one pass, ``a_i`` and ``v_i`` in registers, ``a`` stored (stops 29 and 30)."""
    for _ in range(steps):
        for i in range(u.shape[0]):
            ai = -(f[i] * free[i]) / M[i]
            vi = v[i] + c_v1 * ai
            a[i] = ai
            u[i] = (u[i] + dt * vi) + c_a * ai
            v[i] = vi + c_v0 * ai
            f[i] = 0.0


@njit(error_model="numpy")
def _dofs_now(u, v, a, f, M, free, c_a, c_v0, c_v1, dt, steps):
    """``explicit._verlet_end_start`` (``free`` here is ``M_inf``)."""
    for _ in range(steps):
        for i in range(u.shape[0]):
            _verlet_end_start(i, u, v, f, free, c_a, c_v0, c_v1, dt)


#: dofs of speed.py's scenes: 20 x 20 all sites, 50 x 50 all, 200 x 200 none, 200 x 200 all
SCENE_DOFS = (1524, 9804, 80002, 159204)


def dof_pass(repeat: int) -> list[tuple]:
    """``(dofs, ns a dof of each form, same bits)`` of the Verlet dof pass. The forces are fresh
    each step in a run (the force pass writes them); here ``f`` is cleared after the first step,
    which every form does alike."""
    rng = np.random.default_rng(1)
    rows = []
    for n in SCENE_DOFS:
        start = [rng.random(n) for _ in range(4)]
        M, free = rng.random(n) + 1.0, rng.random(n) > 0.05
        masses = {_dofs_two_calls: free.astype(float), _dofs_one_pass: free.astype(float),
                  _dofs_now: fixed_infinite(M, free)}
        consts = (1e-16, 2.5e-8, 2.5e-8, 5e-8)
        steps = max(1, int(3e7 / n))
        ends, times = [], []
        for fn, second in masses.items():
            arrays = [x.copy() for x in start]
            fn(*arrays, M, second, *consts, 3)
            ends.append((arrays[0], arrays[1], arrays[3]))  # u, v, f
            t = best(lambda: timed(fn, *[x.copy() for x in start], M, second, *consts, steps), repeat)
            times.append(1e9 * t / (steps * n))
        same = all(np.array_equal(x, y) for other in ends[:2] for x, y in zip(other, ends[2]))
        rows.append((n, *times, same))
    return rows


def best(job, repeat: int) -> float:
    return min(job() for _ in range(repeat))


def timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def clock_ghz(repeat: int) -> float:
    _add_chain(10)
    return ADD_LATENCY / (1e9 * best(lambda: timed(_add_chain, CHAIN), repeat) / CHAIN)


def root_ns(repeat: int, n: int = 2206, calls: int = 20000) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    s, out = rng.random(n), np.empty(n)
    idx = rng.permutation(n).astype(np.uint32)
    _roots_scalar(s, idx, out, 2)
    _roots_vector(s, out, 2)
    scalar = best(lambda: timed(_roots_scalar, s, idx, out, calls), repeat) / (n * calls)
    vector = best(lambda: timed(_roots_vector, s, out, calls), repeat) / (n * calls)
    return 1e9 * scalar, 1e9 * vector


def kernel_states(repeat: int):
    """The hot kernel at rest, at the run's end state and fully compressed: ``{name: (ns, share,
    ns with the energy discarded)}``."""
    pk = speed.packing(20, "all")
    system = speed.System(pk.scene)
    steps = max(20, int(5e7 / speed.n_contacts(system)))
    u_end = speed._simulate(system, pk.scene, steps).final_state.u.reshape(system.n, 2)
    bg = next(bg for bg in system.groups if bg.etype.name == "hertz_sphere")
    nodes = bg.group.nodes.astype(np.uint32)
    e = np.ascontiguousarray(bg.group.data["e"], float)
    d0 = bg.group.data["delta0"].astype(float)
    A = np.ascontiguousarray(bg.params[:, 0])
    out = np.zeros((system.n, 2))
    calls = steps
    states = {"open": (np.zeros_like(u_end), d0), "run end": (u_end, d0), "compressed": (np.zeros_like(u_end), d0 + 1e-7)}
    rows = {}
    for name, (u, d) in states.items():
        gaps = d + np.einsum("kc,kc->k", u[nodes[:, 0]] - u[nodes[:, 1]], e)
        _repeat_kernel(u, nodes, e, d, A, out, 2)
        _repeat_kernel_forces(u, nodes, e, d, A, out, 2)
        t = best(lambda: timed(_repeat_kernel, u, nodes, e, d, A, out, calls), repeat)
        t_forces = best(lambda: timed(_repeat_kernel_forces, u, nodes, e, d, A, out, calls), repeat)
        per = calls * len(nodes)
        rows[name] = (1e9 * t / per, float(np.mean(gaps > 0)), 1e9 * t_forces / per)
    return rows, (nodes, e, d0)


def vector_instructions(data) -> dict:
    """Counts of vector gathers and vector roots in the machine code of the hot kernel and of the
    gap loop written to vectorise (compiled here for the signatures the runs use)."""
    nodes, e, d0 = data
    n = int(nodes.max()) + 1
    ux, uy, out = np.zeros(n), np.zeros(n), np.empty(len(nodes))
    _gaps_soa(ux, uy, nodes[:, 0].copy(), nodes[:, 1].copy(), e[:, 0].copy(), e[:, 1].copy(), d0, out)
    fresh = njit(_lin_add_force_2d.py_func)  # the cached dispatcher has no machine code to inspect
    fresh(np.zeros((n, 2)), nodes, e, d0, np.ones(len(nodes)), np.zeros((n, 2)))
    counts = {}
    for name, fn in (("hot kernel", fresh), ("gap loop (SoA)", _gaps_soa)):
        asm = fn.inspect_asm(fn.signatures[0])
        counts[name] = {k: asm.count(k) for k in ("vgather", "vsqrtpd", "vsqrtsd")}
    return counts


@njit
def _repeat_force(kernel, u, data, out, calls):
    pe = 0.0
    for _ in range(calls):
        pe += kernel(u, *data, out)
    return pe


@njit
def _repeat_adjoint(kernel, u, data, lam, out, g, calls):
    for _ in range(calls):
        kernel(u, *data, lam, out, g)


def _kernel_jobs(u, lam, n_el: int, calls: int):
    """``(force, adjoint)``: each ``make(kernel, data) -> (timed job, its results)``, a force or
    adjoint kernel run ``calls`` times from compiled code at the state ``u`` (adjoint weights
    ``lam``), its results from one call (the energy and forces; the products and design
    derivatives) to compare bits."""
    def force(kernel, data):
        out = np.zeros_like(u)
        pe = _repeat_force(kernel, u, data, out, 1)
        return (lambda: timed(_repeat_force, kernel, u, data, out, calls)), (pe, out)

    def adjoint(kernel, data):
        out, g = np.zeros_like(u), np.zeros((n_el, 1))
        _repeat_adjoint(kernel, u, data, lam, out, g, 1)
        return (lambda: timed(_repeat_adjoint, kernel, u, data, lam, np.zeros_like(u), np.zeros((n_el, 1)),
                              calls)), (out, g)

    return force, adjoint


def walls(repeat: int) -> None:
    """``--walls``: the wall kernels for d = 2 against the generic ones (see the docstring)."""
    from topopt_gran.elements.hertz_wall import (_wall_adjoint_acc, _wall_adjoint_acc_2d, _wall_add_force,
                                                 _wall_add_force_2d)

    print("Hertz wall kernels, 20x20 packings' wall contacts 3000 steps after the impact: ns a contact "
          "from compiled code (minimum of the rounds)")
    print(f"{'scene':>10} {'kernel':>8} {'contacts':>8} {'generic':>8} {'d = 2':>8} {'ratio':>6}  same bits")
    for kind in ("none", "all"):
        pk = speed.packing(20, kind)
        system = speed.System(pk.scene)
        u = speed._simulate(system, pk.scene, 3000).final_state.u.reshape(system.n, 2)
        lam = np.random.default_rng(0).standard_normal(u.shape)
        bg = next(bg for bg in system.groups if bg.etype.name == "hertz_wall")
        data = bg.etype.compiled(bg.group, bg.params, system.X).data
        n_el, calls = len(bg.group), 20000
        force, adjoint = _kernel_jobs(u, lam, n_el, calls)
        for name, make, generic, written in (("force", force, _wall_add_force, _wall_add_force_2d),
                                             ("adjoint", adjoint, _wall_adjoint_acc, _wall_adjoint_acc_2d)):
            (run_g, ref), (run_w, res) = make(generic, data), make(written, data)
            t_g = best(run_g, repeat) / (calls * n_el)
            t_w = best(run_w, repeat) / (calls * n_el)
            same = all(np.array_equal(a, b) for a, b in zip(ref, res))
            print(f"{'20x20 ' + kind:>10} {name:>8} {n_el:>8} {1e9 * t_g:>8.2f} {1e9 * t_w:>8.2f} "
                  f"{t_g / t_w:>6.2f}  {same}")


def overlaps(repeat: int) -> None:
    """``--overlaps``: the sphere kernels with ``delta0`` against the ``_touch`` ones (see the docstring)."""
    from topopt_gran.elements import hertz_sphere as hs
    from topopt_gran.elements._hertz import kernel_nodes

    print("Hertz sphere kernels (d = 2) with the initial overlaps (all zero) against the _touch kernels "
          "without them: ns a contact from compiled code at the state a speed.py run ends in (minimum of the rounds)")
    print(f"{'scene':>12} {'kernel':>8} {'contacts':>8} {'delta0':>8} {'touch':>8} {'ratio':>6}  same bits")
    for n, kind in ((20, "none"), (20, "all"), (50, "none"), (50, "all"), (200, "none"), (200, "all")):
        pk = speed.packing(n, kind)
        system = speed.System(pk.scene)
        steps = max(20, int(5e7 / speed.n_contacts(system)))
        u = speed._simulate(system, pk.scene, steps).final_state.u.reshape(system.n, 2)
        lam = np.random.default_rng(0).standard_normal(u.shape)
        bg = next(bg for bg in system.groups if bg.etype.name == "hertz_sphere")
        touch = bg.etype.compiled(bg.group, bg.params, system.X)
        if touch.force is not hs._touch_add_force_2d:
            raise SystemExit(f"{n}x{n} {kind}: the scene has initial overlaps")
        nodes, e, A = touch.data
        with_d0 = (kernel_nodes(bg.group.nodes), e, np.ascontiguousarray(bg.group.data["delta0"], dtype=float), A)
        n_el = len(bg.group)
        calls = max(5, int(2e7 / n_el))
        force, adjoint = _kernel_jobs(u, lam, n_el, calls)
        for name, make, full, short in (("force", force, hs._lin_add_force_2d, hs._touch_add_force_2d),
                                        ("adjoint", adjoint, hs._lin_adjoint_acc_2d, hs._touch_adjoint_acc_2d)):
            (run_f, ref), (run_t, res) = make(full, with_d0), make(short, touch.data)
            t_f = best(run_f, repeat) / (calls * n_el)
            t_t = best(run_t, repeat) / (calls * n_el)
            same = all(np.array_equal(np.asarray(a).view(np.int64), np.asarray(b).view(np.int64))
                       for a, b in zip(ref, res))
            print(f"{f'{n}x{n} {kind}':>12} {name:>8} {n_el:>8} {1e9 * t_f:>8.3f} {1e9 * t_t:>8.3f} "
                  f"{t_f / t_t:>6.3f}  {same}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="rounds; the minimum counts (default 5)")
    ap.add_argument("--walls", action="store_true", help="only the wall kernels, d = 2 against generic")
    ap.add_argument("--overlaps", action="store_true", help="only the sphere kernels with delta0 against the "
                                                             "_touch ones")
    args = ap.parse_args()
    if args.walls:
        walls(args.repeat)
        return
    if args.overlaps:
        overlaps(args.repeat)
        return
    ghz = clock_ghz(args.repeat)
    scalar, vector = root_ns(args.repeat)
    rows, data = kernel_states(args.repeat)
    print(f"CPU: {speed.cpu_model()}")
    print(f"clock from a dependent add chain ({ADD_LATENCY}-cycle latency): {ghz:.2f} GHz")
    print(f"square root, scalar vsqrtsd: {scalar:.2f} ns = {scalar * ghz:.1f} cycles each; "
          f"vectorised vsqrtpd: {vector:.2f} ns = {vector * ghz:.1f} cycles each")
    print("linearised Hertz sphere kernel, 20x20 all sites (2206 sphere contacts):")
    for name, (ns, share, forces_ns) in rows.items():
        print(f"  {name:10s} compressed {100 * share:5.1f}%  {ns:5.2f} ns = {ns * ghz:5.1f} cycles a contact; "
              f"energy discarded {forces_ns:5.2f} ns (ratio {ns / forces_ns:4.2f})")
    (open_ns, _, _), (end_ns, end_share, _), (full_ns, _, _) = rows["open"], rows["run end"], rows["compressed"]
    predicted = open_ns + end_share * (full_ns - open_ns)
    print(f"  model open + share x (compressed - open) at the run's end: {predicted:.2f} ns (measured {end_ns:.2f})")
    print(f"  a compressed contact costs {full_ns - open_ns:.2f} ns more than an open one; "
          f"a scalar square root by itself takes {scalar:.2f} ns (the root overlaps the rest)")
    goal_ns = 1e9 / 5e8
    print(f"goal 5e8 contact updates/s: {goal_ns:.2f} ns a contact with the step's dof pass included; the kernel "
          f"alone takes {end_ns:.2f} ns at the run's end and {full_ns:.2f} fully compressed, and the scalar roots "
          f"by themselves (their unit's throughput, nothing else) {end_share * scalar:.2f} and {scalar:.2f} ns")
    print("Verlet dof pass (this step's end and the next one's start), ns a dof:")
    for n, two, one, now, same in dof_pass(args.repeat):
        print(f"  {n:7d} dofs  end then start {two:5.2f}  one pass {one:5.2f}  M_inf, no a {now:5.2f}  "
              f"ratios {two / now:4.2f} {one / now:4.2f}  same u, v, f {same}")
    print("vector instructions in the machine code:")
    for name, counts in vector_instructions(data).items():
        print(f"  {name}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))


if __name__ == "__main__":
    with subnormals.flushed():  # the arithmetic of a run (``Integrator.run_scope``)
        main()
