"""One Gaussian misfit: the estimators, the sampler, the interpolant and misfit_ratio agree
through it, and it equals the sum over the residuals on every operator."""

import math

import numpy as np
import pytest

from bayesart.estimation import Dataset, estimate, misfit_ratio
from bayesart.likelihood import GaussianMisfit
from bayesart.likelihood.noise import KnownNoise, MarginalNoise, SampledNoise, noise_model
from bayesart.measure.dataset import add_noise
from bayesart.posterior import LogPosterior, Priors
from bayesart.reduced.interpolant import interpolate_misfit
from bayesart.verification.linear import LinearOperator


@pytest.fixture
def linear(rng):
    return LinearOperator(0.3 * rng.standard_normal((6, 3, 2, 2)),
                          0.2 * rng.standard_normal((8, 3, 2, 2)),
                          offset_displacement=rng.standard_normal((6, 3, 2)),
                          box={"G_s": (1.0, 3.0), "alpha": (0.5, 4.0)})


def _setting(op, truth, noise, rng):
    data = Dataset(add_noise(op.predict(truth), noise, rng), dict(noise))
    priors = Priors({k: {"kind": "uniform", "low": lo, "high": hi} for k, (lo, hi) in
                     op.box.items()})
    lo = np.array([op.box[k][0] for k in op.parameters])
    hi = np.array([op.box[k][1] for k in op.parameters])
    T = lo + (hi - lo) * rng.uniform(0.05, 0.95, (16, len(lo)))
    return data, priors, T


def _direct(op, data, theta):
    pred = op.predict(theta)
    m = data.measurements
    return [float(np.sum((np.asarray(getattr(m, k)) - getattr(pred, k)) ** 2))
            for k in ("displacement", "velocity")]


def _agree(op, truth, noise, rng, rtol):
    data, priors, T = _setting(op, truth, noise, rng)
    misfit = GaussianMisfit(op, data.measurements)
    S = misfit.sums(T)
    # the misfit is the sum over the residuals (projected or not)
    np.testing.assert_allclose(S, [_direct(op, data, t) for t in T], rtol=rtol)
    np.testing.assert_allclose(misfit.sum(T[0]), S[0], rtol=1e-12)
    w = (1 / noise["displacement"], 1 / noise["velocity"])
    # the projected misfit is ||y||^2 - 2 y.a + a.M a: its rounding is eps times the data's
    # weighted norm, not times the (smaller) misfit; 1e-13 of that scale is ~450 eps
    m = data.measurements
    scale = w[0] * np.sum(m.displacement**2) + w[1] * np.sum(m.velocity**2)
    np.testing.assert_allclose(misfit.weighted(T, w), S @ np.array(w), rtol=1e-12,
                               atol=1e-13 * scale)
    n = misfit.n
    gauss = -0.5 * sum(S[:, j] / noise[m] + n[m] * math.log(2 * math.pi * noise[m])
                       for j, m in enumerate(("displacement", "velocity")))
    np.testing.assert_allclose(misfit.log_likelihood(T, noise), gauss, rtol=1e-12)
    # the sampler's density: prior plus that log-likelihood (known), -n/2 log S (marginal)
    lp = priors.logpdf(T)
    np.testing.assert_allclose(LogPosterior(op, data, priors, "known")(T), lp + gauss,
                               rtol=1e-12)
    marginal = -0.5 * (n["displacement"] * np.log(S[:, 0]) + n["velocity"] * np.log(S[:, 1]))
    np.testing.assert_allclose(LogPosterior(op, data, priors, "marginal")(T), lp + marginal,
                               rtol=1e-12)
    # the estimator's cost is the weighted misfit at its estimate
    est = estimate(op, data, method="ls-nelder-mead")
    assert est.cost == pytest.approx(float(misfit.weighted(est.x, w)[0]), rel=1e-12)
    mle = estimate(op, data, method="mle")
    su, sv = misfit.sum(mle.x)
    assert mle.noise["displacement"] == pytest.approx(su / n["displacement"], rel=1e-12)
    assert mle.noise["velocity"] == pytest.approx(sv / n["velocity"], rel=1e-12)
    # misfit_ratio is S / (n sigma^2)
    ratio = misfit_ratio(op, data, T[3], warn=False)
    assert ratio["displacement"] == pytest.approx(S[3, 0] / (n["displacement"]
                                                             * noise["displacement"]), rel=1e-12)
    assert ratio["velocity"] == pytest.approx(S[3, 1] / (n["velocity"] * noise["velocity"]),
                                              rel=1e-12)
    # the interpolant approximates these sums over the box
    it = interpolate_misfit(op, data.measurements)
    np.testing.assert_allclose(it.evaluate(T), S, rtol=1e-8)
    return misfit


