"""Model evidence: the dense grid's and dynesty's log Z against the closed form."""

import numpy as np
import pytest
from scipy import stats

from bayesart.estimation import Dataset
from bayesart.measure.dataset import add_noise
from bayesart.posterior import Normal, Priors, bayes_factor, grid_posterior, nested_evidence
from bayesart.verification.linear import LinearOperator

NOISE = {"displacement": 0.04, "velocity": 0.25}
TRUTH = np.array([2.0, -1.0])
PRIORS = Priors({"a": Normal(1.0, 1.5), "b": Normal(0.0, 2.0)})


def _linear(rng, scale=1.0):
    Gu = scale * 0.3 * rng.standard_normal((6, 3, 2, 2))
    Gv = scale * 0.2 * rng.standard_normal((8, 3, 2, 2))
    return LinearOperator(Gu, Gv, parameters=("a", "b"))


def _exact_log_evidence(op, data):
    """y ~ N(b + G mu, Sigma_noise + G S G^T) for the linear model under normal priors."""
    G = np.vstack([op.Gu.reshape(-1, 2), op.Gv.reshape(-1, 2)])
    y = np.concatenate([data.measurements.displacement.ravel(),
                        data.measurements.velocity.ravel()])
    noise = np.concatenate([np.full(op.Gu[..., 0].size, NOISE["displacement"]),
                            np.full(op.Gv[..., 0].size, NOISE["velocity"])])
    mu, S = np.array([1.0, 0.0]), np.diag([1.5**2, 2.0**2])
    b = np.concatenate([op.bu.ravel(), op.bv.ravel()])
    return stats.multivariate_normal(b + G @ mu, np.diag(noise) + G @ S @ G.T).logpdf(y)


def test_grid_and_nested_evidence_equal_the_closed_form(rng):
    op = _linear(rng)
    data = Dataset(add_noise(op.predict(TRUTH), NOISE, rng), dict(NOISE))
    exact = _exact_log_evidence(op, data)
    grid = grid_posterior(op, data, PRIORS, n=201)
    # the midpoint rule on 201 cells a side (measured 1.8e-6)
    assert grid.log_evidence == pytest.approx(exact, abs=1e-5)
    assert grid.log_evidence_spread < 1e-5
    nested = nested_evidence(op, data, PRIORS, n_live=400, seed=1)
    print(f"log Z exact {exact:.4f}, grid {grid.log_evidence:.4f}, nested "
          f"{nested.log_evidence:.4f} +- {nested.log_evidence_err:.4f} ({nested.n_calls} calls)")
    assert abs(nested.log_evidence - exact) < 3 * nested.log_evidence_err
    assert 0.02 < nested.log_evidence_err < 0.5  # about sqrt(H / n_live), not a formality
    # its weighted points are the posterior: mean and sd against the grid's
    for p in ("a", "b"):
        assert nested.mean[p] == pytest.approx(grid.mean[p], abs=0.1 * grid.sd[p])
        assert nested.sd[p] == pytest.approx(grid.sd[p], rel=0.1)


def test_bayes_factor_of_two_linear_models_equals_the_closed_form(rng):
    """Data from model 1: the evidence favours it over one with a displacement offset."""
    one = _linear(rng)
    other = LinearOperator(one.Gu, one.Gv, parameters=("a", "b"),
                           offset_displacement=0.15 * rng.standard_normal(one.Gu.shape[:3]))
    data = Dataset(add_noise(one.predict(TRUTH), NOISE, rng), dict(NOISE))
    z1, z0 = (grid_posterior(m, data, PRIORS, n=201).log_evidence for m in (one, other))
    exact = _exact_log_evidence(one, data) - _exact_log_evidence(other, data)
    bf = bayes_factor(z1, 0.0, z0, 0.0, prior_odds=0.25)
    assert bf["log_bayes_factor"] == pytest.approx(exact, abs=1e-5)
    assert 1 < bf["log_bayes_factor"] < 30, bf
    # posterior odds are prior odds times the Bayes factor
    p = bf["probability"]
    assert p / (1 - p) == pytest.approx(0.25 * np.exp(exact), rel=1e-6)


def test_evidence_refuses_improper_noise_and_bad_settings(rng):
    op = _linear(rng)
    data = Dataset(add_noise(op.predict(TRUTH), NOISE, rng), dict(NOISE))
    with pytest.raises(ValueError, match="`noise` must be 'known' or 'marginal'"):
        nested_evidence(op, data, PRIORS, noise="sample")
    with pytest.raises(ValueError, match=r"`n_live` must be an integer >= 10, but got 5"):
        nested_evidence(op, data, PRIORS, n_live=5)
    with pytest.raises(ValueError, match="`prior_odds` must be positive"):
        bayes_factor(0.0, 0.0, 0.0, 0.0, prior_odds=0.0)


