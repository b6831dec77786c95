"""Implicit Newmark against velocity Verlet per step, and the Newmark gradient against its forward run.

Issue 18, item 4: a compiled Newmark step should cost <= 3 Verlet steps. Scene: the
`dispersion` scene (20 x 20 packing, TC intruders in all 361 sites at x = 0.5, centred
striker at 0.095 m/s: 762 bodies, 2284 contacts), as in benchmarks/adjoint.py. Measured side
by side in one run, each value the minimum over ``--repeat`` interleaved rounds (the machine is
shared: the minimum is the least disturbed run):

- the forward run (``simulate``, no observers) of Newmark at dt = 1e-6 s over ``--t-end``:
  compiled with Newton started at ``a_n`` (``guess="previous"``, the default) and at the
  extrapolated acceleration (``guess="extrapolated"``), each with the default stop
  (``stop="residual"``) and the predicted one (``stop="predicted"``), and in the Python step
  loop; and of Verlet at dt = 5e-8 s over the same time in compiled blocks: microseconds per
  step, Newton iterations per step, and the ratio Newmark step / Verlet step;
- the fused force pass alone (its energy discarded, as the loop calls it in a run that reads
  none) at the state half-way through the Newmark run, in Verlet steps,
  and the force evaluations a Newmark step makes (counted in the Python step loop, whose
  decisions are the compiled loop's), times that force pass, printed under the ratios: what the
  evaluations alone cost at the mid-run state. Until stop 31 this line was called the floor; the
  force pass costs more mid-run than over the run's average (contacts open and close), so since
  the force pass lost its energy sum (stop 32) the line can exceed the measured step;
- the reduced problem's gradient (``f`` + ``grad``, store-all history, next gradient at another
  x) against its forward evaluation (``evaluate``), compiled and in Python.

    .venv/bin/python benchmarks/newmark_speed.py [--t-end 1.5e-3] [--repeat 3]
"""
import argparse
import contextlib
import time

from adjoint import problem as adjoint_problem  # benchmarks/adjoint.py, beside this file
from speed import force_pass  # benchmarks/speed.py
from topopt_gran.solve import integrators
from topopt_gran.solve.assembly import System
from topopt_gran.solve.integrators.newmark import NewmarkFamily
from topopt_gran.solve.simulate import simulate

DT = {"newmark": 1e-6, "verlet": 5e-8}  # as benchmarks/adjoint.py's
GOAL = 3.0  # Verlet steps per Newmark step


@contextlib.contextmanager
def stepping(compiled, guess="previous", stop="residual"):
    """Runs inside step compiled (or in the Python loops: ``blocked`` says no) with Newton's
    ``guess`` and ``stop``, set on the registered integrator that every run's integrator is
    configured from: one switch for the forward runs and the reduced problems alike."""
    registered = integrators.get("newmark")
    blocked, default = NewmarkFamily.blocked, (registered.guess, registered.stop)
    if not compiled:
        NewmarkFamily.blocked = lambda self, system: False
    registered.guess, registered.stop = guess, stop
    try:
        yield
    finally:
        NewmarkFamily.blocked, (registered.guess, registered.stop) = blocked, default


def evaluations_per_step(rp, guess, stop) -> float:
    """Force evaluations per Newmark step of Newton, counted in the Python step loop."""
    integ = integrators.make_integrator("newmark", compiled=False, guess=guess, stop=stop)
    integ.newton_log = []
    simulate(rp.problem.scene, rp.t_end, "newmark", DT["newmark"], props=rp.props(rp.x0), energy_drift=False,
             preflight=False, integrator_instance=integ)
    return sum(evaluations for evaluations, _ in integ.newton_log) / len(integ.newton_log)


def problem(t_end, integrator):
    """The reduced `dispersion` problem of benchmarks/adjoint.py at x = 0.5, store-all history."""
    return adjoint_problem(t_end, integrator, "store")


def forward(rp, integrator):
    """``(wall time, steps, Newton iterations)`` of a bare forward run at the design x0."""
    run = simulate(rp.problem.scene, rp.t_end, integrator, DT[integrator], props=rp.props(rp.x0),
                   energy_drift=False, preflight=False)
    return run.wall_time_s, run.steps, run.newton_iterations


