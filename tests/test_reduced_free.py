"""The reduced operator with more free parameters: the healthy wall's G_0, the spot's centre."""

import math
import warnings

import numpy as np
import pytest
from conftest import COARSE

from bayesart import load_scene
from bayesart.likelihood import GaussianMisfit
from bayesart.reduced import ReducedOperator
from bayesart.reduced.coefficients import field_values

WINDOW = {"G_s": (4e6, 1.2e7), "alpha": (1.0, 3.0), "z0": (6.2, 6.8), "phi0": (-0.2, 0.2),
          "G_0": (4e6, 8e6)}


def _relative(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def _draws(rng, names, n):
    cols = []
    for k in names:
        lo, hi = WINDOW[k]
        cols.append(np.exp(rng.uniform(np.log(lo), np.log(hi), n)) if k == "alpha"
                    else rng.uniform(lo, hi, n))
    return np.column_stack(cols)


def _build(models_dir, names, tol=1e-4, **options):
    scene = load_scene(models_dir / "coronary.toml", {**COARSE, "measurements.velocity_points": 0})
    return ReducedOperator.build(scene, parameters=names, box={k: WINDOW[k] for k in names},
                                 tol=tol, **options)


@pytest.fixture(scope="module")
def rom_g0(models_dir):
    """The spot and the healthy wall's modulus free: G_0 is one more exact term."""
    return _build(models_dir, ("G_s", "alpha", "G_0"))


@pytest.fixture(scope="module")
def rom_moving(models_dir):
    """The spot's centre free over a small window, alpha fixed (an EIM over z0, phi0)."""
    return _build(models_dir, ("G_s", "z0", "phi0"), tol=1e-3, max_size=40)


def _check_against_full_order(rom, rng, n=5):
    fom = rom.full_order
    for theta in _draws(rng, rom.parameters, n):
        full, red = fom.predict(theta), rom.predict(theta)
        eu = _relative(red.displacement, full.displacement)
        bound = rom.error_bound(theta)
        assert eu <= bound.displacement, (theta, eu, bound.displacement)
        assert eu < 1e-3, (theta, eu)


def _check_jacobian(rom, rng):
    theta = _draws(rng, rom.parameters, 1)[0]
    Ju, _ = rom.jacobian(theta)
    for j, name in enumerate(rom.parameters):  # central differences of the reduced prediction
        h = 1e-5 * (WINDOW[name][1] - WINDOW[name][0])
        up, down = theta.copy(), theta.copy()
        up[j] += h
        down[j] -= h
        fd = (rom.predict(up).displacement - rom.predict(down).displacement) / (2 * h)
        assert _relative(Ju[..., j], fd) < 1e-5, name


@pytest.mark.slow
def test_a_free_healthy_modulus_is_exact_and_certified(rom_g0, rng):
    assert rom_g0.n_terms == rom_g0.report["eim_terms"] + 1  # the wall's own term
    _check_against_full_order(rom_g0, rng)
    _check_jacobian(rom_g0, rng)
    # G_s = G_0: a healthy wall, whatever the spot's width
    a = rom_g0.predict([5e6, 1.0, 5e6]).displacement
    b = rom_g0.predict([5e6, 3.0, 5e6]).displacement
    assert _relative(a, b) < 1e-10


@pytest.mark.slow
def test_a_moving_spot_is_certified_over_its_window(rom_moving, rng):
    _check_against_full_order(rom_moving, rng)
    _check_jacobian(rom_moving, rng)
    twin = ReducedOperator(rom_moving.scene, rom_moving.parameters, rom_moving.basis,
                           backend="numpy")
    T = _draws(rng, rom_moving.parameters, 6)
    np.testing.assert_allclose(rom_moving.coefficients_batch(T), twin.coefficients_batch(T),
                               rtol=1e-12, atol=1e-12 * 1e7)
    for theta in T[:2]:
        a, b = rom_moving.predict(theta).displacement, twin.predict(theta).displacement
        assert _relative(a, b) < 1e-12
    # the compiled misfit sums the terms folded into the field's values at the magic points
    # (B^-T A), the NumPy twin the EIM coefficients times the terms: the same systems
    k, P = rom_moving.kernels, rom_moving.rows(T)
    V_fold = field_values(P, k.x, k.wall_term) @ k.G_packed
    V = k.coefficients_batch(P) @ k.A_packed
    assert np.abs(V_fold - V).max() <= 1e-13 * np.abs(V).max()
    data = rom_moving.predict(T[0])
    noise = {"displacement": 1e-2 * np.mean(data.displacement**2), "velocity": 1.0}
    np.testing.assert_allclose(GaussianMisfit(rom_moving, data).log_likelihood(T[1:], noise),
                               GaussianMisfit(twin, data).log_likelihood(T[1:], noise),
                               rtol=1e-11)
    with pytest.raises(ValueError, match=r"`theta\['z0'\]` = .* outside"):
        rom_moving.error_bound([8e6, 7.5, 0.0])
    # the box is the build's, not the span of its Sobol training set (which stops short of
    # it): the box's corner is certified, and a search may start there
    assert rom_moving.box == {k: WINDOW[k] for k in rom_moving.parameters}
    corner = np.array([WINDOW[k][1] for k in rom_moving.parameters])
    assert rom_moving.error_bound(corner).displacement > 0
    full, red = rom_moving.full_order.predict(corner), rom_moving.predict(corner)
    assert _relative(red.displacement, full.displacement) <= rom_moving.error_bound(corner).displacement


@pytest.mark.slow
def test_the_centres_posterior_is_drawn_on_the_unrolled_wall(rom_moving, tmp_path):
    # data from the reduced operator itself at 30 dB: the posterior of the centre covers
    # the truth, centre.png shows its draws around the truth's star on the unrolled wall,
    # and the stiffness profile runs through the posterior's mean centre
    from bayesart.measure.dataset import Dataset, add_noise, noise_variances
    from bayesart.posterior import Priors, sample_posterior
    from bayesart.posterior.tree import inference_tree
    from bayesart.reports import posterior_plots as plots

    rng = np.random.default_rng(3)
    truth = np.array([9e6, 6.55, 0.08])
    clean = rom_moving.predict(truth)
    noise = noise_variances(clean, {"displacement": 30.0, "velocity": 30.0})
    data = Dataset(add_noise(clean, noise, rng), noise,
                   truth=dict(zip(rom_moving.parameters, truth, strict=True)))
    priors = Priors({k: {"kind": "uniform", "low": WINDOW[k][0], "high": WINDOW[k][1]}
                     for k in rom_moving.parameters})
    with warnings.catch_warnings():  # tau's 1 % settling may need more steps: r_hat below
        warnings.filterwarnings("ignore", "the chain did not converge")
        post = sample_posterior(rom_moving, data, priors, n_walkers=16, max_steps=4000,
                                check_every=1000, seed=2)
    assert max(post.diagnostics()["r_hat"].values()) <= 1.01
    for p, x in zip(rom_moving.parameters, truth, strict=True):
        a, b = post.interval(0.99, "eti")[p]
        assert a <= x <= b, (p, a, x, b)
    tree = inference_tree(post, rom_moving, data, draws=20, prior_draws=20)
    files = plots.run_figures(tmp_path, rom_moving.scene, post, tree)
    assert tmp_path / "centre.png" in files and (tmp_path / "centre.png").stat().st_size > 5000
    fig = plots.centre_figure(rom_moving.scene, post, tree)
    whole, close = fig.axes[:2]
    assert whole.get_xlabel() == "angle around the axis [deg]"
    assert whole.get_ylabel() == "axial position z [mm]"
    star = [c for c in close.collections if c.get_label() == "truth"][0].get_offsets()[0]
    assert np.asarray(star).tolist() == pytest.approx([np.degrees(0.08), 6.55])
    pts = [c for c in whole.collections if c.get_label() == "displacement points"][0]
    assert len(pts.get_offsets()) == len(data.observed.displacement_points)
    drawn = np.asarray([c for c in close.collections
                        if c.get_label() == "posterior draws"][0].get_offsets())
    assert np.allclose(np.sort(drawn[:, 1]), np.sort(post.draws[:, 1]))
    x0 = np.mean(np.exp(1j * post.draws[:, 2]))
    prof = plots.stiffness_profile_figure(rom_moving.scene, post)
    assert f"y = {1.5 * np.sin(np.angle(x0)):g}" in prof.axes[0].get_xlabel()


def test_tile_boxes_split_the_box_evenly_and_name_bad_counts():
    from bayesart.reduced.tiles import tile_boxes

    box = {"G_s": (4e6, 1.2e7), "alpha": (1.0, 4.0), "z0": (5.5, 7.5)}
    tiles = tile_boxes(box, {"z0": 2, "alpha": 2})
    assert len(tiles) == 4 and all(t["G_s"] == box["G_s"] for t in tiles)
    assert [t["alpha"] for t in tiles[::2]] == [(1.0, 2.0), (2.0, 4.0)]  # even in log alpha
    assert [t["z0"] for t in tiles[:2]] == [(5.5, 6.5), (6.5, 7.5)]  # the last varies fastest
    # edges as written, not as the floating-point arithmetic leaves them
    assert [t["z0"] for t in tile_boxes({"z0": (6.2, 7.4)}, {"z0": 2})] == [(6.2, 6.8), (6.8, 7.4)]
    assert [t["phi0"] for t in tile_boxes({"phi0": (-0.3, 0.3)}, {"phi0": 3})] == [
        (-0.3, -0.1), (-0.1, 0.1), (0.1, 0.3)]
    with pytest.raises(ValueError, match=r"`tiles` names 'phi0', which is not a free"):
        tile_boxes(box, {"phi0": 2})
    with pytest.raises(ValueError, match=r"`tiles\['z0'\]` must be an integer >= 1, but got 0"):
        tile_boxes(box, {"z0": 0})


def test_an_angle_a_turn_away_goes_to_the_tile_of_its_own_angle():
    from bayesart.reduced.tiles import _edges, _tile_index

    names = ("G_s", "phi0")
    edges = [_edges("G_s", 4e6, 1.2e7, 1), _edges("phi0", -0.4, 0.4, 2)]
    T = np.array([[5e6, -0.3], [5e6, 0.3], [5e6, 0.0], [5e6, 0.4]])
    tile = _tile_index(edges, T, names)
    assert tile.tolist() == [0, 1, 1, 1]  # the edge to the tile above; the top end inside
    for turns in (-2, -1, 1, 3):  # the same angles a whole number of turns away
        shifted = T + [0.0, 2 * np.pi * turns]
        assert _tile_index(edges, shifted, names).tolist() == tile.tolist(), turns
    # just outside the window stays outside, on its own side (not wrapped to the far end)
    assert _tile_index(edges, np.array([[5e6, -0.45], [5e6, 0.45]]), names).tolist() == [0, 1]


def test_dynesty_wraps_an_angle_only_when_its_prior_is_one_turn():
    from bayesart.posterior import Normal, Priors, Uniform
    from bayesart.posterior.nested import periodic_coordinates

    names = ("G_s", "phi0")
    base = {"G_s": Uniform(4e6, 1.2e7)}
    whole = Priors({**base, "phi0": Uniform(-np.pi, np.pi)})
    assert periodic_coordinates(whole, names) == [1]
    for other in (Uniform(-0.4, 0.4), Uniform(-4.0, 4.0), Normal(0.0, 1.0)):
        assert periodic_coordinates(Priors({**base, "phi0": other}), names) == [], other


# the fixture's box and build as plan text: a plan with them reads its two tiles from the cache
TILED_PRIORS = ('[parameters]\nG_s = {kind = "uniform", low = 4e6, high = 1.2e7}\n'
                'z0 = {kind = "uniform", low = 6.2, high = 7.4}\n'
                'phi0 = {kind = "uniform", low = -0.2, high = 0.2}\n')
TILED_REDUCED = '[reduced]\ntol = 1e-3\nmax_size = 40\ntiles_z0 = 2\n'


@pytest.fixture(scope="module")
def tiled(models_dir, rom_moving):
    """Two tiles along z0: the first is rom_moving's window (read from the cache)."""
    from bayesart.reduced.tiles import TiledOperator

    scene = load_scene(models_dir / "coronary.toml", {**COARSE, "measurements.velocity_points": 0})
    box = {"G_s": WINDOW["G_s"], "z0": (6.2, 7.4), "phi0": WINDOW["phi0"]}
    return TiledOperator.build(scene, ("G_s", "z0", "phi0"), box, {"z0": 2}, tol=1e-3,
                               max_size=40)


@pytest.mark.slow
def test_a_tiled_operator_serves_each_theta_by_its_tile(tiled, rom_moving, rng):
    from bayesart.likelihood import GaussianMisfit
    from bayesart.measure.dataset import add_noise, noise_variances

    first, second = tiled.tiles
    assert np.array_equal(first.basis.V, rom_moving.basis.V)  # the same build, cached
    assert second.box["z0"] == (6.8, 7.4) and tiled.box["z0"] == (6.2, 7.4)
    T = np.column_stack([rng.uniform(4e6, 1.2e7, 8), rng.uniform(6.2, 7.4, 8),
                         rng.uniform(-0.2, 0.2, 8)])
    T[0, 1], T[1, 1] = 6.8, 7.4  # the edge goes to the tile above it; the top stays inside
    tile = tiled.tile_of(T)
    assert tile.tolist() == (T[:, 1] >= 6.8).astype(int).tolist()
    for t, theta in zip(tile, T, strict=True):
        np.testing.assert_array_equal(tiled.predict(theta).displacement,
                                      tiled.tiles[t].predict(theta).displacement)
    # the batched projected misfit over rows of both tiles is the sum of squared residuals
    clean = tiled.predict([8e6, 6.9, 0.05])
    noise = noise_variances(clean, {"displacement": 30.0, "velocity": 30.0})
    misfit = GaussianMisfit(tiled, add_noise(clean, noise, rng))
    plain = np.array([np.sum((misfit.yu - misfit.Su @ np.ravel(tiled.predict(t).displacement))**2)
                      for t in T])
    np.testing.assert_allclose(misfit.sums(T)[:, 0], plain, rtol=1e-8)
    # the second tile is certified against the full order over its own box
    theta = np.array([1.1e7, 7.3, -0.15])
    full, red = second.full_order.predict(theta), tiled.predict(theta)
    assert _relative(red.displacement, full.displacement) <= tiled.error_bound(theta).displacement
    with pytest.raises(ValueError, match=r"`theta\['z0'\]` = 7.5 lies outside \[6.2, 7.4\]"):
        tiled.error_bound([8e6, 7.5, 0.0])
    # on the edge the two tiles' predictions differ by at most the sum of their bounds (both
    # are within their own bound of the full order there)
    for edge in ([9e6, 6.8, 0.1], [5e6, 6.8, -0.18]):
        jump = _relative(first.predict(edge).displacement, second.predict(edge).displacement)
        assert 0 < jump <= (first.error_bound(edge).displacement
                            + second.error_bound(edge).displacement)
    report = tiled.report  # the tiles' builds summed
    assert report["greedy_steps"] == sum(t.report["greedy_steps"] for t in tiled.tiles)


@pytest.mark.slow
def test_a_posterior_plan_runs_on_tiles(tiled, models_dir, tmp_path):
    # the plan's tiles are the fixture's (one cache): the run builds nothing, samples over
    # both tiles, and writes its fields through the tile of the posterior mean
    import json

    from bayesart.plan import load_plan
    from bayesart.run import run_plan

    plan = tmp_path / "tiled.toml"
    plan.write_text(
        '[plan]\nname = "tiled"\nkind = "posterior"\n' + TILED_PRIORS
        + '[data]\nsource = "same"\nseed = 3\nsnr_db_displacement = 30.0\n'
        '[noise]\ntreatment = "known"\n[estimators]\nmethods = ["ls-trust-region"]\n'
        '[sampler]\nwalkers = 16\nmax_steps = 3000\n' + TILED_REDUCED)
    scene = load_scene(models_dir / "coronary.toml", {**COARSE, "measurements.velocity_points": 0})
    lines = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "the chain did not converge")
        done = run_plan(scene.with_values({"wall.shear_modulus.center": [1.5, 0.0, 6.81]}),
                        load_plan(plan), tmp_path / "out", say=lines.append)
    assert any("reduced operator: 2 tiles, basis up to" in s and "loaded from the cache" in s
               for s in lines), lines
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["reduced_operator"]["tiles"] == {"z0": 2}
    assert summary["reduced_operator"]["basis_sizes"] == [t.size for t in tiled.tiles]
    assert all(done.summary["truth_inside_95"][p]["eti"] for p in ("G_s", "z0", "phi0"))
    # the truth 0.01 mm above the tiles' edge: the Laplace approximation's mode and
    # curvature are one tile's (differenced across the edge, its jump would add to them)
    lap = summary["laplace"]
    ratios = {p: lap["difference"][p]["sd_ratio"] for p in ("G_s", "z0", "phi0")}
    print("Laplace sd / posterior sd by the tiles' edge:", ratios, lap.get("message"))
    assert all(abs(r - 1) <= 0.2 for r in ratios.values()), ratios
    assert (tmp_path / "out" / "displacement.pvd").is_file()
    assert (tmp_path / "out" / "centre.png").is_file()
    from bayesart.runs import load_run

    draws = load_run(tmp_path / "out").posterior.draws  # a truth by the edge: both tiles
    assert set(np.unique(tiled.tile_of(draws)).tolist()) == {0, 1}


