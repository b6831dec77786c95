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

    def refactor(self, data: np.ndarray) -> None:
        from sksparse.cholmod import CholmodNotPositiveDefiniteError

        A = self.system.pattern.matrix(data)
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


def pcg(apply, b: np.ndarray, Minv: np.ndarray, rtol: float = 1e-14, max_iter: int = 40):
    """Preconditioned conjugate gradients for an SPD operator; ``None`` if not
    converged to ``|r| <= rtol |b|`` within ``max_iter`` iterations."""
    bnorm = np.linalg.norm(b)
    if bnorm == 0.0:
        return np.zeros_like(b)
    x = Minv * b
    r = b - apply(x)
    z = Minv * r
    p = z.copy()
    rz = r @ z
    for _ in range(max_iter):
        if np.linalg.norm(r) <= rtol * bnorm:
            return x
        Ap = apply(p)
        alpha = rz / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        z = Minv * r
        rz_new = r @ z
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x if np.linalg.norm(r) <= 10 * rtol * bnorm else None
