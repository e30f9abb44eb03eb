"""Empirical interpolation (EIM) of a one-parameter family of fields.

The wall's stiffening profile exp(-alpha |x - x0|^2) at the quadrature points
is not affine in alpha. EIM picks M "magic" quadrature points and M basis
fields Q so that any member of the family is recovered, to a measured error,
from its values at the magic points alone:

    g(alpha) ~ Q (Q[P])^-1 g(alpha)[P].

With that, the stiffness is affine in M coefficients, and the reduced-order
operator can precompute everything else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.linalg import solve_triangular

__all__ = ["EmpiricalInterpolation", "empirical_interpolation"]

_BLOCK = 256  # columns of the residual updated at once (bounds the temporary's size)


@dataclass(frozen=True)
class EmpiricalInterpolation:
    """An EIM approximation space.

    Attributes
    ----------
    basis : ndarray, shape (n, M)
        Basis fields Q (each equal to 1 at its own magic point).
    points : ndarray, shape (M,)
        Indices of the magic points into the field vector.
    training_errors : ndarray, shape (M,)
        Largest max-norm error over the training set before each term was added.
    final_error : float
        Largest max-norm error over the training set with all M terms.
    """

    basis: np.ndarray
    points: np.ndarray
    training_errors: np.ndarray
    final_error: float

    @property
    def n_terms(self) -> int:
        """Number of terms M."""
        return len(self.points)

    def coefficients(self, values_at_points: np.ndarray) -> np.ndarray:
        """EIM coefficients from field values at the magic points (shape (M,) or (M, k))."""
        B = self.basis[self.points]  # lower triangular by construction
        return solve_triangular(B, values_at_points, lower=True, check_finite=False)

    def approximate(self, values_at_points: np.ndarray) -> np.ndarray:
        """The interpolant of a field given by its values at the magic points."""
        return self.basis @ self.coefficients(values_at_points)


def update_numpy(residual: np.ndarray, q: np.ndarray, row: np.ndarray, err: np.ndarray) -> None:
    """Subtract q row^T from ``residual`` in place; ``err`` gets each column's largest value."""
    for j in range(0, residual.shape[1], _BLOCK):  # a block of columns at a time
        block = residual[:, j:j + _BLOCK]
        block -= np.outer(q, row[j:j + _BLOCK])
        err[j:j + _BLOCK] = np.max(np.abs(block), axis=0)


@numba.njit(cache=True, parallel=True)
def _update_numba(residual, q, row, err, chunks):
    n, m = residual.shape
    for j in range(m):
        err[j] = 0.0
    part = np.zeros((chunks, m))
    step = (n + chunks - 1) // chunks
    for c in numba.prange(chunks):
        for i in range(c * step, min(n, (c + 1) * step)):
            qi = q[i]
            for j in range(m):
                v = residual[i, j] - qi * row[j]
                residual[i, j] = v
                a = abs(v)
                if a > part[c, j]:
                    part[c, j] = a
    for c in range(chunks):
        for j in range(m):
            if part[c, j] > err[j]:
                err[j] = part[c, j]


def update_numba(residual: np.ndarray, q: np.ndarray, row: np.ndarray, err: np.ndarray) -> None:
    """The compiled twin of :func:`update_numpy`: one threaded pass over the residual's rows."""
    _update_numba(residual, q, row, err, numba.get_num_threads())


def empirical_interpolation(snapshots: np.ndarray, tol: float = 1e-10,
                            max_terms: int = 100, backend: str = "numba"
                            ) -> EmpiricalInterpolation:
    """Greedy EIM on a snapshot matrix.

    Parameters
    ----------
    snapshots : ndarray, shape (n, n_train)
        Members of the family (columns), e.g. the field at the quadrature
        points for a training set of parameters.
    tol : float
        Stop when the largest max-norm error over the snapshots, relative to
        their largest max norm, is below ``tol``.
    max_terms : int
    backend : {"numba", "numpy"}
        The residual's update: a fused, threaded pass, or its NumPy twin.

    Returns
    -------
    EmpiricalInterpolation
    """
    update = {"numba": update_numba, "numpy": update_numpy}[backend]
    S = np.ascontiguousarray(snapshots, dtype=float)
    if S.ndim != 2 or S.size == 0:
        raise ValueError(f"`snapshots` must be a non-empty 2-D array, but got shape {S.shape}")
    if not np.all(np.isfinite(S)):
        raise ValueError("`snapshots` must be finite")
    if not 0 < tol < 1:
        raise ValueError(f"`tol` must be in (0, 1), but got {tol}")
    scale = np.max(np.abs(S))
    if scale == 0:
        raise ValueError("`snapshots` are all zero: nothing to interpolate")
    # The interpolant on nested points grows by one term: with q = r*/r*[p] the new
    # residual of every snapshot is r - q r[p], so a step costs one rank-one update of
    # the residuals (n x n_train), not a new triangular solve over all terms.
    n_max = min(max_terms, S.shape[0])
    Q = np.zeros((S.shape[0], n_max))
    points: list[int] = []
    errors: list[float] = []
    residual = S.copy()
    err = np.max(np.abs(residual), axis=0)
    while True:
        worst = int(np.argmax(err))
        errors.append(float(err[worst] / scale))
        if errors[-1] <= tol or len(points) >= n_max:
            break
        r = residual[:, worst]
        point = int(np.argmax(np.abs(r)))
        q = r / r[point]
        Q[:, len(points)] = q
        points.append(point)
        update(residual, q, residual[point].copy(), err)
    return EmpiricalInterpolation(basis=Q[:, :len(points)].copy(),
                                  points=np.array(points, dtype=np.int64),
                                  training_errors=np.array(errors[:-1]),
                                  final_error=errors[-1])
