"""x86's MXCSR register read and written from compiled code (``topopt_gran.solve.subnormals``).

LLVM's ``llvm.x86.sse.stmxcsr`` and ``ldmxcsr`` as numba intrinsics. MXCSR is a thread's own state:
:func:`get` and :func:`set` act on the calling thread; :func:`get_pool` and :func:`set_pool` on
every thread of numba's pool, whose workers persist from one parallel region to the next and so
keep what they are given until it is given back. A pool call runs ``SPREAD`` iterations a thread
with the pool at its full size (numba hands each thread one equal range), each writing or reading
its own thread's register, so every thread is reached (tests/test_subnormals.py checks each).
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


#: iterations a pool thread in :func:`set_pool` and :func:`get_pool`
SPREAD = 8


@njit(parallel=True, cache=True)
def _set_each(values, n):
    """Thread ``t``'s MXCSR to ``values[t]`` (numba's thread id)."""
    for _ in prange(n):
        _ldmxcsr(values[numba.get_thread_id()])


@njit(parallel=True, cache=True)
def _get_each(out, n):
    for _ in prange(n):
        out[numba.get_thread_id()] = _stmxcsr()


def get() -> int:
    """The calling thread's MXCSR."""
    return int(_get())


def set(value: int) -> None:  # noqa: A001  (MXCSR's own verb)
    """Write the calling thread's MXCSR."""
    _set(np.uint32(value))


def _on_pool(call, values: np.ndarray) -> np.ndarray:
    """``call(values, n)`` with the pool at its full size, ``SPREAD`` iterations a thread."""
    size, before = len(values), numba.get_num_threads()
    numba.set_num_threads(size)
    try:
        call(values, SPREAD * size)
    finally:
        numba.set_num_threads(before)
    return values


def get_pool() -> list[int]:
    """Each pool thread's MXCSR, by numba thread id."""
    return [int(x) for x in _on_pool(_get_each, np.zeros(numba.config.NUMBA_NUM_THREADS, dtype=np.uint32))]


def set_pool(values) -> None:
    """Write each pool thread's MXCSR: ``values`` one int for all, or one per numba thread id (what
    :func:`get_pool` returned: so a scope gives each its own back)."""
    n = numba.config.NUMBA_NUM_THREADS
    each = np.full(n, values, dtype=np.uint32) if np.ndim(values) == 0 else np.asarray(values, dtype=np.uint32)
    _on_pool(_set_each, each)
