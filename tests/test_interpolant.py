"""The Chebyshev interpolant of a dataset's misfit, and the sampler that uses it."""

import warnings

import numpy as np
import pytest
from conftest import ROOT

from bayesart.estimation import Dataset
from bayesart.likelihood import GaussianMisfit
from bayesart.measure.dataset import add_noise, noise_variances
from bayesart.plan import load_plan
from bayesart.posterior import sample_posterior
from bayesart.posterior.density import INTERPOLATION_NATS, LogPosterior
from bayesart.reduced.interpolant import _evaluate_numpy, interpolate_misfit

pytestmark = pytest.mark.slow  # every test needs a coarse reduced operator (minutes)


def _data(rom, snr=15.0, seed=1, theta=(8e6, 2.0)):
    clean = rom.predict(list(theta))
    noise = noise_variances(clean, {"displacement": snr, "velocity": snr})
    return Dataset(add_noise(clean, noise, np.random.default_rng(seed)), dict(noise))


def _inside(rom, rng, n):
    (g0, g1), (a0, a1) = rom.box["G_s"], rom.box["alpha"]
    return np.column_stack([rng.uniform(g0, g1, n), np.exp(rng.uniform(np.log(a0), np.log(a1), n))])


@pytest.fixture(scope="module")
def data(rom):
    return _data(rom)


def test_the_interpolant_equals_the_exact_misfit_over_the_box(rom, data, rng):
    it = interpolate_misfit(rom, data.measurements)
    T = _inside(rom, rng, 300)  # not the check points
    exact = GaussianMisfit(rom, data.measurements).sums(T)
    rel = np.abs(it.evaluate(T) - exact) / exact
    # tol = 1e-10 of the smallest sum on the grid; its sums are within a factor ~3 of it
    assert rel.max() <= 1e-9, rel.max(axis=0)
    assert np.all(it.max_relative_error <= 1e-9) and len(it.check_points) == 256
    np.testing.assert_allclose(it.check_values,
                               GaussianMisfit(rom, data.measurements).sums(it.check_points))


def test_the_series_converges_geometrically_with_its_tolerance(rom, data, rng):
    T = _inside(rom, rng, 200)
    exact = GaussianMisfit(rom, data.measurements).sums(T)
    errors, terms = [], []
    for tol in (1e-3, 1e-6, 1e-9):
        it = interpolate_misfit(rom, data.measurements, tol=tol)
        errors.append(float(np.max(np.abs(it.evaluate(T) - exact) / exact)))
        terms.append(sum(it.degrees))
        assert errors[-1] <= 10 * tol, (tol, errors[-1])
    assert errors[0] > errors[1] > errors[2]
    assert terms[0] < terms[2]


def test_the_numba_series_equals_its_numpy_twin_and_is_nan_outside(rom, data, rng):
    fast = interpolate_misfit(rom, data.measurements, backend="numba")
    slow = interpolate_misfit(rom, data.measurements, backend="numpy")
    np.testing.assert_array_equal(fast.coefficients, slow.coefficients)
    T = np.vstack([_inside(rom, rng, 50), [[1e6, 2.0], [8e6, 50.0], [8e6, np.nan],
                                           [2e7, 0.1]]])
    a, b = fast.evaluate(T), slow.evaluate(T)
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    assert np.all(np.isnan(a[-4:])) and not np.any(np.isnan(a[:-4]))
    np.testing.assert_allclose(a[:-4], b[:-4], rtol=1e-13)
    x = slow.coordinates(T[:-4])
    np.testing.assert_allclose(_evaluate_numpy(slow.coefficients, x), b[:-4], rtol=0)
    with pytest.raises(ValueError, match=r"`T` must have shape \(n, 2\)"):
        fast.evaluate(np.ones((3, 3)))


def test_the_one_parameter_interpolant(rom_gs_1d):
    rom, data = rom_gs_1d
    it = interpolate_misfit(rom, data.measurements)
    assert it.coefficients.shape[2] == 1 and len(it.degrees) == 1
    G = np.linspace(*rom.box["G_s"], 101)[:, None]
    exact = GaussianMisfit(rom, data.measurements).sums(G)
    np.testing.assert_allclose(it.evaluate(G), exact, rtol=1e-9)


@pytest.fixture(scope="module")
def rom_gs_1d():
    from conftest import COARSE, MODELS

    from bayesart import load_scene
    from bayesart.reduced import ReducedOperator

    rom = ReducedOperator.build(load_scene(MODELS / "coronary.toml", COARSE),
                                parameters=("G_s",), tol=1e-5)
    clean = rom.predict([8e6])
    noise = noise_variances(clean, {"displacement": 15, "velocity": 15})
    return rom, Dataset(add_noise(clean, noise, np.random.default_rng(2)), dict(noise))


