"""Linear solvers for ``K2 = M + c K`` on the assembly's fixed pattern."""
from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp


class SparseCholesky:
    """Sparse Cholesky (CHOLMOD) of matrices that share one sparsity pattern: the symbolic
    analysis once, from a first matrix of that pattern; a numeric refactorisation per matrix.

    Falls back to an LU factorisation (SuperLU) if a matrix is not positive definite, which the
    exact-geometry tangent can make it; ``positive_definite`` says which one the last was.
    """

    def __init__(self, pattern_matrix):
        from sksparse.cholmod import analyze  # imported only by the solvers that factorise

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.factor = analyze(pattern_matrix, ordering_method="best")
        self._lu = None

    @property
    def positive_definite(self) -> bool:
        return self._lu is None

    def refactor_matrix(self, A) -> None:
        from sksparse.cholmod import CholmodNotPositiveDefiniteError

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


class CholeskySolver(SparseCholesky):
    """:class:`SparseCholesky` of ``K2 = M + c K`` on a system's fixed pattern (its CSC data).

    The pattern drops the rows and columns of constrained dofs, their diagonal included, so with
    constrained dofs (e.g. ``Scene.restrict_dofs``) the free dofs' block is factorised, and a
    constrained dof's entry of the solution is ``rhs / M``: ``K2`` is ``M`` there.
    """

    def __init__(self, system):
        self.system = system
        pat = system.pattern
        self.free = None if system.all_free else np.flatnonzero(system.free)
        if self.free is not None:
            marker = pat.matrix(np.arange(1.0, pat.nnz + 2.0))  # each block entry's place in the data
            block = marker.tocsr()[self.free][:, self.free].tocsc()
            block.sort_indices()
            self._where, self._shape = block.data.astype(np.int64) - 1, (block.indices, block.indptr)
        data = np.zeros(pat.nnz + 1)
        data[pat.diag] = system.M  # any SPD matrix on the pattern will do for analysis
        super().__init__(self._matrix(data))

    def _matrix(self, data: np.ndarray):
        if self.free is None:
            return self.system.pattern.matrix(data)
        m = len(self.free)
        return sp.csc_matrix((data[self._where], *self._shape), shape=(m, m))

    def refactor(self, data: np.ndarray) -> None:
        self.refactor_matrix(self._matrix(data))

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._on_free(super().solve, b)

    def transposed_lu_solve(self, data: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``K2^{-T} b`` by LU (SuperLU) of the matrix with CSC ``data``, for a tangent that is not
        symmetric (no Cholesky); on the free block like ``solve``."""
        from scipy.sparse.linalg import splu

        return self._on_free(splu(self._matrix(data).T.tocsc()).solve, b)

    def _on_free(self, solve, b: np.ndarray) -> np.ndarray:
        """``solve`` on the factorised dofs; ``b / M`` on the constrained ones."""
        if self.free is None:
            return solve(b)
        x = b / self.system.M
        x[self.free] = solve(b[self.free])
        return x


#: ``pcg``'s defaults, which the compiled Newmark sweep uses too (``newmark_compiled.k2_solve``)
PCG_RTOL, PCG_MAX_ITER = 1e-14, 40


def pcg(apply, b: np.ndarray, Minv: np.ndarray, rtol: float = PCG_RTOL, max_iter: int = PCG_MAX_ITER):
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