@pytest.mark.slow
def test_a_calibration_plan_runs_on_tiles(tiled, models_dir, tmp_path):
    # simulation-based calibration on the fixture's two tiles (one cache, nothing built): the
    # truths drawn over the whole box, so the datasets come from both tiles
    import csv
    import json

    from bayesart.plan import load_plan
    from bayesart.run import run_plan

    plan = tmp_path / "sbc.toml"
    plan.write_text(
        '[plan]\nname = "sbc"\nkind = "calibration"\n' + TILED_PRIORS
        + '[noise]\ntreatment = "known"\n'
        '[calibration]\nsnr_db = [30.0]\ndatasets = 8\nsource = "same"\n'
        'error_models = ["none"]\nposterior = "sampler"\nprobabilities = [0.9]\n'
        '[sampler]\nwalkers = 16\nmax_steps = 600\ncheck_every = 300\n' + TILED_REDUCED)
    scene = load_scene(models_dir / "coronary.toml", {**COARSE, "measurements.velocity_points": 0})
    lines = []
    run_plan(scene, load_plan(plan), tmp_path / "out", say=lines.append)
    assert any("reduced operator: 2 tiles, basis up to" in s for s in lines), lines
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["reduced_operator"] == {"basis_size": tiled.size, "tiles": {"z0": 2},
                                           "basis_sizes": [t.size for t in tiled.tiles]}
    with open(tmp_path / "out" / "calibration.csv") as f:
        rows = list(csv.DictReader(f))
    truths = np.array([[float(r[f"{p}_truth"]) for p in ("G_s", "z0", "phi0")] for r in rows])
    assert len(rows) == 8 and set(tiled.tile_of(truths).tolist()) == {0, 1}
    for r in rows:  # the 90 % interval holds the truth when its rank is inside [0.05, 0.95]
        for p in ("G_s", "z0", "phi0"):  # (away from the ends, where draws' quantiles round)
            F, covered = float(r[f"{p}_rank"]), r[f"{p}_covered_0.9"] == "True"
            if 0.06 < F < 0.94 or F < 0.04 or F > 0.96:
                assert covered == (0.06 < F < 0.94), (p, F, covered)


