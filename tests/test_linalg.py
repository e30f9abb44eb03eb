"""Sparse linear algebra helpers: condition estimates and equilibration."""

import numpy as np
import pytest
import scipy.sparse as sp

from bayesart.linalg import condition_number, equilibrate


@pytest.mark.parametrize("symmetric", [True, False])
def test_condition_estimate_bounds_the_exact_one_norm_condition(rng, symmetric):
    M = rng.standard_normal((80, 80))
    A = M @ M.T + 80 * np.eye(80) if symmetric else M + 20 * np.eye(80)
    A[:40] *= 1e6
    if symmetric:
        A[:, :40] *= 1e6
    exact = np.linalg.cond(A, 1)
    est = condition_number(sp.csr_matrix(A))
    assert exact / 3 <= est <= exact * (1 + 1e-10)  # onenormest is a lower bound, rarely far


def test_equilibration_brings_blocks_of_any_size_to_one_scale(rng):
    M = rng.standard_normal((60, 60))
    A = M @ M.T + 60 * np.eye(60)
    s = np.repeat([1e-4, 1e3, 1e8], 20)  # three blocks twelve orders apart
    A = s[:, None] * A * s[None, :]
    d = equilibrate(sp.csr_matrix(A))
    As = d[:, None] * A * d[None, :]
    np.testing.assert_allclose(np.abs(As).max(axis=1), 1.0, rtol=2e-3)
    np.testing.assert_allclose(As, As.T, rtol=0, atol=1e-15)
    assert np.linalg.cond(As) < 1e-10 * np.linalg.cond(A)


def test_the_symmetric_factorization_solves_the_solids_saddle_point(models_dir, rng):
    """Upper triangle of the equilibrated system, symmetric indefinite: the general LU's
    solution, for the incompressible wall (zero pressure diagonal) at SI scale."""
    from conftest import COARSE

    from bayesart import load_scene
    from bayesart.linalg import Factorized
    from bayesart.physics import SolidModel

    model = SolidModel.from_scene(load_scene(models_dir / "coronary.toml", COARSE))
    A = sp.csr_matrix(model.system(model.shear_modulus(G_s=1.2e7, alpha=1e6)))
    assert abs(A - A.T).max() <= 1e-14 * abs(A).max()
    b = rng.standard_normal((A.shape[0], 3))
    general, symmetric = Factorized(A), Factorized(A, symmetric=True)
    x0, x1 = general.solve(b), symmetric.solve(b)
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-9 * np.abs(x0).max())
    np.testing.assert_allclose(symmetric.solve(b[:, 0]), x0[:, 0], rtol=0,
                               atol=1e-9 * np.abs(x0).max())
    general.free()
    symmetric.free()


def test_the_upper_triangle_stores_every_diagonal_entry():
    from bayesart.linalg import _upper_with_diagonal

    A = sp.csr_matrix(np.array([[2.0, 1.0, 0.0], [1.0, 0.0, 3.0], [0.0, 3.0, 4.0]]))
    A.eliminate_zeros()  # the (1, 1) zero is not stored
    U = _upper_with_diagonal(A)
    np.testing.assert_array_equal(U.toarray(), np.triu(A.toarray()))
    assert np.all(np.diff(U.indptr) > 0) and U.nnz == 5  # three diagonal entries, two above
    full = sp.csr_matrix(np.array([[2.0, 1.0], [1.0, 5.0]]))
    np.testing.assert_array_equal(_upper_with_diagonal(full).toarray(), [[2.0, 1.0], [0.0, 5.0]])
