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


def test_stabilized_residual_vanishes_on_a_field_that_solves_the_strong_equations(lumen):
    """The stabilization terms are the strong residual weighted: zero where R_M = div u = 0.

    Uniform flow u = (0, 0, U) with constant pressure solves the strong equations
    (no convection, no viscous term); every added term must vanish for it.
    """
    stab = lumen.stabilization
    U = 0.3
    u = np.where(np.arange(lumen.u.N) % 3 == 2, U, 0.0)
    r_u, r_p = stab.residual(u, np.full(lumen.p.N, 8000.0))
    scale = lumen.density * U**2 * lumen.region.mesh.p.max()  # a momentum flux per volume * L
    assert np.abs(r_u).max() < 1e-9 * scale and np.abs(r_p).max() < 1e-12
