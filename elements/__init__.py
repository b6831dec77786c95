"""Element types (plugins). Importing this package registers them.

To add an element type: write one file here that defines an
``topopt_gran.element.ElementType`` subclass and calls ``register``; then add
its import below.
"""
from . import hertz_sphere  # noqa: F401
from . import hertz_wall  # noqa: F401