@pytest.mark.slow  # the coarse reduced operator (a minute)
def test_the_healthy_wall_is_the_spot_model_at_g_s_equal_g_0(rom, rng):
    """At G_s = G_0 the spot has no amplitude: every alpha predicts the same healthy wall."""
    from bayesart.evidence import healthy_theta
    from bayesart.posterior import LogUniform, Uniform

    priors = Priors({"G_s": Uniform(3e6, 1.5e7), "alpha": LogUniform(0.2, 10.0)})
    theta = healthy_theta(rom.scene, priors, rom.parameters)[0]
    assert theta[0] == rom.scene.values["wall.shear_modulus"]["G_0"]
    a = rom.predict(theta)
    for alpha in (0.3, 7.0):
        b = rom.predict([theta[0], alpha])
        for m in ("displacement", "velocity"):
            np.testing.assert_allclose(getattr(b, m), getattr(a, m), rtol=0,
                                       atol=1e-12 * np.abs(getattr(a, m)).max())


def test_detect_plan_refuses_a_prior_that_leaves_out_the_healthy_wall(models_dir):
    from bayesart import load_scene
    from bayesart.evidence import check_healthy_in_prior
    from bayesart.plan import load_plan

    plan = load_plan(models_dir.parent / "inference" / "detect.toml",
                     {"parameters.G_s": {"kind": "uniform", "low": 7e6, "high": 1.5e7}})
    with pytest.raises(ValueError, match=r"G_s = G_0 = 6e\+06 Pa .* support \[7e\+06, 1.5e\+07\]"):
        check_healthy_in_prior(load_scene(models_dir / "coronary.toml"), plan.priors)
    with pytest.raises(ValueError, match=r"`evidence.compare` needs `noise.treatment` 'known' or "
                                         r"'marginal'"):
        load_plan(models_dir.parent / "inference" / "detect.toml", {"noise.treatment": "sample"})


@pytest.mark.slow
def test_detect_run_finds_the_spot_and_the_healthy_wall(rom, tmp_path):
    """The run's evidences on the coarse scene: nested sampling agrees with the grid within
    3 of its sd, the spot's data favour the spot and a healthy wall's data the healthy wall."""
    import json

    from conftest import COARSE, MODELS

    from bayesart import load_scene
    from bayesart.plan import load_plan
    from bayesart.run import run_plan

    found = {}
    for label, G_s in (("spot", 1.0e7), ("healthy", 6e6)):
        scene = load_scene(MODELS / "coronary.toml", {**COARSE, "wall.shear_modulus.G_s": G_s})
        plan = load_plan(MODELS.parent / "inference" / "detect.toml",
                         {"reduced.tol": 1e-4, "data.source": "same", "sampler.walkers": 16,
                          "evidence.live_points": 200, "output.displacement_series": False})
        run_plan(scene, plan, tmp_path / label)
        s = json.loads((tmp_path / label / "summary.json").read_text())
        ev = s["evidence"]
        assert abs(ev["grid"]["in_sd"]) < 3, ev
        found[label] = ev["log_bayes_factor"]
        assert "Is there a stiff spot?" in (tmp_path / label / "report.md").read_text()
        assert not (tmp_path / label / "evidence.dynesty").exists()
    assert found["spot"] > 5 and found["healthy"] < 0, found


def test_roc_auc_counts_pairs_and_its_error_matches_monte_carlo(rng):
    from bayesart.detection import roc_auc

    a, _ = roc_auc(np.array([1.0, 2.0, 3.0]), np.array([0.0, 2.5]))
    assert a == pytest.approx(4 / 6)
    assert roc_auc(np.array([1.0]), np.array([1.0]))[0] == 0.5  # a tie counts one half
    # two normal classes a distance d apart: AUC = Phi(d / sqrt 2); the spread of the
    # empirical AUC over 2000 replicates against Hanley and McNeil's standard error
    d, n = 1.0, 60
    aucs, ses = [], []
    for _ in range(2000):
        auc, se = roc_auc(rng.normal(d, 1, n), rng.normal(0, 1, n))
        aucs.append(auc)
        ses.append(se)
    assert np.mean(aucs) == pytest.approx(stats.norm.cdf(d / np.sqrt(2)), abs=0.005)
    assert np.mean(ses) == pytest.approx(np.std(aucs), rel=0.1)
    with pytest.raises(ValueError, match="must hold a score each"):
        roc_auc(np.array([]), np.array([1.0]))


@pytest.mark.slow
def test_detection_plan_writes_its_roc_and_resumes(rom, tmp_path, capsys):
    """Coarse scene, 10 + 10 datasets at two SNRs: the spots' log B beat the healthy walls'
    more often at the higher SNR, the outputs are written, and a resumed run keeps the parts."""
    import json

    from conftest import COARSE, MODELS

    from bayesart.cli import main

    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    args = ["run", str(MODELS / "coronary.toml"),
            str(MODELS.parent / "inference" / "detect_roc.toml"), "--out", str(tmp_path), *sets,
            "--set", "reduced.tol=1e-4", "--set", "detection.datasets=10",
            "--set", "detection.snr_db=[0.0, 40.0]"]
    assert main(args) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    low, high = s["per_snr"]
    assert high["auc"] > low["auc"] and high["auc"] > 0.8, s["per_snr"]
    assert {"detection.csv", "roc.png", "report.md"} <= set(s["files"])
    for f in s["files"]:  # every file the summary names (as PlanRun.files gives them)
        assert (tmp_path / f).exists(), f
    first = (tmp_path / "parts" / "snr_1_spot_0.json").read_text()
    (tmp_path / "parts" / "snr_0_healthy_0.json").unlink()
    assert main([*args, "--resume"]) == 0
    assert (tmp_path / "parts" / "snr_1_spot_0.json").read_text() == first
    assert json.loads((tmp_path / "summary.json").read_text())["per_snr"] == s["per_snr"]