def test_every_consumer_agrees_through_the_misfit_on_the_linear_operator(linear, rng):
    misfit = _agree(linear, np.array([2.0, 1.5]), {"displacement": 0.04, "velocity": 0.25},
                    rng, rtol=1e-12)
    assert misfit.projection is not None  # the batched path was the one checked


@pytest.mark.slow
def test_every_consumer_agrees_through_the_misfit_on_the_reduced_operator(rom, rng):
    truth = np.array([9e6, 1.5])
    clean = rom.predict(truth)
    noise = {k: float(np.mean(getattr(clean, k) ** 2)) / 10 ** 3.0
             for k in ("displacement", "velocity")}  # 30 dB
    _agree(rom, truth, noise, rng, rtol=1e-8)


def test_a_full_order_style_operator_is_summed_entry_by_entry(linear, rng):
    """An operator that does not project is evaluated through its predictions."""

    class Plain:
        parameters, times, box = linear.parameters, linear.times, linear.box
        displacement_points, velocity_points = linear.displacement_points, linear.velocity_points
        predict = staticmethod(linear.predict)

    data, _, T = _setting(linear, np.array([2.0, 1.5]), {"displacement": 0.04, "velocity": 0.25},
                          rng)
    plain, projected = GaussianMisfit(Plain(), data.measurements), GaussianMisfit(
        linear, data.measurements)
    assert plain.projection is None and plain.jacobian(T[0]) is None
    np.testing.assert_allclose(plain.sums(T), projected.sums(T), rtol=1e-12)
    assert plain.evaluations == len(T)


def test_noise_models_give_their_densities(rng):
    n = {"displacement": 30, "velocity": 0}
    S = rng.uniform(1.0, 2.0, (5, 2))
    known = noise_model("known", n, {"displacement": 0.5, "velocity": math.nan})
    assert isinstance(known, KnownNoise) and known.names == ()
    np.testing.assert_allclose(known.log_likelihood(S, np.zeros((5, 0))),
                               -0.5 * (S[:, 0] / 0.5 + 30 * math.log(2 * math.pi * 0.5)))
    marginal = noise_model("marginal", n, {})
    assert isinstance(marginal, MarginalNoise)
    np.testing.assert_allclose(marginal.log_likelihood(S, np.zeros((5, 0))),
                               -15 * np.log(S[:, 0]))
    sampled = noise_model("sample", n, {})
    assert isinstance(sampled, SampledNoise) and sampled.names == ("log_var_displacement",)
    lv = rng.normal(size=(5, 1))
    np.testing.assert_allclose(sampled.log_likelihood(S, lv),
                               -0.5 * (S[:, 0] * np.exp(-lv[:, 0])
                                       + 30 * (lv[:, 0] + math.log(2 * math.pi))))
    # the error weights are the derivatives d log L / d S (at the smallest S for unknown noise)
    h = 1e-6
    for model, extra in ((known, np.zeros((1, 0))), (marginal, np.zeros((1, 0)))):
        s0 = np.array([[1.2, 1.0]])
        d = (model.log_likelihood(s0 + [[h, 0]], extra) - model.log_likelihood(s0 - [[h, 0]],
                                                                                 extra)) / (2 * h)
        assert model.error_weights(np.array([1.2, 1.0]))[0] == pytest.approx(abs(d[0]), rel=1e-6)
    with pytest.raises(ValueError, match="positive variance of displacement"):
        noise_model("known", n, {"displacement": 0.0})
    with pytest.raises(ValueError, match="`noise` must be one of"):
        noise_model("student", n, {})
