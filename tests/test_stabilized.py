"""The stabilized Navier-Stokes terms: the exact Hessian on curved tetrahedra, consistency."""

import numpy as np
import pytest
from skfem import Basis, ElementVector
from skfem.element import ElementTetP2

from bayesart import load_scene
from bayesart.physics.flow import FlowModel
from bayesart.physics.stabilized import ElementTetP2Hessian, map_curvature


@pytest.fixture(scope="module")
def lumen(models_dir):
    scene = load_scene(models_dir / "homogeneous.toml", {"blood.model": "navier-stokes"})
    return FlowModel.from_scene(scene)


def _at(mesh, mapping, elem, X):
    return Basis(mesh, elem, quadrature=(X, np.ones(X.shape[1])), mapping=mapping)


def test_hessian_on_curved_tetrahedra_is_the_derivative_of_the_gradient(lumen, rng):
    """d(grad phi)/dx by central differences in reference coordinates, mapped with J^-1.

    Held on the elements the isoparametric map bends (the lumen surface), where leaving
    out the map's curvature would be wrong by the size of that term.
    """
    mesh, mapping = lumen.region.mesh, lumen.u.mapping
    curvature = map_curvature(mapping)
    bent = np.flatnonzero(np.abs(curvature).max(axis=(0, 1, 2)) > 1e-3 * np.abs(curvature).max())
    assert len(bent) > 10
    X = rng.dirichlet(np.ones(4), size=1)[:, 1:].T  # one interior reference point, (3, 1)
    h = 1e-5
    exact = _at(mesh, mapping, ElementTetP2Hessian(curvature), X)
    plain = [[_at(mesh, mapping, ElementTetP2(), X + s * h * np.eye(3)[:, [k]]) for s in (1, -1)]
             for k in range(3)]
    invDF = mapping.invDF(X)  # [i, a] = d xi_i / d x_a
    worst, scale, left_out = 0.0, 0.0, 0.0
    for n in range(10):
        d_ref = np.stack([(plain[k][0].basis[n][0].grad - plain[k][1].basis[n][0].grad) / (2 * h)
                          for k in range(3)], axis=1)  # [a, i] = d (d phi / d x_a) / d xi_i
        fd = np.einsum("aiel,ibel->abel", d_ref, invDF)
        hess = exact.basis[n][0].hess
        worst = max(worst, np.abs(hess - fd)[..., bent, :].max())
        scale = max(scale, np.abs(fd)[..., bent, :].max())
        flat = _at(mesh, mapping, ElementTetP2Hessian(None), X).basis[n][0].hess
        left_out = max(left_out, np.abs(flat - fd)[..., bent, :].max())
    assert worst < 1e-6 * scale
    assert left_out > 1e-3 * scale  # the curvature term matters on these elements


def test_hessian_of_an_affine_quadratic_field_is_exact(lumen, rng):
    """On straight elements the P2 interpolant of a quadratic is exact, so is its Hessian."""
    mesh, mapping = lumen.region.mesh, lumen.u.mapping
    Q = rng.normal(size=(3, 3))
    Q = Q + Q.T
    basis = Basis(mesh, ElementVector(ElementTetP2Hessian(map_curvature(mapping))),
                  quadrature=lumen.u.quadrature, mapping=mapping)
    x = basis.doflocs
    f = np.where(np.arange(basis.N) % 3 == 0, 0.5 * np.einsum("in,ij,jn->n", x, Q, x), 0.0)
    hess = basis.interpolate(f).hess[0]  # (3, 3, E, Q) of the first component
    curvature = map_curvature(mapping)
    straight = np.abs(curvature).max(axis=(0, 1, 2)) < 1e-12 * np.abs(curvature).max()
    assert straight.sum() > 100
    np.testing.assert_allclose(hess[..., straight, :], np.broadcast_to(
        Q[:, :, None, None], hess[..., straight, :].shape), atol=1e-8 * np.abs(Q).max())


def _poiseuille_residuals(lumen, sign: float = 1.0, viscosity_factor: float = 1.0):
    """The stabilization terms at Poiseuille flow u_z = U (1 - r^2/R^2), p = p0 - sign G z.

    With G = 4 mu U / R^2 this solves the strong equations: -mu lap u + grad p = 0 and
    (u . grad) u = 0, div u = 0. On straight-sided tetrahedra (the lumen's vertices) P2 and
    P1 hold u and p exactly, so the residual is round-off; a wrong sign between the viscous
    term and the pressure gradient (``sign`` = -1) or a wrong viscous scale does not vanish.
    """
    from skfem import MeshTet
    from skfem.element import ElementTetP1

    from bayesart.physics.stabilized import StabilizedFlow

    m = lumen.u.mesh
    mesh = MeshTet(m.p, m.t)
    u_basis = Basis(mesh, ElementVector(ElementTetP2()), intorder=4)
    p_basis = Basis(mesh, ElementTetP1(), quadrature=u_basis.quadrature)
    stab = StabilizedFlow(u_basis, p_basis, viscosity_factor * lumen.viscosity, lumen.density)
    x, xp = u_basis.doflocs, p_basis.doflocs
    R, U = float(np.hypot(m.p[0], m.p[1]).max()), 0.3
    G = 4 * lumen.viscosity * U / R**2
    u = np.where(np.arange(u_basis.N) % 3 == 2, U * (1 - (x[0] ** 2 + x[1] ** 2) / R**2), 0.0)
    r_u = stab.residual(u, 8000.0 - sign * G * xp[2])
    return np.abs(r_u).max(), G * R**3  # a force's scale on a dof


def test_stabilized_residual_vanishes_on_poiseuille_flow_and_catches_a_sign(lumen):
    r_u, scale = _poiseuille_residuals(lumen)
    print(f"Poiseuille: momentum rows {r_u:.3g} (scale {scale:.3g})")
    assert r_u < 1e-12 * scale
    # a pressure of the wrong sign, or a viscous term twice too large, leaves R_M != 0
    flipped, _ = _poiseuille_residuals(lumen, sign=-1.0)
    doubled, _ = _poiseuille_residuals(lumen, viscosity_factor=2.0)
    print(f"flipped pressure {flipped:.3g}, doubled viscosity {doubled:.3g}")
    assert flipped > 1e-4 * scale and doubled > 1e-4 * scale
