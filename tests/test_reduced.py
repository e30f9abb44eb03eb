import numpy as np
import pytest

from bayesart import load_scene
from bayesart.physics import SolidModel
from bayesart.reduced import AffineSolid, empirical_interpolation
from bayesart.reduced.affine import eim_check_error, si_row, spot_eim, spot_samples
from bayesart.reduced.coefficients import SpotCoefficients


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


def _direct(solid, theta):
    return solid.stiffness_data(solid.shear_modulus(theta))


def test_stiffening_field_needs_few_eim_terms(solid, rng):
    """alpha in [0.2, 10] mm^-2: the family is one-dimensional and smooth."""
    e, x = spot_eim(solid, {"alpha": (0.2, 10.0)}, tol=1e-10)
    assert e.n_terms <= 40
    rows = spot_samples(solid.scene, {"alpha": (0.2, 10.0)}, 20, 0)
    rows[:, 1] = np.exp(rng.uniform(np.log(0.2e6), np.log(10e6), 20))
    assert eim_check_error(solid, e, rows) < 1e-9


@pytest.mark.slow
def test_the_eim_of_a_moving_spot_holds_off_its_training_set(solid, rng):
    box = {"alpha": (1.0, 3.0), "z0": (5.5, 7.5), "phi0": (-0.4, 0.4)}
    e, x = spot_eim(solid, box, tol=1e-5, n_train=1024)
    assert e.final_error <= 1e-5
    check = spot_samples(solid.scene, box, 512, seed=7)  # another Sobol sequence
    assert eim_check_error(solid, e, check) < 1e-4


@pytest.mark.parametrize("free", [("G_s", "alpha"), ("G_s", "alpha", "z0", "phi0", "G_0"),
                                  ("G_s", "G_0"), ("G_s",)])
def test_affine_system_equals_direct_refill(solid, rng, free):
    """The affine sum equals the system refilled with the field it represents: the exact
    field for a fixed spot, the EIM's interpolant of it for a free one (refilling is linear
    in G), to round-off."""
    box = {"alpha": (0.5, 4.0), "z0": (5.5, 7.5), "phi0": (-0.4, 0.4)}
    spot = {k: v for k, v in box.items() if k in free}
    e, x = spot_eim(solid, spot, tol=1e-4, n_train=256) if spot else (None, None)
    affine = AffineSolid(solid, free, e, x)
    assert affine.n_terms == (e.n_terms if e else 1) + ("G_0" in free)
    wall = solid.spaces.region.mesh.subdomains["wall"]
    for _ in range(3):
        theta = {"G_s": rng.uniform(3e6, 1.5e7), "G_0": rng.uniform(4e6, 8e6),
                 "alpha": float(np.exp(rng.uniform(np.log(0.5), np.log(4.0)))),
                 "z0": rng.uniform(5.5, 7.5), "phi0": rng.uniform(-0.4, 0.4)}
        theta = {k: v for k, v in theta.items() if k in free}
        G = solid.shear_modulus(theta)
        if e is not None:  # the wall's field through the interpolant of its spot
            G0 = theta.get("G_0", solid.scene.shear_modulus.G_0)
            g = ((G[wall] - G0) / (theta["G_s"] - G0)).ravel()
            G[wall] = G0 + (theta["G_s"] - G0) * e.approximate(g[e.points]).reshape(G[wall].shape)
        direct = solid.stiffness_data(G)
        approx = affine.system_data(si_row(solid.scene, theta))
        assert np.max(np.abs(approx - direct)) <= 1e-12 * np.max(np.abs(direct)), theta


def test_the_coefficients_kernels_agree_and_their_derivatives_are_exact(solid, rng):
    box = {"alpha": (0.5, 4.0), "z0": (5.5, 7.5), "phi0": (-0.4, 0.4)}
    e, x = spot_eim(solid, box, tol=1e-6, n_train=512)
    for wall in (False, True):
        coef = SpotCoefficients(e.basis[e.points], x, wall)
        P = np.array([si_row(solid.scene, {"G_s": rng.uniform(3e6, 1.5e7),
                                           "G_0": rng.uniform(4e6, 8e6),
                                           "alpha": rng.uniform(0.5, 4), "z0": rng.uniform(5.5, 7.5),
                                           "phi0": rng.uniform(-0.4, 0.4)}) for _ in range(6)])
        C = coef.batch(P)
        np.testing.assert_allclose(coef.batch(P, "numba"), C, rtol=1e-12,
                                   atol=1e-12 * np.abs(C).max())
        names = ("G_s", "alpha", "z0", "phi0", "r0", "G_0")
        D = coef.derivatives(P[0], names)
        for j, name in enumerate(names):  # central differences, step ~ 1e-6 of the value
            h = 1e-6 * max(abs(P[0, j]), 1e-3)
            up, down = P[:1].copy(), P[:1].copy()
            up[0, j] += h
            down[0, j] -= h
            fd = (coef.batch(up) - coef.batch(down))[0] / (2 * h)
            np.testing.assert_allclose(D[j], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max()
                                       + 1e-12 * np.abs(C).max(), err_msg=name)


