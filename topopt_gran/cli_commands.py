"""Registration point for further CLI sub-commands.

Each entry is a function ``register(subparsers)`` that adds one sub-command
whose handler is set with ``set_defaults(func=...)``. A new command is one
function (in its own module) plus one line here.
"""
REGISTERED = []

from .cli_physics import register as _register_physics  # noqa: E402

REGISTERED.append(_register_physics)

from .cli_optimize import register as _register_optimize  # noqa: E402  (optimize, compare, gradcheck)

REGISTERED.append(_register_optimize)

from .cli_sweep import register as _register_sweep  # sweep (parallel parameter sweeps)  # noqa: E402

REGISTERED.append(_register_sweep)
