"""Classical estimation: least squares, maximum likelihood, Cramér-Rao, synthetic data."""

import math

import numpy as np
import pytest

from bayesart.estimation import (
    Dataset,
    cramer_rao,
    estimate,
    noise_variances,
    performance,
    simulate,
    van_trees,
)
from bayesart.likelihood import GaussianMisfit
from bayesart.measure.dataset import add_noise
from bayesart.operators import Measurements
from bayesart.verification.linear import LinearOperator

NOISE = {"displacement": 0.04, "velocity": 0.25}
TRUTH = np.array([2.0, -1.0])


@pytest.fixture
def toy(rng):
    """Two parameters, 20 displacement and 30 velocity points, 4 times."""
    Gu = rng.standard_normal((20, 3, 4, 2))
    Gv = 0.5 * rng.standard_normal((30, 3, 4, 2))
    return LinearOperator(Gu, Gv, rng.standard_normal((20, 3, 4)), rng.standard_normal((30, 3, 4)),
                          parameters=("a", "b"), box={"a": (-10, 10), "b": (-10, 10)})


def _data(op, rng, noise=NOISE):
    return Dataset(add_noise(op.predict(TRUTH), noise, rng), dict(noise))


def test_least_squares_equal_the_closed_form(toy, rng):
    data = _data(toy, rng)
    w = (1 / NOISE["displacement"], 1 / NOISE["velocity"])
    exact = toy.generalized_least_squares(data.measurements, w)
    for method in ("ls-trust-region", "ls-nelder-mead"):
        est = estimate(toy, data, method=method)
        assert est.success, est.message
        np.testing.assert_allclose(est.x, exact, rtol=1e-7, atol=1e-8)
    crb = cramer_rao(toy, exact, NOISE)
    np.testing.assert_allclose(estimate(toy, data, "ls-trust-region").cov, crb.crlb, rtol=1e-10)


def test_mle_is_least_squares_weighted_by_its_own_residuals(toy, rng):
    data = _data(toy, rng)
    est = estimate(toy, data, method="mle")
    assert est.success, est.message
    pred = toy.predict(est.x)
    n = data.n_entries
    s2 = {k: float(np.sum((getattr(data.measurements, k) - getattr(pred, k)) ** 2)) / n[k]
          for k in n}
    np.testing.assert_allclose([est.noise[k] for k in n], [s2[k] for k in n], rtol=1e-12)
    fixed_point = toy.generalized_least_squares(
        data.measurements, (1 / s2["displacement"], 1 / s2["velocity"]))
    np.testing.assert_allclose(est.x, fixed_point, rtol=1e-8)
    # one modality: the MLE is ordinary least squares whatever the variance
    single = LinearOperator(toy.Gu, toy.Gv[:0], toy.bu, toy.bv[:0], parameters=toy.parameters,
                            box=toy.box)
    m = data.measurements
    one = Dataset(Measurements(m.times, m.displacement, m.velocity[:0], m.displacement_points,
                               m.velocity_points[:0]), dict(NOISE))
    ols = single.generalized_least_squares(one.measurements, (1.0, 0.0))
    for method in ("mle", "ls-trust-region", "ls-nelder-mead"):
        np.testing.assert_allclose(estimate(single, one, method=method).x, ols, rtol=1e-7)


@pytest.mark.slow
def test_empirical_covariance_matches_the_crlb(toy, rng):
    n = 2000
    clean = toy.predict(TRUTH)
    est = {"ls-trust-region": [], "mle": []}
    for _ in range(n):
        data = Dataset(add_noise(clean, NOISE, rng), dict(NOISE))
        for method in est:
            est[method].append(estimate(toy, data, method=method, x0=TRUTH).x)
    crb = cramer_rao(toy, TRUTH, NOISE)
    sd = crb.sd
    for method, x in est.items():
        x = np.array(x)
        cov = np.cov(x.T)
        # variance: relative standard error sqrt(2 / (n - 1)); 4 of them
        np.testing.assert_allclose(np.diag(cov), sd**2, rtol=4 * math.sqrt(2 / (n - 1)),
                                   err_msg=method)
        rho, rho0 = cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1]), crb.crlb[0, 1] / sd.prod()
        assert abs(rho - rho0) < 4 * (1 - rho0**2) / math.sqrt(n), method
        # unbiased: the mean within 4 standard errors
        assert np.all(np.abs(x.mean(axis=0) - TRUTH) < 4 * sd / math.sqrt(n)), method
        perf = performance(x, TRUTH, crb.crlb)
        np.testing.assert_allclose(perf.efficiency, 1.0, rtol=4 * math.sqrt(2 / (n - 1)))


