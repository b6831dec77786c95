"""The bare Verlet loop with the force pass in chunks, each particle stepped once its force is
complete (issue 18, items 1 and 3: the rate on scenes larger than the caches).

A bare step (``explicit.verlet_bare``) is a force pass over every element, then one pass over
every dof. On a large scene each pass streams the whole state through the caches, so the dof
pass reads back from memory the ``u`` and ``f`` the force pass has just left there. Here the force
pass runs chunk by chunk in the groups' own order (:func:`topopt_gran.solve.compiled.chunk_system`),
and right after each chunk the particles whose last element it held are stepped (``chunk_end``:
this step's end and the next one's start, ``explicit._verlet_end_start``) while their state is
still in the cache. Every force is summed in the serial order and every dof's arithmetic is the
serial loop's, so the states are the bare loop's bit for bit (tests/test_chunked.py).

Used by ``advance_bare`` when a scene has more than :data:`CHUNKED_ABOVE` elements: on smaller ones
the extra dof ranges (one per row at least) cost more than the cache saves (docs/solvers.md, "The
force pass in chunks", "When the chunks pay"). On threads (``threads_advance_bare``) each thread's
part of the partition (``explicit_threads``) is cut so, on its own particles, where a part has more
than :data:`CHUNKED_ABOVE` elements; the states are then the threaded loop's bit for bit. The
responses recorded in the loop (``step_values``) step in chunks as well: the particles the
recording reads are held back until it has read them.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from numba import prange

from topopt_gran.solve.compiled import chunk_parts, chunk_system, loop_factory
from topopt_gran.solve.integrators import explicit, explicit_threads
from topopt_gran.solve.integrators.explicit import (_bare, _verlet_end_range, _verlet_predict, _verlet_predict_dof,
                                                     record_row, step_block, verlet_constants)

#: elements a chunk (the fastest of 1024-16384 on 200 x 200 and 100 x 100, benchmarks/chunked.py)
CHUNK = 4096
#: elements a scene (on threads: a thread's part) must exceed to step in chunks; below, the chunks'
#: dof ranges cost more than the cache saves. One thread, stop 36, against the plain loops with
#: their steps in functions of their own (``benchmarks/chunked.py --repeat 5`` and ``--values``,
#: chunks of 4096 over the plain loop): 0.92-0.98x up to 100 x 100 with no intruder (bare and
#: recording), 1.01x and 0.98x on 100 x 100 with every site (59,404 elements), 1.02-1.10x on
#: 200 x 200 (80,400 and 238,804; docs/solvers.md, "When the chunks pay"). Threads, each part a
#: slab whose state stays in its core's cache longer (``chunked.py --threads 2``, stop 35:
#: 0.83-0.97x at 100 x 100, 0.96x at 200 x 200 with no intruder, 40,200 a part; 1.02x with every
#: site, 119,400)
CHUNKED_ABOVE = 16 * CHUNK


# --- templates (``topopt_gran.solve.compiled.loop_factory``) ---------------------------------------
def chunk_end(q, U, out, ptr, runs, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more):
    """After chunk ``q`` of the force pass: the particles it completed (the dof ranges
    ``runs[ptr[q]:ptr[q + 1]]``) end this step and, if ``more``, start the next one."""
    f = out.reshape(u.shape[0])
    for r in range(ptr[q], ptr[q + 1]):  # ``runs`` is unsigned (``_verlet_end_range``)
        _verlet_end_range(runs[r, 0], runs[r, 1], u, v, a, f, M_inf, c_a, c_v0, c_v1, dt, more)


def verlet_chunked_bare(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, offsets, ptr, runs, out, n_steps):
    """``explicit.verlet_bare`` with each step's dof pass done chunk by chunk inside the force pass
    (``force_chunks``, generated, calling ``chunk_end``); the same states, bit for bit."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    if n_steps == 0:
        return
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_steps):
        force_chunks(Ux, datas, offsets, out, ptr, runs, u, v, a, M_inf, c_a, c_v0, c_v1, dt, r < n_steps - 1)


