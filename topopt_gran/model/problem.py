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
import logging
import os
from dataclasses import dataclass, field

import numpy as np

from topopt_gran.errors import InputError, TopoptGranError
from topopt_gran.model import element  # element.entry_points: one seam for every plugin lookup
from topopt_gran.model.loader import DEBUG_ENV, load_module_file, where
from topopt_gran.model.parameters import check_value, specs_of
from topopt_gran.model.scene import Scene

log = logging.getLogger(__name__)


@dataclass
class Problem:
    name: str
    scene: Scene
    t_end: float
    params: dict = field(default_factory=dict)
    analyses: list = field(default_factory=list)  # Analysis objects (forward post-processing)
    description: str = ""
    # optimisation problems fill these in (see topopt_gran.reduced.functional)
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

    #: the output keys :meth:`evaluate` returns, if the analysis declares them (``sweep --plot``
    #: is checked against them before the run); None: not declared
    outputs: tuple | None = None

    def observers(self, problem) -> list:
        return []

    def evaluate(self, problem, run, observers) -> dict:
        raise NotImplementedError


# --- finding and building problem modules -------------------------------------
#: Entry-point group through which installed packages contribute problems: ``name = "module"``
#: (a module that defines ``build(**params) -> Problem``) in their ``pyproject.toml``.
PROBLEM_ENTRY_POINTS = "topopt_gran.problems"


def registered_problems() -> dict[str, str]:
    """Name -> module file of the problems in ``problems/`` (its ``PROBLEMS`` table). The model
    finds its plugins by name, as it finds entry points: it depends on none of them."""
    return importlib.import_module("topopt_gran.problems").PROBLEMS


def known_problems() -> dict[str, str]:
    """Problem name -> module: the registered ones (``problems/``, module file name) and the
    installed packages' (entry points of :data:`PROBLEM_ENTRY_POINTS`, ``package:module``)."""
    out = dict(registered_problems())
    for name, ep in plugin_problems().items():
        out.setdefault(name, ep.value)
    return out


def plugin_problems() -> dict:
    """Name -> entry point of the problems installed packages contribute (a registered name wins)."""
    registered = registered_problems()
    return {ep.name: ep for ep in element.entry_points(PROBLEM_ENTRY_POINTS) if ep.name not in registered}


def problem_origin(name: str) -> str:
    """Where a known problem comes from: ``built-in`` or ``package <dist> (<module>)``."""
    ep = plugin_problems().get(name)
    if ep is None:
        return "built-in"
    return f"package {getattr(ep.dist, 'name', '?')} ({ep.value})"


def _load_plugin_problem(name: str, ep):
    try:
        mod = ep.load()
    except Exception as exc:
        raise InputError(f"problem {name!r} of package {getattr(ep.dist, 'name', '?')} (entry point {ep.value!r} "
                         f"in group {PROBLEM_ENTRY_POINTS!r}) failed to load: {type(exc).__name__}: {exc}; fix "
                         "or uninstall that package") from exc
    return mod


def load_problem_module(name_or_path: str | os.PathLike):
    """A registered problem name, or a path (``str`` or ``pathlib.Path``) to a problem module file."""
    name_or_path = problem_label(name_or_path)
    if name_or_path.endswith(".py") or os.sep in name_or_path:
        mod = load_module_file(
            name_or_path, "topopt_gran_user_problem_" + os.path.splitext(os.path.basename(name_or_path))[0])
    else:
        registered = registered_problems()
        if name_or_path in registered:
            mod = importlib.import_module(f"topopt_gran.problems.{registered[name_or_path]}")
        else:
            plugins = plugin_problems()
            if name_or_path not in plugins:
                raise InputError(
                    f"unknown problem {name_or_path!r}; known problems: {', '.join(sorted(known_problems()))} "
                    f"(or give a path to a problem module .py file)")
            mod = _load_plugin_problem(name_or_path, plugins[name_or_path])
    if not callable(getattr(mod, "build", None)):
        raise InputError(f"problem module {name_or_path!r} defines no build(**params) function")
    return mod


def problem_label(name_or_path) -> str:
    """A problem name or module path as text; anything else is an InputError."""
    if isinstance(name_or_path, os.PathLike):
        return os.fspath(name_or_path)
    if not isinstance(name_or_path, str):
        raise InputError(f"problem {name_or_path!r} is a {type(name_or_path).__name__}; give a registered "
                         "name (see `topopt-gran list`) or the path of a problem module (str or pathlib.Path)")
    return name_or_path


def problem_parameters(mod) -> dict:
    """Parameter name -> default, from ``build``'s signature (``**params`` is not a parameter)."""
    out = {}
    for p in inspect.signature(mod.build).parameters.values():
        if p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            continue
        if p.default is inspect.Parameter.empty:
            where = getattr(mod, "__file__", None) or mod.__name__
            raise InputError(f"problem parameter {p.name!r} of {where} has no default; give it one "
                             f"(build({p.name}=...))")
        out[p.name] = p.default
    return out


