import numpy as np
import pytest

from bayesart import load_scene
from bayesart.physics import SolidModel
from bayesart.reduced import AffineSolid, empirical_interpolation, stiffening_eim


def test_eim_recovers_a_finite_span_exactly(rng):
    x = np.linspace(0, 1, 400)
    a, b = rng.uniform(-1, 1, (2, 30))
    family = np.outer(np.sin(3 * x), a) + np.outer(np.exp(x), b)
    e = empirical_interpolation(family, tol=1e-12)
    assert e.n_terms == 2
    test = 0.3 * np.sin(3 * x) - 2.0 * np.exp(x)
    np.testing.assert_allclose(e.approximate(test[e.points]), test, atol=1e-12)


def test_eim_interpolates_at_its_points_and_errors_fall(rng):
    x = np.linspace(0, 1, 300)
    S = np.exp(-np.outer(x**2, np.geomspace(0.1, 50, 100)))
    e = empirical_interpolation(S, tol=1e-9)
    f = np.exp(-7.3 * x**2)
    approx = e.approximate(f[e.points])
    np.testing.assert_allclose(approx[e.points], f[e.points], rtol=0, atol=1e-13)
    assert e.training_errors[-1] < 1e-6 * e.training_errors[0]  # the greedy errors fall
    assert e.final_error <= 1e-9


def test_eim_input_is_validated():
    with pytest.raises(ValueError, match="`tol` must be in"):
        empirical_interpolation(np.ones((3, 2)), tol=0.0)
    with pytest.raises(ValueError, match="all zero"):
        empirical_interpolation(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        empirical_interpolation(np.array([[np.nan]]))


@pytest.fixture(scope="module")
def solid(models_dir):
    scene = load_scene(models_dir / "coronary.toml", {"mesh.size": 1.5, "mesh.refine_radius": 0.0})
    return SolidModel.from_scene(scene)


def test_stiffening_field_needs_few_eim_terms(solid, rng):
    """alpha in [0.2, 10] mm^-2: the family is one-dimensional and smooth."""
    e = stiffening_eim(solid, (0.2e6, 10e6), tol=1e-10)
    assert e.n_terms <= 40
    from bayesart.reduced.affine import _wall_distance2

    _, d2 = _wall_distance2(solid)
    for alpha in np.exp(rng.uniform(np.log(0.2e6), np.log(10e6), 20)):
        g = np.exp(-alpha * d2.ravel())
        assert np.max(np.abs(e.approximate(g[e.points]) - g)) < 1e-9


def test_affine_system_equals_direct_refill(solid, rng):
    e = stiffening_eim(solid, (0.2e6, 10e6), tol=1e-11)
    affine = AffineSolid(solid, e)
    for _ in range(5):
        G_s, alpha = rng.uniform(3e6, 1.5e7), np.exp(rng.uniform(np.log(0.2e6), np.log(10e6)))
        direct = solid.stiffness_data(solid.shear_modulus(
            {"G_s": G_s, "alpha": alpha * solid.scene.unit**2}))
        approx = affine.system_data(G_s, alpha)
        assert np.max(np.abs(approx - direct)) <= 1e-9 * np.max(np.abs(direct))


def test_fixed_alpha_needs_no_eim(solid):
    affine = AffineSolid(solid)
    assert affine.n_terms == 1
    alpha = solid.scene.shear_modulus.alpha
    direct = solid.stiffness_data(solid.shear_modulus({"G_s": 1.1e7}))
    assert np.max(np.abs(affine.system_data(1.1e7, alpha) - direct)) <= 1e-13 * np.abs(direct).max()


def test_compressible_solid_is_not_affine(models_dir):
    scene = load_scene(models_dir / "coronary.toml",
                       {"mesh.size": 1.5, "mesh.refine_radius": 0.0, "wall.poisson_ratio": 0.45})
    with pytest.raises(ValueError, match="`poisson_ratio` = 0.5"):
        AffineSolid(SolidModel.from_scene(scene))


def test_projections_grown_one_vector_at_a_time_equal_the_direct_ones(rng):
    # the greedy's V^T K_q V (symmetric K_q) and V^T P_i V (not symmetric), grown as
    # each basis vector joins, equal the projections computed at once
    from bayesart.reduced.offline import _Columns, _Projections

    n, r, Q, nb = 40, 7, 3, 2
    K = [(lambda M: M + M.T)(rng.standard_normal((n, n))) for _ in range(Q)]
    P = [rng.standard_normal((n, n)) for _ in range(nb)]
    V = np.linalg.qr(rng.standard_normal((n, r)))[0]
    cols, proj = _Columns(n, capacity=2), _Projections(n, Q, nb)  # capacity 2: grows twice
    for k in range(r):
        cols.append(V[:, k:k + 1])
        proj.add(cols.array, np.column_stack([Kq @ V[:, k] for Kq in K]),
                 np.column_stack([Pi @ V[:, k] for Pi in P]))
    np.testing.assert_array_equal(cols.array, V)
    for i in range(nb):  # the loads P_i v_k it keeps
        np.testing.assert_allclose(proj.loads[i].array, P[i] @ V, rtol=0, atol=1e-12)
    for q in range(Q):
        np.testing.assert_allclose(proj.A[q], V.T @ K[q] @ V, rtol=0, atol=1e-12)
    for i in range(nb):
        np.testing.assert_allclose(proj.P[i], V.T @ P[i] @ V, rtol=0, atol=1e-12)


def test_eim_residual_update_equals_the_interpolation_error(rng):
    """The greedy's rank-one residual updates equal S - Q Q[P]^-1 S[P] computed afresh."""
    x = np.linspace(0, 1, 250)
    S = np.exp(-np.outer((x - 0.4) ** 2, rng.uniform(1, 80, 120)))
    e = empirical_interpolation(S, tol=1e-8)
    direct = S - e.approximate(S[e.points])
    assert abs(np.max(np.abs(direct)) / np.max(np.abs(S)) - e.final_error) < 1e-10
    for m in range(1, e.n_terms):  # each step's error: the greedy's record, recomputed
        Q, P = e.basis[:, :m], e.points[:m]
        r = S - Q @ np.linalg.solve(Q[P], S[P])
        assert abs(np.max(np.abs(r)) / np.max(np.abs(S)) - e.training_errors[m]) < 1e-9
