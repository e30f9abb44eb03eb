"""The solid's system as an affine sum in (G_s, alpha) coefficients.

In the wall G = G_0 + (G_s - G_0) g(x; alpha), g = exp(-alpha |x - x0|^2); the
muscle's G is constant. With the EIM of g (alpha free) or g itself (alpha
fixed), the stiffness is

    K(theta) = K_base + (G_s - G_0) sum_m c_m(alpha) K_m,

K_base the stiffness of G_0 in the wall, K_m that of the m-th EIM basis field.
The other blocks of the saddle-point system do not depend on theta when
nu = 0.5 (incompressible).
"""

from __future__ import annotations

import numpy as np

from ..physics.assembly import refill_numba
from ..physics.solid import SolidModel
from .eim import EmpiricalInterpolation, empirical_interpolation

__all__ = ["AffineSolid", "stiffening_eim"]


def _wall_distance2(solid: SolidModel) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance to the stiffening centre at the wall's quadrature points (m^2)."""
    wall = solid.spaces.region.mesh.subdomains["wall"]
    x = solid.spaces.quadrature_points[:, wall]
    c = np.asarray(solid.scene.shear_modulus.center).reshape(3, 1, 1)
    return wall, np.sum((x - c) ** 2, axis=0)


def stiffening_eim(solid: SolidModel, alpha_range: tuple[float, float], tol: float = 1e-10,
                   n_train: int = 200) -> EmpiricalInterpolation:
    """EIM of exp(-alpha d^2) over the wall's quadrature points, alpha in m^-2.

    The training set is log-spaced over ``alpha_range``.
    """
    lo, hi = alpha_range
    if not 0 < lo < hi or not np.isfinite(hi):
        raise ValueError(f"`alpha_range` must be 0 < low < high < inf, but got {alpha_range}")
    _, d2 = _wall_distance2(solid)
    train = np.geomspace(lo, hi, n_train)
    return empirical_interpolation(np.exp(-np.outer(d2.ravel(), train)), tol=tol)


class AffineSolid:
    """Affine decomposition of the solid system in the free parameters.

    Parameters
    ----------
    solid : SolidModel
        Incompressible (nu = 0.5 in every layer).
    eim : EmpiricalInterpolation, optional
        Of the stiffening profile (alpha free). Without it alpha is fixed at
        the scene's value and the decomposition has a single term, exactly.
    """

    def __init__(self, solid: SolidModel, eim: EmpiricalInterpolation | None = None):
        if not solid.incompressible:
            raise ValueError("the affine decomposition needs `poisson_ratio` = 0.5 in every "
                             "layer (the pressure block is not affine in G otherwise)")
        self.solid, self.eim = solid, eim
        sc = solid.scene
        self.G_0 = sc.values["wall.shear_modulus"]["G_0"]
        wall, d2 = _wall_distance2(solid)
        self._wall, self.d2 = wall, d2  # d2: squared distances to the spot's centre, m^2
        shape = solid.spaces.p.dx.shape
        base = solid.shear_modulus({"G_s": self.G_0})  # G_0 in the wall, the muscle's own G
        self.base_data = solid.stiffness_data(base)
        fields = ([np.exp(-sc.shear_modulus.alpha * d2).ravel()] if eim is None
                  else list(eim.basis.T))
        self.terms = []
        for f in fields:
            G = np.zeros(shape)
            G[wall] = f.reshape(d2.shape)
            data = np.zeros_like(self.base_data)
            refill_numba(solid.elasticity, G, data)
            self.terms.append(data)
        self.terms = np.array(self.terms)  # (n_terms, nnz)

    @property
    def n_terms(self) -> int:
        """Number of theta-dependent terms."""
        return len(self.terms)

    def coefficients(self, G_s: float, alpha: float) -> np.ndarray:
        """Coefficients (G_s - G_0) c_m(alpha) of the terms; alpha in m^-2."""
        if self.eim is None:
            return np.array([G_s - self.G_0])
        g_at_points = np.exp(-alpha * self.d2.ravel()[self.eim.points])
        return (G_s - self.G_0) * self.eim.coefficients(g_at_points)

    def system_data(self, G_s: float, alpha: float) -> np.ndarray:
        """CSR data of the saddle-point matrix at (G_s, alpha)."""
        return self.base_data + self.coefficients(G_s, alpha) @ self.terms
