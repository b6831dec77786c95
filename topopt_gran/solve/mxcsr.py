"""x86's MXCSR register read and written from compiled code (``topopt_gran.solve.subnormals``).

LLVM's ``llvm.x86.sse.stmxcsr`` and ``ldmxcsr`` as numba intrinsics. MXCSR is a thread's own state:
:func:`get` and :func:`set` act on the calling thread; :func:`set_pool` on every thread of numba's
pool (one ``prange`` iteration each, with the pool at its full size), whose workers persist from
one parallel region to the next and so keep what they are given until it is given back.
"""
from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic


def _call(builder, name: str, ptr) -> None:
    fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(8).as_pointer()])
    fn = cgutils.get_or_insert_function(builder.module, fnty, name)
    builder.call(fn, [builder.bitcast(ptr, ir.IntType(8).as_pointer())])


@intrinsic
def _stmxcsr(typingctx):
    def codegen(context, builder, sig, args):
        ptr = cgutils.alloca_once(builder, ir.IntType(32))
        _call(builder, "llvm.x86.sse.stmxcsr", ptr)
        return builder.load(ptr)

    return types.uint32(), codegen


@intrinsic
def _ldmxcsr(typingctx, value):
    def codegen(context, builder, sig, args):
        ptr = cgutils.alloca_once(builder, ir.IntType(32))
        builder.store(args[0], ptr)
        _call(builder, "llvm.x86.sse.ldmxcsr", ptr)
        return context.get_dummy_value()

    return types.void(types.uint32), codegen


@njit(cache=True)
def _get():
    return _stmxcsr()


@njit(cache=True)
def _set(value):
    _ldmxcsr(value)


@njit(parallel=True, cache=True)
def _set_each(value, n):
    for _ in prange(n):
        _ldmxcsr(value)


@njit(parallel=True, cache=True)
def _get_each(n):
    out = np.zeros(n, dtype=np.uint32)
    for _ in prange(n):
        out[numba.get_thread_id()] = _stmxcsr()
    return out


def get() -> int:
    """The calling thread's MXCSR."""
    return int(_get())


def set(value: int) -> None:  # noqa: A001  (MXCSR's own verb)
    """Write the calling thread's MXCSR."""
    _set(np.uint32(value))


def _pool_size() -> int:
    return numba.config.NUMBA_NUM_THREADS


def set_pool(value: int) -> None:
    """Write the MXCSR of every thread of numba's pool (the calling thread's too)."""
    n, before = _pool_size(), numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        _set_each(np.uint32(value), n)
    finally:
        numba.set_num_threads(before)


def get_pool() -> list[int]:
    """Each pool thread's MXCSR, by numba thread id (a check: tests/test_subnormals.py)."""
    n, before = _pool_size(), numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        return [int(x) for x in _get_each(n)]
    finally:
        numba.set_num_threads(before)
