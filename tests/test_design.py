import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from bayesart.design import criterion_value, optimal_design


def _regression_blocks(x, degree):
    """Information of one observation y = sum_j theta_j x^j + noise at each x (unit noise)."""
    a = np.vander(x, degree + 1, increasing=True)
    return np.einsum("ni,nj->nij", a, a)


def test_d_optimal_quadratic_regression_puts_a_third_at_each_end_and_the_middle():
    # the D-optimal design of a quadratic on [-1, 1] is weight 1/3 at -1, 0, 1 (Kiefer);
    # with ten copies of each grid point, 30 observations are ten at each
    x = np.repeat(np.linspace(-1, 1, 21), 10)
    d = optimal_design(_regression_blocks(x, 2), 30, "D")
    assert sorted(set(np.round(x[d.chosen], 12))) == [-1.0, 0.0, 1.0]
    assert np.bincount(np.searchsorted([-1.0, 0.0, 1.0], x[d.chosen])).tolist() == [10, 10, 10]
    # the relaxation's optimum is this design too: the bound closes on it
    M = sum(np.outer(v, v) for v in np.vander([-1.0, 0.0, 1.0], 3, increasing=True)) * 10
    assert d.value == pytest.approx(math.log(np.linalg.det(M)), abs=1e-6)
    assert 0 <= d.gap < 1e-3, d.gap


def test_c_optimal_slope_puts_half_at_each_end():
    x = np.repeat(np.linspace(-1, 1, 11), 8)
    d = optimal_design(_regression_blocks(x, 1), 16, "c", target=1)
    assert sorted(x[d.chosen].tolist()) == [-1.0] * 8 + [1.0] * 8
    assert -d.value == pytest.approx(1 / 16)  # Var(slope) = 1 / sum x^2
    assert d.gap < 1e-6


@pytest.mark.parametrize("criterion", ["D", "A", "c"])
def test_the_optimum_over_all_subsets_lies_between_the_design_and_its_bound(criterion, rng):
    # small random problems, where every 4-subset of 12 candidates can be tried
    for _ in range(5):
        G = rng.standard_normal((12, 3, 2)) * rng.uniform(0.1, 2.0, (12, 1, 1))
        B = np.einsum("nri,nrj->nij", G, G)
        base = 0.05 * np.eye(2)
        d = optimal_design(B, 4, criterion, base=base, scale=[2.0, 0.5], target=0)
        best = max(criterion_value(base + B[list(S)].sum(axis=0), criterion, [2.0, 0.5], 0)
                   for S in itertools.combinations(range(12), 4))
        assert d.value <= best + 1e-12
        assert best <= d.upper_bound + 1e-9
        greedy = optimal_design(B, 4, criterion, base=base, scale=[2.0, 0.5], target=0,
                                exchange=False)
        assert d.value >= greedy.value - 1e-12  # exchanges never lose


def test_a_bayesian_design_averages_the_criterion_over_the_draws(rng):
    G = rng.standard_normal((3, 40, 2, 2))
    B = np.einsum("mnri,mnrj->mnij", G, G)
    d = optimal_design(B, 5, "D")
    F = B[:, d.chosen].sum(axis=1)
    assert d.value == pytest.approx(np.mean(np.linalg.slogdet(F)[1]), rel=1e-6)
    np.testing.assert_allclose(d.information, F)


@pytest.mark.parametrize("kwargs, message", [
    ({"n": 0}, r"`n` must be an integer in \[1, 10\]"),
    ({"n": 3, "criterion": "E"}, r"`criterion` must be one of \('D', 'A', 'c'\), but got 'E'"),
    ({"n": 3, "criterion": "c"}, r"the 'c' criterion needs `target`"),
    ({"n": 3, "scale": [1.0, 0.0]}, r"`scale` must be 2 non-zero values"),
])
def test_bad_design_arguments_are_named(kwargs, message):
    B = np.tile(np.eye(2), (10, 1, 1))
    with pytest.raises(ValueError, match=message):
        optimal_design(B, **kwargs)


