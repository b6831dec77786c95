"""Estimates before running: a run too long or too large for the machine is refused up front.

A transient is estimated from what is known before the first step: its step
count, the memory its observers and its adjoint history will hold, and its
wall time (steps x particles x a measured cost per particle and step). Past
a bound the run is refused with the estimate and the way to allow it:
``--allow-large`` on the command line, or the environment variable
``TOPOPT_GRAN_ALLOW_LARGE=1`` (which worker processes inherit).

Bounds (docs/reliability.md): :data:`MAX_STEPS` steps, :data:`MAX_PARTICLES`
particles (checked by the lattice builders before anything is allocated),
:data:`MAX_HOURS` hours of estimated wall time, and the memory the machine
has available. :data:`HARD_MAX_STEPS` is not lifted (the step index must
stay a machine integer).
"""
from __future__ import annotations

import math
import os

from topopt_gran.errors import InputError

ALLOW_ENV = "TOPOPT_GRAN_ALLOW_LARGE"
MAX_STEPS = 10**8
HARD_MAX_STEPS = 10**12
MAX_PARTICLES = 2 * 10**6
MAX_HOURS = 24.0


_HOW = f"pass --allow-large (or set {ALLOW_ENV}=1) to run it anyway"


def allowed() -> bool:
    """True when the user lifted the bounds (``--allow-large`` / ``TOPOPT_GRAN_ALLOW_LARGE=1``)."""
    return os.environ.get(ALLOW_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _gib(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.3g} GiB"


def check_steps(t_end: float, dt: float) -> int:
    """``round(t_end / dt)`` if it is within the bound; computed in floating point first (no overflow)."""
    ratio = t_end / dt
    if ratio > HARD_MAX_STEPS:
        shown = f"{ratio:.3g}" if math.isfinite(ratio) else "more than 1e308"
        raise InputError(f"t_end/dt = {t_end:g} s / {dt:g} s = {shown} steps, beyond the {HARD_MAX_STEPS:.0e} "
                         "steps any run can take; shorten t_end or raise dt")
    if ratio > MAX_STEPS and not allowed():
        raise InputError(f"t_end/dt = {t_end:g} s / {dt:g} s = {ratio:.3g} steps, more than the bound of "
                         f"{MAX_STEPS:.0e}; shorten t_end or raise dt, or {_HOW}")
    return int(round(ratio))


def check_particles(n: int, what: str) -> None:
    """Refuse to build a scene of more than :data:`MAX_PARTICLES` particles (before allocating it)."""
    if n > MAX_PARTICLES and not allowed():
        raise InputError(f"{what} has {n:.3g} particles, more than the bound of {MAX_PARTICLES:.0e}; "
                         f"make it smaller, or {_HOW}")


def estimated_hours(n_particles: int, n_steps: int, cost_per_particle_step_s: float) -> float:
    """Rough wall time of one transient: particles x steps x the integrator's measured wall time per
    particle and step (a fact of the integrator, ``topopt_gran.solve.integrators.cost_per_particle_step``,
    which this earlier stage is handed rather than asks)."""
    return n_particles * n_steps * cost_per_particle_step_s / 3600.0


def check_run(n_particles: int, n_steps: int, integrator: str, memory_bytes: float, what: str = "the run", *,
              cost_per_particle_step_s: float) -> None:
    """Refuse a transient of ``n_steps`` steps of ``integrator`` (its name, for the message) whose
    estimated wall time (at ``cost_per_particle_step_s``) or memory exceeds the bounds."""
    if allowed():
        return
    hours = estimated_hours(n_particles, n_steps, cost_per_particle_step_s)
    if hours > MAX_HOURS:
        raise InputError(f"{what}: {n_steps} {integrator} steps of {n_particles} particles take about "
                         f"{hours:.3g} h (estimate), more than the bound of {MAX_HOURS:g} h; shorten t_end, "
                         f"raise dt or use a smaller scene, or {_HOW}")
    free = available_memory()
    if free is not None and memory_bytes > free:
        raise InputError(f"{what} would hold about {_gib(memory_bytes)} of records, more than the "
                         f"{_gib(free)} of memory available; record less often (every=...), shorten t_end, "
                         f"or {_HOW}")

