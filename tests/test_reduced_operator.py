"""The reduced-order operator against the full-order one: accuracy, bound, kernels, cache."""

import warnings

import numpy as np
import pytest
from conftest import BOX, COARSE

from bayesart import load_scene
from bayesart.likelihood import GaussianMisfit
from bayesart.reduced import ReducedOperator


def _random_theta(rng, n):
    return np.column_stack([rng.uniform(*BOX["G_s"], n),
                            np.exp(rng.uniform(*np.log(BOX["alpha"]), n))])


@pytest.fixture(scope="module")
def rom_gs(models_dir):
    """G_s free only, no flow: a small build for the cache tests."""
    scene = load_scene(models_dir / "coronary.toml", {**COARSE, "measurements.velocity_points": 0})
    return ReducedOperator.build(scene, parameters=("G_s",), tol=1e-5)


def _relative(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.mark.slow
def test_reduced_matches_full_order_within_its_bound(rom, rng):
    fom = rom.full_order
    for theta in _random_theta(rng, 6):
        full, red = fom.predict(theta), rom.predict(theta)
        eu = _relative(red.displacement, full.displacement)
        ev = _relative(red.velocity, full.velocity)
        bound = rom.error_bound(theta)
        assert eu <= bound.displacement and ev <= bound.velocity
        assert eu < 1e-4 and ev < 1e-4


@pytest.mark.slow
def test_the_reduced_operator_keeps_the_protocol(rom):
    from bayesart.operators.protocol import ForwardOperator, HasBox, HasJacobian, Projecting

    for proto in (ForwardOperator, HasJacobian, HasBox, Projecting):
        assert isinstance(rom, proto), proto.__name__
        assert isinstance(rom.full_order, ForwardOperator)
    assert not isinstance(rom.full_order, Projecting)  # it is evaluated entry by entry


@pytest.mark.slow
def test_reduced_system_is_spd_and_the_basis_divergence_free(rom):
    fom = rom.full_order
    solid = fom.solid
    nf, npr, _ = solid.sizes
    A = solid.system(solid.shear_modulus({"G_s": 6e6}))
    B = A[nf:nf + npr, :nf]
    V = rom.basis.V
    assert np.linalg.norm(B @ V) <= 1e-10 * abs(B).max() * np.linalg.norm(V)
    for G_s in BOX["G_s"]:
        for alpha in BOX["alpha"]:
            c, _ = rom.coefficients([G_s, alpha])
            Ar = rom.A_base + np.tensordot(c, rom.A_terms, 1)
            assert np.allclose(Ar, Ar.T, rtol=0, atol=1e-14 * np.abs(Ar).max())
            assert np.linalg.eigvalsh(Ar).min() > 0


@pytest.mark.slow
def test_numba_kernels_equal_numpy(rom, rng):
    twin = ReducedOperator(rom.scene, rom.parameters, rom.basis, backend="numpy")
    thetas = _random_theta(rng, 8)
    for theta in thetas:
        fast, plain = rom.states(theta), twin.states(theta)
        # each state to round-off of its norm (Cholesky sums in another order)
        assert np.all(np.linalg.norm(fast - plain, axis=0) <= 1e-12 * np.linalg.norm(plain, axis=0))
        np.testing.assert_allclose(rom.coefficients(theta)[0], twin.coefficients(theta)[0],
                                   rtol=1e-13, atol=1e-13 * rom.G_0)
        for a, b in zip(rom.outputs(plain), twin.outputs(plain), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
        fused, reference = rom.predict(theta), twin.predict(theta)  # one numba call vs NumPy
        for k in ("displacement", "velocity"):
            a, b = getattr(fused, k), getattr(reference, k)
            assert np.linalg.norm(a - b) <= 1e-12 * np.linalg.norm(b), k
    np.testing.assert_allclose(rom.coefficients_batch(thetas), twin.coefficients_batch(thetas),
                               rtol=1e-13, atol=1e-13 * rom.G_0)
    data = rom.predict([9e6, 1.0])
    noise = {"displacement": (1e-7) ** 2, "velocity": 1e-6}
    np.testing.assert_allclose(GaussianMisfit(rom, data).log_likelihood(thetas, noise),
                               GaussianMisfit(twin, data).log_likelihood(thetas, noise),
                               rtol=1e-11)


@pytest.mark.slow
def test_compressed_output_maps_and_their_truncation(rom, rng):
    """(Q U_k)(U_k^T R) Y against the full map M Y (Cu with Y = Z d; the stacked velocity map
    with Y = W): the difference is the truncation ||(I - U_k U_k^T) R Y|| (Q orthonormal), at
    most OUTPUT_TOL of ||M Y|| at the training points."""
    from bayesart.reduced.kernels import OUTPUT_TOL

    maps = [(m.R, m.U) for m in rom.output_maps()]
    full = [(rom.Cu, lambda Z: Z @ rom.disp_coef, 0.0),
            (rom._M_stack, rom.stacked_states, rom._v0w)]
    thetas = [(t, True) for t in rom.basis.training_theta[::37]] + \
        [(t, False) for t in _random_theta(rng, 6)]
    for which, ((R, Uk), (M, inputs, offset)) in enumerate(zip(maps, full, strict=True)):
        k = Uk.shape[1]
        assert 0 < k <= R.shape[0], which
        np.testing.assert_allclose(Uk.T @ Uk, np.eye(k), atol=1e-12)
        for theta, training in thetas:
            Z = rom.states(theta)
            Y = inputs(Z)
            exact = offset + M @ Y
            compressed = rom.outputs(Z)[which]
            RY = R @ Y
            truncation = np.linalg.norm(RY - Uk @ (Uk.T @ RY))
            assert np.linalg.norm(compressed - exact) == pytest.approx(
                truncation, rel=1e-6, abs=1e-14 * np.linalg.norm(exact)), which
            limit = OUTPUT_TOL if training else 10 * OUTPUT_TOL
            assert truncation <= limit * np.linalg.norm(RY), which


@pytest.mark.slow
def test_jacobian_equals_central_differences(rom):
    theta = np.array([8e6, 2.0])
    Ju, Jv = rom.jacobian(theta)
    for k, h in enumerate((1e2, 1e-5)):
        e = np.zeros(2)
        e[k] = h
        plus, minus = rom.predict(theta + e), rom.predict(theta - e)
        fd_u = (plus.displacement - minus.displacement) / (2 * h)
        fd_v = (plus.velocity - minus.velocity) / (2 * h)
        assert _relative(Ju[..., k], fd_u) < 1e-6
        assert _relative(Jv[..., k], fd_v) < 1e-6


@pytest.mark.slow
def test_projected_likelihood_equals_the_direct_sum(rom, rng):
    truth = rom.predict([1.1e7, 0.7])
    noise = {"displacement": (2e-7) ** 2, "velocity": (1e-4) ** 2}
    data = type(truth)(truth.times,
                       truth.displacement + 2e-7 * rng.standard_normal(truth.displacement.shape),
                       truth.velocity + 1e-4 * rng.standard_normal(truth.velocity.shape),
                       truth.displacement_points, truth.velocity_points)
    misfit = GaussianMisfit(rom, data)
    for theta in ([1.1e7, 0.7], [5e6, 4.0]):
        r = misfit.residual(theta)
        nu = data.displacement.size
        direct = -0.5 * (np.sum(r[:nu] ** 2) / noise["displacement"]
                         + np.sum(r[nu:] ** 2) / noise["velocity"]
                         + nu * np.log(2 * np.pi * noise["displacement"])
                         + (r.size - nu) * np.log(2 * np.pi * noise["velocity"]))
        assert misfit.log_likelihood([theta], noise)[0] == pytest.approx(direct, rel=1e-9)
        su, sv = misfit.sum(theta)
        assert su == pytest.approx(np.sum(r[:nu] ** 2), rel=1e-9)
        assert sv == pytest.approx(np.sum(r[nu:] ** 2), rel=1e-9)


@pytest.mark.slow
def test_cache_reloads_and_a_corrupt_file_is_rebuilt(rom_gs):
    path = rom_gs.report["cache_file"]
    again = ReducedOperator.build(rom_gs.scene, parameters=("G_s",), tol=1e-5)
    assert "cached_load_s" in again.report
    np.testing.assert_array_equal(again.predict([7e6]).displacement,
                                  rom_gs.predict([7e6]).displacement)
    with open(path, "r+b") as fh:
        fh.truncate(1000)
    with pytest.warns(UserWarning, match="corrupt"):
        rebuilt = ReducedOperator.build(rom_gs.scene, parameters=("G_s",), tol=1e-5)
    assert "cached_load_s" not in rebuilt.report
    # A rebuild repeats the threaded sparse solves, whose summation order varies:
    # equal to 1e-9 of the field's size (entries near zero differ in their last digits).
    expected = rom_gs.predict([7e6]).displacement
    np.testing.assert_allclose(rebuilt.predict([7e6]).displacement, expected,
                               rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    # a changed scene value that the ROM depends on gives another cache entry
    other = rom_gs.scene.with_values({"muscle.shear_modulus": 8e5})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from bayesart.reduced.store import basis_key, points_key

        def key(scene):
            return basis_key(scene, ("G_s",), {"G_s": BOX["G_s"]}, 1e-5, {})

        assert key(other) != key(rom_gs.scene)
        # the free parameter's scene value and the SNRs do not change the ROM
        same = rom_gs.scene.with_values({"wall.shear_modulus.G_s": 1e7,
                                         "measurements.snr_db_velocity": 40.0})
        assert key(same) == key(rom_gs.scene) and points_key(same) == points_key(rom_gs.scene)
        # other points share the basis, not the outputs
        moved = rom_gs.scene.with_values({"measurements.seed": 5, "measurements.times": [0.5]})
        assert key(moved) == key(rom_gs.scene) and points_key(moved) != points_key(rom_gs.scene)


@pytest.mark.slow
def test_alpha_fixed_is_exact_in_alpha_and_builds_no_eim(rom_gs):
    assert rom_gs.n_terms == 1 and rom_gs.report.get("eim_terms", 0) == 0
    full, red = rom_gs.full_order.predict([1.2e7]), rom_gs.predict([1.2e7])
    assert _relative(red.displacement, full.displacement) <= \
        rom_gs.error_bound([1.2e7]).displacement


def test_bad_arguments_are_named(models_dir):
    scene = load_scene(models_dir / "coronary.toml")
    with pytest.raises(ValueError, match="`parameters` must be distinct names"):
        ReducedOperator.build(scene, parameters=("E",))
    with pytest.raises(ValueError, match=r"`box\['alpha'\]` must be 0 < low < high"):
        ReducedOperator.build(scene, box={"G_s": (3e6, 1.5e7), "alpha": (5.0, 1.0)})
    with pytest.raises(ValueError, match="`box` needs bounds for 'alpha'"):
        ReducedOperator.build(scene, box={"G_s": (3e6, 1.5e7)})
    with pytest.raises(ValueError, match="`tol` must be in"):
        ReducedOperator.build(scene, tol=0.0)
    with pytest.raises(ValueError, match="unknown option 'n_snapshots'"):
        ReducedOperator.build(scene, n_snapshots=3)


@pytest.mark.slow
def test_a_truncated_operator_is_an_earlier_greedy_step_and_stays_certified(rom, rng):
    same = rom.truncated()
    theta = _random_theta(rng, 1)[0]
    np.testing.assert_array_equal(same.predict(theta).displacement, rom.predict(theta).displacement)
    half = rom.truncated(size=rom.size // 2)
    full = rom.full_order.predict(theta)
    e_half = _relative(half.predict(theta).displacement, full.displacement)
    e_full = _relative(rom.predict(theta).displacement, full.displacement)
    assert e_full < e_half <= half.error_bound(theta).displacement
    few = rom.truncated(eim_terms=rom.n_terms // 2)
    assert few.n_terms == rom.n_terms // 2
    with pytest.raises(ValueError, match="not certified"):
        few.error_bound(theta)
    with pytest.raises(ValueError, match=r"`size` must be in \[1, "):
        rom.truncated(size=0)


@pytest.mark.slow
def test_other_displacement_points_reuse_the_basis(rom, rng, tmp_path):
    from bayesart.operators import FullOrderOperator

    theta = _random_theta(rng, 1)[0]
    ref = rom.predict(theta).displacement
    same = rom.at_displacement_points(rom.displacement_points)
    np.testing.assert_allclose(same.predict(theta).displacement, ref, rtol=1e-12,
                               atol=1e-12 * np.abs(ref).max())
    pts = rom.displacement_points[:12] * np.array([1.0, 1.0, 0.97])  # moved along the axis
    np.savetxt(tmp_path / "u.csv", pts / rom.scene.unit, delimiter=",")
    fom = FullOrderOperator(rom.scene.with_values(
        {"measurements.displacement_points_file": str(tmp_path / "u.csv")}))
    full = fom.predict(theta).displacement
    other = rom.at_displacement_points(pts)
    assert _relative(other.predict(theta).displacement, full) < 1e-4
    with pytest.raises(ValueError, match="not certified"):
        other.error_bound(theta)


@pytest.mark.slow
def test_the_greedy_batched_energy_bound_equals_the_online_bound(rom, rng):
    # two paths to the unit-load state's certified energy error: the greedy's bound over
    # a batch of parameters (one product with the Gram matrix) and error_bound's per theta
    from bayesart.reduced.bound import energy_bounds

    b = rom.basis
    arrays = {"A_base": b.A_base, "A_terms": b.A_terms, "f": b.f, "gram": b.gram}
    T = _random_theta(rng, 8)
    cs = [rom.coefficients(t) for t in T]
    C = np.array([np.concatenate([[1.0], c]) for c, _ in cs])
    P = np.array([p for _, p in cs])
    batched = energy_bounds(arrays, C, P[:, 0], P[:, 5], rom.G_0, b.eim_error)
    online = np.array([rom.error_bound(t).energy for t in T])
    # the bound is sqrt(w^T Gram w) of O(1) terms cancelling to bound^2 ~ 1e-9: a change of
    # summation order moves that square by a few eps, so the bound by ~ eps / bound
    eps = np.finfo(float).eps
    assert np.all(np.abs(batched - online) <= 10 * eps / online), (batched, online)
    assert np.all(online < 1e-3)


def test_the_error_bound_refuses_alpha_outside_the_eim_range(rom):
    lo, hi = rom.box["alpha"]
    rom.error_bound([8e6, hi])  # the range's edges are inside
    for alpha in (0.5 * lo, 2 * hi):
        with pytest.raises(ValueError, match=r"`theta\['alpha'\]` = .* outside .* the EIM"):
            rom.error_bound([8e6, alpha])
    b = rom.error_bound([8e6, 2.0])
    assert "sigma_u (Lanczos)" in b.estimated  # the output bounds are named estimators


@pytest.mark.slow
def test_a_new_point_set_reuses_the_basis_and_keeps_the_bound(rom, rng):
    """Other points and times: the cached basis is read there (no greedy), still certified."""
    scene = rom.scene.with_values({"measurements.seed": 11, "measurements.times": [0.1, 0.6],
                                   "measurements.velocity_points": 40,
                                   "measurements.displacement_points": 30})
    from bayesart.operators.protocol import check_box
    from bayesart.reduced.store import cache_paths

    # a point set new to this cache, whatever ran before
    box = check_box(rom.parameters, BOX)
    cache_paths(scene, rom.parameters, box, 1e-4, {})[1].unlink(missing_ok=True)
    moved = ReducedOperator.build(scene, tol=1e-4)
    assert moved.report.get("new_point_set") == 1.0 and "cached_load_s" not in moved.report
    assert moved.size == rom.size and np.array_equal(moved.basis.V, rom.basis.V)
    assert moved.n_velocity == 40 and moved.n_displacement == 30 and len(moved.times) == 2
    fom = moved.full_order
    for theta in _random_theta(rng, 2):
        full, red = fom.predict(theta), moved.predict(theta)
        bound = moved.error_bound(theta)
        assert _relative(red.displacement, full.displacement) <= bound.displacement
        assert _relative(red.velocity, full.velocity) <= bound.velocity
    # read back from the cache: the same operator
    again = ReducedOperator.build(scene, tol=1e-4)
    assert "cached_load_s" in again.report
    np.testing.assert_array_equal(again.predict([9e6, 3.0]).velocity,
                                  moved.predict([9e6, 3.0]).velocity)
    # the outputs at the build's own points, recomputed from the fields, are the build's
    from bayesart.reduced.structure import Structure, output_arrays

    b = rom.basis
    out = output_arrays(Structure(rom.full_order), b.V, b.flow_fields, b.mesh_motion)
    for k in ("Cu", "M", "v0", "disp_coef", "vel_coef"):
        np.testing.assert_allclose(out[k], getattr(b, k), rtol=1e-12,
                                   atol=1e-12 * np.abs(getattr(b, k)).max())
    assert out["sigma_u"] == pytest.approx(b.sigma_u, rel=1e-5)


@pytest.mark.slow
def test_a_box_inside_a_cached_box_reuses_that_operator(rom_gs):
    inner = ReducedOperator.build(rom_gs.scene, parameters=("G_s",), box={"G_s": (4e6, 1.2e7)},
                                  tol=1e-4)  # a coarser target than the cached 1e-5 as well
    cached = ReducedOperator.build(rom_gs.scene, parameters=("G_s",), tol=1e-5)  # the file's
    assert inner.report["cache_file"] == cached.report["cache_file"]
    assert inner.box == cached.box == rom_gs.box and inner.size == cached.size
    np.testing.assert_array_equal(inner.predict([7e6]).displacement,
                                  cached.predict([7e6]).displacement)
    # a finer target, or a box reaching outside, is not served by it
    from bayesart.reduced.store import covering_basis

    assert covering_basis(rom_gs.scene, ("G_s",), {"G_s": (4e6, 1.2e7)}, 1e-6, {}) is None
    assert covering_basis(rom_gs.scene, ("G_s",), {"G_s": (2e6, 1.2e7)}, 1e-4, {}) is None


@pytest.mark.slow
def test_the_displacement_series_is_the_prediction_between_the_points(rom, tmp_path):
    from xml.etree import ElementTree

    import meshio

    from bayesart.io.fields import displacement_field, write_displacement_series
    from bayesart.measure.locate import observation_matrix
    from bayesart.physics.solid import SolidModel

    model = SolidModel.from_scene(rom.scene)  # the free dofs, independently of io.fields
    C = observation_matrix(model.spaces.u, rom.displacement_points)
    for theta in ([4.0e6, 0.5], [1.2e7, 6.0]):
        # the field read at the measurement points is the operator's prediction there
        u = displacement_field(rom, theta, model.spaces)
        assert np.all(u[np.setdiff1d(np.arange(len(u)), model.free)] == 0)
        pred = rom.predict(theta).displacement
        at_points = (C @ u).reshape(pred.shape)
        assert np.max(np.abs(at_points - pred)) <= 1e-12 * np.max(np.abs(pred))
    pvd = write_displacement_series(tmp_path, rom, theta)
    sets = ElementTree.parse(pvd).getroot().findall("Collection/DataSet")
    assert [float(d.get("timestep")) for d in sets] == list(rom.times)
    last = meshio.read(tmp_path / sets[-1].get("file"))
    np.testing.assert_allclose(last.point_data["displacement"],
                               model.nodal_displacement(u[:, -1]).T, rtol=0, atol=1e-20)


@pytest.mark.slow
def test_krylov_snapshots_and_skipped_corrections_build_the_direct_basis(models_dir):
    # one greedy two ways: direct solves of every correction (the reference), and GMRES
    # from the basis's prediction with the corrections whose bound rules them out left
    # unsolved: the same greedy path (a skipped b_i could not have joined), vectors equal
    # to the Krylov tolerance
    from bayesart.operators import FullOrderOperator
    from bayesart.reduced.offline import build_offline

    # G_s free (no EIM: a short build), the flow's two corrections per snapshot
    op = FullOrderOperator(load_scene(models_dir / "coronary.toml", COARSE), parameters=("G_s",))
    box = {"G_s": BOX["G_s"]}
    ref = build_offline(op, box, 1e-6, n_train=8, snapshot_solver="direct",
                        skip_corrections=False)
    run = build_offline(op, box, 1e-6, n_train=8, snapshot_solver="krylov")
    assert ref.report["corrections_skipped"] == 0 and "krylov_solves" not in ref.report
    assert run.report["corrections_skipped"] > 0 and run.report["krylov_solves"] > 0
    np.testing.assert_array_equal(run.arrays["chosen_theta"], ref.arrays["chosen_theta"])
    assert run.arrays["V"].shape == ref.arrays["V"].shape
    # the same reduced unit-load state across the box (a vector's own error grows as the
    # part of its snapshot outside the basis shrinks, so compare what the span gives)
    G_0 = float(ref.arrays["G_0"])

    def reduced_state(arrays, G_s):
        A = arrays["A_base"] + (G_s - G_0) * arrays["A_terms"][0]
        return arrays["V"] @ np.linalg.solve(A, arrays["f"])

    for G_s in np.linspace(*box["G_s"], 7):
        a, a_ref = reduced_state(run.arrays, G_s), reduced_state(ref.arrays, G_s)
        assert np.abs(a - a_ref).max() < 1e-9 * np.abs(a_ref).max()
    # the bound from the Gram matrix cancels to about sqrt(eps) of its first value: two
    # builds whose vectors agree to 1e-9 give bounds that agree to that, not better (seen:
    # 1.36e-9 apart at 3.5e-7, 0.94 sqrt(eps) of the first value 0.097, with threaded
    # PARDISO's rounding; the earlier atol of 1e-8 of the first value was below it)
    history = ref.arrays["greedy_history"]
    np.testing.assert_allclose(run.arrays["greedy_history"], history, rtol=1e-7,
                               atol=2 * np.sqrt(np.finfo(float).eps) * history[0])
    with pytest.raises(ValueError, match=r"`snapshot_solver` must be one of \('krylov', "
                                         r"'direct'\), but got 'lu'"):
        build_offline(op, box, 1e-6, snapshot_solver="lu")