@pytest.mark.slow
def test_point_designs_on_the_reduced_operator(rom):
    # the coarse operator's 60 displacement points are the candidates, its velocity measured
    from bayesart.design import (
        design_points,
        point_information,
        sd_along,
        snr_needed,
    )
    from bayesart.estimation.crlb import cramer_rao, fisher_information

    snr = {"displacement": 15.0, "velocity": 15.0}
    d = design_points(rom, 10, snr, n_random=20)
    theta = d.theta[0]
    # the blocks add up to the package's Fisher information of every point (two paths)
    full = fisher_information(rom, theta, d.noise)
    np.testing.assert_allclose(d.base[0] + d.blocks[0].sum(axis=0),
                               full["displacement"] + full["velocity"], rtol=1e-10)
    np.testing.assert_allclose(d.base[0], full["velocity"], rtol=1e-10)
    # all candidates in any order give the bound of all points
    every = sd_along(np.arange(60), d.blocks[0], d.base[0], theta, d.parameters)[-1]
    np.testing.assert_allclose(every, np.sqrt(cramer_rao(rom, theta, d.noise).relative_crlb),
                               rtol=1e-8)
    # the chosen points are the operator's, the criterion beats every random placement
    np.testing.assert_array_equal(d.points, rom.displacement_points[d.design.chosen])
    assert d.design.value >= d.random_value.max()
    assert d.design.value <= d.design.upper_bound
    assert np.all(d.sd < d.random_median_sd), (d.sd, d.random_median_sd)
    # the SNR that meets a target: the bound's sd scales with the noise's
    target = 0.5 * d.sd[0]
    s = snr_needed(d.sd[0], 15.0, target)
    assert s == pytest.approx(15.0 + 20 * math.log10(2))
    noise = {k: v * 10 ** (-(s - 15.0) / 10) for k, v in d.noise.items()}
    Bu, Fv = point_information(rom, theta, noise)
    sd = sd_along(d.design.chosen, Bu, Fv, theta, d.parameters)[-1]
    assert sd[0] == pytest.approx(target, rel=1e-9)
    # (point, time) candidates: each point's blocks over the times add up to its block
    p = len(rom.times)
    Bt, _ = point_information(rom, theta, d.noise, per_time=True)
    np.testing.assert_allclose(Bt.reshape(60, p, 2, 2).sum(axis=1), d.blocks[0], rtol=1e-12)
    # Doppler points and their times, the displacement measured anyway
    v = design_points(rom, 5, snr, modality="velocity", per_time=True, n_random=3)
    np.testing.assert_allclose(v.base[0] + v.blocks[0].sum(axis=0),
                               full["displacement"] + full["velocity"], rtol=1e-10)
    np.testing.assert_allclose(v.base[0], full["displacement"], rtol=1e-10)
    i, j = np.divmod(v.design.chosen, p)
    np.testing.assert_array_equal(v.points, rom.velocity_points[i])
    np.testing.assert_array_equal(v.times, np.asarray(rom.times)[j])
    with pytest.raises(ValueError, match=r"`modality` must be one of \('displacement', "
                                         r"'velocity'\), but got 'pressure'"):
        design_points(rom, 5, snr, modality="pressure")
    with pytest.raises(ValueError, match=r"`n` must be an integer in \[1, 60\]"):
        design_points(rom, 61, snr)
    with pytest.raises(ValueError, match=r"`target` must be one of the free parameters"):
        design_points(rom, 5, snr, criterion="c", target="z0")


@pytest.mark.parametrize("criterion", ["D", "A", "c"])
def test_a_design_does_not_depend_on_the_parameters_units(criterion, rng):
    # G_s in Pa and alpha in mm^-2 put the information's entries 1e12 apart: the chosen
    # points, the relative variances and the whole greedy order must not notice
    G = rng.standard_normal((200, 4, 2)) * rng.uniform(0.1, 2.0, (200, 1, 1))
    B = np.einsum("nri,nrj->nij", G, G)
    theta = np.array([8.0, 2.0])
    D = np.array([1e6, 1e-6])  # new units: theta' = D theta, F' = F / (D D^T)
    a = optimal_design(B, 200, criterion, scale=theta, target=0, exchange=False,
                       frank_wolfe=0)
    b = optimal_design(B / np.outer(D, D), 200, criterion, scale=D * theta, target=0,
                       exchange=False, frank_wolfe=0)
    np.testing.assert_array_equal(a.order, b.order)
    assert sorted(a.order.tolist()) == list(range(200))  # every candidate, once
    c = optimal_design(B / np.outer(D, D), 20, criterion, scale=D * theta, target=0)
    d = optimal_design(B, 20, criterion, scale=theta, target=0)
    np.testing.assert_array_equal(c.chosen, d.chosen)
    if criterion != "D":  # log det shifts by the constant -2 log det D
        assert c.value == pytest.approx(d.value, rel=1e-9)


def _linear_problem(rng):
    from bayesart import Priors
    from bayesart.verification.linear import LinearOperator

    op = LinearOperator(rng.standard_normal((15, 3, 2, 2)), rng.standard_normal((4, 3, 2, 2)))
    theta = np.array([3.0, 1.5])
    priors = Priors({"G_s": {"kind": "uniform", "low": -40.0, "high": 50.0},
                     "alpha": {"kind": "uniform", "low": -40.0, "high": 40.0}})
    return op, theta, priors


