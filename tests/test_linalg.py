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
