r"""The affine coefficients of the reduced system as functions of the stiffness parameters.

The wall's modulus is G_0 + (G_s - G_0) g(x), g = exp(-alpha |x - x0|^2) with the
centre x0 = (r0 cos phi0, r0 sin phi0, z0); the muscle's is constant. The solid's
system is then

    K(theta) = K_fixed [+ G_0 K_wall] + (G_s - G_0) sum_m e_m(theta) K_m,

K_fixed the terms no free parameter touches (the muscle, and G_0 K_wall unless G_0
is free), K_wall the wall's stiffness at unit modulus, and K_m the stiffness of the
m-th basis field of an empirical interpolation of g over the free spot parameters
(alpha, z0, phi0, r0): e = B^-1 g(x_P) from g at the magic points x_P, B lower
triangular. A spot that no plan moves or reshapes has one term, g itself, exactly:
B = [1] and x_P = x0, so that g(x_P) = 1.

The coefficients of many parameters are one kernel call (NumPy, and a numba twin
that a test holds equal); their derivatives give the reduced Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.linalg import solve_triangular

from ..scene.parameters import PARAMETERS

__all__ = ["SPOT_PARAMETERS", "SpotCoefficients", "coefficients_numba", "coefficients_numpy",
           "field_values"]

SPOT_PARAMETERS = ("alpha", "z0", "phi0", "r0")
"""The parameters that move or reshape the spot's field (an EIM is built over the free ones)."""

@dataclass(frozen=True)
class SpotCoefficients:
    """The map from parameters to the affine coefficients of the reduced system.

    Attributes
    ----------
    B : ndarray, shape (M, M)
        The EIM's lower-triangular matrix (``[[1]]`` for a fixed field).
    x : ndarray, shape (M, 3)
        The magic points, m (the fixed centre for a fixed field).
    wall_term : bool
        Whether G_0 is free: the first coefficient is then G_0, of the wall at unit modulus.
    """

    B: np.ndarray
    x: np.ndarray
    wall_term: bool

    @property
    def n_terms(self) -> int:
        """Number of affine terms with a parameter-dependent coefficient."""
        return len(self.B) + int(self.wall_term)

    def batch(self, P: np.ndarray, backend: str = "numpy") -> np.ndarray:
        """Coefficients of each row of ``P`` (n, 6): all parameters, SI, in PARAMETERS order."""
        P = np.ascontiguousarray(P, dtype=float)
        if backend == "numba":
            return coefficients_numba(P, self.B, self.x, self.wall_term)
        return coefficients_numpy(P, self.B, self.x, self.wall_term)

    def derivatives(self, p: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
        """d(coefficients)/d(each of ``names``) at one row ``p`` (SI), shape (len(names), Q)."""
        G_s, alpha, z0, phi0, r0, G_0 = (float(v) for v in p)
        x0 = _centre(r0, phi0, z0)
        dx = self.x - x0  # (M, 3)
        g = np.exp(-alpha * np.sum(dx**2, axis=1))

        def tri(v):
            return solve_triangular(self.B, v, lower=True, check_finite=False)

        e = tri(g)
        s = G_s - G_0
        # d g / d x0 = 2 alpha (x - x0) g; the centre's derivatives in z0, phi0, r0
        dx0 = {"z0": np.array([0.0, 0.0, 1.0]),
               "phi0": r0 * np.array([-np.sin(phi0), np.cos(phi0), 0.0]),
               "r0": np.array([np.cos(phi0), np.sin(phi0), 0.0])}
        rows = []
        for name in names:
            if name == "G_s":
                spot = e
            elif name == "G_0":
                spot = -e
            elif name == "alpha":
                spot = s * tri(-np.sum(dx**2, axis=1) * g)
            elif name in dx0:
                spot = s * tri(2 * alpha * (dx @ dx0[name]) * g)
            else:
                raise ValueError(f"no derivative in {name!r}; parameters: {PARAMETERS}")
            lead = [float(name == "G_0")] if self.wall_term else []
            rows.append(np.concatenate([lead, spot]))
        return np.array(rows).reshape(len(names), self.n_terms)


def _centre(r0: float, phi0: float, z0: float) -> np.ndarray:
    return np.array([r0 * np.cos(phi0), r0 * np.sin(phi0), z0])


def coefficients_numpy(P, B, x, wall_term):
    """Coefficients [G_0,] (G_s - G_0) B^-1 exp(-alpha |x_P - x0|^2) of each row of ``P``."""
    G_s, alpha, z0, phi0, r0, G_0 = P.T
    x0 = np.stack([r0 * np.cos(phi0), r0 * np.sin(phi0), z0], axis=1)  # (n, 3)
    d2 = np.sum((x[None, :, :] - x0[:, None, :]) ** 2, axis=2)  # (n, M)
    g = np.exp(-alpha[:, None] * d2)
    e = solve_triangular(B, g.T, lower=True, check_finite=False).T
    spot = (G_s - G_0)[:, None] * e
    return np.column_stack([G_0, spot]) if wall_term else spot


@numba.njit(cache=True)
def field_values(P, x, wall_term):
    """[G_0,] (G_s - G_0) exp(-alpha |x_P - x0|^2) of each row of ``P``: the field at the points.

    The coefficients before the EIM's triangular solve (the folded form of the terms
    takes them as they are; see :func:`~bayesart.reduced.kernels.fold_interpolation`).
    """
    n, M = P.shape[0], x.shape[0]
    lead = 1 if wall_term else 0
    C = np.empty((n, M + lead))
    for k in range(n):
        G_s, alpha, z0, phi0, r0, G_0 = P[k, 0], P[k, 1], P[k, 2], P[k, 3], P[k, 4], P[k, 5]
        cx, cy = r0 * np.cos(phi0), r0 * np.sin(phi0)
        if wall_term:
            C[k, 0] = G_0
        for i in range(M):
            d2 = (x[i, 0] - cx) ** 2 + (x[i, 1] - cy) ** 2 + (x[i, 2] - z0) ** 2
            C[k, lead + i] = (G_s - G_0) * np.exp(-alpha * d2)
    return C


@numba.njit(cache=True)
def coefficients_numba(P, B, x, wall_term):
    """The compiled twin of :func:`coefficients_numpy`: the field's values, then B^-1 of them."""
    C = field_values(P, x, wall_term)
    lead = 1 if wall_term else 0
    for k in range(C.shape[0]):
        for i in range(B.shape[0]):
            s = C[k, lead + i]
            for j in range(i):
                s -= B[i, j] * C[k, lead + j]
            C[k, lead + i] = s / B[i, i]
    return C