def verlet_threads_chunked_bare(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, rest, datas, offsets, ptrs, runs, out,
                                n_steps):
    """``explicit_threads.verlet_threads_bare`` with each thread's part in chunks: the rest's forces,
    then one parallel region per step in which each thread runs its part's chunks, stepping its
    particles after their last one (``force_parts_chunked``, generated, calling ``chunk_end``); the
    threaded loop's states, bit for bit."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    if n_steps == 0:
        return
    for i in prange(n_dof):
        _verlet_predict_dof(i, u, v, a, f, c_a, c_v0, dt)
    for r in range(n_steps):
        force_rest(Ux, rest, out)
        force_parts_chunked(Ux, datas, offsets, ptrs, runs, out, u, v, a, M_inf, c_a, c_v0, c_v1, dt,
                            r < n_steps - 1)


def verlet_chunked_values(u, v, a, M, M_inf, c_a, c_v0, c_v1, dt, datas, offsets, ptr, runs, out, dofs, mass,
                          edatas, eoffsets, ebuf, pair_element, pair_item, pair_share, totals, S):
    """``explicit.verlet_values`` with the force pass in chunks: the particles the recording reads
    (the last range list, ``ptr[-2]:ptr[-1]``) are stepped after their values are taken, the others
    as their chunks complete them; the same values and states, bit for bit. No total energy
    (``totals`` empty): its kinetic sum reads every dof."""
    n_dof = u.shape[0]
    f = out.reshape(n_dof)
    Ux = u.reshape(out.shape)
    n_rows = S.shape[0]
    if n_rows == 0:
        return 0
    read_last = ptr.shape[0] - 2
    _verlet_predict(u, v, a, f, c_a, c_v0, dt)
    for r in range(n_rows):
        more = r < n_rows - 1
        force_chunks(Ux, datas, offsets, out, ptr, runs, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more)
        record_row(r, Ux, v, f, M_inf, c_v1, dofs, mass, edatas, eoffsets, ebuf, pair_element, pair_item, pair_share, S)
        chunk_end(read_last, Ux, out, ptr, runs, u, v, a, M_inf, c_a, c_v0, c_v1, dt, more)
    return n_rows


chunked_loop = loop_factory(chunk_end, verlet_chunked_bare)
values_loop = loop_factory(chunk_end, record_row, verlet_chunked_values)
threads_chunked_loop = loop_factory(chunk_end, verlet_threads_chunked_bare)


# --- driver ---------------------------------------------------------------------------------------
def chunked(system, chunk: int, deferred: np.ndarray | None = None):
    """``system`` cut into chunks (``compiled.chunk_system``; ``deferred`` particles stepped last),
    built once per system, size and deferred set."""
    cache = system.__dict__.setdefault("_chunked", {})
    key = (chunk, None if deferred is None else deferred.tobytes())
    if key not in cache:
        cache[key] = chunk_system(system, chunk, deferred)
    return cache[key]


def chunked_parts(system, threads: int, chunk: int):
    """``system`` partitioned for ``threads`` (``explicit_threads.partitioned``), each part cut into
    chunks (``compiled.chunk_parts``), built once per system, count and size."""
    cache = system.__dict__.setdefault("_chunked_parts", {})
    if (threads, chunk) not in cache:
        ps = explicit_threads.partitioned(system, threads)
        cache[threads, chunk] = None if ps is None else chunk_parts(system, ps, chunk)
    return cache[threads, chunk]


def pays(system, threads: int = 1) -> bool:
    """Whether a run of ``system`` on ``threads`` steps in chunks: more than ``CHUNKED_ABOVE``
    elements a thread."""
    return sum(len(bg.group) for bg in system.groups) / threads > CHUNKED_ABOVE


def advance_bare(integ, system, s, dt: float, n: int, chunk: int | None = None):
    """``explicit.advance_bare`` (the same states, bit for bit), in chunks of ``CHUNK`` elements
    where that pays (``pays``), or of ``chunk`` if given: ``(last state, steps done)``."""
    if chunk is None and not pays(system):
        return explicit.advance_bare(integ, system, s, dt, n)
    cs = chunked(system, CHUNK if chunk is None else chunk)
    if cs is None:
        return explicit.advance_bare(integ, system, s, dt, n)
    consts = verlet_constants(integ, system, dt)
    return _bare(system, s, dt, n,
                 lambda u, v, a, out: chunked_loop(cs)(u, v, a, system.M, *consts, cs.datas, cs.offsets, cs.ptr,
                                                       cs.runs, out, n),
                 lambda st, m, b, k: step_block(integ, system, st, dt, m, b, k))


def threads_advance_bare(integ, system, s, dt: float, n: int, chunk: int | None = None):
    """``explicit_threads.threads_advance_bare`` (the same states, bit for bit), each thread's part in
    chunks of ``CHUNK`` elements where that pays (``pays``), or of ``chunk`` if given."""
    if chunk is None and not pays(system, integ.threads):
        return explicit_threads.threads_advance_bare(integ, system, s, dt, n)
    pc = chunked_parts(system, integ.threads, CHUNK if chunk is None else chunk)
    if pc is None:
        return explicit_threads.threads_advance_bare(integ, system, s, dt, n)
    consts = explicit._coefficients(integ, dt)  # M_inf is the partition's

    def run(ps, u, v, a, out):
        threads_chunked_loop(pc)(u, v, a, ps.M, ps.M_inf, *consts, ps.rest_datas, pc.datas, pc.offsets, pc.ptrs,
                                 pc.runs, out, n)

    return explicit_threads.threads_advance_bare(integ, system, s, dt, n, run=run)


def step_values(integ, system, s, dt: float, S, plan, chunk: int | None = None):
    """``explicit.step_values`` (the same values and states, bit for bit) with the force pass in
    chunks where that pays (``pays``) or of ``chunk`` if given, the particles the recording reads
    (``plan.reads``, its ``Recording.particles``) stepped after it has read them; the plain loop for
    a recording with a total energy or that does not say what it reads."""
    if plan.has_totals or plan.reads is None or (chunk is None and not pays(system)):
        return explicit.step_values(integ, system, s, dt, S, plan)
    cs = chunked(system, CHUNK if chunk is None else chunk, plan.reads)
    if cs is None:
        return explicit.step_values(integ, system, s, dt, S, plan)
    run = values_loop(dataclasses.replace(cs, kernels=dataclasses.replace(cs.kernels, energy=plan.energy_kernels)))
    consts = verlet_constants(integ, system, dt)
    return explicit._values(system, s, dt, S, lambda u, v, a, out: run(
        u, v, a, system.M, *consts, cs.datas, cs.offsets, cs.ptr, cs.runs, out, *plan.loop_data, S))
