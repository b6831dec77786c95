"""What an optimisation study checks and builds before it runs: the problem, its reduced
problem, the optimiser (its flags checked), the workers of its populations."""
from __future__ import annotations

import contextlib

from topopt_gran.batch import attach_batch, check_scheduler
from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import InputError, InstabilityError
from topopt_gran.model.problem import build_problem, refuse_flag_and_set
from topopt_gran.optim import get_optimizer
from topopt_gran.reduced.functional import ReducedProblem
from topopt_gran.solve.simulate import step_count
from topopt_gran.solve.stability import check_explicit_dt


def optimization_problem(problem: str, overrides: dict | None = None, integrator: str | None = None):
    """Build a registered problem (or module path) that declares an optimisation."""
    prob = build_problem(problem, overrides or {})
    if prob.optimization is None:
        raise InputError(f"problem {problem!r} declares no optimisation; choose one of the optimisation "
                         "problems (see `topopt-gran list`)")
    refuse_flag_and_set(prob, overrides or {}, {"integrator": ("--integrator", integrator)})
    return prob


def reduced_problem(problem: str, overrides: dict | None = None, integrator: str | None = None,
                    criterion: str | None = None):
    """Build a registered problem (or module path) and its reduced problem."""
    prob = optimization_problem(problem, overrides, integrator)
    return prob, ReducedProblem(prob, integrator=integrator, criterion=criterion)


def run_criterion(prob, opt, criterion: str | None) -> str:
    """What the run minimises: ``criterion`` if given, else the problem's goal quantity
    (``OptimizationSpec.criterion``) for optimisers that judge designs by forward runs, and the
    objective for gradient optimisers (they need ``grad f`` of the ``f`` they minimise)."""
    if criterion is None:
        return "objective" if opt.needs_gradient else prob.optimization.criterion
    if criterion != "objective" and opt.needs_gradient:
        raise InputError(f"--criterion {criterion}: optimiser {opt.name!r} needs the gradient of what it "
                         "minimises, and only the objective has one; use --criterion objective or a "
                         "forward-verified optimiser (discrete, bga, greedy_search, flip_search)")
    return criterion


def attach_screen(rp, prob, factor: float) -> None:
    """Give ``rp`` the screening model a multi-fidelity optimiser asks for (``needs_screen``): the
    same problem at a time step ``factor`` times larger (``rp.screen``), and the cost of one of its
    analyses in analyses of ``rp`` (``rp.screen_cost``, the ratio of their time steps)."""
    dt = rp.dt * factor
    try:
        check_explicit_dt(rp.scene, rp.integrator, dt)
    except InstabilityError as exc:
        raise InputError(f"--option screen_factor={factor:g}: the screening model's time step {dt:.3e} s is "
                         f"unstable for the explicit integrator {rp.integrator!r}; choose a smaller "
                         f"screen_factor or an implicit integrator ({exc})") from None
    rp.screen = ReducedProblem(prob, integrator=rp.integrator, dt=dt, criterion=rp.criterion,
                               integrator_options=rp.integrator_options)
    rp.screen.x0 = rp.x0.copy()  # a start given to the run (--x0) is the screen's start too
    rp.screen_cost = step_count(rp.t_end, rp.screen.dt) / step_count(rp.t_end, rp.dt)


def population_workers(rp, problem: str, scheduler: str | None, workers: int | None):
    """``rp.f_many`` (and its screening model's) on a batch evaluator while the optimiser runs
    (docs/parallel.md)."""
    if scheduler in (None, "inprocess"):
        return contextlib.nullcontext()
    stack = contextlib.ExitStack()
    for model in (rp, getattr(rp, "screen", None)):
        if model is not None:
            stack.enter_context(attach_batch(model, scheduler=scheduler, n_workers=2 if workers is None else workers,
                                             name_or_path=problem))
    return stack


def checked_optimizer(optimizer: str, options: dict | None, seed=None, scheduler=None, workers=None):
    """The optimiser with its options checked, and the flags that have no effect with it refused.

    ``--seed`` for an algorithm that draws no random numbers, ``--scheduler`` for one that
    evaluates one design at a time, ``--workers`` without a scheduler that starts workers:
    each would be accepted and do nothing, so each is an InputError.
    """
    if options is not None and not isinstance(options, dict):
        raise InputError(f"options={options!r}: give a dict {{option: value}} (--option key=value)")
    if not isinstance(optimizer, str):
        raise InputError(f"optimizer={optimizer!r}: give an optimiser name (--optimizer)")
    opt = get_optimizer(optimizer, **dict(options or {}))
    if seed is not None and not opt.uses_seed:
        raise InputError(f"--seed {seed}: optimiser {opt.name!r} draws no random numbers, so a seed has no "
                         "effect; drop --seed")
    if scheduler not in (None, "inprocess") and not opt.evaluates_batches:
        raise InputError(f"--scheduler {scheduler}: optimiser {opt.name!r} evaluates one design at a time, so "
                         "there is nothing to spread over workers; drop --scheduler (it serves populations, "
                         "--optimizer bga)")
    if workers is not None:
        check_arg("--workers", workers, int, Param("worker processes", "", 1, 1024), sep=" ")
        if scheduler not in ("processes", "local"):
            raise InputError(f"--workers {workers} sets how many workers --scheduler processes or local starts; "
                             f"with --scheduler {scheduler or 'inprocess'} it has no effect")
    check_scheduler(scheduler)  # an unreachable address is refused now, not at the first population
    return opt
