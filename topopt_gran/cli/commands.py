"""Registration point for further CLI sub-commands.

Each entry is a function ``register(subparsers)`` that adds one sub-command
whose handler is set with ``set_defaults(func=...)``. A new command is one
function (in its own module) plus one line here.
"""
from topopt_gran.cli.optimize import register as _register_optimize  # optimize, compare, gradcheck
from topopt_gran.cli.physics import register as _register_physics  # collision-model
from topopt_gran.cli.sweep import register as _register_sweep  # sweep (parallel parameter sweeps)

#: in the order ``--help`` lists the commands
REGISTERED = [_register_physics, _register_optimize, _register_sweep]