def test_a_bound_and_a_design_with_the_centre_free_at_phi0_zero(rom_moving):
    # the default centre gives phi0 = 0 exactly: steps and scales relative to |phi0| were 0
    from bayesart.design import design_points
    from bayesart.estimation import cramer_rao
    from bayesart.measure.dataset import noise_variances

    theta = np.array([8e6, 6.5, 0.0])
    assert rom_moving.scene.parameter_values["phi0"] == 0.0
    snr = {"displacement": 30.0, "velocity": math.inf}
    noise = noise_variances(rom_moving.predict(theta), snr)
    reduced = cramer_rao(rom_moving, theta, noise)  # the reduced operator's own Jacobian
    full = cramer_rao(rom_moving.full_order, theta, noise, step=1e-4)  # differences of solves
    differenced = cramer_rao(rom_moving, theta, noise, step=1e-4)
    assert reduced.identifiable and full.identifiable, full.message
    sd = np.sqrt(np.diag(reduced.crlb))
    print("Cramér-Rao sd, reduced", sd, "full-order", np.sqrt(np.diag(full.crlb)))
    # the same operator, differenced with steps of 1e-4 of each scale, and its own Jacobian
    np.testing.assert_allclose(differenced.crlb / np.outer(sd, sd),
                               reduced.crlb / np.outer(sd, sd), atol=1e-6)
    # against the full-order model's differences: as close as this fixture's reduced
    # operator (tol 1e-3) is to it, -0.2, 2.6 and 0.7 % in the three sds (at the default
    # tol 1e-6, built in 469 s over this window, 1.4e-6, 5.7e-5 and 7.8e-6)
    np.testing.assert_allclose(np.sqrt(np.diag(full.crlb)), sd, rtol=0.05)
    # designs at the default centre: D (unit-free), A and c on the angle, sds relative to
    # one radian and one length unit for the centre
    for criterion, target in (("D", None), ("A", None), ("c", "phi0")):
        d = design_points(rom_moving, 12, snr, theta=theta, criterion=criterion,
                          target=target, n_random=5)
        assert d.design.value >= d.random_value.max() and np.all(np.isfinite(d.sd))
    np.testing.assert_allclose(d.sd[1:], np.sqrt(np.diag(cramer_rao(
        rom_moving.observing(displacement=d.design.chosen), theta, noise).crlb))[1:],
        rtol=1e-8)


