"""The online kernels of the reduced operator: a NumPy reference and numba twins.

:class:`Kernels` evaluates the online stage with NumPy and SciPy; :class:`NumbaKernels`
overrides the hot paths with compiled twins of the same arithmetic (a test holds
each pair equal). Both work on one operator's arrays:

- ``coefficients``: the affine coefficients of the parameters
  (:mod:`bayesart.reduced.coefficients`; rows of all six parameters, SI);
- ``states``: the reduced states Z = (a, b_1, ...) of A_base + sum_m c_m A_m;
- ``outputs``: the displacement and velocity of the compressed output maps;
- ``quadratic_batch``: z^T H z - 2 g^T z of the states of many parameters, the
  projected Gaussian misfit. The compiled one sums the terms in the spot field's values
  at the magic points (``fold_interpolation``): the EIM's triangular solve is done once
  on the terms, not once per parameter.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import override

import numba
import numpy as np

from .coefficients import SpotCoefficients, coefficients_numba, coefficients_numpy, field_values

__all__ = ["KERNELS", "Kernels", "NumbaKernels", "OutputMaps", "compress", "fold_interpolation",
           "pack_lower"]

OUTPUT_TOL = 1e-7  # truncation of the compressed output maps (see `compress`)


@dataclass(frozen=True)
class OutputMaps:
    """An output map compressed to the outputs it reaches: ``M ~ (Q U_k)(U_k^T R)``.

    Attributes
    ----------
    left : ndarray
        Q U_k (rows: the outputs).
    right : ndarray
        U_k^T R (columns: the map's inputs).
    R : ndarray
        The triangular factor of M = Q R.
    U : ndarray
        U_k, the kept left singular vectors of R Y over the training inputs.
    """

    left: np.ndarray
    right: np.ndarray
    R: np.ndarray
    U: np.ndarray


class Kernels:
    """NumPy reference of the online stage over one reduced operator's arrays.

    Parameters
    ----------
    coef : SpotCoefficients
        The map from the parameters to the affine coefficients.
    A_base, A_terms : ndarray
        The reduced system's base matrix (r, r) and affine terms (Q, r, r).
    f, P : ndarray
        The reduced unit load (r,) and the correction operators (n_states - 1, r, r).
    disp_coef, vel_coef : ndarray
        Time coefficients of the states in the displacement (n_states, p) and in each
        velocity map (n_maps, n_states, p).
    v0w : ndarray
        The base flow at the velocity points times the load's time factor (3 n_v, p).
    """

    def __init__(self, coef: SpotCoefficients, A_base: np.ndarray, A_terms: np.ndarray,
                 f: np.ndarray, P: np.ndarray, disp_coef: np.ndarray, vel_coef: np.ndarray,
                 v0w: np.ndarray):
        self.coef = coef
        self.B = np.ascontiguousarray(coef.B, dtype=float)
        self.x = np.ascontiguousarray(coef.x, dtype=float)
        self.wall_term = bool(coef.wall_term)
        self.A_base, self.A_terms, self.f, self.P = A_base, A_terms, f, P
        self.A_packed = pack_lower(A_terms)  # the numba kernels' form of the terms
        self.disp_coef, self.vel_coef, self.v0w = disp_coef, vel_coef, v0w

    def coefficients_batch(self, P: np.ndarray) -> np.ndarray:
        """Affine coefficients of the rows of ``P`` (n, 6; SI), shape (n, n_terms)."""
        return coefficients_numpy(P, self.B, self.x, self.wall_term)

    def states(self, c: np.ndarray) -> np.ndarray:
        """Reduced states (a, b_1, ...) as columns for coefficients ``c``, shape (r, n_states)."""
        return states_numpy(self.A_base, self.A_terms, self.f, self.P, c)

    def outputs(self, Z: np.ndarray, disp: OutputMaps, vel: OutputMaps
                ) -> tuple[np.ndarray, np.ndarray]:
        """Displacement (3 n_u, p) and velocity (3 n_v, p) of the states ``Z``."""
        return outputs_numpy(Z, disp.left, disp.right, self.disp_coef, vel.left, vel.right,
                             self.vel_coef, self.v0w)

    def predict(self, p: np.ndarray, disp: OutputMaps, vel: OutputMaps
                ) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients, states and outputs of one parameter row ``p`` (6; SI)."""
        return self.outputs(self.states(self.coefficients_batch(p[None])[0]), disp, vel)

    def quadratic_batch(self, P: np.ndarray, H: np.ndarray, g: np.ndarray) -> np.ndarray:
        """z^T H_m z - 2 g_m^T z of the states of each row of ``P`` and each form: (n, m)."""
        C = self.coefficients_batch(P)
        return quadratic_batch_numpy(self.A_base, self.A_terms, self.f, self.P, C, H, g)


class NumbaKernels(Kernels):
    """The compiled twins of :class:`Kernels` (same arithmetic, one call per evaluation).

    The misfit's twin sums the terms folded into the field's values (``G_packed``).
    """

    def __init__(self, coef: SpotCoefficients, *arrays: np.ndarray):
        super().__init__(coef, *arrays)
        self.G_packed = fold_interpolation(coef, self.A_packed)

    @override
    def coefficients_batch(self, P: np.ndarray) -> np.ndarray:
        return coefficients_numba(np.ascontiguousarray(P, dtype=float), self.B, self.x,
                                  self.wall_term)

    @override
    def states(self, c: np.ndarray) -> np.ndarray:
        return states_numba(self.A_base, self.A_packed, self.f, self.P, c)

    @override
    def outputs(self, Z: np.ndarray, disp: OutputMaps, vel: OutputMaps
                ) -> tuple[np.ndarray, np.ndarray]:
        return outputs_numba(np.ascontiguousarray(Z), disp.left, disp.right, self.disp_coef,
                             vel.left, vel.right, self.vel_coef, self.v0w)

    @override
    def predict(self, p: np.ndarray, disp: OutputMaps, vel: OutputMaps
                ) -> tuple[np.ndarray, np.ndarray]:
        return predict_numba(np.ascontiguousarray(p, dtype=float).reshape(1, 6), self.B,
                             self.x, self.wall_term, self.A_base, self.A_packed, self.f, self.P,
                             disp.left, disp.right, self.disp_coef, vel.left, vel.right,
                             self.vel_coef, self.v0w)

    @override
    def quadratic_batch(self, P: np.ndarray, H: np.ndarray, g: np.ndarray) -> np.ndarray:
        return quadratic_batch_numba(np.ascontiguousarray(P, dtype=float), self.x,
                                     self.wall_term, self.A_base, self.G_packed, self.f,
                                     self.P, H, g)


KERNELS = {"numpy": Kernels, "numba": NumbaKernels}


def cho(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    y = solve_triangular(L, b, lower=True, check_finite=False)
    return solve_triangular(L.T, y, lower=False, check_finite=False)


def compress(M: np.ndarray, Ys: list[np.ndarray], p: int) -> OutputMaps:
    """A map ``M`` compressed to the outputs it reaches from the inputs ``Ys``.

    ``M = Q R``, and ``U`` holds the left singular vectors of ``[R Y_1, R Y_2, ...]``;
    the map ``(Q U_k)(U_k^T R)`` keeps the smallest ``k`` whose truncation is at most
    ``OUTPUT_TOL`` of ``||R Y_i||`` for every ``i`` (``Y_i`` of ``p`` columns).
    """
    Q, R = np.linalg.qr(M)
    RY = np.concatenate([R @ Y for Y in Ys], axis=1)
    U, _, _ = np.linalg.svd(RY, full_matrices=False)  # R Y = U U^T R Y over the training set
    C2 = (U.T @ RY) ** 2
    # squared truncation of each training point for k = 0, 1, ...: the trailing
    # coefficients' sum (no cancellation)
    tail = np.vstack([np.cumsum(C2[::-1], axis=0)[::-1], np.zeros(RY.shape[1])])
    tail = tail.reshape(len(tail), -1, p).sum(axis=2)
    ok = np.all(tail <= OUTPUT_TOL**2 * tail[0], axis=1)
    k = int(np.argmax(ok)) if np.any(ok) else U.shape[1]
    Uk = np.ascontiguousarray(U[:, :k])
    return OutputMaps(np.ascontiguousarray(Q @ Uk), np.ascontiguousarray(Uk.T @ R), R, Uk)


def outputs_numpy(Z, Mu, Pu, disp_coef, Mk, Pk, vel_coef, v0w):
    disp = Mu @ (Pu @ (Z @ disp_coef))
    if len(v0w) == 0 or Mk.shape[1] == 0:
        return disp, v0w.copy()
    W = np.concatenate([Z @ c for c in vel_coef], axis=0)
    return disp, v0w + Mk @ (Pk @ W)


@numba.njit(cache=True)
def outputs_numba(Z, Mu, Pu, disp_coef, Mk, Pk, vel_coef, v0w):
    disp = Mu @ (Pu @ (Z @ disp_coef))
    vel = v0w.copy()
    if v0w.shape[0] == 0 or Mk.shape[1] == 0:
        return disp, vel
    r = Z.shape[0]
    n_maps = vel_coef.shape[0]
    W = np.empty((n_maps * r, v0w.shape[1]))
    for m in range(n_maps):
        W[m * r:(m + 1) * r] = Z @ vel_coef[m]
    vel += Mk @ (Pk @ W)
    return disp, vel


def states_numpy(A_base, A_terms, f, P, c):
    A = A_base + np.tensordot(c, A_terms, 1)
    L = np.linalg.cholesky(A)
    a = cho(L, f)
    if len(P) == 0:
        return a[:, None]
    return np.column_stack([a, cho(L, np.column_stack([Pi @ a for Pi in P]))])


def fold_interpolation(coef: SpotCoefficients, A_packed: np.ndarray) -> np.ndarray:
    """The packed terms in the spot field's values at the magic points: (n_terms, r (r + 1) / 2).

    The EIM coefficients are e = B^-1 g(x_P) times (G_s - G_0), so the sum of the terms is
    ``(G_s - G_0) g(x_P)^T (B^-T A_spot)``: one triangular solve here, with every column of
    the terms at once, spares one per parameter online. The wall's G_0 term (first, when
    G_0 is free) is kept as it is. B is unit lower triangular and well conditioned (a
    condition number below 100 on locate.toml's tiles), so the fold costs no digits.
    """
    from scipy.linalg import solve_triangular

    lead = int(coef.wall_term)
    spot = solve_triangular(np.asarray(coef.B, dtype=float), A_packed[lead:], lower=True,
                            trans="T", check_finite=False)
    return np.ascontiguousarray(np.vstack([A_packed[:lead], spot]))


def pack_lower(A_terms: np.ndarray) -> np.ndarray:
    """The lower triangles of symmetric terms, row by row: shape (n_terms, r (r + 1) / 2)."""
    i, j = np.tril_indices(A_terms.shape[1])
    return np.ascontiguousarray(A_terms[:, i, j])


@numba.njit(cache=True)
def unpack_symmetric(A_base, v):
    """A_base + the symmetric matrix whose lower triangle is ``v`` (row by row)."""
    r = A_base.shape[0]
    A = np.empty((r, r))
    k = 0
    for i in range(r):
        for j in range(i + 1):
            x = A_base[i, j] + v[k]
            A[i, j] = x
            A[j, i] = x
            k += 1
    return A


@numba.njit(cache=True)
def states_numba(A_base, A_packed, f, P, c):
    # one matrix-vector product over the packed terms reads half the data of a full sum
    return states_from_matrix(unpack_symmetric(A_base, c @ A_packed), f, P)


@numba.njit(cache=True)
def states_from_matrix(A, f, P):
    r = f.shape[0]
    L = np.ascontiguousarray(np.linalg.cholesky(A))  # LAPACK; raises if not positive definite
    ns = P.shape[0] + 1
    Z = np.empty((r, ns))
    Z[:, 0] = cho_numba(L, f)
    for s in range(1, ns):
        Z[:, s] = cho_numba(L, P[s - 1] @ np.ascontiguousarray(Z[:, 0]))
    return Z


@numba.njit(cache=True)
def cho_numba(L, b):
    n = b.shape[0]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@numba.njit(cache=True)
def predict_numba(p, B, x, wall_term, A_base, A_packed, f, P, Mu, Pu, disp_coef, Mk, Pk,
                  vel_coef, v0w):
    c = coefficients_numba(p, B, x, wall_term)[0]
    Z = states_numba(A_base, A_packed, f, P, c)
    return outputs_numba(Z, Mu, Pu, disp_coef, Mk, Pk, vel_coef, v0w)


def quadratic_batch_numpy(A_base, A_terms, f, P, C, H, g):
    """z^T H_m z - 2 g_m^T z for each row of C (states z) and each form m: shape (n, m)."""
    out = np.empty((len(C), len(H)))
    for n, c in enumerate(C):
        z = states_numpy(A_base, A_terms, f, P, c).T.ravel()
        for m in range(len(H)):
            out[n, m] = z @ H[m] @ z - 2 * g[m] @ z
    return out


@numba.njit(cache=True)
def quadratic_batch_numba(T, x, wall_term, A_base, G_packed, f, P, H, g):
    n_theta = T.shape[0]
    n_forms = H.shape[0]
    out = np.empty((n_theta, n_forms))
    V = field_values(T, x, wall_term) @ G_packed  # all the systems in one matrix product
    for n in range(n_theta):
        Z = states_from_matrix(unpack_symmetric(A_base, np.ascontiguousarray(V[n])), f, P)
        z = Z.T.copy().ravel()
        for m in range(n_forms):
            out[n, m] = z @ (H[m] @ z) - 2.0 * (g[m] @ z)
    return out
