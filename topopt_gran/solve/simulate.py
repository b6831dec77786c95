"""Run a transient: build the system, step it, feed the observers, report."""
from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from topopt_gran.errors import InputError, InstabilityError, TopoptGranWarning
from topopt_gran.model.limits import check_run, check_steps
from topopt_gran.solve import integrators, recording
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators.base import block_rows, row_times
from topopt_gran.solve.integrators.explicit import new_block, new_column_block, stepped_to_first_bad
from topopt_gran.solve.observers import EnergyDrift
from topopt_gran.solve.stability import check_explicit_dt, hertz_validity_warning
from topopt_gran.solve.static import at_design

log = logging.getLogger(__name__)

#: Relative energy drift above which a run's result is marked (``warnings``) and a warning issued.
#: The defaults keep it below ~2e-4 (docs/solvers.md); 1e-2 means the step is far too large.
DRIFT_WARN = 1e-2


@dataclass
class RunResult:
    steps: int
    dt: float
    t_end: float
    integrator: str
    wall_time_s: float
    newton_iterations: int | None
    energy_drift: float | None
    outputs: list = field(default_factory=list)  # observer results, in the order given
    final_state: object = None
    warnings: list = field(default_factory=list)  # what the user must know about this result
    dissipated_energy: float | None = None  # J taken out by velocity-dependent elements (None: none)

    def summary(self) -> dict:
        d = {"integrator": self.integrator, "dt": self.dt, "t_end": self.t_end, "steps": self.steps,
             "wall_time_s": self.wall_time_s}
        if self.newton_iterations is not None:
            d["newton_iterations"] = self.newton_iterations
        if self.energy_drift is not None:
            d["energy_drift"] = self.energy_drift
        if self.dissipated_energy is not None:
            d["dissipated_energy"] = self.dissipated_energy
        if self.warnings:
            d["warnings"] = list(self.warnings)
        return d


