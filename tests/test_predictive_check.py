"""Posterior predictive checks: data from the model fit, a model error is found where it is."""

import math
import warnings

import numpy as np
import pytest

from bayesart import Priors
from bayesart.measure.dataset import Dataset, add_noise
from bayesart.measure.measurements import Measurements
from bayesart.posterior import sample_posterior
from bayesart.posterior.checks import predictive_check
from bayesart.posterior.tree import inference_tree
from bayesart.verification.linear import LinearOperator

NOISE = {"displacement": 0.04, "velocity": 0.25}
TRUTH = np.array([2.0, -1.0])
PRIORS = Priors({"a": {"kind": "uniform", "low": -10.0, "high": 10.0},
                 "b": {"kind": "uniform", "low": -10.0, "high": 10.0}})


@pytest.fixture
def op(rng):
    """200 displacement and 100 velocity points, 3 times: 600 and 300 scalars per time."""
    return LinearOperator(0.3 * rng.standard_normal((200, 3, 3, 2)),
                          0.4 * rng.standard_normal((100, 3, 3, 2)), parameters=("a", "b"))


def _tree(op, y, noise=NOISE, seed=0):
    data = Dataset(y, dict(noise))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a short chain: its convergence is not the point
        post = sample_posterior(op, data, PRIORS, n_walkers=8, max_steps=600, check_every=300,
                                seed=seed)
    return inference_tree(post, op, data, draws=400, prior_draws=0, seed=seed)


def test_data_from_the_model_fit_to_the_noise(op):
    # with the model right, each group's n * mean square is chi^2_n; averaged over 8
    # datasets the mean square is 1 within a few of its standard errors sqrt(2 / (8 n))
    ms = {}
    for seed in range(8):
        y = add_noise(op.predict(TRUTH), NOISE, np.random.default_rng([5, seed]))
        check = predictive_check(_tree(op, y, seed=seed))
        assert check.fits, check.message()
        assert check.message().startswith("the model fits the data to the noise")
        for g in check.groups:
            ms.setdefault((g.modality, g.time), []).append(g.mean_square)
            assert g.p_value > 1e-3
    assert len(ms) == 8  # two modalities, all times and each of 3
    for (m, t), v in ms.items():
        n = (600 if m == "displacement" else 300) * (3 if math.isnan(t) else 1)
        assert abs(np.mean(v) - 1) < 4 * math.sqrt(2 / (8 * n)), (m, t, np.mean(v))


def test_a_model_error_at_one_time_is_found_there(op, rng):
    clean = op.predict(TRUTH)
    v = np.array(clean.velocity)
    v[:, :, 1] *= 1.5  # the velocity at the second time is not what the model says
    wrong = Measurements(clean.times, clean.displacement, v, clean.displacement_points,
                         clean.velocity_points)
    check = predictive_check(_tree(op, add_noise(wrong, NOISE, rng)))
    verdict = {(g.modality, g.time): g.verdict for g in check.groups}
    t = op.times
    assert verdict[("velocity", t[1])] == "misfit"
    assert all(verdict[("displacement", x)] == "fits" for x in t)
    assert not check.fits
    msg = check.message()
    assert msg.startswith("the model does not fit") and "the velocity at" in msg
    assert f"t = {t[1]:.4g} s" in msg and "displacement" not in msg
    g = next(g for g in check.groups if g.modality == "velocity" and g.time == t[1])
    assert g.p_value < 1e-12 and f"p = {g.p_value:.2g}" in msg


def test_an_overstated_noise_is_said(op, rng):
    y = add_noise(op.predict(TRUTH), NOISE, rng)
    check = predictive_check(_tree(op, y, noise={k: 4 * s for k, s in NOISE.items()}))
    assert check.fits  # not a misfit, but every group lies below its band (mean square ~1/4)
    assert all(g.verdict == "overfit" for g in check.groups)
    assert "its noise is overstated" in check.message()
    d = check.as_dict()
    assert d["fits"] and d["groups"][0]["time"] is None and len(d["groups"]) == 8


def test_a_check_needs_the_predictive_group(op, rng):
    y = add_noise(op.predict(TRUTH), NOISE, rng)
    tree = _tree(op, y)
    with pytest.raises(ValueError, match="`level` must be in"):
        predictive_check(tree, level=1.0)
    with pytest.raises(ValueError, match="needs the tree's 'posterior_predictive' group"):
        predictive_check(tree.drop_nodes("thinned"))


