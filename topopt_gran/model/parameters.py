"""Problem parameters: meaning, range and unit, declared once.

A problem module's ``build(**params)`` signature gives each parameter its
default, hence its type. What the signature cannot say (the accepted range,
the unit, what the parameter means) is a :class:`~topopt_gran.checks.Param`. The parameters that
recur across problems (``v0``, ``t_end``, ``dt``, ``k``, ``rows`` ...) are
declared here in :data:`SHARED`; a module declares its own, or overrides a
shared one, in a module-level ``PARAMETERS = {name: Param(...)}``.

Three readers, one source: ``topopt-gran list`` prints the specs,
:func:`check_value` refuses a value outside them before anything is built
(``build_problem`` and ``sweep``), and ``docs/parameters.md`` is the output of
``topopt-gran list --markdown`` (a test keeps it current).

The shared specs serve the registered problems. A user's module declares its
own ``PARAMETERS`` (or none); a parameter without a spec is checked by type
only (a float must be finite).
"""
from __future__ import annotations

from topopt_gran.checks import Param, accepted_text, check_arg  # noqa: F401  (Param re-exported for problem modules)
from topopt_gran.errors import InputError
from topopt_gran.model.materials import MATERIALS

#: The smallest value of a design variable (a bead never vanishes: its stiffness and mass stay
#: positive). Declared here, in the model, because the problems' ``x0`` parameter is bounded by it;
#: the design maps clamp to the same number (``topopt_gran.design.maps`` imports it).
X_MIN = 0.001


def _materials() -> tuple:
    return tuple(sorted(MATERIALS))


def _ptfe_steel_ratio() -> float:
    return MATERIALS["ptfe"].E / MATERIALS["steel"].E


#: Parameters shared by the registered problems (a module's ``PARAMETERS`` take precedence).
SHARED: dict[str, Param] = {
    "v0": Param("striker speed (past the elastic Hertz regime a run warns)", "m/s", 0.0, 1000.0, low_open=True),
    "t_end": Param("end time of the transient", "s", 0.0, 10.0, low_open=True),
    "dt": Param("time step", "s", 0.0, 1e-3, low_open=True),
    # its choices are the integrator registry's names, published by topopt_gran.solve.integrators
    # (a later stage, which this module may not import)
    "integrator": Param("time integrator"),
    "geometry": Param("Hertz contact kinematics: linearised (reference) or exact", choices=("linearised", "exact")),
    "material": Param("bead material", choices=_materials()),
    "intruder": Param("intruder material", choices=_materials()),
    "walls": Param("walls around the packing"),
    "n": Param("number of beads", "beads", 2, 1_000_000),
    "k": Param("beads per side of the hexagonal packing", "beads", 2, 500),
    "rows": Param("rows of beads (even: the striker is centred between two rows)", "beads", 4, 1000),
    "cols": Param("columns of beads", "beads", 3, 1000),
    "p": Param("SIMP exponent of the stiffness interpolation", "", 1.0, 10.0),
    "q": Param("SIMP exponent of the density interpolation", "", 1.0, 10.0),
    "S": Param("p-norm exponent over the target particles (8: ~max; 1: sum)", "", 1.0, 64.0),
    "T": Param("p-norm exponent over time (8: ~max; 1: sum)", "", 1.0, 64.0),
    "w": Param("weight of the 0/1 penalty w sum (x (1 - x))^2; 0 = no penalty", "", 0.0, 1e6),
    "time": Param("time measure of the objective: sum over steps or integral", choices=("sum", "integral")),
    "x0": Param("uniform start design", "", X_MIN, 1.0),
    "n_max": Param("number of intruders allowed (volume and SRV constraints); 0 = unconstrained", "intruders",
                   0, 1_000_000),
    "srv": Param("with n_max > 0: add the SRV constraint that forces 0/1 designs (false: the relaxed problem, "
                 "volume only)"),
    "guess_k": Param("arm length of the educated-guess triangle (4 guess_k intruders; reduced to fit)", "sites",
                     1, 500),
    "E0_ratio": Param("start design: every bead at this fraction of the steel Young's modulus "
                      "(between PTFE and steel)", "", _ptfe_steel_ratio(), 1.0),
}


def specs_of(module) -> dict[str, Param]:
    """Name -> :class:`Param` for the parameters of ``module`` that have one.

    The shared specs apply to the registered problems (``topopt_gran.problems``); a user's
    module has only its own ``PARAMETERS`` (its ``n`` need not be a number of beads).
    """
    own = getattr(module, "PARAMETERS", None) or {}
    if not isinstance(own, dict) or not all(isinstance(v, Param) for v in own.values()):
        where = getattr(module, "__file__", None) or module.__name__
        raise InputError(f"problem module {where}: PARAMETERS must map names to topopt_gran.model.parameters.Param")
    registered = module.__name__.startswith("topopt_gran.problems.")
    return {**SHARED, **own} if registered else dict(own)


def type_name(default) -> str:
    return "str" if default is None else type(default).__name__


def check_value(name: str, value, default, spec: Param | None, flag: str = "--set") -> None:
    """Refuse ``value`` of problem parameter ``name`` if it has the wrong type or lies outside ``spec``."""
    if default is None or not isinstance(default, (bool, int, float, str)):
        return  # tuples, None defaults ...: the module checks them
    check_arg(f"{flag} {name}" if flag else name, value, type(default), spec, default=default, name=name)


def describe(name: str, default, spec: Param | None) -> str:
    """One line of ``topopt-gran list``: default, type, range, meaning."""
    head = f"{name} = {default!r}"
    kind = type(default) if isinstance(default, (bool, int, float, str)) else str
    if spec is None:
        return f"{head:<28} {type_name(default)}"
    return f"{head:<28} {accepted_text(kind, spec)}: {spec.doc}"