def test_fisher_information_adds_over_modalities_and_reports_shares(toy):
    crb = cramer_rao(toy, TRUTH, NOISE)
    parts = crb.information_by_modality
    Gu, Gv = toy.Gu.reshape(-1, 2), toy.Gv.reshape(-1, 2)
    np.testing.assert_allclose(parts["displacement"], Gu.T @ Gu / NOISE["displacement"])
    np.testing.assert_allclose(crb.information, Gu.T @ Gu / 0.04 + Gv.T @ Gv / 0.25)
    np.testing.assert_allclose(crb.share["displacement"] + crb.share["velocity"], 1.0)
    fd = cramer_rao(toy, TRUTH, NOISE, step=1e-3)
    np.testing.assert_allclose(fd.information, crb.information, rtol=1e-8)
    # normal priors of sd 1 and 1/2 add their Fisher information diag(1, 4) to the
    # (constant) information of the linear model
    normal = {"a": {"kind": "normal", "mean": 2.0, "sd": 1.0},
              "b": {"kind": "normal", "mean": -1.0, "sd": 0.5}}
    vt = van_trees(toy, NOISE, normal, np.array([TRUTH, 2 * TRUTH]))
    np.testing.assert_allclose(vt.crlb, np.linalg.inv(crb.information + np.diag([1.0, 4.0])),
                               rtol=1e-10)


def test_van_trees_refuses_priors_whose_density_does_not_vanish_at_the_edge(toy):
    flat = {"a": {"kind": "normal", "mean": 0.0, "sd": 1.0},
            "b": {"kind": "uniform", "low": -10.0, "high": 10.0}}
    with pytest.raises(ValueError, match=r"vanishes on the boundary.*prior of `b` is uniform"):
        van_trees(toy, NOISE, flat, np.array([TRUTH]))


def test_van_trees_bounds_the_bayes_risk_of_the_posterior_mean(toy, rng):
    """Linear model, normal prior: the posterior mean attains the Van Trees bound exactly."""
    prior = {"a": {"kind": "normal", "mean": 1.0, "sd": 0.3},
             "b": {"kind": "normal", "mean": 0.0, "sd": 0.2}}
    big = {"displacement": 4.0, "velocity": 25.0}  # noise comparable to the prior
    vt = van_trees(toy, big, prior, np.array([TRUTH]))
    H = vt.information  # Fisher of the data plus the prior's: the posterior precision
    m0, P0 = np.array([1.0, 0.0]), np.diag([1 / 0.3**2, 1 / 0.2**2])
    Gu, Gv = toy.Gu.reshape(-1, 2), toy.Gv.reshape(-1, 2)
    err = []
    for _ in range(4000):
        theta = m0 + rng.standard_normal(2) * [0.3, 0.2]
        pred = toy.predict(theta)
        yu = pred.displacement.ravel() + 2.0 * rng.standard_normal(Gu.shape[0])
        yv = pred.velocity.ravel() + 5.0 * rng.standard_normal(Gv.shape[0])
        cu = toy.predict(np.zeros(2))
        b = (Gu.T @ (yu - cu.displacement.ravel()) / 4.0
             + Gv.T @ (yv - cu.velocity.ravel()) / 25.0 + P0 @ m0)
        err.append(np.linalg.solve(H, b) - theta)
    err = np.array(err)
    mse = np.mean(err[:, :, None] * err[:, None, :], axis=0)
    # 4000 draws: the variances to about sqrt(2 / 4000) = 2 %
    np.testing.assert_allclose(np.diag(mse), np.diag(vt.crlb), rtol=0.1)
    assert np.all(np.diag(mse) < 0.6 * np.array([0.3, 0.2]) ** 2)  # the data did inform