def test_the_healthy_evidence_with_g_0_free_equals_the_closed_form(rng):
    """Healthy: G_s = G_0, so y = b + (g_s + g_0) G_0 is linear in G_0, whose normal prior
    makes the evidence Gaussian, N(b + g mu, Sigma + s^2 g g^T)."""
    from bayesart.evidence import healthy_evidence
    from bayesart.posterior import LogPosterior

    Gu = 0.3 * rng.standard_normal((6, 3, 2, 2))
    Gv = 0.2 * rng.standard_normal((8, 3, 2, 2))
    op = LinearOperator(Gu, Gv, parameters=("G_s", "G_0"))
    priors = Priors({"G_s": Normal(3.0, 0.5), "G_0": Normal(3.0, 0.3)})
    data = Dataset(add_noise(op.predict([3.2, 3.2]), NOISE, rng), dict(NOISE))
    h = healthy_evidence(LogPosterior(op, data, priors), scene=None)
    g = np.concatenate([Gu.sum(axis=3).ravel(), Gv.sum(axis=3).ravel()])
    y = np.concatenate([data.measurements.displacement.ravel(),
                        data.measurements.velocity.ravel()])
    noise = np.concatenate([np.full(Gu[..., 0].size, NOISE["displacement"]),
                            np.full(Gv[..., 0].size, NOISE["velocity"])])
    exact = stats.multivariate_normal(3.0 * g, np.diag(noise) + 0.3**2 * np.outer(g, g)).logpdf(y)
    assert h["log_evidence"] == pytest.approx(exact, abs=1e-4)
    assert h["spread"] < 1e-4
    assert h["theta"][0] == h["theta"][1] == h["G_0"]


def test_the_evidence_is_the_density_of_the_data_with_weights_and_an_error_model(rng):
    """Per-entry sds and an approximation-error model: log Z = log N(y; mean, covariance)
    with y = S (G theta + b + e_bar) + noise, covariance diag(sigma_k^2) + S C_e S^T +
    G P G^T under the normal priors; the grid to 1e-6, dynesty within three of its sd."""
    from bayesart.likelihood import ModelError
    from bayesart.measure.observation import Observation

    op = _linear(rng)
    clean = op.predict(TRUTH)
    E = {"displacement": 0.1 * rng.standard_normal((6, op.Gu[..., 0].size)) + 0.05,
         "velocity": 0.3 * rng.standard_normal((6, op.Gv[..., 0].size))}
    error = ModelError.from_discrepancies(E, energy=1.0)
    y = add_noise(clean, NOISE, rng)
    sigma = {m: np.sqrt(NOISE[m]) * rng.uniform(0.6, 1.5, np.shape(getattr(y, m)))
             for m in NOISE}
    obs = Observation.entries(y, sigma)
    data = Dataset(y, {m: obs.rows(m).reference_variance for m in NOISE}, observation=obs,
                   model_error=error)
    G = np.vstack([op.Gu.reshape(-1, 2), op.Gv.reshape(-1, 2)])
    b = np.concatenate([op.bu.ravel(), op.bv.ravel()])
    values = np.concatenate([y.displacement.ravel(), y.velocity.ravel()])
    sd = np.concatenate([sigma["displacement"].ravel(), sigma["velocity"].ravel()])
    e_bar = np.concatenate([error.mean[m] for m in ("displacement", "velocity")])
    C = np.zeros((len(values), len(values)))
    nu = op.Gu[..., 0].size
    for m, cut in (("displacement", slice(0, nu)), ("velocity", slice(nu, None))):
        U, lam = error.basis[m], error.variances[m]
        C[cut, cut] = (U * lam) @ U.T
    mu, P = np.array([1.0, 0.0]), np.diag([1.5**2, 2.0**2])
    exact = stats.multivariate_normal(b + e_bar + G @ mu,
                                      np.diag(sd**2) + C + G @ P @ G.T).logpdf(values)
    # the entries' rows are in the dense order (points, components, times) of each modality
    rows_u = obs.rows("displacement").matrix.toarray()
    assert np.array_equal(rows_u, np.eye(nu))
    grid = grid_posterior(op, data, PRIORS, n=401)
    print(f"log Z exact {exact:.6f}, grid {grid.log_evidence:.6f}")
    assert grid.log_evidence == pytest.approx(exact, abs=1e-6)
    nested = nested_evidence(op, data, PRIORS, n_live=400, seed=2)
    print(f"nested {nested.log_evidence:.4f} +- {nested.log_evidence_err:.4f}")
    assert abs(nested.log_evidence - exact) < 3 * nested.log_evidence_err
