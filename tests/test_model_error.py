import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from bayesart import Priors
from bayesart.likelihood import GaussianMisfit, ModelError, approximation_error
from bayesart.measure.dataset import Dataset, add_noise
from bayesart.measure.measurements import Measurements
from bayesart.measure.observation import Observation
from bayesart.verification.linear import LinearOperator

NOISE = {"displacement": 0.04, "velocity": 0.09}


def _ops(rng, shift=0.3):
    """A linear model and a reference that differs from it (its design and offset)."""
    Gu, Gv = rng.standard_normal((10, 3, 2, 2)), 0.5 * rng.standard_normal((6, 3, 2, 2))
    model = LinearOperator(Gu, Gv, parameters=("G_s", "alpha"))
    ref = LinearOperator(Gu * (1 + shift * rng.standard_normal(Gu.shape)),
                         Gv * (1 + shift * rng.standard_normal(Gv.shape)),
                         shift * rng.standard_normal(Gu.shape[:3]),
                         shift * rng.standard_normal(Gv.shape[:3]), parameters=("G_s", "alpha"))
    return model, ref


def _dataset(op, theta, rng, error=None, drop=True):
    """Noisy data with per-entry sds (and, with ``drop``, a few missing entries)."""
    clean = op.predict(theta)
    y = add_noise(clean, NOISE, rng)
    u, v = np.array(y.displacement), np.array(y.velocity)
    if drop:
        u[0, 1, 0] = v[2, 0, 1] = np.nan
    data = Measurements(y.times, u, v, y.displacement_points, y.velocity_points)
    sigma = {m: np.sqrt(NOISE[m]) * rng.uniform(0.7, 1.4, np.shape(getattr(data, m)))
             for m in NOISE}
    obs = Observation.entries(data, sigma)
    ref = {m: obs.rows(m).reference_variance for m in NOISE}
    return Dataset(data, ref, observation=obs, model_error=error)


def test_the_error_model_is_the_mean_and_covariance_of_the_draws(rng):
    E = {"displacement": rng.standard_normal((9, 30)) + 2.0,
         "velocity": rng.standard_normal((9, 12)) @ rng.standard_normal((12, 12))}
    full = ModelError.from_discrepancies(E, energy=1.0)
    for m, e in E.items():
        np.testing.assert_allclose(full.mean[m], e.mean(axis=0), rtol=1e-13)
        U, lam = full.basis[m], full.variances[m]
        assert U.shape[1] == 8  # nine draws span eight directions
        np.testing.assert_allclose(U.T @ U, np.eye(8), atol=1e-12)
        np.testing.assert_allclose(U * lam @ U.T, np.cov(e.T), atol=1e-12)
    cut = ModelError.from_discrepancies(E, energy=0.8)
    for m in E:
        lam = full.variances[m]
        q = len(cut.variances[m])  # the fewest leading eigenpairs that hold 80 %
        assert lam[:q].sum() >= 0.8 * lam.sum() > lam[:q - 1].sum()
        assert cut.energy[m] == pytest.approx(lam[:q].sum() / lam.sum())
    with pytest.raises(ValueError, match=r"`energy` must be in \(0, 1\], but got 0"):
        ModelError.from_discrepancies(E, energy=0)


def test_the_whitened_misfit_is_the_error_inclusive_gaussian(rng, tmp_path):
    # log N(y; S (a + e_bar), diag(sigma_k^2) + S C_e S^T), per modality, against the dense
    # density; on the projected path (the linear operator projects) and the residuals' path
    model, ref = _ops(rng)
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (7, 2)), energy=1.0)
    data = _dataset(ref, np.array([1.2, 1.8]), rng, error)
    misfit = GaussianMisfit.of(model, data)
    T = rng.normal([1.0, 2.0], 0.5, (4, 2))
    got = misfit.log_likelihood(T, data.noise)
    for i, t in enumerate(T):
        pred = model.predict(t)
        want = 0.0
        for m in NOISE:
            rows = data.observed.rows(m)
            S = rows.matrix.toarray()
            C = np.diag(rows.sigma**2) + S @ (error.basis[m] * error.variances[m]
                                               @ error.basis[m].T) @ S.T
            mean = S @ (np.asarray(getattr(pred, m)).ravel() + error.mean[m])
            want += stats.multivariate_normal(mean, C).logpdf(rows.value)
        assert got[i] == pytest.approx(want, rel=1e-11, abs=1e-9)
        ru, rv = misfit.residuals(t)  # the residuals' path equals the projected sums
        np.testing.assert_allclose([ru @ ru, rv @ rv], misfit.sums(t[None])[0], rtol=1e-10)
    error.save(tmp_path / "e.npz")
    back = ModelError.load(tmp_path / "e.npz")
    assert back.summary() == error.summary()
    np.testing.assert_array_equal(back.basis["velocity"], error.basis["velocity"])


