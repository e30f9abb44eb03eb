"""Sparse direct solves: MKL PARDISO where it is installed, SuperLU otherwise."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["solve_sparse"]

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
