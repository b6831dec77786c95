"""Linear solvers for ``K2 = M + c K`` on the assembly's fixed pattern."""
from __future__ import annotations

import warnings

import numpy as np


class CholeskySolver:
    """Sparse Cholesky (CHOLMOD): symbolic analysis once, numeric refactorisation on demand.

    Falls back to an LU factorisation (SuperLU) if ``K2`` is not positive
    definite, which the exact-geometry tangent can make it.
    """

    def __init__(self, system):
        from sksparse.cholmod import analyze  # imported only by implicit runs

        self.system = system
        pat = system.pattern
        data = np.zeros(pat.nnz + 1)
        data[pat.diag] = system.M  # any SPD matrix on the pattern will do for analysis
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.factor = analyze(pat.matrix(data), ordering_method="best")
        self._lu = None
        self.n_factorisations = 0

    def refactor(self, data: np.ndarray) -> None:
        from sksparse.cholmod import CholmodNotPositiveDefiniteError

        A = self.system.pattern.matrix(data)
        self.n_factorisations += 1
        try:
            self.factor.cholesky_inplace(A)
            self._lu = None
        except CholmodNotPositiveDefiniteError:
            from scipy.sparse.linalg import splu

            self._lu = splu(A.tocsc())

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self._lu is not None:
            return self._lu.solve(b)
        return self.factor(b)
