"""Element types (plugins). Importing this package registers them.

To add an element type: write one file here that defines an
``topopt_gran.model.element.ElementType`` subclass and calls ``register``; then add
its import below. (A type of your own needs no edit here: see
``topopt_gran.model.element.load_element_file`` and the entry-point group
``topopt_gran.elements``, docs/elements.md.)
"""
from . import damper  # noqa: F401
from . import dashpot  # noqa: F401
from . import dead_load  # noqa: F401
from . import hertz_sphere  # noqa: F401
from . import hertz_wall  # noqa: F401