def takes_any_parameter(mod) -> bool:
    """``build(**params)``: the module takes keys its signature does not name."""
    return any(p.kind == p.VAR_KEYWORD for p in inspect.signature(mod.build).parameters.values())


def parse_free_value(text: str):
    """A ``--set`` value of a parameter without a default: a number or true/false if it reads as one."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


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


def check_overrides(name_or_path, mod, overrides: dict | None, flag: str = "--set") -> dict:
    """``key -> value`` overrides checked against the module's parameters: known key, type and range.

    Strings (``--set`` text) are converted to the default's type first. Raises
    InputError naming the parameter, the value and the accepted range.
    """
    params = problem_parameters(mod)
    specs = specs_of(mod)
    free = takes_any_parameter(mod)
    if overrides is not None and not isinstance(overrides, dict):
        raise InputError(f"problem overrides {overrides!r} are a {type(overrides).__name__}; give a dict "
                         "{parameter: value}")
    kwargs = {}
    for key, val in (overrides or {}).items():
        if key not in params:
            if free:
                kwargs[key] = parse_free_value(val) if isinstance(val, str) else val
                continue
            raise InputError(
                f"problem {name_or_path!r} has no parameter {key!r}; its parameters: "
                f"{', '.join(f'{k}={v!r}' for k, v in params.items())}")
        value = convert_value(key, val, params[key]) if isinstance(val, str) else val
        check_value(key, value, params[key], specs.get(key), flag)
        kwargs[key] = value
    return kwargs


def build_problem(name_or_path: str | os.PathLike, overrides: dict | None = None) -> Problem:
    """Build a problem from its name and ``key -> value`` overrides (strings or values)."""
    name_or_path = problem_label(name_or_path)
    mod = load_problem_module(name_or_path)
    kwargs = check_overrides(name_or_path, mod, overrides)
    log.debug("building problem %s with %s", name_or_path, kwargs or "its defaults")
    prob = call_build(mod, name_or_path, kwargs)  # InputError if build raises or returns no Problem
    prob.param_defaults = problem_parameters(mod)  # a run saved before a parameter existed ran at its default
    prob.params = {**prob.param_defaults, **kwargs}
    return prob


def refuse_flag_and_set(prob: "Problem", overrides: dict, flags: dict) -> None:
    """A flag (``--dt 1e-6``) and a ``--set`` of the same problem parameter with another value
    contradict each other: refused, rather than one of them silently winning.

    ``flags``: parameter -> (flag, value or None).
    """
    for key, (flag, value) in flags.items():
        if value is not None and key in overrides and prob.params.get(key) != value:
            raise InputError(f"{flag} {value} and --set {key}={overrides[key]} give two values of one setting; "
                             "give one of them")


def parse_set(items, flag: str = "--set", convert=None) -> dict:
    """``key=value`` items of a repeated CLI flag -> dict (values converted by ``convert``).

    A key given twice is refused: the last one would silently win.
    """
    out, given = {}, {}
    for item in items or []:
        if "=" not in item:
            raise InputError(f"{flag} {item!r}: use key=value")
        k, v = (s.strip() for s in item.split("=", 1))
        if not k:
            raise InputError(f"{flag} {item!r}: the key before '=' is empty; use key=value")
        if k in out:
            raise InputError(f"{flag} {k} given twice ({flag} {given[k]} and {flag} {item}); "
                             "give each key once")
        out[k], given[k] = (convert(v) if convert else v), item
    return out


def call_build(mod, label: str, kwargs: dict):
    """``mod.build(**kwargs)``, checked: an exception or a non-Problem result is an InputError."""
    try:
        prob = mod.build(**kwargs)
    except TopoptGranError:
        raise
    except SystemExit as exc:
        raise InputError(f"problem {label!r}: build() called sys.exit({exc.code!r})"
                         f"{where(exc, getattr(mod, '__file__', None))}; a problem module must not exit: "
                         "raise an exception instead") from None
    except Exception as exc:
        args = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
        path = getattr(mod, "__file__", None)
        raise InputError(f"problem {label!r}: build({args}) raised {type(exc).__name__}: {exc}"
                         f"{where(exc, path)}; check the --set values or fix the problem module "
                         f"(set {DEBUG_ENV}=1 for the traceback)") from exc
    if not isinstance(prob, Problem):
        raise InputError(f"problem {label!r}: build() returned {type(prob).__name__}, not a "
                         "topopt_gran.model.problem.Problem; end build() with return Problem(name, scene, t_end, ...)")
    if not isinstance(prob.scene, Scene):
        raise InputError(f"problem {label!r}: Problem.scene is a {type(prob.scene).__name__}, not a "
                         "topopt_gran.model.scene.Scene; build it with topopt_gran.model.lattice or Scene(...)")
    try:
        t_end = float(prob.t_end)
    except (TypeError, ValueError):
        t_end = float("nan")
    if not (np.isfinite(t_end) and t_end > 0):
        raise InputError(f"problem {label!r}: t_end={prob.t_end!r} must be a positive time in seconds; "
                         "fix it (--set t_end=... if the problem has that parameter)")
    return prob
