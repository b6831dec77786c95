"""Registration point for further CLI sub-commands.

Each entry is a function ``register(subparsers)`` that adds one sub-command
whose handler is set with ``set_defaults(func=...)``. A new command is one
function (in its own module) plus one line here.
"""
REGISTERED = []

from topopt_gran.cli.physics import register as _register_physics  # noqa: E402

REGISTERED.append(_register_physics)

from topopt_gran.cli.optimize import register as _register_optimize  # noqa: E402  (optimize, compare, gradcheck)

REGISTERED.append(_register_optimize)

from topopt_gran.cli.sweep import register as _register_sweep  # sweep (parallel parameter sweeps)  # noqa: E402

REGISTERED.append(_register_sweep)
