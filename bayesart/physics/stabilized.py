r"""SUPG/LSIC stabilization of the steady Navier-Stokes equations (Taylor-Hood P2-P1).

Unstabilized Galerkin loses accuracy, and Newton its convergence, when the cell Reynolds
number is in the hundreds: on the default lumen mesh (0.5 mm elements) Poiseuille flow at
Re 1000 has cell Reynolds number about 300, and continuation stalls near Re 955. The
residual-based terms added per element K,

    + int_K tau_M rho (u_k . grad v) . R_M(u, p)        (SUPG, momentum rows)
    + int_K tau_C (div u)(div v)                         (LSIC, momentum rows)

    R_M(u, p) = rho (u . grad) u - mu lap u + grad p,

vanish on the exact solution, so Poiseuille flow stays a solution wherever the P2 space
holds it. There is no PSPG term (- int_K tau_M grad q . R_M in the continuity rows):
P2-P1 satisfies the inf-sup condition without it, and it only adds consistency error
(in the stenosis at 315 Pa the flow rate with it was 9.5 % below Galerkin's, 2.9 %
without). The terms need the true Laplacian of the discrete velocity: on the curved
(isoparametric) tetrahedra of the lumen surface the Hessian of a basis function includes
the map's own curvature,

    d2 phi / dx_a dx_b = sum_ij J^-1_ia J^-1_jb (d2 phi / dxi_i dxi_j
                                                - sum_k d phi / dx_k  d2 x_k / dxi_i dxi_j),

which :class:`ElementTetP2Hessian` supplies (without the second term the Stokes flow of the
straight lumen moves 0.2 % of v_max off Poiseuille at the wall's elements).

The parameters are Shakib, Hughes and Johan's (Comput. Methods Appl. Mech. Eng. 89, 1991)
for steady flow, with the inverse-estimate constant C_I = 9 (so sqrt(C_I) 4 mu / h^2 =
12 mu / h^2; Tezduyar's form has 4 nu / h^2 there), h_K / 2 for quadratic elements and
h_K skfem's element size:

    tau_M = [(2 rho |u_k| / h)^2 + (12 mu / h^2)^2]^(-1/2),     tau_C = h^2 / (12 tau_M).

Newton linearizes R_M fully but freezes tau_M, tau_C and the advecting velocity of the
test function at the last iterate; the terms left out are proportional to the residual,
so the iteration converges to the stabilized solution (linearly).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from skfem import Basis, BilinearForm, ElementVector, LinearForm, asm
from skfem.element import ElementTetP2
from skfem.element.discrete_field import DiscreteField
from skfem.helpers import div, dot
from skfem.mapping import MappingIsoparametric

__all__ = ["ElementTetP2Hessian", "StabilizedFlow", "map_curvature"]


def _reference_hessians(elem, n: int) -> np.ndarray:
    """d2 psi_n / dxi_i dxi_j of a degree <= 2 element's local basis, (n, 3, 3)."""
    x0 = np.full((3, 1), 0.25)
    out = np.empty((n, 3, 3))
    for m in range(n):
        d0 = elem.lbasis(x0, m)[1][:, 0]
        out[m] = np.stack([elem.lbasis(x0 + np.eye(3)[:, k:k + 1], m)[1][:, 0] - d0
                           for k in range(3)], axis=1)  # the gradient is linear: exact
    return out


class ElementTetP2Hessian(ElementTetP2):
    """The quadratic tetrahedron with the physical Hessian of its basis (``hess``).

    Exact on affine tetrahedra (``curvature`` None) and on isoparametric ones, given the
    map's second derivatives d2 x_k / dxi_i dxi_j per element, shape (3, 3, 3, n_elements)
    (:func:`map_curvature`).
    """

    _H = _reference_hessians(ElementTetP2(), 10)  # the ten basis functions', constant

    def __init__(self, curvature: np.ndarray | None = None):
        self.curvature = curvature

    def gbasis(self, mapping, X, i, tind=None):
        """Value, gradient and Hessian of basis function ``i`` at the global points."""
        if X.ndim != 2:
            return super().gbasis(mapping, X, i, tind)
        phi, dphi = self.lbasis(X, i)
        invDF = mapping.invDF(X, tind)  # [i, a] = d xi_i / d x_a, (3, 3, E, Q)
        grad = np.einsum("iakl,il->akl", invDF, dphi)
        h_ref = np.broadcast_to(self._H[i][:, :, None, None], (3, 3) + invDF.shape[2:])
        if self.curvature is not None:
            c = self.curvature if tind is None else self.curvature[..., tind]
            h_ref = h_ref - np.einsum("kel,kije->ijel", grad, c)
        hess = np.einsum("iakl,ijkl,jbkl->abkl", invDF, h_ref, invDF)
        return (DiscreteField(value=np.broadcast_to(phi, invDF.shape[2:]), grad=grad,
                              hess=hess),)


