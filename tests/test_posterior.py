"""Priors, the emcee posterior, checkpoints and resume, ArviZ summaries, Laplace."""

import math
import warnings

import numpy as np
import pytest

from bayesart.estimation import Dataset
from bayesart.measure.dataset import add_noise
from bayesart.posterior import (
    LogNormal,
    LogUniform,
    Normal,
    Priors,
    TruncatedNormal,
    Uniform,
    grid_posterior,
    laplace,
    sample_posterior,
    simulation_based_calibration,
)
from bayesart.posterior.priors import prior_from_dict
from bayesart.verification.linear import LinearOperator

NOISE = {"displacement": 0.04, "velocity": 0.25}
TRUTH = np.array([2.0, -1.0])


@pytest.fixture
def toy(rng):
    Gu = 0.3 * rng.standard_normal((6, 3, 2, 2))
    Gv = 0.2 * rng.standard_normal((8, 3, 2, 2))
    return LinearOperator(Gu, Gv, parameters=("a", "b"))


@pytest.mark.parametrize("prior", [Uniform(1.0, 3.0), LogUniform(0.2, 10.0), Normal(1.0, 2.0),
                                   LogNormal(0.5, 0.4), TruncatedNormal(1.0, 2.0, 0.0, 4.0)])
def test_priors_are_normalized_and_their_quantiles_invert_the_density(prior, rng):
    from scipy import integrate

    lo, hi = prior.support
    a, b = (float(v) for v in prior.ppf(np.array([1e-9, 1 - 1e-9])))
    lo, hi = max(lo, a), min(hi, b)
    mass, _ = integrate.quad(lambda x: math.exp(prior.logpdf(x)), lo, hi, limit=200)
    assert mass == pytest.approx(1.0, abs=1e-6)
    q = np.array([0.1, 0.5, 0.9])
    for qi, x in zip(q, prior.ppf(q), strict=True):
        cdf, _ = integrate.quad(lambda t: math.exp(prior.logpdf(t)), lo, x, limit=200)
        assert cdf == pytest.approx(qi, abs=1e-6)
    x = prior.sample(rng, 4000)
    assert np.all(prior.contains(x))
    assert prior.logpdf(hi + 1.0) == -np.inf or not math.isfinite(prior.support[1])
    # the curvature is -d2 log pi / dx2: central differences
    x0 = float(prior.ppf(0.4))
    h = 1e-4 * max(abs(x0), 1.0)
    fd = -(prior.logpdf(x0 + h) - 2 * prior.logpdf(x0) + prior.logpdf(x0 - h)) / h**2
    assert prior.curvature(x0) == pytest.approx(float(fd), rel=1e-4, abs=1e-6)
    # from_score(z) = F^-1(Phi(z)): equal to the quantile in the bulk; in the far tails
    # (Phi(-9) = 1e-19, beyond a double's resolution of 1 - q) it stays on the right side
    from scipy import stats

    z = np.array([-2.0, -0.3, 0.0, 0.3, 2.0])
    np.testing.assert_allclose(prior.from_score(z), prior.ppf(stats.norm.cdf(z)), rtol=1e-12)
    tails = prior.from_score(np.array([-9.0, 9.0]))
    assert np.all(prior.contains(tails))
    assert tails[0] <= prior.ppf(1e-12) and tails[1] >= prior.ppf(1 - 1e-12)
    if not math.isfinite(prior.support[1]):  # an unbounded side keeps its far tail
        assert tails[1] > prior.ppf(1 - 1e-15)


@pytest.mark.parametrize("prior", [Normal(1.0, 2.0), LogNormal(0.5, 0.4), LogNormal(-1.0, 1.3)])
def test_the_prior_information_is_the_expected_squared_score(prior):
    from scipy import integrate

    lo, hi = (float(v) for v in prior.ppf(np.array([1e-14, 1 - 1e-14])))
    log = prior.transform == "log"  # integrate over u = log x there (mass piles up near 0)

    def score2(u):
        x = math.exp(u) if log else u
        h = 1e-6 * max(abs(x), 1e-3)
        d = (prior.logpdf(x + h) - prior.logpdf(x - h)) / (2 * h)
        return float(d) ** 2 * math.exp(prior.logpdf(x)) * (x if log else 1.0)

    a, b = (math.log(lo), math.log(hi)) if log else (lo, hi)
    value, _ = integrate.quad(score2, a, b, limit=400)
    assert prior.information == pytest.approx(value, rel=1e-5)