def test_a_parameter_without_information_is_reported_not_inverted(toy):
    Gu, Gv = toy.Gu.copy(), toy.Gv.copy()
    Gu[..., 1] = 0
    Gv[..., 1] = 0
    dead = LinearOperator(Gu, Gv, parameters=("G_s", "alpha"))
    crb = cramer_rao(dead, [8e6, 2.0], NOISE)
    assert not crb.identifiable and crb.crlb is None and crb.relative_crlb is None
    assert "no information on alpha" in crb.message and "G_s = G_0" in crb.message
    Gu[..., 1] = 2 * Gu[..., 0]
    Gv[..., 1] = 2 * Gv[..., 0]
    collinear = cramer_rao(LinearOperator(Gu, Gv, parameters=("a", "b")), TRUTH, NOISE)
    assert not collinear.identifiable and "singular" in collinear.message
    # the weakest direction (relative changes d theta_i / theta_i) leaves a + 2 b unchanged
    null = np.array([2.0, -1.0]) / TRUTH
    np.testing.assert_allclose(abs(collinear.weakest_direction @ null) / np.linalg.norm(null), 1,
                               rtol=1e-8)


def test_estimator_arguments_are_checked_before_any_work(toy, rng):
    data = _data(toy, rng)
    with pytest.raises(ValueError, match="`method` must be one of"):
        estimate(toy, data, method="bfgs")
    with pytest.raises(ValueError, match=r"`x0\['a'\]` = 20.0 is outside the box"):
        estimate(toy, data, x0=[20.0, 0.0])
    with pytest.raises(ValueError, match="`x0` must hold 2 finite values"):
        estimate(toy, data, x0=[1.0])
    with pytest.raises(ValueError, match="`weights` must be two finite numbers"):
        estimate(toy, data, weights=(1.0, -1.0))
    with pytest.raises(ValueError, match="`box` needs bounds for 'b'"):
        estimate(toy, data, box={"a": (0, 1)})
    with pytest.raises(ValueError, match="`grid` must be an integer >= 2"):
        estimate(toy, data, grid=1)


def test_snr_is_per_entry_and_noise_free_data_have_zero_variance(toy, rng):
    clean = toy.predict(TRUTH)
    noise = noise_variances(clean, {"displacement": 15.0, "velocity": math.inf})
    assert 10 * math.log10(np.mean(clean.displacement**2) / noise["displacement"]) == \
        pytest.approx(15.0, abs=1e-12)
    assert noise["velocity"] == 0.0
    noisy = add_noise(clean, noise, rng)
    np.testing.assert_array_equal(noisy.velocity, clean.velocity)
    r = noisy.displacement - clean.displacement
    assert np.var(r) == pytest.approx(noise["displacement"], rel=4 * math.sqrt(2 / r.size))


def test_datasets_round_trip_and_bad_files_are_named(toy, rng, tmp_path):
    clean = toy.predict(TRUTH)
    data = Dataset(add_noise(clean, NOISE, rng), dict(NOISE), {"G_s": 8e6, "alpha": 2.0},
                   {"displacement": 15.0, "velocity": 15.0}, "same", 3, clean)
    back = Dataset.load(data.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.measurements.velocity, data.measurements.velocity)
    np.testing.assert_array_equal(back.clean.displacement, clean.displacement)
    assert back.noise == data.noise and back.truth == data.truth and back.seed == 3
    m = data.measurements
    arrays = {"times": m.times, "displacement": m.displacement, "velocity": m.velocity,
              "displacement_points": m.displacement_points, "velocity_points": m.velocity_points}
    bad = dict(arrays, velocity=m.velocity.copy())
    bad["velocity"][4, 1, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **bad)
    with pytest.raises(ValueError, match=r"`velocity` .* non-finite value at index \(4, 1, 2\)"):
        Dataset.load(tmp_path / "nan.npz")
    np.savez(tmp_path / "shape.npz", **dict(arrays, displacement=m.displacement[:, :, :3]))
    with pytest.raises(ValueError, match=r"`displacement` .* must have shape \(20, 3, 4\)"):
        Dataset.load(tmp_path / "shape.npz")
    np.savez(tmp_path / "lack.npz", **{k: v for k, v in arrays.items() if k != "times"})
    with pytest.raises(ValueError, match="lacks the array 'times'"):
        Dataset.load(tmp_path / "lack.npz")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="cannot be read"):
        Dataset.load(tmp_path / "empty.npz")


