"""Environment variables set while worker processes start (they inherit them)."""
from __future__ import annotations

import contextlib
import os

#: environment of worker processes started here: one thread per worker
#: (the transient kernels are serial; two workers per two cores, not four threads).
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}


@contextlib.contextmanager
def environ_defaults(values: dict):
    """Set environment variables (unless already set) for the block; restored afterwards."""
    old = {k: os.environ.get(k) for k in values}
    for k, v in values.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
