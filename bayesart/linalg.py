"""Sparse direct solves: MKL PARDISO where it is installed, SuperLU otherwise."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["Factorized", "condition_number", "equilibrate", "solve_sparse"]

try:  # pragma: no cover - depends on the platform
    import pypardiso as _pardiso
except ImportError:  # pragma: no cover
    _pardiso = None


def solve_sparse(A: sp.spmatrix, b: np.ndarray) -> np.ndarray:
    """Solve ``A x = b`` for a sparse square ``A`` (one or several right-hand sides).

    Raises
    ------
    FloatingPointError
        When the solution is not finite (a singular system).
    """
    if _pardiso is not None:
        x = _pardiso.spsolve(sp.csr_matrix(A), np.asarray(b, dtype=float))
    else:  # pragma: no cover
        x = spla.splu(sp.csc_matrix(A), permc_spec="COLAMD").solve(np.asarray(b, dtype=float))
    if not np.all(np.isfinite(x)):
        raise FloatingPointError("the linear system is singular (non-finite solution)")
    return x


class Factorized:
    """A sparse matrix factorized once, for many solves (its own PARDISO instance).

    Parameters
    ----------
    A : sparse matrix
        Square and nonsingular.
    symmetric : bool
        ``A`` is symmetric (possibly indefinite, e.g. a saddle point): PARDISO then
        factorizes the upper triangle of the equilibrated ``D A D`` (:func:`equilibrate`)
        as real symmetric indefinite, about half the work of the general LU. Without the
        equilibration its pivoting fails on the solid's SI-scaled saddle point.
    """

    def __init__(self, A: sp.spmatrix, symmetric: bool = False):
        self.shape = A.shape
        self._d = None
        if _pardiso is not None:
            if symmetric:
                self._d = equilibrate(A, iterations=5)  # a rough scale is all pivoting needs
                self._A = _upper_with_diagonal(sp.diags(self._d) @ A @ sp.diags(self._d))
                self._solver = _pardiso.PyPardisoSolver(mtype=-2)
                self._solver.set_iparm(11, 1)  # scaling and weighted matching (indefinite)
                self._solver.set_iparm(13, 1)
            else:
                self._A = sp.csr_matrix(A)
                self._solver = _pardiso.PyPardisoSolver()
            self._solver.set_statistical_info_off()
            self._solver.factorize(self._A)
            self._lu = None
        else:  # pragma: no cover
            self._solver = None
            self._lu = spla.splu(sp.csc_matrix(A), permc_spec="COLAMD")

    def free(self) -> None:
        """Release the factorization (MKL holds it until told to let go)."""
        if self._lu is None and self._solver is not None:
            self._solver.free_memory(everything=True)
            self._solver = None

    def __del__(self):
        try:
            self.free()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``A x = b`` (one or several right-hand sides)."""
        if self._lu is None and self._solver is None:
            raise RuntimeError("the factorization was freed")
        b = np.asarray(b, dtype=float)
        if self._lu is None and self._d is not None:  # x = D (D A D)^-1 D b
            d = self._d if b.ndim == 1 else self._d[:, None]
            x = d * self._solver.solve(self._A, np.ascontiguousarray(d * b))
        elif self._lu is None:
            x = self._solver.solve(self._A, b)
        else:  # pragma: no cover
            x = self._lu.solve(b)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError("the linear system is singular (non-finite solution)")
        return x


def _upper_with_diagonal(A: sp.spmatrix) -> sp.csr_matrix:
    """Upper triangle of ``A`` in CSR with every diagonal entry stored.

    PARDISO's symmetric input: a zero diagonal entry, as in an incompressible pressure
    block, must still be present.
    """
    A = sp.csr_matrix(A)
    A.sum_duplicates()  # sorted indices, no duplicates
    n = A.shape[0]
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    upper = A.indices >= rows
    has_diagonal = np.zeros(n, dtype=bool)
    has_diagonal[rows[A.indices == rows]] = True
    if np.all(has_diagonal):  # the stored pattern holds the diagonal: slice it
        counts = np.bincount(rows[upper], minlength=n)
        indptr = np.concatenate([[0], np.cumsum(counts)])
        return sp.csr_matrix((A.data[upper], A.indices[upper], indptr), shape=A.shape)
    U = sp.triu(A, k=1, format="coo")
    diag = np.asarray(A.diagonal(), dtype=float)
    M = sp.csr_matrix((np.concatenate([diag, U.data]),
                       (np.concatenate([np.arange(n), U.row]),
                        np.concatenate([np.arange(n), U.col]))), shape=A.shape)
    M.sort_indices()
    return M


def equilibrate(A: sp.spmatrix, iterations: int = 20, tol: float = 1e-3) -> np.ndarray:
    """Symmetric scaling ``d`` that makes every row and column of ``D A D`` of max-norm ~1.

    Ruiz's iteration: d <- d / sqrt(max_j |(D A D)_ij|), which keeps a
    symmetric matrix symmetric. It brings blocks of very different size (the
    solid's G h next to its h^2 divergence block, SI lengths) to one scale.

    Returns
    -------
    ndarray
        The diagonal of D (rows that are entirely zero keep 1).
    """
    A = sp.csr_matrix(A, dtype=float)
    A.sum_duplicates()
    mag = np.abs(A.data)
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
    nonempty = np.diff(A.indptr) > 0
    starts = A.indptr[:-1][nonempty]
    d = np.ones(A.shape[0])
    for _ in range(iterations):  # row maxima of |D A D| from the stored entries
        m = np.ones(A.shape[0])
        m[nonempty] = np.maximum.reduceat(mag * d[rows] * d[A.indices], starts)
        m[m == 0] = 1.0
        d /= np.sqrt(m)
        if np.max(np.abs(m - 1.0)) <= tol:
            break
    return d


def condition_number(A: sp.spmatrix, factorized: Factorized | None = None) -> float:
    """Estimate of the 1-norm condition number ||A||_1 ||A^-1||_1 (Hager-Higham).

    ||A^-1||_1 comes from :func:`scipy.sparse.linalg.onenormest` with solves on
    the factorization (a few, not an inverse). ``A`` must be symmetric or a
    transposed factorization is made for the adjoint solves.
    """
    A = sp.csr_matrix(A, dtype=float)
    F = Factorized(A) if factorized is None else factorized
    asym = abs(A - A.T).max() if A.nnz else 0.0
    FT = F if asym <= 1e-12 * abs(A).max() else Factorized(A.T)
    inv = spla.LinearOperator(A.shape, matvec=F.solve, rmatvec=FT.solve,
                              matmat=F.solve, rmatmat=FT.solve, dtype=float)
    norm_inv = spla.onenormest(inv)
    return float(spla.norm(A, 1) * norm_inv)