@pytest.mark.slow  # 4 x 2000 datasets of 1800 scalars with 256 replicates each (about a minute)
@pytest.mark.parametrize(("rank", "scale"), [(3, 0.5), (3, 1.0), (3, 2.0), (10, 0.3)])
def test_with_a_low_rank_error_model_correct_data_leave_the_band_at_its_rate(rank, scale):
    """y = F e + noise, replicates drawn the same way (the model right): whitened with
    diag(sigma^2) + F F^T the mean square is chi^2_n / n, so about 0.1 % of datasets fall
    outside the 99.9 % band (at most 0.5 % of 2000 here). Each entry's error sd is
    ``scale`` times its noise sd; standardized entry by entry they fell outside far more."""
    from scipy import stats as st

    from bayesart.posterior.checks import squared_residuals

    rng = np.random.default_rng([39, rank, int(10 * scale)])
    n, R, N = 1800, 256, 2000
    sigma = rng.uniform(0.5, 1.5, n)
    F = scale * sigma[:, None] * rng.standard_normal((n, rank)) / math.sqrt(rank)
    lo, hi = st.chi2.ppf([0.0005, 0.9995], n) / n
    outside = outside_plain = 0
    for _ in range(N):
        y = F @ rng.standard_normal(rank) + sigma * rng.standard_normal(n)
        rep = rng.standard_normal((R, rank)) @ F.T + sigma * rng.standard_normal((R, n))
        ms = squared_residuals(y, rep, sigma, F).mean()
        outside += not lo <= ms <= hi
        plain = squared_residuals(y, rep).mean()  # each entry by its own sd, as before
        outside_plain += not lo <= plain <= hi
    print(f"rank {rank}, error sd {scale} x noise: whitened {outside / N:.2%} outside, "
          f"entry by entry {outside_plain / N:.2%}")
    assert outside / N <= 0.005
    assert outside_plain / N > 0.02  # the defect the whitening removes


def _error_tree(op, y, error, noise=NOISE, seed=0):
    data = Dataset(y, dict(noise), model_error=error)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        post = sample_posterior(op, data, PRIORS, n_walkers=8, max_steps=600, check_every=300,
                                seed=seed)
    return inference_tree(post, op, data, draws=400, prior_draws=0, seed=seed)


def test_an_error_model_fits_its_own_error_and_not_another(op, rng):
    """Data with an error of the kind the error model describes (its rank-2 span, at twice
    the noise's sd) fit; the same data with a further error outside that span (a model
    error the error model does not cover) is still found."""
    from bayesart.likelihood import ModelError

    clean = op.predict(TRUTH)
    nu, nv = clean.displacement.size, clean.velocity.size
    base = {"displacement": rng.standard_normal((nu, 2)), "velocity": rng.standard_normal((nv, 2))}
    scale = {m: 2 * math.sqrt(NOISE[m]) for m in NOISE}

    def draws(k):  # discrepancies in the span of ``base``, per-entry sd ~ 2 x the noise's
        return {m: (rng.standard_normal((k, 2)) @ base[m].T) * scale[m] / math.sqrt(2)
                for m in NOISE}

    error = ModelError.from_discrepancies(draws(400), energy=1.0)
    e = draws(1)
    wrong = Measurements(clean.times, clean.displacement + e["displacement"].reshape(
        clean.displacement.shape), clean.velocity + e["velocity"].reshape(clean.velocity.shape),
        clean.displacement_points, clean.velocity_points)
    y = add_noise(wrong, NOISE, rng)
    check = predictive_check(_error_tree(op, y, error))
    assert check.fits, check.message()
    # an error along the points that the error model's two directions do not span (of
    # amplitude the noise's sd: half the noise's variance over the displacement): a misfit
    extra = math.sqrt(NOISE["displacement"]) * np.sin(np.arange(clean.displacement.shape[0]) / 7)
    u = np.array(y.displacement) + extra[:, None, None]
    other = Measurements(y.times, u, y.velocity, y.displacement_points, y.velocity_points)
    check = predictive_check(_error_tree(op, other, error))
    for g in check.groups:
        print(g.modality, g.time, g.mean_square, g.band, g.verdict)
    whole = {g.modality: g for g in check.groups if math.isnan(g.time)}
    assert whole["displacement"].verdict == "misfit", check.message()
    assert whole["velocity"].verdict == "fits", check.message()
    assert not check.fits
