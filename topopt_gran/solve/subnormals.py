"""Subnormal numbers flushed to zero while a run steps (x86's FTZ and DAZ bits of MXCSR).

Why: ahead of a wave in a packing without precompression the particles are at rest, and the front
reaches them through forces ``A s^(3/2)`` of gaps ``s`` that shrink super-exponentially with the
distance to the front. Every step a few dozen gaps, forces, accelerations and velocities there are
subnormal (below ``np.finfo(float).tiny``, 2.2e-308), and x86 cores handle an operation on a
subnormal in a microcode assist of 100 cycles or more. On the 20 x 20 packing with every site
filled that was a third of the bare Verlet step (``benchmarks/subnormals.py``; docs/solvers.md,
"Subnormal numbers").

What it changes: with FTZ an operation whose result would be subnormal gives zero; with DAZ a
subnormal operand counts as zero. Every value of magnitude below 2.2e-308 m (or m/s, N...) becomes
zero, and what is computed from such values can move by a few times that. Nothing a run reports
can see it (tests/test_subnormals.py bounds the difference); the round-off of every other operation
is unchanged.

Where: :func:`flushed` sets the bits on the calling thread and, for a threaded run, on every thread
of numba's pool, whose workers outlive the scope, and gives each thread its own setting back when
the run ends (or raises), so scopes may nest.
A thread started inside the scope (the adjoint's prefetch thread) gets a copy of its creator's
floating-point environment (POSIX ``pthread_create``) and so flushes too. ``Integrator.run_scope``
enters it around a run's time loop and around its adjoint sweep, so the Python step loops, numpy
and the compiled loops all step in the same arithmetic and stay bitwise comparable. Code outside
a run keeps the process's own setting.

``TOPOPT_GRAN_SUBNORMALS=keep`` keeps subnormal arithmetic (IEEE gradual underflow) in every run;
the default is ``flush``. On a CPU other than x86-64 the scope does nothing.
"""
from __future__ import annotations

import contextlib
import functools
import os
import platform

from topopt_gran.errors import InputError

ENV = "TOPOPT_GRAN_SUBNORMALS"
CHOICES = ("flush", "keep")
#: MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6)
FTZ_DAZ = 0x8040


def wanted() -> bool:
    """Whether runs flush subnormals: ``$TOPOPT_GRAN_SUBNORMALS`` (``flush``, the default, or ``keep``)."""
    value = os.environ.get(ENV, "flush").strip().lower()
    if value not in CHOICES:
        raise InputError(f"{ENV}={os.environ[ENV]!r}: set it to flush (subnormal numbers become zero while a run "
                         "steps, the default) or keep (IEEE gradual underflow), or unset it")
    return value == "flush"


def supported() -> bool:
    """Whether this CPU has MXCSR (x86-64): elsewhere :func:`flushed` does nothing."""
    return platform.machine().lower() in ("x86_64", "amd64")


@contextlib.contextmanager
def flushed(threads: int = 1):
    """FTZ and DAZ on while the block runs: on the calling thread and, if ``threads > 1``, on every
    thread of numba's pool; each is restored on the way out."""
    if not (wanted() and supported()):
        yield
        return
    csr = _csr_functions()
    before = csr.get()
    pool_before = csr.get_pool() if threads > 1 else None  # each its own: scopes may nest
    csr.set(before | FTZ_DAZ)
    if pool_before is not None:
        csr.set_pool([x | FTZ_DAZ for x in pool_before])
    try:
        yield
    finally:
        if pool_before is not None:
            csr.set_pool(pool_before)
        csr.set(before)


@functools.lru_cache(maxsize=1)
def _csr_functions():
    """The compiled MXCSR accessors, imported at the first run (numba compiles them once, then loads
    them from its cache)."""
    from topopt_gran.solve import mxcsr

    return mxcsr