@pytest.mark.parametrize("prior", [Uniform(1.0, 3.0), LogUniform(0.2, 10.0),
                                   TruncatedNormal(1.0, 2.0, 0.0, 4.0)])
def test_priors_that_do_not_vanish_at_their_edge_have_no_van_trees_information(prior):
    assert prior.information is None


def test_plan_tables_become_priors_and_bad_ones_are_named():
    p = prior_from_dict("G_s", {"kind": "uniform", "low": 3e6, "high": 1.5e7})
    assert p == Uniform(3e6, 1.5e7)
    with pytest.raises(ValueError, match=r"prior `G_s.kind` must be one of"):
        prior_from_dict("G_s", {"kind": "beta"})
    with pytest.raises(ValueError, match="prior `alpha` \\(log-uniform\\) needs `high`"):
        prior_from_dict("alpha", {"kind": "log-uniform", "low": 0.2})
    with pytest.raises(ValueError, match="prior `alpha`: needs 0 < low < high"):
        prior_from_dict("alpha", {"kind": "log-uniform", "low": 0.0, "high": 1.0})
    with pytest.raises(ValueError, match="unknown key `mean`"):
        prior_from_dict("G_s", {"kind": "uniform", "low": 1, "high": 2, "mean": 1})
    with pytest.raises(ValueError, match="has no mass"):
        TruncatedNormal(0.0, 1.0, 50.0, 60.0)
    with pytest.raises(ValueError, match=r"starting point a = 5.0 is outside"):
        Priors({"a": Uniform(0, 1)}).check_start([5.0])


def _conjugate(toy, rng):
    data = Dataset(add_noise(toy.predict(TRUTH), NOISE, rng), dict(NOISE))
    mu, sd = np.array([1.0, 0.0]), np.array([1.5, 2.0])
    priors = Priors({"a": Normal(mu[0], sd[0]), "b": Normal(mu[1], sd[1])})
    Gu, Gv = toy.Gu.reshape(-1, 2), toy.Gv.reshape(-1, 2)
    H = Gu.T @ Gu / NOISE["displacement"] + Gv.T @ Gv / NOISE["velocity"] + np.diag(1 / sd**2)
    g = (Gu.T @ data.measurements.displacement.ravel() / NOISE["displacement"]
         + Gv.T @ data.measurements.velocity.ravel() / NOISE["velocity"] + mu / sd**2)
    cov = np.linalg.inv(H)
    return data, priors, cov @ g, cov