def test_the_bound_of_the_error_inclusive_model_is_its_inverse_fisher(rng):
    from bayesart.estimation.crlb import cramer_rao

    model, ref = _ops(rng)
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (7, 2)), energy=1.0)
    data = _dataset(ref, np.array([1.2, 1.8]), rng, error, drop=False)
    rows = error.on(data.observed, data.noise)
    crb = cramer_rao(model, [1.2, 1.8], data.noise, observation=data.observed, error=rows)
    F = 0
    for m, G in (("displacement", model.Gu), ("velocity", model.Gv)):
        r = data.observed.rows(m)
        S = r.matrix.toarray()
        C = np.diag(r.sigma**2) + S @ (error.basis[m] * error.variances[m] @ error.basis[m].T) @ S.T
        J = S @ G.reshape(-1, 2)
        F = F + J.T @ np.linalg.solve(C, J)
    np.testing.assert_allclose(crb.crlb, np.linalg.inv(F), rtol=1e-9)
    plain = cramer_rao(model, [1.2, 1.8], data.noise, observation=data.observed)
    assert np.all(np.diag(crb.crlb) > np.diag(plain.crlb))  # the model's error costs information


def test_an_error_model_needs_known_noise_and_least_squares(rng):
    from bayesart.estimation import estimate
    from bayesart.posterior.density import LogPosterior

    model, ref = _ops(rng)
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (5, 2)))
    data = _dataset(ref, np.array([1.2, 1.8]), rng, error)
    priors = Priors({"G_s": {"kind": "normal", "mean": 1.0, "sd": 1.0},
                     "alpha": {"kind": "normal", "mean": 2.0, "sd": 1.0}})
    with pytest.raises(ValueError, match="`noise` must be 'known', but got 'marginal'"):
        LogPosterior(model, data, priors, noise="marginal")
    with pytest.raises(ValueError, match="method 'mle' estimates the noise"):
        estimate(model, data, method="mle", x0=[1.0, 2.0], box={"G_s": (-5, 5),
                                                              "alpha": (-5, 5)})
    unknown = Dataset(data.measurements, {m: math.nan for m in NOISE}, model_error=error)
    with pytest.raises(ValueError, match=r"needs a known noise: `noise\['displacement'\]`"):
        GaussianMisfit.of(model, unknown)


def test_the_error_model_restores_the_calibration_of_a_misspecified_model(rng):
    # data from a reference whose design and offset differ by 30 %, truths from the prior,
    # 200 grid posteriors: the plain posterior's 90 % intervals hold the truth 19 % and 2 %
    # of the time and its ranks are far from uniform; with the approximation error from
    # 200 prior draws (rank 2: the discrepancy is affine in theta) 91 and 91.5 %, uniform
    # ranks (seen: p 0.97 and 0.23; 0.88-0.915 and p >= 0.23 on two other seeds). The
    # binomial sd of 90 % over 200 datasets is 2.1 %.
    from bayesart.posterior.calibration import grid_calibration

    model, ref = _ops(rng)
    priors = Priors({"G_s": {"kind": "normal", "mean": 1.0, "sd": 1.0},
                     "alpha": {"kind": "normal", "mean": 2.0, "sd": 1.0}})
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (200, 2)))
    assert error.summary()["rank"] == {"displacement": 2, "velocity": 2}

    def data(e):
        return lambda theta, i: Dataset(add_noise(ref.predict(theta), NOISE,
                                                  np.random.default_rng([4, i])), dict(NOISE),
                                        model_error=e)

    plain = grid_calibration(model, priors, data(None), n_datasets=200, seed=5)
    fixed = grid_calibration(model, priors, data(error), n_datasets=200, seed=5)
    assert np.all(plain.coverage < 0.5) and np.all(plain.rank_pvalue < 1e-6), plain
    assert np.all(np.abs(fixed.coverage - 0.9) <= 3 * math.sqrt(0.09 / 200)), fixed.coverage
    assert np.all(fixed.rank_pvalue > 1e-3), fixed.rank_pvalue
    assert fixed.counts().sum(axis=0).tolist() == [200, 200]


