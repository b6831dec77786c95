"""What every CLI command shares: the common options and the ``--set`` help."""
from __future__ import annotations

#: ``--set`` help, shared by the commands that build a problem
SET_HELP = "override a problem parameter (repeatable; default: the problem's values, see `list`)"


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
