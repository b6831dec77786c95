"""What a worker needs to rebuild a reduced problem (:class:`ProblemSpec`), and its per-process cache."""
from __future__ import annotations

import json
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

from topopt_gran.errors import InputError
from topopt_gran.model.problem import build_problem, known_problems
from topopt_gran.reduced.functional import ReducedProblem


@dataclass(frozen=True)
class ProblemSpec:
    """What a worker needs to rebuild a reduced problem: cheap to ship, rebuilt once per process.

    ``overrides`` maps problem parameters to values (or ``--set`` strings);
    ``integrator``, ``dt``, ``history``, ``t_end``, ``criterion``: ``None`` = the problem's;
    ``integrator_options``: ``(key, value)`` pairs over the problem's own.
    """

    name_or_path: str
    overrides: dict = field(default_factory=dict)
    integrator: str | None = None
    dt: float | None = None
    history: str | None = None
    t_end: float | None = None
    criterion: str | None = None
    integrator_options: tuple = ()

    def __hash__(self):
        return hash(self.key())

    def key(self) -> str:
        """Cache key: equal for specs that build the same reduced problem."""
        path = self.name_or_path
        if path.endswith(".py") or os.sep in path:
            path = os.path.abspath(path)
        return json.dumps([path, sorted((str(k), repr(v)) for k, v in self.overrides.items()),
                           self.integrator, None if self.dt is None else repr(float(self.dt)), self.history,
                           None if self.t_end is None else repr(float(self.t_end)), self.criterion,
                           [(str(k), repr(v)) for k, v in self.integrator_options]])

    def build(self) -> ReducedProblem:
        """A fresh :class:`ReducedProblem` (not cached; see :func:`problem_for`)."""
        prob = build_problem(self.name_or_path, dict(self.overrides))
        return ReducedProblem(prob, integrator=self.integrator, dt=self.dt, history=self.history,
                              t_end=self.t_end, criterion=self.criterion,
                              integrator_options=dict(self.integrator_options))

    @classmethod
    def from_reduced(cls, rp, name_or_path: str | None = None) -> "ProblemSpec":
        """The spec that rebuilds ``rp`` (its problem's parameters, integrator, dt, history, t_end).

        ``name_or_path`` is needed when the problem came from a module file
        (its ``Problem.name`` is then not a registered name).
        """
        name = name_or_path or rp.problem.name
        if name_or_path is None and name not in known_problems():
            raise InputError(f"problem {name!r} is not a registered problem; give name_or_path (the module "
                             "file it was built from) so that workers can rebuild it")
        return cls(name, dict(rp.problem.params), rp.integrator, float(rp.dt), rp.history, float(rp.t_end),
                   rp.criterion, tuple(sorted(rp.integrator_options.items())))


#: spec key -> ReducedProblem, per process (a worker rebuilds a problem once)
_PROBLEMS: "OrderedDict[str, Any]" = OrderedDict()
_PROBLEM_CACHE_SIZE = 4


def problem_for(spec: ProblemSpec) -> ReducedProblem:
    """The cached :class:`ReducedProblem` of ``spec`` in this process (built on first use)."""
    key = spec.key()
    rp = _PROBLEMS.get(key)
    if rp is None:
        rp = spec.build()
        _PROBLEMS[key] = rp
        while len(_PROBLEMS) > _PROBLEM_CACHE_SIZE:
            _PROBLEMS.popitem(last=False)
    _PROBLEMS.move_to_end(key)
    return rp
