"""Sparse linear algebra helpers: condition estimates and equilibration."""

import numpy as np
import pytest
import scipy.sparse as sp

from bayesart.linalg import Factorized, condition_number, equilibrate, preconditioned_solve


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
    A = sp.csr_matrix(model.system(model.shear_modulus({"G_s": 1.2e7, "alpha": 1})))
    assert abs(A - A.T).max() <= 1e-14 * abs(A).max()
    b = rng.standard_normal((A.shape[0], 3))
    general, symmetric = Factorized(A), Factorized(A, symmetric=True)
    x0, x1 = general.solve(b), symmetric.solve(b)
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-9 * np.abs(x0).max())
    np.testing.assert_allclose(symmetric.solve(b[:, 0]), x0[:, 0], rtol=0,
                               atol=1e-9 * np.abs(x0).max())
    # PARDISO's iterative refinement (two steps) changes nothing that matters for the loads
    # the package solves for (on the displacement rows; zero on the pressure and constraint
    # rows): the equilibrated factorization alone is accurate to round-off. (A random right
    # side on every row excites the saddle point's ill-conditioned pressure part, where
    # two backward-stable solves may differ by 5e-12 of the largest entry.)
    refined = Factorized(A, symmetric=True, refinement=2)
    loads = np.zeros_like(b)
    nf = model.sizes[0]
    loads[:nf] = b[:nf]
    x2 = symmetric.solve(loads)
    np.testing.assert_allclose(x2[:nf], refined.solve(loads)[:nf], rtol=0,
                               atol=1e-12 * np.abs(x2[:nf]).max())
    with pytest.raises(ValueError, match="`refinement` must be a number of steps >= 0, but "
                                         "got -1"):
        Factorized(A, refinement=-1)
    for F in (general, symmetric, refined):
        F.free()


def test_the_upper_triangle_stores_every_diagonal_entry():
    from bayesart.linalg import _upper_with_diagonal

    A = sp.csr_matrix(np.array([[2.0, 1.0, 0.0], [1.0, 0.0, 3.0], [0.0, 3.0, 4.0]]))
    A.eliminate_zeros()  # the (1, 1) zero is not stored
    U = _upper_with_diagonal(A)
    np.testing.assert_array_equal(U.toarray(), np.triu(A.toarray()))
    assert np.all(np.diff(U.indptr) > 0) and U.nnz == 5  # three diagonal entries, two above
    full = sp.csr_matrix(np.array([[2.0, 1.0], [1.0, 5.0]]))
    np.testing.assert_array_equal(_upper_with_diagonal(full).toarray(), [[2.0, 1.0], [0.0, 5.0]])


def _saddle_point(rng, n=60, m=15, scale=1.0):
    """A symmetric indefinite [[K, B^T], [B, 0]] with K SPD, in a fixed sparsity pattern."""
    K = sp.random(n, n, density=0.1, random_state=np.random.RandomState(1))
    pattern = (K + K.T + sp.eye(n)).tocsr()
    pattern.data[:] = 1.0
    B = sp.random(m, n, density=0.2, random_state=np.random.RandomState(2)).tocsr()
    B.data[:] = rng.standard_normal(B.nnz)

    def with_values(values):
        Kv = pattern.copy()
        Kv.data = values
        Kv = 0.5 * (Kv + Kv.T) + n * scale * sp.eye(n)  # SPD, the same pattern for any values
        return sp.bmat([[Kv, B.T], [B, None]], format="csr")

    return with_values, pattern.nnz


def test_refactorize_keeps_the_analysis_and_equals_a_fresh_factorization(rng):
    with_values, nnz = _saddle_point(rng)
    A0 = with_values(rng.standard_normal(nnz))
    A1 = with_values(5 * rng.standard_normal(nnz))
    # an entry pair that is zero for these values stays in the pattern (a product would drop
    # it), and A1 stays symmetric
    rows = np.repeat(np.arange(A1.shape[0]), np.diff(A1.indptr))
    k = np.flatnonzero(A1.indices > rows)[0]
    i, j = rows[k], A1.indices[k]
    A1.data[k] = 0.0
    A1.data[A1.indptr[j] + np.flatnonzero(A1.indices[A1.indptr[j]:A1.indptr[j + 1]] == i)] = 0.0
    assert abs(A1 - A1.T).max() == 0
    b = rng.standard_normal((A0.shape[0], 2))
    for symmetric in (True, False):
        F = Factorized(A0, symmetric=symmetric)
        F.refactorize(A1)
        x = F.solve(b)
        np.testing.assert_allclose(A1 @ x, b, rtol=0, atol=1e-11 * np.abs(b).max())
        np.testing.assert_allclose(x, Factorized(A1, symmetric=symmetric).solve(b), rtol=0,
                                   atol=1e-11 * np.abs(x).max())
        F.free()
    other = sp.csr_matrix(A0 + sp.eye(A0.shape[0], k=3))  # one more stored diagonal
    with pytest.raises(ValueError, match="sparsity pattern"):
        Factorized(A0, symmetric=True).refactorize(other)


def test_the_kept_scaling_of_a_pattern_equals_a_fresh_one(rng):
    from bayesart.linalg import _scaled

    with_values, nnz = _saddle_point(rng)
    F = Factorized(with_values(rng.standard_normal(nnz)), symmetric=True)
    for _ in range(2):  # the first computes the products of the pattern, the second reuses them
        A = with_values(rng.standard_normal(nnz))
        # equal but for the order of the two products (round-off)
        np.testing.assert_allclose(F.scaled(A).toarray(), _scaled(A, F.scale).toarray(),
                                   rtol=1e-15, atol=0)
    other = sp.csr_matrix(A + sp.eye(A.shape[0], k=3))
    np.testing.assert_allclose(F.scaled(other).toarray(), _scaled(other, F.scale).toarray(),
                               rtol=1e-15, atol=0)
    F.free()


def test_preconditioned_gmres_solves_a_perturbed_system_to_its_tolerance(rng):
    with_values, nnz = _saddle_point(rng)
    base = rng.standard_normal(nnz)
    A0 = with_values(base)
    A1 = with_values(base * (1 + 0.5 * rng.random(nnz)))
    b = rng.standard_normal((A0.shape[0], 2))
    exact = np.linalg.solve(A1.toarray(), b)
    P = Factorized(A0, symmetric=True)
    result = preconditioned_solve(A1, P, b, rtol=1e-12)
    np.testing.assert_allclose(result.x, exact, rtol=0, atol=1e-9 * np.abs(exact).max())
    assert all(r <= 1e-11 for r in result.residuals) and all(0 < k < 60 for k in result.iterations)
    # the exact answer as the initial guess: nothing to do
    again = preconditioned_solve(A1, P, b, x0=exact, rtol=1e-10)
    assert again.iterations == [0, 0] or max(again.iterations) <= 1
    # the same matrix as the preconditioner's: one iteration
    assert max(preconditioned_solve(A0, P, b, rtol=1e-10).iterations) == 1
    with pytest.raises(RuntimeError, match="did not reach rtol"):
        preconditioned_solve(with_values(-20 * base), P, b, rtol=1e-14, maxiter=2)
