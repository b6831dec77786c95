"""Problems: a scene plus what to run and what to report.

A problem-definition module (in ``problems/`` or any file) defines
``build(**params) -> Problem``; every parameter has a default, so
``build()`` is the reference setup. ``topopt-gran list`` reads the
parameters from the signature; ``--set key=value`` is converted to the
default's type.
"""
from __future__ import annotations

import importlib
import inspect
import os
from dataclasses import dataclass, field

from .errors import InputError
from .scene import Scene


@dataclass
class Problem:
    name: str
    scene: Scene
    t_end: float
    params: dict = field(default_factory=dict)
    analyses: list = field(default_factory=list)  # Analysis objects (forward post-processing)
    description: str = ""
    # optimisation problems fill these in (see topopt_gran.reduced)
    optimization: object = None

    def observers(self):
        """The observers the analyses need, by analysis."""
        return [a.observers(self) for a in self.analyses]

    def analyse(self, run, observers) -> dict:
        out = {}
        for a, obs in zip(self.analyses, observers):
            out.update(a.evaluate(self, run, obs))
        return out


class Analysis:
    """Forward post-processing: declares observers, turns their records into outputs."""

    def observers(self, problem) -> list:
        return []

    def evaluate(self, problem, run, observers) -> dict:
        raise NotImplementedError


# --- finding and building problem modules -------------------------------------
def known_problems() -> dict[str, str]:
    from .problems import PROBLEMS

    return dict(PROBLEMS)


def load_problem_module(name_or_path: str):
    """A registered problem name, or a path to a problem module file."""
    if name_or_path.endswith(".py") or os.sep in name_or_path:
        from .validation import load_module_file

        mod = load_module_file(
            name_or_path, "topopt_gran_user_problem_" + os.path.splitext(os.path.basename(name_or_path))[0])
    else:
        known = known_problems()
        if name_or_path not in known:
            raise InputError(
                f"unknown problem {name_or_path!r}; known problems: {', '.join(sorted(known))} "
                f"(or give a path to a problem module .py file)")
        mod = importlib.import_module(f"topopt_gran.problems.{known[name_or_path]}")
    if not callable(getattr(mod, "build", None)):
        raise InputError(f"problem module {name_or_path!r} defines no build(**params) function")
    return mod


def problem_parameters(mod) -> dict:
    """Parameter name -> default, from ``build``'s signature."""
    out = {}
    for p in inspect.signature(mod.build).parameters.values():
        if p.default is inspect.Parameter.empty:
            where = getattr(mod, "__file__", None) or mod.__name__
            raise InputError(f"problem parameter {p.name!r} of {where} has no default; give it one "
                             f"(build({p.name}=...))")
        out[p.name] = p.default
    return out


def convert_value(key: str, text: str, default):
    """Convert a ``--set`` string to the type of the parameter's default."""
    try:
        if isinstance(default, bool):
            low = text.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
        if default is None:
            return text
        if isinstance(default, (tuple, list)):
            return type(default)(type(default[0])(t) for t in text.split(",")) if default else tuple(text.split(","))
        return type(default)(text)
    except ValueError:
        raise InputError(
            f"--set {key}={text}: expected a value of type {type(default).__name__} "
            f"(default {default!r})") from None


def build_problem(name_or_path: str, overrides: dict | None = None) -> Problem:
    """Build a problem from its name and ``key -> value`` overrides (strings or values)."""
    mod = load_problem_module(name_or_path)
    params = problem_parameters(mod)
    kwargs = {}
    for key, val in (overrides or {}).items():
        if key not in params:
            raise InputError(
                f"problem {name_or_path!r} has no parameter {key!r}; its parameters: "
                f"{', '.join(f'{k}={v!r}' for k, v in params.items())}")
        kwargs[key] = convert_value(key, val, params[key]) if isinstance(val, str) else val
    from .validation import call_build

    prob = call_build(mod, name_or_path, kwargs)  # InputError if build raises or returns no Problem
    prob.params = {**params, **kwargs}
    return prob


def parse_set(items, flag: str = "--set", convert=None) -> dict:
    """``key=value`` items of a repeated CLI flag -> dict (values converted by ``convert``)."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"{flag} {item!r}: use key=value")
        k, v = item.split("=", 1)
        out[k.strip()] = convert(v.strip()) if convert else v.strip()
    return out