def mid_run_force(rp, repeat: int) -> float:
    """Seconds of one fused force evaluation at the state half-way through the Newmark run
    (contacts open and close through a run, and the force pass costs more mid-run than at its end)."""
    system = System(rp.problem.scene, rp.props(rp.x0))
    run = simulate(rp.problem.scene, 0.5 * rp.t_end, "newmark", DT["newmark"], system=system,
                   energy_drift=False, preflight=False)
    force_pass(system, run.final_state.u, 1)  # compile (or load) it
    return min(force_pass(system, run.final_state.u, 2000) for _ in range(repeat))


def gradient(rp, k):
    """``(forward evaluation, next gradient)`` wall times at a design not seen before."""
    x = (0.98 - 0.01 * k) * rp.x0
    t0 = time.perf_counter()
    rp.evaluate(x)
    fwd = time.perf_counter() - t0
    x = (0.97 - 0.01 * k) * rp.x0
    t0 = time.perf_counter()
    rp.f(x)
    rp.grad(x)
    return fwd, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=1.5e-3, help="simulated time per run, s (default 1.5e-3)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds; the minimum counts (default 3)")
    args = ap.parse_args()
    cases = {"newmark compiled": ("newmark", True, "previous", "residual"),
             "newmark extrap.": ("newmark", True, "extrapolated", "residual"),
             "newmark predicted": ("newmark", True, "previous", "predicted"),
             "newmark extr.+pred.": ("newmark", True, "extrapolated", "predicted"),
             "newmark python": ("newmark", False, "previous", "residual"),
             "verlet compiled": ("verlet", True, "previous", "residual")}
    compiled_newmark = [name for name, case in cases.items() if case[:2] == ("newmark", True)]
    rps = {name: problem(args.t_end, case[0]) for name, case in cases.items()}
    for integ, compiled, guess, stop in cases.values():  # compile (or load) the loops outside the timings
        warm = problem(40 * DT[integ], integ)
        with stepping(compiled, guess, stop):
            warm.f(warm.x0)
            warm.grad(warm.x0)
    walls = {name: [] for name in cases}
    grads = {name: [] for name in cases if name.startswith("newmark")}
    facts = {}
    for k in range(args.repeat):
        for name, (integ, compiled, guess, stop) in cases.items():
            with stepping(compiled, guess, stop):
                wall, steps, newton = forward(rps[name], integ)
                if name in grads:
                    grads[name].append(gradient(rps[name], k))
            walls[name].append(wall)
            facts[name] = (steps, newton)
    us = {}
    print(f"dispersion scene, t_end = {args.t_end:g} s, minimum of {args.repeat} rounds")
    for name in cases:
        steps, newton = facts[name]
        us[name] = 1e6 * min(walls[name]) / steps
        iters = f", {newton / steps:.2f} Newton iterations/step" if newton is not None else ""
        print(f"{name:19s} forward: {min(walls[name]):.3f} s, {steps} steps, {us[name]:.1f} us/step{iters}")
    for name, rows in grads.items():
        fwd, grad = min(r[0] for r in rows), min(r[1] for r in rows)
        print(f"{name:19s} gradient {grad:.3f} s / forward {fwd:.3f} s = {grad / fwd:.2f}")
    for name in (*compiled_newmark, "newmark python"):
        ratio = us[name] / us["verlet compiled"]
        print(f"{name} step / verlet step = {ratio:.2f} (goal <= {GOAL:g})")
    print(f"newmark python step / compiled step = {us['newmark python'] / us['newmark compiled']:.2f}")
    force = 1e6 * mid_run_force(rps["newmark compiled"], args.repeat) / us["verlet compiled"]
    print(f"force pass at the mid-run state = {force:.2f} Verlet steps")
    for name in compiled_newmark:
        evaluations = evaluations_per_step(rps[name], *cases[name][2:])
        print(f"{name} force passes alone: {evaluations:.2f} evaluations/step x the mid-run force pass = "
              f"{evaluations * force:.2f} Verlet steps")


if __name__ == "__main__":
    main()
