"""A response's particle targets checked against the scene it is bound to."""
from __future__ import annotations

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.model.validation import index_array
from topopt_gran.responses.quantities import Quantity


def _quantities(resp):
    """The target quantities inside a response, depth first."""
    seen = []
    stack = [resp]
    while stack:
        o = stack.pop()
        if o is None:
            continue
        if isinstance(o, Quantity):
            seen.append(o)
        for attr in ("targets", "quantity", "quantities"):
            sub = getattr(o, attr, None)
            if isinstance(sub, (list, tuple)):
                stack.extend(sub)
            elif sub is not None:
                stack.append(sub)
    return seen


def check_response(resp, scene, label: str = "objective") -> None:
    """Particle targets of ``resp`` exist in ``scene`` (element targets are checked when bound)."""
    for q in _quantities(resp):
        if getattr(q, "group_name", None) is not None:  # element indices of a reaction target
            continue
        idx = np.asarray(q.idx)
        if idx.size == 0:
            raise InputError(f"{label}: an energy target has no particles; give the target group at "
                             "least one particle")
        index_array(f"{label}: target of {type(q).__name__}", idx, scene.n)
