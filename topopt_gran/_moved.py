"""The flat module paths of release 0.1 (``topopt_gran.problem``, ``topopt_gran.lattice``, ...),
still importable: a problem module or plugin written against them keeps working, with a
``DeprecationWarning`` naming the new path. Each old name is the *same* module object as
its new one (no second copy, so classes and registries stay one). The old modules
``reduced``, ``responses``, ``batch`` and ``adjoint`` are now packages of the same name;
the first three export the old public names themselves. ``topopt_gran.export`` is now
``topopt_gran.io.vtk`` and ``topopt_gran.io.render``."""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {
    "scene": "model.scene", "element": "model.element", "lattice": "model.lattice",
    "materials": "model.materials", "parameters": "model.parameters", "problem": "model.problem",
    "validation": "model.validation",
    "assembly": "solve.assembly", "compiled": "solve.compiled", "simulate": "solve.simulate",
    "observers": "solve.observers", "stability": "solve.stability", "limits": "model.limits",
    "integrators": "solve.integrators",
    "history": "adjoint.history", "adjoint_compiled": "solve.integrators.explicit_adjoint",
    "run": "studies.forward", "analysis.independence": "studies.independence",
    "lock": "io.lock", "plots": "io.plots", "lammps": "io.lammps",
    "cli_commands": "cli.commands", "cli_optimize": "cli.optimize",
    "cli_physics": "cli.physics", "cli_sweep": "cli.sweep",
}


def new_name(fullname: str) -> str | None:
    """The current path of an old ``topopt_gran.*`` module path, or None if it did not move."""
    if not fullname.startswith("topopt_gran."):
        return None
    rest = fullname[len("topopt_gran."):]
    head, _, tail = rest.partition(".")
    for old in (rest, head):  # a moved module, or a module inside a moved package
        if old in MOVED:
            new = MOVED[old] + (rest[len(old):] if old == head and tail else "")
            return "topopt_gran." + new
    return None


class MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves an old path to the already importable new module."""

    def find_spec(self, fullname, path=None, target=None):
        if new_name(fullname) is None:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = new_name(spec.name)
        warnings.warn(f"{spec.name} has moved to {new}; import it from there", DeprecationWarning,
                      stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module):
        pass  # the new module is already executed


def install() -> None:
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, MovedModuleFinder())