@pytest.mark.slow
def test_the_reduced_operators_projected_misfit_takes_the_error_model(rom, rng):
    # the projected forms W Phi, W (y - e_bar) against the entries' residuals whitened by W,
    # and the log-likelihood against the dense Gaussian of the velocity (its base flow v0
    # is part of the projected form's offset)

    sizes = {m: np.asarray(getattr(rom.predict([8e6, 2.0]), m)).size for m in NOISE}
    E = {m: rng.standard_normal((6, 3)) @ rng.standard_normal((3, n)) * 1e-8 + 1e-8
         for m, n in sizes.items()}
    error = ModelError.from_discrepancies(E, energy=1.0)
    data, noise, T, projected, misfit = _projected_equals_residuals(rom, error, rng)
    m = "velocity"
    rows = data.observed.rows(m)
    C = np.diag(np.full(rows.size, noise[m])) + error.basis[m] * error.variances[m] @ \
        error.basis[m].T
    for i, t in enumerate(T):
        mean = np.asarray(getattr(rom.predict(t), m)).ravel() + error.mean[m]
        want = stats.multivariate_normal(mean, C).logpdf(rows.value)
        got = -0.5 * (projected[i, 1] / noise[m] + rows.size * math.log(2 * math.pi * noise[m])
                      - misfit.log_weights[m])
        assert got == pytest.approx(want, rel=1e-9)


def test_the_error_at_a_subset_of_the_points_is_the_subset_of_its_covariance(rng):
    # 5 displacement and 4 velocity points, 2 times: 30 and 24 dense entries
    E = {"displacement": rng.standard_normal((8, 30)), "velocity": rng.standard_normal((8, 24))}
    err = ModelError.from_discrepancies(E, energy=1.0)
    keep = {"displacement": np.array([0, 3]), "velocity": None}
    sub = err.observing({"displacement": (5, keep["displacement"]), "velocity": (4, None)})
    rows = (keep["displacement"][:, None] * 6 + np.arange(6)).ravel()
    C = err.basis["displacement"] * err.variances["displacement"] @ err.basis["displacement"].T
    Cs = sub.basis["displacement"] * sub.variances["displacement"] @ sub.basis["displacement"].T
    np.testing.assert_allclose(Cs, C[np.ix_(rows, rows)], atol=1e-13)
    np.testing.assert_array_equal(sub.mean["displacement"], err.mean["displacement"][rows])
    np.testing.assert_array_equal(sub.basis["velocity"], err.basis["velocity"])
    # on the rows of the subset, the whitening still gives the dense Gaussian's quadratic form
    data = Measurements(np.array([0.5, 1.0]), rng.standard_normal((2, 3, 2)),
                        rng.standard_normal((4, 3, 2)), np.zeros((2, 3)), np.zeros((4, 3)))
    obs = Observation.entries(data)
    r = sub.on(obs, NOISE)
    y = obs.rows("displacement").value
    w = r.whiten("displacement", y - r.shift("displacement"))
    full = np.eye(12) * NOISE["displacement"] + Cs
    z = y - sub.mean["displacement"]
    assert w @ w / NOISE["displacement"] == pytest.approx(z @ np.linalg.solve(full, z), rel=1e-10)
    assert r.log_det("displacement") == pytest.approx(
        np.linalg.slogdet(full)[1] - 12 * math.log(NOISE["displacement"]), rel=1e-10)


class _Curved:
    """A reference that adds to a linear model a term quadratic in theta (not in its span)."""

    def __init__(self, base, rng, scale=0.2):
        self.base, self.parameters, self.times = base, base.parameters, base.times
        self.displacement_points, self.velocity_points = (base.displacement_points,
                                                          base.velocity_points)
        self.Qu = scale * rng.standard_normal(base.Gu.shape[:3])
        self.Qv = scale * rng.standard_normal(base.Gv.shape[:3])

    def predict(self, theta):
        a = self.base.predict(theta)
        q = float(theta[0] * theta[1])
        return Measurements(a.times, a.displacement + q * self.Qu, a.velocity + q * self.Qv,
                            a.displacement_points, a.velocity_points)


def test_the_conditional_error_of_an_affine_discrepancy_is_the_reference(rng):
    # the model and the reference are both affine in theta, so is their discrepancy, and the
    # model's predictions span theta: two features explain it to rounding, and the
    # conditional model's misfit is the reference's own
    model, ref = _ops(rng)
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (30, 2)),
                                conditional=True)
    assert error.conditional and error.n_features == {"displacement": 2, "velocity": 2}
    for m in NOISE:
        assert np.sum(error.variances[m]) < 1e-24 * np.sum(error.mean[m] ** 2 + 1), m
    data = _dataset(ref, np.array([1.2, 1.8]), rng, error)
    T = rng.normal([1.0, 2.0], 0.5, (5, 2))
    plain = GaussianMisfit(ref, data.observed).sums(T)
    np.testing.assert_allclose(GaussianMisfit.of(model, data).sums(T), plain, rtol=1e-8)