def map_curvature(mapping) -> np.ndarray | None:
    """d2 x_k / dxi_i dxi_j per element of an isoparametric map, (3, 3, 3, E); None if affine."""
    if not isinstance(mapping, MappingIsoparametric):
        return None
    mesh = mapping.mesh
    t = mesh.dofs.element_dofs
    return np.einsum("kne,nij->kije", mesh.doflocs[:, t], _reference_hessians(mapping.elem,
                                                                               t.shape[0]))


def _advect(field_grad, velocity):
    """(velocity . grad) field for vector fields: [i] = sum_j d field_i / d x_j velocity_j."""
    return np.einsum("ij...,j...->i...", field_grad, velocity)


def _laplacian(f):
    return np.einsum("ijj...->i...", f.hess)


def _d_residual(du, w):
    """The strong momentum residual's derivative along du (the pressure's part aside)."""
    uk = w["uk"]
    return w["rho"] * (_advect(uk.grad, du) + _advect(du.grad, uk)) - w["mu"] * _laplacian(du)


@BilinearForm
def _jacobian_uu(du, v, w):
    uk, d_residual = w["uk"], _d_residual(du, w)
    return (w["tm"] * dot(w["rho"] * _advect(v.grad, uk), d_residual)
            + w["tc"] * div(du) * div(v))


@BilinearForm
def _jacobian_up(dp, v, w):
    return w["tm"] * dot(w["rho"] * _advect(v.grad, w["uk"]), dp.grad)


def _strong_residual(w):
    uk, pk = w["uk"], w["pk"]
    return w["rho"] * _advect(uk.grad, uk) - w["mu"] * _laplacian(uk) + pk.grad


@LinearForm
def _residual_u(v, w):
    return (w["tm"] * dot(w["rho"] * _advect(v.grad, w["uk"]), _strong_residual(w))
            + w["tc"] * div(w["uk"]) * div(v))


class StabilizedFlow:
    """The stabilization terms of a :class:`~bayesart.physics.flow.FlowModel`'s lumen.

    Its velocity basis numbers the dofs as the flow model's does (the same P2 vector
    element), with Hessians.
    """

    def __init__(self, velocity_basis: Basis, pressure_basis: Basis, viscosity: float,
                 density: float):
        elem = ElementTetP2Hessian(map_curvature(velocity_basis.mapping))
        self.u = Basis(velocity_basis.mesh, ElementVector(elem),
                       quadrature=velocity_basis.quadrature, mapping=velocity_basis.mapping)
        self.p = pressure_basis
        self.mu, self.rho = viscosity, density
        self.h = self.u.mesh_parameters() / 2.0  # quadratic elements: h_K / 2

    def _taus(self, uk: DiscreteField) -> tuple[np.ndarray, np.ndarray]:
        speed = np.sqrt(np.sum(np.asarray(uk) ** 2, axis=0))
        tau_m = 1.0 / np.hypot(2.0 * self.rho * speed / self.h, 12.0 * self.mu / self.h**2)
        return tau_m, self.h**2 / (12.0 * tau_m)

    def jacobian(self, velocity: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """The blocks (uu, up) added to the Galerkin Jacobian's momentum rows at ``velocity``.

        The continuity rows get nothing (no PSPG: see the module notes).
        """
        uk = self.u.interpolate(velocity)
        tm, tc = self._taus(uk)
        kw = {"uk": uk, "tm": tm, "rho": self.rho, "mu": self.mu}
        return asm(_jacobian_uu, self.u, tc=tc, **kw), asm(_jacobian_up, self.p, self.u, **kw)

    def residual(self, velocity: np.ndarray, pressure: np.ndarray) -> np.ndarray:
        """The terms added to the momentum residual at (u, p) (none to the continuity's)."""
        uk = self.u.interpolate(velocity)
        tm, tc = self._taus(uk)
        kw = {"uk": uk, "pk": self.p.interpolate(pressure), "tm": tm, "rho": self.rho,
              "mu": self.mu}
        return asm(_residual_u, self.u, tc=tc, **kw)