@pytest.mark.slow
def test_the_laplace_approximation_on_a_tiles_edge_is_that_tiles(tiled):
    # noise-free data of the upper tile at a theta on the edge (z0 = 6.8): the tiled
    # density's mode is there, and across the edge it jumps to the lower tile's density.
    # Differenced across the jump, the curvature in z0 was not the density's; the Laplace
    # approximation is the upper tile's own, whose density is smooth across the edge
    import math

    from bayesart.estimation import Dataset
    from bayesart.measure.dataset import noise_variances
    from bayesart.posterior import Priors, laplace
    from bayesart.posterior.priors import prior_from_dict

    first, second = tiled.tiles
    truth = np.array([8e6, 6.8, 0.05])
    assert tiled.tile_of(truth[None])[0] == 1
    clean = second.predict(truth)
    noise = noise_variances(clean, {"displacement": 30.0, "velocity": math.inf})
    data = Dataset(clean, noise)
    priors = Priors({"G_s": prior_from_dict("G_s", {"kind": "uniform", "low": 4e6, "high": 1.2e7}),
                     "z0": prior_from_dict("z0", {"kind": "uniform", "low": 6.2, "high": 7.4}),
                     "phi0": prior_from_dict("phi0", {"kind": "uniform", "low": -0.2,
                                                      "high": 0.2})})
    own = laplace(second, data, priors, start=truth)
    lap = laplace(tiled, data, priors, start=truth)
    print("Laplace sd, tiled", lap.sd, "the upper tile's", own.sd)
    np.testing.assert_allclose(own.mode, truth, rtol=1e-6)
    np.testing.assert_allclose(lap.sd, own.sd, rtol=1e-3)
