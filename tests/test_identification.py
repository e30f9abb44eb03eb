"""Identification: the posterior's contraction from its prior, against closed forms."""

import numpy as np
import pytest

from bayesart.estimation import Dataset
from bayesart.measure.dataset import add_noise
from bayesart.posterior import LogUniform, Normal, Priors, Uniform, sample_posterior
from bayesart.posterior.identification import identification, prior_sd
from bayesart.verification.linear import LinearOperator


def test_prior_sds_are_the_closed_forms():
    priors = Priors({"a": Uniform(2.0, 5.0), "b": Normal(1.0, 0.4), "c": LogUniform(0.2, 10.0)})
    assert prior_sd(priors, "a") == pytest.approx(3.0 / np.sqrt(12), rel=1e-6)
    assert prior_sd(priors, "b") == pytest.approx(0.4, rel=1e-3)  # the quantiles' far tails
    assert prior_sd(priors, "c") == pytest.approx(np.log(50.0) / np.sqrt(12), rel=1e-6)  # log x


def test_contraction_of_gaussian_draws_and_the_verdicts(rng):
    priors = Priors({"a": Normal(0.0, 1.0), "b": Normal(0.0, 1.0), "c": Normal(0.0, 1.0)})
    sd = np.array([0.1, 0.5, 0.95])  # 1 - sd^2: 0.99, 0.75, 0.0975
    result = identification(rng.standard_normal((40000, 3)) * sd, priors)
    for p, s in zip("abc", sd, strict=True):
        assert result.contraction[p] == pytest.approx(1 - s**2, abs=0.01)
    assert result.verdict == {"a": "identified", "b": "weakly identified", "c": "not identified"}
    assert "c is not identified" in result.message and "a is" not in result.message


def test_a_parameter_the_data_do_not_see_is_reported_not_identified(rng):
    """y = G theta with the second column zero: b keeps its prior, a contracts."""
    Gu = 0.3 * rng.standard_normal((8, 3, 2, 2))
    Gu[..., 1] = 0.0
    op = LinearOperator(Gu, np.zeros((0, 3, 2, 2)), parameters=("a", "b"))
    noise = {"displacement": 0.01, "velocity": np.inf}
    data = Dataset(add_noise(op.predict([1.0, 0.5]), noise, rng), noise)
    priors = Priors({"a": Uniform(-3.0, 3.0), "b": Uniform(-1.0, 2.0)})
    post = sample_posterior(op, data, priors, n_walkers=16, max_steps=6000, check_every=1000,
                            seed=1)
    result = identification(post.draws[:, :2], priors)
    assert result.verdict["a"] == "identified" and result.contraction["a"] > 0.99
    assert result.verdict["b"] == "not identified" and abs(result.contraction["b"]) < 0.1
