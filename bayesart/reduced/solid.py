"""A reduced solid: Galerkin projection of the displacement on a POD basis.

Snapshots of the full-order displacement satisfy the discrete
incompressibility (B u = 0) and the rigid-motion constraints, so on their span
the saddle-point problem becomes V^T K(theta) V u_r = V^T f: symmetric
positive definite and free of pressure unknowns.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .affine import AffineSolid

__all__ = ["ReducedSolid", "pod_basis"]


def pod_basis(snapshots: np.ndarray, tol: float = 1e-10, max_size: int | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal POD basis of the snapshot columns and the singular values.

    Keeps the modes whose singular values exceed ``tol`` times the largest.
    """
    U, s, _ = np.linalg.svd(snapshots, full_matrices=False)
    keep = int(np.count_nonzero(s > tol * s[0]))
    if max_size is not None:
        keep = min(keep, max_size)
    return U[:, :keep], s


class ReducedSolid:
    """The solid of a :class:`~bayesart.operators.FullOrderOperator` on a reduced basis.

    Parameters
    ----------
    operator : FullOrderOperator
    affine : AffineSolid
    basis : ndarray, shape (n_free, r)
        Orthonormal basis of displacements on the solid's free dofs.
    """

    def __init__(self, operator, affine: AffineSolid, basis: np.ndarray):
        solid = operator.solid
        nf = solid._n[0]
        self.operator, self.affine, self.V = operator, affine, basis
        pattern = solid._pattern

        def block(data: np.ndarray) -> sp.csr_matrix:
            A = sp.csr_matrix((data, pattern.indices, pattern.indptr), shape=pattern.shape)
            return A[:nf, :nf]

        V = basis
        self.base = V.T @ (block(affine.base_data) @ V)
        self.terms = np.array([V.T @ (block(t) @ V) for t in affine.terms])
        self.loads = V.T @ np.hstack([operator._loads, operator._load_rates])
        self.load_stiffness = [V.T @ (D @ V) for D in operator._load_stiffness]

    @property
    def size(self) -> int:
        """Basis size r."""
        return self.V.shape[1]

    def matrix(self, G_s: float, alpha: float) -> np.ndarray:
        """The r x r reduced stiffness at (G_s, alpha in m^-2)."""
        return self.base + np.tensordot(self.affine.coefficients(G_s, alpha), self.terms, 1)

    def solve(self, G_s: float, alpha: float) -> np.ndarray:
        """Reduced coordinates of the displacements and their rates, shape (r, 2p).

        Includes the first-order load stiffness of the blood's pressure, as the
        full-order :meth:`~bayesart.operators.FullOrderOperator.solve_displacement`.
        """
        K = self.matrix(G_s, alpha)
        c = np.linalg.cholesky(K)
        x = _cho_solve(c, self.loads)
        p = len(self.load_stiffness)
        ratio = np.divide(self.operator._dw, self.operator._w)
        corr = np.zeros_like(x)
        for j, D in enumerate(self.load_stiffness):
            Du = D @ x[:, j]
            corr[:, j] = -Du
            corr[:, p + j] = -(ratio[j] * Du + D @ x[:, p + j])
        return x + _cho_solve(c, corr)


def _cho_solve(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    y = solve_triangular(c, b, lower=True, check_finite=False)
    return solve_triangular(c.T, y, lower=False, check_finite=False)