@pytest.mark.parametrize("moves", ["de", "stretch"])
def test_conjugate_posterior_equals_the_closed_form(toy, rng, moves):
    data, priors, mean, cov = _conjugate(toy, rng)
    post = sample_posterior(toy, data, priors, n_walkers=16, max_steps=20000, check_every=500,
                            seed=3, moves=moves)
    assert post.run["moves"] == moves
    assert post.run["stopping"] == "converged", post.run["message"]
    diag = post.diagnostics()
    sd = np.sqrt(np.diag(cov))
    for i, p in enumerate(("a", "b")):
        mc_error = sd[i] / math.sqrt(diag["ess_bulk"][p])
        assert abs(post.mean[p] - mean[i]) < 4 * mc_error, p
        # the sd of a sample sd is about sd / sqrt(2 ess)
        assert post.sd[p] == pytest.approx(sd[i], rel=4 / math.sqrt(2 * diag["ess_bulk"][p]))
    emp = np.cov(post.draws.T)
    rho, rho0 = emp[0, 1] / math.sqrt(emp[0, 0] * emp[1, 1]), cov[0, 1] / sd.prod()
    assert abs(rho - rho0) < 4 / math.sqrt(min(diag["ess_bulk"].values()))
    lap = laplace(toy, data, priors)
    np.testing.assert_allclose(lap.mode, mean, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(lap.cov, cov, rtol=1e-8)
    ci = post.interval(0.95, "eti")
    for i, p in enumerate(("a", "b")):
        lo, hi = mean[i] - 1.959964 * sd[i], mean[i] + 1.959964 * sd[i]
        assert ci[p][0] == pytest.approx(lo, abs=0.1 * sd[i])
        assert ci[p][1] == pytest.approx(hi, abs=0.1 * sd[i])


def test_every_result_gives_theta_by_name_and_the_operator_takes_it(toy, rng):
    # one shape of theta out of every result: a mapping by name, which predicts as the array does
    from bayesart.estimation import estimate

    data, priors, mean, cov = _conjugate(toy, rng)
    est = estimate(toy, data, method="ls-trust-region", box={"a": (-5, 5), "b": (-5, 5)})
    lap = laplace(toy, data, priors)
    grid = grid_posterior(toy, data, priors, n=41)
    post = sample_posterior(toy, data, priors, n_walkers=16, max_steps=20000, check_every=500,
                            seed=3)
    for theta, array in [(est.theta, est.x), (lap.theta, lap.mode), (grid.mean, None),
                         (post.mean, None)]:
        assert tuple(theta) == toy.parameters and all(isinstance(v, float) for v in theta.values())
        if array is not None:
            np.testing.assert_array_equal([theta[p] for p in toy.parameters], array)
        by_name = toy.predict(theta)
        by_order = toy.predict(np.array([theta[p] for p in toy.parameters]))
        np.testing.assert_array_equal(by_name.displacement, by_order.displacement)
        np.testing.assert_array_equal(by_name.velocity, by_order.velocity)


def test_a_posterior_of_displacement_alone_writes_its_run(rng, tmp_path):
    # no velocity measured: the start estimate has no velocity noise, and the run's record
    # (which summary.json holds) says so with None, not NaN that JSON refuses
    from bayesart.io import write_json

    op = LinearOperator(0.3 * rng.standard_normal((6, 3, 2, 2)), np.zeros((0, 3, 2, 2)),
                        parameters=("a", "b"))
    data = Dataset(add_noise(op.predict(TRUTH), NOISE, rng), dict(NOISE))
    priors = Priors({"a": Normal(1.0, 1.5), "b": Normal(0.0, 2.0)})
    post = sample_posterior(op, data, priors, n_walkers=16, max_steps=20000, check_every=500,
                            seed=3)
    assert post.run["noise"] == "known" and post.run["start"] == "estimate"
    assert post.run["start_noise"]["velocity"] is None
    assert post.run["start_noise"]["displacement"] > 0
    write_json(tmp_path / "run.json", post.run)


def test_grid_posterior_equals_the_closed_form(toy, rng):
    """Midpoint grid in prior quantile, zoomed to the mass: conjugate mean, sd and quantiles."""
    from scipy import stats

    data, priors, mean, cov = _conjugate(toy, rng)
    grid = grid_posterior(toy, data, priors, n=201)
    sd = np.sqrt(np.diag(cov))
    assert grid.mass.shape == (201, 201) and grid.mass.sum() == pytest.approx(1.0, abs=1e-12)
    assert grid.neglected < 1e-8
    for i, p in enumerate(("a", "b")):
        assert grid.mean[p] == pytest.approx(mean[i], abs=1e-4 * sd[i])
        assert grid.sd[p] == pytest.approx(sd[i], rel=1e-3)
        lo, hi = grid.interval(0.9)[p]
        assert lo == pytest.approx(mean[i] - 1.644854 * sd[i], abs=1e-3 * sd[i])
        assert hi == pytest.approx(mean[i] + 1.644854 * sd[i], abs=1e-3 * sd[i])
        x = mean[i] + 0.7 * sd[i]
        assert grid.cdf(p, x) == pytest.approx(stats.norm.cdf(0.7), abs=1e-4)
    # the correlation, from the joint mass
    A, B = grid.points[..., 0], grid.points[..., 1]
    m = grid.mean
    c = np.sum(grid.mass * (A - m["a"]) * (B - m["b"]))
    assert c == pytest.approx(cov[0, 1], rel=1e-3, abs=1e-6 * sd.prod())


@pytest.mark.parametrize("where", ["ridge", "tail"])
def test_grid_posterior_resolves_a_thin_ridge_and_a_far_tail(rng, where):
    """Closed-form Gaussian posteriors the old rectangle-in-quantiles grid got wrong.

    "ridge": correlation 0.9998 and an sd across the ridge 6e-4 of the prior's width (a
    high-SNR posterior of two nearly confounded parameters); "tail": the posterior 9
    prior sd out, where a quantile 1 - 1e-19 is not a double. Both marginals' sds to
    1e-3 and their 5 % and 95 % quantiles to 1e-2 sd, with 61 cells.
    """
    from bayesart.posterior.priors import Uniform

    if where == "ridge":
        G = np.array([[1.0, 1.0], [1.0, 1.04]])
        scale, center = 3e-3, np.array([0.3, -0.2])
        priors = Priors({"a": Uniform(-1.0, 1.0), "b": Uniform(-1.0, 1.0)})
    else:
        G, scale, center = np.eye(2), 0.3, np.array([9.0, -9.5])
        priors = Priors({"a": Normal(0.0, 1.0), "b": Normal(0.0, 1.0)})
    op = LinearOperator(G.reshape(1, 1, 2, 2).repeat(3, 1), np.zeros((0, 3, 2, 2)),
                        parameters=("a", "b"))
    noise = {"displacement": scale**2, "velocity": 1.0}
    y = add_noise(op.predict(center), noise, rng)
    grid = grid_posterior(op, Dataset(y, noise), priors, n=61)
    J = np.tile(G, (3, 1)) / scale  # the whitened design: each of the 3 points at 2 times
    Y = np.asarray(y.displacement).reshape(3, 2) / scale
    H = J.T @ J + (np.eye(2) if where == "tail" else 0)
    mean = np.linalg.solve(H, J.T @ Y.ravel())
    sd = np.sqrt(np.diag(np.linalg.inv(H)))
    for i, p in enumerate(("a", "b")):
        assert grid.sd[p] == pytest.approx(sd[i], rel=1e-3), p
        for q, zq in ((0.05, -1.644854), (0.95, 1.644854)):
            assert grid.quantile(p, q) == pytest.approx(mean[i] + zq * sd[i], abs=1e-2 * sd[i])


def test_grid_posterior_refuses_what_it_cannot_grid(toy, rng):
    data, priors, _, _ = _conjugate(toy, rng)
    with pytest.raises(ValueError, match="`noise` must be 'known' or 'marginal'"):
        grid_posterior(toy, data, priors, noise="sample")
    with pytest.raises(ValueError, match="`n` must be an integer >= 3, but got 2"):
        grid_posterior(toy, data, priors, n=2)
    three = LinearOperator(toy.Gu[..., :1].repeat(3, -1), toy.Gv[..., :1].repeat(3, -1),
                           parameters=("a", "b", "c"))
    with pytest.raises(ValueError, match="1 or 2 free parameters, but the operator has 3"):
        grid_posterior(three, data, {**priors.priors, "c": Normal(0.0, 1.0)})


def test_walkers_started_from_the_prior_reach_the_same_posterior(toy, rng):
    data, priors, mean, cov = _conjugate(toy, rng)
    post = sample_posterior(toy, data, priors, n_walkers=16, max_steps=20000, check_every=500,
                            seed=4, start="prior")
    assert post.run["start"] == "prior"
    assert post.run["stopping"] == "converged", post.run["message"]
    ess = post.diagnostics()["ess_bulk"]
    sd = np.sqrt(np.diag(cov))
    for i, p in enumerate(("a", "b")):
        assert abs(post.mean[p] - mean[i]) < 4 * sd[i] / math.sqrt(ess[p]), p
    with pytest.raises(ValueError, match=r"`start` must be 'prior', values of"):
        sample_posterior(toy, data, priors, n_walkers=16, max_steps=100, start="mle")


@pytest.mark.slow
def test_unknown_noise_marginal_and_sampled_agree(toy, rng):
    data, priors, _, _ = _conjugate(toy, rng)
    unknown = Dataset(data.measurements, {"displacement": math.nan, "velocity": math.nan})
    with pytest.raises(ValueError, match="'known' needs a positive variance"):
        sample_posterior(toy, unknown, priors, noise="known")
    m = sample_posterior(toy, unknown, priors, noise="marginal", n_walkers=16, seed=1)
    s = sample_posterior(toy, unknown, priors, noise="sample", n_walkers=16, seed=1)
    assert s.names[2:] == ("log_var_displacement", "log_var_velocity")
    for p in ("a", "b"):  # the same posterior of theta, within Monte-Carlo error
        se = math.hypot(m.sd[p] / math.sqrt(m.diagnostics(warn=False)["ess_bulk"][p]),
                        s.sd[p] / math.sqrt(s.diagnostics(warn=False)["ess_bulk"][p]))
        assert abs(m.mean[p] - s.mean[p]) < 4 * se, p
        assert m.sd[p] == pytest.approx(s.sd[p], rel=0.15)
    # the sampled variances straddle the truth
    for name, key in (("log_var_displacement", "displacement"), ("log_var_velocity", "velocity")):
        z = (s.mean[name] - math.log(NOISE[key])) / s.sd[name]
        assert abs(z) < 4, name


class _Killed(Exception):
    pass


class _Dies:
    """The toy operator, killed after a number of misfit evaluations (a SIGKILL stand-in)."""

    def __init__(self, op, after):
        self.op, self.after, self.calls = op, after, 0
        self.parameters, self.times, self.box = op.parameters, op.times, op.box
        self.displacement_points, self.velocity_points = (op.displacement_points,
                                                          op.velocity_points)

    def predict(self, theta):
        return self.op.predict(theta)

    def jacobian(self, theta):
        return self.op.jacobian(theta)

    def project(self, data):
        projection, dies = self.op.project(data), self

        class Dying:
            def _count(self, thetas):
                dies.calls += len(np.atleast_2d(thetas))
                if dies.calls > dies.after:
                    raise _Killed

            def sum(self, theta):
                self._count(theta)
                return projection.sum(theta)

            def sums(self, thetas):
                self._count(thetas)
                return projection.sums(thetas)

            def weighted(self, thetas, weights):
                self._count(thetas)
                return projection.weighted(thetas, weights)

        return Dying()


@pytest.mark.filterwarnings("ignore:the chain did not converge")
def test_a_killed_run_resumes_to_the_uninterrupted_chain(toy, rng, tmp_path):
    data, priors, _, _ = _conjugate(toy, rng)
    kw = {"n_walkers": 8, "max_steps": 3000, "check_every": 400, "seed": 5}
    whole = sample_posterior(toy, data, priors, **kw, measure_cost=True)
    # the batched cost is measured after the chain, on calls the run does not count
    assert 0 < whole.run["likelihood"]["batched_s_per_theta"] < 1e-2
    ck = tmp_path / "chain.h5"
    with pytest.raises(_Killed):  # dies in the fourth chunk, after three checkpoints
        # (one batched misfit of 8 walkers per step)
        sample_posterior(_Dies(toy, after=8 * 1500), data, priors, checkpoint=ck, **kw)
    resumed = sample_posterior(toy, data, priors, checkpoint=ck, **kw)
    assert resumed.run["start"] == "checkpoint" and resumed.run["iteration"] == 1200
    np.testing.assert_array_equal(resumed.chain, whole.chain)
    np.testing.assert_array_equal(resumed.log_prob, whole.log_prob)
    # a corrupt checkpoint is reported and the run starts afresh, to the same chain
    ck.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    with pytest.warns(UserWarning, match="unreadable"):
        again = sample_posterior(toy, data, priors, checkpoint=ck, **kw)
    np.testing.assert_array_equal(again.chain, whole.chain)


@pytest.mark.filterwarnings("ignore:the chain did not converge")
def test_posterior_results_write_netcdf_and_plots(toy, rng, tmp_path):
    data, priors, _, cov = _conjugate(toy, rng)
    post = sample_posterior(toy, data, priors, n_walkers=8, max_steps=2000, seed=2)
    table = post.summary()
    assert {"mean", "sd", "ess_bulk", "ess_tail", "r_hat", "mcse_mean"} <= set(table.columns)
    assert post.map["a"] == pytest.approx(post.mean["a"], abs=4 * post.sd["a"])
    import arviz as az

    back = az.from_netcdf(post.to_netcdf(tmp_path / "posterior.nc"))
    np.testing.assert_array_equal(back["posterior"]["a"].values, post.chain[:, :, 0].T)
    paths = post.plot(tmp_path / "plots", marks={"MLE": {"a": 2.0, "b": -1.0}}, crlb=cov,
                      center=TRUTH)
    assert sorted(p.name for p in paths) == ["marginals.png", "pair.png", "trace.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
    with pytest.raises(ValueError, match="`kind` must be 'hdi' or 'eti'"):
        post.interval(0.9, "central")


def test_the_sampler_refuses_an_unknown_proposal_by_name(toy, rng):
    data, priors, _, _ = _conjugate(toy, rng)
    with pytest.raises(ValueError, match=r"`moves` must be one of \('de', 'stretch'\), but "
                                         r"got 'snooker'"):
        sample_posterior(toy, data, priors, moves="snooker")


def test_a_short_chain_warns_and_says_what_was_done(toy, rng):
    data, priors, _, _ = _conjugate(toy, rng)
    with pytest.warns(UserWarning, match="did not converge in 100 steps: the chain is not 50 "
                                         "autocorrelation times long"):
        post = sample_posterior(toy, data, priors, n_walkers=8, max_steps=100, check_every=50)
    assert post.run["stopping"] == "max_steps" and "burn-in" in post.run["message"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(UserWarning, match="posterior not converged"):
            post.diagnostics()


@pytest.mark.slow
def test_simulation_based_calibration_of_the_conjugate_posterior(toy):
    """Truths from the prior, data from the model: deciles of the ranks uniform, coverage 90 %."""
    priors = Priors({"a": Normal(1.0, 1.5), "b": Normal(0.0, 2.0)})

    def simulate(theta, seed):
        clean = toy.predict(theta)
        return Dataset(add_noise(clean, NOISE, np.random.default_rng(1000 + seed)), dict(NOISE))

    # 32 walkers x 500 steps: about 25 autocorrelation times (tau ~ 20 steps)
    cal = simulation_based_calibration(toy, priors, simulate, n_datasets=200, n_walkers=32,
                                       max_steps=500, check_every=500)
    assert np.all(cal.rank_pvalue > 0.01), cal.counts()
    # the exact (conjugate) 90 % intervals of the same datasets: their coverage differs from
    # 90 % by the binomial spread of these 200 truths (sd 2.1 %), the sampler's must not
    # differ from theirs by more than a few datasets whose truth lies near an end
    mu, sd = np.array([1.0, 0.0]), np.array([1.5, 2.0])
    Gu, Gv = toy.Gu.reshape(-1, 2), toy.Gv.reshape(-1, 2)
    cov = np.linalg.inv(Gu.T @ Gu / NOISE["displacement"] + Gv.T @ Gv / NOISE["velocity"]
                        + np.diag(1 / sd**2))
    half = 1.644854 * np.sqrt(np.diag(cov))
    exact = []
    for i, truth in enumerate(cal.truths):
        m = simulate(truth, i).measurements
        g = (Gu.T @ m.displacement.ravel() / NOISE["displacement"]
             + Gv.T @ m.velocity.ravel() / NOISE["velocity"] + mu / sd**2)
        exact.append(np.abs(truth - cov @ g) <= half)
    exact = np.mean(exact, axis=0)
    print("coverage: sampled", cal.coverage, "exact intervals", exact)
    assert np.all(np.abs(cal.coverage - exact) <= 0.02), (cal.coverage, exact)
    assert np.all(np.abs(exact - 0.9) <= 0.065)  # 3 binomial sd: the truths are the prior's


@pytest.mark.slow
def test_the_known_noise_density_is_the_prior_plus_the_gaussian_of_the_residuals(rom):
    from conftest import ROOT

    from bayesart.estimation import simulate
    from bayesart.plan import load_plan
    from bayesart.posterior import LogPosterior

    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    data = simulate(rom.scene, source="same", operator=rom, seed=3)
    density = LogPosterior(rom, data, priors, "known")
    X = priors.sample(np.random.default_rng(1), 40)
    X[0, 0] = 1.0  # outside the prior: -inf
    out = density(X)
    assert out[0] == -np.inf
    m, s2 = data.measurements, data.noise
    for x, value in zip(X[1:], out[1:], strict=True):
        pred = rom.predict(x)
        ll = sum(-0.5 * (np.sum((getattr(m, k) - getattr(pred, k)) ** 2) / s2[k]
                         + getattr(m, k).size * np.log(2 * np.pi * s2[k]))
                 for k in ("displacement", "velocity"))
        assert value == pytest.approx(float(priors.logpdf(x[None])[0]) + ll, rel=1e-9)


def _rom_problem(rom):
    """Priors of inference/posterior.toml, and data of the reduced operator at 15 dB."""
    from conftest import ROOT

    from bayesart.measure.dataset import noise_variances
    from bayesart.plan import load_plan

    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    noise = noise_variances(rom.predict([8e6, 2.0]), {"displacement": 15, "velocity": 15})

    def simulate(theta, seed):
        clean = rom.predict(theta)
        return Dataset(add_noise(clean, noise, np.random.default_rng(2000 + seed)), dict(noise))

    return priors, simulate


@pytest.mark.slow
def test_the_sampled_posterior_equals_a_dense_grid_on_the_reduced_operator(rom):
    """The truth's posterior quantile from the chain against the grid's, and the intervals."""
    priors, simulate = _rom_problem(rom)
    rng = np.random.default_rng(5)
    for i in range(3):
        truth = priors.ordered(rom.parameters).sample(rng, 1)[0]
        data = simulate(truth, i)
        grid = grid_posterior(rom, data, priors, n=151)
        with warnings.catch_warnings():  # 3000 steps are ~90 tau; tau need not settle to 1 %
            warnings.filterwarnings("ignore", message="the chain did not converge")
            post = sample_posterior(rom, data, priors, n_walkers=32, max_steps=3000,
                                    check_every=500, seed=i)
        ess = post.diagnostics(warn=False)["ess_bulk"]
        draws = post.chain.reshape(-1, post.chain.shape[-1])
        for j, p in enumerate(rom.parameters):
            q_chain = float(np.mean(draws[:, j] < truth[j]))
            q_grid = grid.cdf(p, truth[j])
            # Monte-Carlo sd of a chain's quantile: sqrt(q (1 - q) / ess)
            assert abs(q_chain - q_grid) <= 4 * np.sqrt(q_grid * (1 - q_grid) / ess[p]) + 1e-3, p
            lo, hi = grid.interval(0.9)[p]
            assert np.quantile(draws[:, j], 0.05) == pytest.approx(lo, rel=0.05), p
            assert np.quantile(draws[:, j], 0.95) == pytest.approx(hi, rel=0.05), p


@pytest.mark.slow
def test_simulation_based_calibration_on_the_reduced_operator(rom):
    """Truths from the priors of inference/posterior.toml, data from the coarse reduced operator
    at 15 dB: rank deciles uniform and 90 % intervals covering 90 +- 4 % of 400 datasets
    (binomial sd 1.5 %, so a calibrated posterior fails the band with probability < 1 %).
    The misfit is interpolated (its chains equal the exact ones: test_interpolant)."""
    priors, simulate = _rom_problem(rom)
    cal = simulation_based_calibration(rom, priors, simulate, n_datasets=400, n_walkers=32,
                                       max_steps=500, check_every=500,
                                       likelihood="interpolated")
    assert np.all(cal.rank_pvalue > 0.01), cal.counts()
    assert np.all(np.abs(cal.coverage - 0.9) <= 0.04), cal.coverage


@pytest.mark.parametrize("noise", ["known", "marginal", "sample"])
def test_the_trees_pointwise_log_likelihood_sums_to_the_gaussian(toy, rng, noise):
    from bayesart.likelihood.noise import LOG_VAR_NAMES
    from bayesart.posterior.tree import inference_tree

    data, priors, _, _ = _conjugate(toy, rng)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a short chain: its convergence is not the point
        post = sample_posterior(toy, data, priors, noise=noise, n_walkers=8, max_steps=400,
                                check_every=200, seed=1)
    tree = inference_tree(post, toy, data, noise=noise, draws=24, prior_draws=50)
    assert {"posterior", "sample_stats", "observed_data", "prior", "constant_data",
            "thinned"} <= set(tree.children)
    assert {"posterior", "observed_data", "log_likelihood",
            "posterior_predictive"} <= set(tree["thinned"].children)
    np.testing.assert_array_equal(tree["posterior"]["a"].values.T, post.chain[:, :, 0])
    draws = tree["thinned"]["posterior"]["draw"].values
    n = data.n_entries
    for w in (0, 5):
        for d, step in enumerate(draws[:3]):
            theta = post.chain[step, w, :2]
            pred = toy.predict(theta)
            total = 0.0
            for m in ("displacement", "velocity"):
                r2 = float(np.sum((getattr(data.measurements, m) - getattr(pred, m)) ** 2))
                if noise == "known":
                    s2 = data.noise[m]
                elif noise == "sample":
                    s2 = math.exp(post.chain[step, w, post.names.index(
                        LOG_VAR_NAMES[("displacement", "velocity").index(m)])])
                else:  # the conditional maximum-likelihood variance
                    s2 = r2 / n[m]
                total += -0.5 * (r2 / s2 + n[m] * math.log(2 * math.pi * s2))
                got = float(tree["thinned"]["log_likelihood"][m].values[w, d].sum())
                assert got == pytest.approx(-0.5 * (r2 / s2 + n[m] * math.log(2 * math.pi * s2)),
                                            rel=1e-12)  # float64 storage
            if noise != "marginal":  # the sampler's own log-likelihood is the same Gaussian
                lp = post.log_prob[step, w] - float(post.priors.logpdf(theta[None])[0])
                assert total == pytest.approx(lp, rel=1e-5)
    if noise == "known":  # the predictive scatters around each draw's prediction by the noise
        pp = tree["thinned"]["posterior_predictive"]["displacement"].values
        z = [(pp[w, d] - toy.predict(post.chain[s, w, :2]).displacement.ravel())
             / math.sqrt(data.noise["displacement"])
             for w in range(pp.shape[0]) for d, s in enumerate(draws)]
        assert abs(np.std(z) - 1) < 0.1 and abs(np.mean(z)) < 0.1


@pytest.mark.parametrize("n_draws", [50, 98, 100, 5])
def test_calibration_refuses_draw_counts_whose_rank_deciles_are_not_uniform(n_draws):
    # a rank takes n + 1 values; their deciles r * 10 // (n + 1) are equally often hit
    # only when n + 1 is a multiple of 10 (98 draws: deciles of 10 and 9 values)
    for n, uniform in ((99, True), (19, True), (n_draws, False)):
        counts = np.bincount(np.arange(n + 1) * 10 // (n + 1), minlength=10)
        assert bool(counts.min() == counts.max()) == uniform, (n, counts)
    with pytest.raises(ValueError, match=rf"`n_draws` must be 9, 19, 29.*got {n_draws}"):
        simulation_based_calibration(None, None, None, n_draws=n_draws)