def test_a_linear_model_forecasts_the_cramer_rao_sd_for_every_dataset(rng):
    # y = G theta + noise with a flat prior far wider than the likelihood: every
    # posterior is Gaussian with covariance F^-1, whatever the data; the midpoint rule
    # on the zoomed grid (about 6.4 sd each side) integrates a Gaussian's moments to
    # exponential accuracy (seen: 4e-12)
    from bayesart.design import forecast_posterior_sd

    op, theta, priors = _linear_problem(rng)
    noise = {"displacement": 0.3, "velocity": 0.5}
    f = forecast_posterior_sd(op, theta, noise, priors, datasets=4, seed=3)
    G = np.concatenate([op.Gu.reshape(-1, 2) / np.sqrt(0.3), op.Gv.reshape(-1, 2) / np.sqrt(0.5)])
    exact = np.sqrt(np.diag(np.linalg.inv(G.T @ G))) / theta
    np.testing.assert_allclose(f.cramer_rao_sd, exact, rtol=1e-10)
    assert f.sd.shape == (4, 2)
    np.testing.assert_allclose(f.sd, np.broadcast_to(exact, (4, 2)), rtol=1e-9)
    again = forecast_posterior_sd(op, theta, noise, priors, datasets=4, seed=3)
    np.testing.assert_array_equal(again.sd, f.sd)  # its own noise stream, seeded
    d = f.as_dict()
    assert d["datasets"] == 4 and d["G_s"]["forecast_sd"] == pytest.approx(f.mean[0])


def test_a_forecast_refuses_what_its_grid_cannot_hold(rng):
    from bayesart.design import forecast_posterior_sd

    op, theta, priors = _linear_problem(rng)
    noise = {"displacement": 0.3, "velocity": 0.5}
    with pytest.raises(ValueError, match=r"`theta` must hold 2 finite values \('G_s', 'alpha'\)"):
        forecast_posterior_sd(op, [3.0], noise, priors)
    with pytest.raises(ValueError, match="`datasets` must be an integer >= 1, but got 0"):
        forecast_posterior_sd(op, theta, noise, priors, datasets=0)


@pytest.mark.slow
def test_a_design_checked_by_monte_carlo(rom, tmp_path):
    # the operator built at the chosen points predicts the design's own bound (two paths:
    # the candidates' blocks, and a new point set's Jacobian); datasets there get estimates
    from conftest import COARSE

    from bayesart import Priors, load_scene
    from bayesart.design import design_points
    from bayesart.design.check import check_design

    scene = load_scene(Path(__file__).parents[1] / "models" / "coronary.toml", COARSE)
    snr = {"displacement": 20.0, "velocity": 20.0}
    d = design_points(rom, 12, snr, n_random=0)
    priors = Priors({"G_s": {"kind": "uniform", "low": 3e6, "high": 1.5e7},
                     "alpha": {"kind": "log-uniform", "low": 0.2, "high": 10.0}})
    c = check_design(scene, d, rom, priors, 3, tmp_path, tol=1e-4,
                     sampler={"tau_multiple": 20.0})
    np.testing.assert_allclose(c.predicted_sd["design"], d.sd, rtol=1e-8)
    np.testing.assert_allclose(c.forecast["design"].cramer_rao_sd, d.sd, rtol=1e-8)
    assert np.all(c.predicted_sd["random"] > d.sd)  # 12 random points know less
    s = c.summary()
    for place in ("design", "random"):
        assert c.posterior_sd[place].shape == (3, 2) and np.all(c.posterior_sd[place] > 0)
        assert np.all((c.mle[place][:, 0] >= 3e6) & (c.mle[place][:, 0] <= 1.5e7))
        assert s[place]["G_s"]["ratio"] == pytest.approx(
            c.posterior_sd[place][:, 0].mean() / c.predicted_sd[place][0])
        assert s[place]["alpha"]["forecast_ratio"] == pytest.approx(
            c.posterior_sd[place][:, 1].mean() / c.forecast[place].mean[1])
    per_time = design_points(rom, 12, snr, per_time=True, n_random=0)
    with pytest.raises(ValueError, match="needs a design of points measured at every time"):
        check_design(scene, per_time, rom, priors, 3, tmp_path)


def test_the_written_rank_is_the_greedy_step_or_n_for_an_exchange():
    from bayesart.design.workflow import _greedy_rank

    for seed in range(20):  # a problem where an exchange changes the greedy's choice
        G = np.random.default_rng(seed).standard_normal((30, 3, 2))
        d = optimal_design(np.einsum("nri,nrj->nij", G, G), 5)
        if d.exchanges:
            break
    assert d.exchanges > 0
    rank = _greedy_rank(d)
    order = d.order.tolist()
    for c, r in zip(d.chosen, rank, strict=True):
        assert r == (order.index(c) if c in order else 5)
