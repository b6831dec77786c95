"""topopt_gran: stress waves in granular crystals, their transient adjoint, and design optimisation."""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("topopt_gran")  # the one source: pyproject.toml
except PackageNotFoundError:  # a source tree that is not installed
    __version__ = "0+unknown"

from topopt_gran import _moved

_moved.install()  # the 0.1 module paths (topopt_gran.problem, ...) still import, with a warning
