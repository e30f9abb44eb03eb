"""Solves of the solid system A(theta) for one prediction: direct or preconditioned Krylov.

The full-order operator (:class:`~bayesart.operators.FullOrderOperator`) refills A(theta)
for each theta. Direct: one PARDISO factorization kept by the operator, its pattern
analysed once and refilled (:meth:`~bayesart.linalg.Factorized.refactorize`). Krylov:
GMRES preconditioned by the factorization of the homogeneous wall's system
(:func:`~bayesart.linalg.preconditioned_solve`), to the relative residual
:data:`KRYLOV_RTOL` of the scaled system.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..linalg import Factorized, preconditioned_solve

__all__ = ["KRYLOV_RTOL", "SOLVERS", "SolidSolver"]

SOLVERS = ("direct", "krylov")
KRYLOV_RTOL = 1e-11  # relative residual of the scaled solid system (the discretization's
# error is ~1e-3 here: the solve's error stays below the round-off of the outputs we compare)


class SolidSolver:
    """The solid system A(theta) of one prediction: solves on its free-dof block.

    Direct with a ``factorization`` of A, else GMRES preconditioned by the
    ``preconditioner`` (:func:`~bayesart.linalg.preconditioned_solve`). Calls take and
    return free-displacement-dof arrays (the pressure and constraint rows of the
    saddle point have zero load).
    """

    def __init__(self, A: sp.spmatrix, n_free: int, factorization: Factorized | None = None,
                 preconditioner: Factorized | None = None, factorization_s: float = 0.0):
        if (factorization is None) == (preconditioner is None):
            raise ValueError("give one of `factorization` and `preconditioner`")
        self.A, self.n_free = A, n_free
        self.factorization, self.preconditioner = factorization, preconditioner
        self.iterations: list[int] = []
        self.seconds = 0.0
        self.factorization_s = factorization_s

    def __call__(self, R: np.ndarray) -> np.ndarray:
        """A^-1 [R; 0] on the free displacement dofs, (n_free, k) for R (n_free, k)."""
        start = time.perf_counter()
        if self.factorization is not None:
            rhs = np.zeros((self.A.shape[0], R.shape[1]))
            rhs[:self.n_free] = R
            x = self.factorization.solve(rhs)[:self.n_free]
        else:
            # Krylov: solve for an orthonormal basis of the right-hand sides' span (loads
            # that follow one waveform are rank one), then combine
            Q, T, rank = _column_space(R)
            rhs = np.zeros((self.A.shape[0], rank))
            rhs[:self.n_free] = Q
            result = preconditioned_solve(self.A, self.preconditioner, rhs, rtol=KRYLOV_RTOL)
            self.iterations.extend(result.iterations)
            x = result.x[:self.n_free] @ T
        self.seconds += time.perf_counter() - start
        return x

    def report(self) -> dict:
        """What the solves cost: the factorization's and the solves' seconds, iterations."""
        return {"solver": "direct" if self.factorization is not None else "krylov",
                "factorization_s": self.factorization_s, "solve_s": self.seconds,
                "iterations": list(self.iterations)}


def _column_space(R: np.ndarray, rtol: float = 1e-13) -> tuple[np.ndarray, np.ndarray, int]:
    """R = Q T with Q orthonormal of the numerical rank of R (columns below rtol dropped)."""
    U, sv, Vt = np.linalg.svd(R, full_matrices=False)
    rank = int(np.sum(sv > rtol * sv[0])) if sv.size and sv[0] > 0 else 0
    if rank == 0:
        return np.zeros((R.shape[0], 1)), np.zeros((1, R.shape[1])), 1
    return U[:, :rank], sv[:rank, None] * Vt[:rank], rank