def test_compressible_solid_is_not_affine(models_dir):
    scene = load_scene(models_dir / "coronary.toml",
                       {"mesh.size": 1.5, "mesh.refine_radius": 0.0, "wall.poisson_ratio": 0.45})
    with pytest.raises(ValueError, match="`poisson_ratio` = 0.5"):
        AffineSolid(SolidModel.from_scene(scene))


def test_projections_grown_one_vector_at_a_time_equal_the_direct_ones(rng):
    # the greedy's V^T K_q V (symmetric K_q) and V^T P_i V (not symmetric), grown as
    # each basis vector joins, equal the projections computed at once
    from bayesart.reduced.pieces import Columns, Projections

    n, r, Q, nb = 40, 7, 3, 2
    K = [(lambda M: M + M.T)(rng.standard_normal((n, n))) for _ in range(Q)]
    P = [rng.standard_normal((n, n)) for _ in range(nb)]
    V = np.linalg.qr(rng.standard_normal((n, r)))[0]
    cols, proj = Columns(n, capacity=2), Projections(n, Q, nb)  # capacity 2: grows twice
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


def test_pieces_kept_on_the_wall_rows_give_the_whole_pieces_products(rng):
    # pieces zero off the wall keep only its rows; their products with vectors and the
    # pieces given back equal those of the whole columns
    from bayesart.reduced.pieces import Pieces

    n, wall = 30, np.sort(rng.choice(30, 11, replace=False))
    rest = np.setdiff1d(np.arange(n), wall)
    pieces, whole = Pieces(n, wall), []
    for dense, m in ((True, 1), (False, 3), (True, 2), (False, 4), (True, 1)):
        cols = rng.standard_normal((n, m))
        if not dense:
            cols[rest] = 0.0
        pieces.append(cols, dense)
        whole.append(cols)
    G = np.column_stack(whole)
    z = rng.standard_normal((n, 5))
    assert pieces.size == G.shape[1] == 11
    np.testing.assert_allclose(pieces.cross(z), G.T @ z, rtol=1e-13, atol=1e-13)
    for start in (0, 1, 4, 8, 10):
        np.testing.assert_array_equal(pieces.columns(start), G[:, start:])
    with pytest.raises(ValueError, match="not zero off the wall"):
        pieces.append(rng.standard_normal((n, 1)), dense=False)


def test_eim_numba_update_equals_numpy(rng):
    x = np.linspace(0, 1, 301)
    S = np.exp(-np.outer((x - 0.3) ** 2, rng.uniform(1, 60, 77)))
    fast, plain = (empirical_interpolation(S, tol=1e-9, backend=b) for b in ("numba", "numpy"))
    np.testing.assert_array_equal(fast.points, plain.points)
    np.testing.assert_allclose(fast.basis, plain.basis, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fast.training_errors, plain.training_errors, rtol=1e-10)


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


def test_the_stage_line_reads_a_single_build_and_a_tiled_one():
    from bayesart.reduced.offline import stage_summary

    one = {"offline_build_s": 100.0, "stage_solid_solves_s": 40.0, "stage_riesz_s": 30.0,
           "output_maps_s": 5.0, "full_order_setup_s": 4.0, "greedy_steps": 3,
           "krylov_solves": 5, "krylov_iterations_median": 9.0, "krylov_iterations_max": 12}
    line = stage_summary(one)
    assert "solid solves 40.0 s (40 %, 5 Krylov solves of 9 iterations (median; max 12))" in line
    assert "the rest 25.0 s, of 100.0 s (and the full-order set-up 4.0 s before it)" in line
    tiled = {k: v for k, v in one.items() if k != "krylov_iterations_median"}  # tiles: no median
    assert "5 Krylov solves of at most 12 iterations)" in stage_summary(tiled)
    assert stage_summary({"offline_build_s": None, "stage_riesz_s": 1.0}) is None  # from cache


def test_a_terms_free_block_from_its_wall_entries_equals_the_sliced_whole(rng):
    # the offline stage builds each spot term's free block from the wall's entries alone:
    # the same matrix as the whole one sliced, on a random pattern with zeros among them
    import scipy.sparse as sp

    from bayesart.reduced.offline import free_block_at

    n, nf = 60, 45
    pattern = sp.random(n, n, density=0.2, random_state=1, format="csr")
    pattern = (pattern + pattern.T + sp.eye(n)).tocsr()
    pattern.sort_indices()
    positions = np.sort(rng.choice(pattern.nnz, pattern.nnz // 3, replace=False))
    values = rng.standard_normal(len(positions))
    values[::7] = 0.0  # explicit zeros are dropped either way
    whole = np.zeros(pattern.nnz)
    whole[positions] = values
    old = sp.csr_matrix((whole, pattern.indices, pattern.indptr), shape=pattern.shape)[:nf, :nf]
    old = old.tocsr()
    old.eliminate_zeros()
    block = free_block_at(pattern, positions, nf)
    for _ in range(2):  # the block's arrays are its own: a second call is the same
        new = block(values)
        assert new.shape == (nf, nf) and np.array_equal(new.indptr, old.indptr)
        assert np.array_equal(new.indices, old.indices) and np.array_equal(new.data, old.data)