def test_the_conditional_misfit_is_the_dense_gaussian(rng, tmp_path):
    # e | theta ~ N(e_bar + C (F a(theta) - c), C_r): the log-likelihood against the dense
    # density on the projected path, the residuals' path, the Jacobian against central
    # differences of the residuals, the Cramér-Rao bound against the dense Fisher matrix
    from bayesart.estimation.crlb import cramer_rao

    model, _ = _ops(rng)
    ref = _Curved(model, rng)
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (40, 2)),
                                conditional=True)
    assert error.n_features == {"displacement": 2, "velocity": 2}  # theta's span, no more
    assert all(len(error.variances[m]) >= 1 for m in NOISE)  # theta_0 theta_1 is left over
    data = _dataset(ref, np.array([1.2, 1.8]), rng, error)
    misfit = GaussianMisfit.of(model, data)
    T = rng.normal([1.0, 2.0], 0.5, (4, 2))
    got = misfit.log_likelihood(T, data.noise)

    def dense(t):
        pred, mean = model.predict(t), error.mean_at(model.predict(t))
        out = []
        for m in NOISE:
            rows = data.observed.rows(m)
            S = rows.matrix.toarray()
            C = np.diag(rows.sigma**2) + S @ (error.basis[m] * error.variances[m]
                                               @ error.basis[m].T) @ S.T
            out.append((S @ (np.asarray(getattr(pred, m)).ravel() + mean[m]), C, rows.value))
        return out

    for i, t in enumerate(T):
        want = sum(stats.multivariate_normal(mu, C).logpdf(y) for mu, C, y in dense(t))
        assert got[i] == pytest.approx(want, rel=1e-11, abs=1e-9)
        ru, rv = misfit.residuals(t)
        np.testing.assert_allclose([ru @ ru, rv @ rv], misfit.sums(t[None])[0], rtol=1e-10)
    t, h = T[0], 1e-6
    fd = np.column_stack([(misfit.residual(t - h * e) - misfit.residual(t + h * e)) / (2 * h)
                          for e in np.eye(2)])  # residual = y - prediction: J = -d r
    np.testing.assert_allclose(misfit.jacobian(t), fd, rtol=1e-7, atol=1e-9)
    crb = cramer_rao(model, t, data.noise, observation=data.observed,
                     error=error.on(data.observed, data.noise))
    F = 0
    for m, G in (("displacement", model.Gu), ("velocity", model.Gv)):
        _, C, _ = dense(t)[0 if m == "displacement" else 1]
        S = data.observed.rows(m).matrix.toarray()
        # d mean / d theta = S (G + C F G_all): the features see both modalities
        J = S @ (G.reshape(-1, 2) + error.coefficients[m] @ (
            error.features["displacement"] @ model.Gu.reshape(-1, 2)
            + error.features["velocity"] @ model.Gv.reshape(-1, 2)))
        F = F + J.T @ np.linalg.solve(C, J)
    np.testing.assert_allclose(crb.crlb, np.linalg.inv(F), rtol=1e-9)
    error.save(tmp_path / "e.npz")
    back = ModelError.load(tmp_path / "e.npz")
    assert back.summary() == error.summary() and back.options == error.options
    np.testing.assert_array_equal(back.coefficients["velocity"], error.coefficients["velocity"])
    np.testing.assert_allclose(GaussianMisfit.of(model, replace(data, model_error=back)).sums(T),
                               misfit.sums(T), rtol=1e-13)


def test_the_conditional_error_at_a_subset_of_the_points_is_fitted_there(rng):
    # its features are the predictions at the points it sees: at a subset it is the fit of
    # the draws' subset, and still the dense Gaussian there
    model, _ = _ops(rng)
    ref = _Curved(model, rng)
    error = approximation_error(model, ref, rng.normal([1.0, 2.0], 1.0, (40, 2)),
                                conditional=True)
    keep = np.array([1, 4, 7])
    sub = error.observing({"displacement": (10, keep), "velocity": (6, None)})
    rows = (keep[:, None] * 6 + np.arange(6)).ravel()
    A, E = error.samples["displacement"]
    want = ModelError.fit({"displacement": A[:, rows], "velocity": error.samples["velocity"][0]},
                          {"displacement": E[:, rows], "velocity": error.samples["velocity"][1]},
                          error.reference, **error.options)
    for m in NOISE:
        np.testing.assert_allclose(sub.coefficients[m], want.coefficients[m], rtol=1e-12)
        np.testing.assert_allclose(sub.variances[m], want.variances[m], rtol=1e-12)
    with pytest.raises(ValueError, match=r"`max_features` must be an integer >= 0, but got -1"):
        ModelError.fit(error.samples and {m: error.samples[m][0] for m in NOISE},
                       {m: error.samples[m][1] for m in NOISE}, max_features=-1)