def test_bad_arguments_are_named(rom, data):
    m = data.measurements
    for kwargs, match in (({"tol": 0.0}, "`tol`"), ({"tol": 2.0}, "`tol`"),
                          ({"max_terms": 4}, "`max_terms`"), ({"n_check": 0}, "`n_check`"),
                          ({"backend": "c"}, "`backend`")):
        with pytest.raises(ValueError, match=match):
            interpolate_misfit(rom, m, **kwargs)
    with pytest.raises(ValueError, match="`likelihood` must be one of"):
        sample_posterior(rom, data, {"G_s": {"kind": "uniform", "low": 3e6, "high": 1.5e7},
                                     "alpha": {"kind": "uniform", "low": 0.2, "high": 10}},
                         likelihood="fast")


def test_a_series_that_cannot_reach_its_tolerance_is_refused_and_the_sampler_falls_back(
        rom, data, monkeypatch):
    with pytest.raises(ValueError, match="Chebyshev series"):
        interpolate_misfit(rom, data.measurements, tol=1e-17, max_terms=65)
    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    from bayesart.posterior import density

    monkeypatch.setattr(density, "INTERPOLATION_NATS", 1e-30)  # no interpolant passes this
    with pytest.warns(UserWarning, match="interpolant is not used"):
        lp = LogPosterior(rom, data, priors, likelihood="interpolated")
    assert lp.interpolant is None and lp.likelihood_info["method"] == "exact"
    assert lp.likelihood_info["error_nats"] > 1e-30


def test_the_interpolated_log_posterior_equals_the_exact_one(rom, data, rng):
    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    for noise in ("known", "marginal", "sample"):
        exact = LogPosterior(rom, data, priors, noise)
        fast = LogPosterior(rom, data, priors, noise, likelihood="interpolated")
        assert fast.likelihood_info["error_nats"] <= INTERPOLATION_NATS
        X = _inside(rom, rng, 64)
        if noise == "sample":
            lv = np.log([data.noise["displacement"], data.noise["velocity"]])
            X = np.column_stack([X, lv + rng.normal(0, 0.1, (64, 2))])
        X = np.vstack([X, X[:1]])
        X[-1, 0] = 1.0  # outside the prior: -inf in both
        a, b = exact(X), fast(X)
        assert a[-1] == b[-1] == -np.inf
        assert np.max(np.abs(a[:-1] - b[:-1])) <= 2 * INTERPOLATION_NATS, noise


def test_outside_the_box_the_misfit_is_exact(rom, data):
    wide = {"G_s": {"kind": "uniform", "low": 1e6, "high": 2e7},
            "alpha": {"kind": "log-uniform", "low": 0.1, "high": 20.0}}
    from bayesart.posterior import Priors

    exact = LogPosterior(rom, data, Priors(wide))
    fast = LogPosterior(rom, data, Priors(wide), likelihood="interpolated")
    X = np.array([[2e6, 2.0], [8e6, 15.0], [1.8e7, 0.15]])  # all outside the operator's box
    np.testing.assert_allclose(fast(X), exact(X), rtol=1e-12)  # one form vs two sums
    assert fast.likelihood_info["outside_calls"] == 3


def test_the_interpolated_chain_is_the_exact_chain(rom, data):
    """Same seed: every accept/reject decision is the same, so the chains are equal."""
    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    chains = {}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="the chain did not converge")
        for lik in ("exact", "interpolated"):
            post = sample_posterior(rom, data, priors, n_walkers=16, max_steps=300,
                                    check_every=300, likelihood=lik)
            chains[lik] = post.chain
            assert post.run["likelihood"]["method"] == lik
    np.testing.assert_allclose(chains["interpolated"], chains["exact"], rtol=1e-12)


def test_the_check_is_conservative_for_unknown_noise_at_40_db(rom, rng):
    # near the mode S is smallest and the marginal likelihood n/2 log S most sensitive
    data = _data(rom, snr=40.0)
    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    for noise in ("marginal", "sample"):
        exact = LogPosterior(rom, data, priors, noise)
        fast = LogPosterior(rom, data, priors, noise, likelihood="interpolated")
        it = fast.interpolant
        assert it is not None, fast.likelihood_info
        n = [data.n_entries[m] for m in ("displacement", "velocity")]
        # the stated error bounds the error where the mass is: a ball around the truth
        X = np.array([8e6, 2.0]) * (1 + 0.01 * rng.standard_normal((200, 2)))
        if noise == "sample":
            S = GaussianMisfit(rom, data.measurements).sums(X)
            X = np.column_stack([X, np.log(S / n)])
        err = np.max(np.abs(exact(X) - fast(X)))
        print(f"{noise}: error near the mass {err:.2e} nats, stated "
              f"{fast.likelihood_info['error_nats']:.2e}")
        assert err <= fast.likelihood_info["error_nats"]
        assert np.all(it.minimum <= it.check_values.min(axis=0))