# --- on the reduced operator of the coarse default scene ------------------------------------
@pytest.mark.slow
def test_fisher_information_from_the_jacobian_equals_finite_differences(rom):
    data = simulate(rom.scene, source="same", operator=rom, seed=1)
    for theta in ([8e6, 2.0], [1.2e7, 0.5]):
        analytic = cramer_rao(rom, theta, data.noise)
        fd = cramer_rao(rom, theta, data.noise, step=1e-5)
        np.testing.assert_allclose(fd.information, analytic.information, rtol=1e-5)
        assert analytic.identifiable


@pytest.mark.slow
def test_g_s_equal_to_g_0_is_named_unidentifiable(rom):
    data = simulate(rom.scene, source="same", operator=rom, seed=1)
    crb = cramer_rao(rom, [rom.G_0, 2.0], data.noise)
    assert not crb.identifiable and crb.crlb is None
    assert "G_s = G_0" in crb.message and "alpha" in crb.message


@pytest.mark.slow
def test_estimators_recover_the_truth_of_noise_free_reduced_data(rom):
    data = simulate(rom.scene, source="same", operator=rom, snr_db={"displacement": math.inf,
                                                                    "velocity": math.inf})
    truth = np.array([data.truth["G_s"], data.truth["alpha"]])
    for method in ("ls-trust-region", "ls-nelder-mead"):
        est = estimate(rom, data, method=method)
        assert est.success, est.message
        np.testing.assert_allclose(est.x, truth, rtol=1e-6, err_msg=method)


@pytest.mark.slow
def test_mle_is_efficient_and_both_optimizers_converge_on_the_reduced_operator(rom):
    """200 seeded trials at 40 dB (coarse scene, 60 + 60 points).

    At 15 dB the Cramér-Rao standard deviation of this scene is about 0.8 G_s (6.2e6 Pa
    at G_s = 8e6) and 3 alpha: the estimates sit on the prior box and the local bound
    does not describe them (efficiency 0.4 measured); at 30 dB the skewed tail toward
    narrow, very stiff spots gives efficiency 3-5. 40 dB is where the asymptotics hold.
    """
    truth = np.array([8e6, 2.0])
    clean = rom.predict(truth)
    snr = {"displacement": 40.0, "velocity": 40.0}
    x = {m: [] for m in ("mle", "ls-trust-region", "ls-nelder-mead")}
    converged = dict.fromkeys(x, 0)
    for seed in range(200):
        data = simulate(rom.scene, source="same", operator=rom, seed=seed, clean=clean,
                        snr_db=snr)
        for method in x:
            est = estimate(rom, data, method=method)
            x[method].append(est.x)
            converged[method] += est.success
    crb = cramer_rao(rom, truth, data.noise)
    assert crb.identifiable
    for method in x:
        assert converged[method] >= 198, (method, converged[method])
    perf = performance(np.array(x["mle"]), truth, crb.crlb)
    assert np.all((perf.efficiency >= 0.8) & (perf.efficiency <= 1.3)), perf.efficiency
    assert np.all(np.abs(perf.bias_in_sd) < 0.2), perf.bias_in_sd
    # the optimizers find the same minimum of the same cost
    np.testing.assert_allclose(np.array(x["ls-nelder-mead"]), np.array(x["ls-trust-region"]),
                               rtol=1e-4)


@pytest.mark.slow
def test_tiny_misfits_keep_their_digits(rom):
    """Near noise-free data the projected misfit would cancel; it must equal the direct sum."""
    truth = np.array([8e6, 2.0])
    data = rom.predict(truth)
    for rel in (1e-3, 1e-6, 1e-9):
        theta = truth * (1 + rel)
        pred = rom.predict(theta)
        direct = [float(np.sum((getattr(data, k) - getattr(pred, k)) ** 2))
                  for k in ("displacement", "velocity")]
        misfit = GaussianMisfit(rom, data)
        np.testing.assert_allclose(misfit.sum(theta), direct, rtol=1e-6)
        batch = misfit.weighted(theta[None], (2.0, 3.0))
        np.testing.assert_allclose(batch, 2 * direct[0] + 3 * direct[1], rtol=1e-6)
