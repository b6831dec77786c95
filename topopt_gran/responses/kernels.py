"""Compiled recording of the responses: a block's per-item energies and its p-norm sums, in numba.

What a compiled run's observers do per block of steps (``Observer.record_block``), taken out of
numpy: on blocks of a few hundred rows and a few dozen items the numpy form paid more in call
overhead, temporaries and small matrix products (on OpenBLAS's default threads, on a loaded
machine, one such product could cost more than the steps it recorded) than in arithmetic
(docs/solvers.md, "The recording, compiled"). These kernels know no physics: the element energies come from the element
types (``_Stacked.energy``), the kinetic energy is ``m v^2 / 2`` of the block's columns. No BLAS
call, no temporary array per row.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def kinetic_rows(V, at, mass, dim, out):
    """``out[b, j] = (m_j / 2) |v_j|^2`` at every row ``b`` of ``V``: item ``j``'s ``dim``
    velocities are the columns ``at[j dim : (j + 1) dim]`` (the order of numpy's
    ``0.5 * mass * sum(V * V)``, so the values are its bit for bit)."""
    for b in range(out.shape[0]):
        for j in range(out.shape[1]):
            squares = 0.0
            for c in range(dim):
                x = V[b, at[j * dim + c]]
                squares += x * x
            out[b, j] = (0.5 * mass[j]) * squares


@njit(cache=True)
def gather_columns(U, at):
    """``U[:, at]`` as a new C-contiguous array (numpy's fancy indexing along the second axis,
    followed by a copy to make it contiguous, was several times slower on a block of 256 rows)."""
    out = np.empty((U.shape[0], at.shape[0]))
    for b in range(U.shape[0]):
        for q in range(at.shape[0]):
            out[b, q] = U[b, at[q]]
    return out


@njit(cache=True)
def share_rows(E, pairs, share, out):
    """``out[b, j] += share E[b, e]`` for every pair ``(e, j)`` of ``pairs`` (an element and one
    of its nodes that is item ``j``): the elements' energies shared out to their items."""
    for b in range(E.shape[0]):
        for p in range(pairs.shape[0]):
            out[b, pairs[p, 1]] += share * E[b, pairs[p, 0]]


@njit(inline="always")
def _raise(x, T, out):
    """``out = x ** T`` (``x`` overwritten): for a whole ``T`` by squaring as numba's own power of an
    int exponent does it (the same bits), but a whole row at a time, so the loops over the row
    vectorise; that power's loop per value kept them scalar (1.4-2.3x on T = 8,
    ``benchmarks/recording_cost.py --sums``). Else ``pow``."""
    n = int(T)
    if n == T and 0 <= n <= 0x10000:  # numba's cut-off for squaring
        out[:] = 1.0
        while n != 0:
            if n & 1:
                for j in range(x.shape[0]):
                    out[j] *= x[j]
            n >>= 1
            for j in range(x.shape[0]):
                x[j] *= x[j]
    else:
        for j in range(x.shape[0]):
            out[j] = x[j] ** T


@njit(cache=True)
def pnorm_accumulate(S, w, T, M, acc):
    """Add the rows ``S`` ``(B, m)`` of weights ``w`` ``(B,)`` to the time sums of a p-norm, in
    place: ``acc_j = sum_n w_n (s_nj / M_j)^T`` with the running maximum ``M_j`` factored out
    (rows of weight 0 take no part, not even in the maximum). A NaN propagates into ``M``.
    Row by row, every item's sums in the order of the rows: a long block's columns are far
    apart in memory (4096 rows of a recording run, ``solve.recording``)."""
    m = S.shape[1]
    peak = M.copy()
    for b in range(S.shape[0]):
        if w[b] > 0.0:
            for j in range(m):
                if S[b, j] > peak[j] or S[b, j] != S[b, j]:  # a NaN, once in, stays
                    peak[j] = S[b, j]
    safe = np.empty(m)
    total = np.empty(m)
    for j in range(m):
        safe[j] = peak[j] if peak[j] > 0.0 else 1.0
        total[j] = acc[j] * (M[j] / safe[j]) ** T
    ratio, power = np.empty(m), np.empty(m)
    for b in range(S.shape[0]):
        if w[b] > 0.0:
            for j in range(m):
                ratio[j] = S[b, j] / safe[j]
            _raise(ratio, T, power)
            for j in range(m):
                total[j] += w[b] * power[j]
    for j in range(m):
        acc[j] = total[j]
        M[j] = peak[j]


@njit(cache=True)
def pnorm_accumulate_blocks(S, w, T, M, acc, rows):
    """``pnorm_accumulate`` of each ``rows`` consecutive rows of ``S`` in turn (the last block may
    be shorter): the sums of those blocks handed over one by one, the same bits, in one call (a
    recording run's compiled call covers several blocks; ``solve.recording``)."""
    for lo in range(0, S.shape[0], rows):
        hi = min(lo + rows, S.shape[0])
        pnorm_accumulate(S[lo:hi], w[lo:hi], T, M, acc)


@njit(cache=True)
def average_accumulate(S, w, acc):
    """``acc_j += sum_b w_b S[b, j]`` in place (the time sums of an average), row by row."""
    for b in range(S.shape[0]):
        for j in range(S.shape[1]):
            acc[j] += w[b] * S[b, j]


def power_exponent(T) -> int | float:
    """``T`` as the kernels take it: an int when it is a whole number (numba then raises to it by
    repeated multiplication instead of calling ``pow``; the same value to round-off), else a float."""
    T = float(T)
    return int(T) if T.is_integer() and abs(T) <= 64 else T


def share_pairs(pos_of_node: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """``(p, 2)`` pairs ``(element, item)`` of the elements ``nodes`` ``(n_el, k)`` whose node is an
    item (``pos_of_node``: each particle's position among the items, -1 if none), as
    ``share_rows`` reads them."""
    pos = pos_of_node[nodes]
    element, node = np.nonzero(pos >= 0)
    return np.ascontiguousarray(np.stack([element, pos[element, node]], axis=1), dtype=np.int64)
