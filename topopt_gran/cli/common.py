"""What every CLI command shares: the common options, the ``--set`` help, ``--integrator-option``."""
from __future__ import annotations

import json

#: ``--set`` help, shared by the commands that build a problem
SET_HELP = "override a problem parameter (repeatable; default: the problem's values, see `list`)"
#: ``--integrator-option`` help, shared by the commands that run transients
INTEGRATOR_OPTION_HELP = ("an option of the time integrator (repeatable), e.g. guess=extrapolated and stop=predicted "
                          "for a faster Newmark Newton (docs/solvers.md; default: the integrator's own)")


def json_or_text(v: str):
    """A ``KEY=VALUE`` flag's value: JSON where it parses (numbers, true/false, lists), else the text."""
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def add_integrator_option(p) -> None:
    p.add_argument("--integrator-option", action="append", metavar="KEY=VALUE", help=INTEGRATOR_OPTION_HELP)


def integrator_option_values(items) -> dict:
    """``--integrator-option KEY=VALUE`` items as a dict (values as :func:`json_or_text`)."""
    from topopt_gran.model.problem import parse_set

    return parse_set(items, "--integrator-option", json_or_text)


def add_common(p, allow_large: bool = True, progress: bool = True) -> None:
    """The options every command has: ``--quiet`` / ``--verbose`` (through ``logging``, see
    :func:`topopt_gran.cli.app.configure_logging`) and, where it runs transients, ``--allow-large`` (lift the bounds of
    ``topopt_gran.model.limits``: steps, particles, time, memory)."""
    bars = "no progress bars and " if progress else ""
    p.add_argument("--quiet", "-q", action="store_true",
                   help=f"{bars}no info messages; warnings and errors still print")
    p.add_argument("--verbose", "-v", action="count", default=0,
                   help="-v: say what each step does (info), -vv: debug details (default: warnings only)")
    if allow_large:
        p.add_argument("--allow-large", action="store_true",
                       help="run even past the bounds on steps (1e8), particles, estimated time and memory")