def check_time(name: str, value, what: str = "time") -> float:
    """``t_end`` / ``dt``: a positive finite number of seconds, as a float (else InputError)."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not (number and np.isfinite(value) and value > 0):
        kind = "" if number or value is None else f" (a number, not a {type(value).__name__})"
        raise InputError(f"{name}={value!r} must be a positive {what} in seconds{kind}")
    return float(value)


def step_count(t_end: float, dt: float) -> int:
    """Steps of a run of ``t_end`` at ``dt``; refused past the bound of ``topopt_gran.model.limits``."""
    t_end = check_time("t_end", t_end)
    dt = check_time("dt", dt, "time step")
    if dt > t_end:
        raise InputError(f"dt={dt} is larger than t_end={t_end}; use dt <= t_end")
    return check_steps(t_end, dt)


def _record_bytes(observers, system, n_steps: int) -> float:
    """Memory the observers will hold at the end of a run of ``n_steps`` (their estimate)."""
    total = 0.0
    for o in observers:
        total += o.record_bytes(system) * (n_steps // max(1, int(o.every)) + 1)
    return total


def _warn(run_warnings: list, message: str) -> None:
    run_warnings.append(message)
    warnings.warn(message, TopoptGranWarning, stacklevel=3)


def simulate(scene, t_end: float, integrator: str = "newmark", dt: float | None = None,
             observers=(), props=None, energy_drift: bool = True, progress: bool = False,
             system: System | None = None, integrator_options: dict | None = None,
             step_hook=None, integrator_instance=None, stability_check: str = "error",
             recorder=None, preflight: bool = True) -> RunResult:
    """Integrate ``scene`` from rest (striker at ``scene.velocity0``) up to ``t_end``.

    ``observers`` record what the run needs; the energy drift is tracked unless
    ``energy_drift=False``. ``step_hook(n, state)`` (optional) sees every state.
    ``recorder`` (optional) is an object with ``record(n, state)`` and, optionally,
    ``record_block(block)``: the adjoint's history. ``stability_check`` (``"error"``,
    ``"warn"`` or ``"off"``): for an explicit integrator, compare ``dt`` with the
    estimated stability limit before stepping (``topopt_gran.solve.stability``).
    ``preflight``: estimate the run's time and memory (``topopt_gran.model.limits``, refused
    past the bounds) and warn if the impact is outside the Hertz model's validity;
    the evaluations of an optimisation skip it (``ReducedProblem`` does it once).
    A precompressed scene (``scene.precompression``) run at other ``props`` starts from the static
    state of those props, solved again (``solve.static.at_design``): its equilibrium is the design's.
    A run whose energy drift exceeds ``DRIFT_WARN`` warns and lists it in ``warnings``.
    ``integrator`` names a registered integrator (``topopt_gran.solve.integrators``), whose
    ``default_dt`` is the step when ``dt`` is None; ``integrator_instance`` (optional) is the
    integrator object to step with instead (the adjoint's, which its history replays).
    """
    dt = integrators.default_dt(integrator) if dt is None else check_time("dt", dt, "time step")
    n_steps = step_count(t_end, dt)
    if system is None and props is not None and getattr(scene, "precompression", None) is not None:
        scene = at_design(scene, props).scene
    if system is None:
        (scene if props is None else scene.with_props(props)).validate()  # a design's props too
        system = System(scene, props)
    integ = (integrators.as_integrator(integrator_instance, integrator) if integrator_instance is not None
             else integrators.make_integrator(integrator, **(integrator_options or {})))
    # first, so that the checks and the start below take the fused kernels the run loads anyway
    blocked = integ.blocked(system)
    if not integ.implicit and stability_check != "off":
        est = check_explicit_dt(system, integ.name, dt, policy=stability_check)
        if est is not None:
            log.debug("%s: estimated stability limit dt_crit = %.3e s (omega_max = %.3e rad/s), dt = %.3e s",
                      integrator, est.dt_crit, est.omega_max, dt)
    obs = list(observers)
    drift = EnergyDrift() if energy_drift else None
    if drift is not None:
        obs.append(drift)
    run_warnings: list = []
    if preflight:
        check_run(system.n, n_steps, integrator, _record_bytes(obs, system, n_steps),
                  cost_per_particle_step_s=integrators.cost_per_particle_step(integrator))
        message = hertz_validity_warning(system)
        if message:
            _warn(run_warnings, message)
    if getattr(integ, "threads", 1) > 1 and not blocked:
        _warn(run_warnings, f"{integrator}: threads={integ.threads} asked, but this scene steps in Python on one "
                            "thread (an element type without compiled kernels, or velocity-dependent elements)")
    for o in obs:
        o.start(system, n_steps, dt)

    log.log(logging.INFO if preflight else logging.DEBUG,
            "%s: %d steps of %.3e s to t_end = %.3e s, %d particles, %d element groups%s", integrator, n_steps, dt,
            n_steps * dt, system.n, len(system.groups), " (velocity-dependent elements)"
            if system.velocity_dependent else "")
    t0 = time.perf_counter()
    with integ.run_scope():
        state = integ.init(system, np.zeros(system.ndof), scene.velocity0.ravel().astype(float))
        _feed(obs, step_hook, recorder, 0, state)
        bar = _progress(n_steps, progress, integrator)
        if blocked:
            state, newton = _run_blocks(integ, system, state, dt, n_steps, obs, step_hook, recorder, bar, integrator)
        else:
            state, newton = _run_steps(integ, system, state, dt, n_steps, obs, step_hook, recorder, bar, integrator)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0

    log.debug("%s: %d steps in %.3f s", integrator, n_steps, wall)
    results = [o.result() for o in obs]
    drift_value = results[-1]["energy_drift"] if drift is not None else None
    dissipated = results[-1].get("dissipated_energy") if drift is not None else None
    if drift_value is not None and drift_value > DRIFT_WARN:
        _warn(run_warnings, f"{integrator}: the total energy drifted by {100 * drift_value:.3g} % of its initial "
                            f"value (more than {100 * DRIFT_WARN:g} %) at dt = {dt:g} s: the step is too large for "
                            "an accurate result; reduce dt")
    return RunResult(
        steps=n_steps, dt=dt, t_end=t_end, integrator=integrator, wall_time_s=wall,
        newton_iterations=newton if integ.implicit else None,
        energy_drift=drift_value, outputs=results[: len(observers)], final_state=state,
        warnings=run_warnings, dissipated_energy=dissipated,
    )


def _run_steps(integ, system, state, dt, n_steps, obs, hook, recorder, bar, label):
    """The Python step loop (implicit integrators, RK4, elements without compiled kernels):
    ``(last state, Newton iterations over the run)``."""
    chunk = max(1, n_steps // 100)
    newton = 0
    for n in range(1, n_steps + 1):
        state = integ.step(system, state, dt)
        newton += state.newton_iterations
        if not math.isfinite(float(state.u @ state.u + state.v @ state.v)):
            raise _instability(label, n, state.t, dt)
        _feed(obs, hook, recorder, n, state)
        if bar is not None and n % chunk == 0:
            bar.update(chunk)
    return state, newton



def _observed_columns(obs, hook, recorder):
    """The sorted dofs every observer reads, if all say (``Observer.columns``) and no hook or
    recorder needs every whole state (a recorder that keeps every k-th, ``Recorder.states_every``,
    does not); else None."""
    if hook is not None or not obs or (recorder is not None and getattr(recorder, "states_every", None) is None):
        return None
    cols = [o.columns() for o in obs]
    if any(c is None for c in cols):
        return None
    return np.unique(np.concatenate(cols)).astype(np.int64)


#: Steps per compiled call of a run nobody observes (no rows kept: the size only sets how often
#: the progress bar moves and how much a NaN/inf costs to locate).
BARE_STEPS = 4096


def _energies_read(obs, hook=None) -> bool:
    """Whether a run's loops must evaluate each row's potential energy (``Block.energies``): an
    observer reads it (``Observer.reads_energy``; an object without the attribute counts as
    reading it), or a step hook, which may read anything."""
    return hook is not None or any(getattr(o, "reads_energy", True) for o in obs)


def _run_chunks(state, dt, n_steps, rows, step, bar, label, recorder=None):
    """Steps ``rows`` at a time by ``step(state, m, n) -> (last state, steps done)``, or None if
    the integrator has no such loop: ``(last state, Newton iterations over the run)`` (each chunk's
    last state carries its own, as a block's does), or None (and nothing stepped). A
    ``recorder`` that keeps every k-th state (``Recorder.states_every``) gets those and the last:
    no chunk crosses a multiple of k."""
    every = None if recorder is None else getattr(recorder, "states_every", None)
    n = newton = 0
    while n < n_steps:
        m = min(rows, n_steps - n) if every is None else min(rows, n_steps - n, every - n % every)
        done = step(state, m, n)
        if done is None:
            return None
        state, n_ok = done
        newton += state.newton_iterations
        if n_ok < m:
            raise _instability(label, n + n_ok + 1, state.t + dt, dt)
        n += m
        if every is not None and (n % every == 0 or n == n_steps):
            recorder.record(n, state)
        if bar is not None:
            bar.update(m)
    return state, newton


def _run_bare(integ, system, state, dt, n_steps, bar, label):
    """A run with no observer, recorder or hook, by ``integ.advance`` (no states kept)."""
    return _run_chunks(state, dt, n_steps, BARE_STEPS, lambda st, m, n: integ.advance(system, st, dt, m),
                       bar, label)


def _run_columns(integ, system, state, dt, n_steps, obs, cols, bar, label, recorder=None):
    """Blocks of the columns ``cols`` only (``Integrator.step_columns``) for observers that read
    only those (and a ``recorder`` that keeps every k-th state, handed those)."""
    buffers = new_column_block(min(block_rows(len(cols)), n_steps), cols)
    buffers.energies = _energies_read(obs)

    def step(st, m, n):
        done = integ.step_columns(system, st, dt, m, buffers, n0=n)
        if done is None:
            return None
        blk, last, n_ok = done
        _feed_block(obs, None, None, blk.rows(0, n_ok))
        return last, n_ok

    return _run_chunks(state, dt, n_steps, len(buffers), step, bar, label, recorder)


def _run_values(integ, system, state, dt, n_steps, obs, bar, label, recorder=None):
    """Blocks whose observers' values the compiled loop computes itself (``solve.recording``,
    ``Integrator.step_values``): the last state, or None (nothing stepped) if an observer or the
    integrator cannot; a ``recorder`` that keeps every k-th state gets those, as by columns (a
    checkpointed gradient's forward run). A compiled call covers several of the blocks the column path would hand
    the observers (a row is a few values; each call costs numba's unboxing of its arrays). The
    observers get the call's values at once, told those blocks (``record_values``' ``block``), so
    their sums (a p-norm's rescaling per block) are the same bits."""
    plan = recording.plan(system, obs)
    if plan is None:
        return None
    cols = _observed_columns(obs, None, None)
    feed = block_rows(system.ndof if cols is None else len(cols))  # the rows of the blocks they would get
    S = np.empty((min(max(1, recording.block_rows(plan.n_items) // feed) * feed, n_steps), plan.n_items))

    def step(st, m, n):
        last = integ.step_values(system, st, dt, S[:m], plan)
        if last is None:
            return None
        if last is False:  # NaN/inf in the block: stepped again by columns, up to the first bad step
            return _stepped_again(integ, system, st, dt, m, n, obs, cols, feed)
        t = row_times(st.t, dt, m)
        for o, values in plan.split(S[:m]):  # one call per compiled call, told the blocks
            obs[o].record_values(n + 1, t, values, feed)
        return last, m

    return _run_chunks(state, dt, n_steps, len(S), step, bar, label, recorder)


def _stepped_again(integ, system, state, dt, m, n, obs, cols, feed):
    """``m`` steps from ``state`` that came out NaN/inf, stepped again ``feed`` rows at a time by
    columns (whole rows if an observer reads no columns: a few rows, as the rows loop keeps) up to
    the first bad step, the observers fed each block: ``(last state, steps done)``."""
    def step(st, k, done):
        if cols is not None:
            blk, st, n_ok = integ.step_columns(system, st, dt, k, new_column_block(k, cols), n0=n + done)
        else:
            blk, st, n_ok = integ.step_block(system, st, dt, k, None, n0=n + done)
        _feed_block(obs, None, None, blk.rows(0, n_ok))
        return blk, st, n_ok

    return stepped_to_first_bad(step, state, m, feed)


def _run_blocks(integ, system, state, dt, n_steps, obs, hook, recorder, bar, label):
    """Compiled blocks of steps; the observers see each block (or its rows) as it is done:
    ``(last state, Newton iterations over the run)`` (a block's last state carries its own).
    A run that nobody reads steps without keeping states (``_run_bare``)."""
    if not obs and hook is None and recorder is None:
        done = _run_bare(integ, system, state, dt, n_steps, bar, label)
        if done is not None:
            return done
    if hook is None and (recorder is None or getattr(recorder, "states_every", None) is not None):
        done = _run_values(integ, system, state, dt, n_steps, obs, bar, label, recorder)
        if done is not None:
            return done
    cols = _observed_columns(obs, hook, recorder)
    if cols is not None:
        done = _run_columns(integ, system, state, dt, n_steps, obs, cols, bar, label, recorder)
        if done is not None:
            return done
    rows = min(block_rows(system.ndof), n_steps)
    lend = None if recorder is None else recorder.block_buffers  # a history that keeps the blocks it lends
    buffers = None if lend is not None else new_block(rows, system.ndof)
    energies = _energies_read(obs, hook)
    n = newton = 0
    while n < n_steps:
        m = min(rows, n_steps - n)
        buf = lend(m, system.ndof) if lend is not None else buffers
        buf.energies = energies
        blk, state, n_ok = integ.step_block(system, state, dt, m, buf, n0=n)
        newton += state.newton_iterations
        if n_ok < m:  # the observers see the good rows, then the run stops at the bad one
            _feed_block(obs, hook, recorder, blk.rows(0, n_ok), lend is not None)
            raise _instability(label, n + n_ok + 1, state.t + dt, dt)
        _feed_block(obs, hook, recorder, blk, lend is not None)
        n += m
        if bar is not None:
            bar.update(m)
    return state, newton


def _instability(label, n, t, dt):
    return InstabilityError(
        f"{label}: the state became NaN/inf at step {n} (t = {t:.6e} s, dt = {dt:.3e} s). "
        f"For an explicit integrator dt is likely above its stability limit: reduce dt "
        f"(see topopt_gran.solve.stability.explicit_dt_limit)."
    )


def _feed(observers, hook, recorder, n, state):
    for o in observers:
        o.record(n, state)
    if recorder is not None:
        recorder.record(n, state)
    if hook is not None:
        hook(n, state)


def _feed_block(observers, hook, recorder, blk, lent=False):
    """Each observer takes the block (``Observer.record_block``: whole, or row by row);
    the recorder keeps the block without a copy if it ``lent`` the buffers. An empty block (a run
    that blew up at a block's first step) is nobody's business."""
    if len(blk) == 0:
        return
    for o in observers:
        o.record_block(blk)
    if recorder is not None:
        recorder.record_block(blk, copy=not lent)
    if hook is not None:
        for r in range(len(blk)):
            hook(blk.n0 + r, blk.state(r))


def _progress(n_steps, enabled, label):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=n_steps, desc=label, unit="step", leave=False)
