"""Sparse direct solves: MKL PARDISO where it is installed, SuperLU otherwise."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["Factorized", "solve_sparse"]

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
    """

    def __init__(self, A: sp.spmatrix):
        self.shape = A.shape
        if _pardiso is not None:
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
        if self._lu is None:
            x = self._solver.solve(self._A, b)
        else:  # pragma: no cover
            x = self._lu.solve(b)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError("the linear system is singular (non-finite solution)")
        return x