@pytest.mark.slow
def test_the_reduced_operators_projected_misfit_takes_the_conditional_error(rom, rng):
    # the conditional mean's part C F a = C F (Psi z + v0 w^T) folded into the projected
    # forms: their sums against the entries' residuals and the direct path, at three theta

    draws = np.column_stack([rng.uniform(4e6, 1.4e7, 12), np.exp(rng.uniform(-1.5, 2.2, 12))])
    A = {m: [] for m in NOISE}
    for t in draws:
        p = rom.predict(t)
        for m in NOISE:
            A[m].append(np.asarray(getattr(p, m)).ravel())
    A = {m: np.array(v) for m, v in A.items()}
    mix = {m: 0.02 * rng.standard_normal((A[m].shape[1], 3)) for m in NOISE}
    E = {m: (A[m] - A[m].mean(0)) @ mix[m] @ rng.standard_normal((3, A[m].shape[1]))
         for m in NOISE}  # linear in the predictions, and a little that is not
    E = {m: e + 1e-3 * np.std(e) * rng.standard_normal(e.shape) for m, e in E.items()}
    error = ModelError.fit(A, E, "synthetic")
    assert error.conditional and min(error.n_features.values()) >= 1
    _projected_equals_residuals(rom, error, rng)


def _projected_equals_residuals(rom, error, rng):
    """Data at 20 dB with ``error``: the projected sums against the residuals and the direct path."""
    from bayesart.reduced.projection import ReducedProjection

    clean = rom.predict(np.array([8e6, 2.0]))
    noise = {m: float(np.mean(np.asarray(getattr(clean, m)) ** 2)) / 100 for m in NOISE}
    data = Dataset(add_noise(clean, noise, rng), noise, model_error=error)
    misfit = GaussianMisfit.of(rom, data)
    assert isinstance(misfit.projection, ReducedProjection)
    T = np.array([[6e6, 1.0], [8e6, 2.0], [1.2e7, 5.0]])
    projected = misfit.sums(T)
    for i, t in enumerate(T):
        ru, rv = misfit.residuals(t)
        np.testing.assert_allclose(projected[i], [ru @ ru, rv @ rv], rtol=1e-9)
        np.testing.assert_allclose(misfit.projection.direct(t), projected[i], rtol=1e-9)
    return data, noise, T, projected, misfit


def test_the_conditional_errors_leave_one_out_covariance_is_not_optimistic(rng):
    # few draws of many noisy predictions: principal components computed with the left-out
    # draw fit it in part, and the residual covariance came out 25 % below the error at new
    # draws (0.755 +- 0.010 of it over these 200 problems); with the components computed
    # again in each fold the covariance is the error at an unseen draw, less one draw's
    # worth of fit (leave-one-out is slightly pessimistic: 1.133 +- 0.016)
    N, D, scales = 13, 500, np.array([1.0, 0.8, 0.6, 0.4, 0.2])
    ratios = []
    for _ in range(200):
        W, L = rng.standard_normal((D, 5)), rng.standard_normal((D, 5))

        def draw(n, W=W, L=L):
            z = rng.standard_normal((n, 5)) * scales
            return (z @ L.T + 2.0 * rng.standard_normal((n, D)),
                    z @ W.T + 0.5 * rng.standard_normal((n, D)))

        a, e = draw(N)
        none = np.zeros((N, 0))
        me = ModelError.fit({"displacement": a, "velocity": none},
                            {"displacement": e, "velocity": none}, energy=1.0)
        a_new, e_new = draw(2000)
        phi = a_new @ me.features["displacement"].T - me.center
        mean = me.mean["displacement"] + phi @ me.coefficients["displacement"].T
        ratios.append(me.variances["displacement"].sum()
                      / np.mean(np.sum((e_new - mean) ** 2, axis=1)))
    ratio, se = np.mean(ratios), np.std(ratios) / np.sqrt(len(ratios))
    print(f"leave-one-out covariance / error at new draws: {ratio:.3f} +- {se:.3f}")
    assert 1.0 - 3 * se < ratio < 1.25
