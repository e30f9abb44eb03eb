import json
import math
from pathlib import Path

import numpy as np
import pytest

from bayesart.cli import main
from bayesart.outputs import read_table
from bayesart.plan import load_plan

ROOT = Path(__file__).resolve().parents[1]
PLAN = ROOT / "inference" / "calibration.toml"
COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 60,
          "measurements.displacement_points": 60, "reduced.tol": 1e-4}


def test_a_calibration_plan_is_checked_by_name():
    with pytest.raises(ValueError, match=r"`calibration.error_models` must name entries of "
                                         r"\('none', 'approximation', 'conditional'\), but got "
                                         r"'bias'"):
        load_plan(PLAN, {"calibration.error_models": ["none", "bias"]})
    with pytest.raises(ValueError, match=r"plan section \[calibration\] is for `plan.kind` = "
                                         r"'calibration', but the plan's kind is 'posterior'"):
        load_plan(PLAN, {"plan.kind": "posterior"})
    with pytest.raises(ValueError, match=r"`noise.treatment` must be 'known', but got 'marginal'"):
        load_plan(PLAN, {"noise.treatment": "marginal"})
    plan = load_plan(PLAN)
    assert plan.config.calibration.error_models == ("none", "approximation", "conditional")
    # a grid posterior in four dimensions is refused before any build; the sampler is not
    four = {"parameters.z0": {"kind": "uniform", "low": 5.5, "high": 7.5},
            "parameters.phi0": {"kind": "uniform", "low": -0.4, "high": 0.4}}
    with pytest.raises(ValueError, match=r"`calibration.posterior` = 'grid' computes grid "
                                         r"posteriors of 1 or 2 free parameters, but "
                                         r"\[parameters\] frees 4: G_s, alpha, z0, phi0; set "
                                         r"`calibration.posterior` = 'sampler'"):
        load_plan(PLAN, four)
    assert load_plan(PLAN, {**four, "calibration.posterior": "sampler"}).parameters == (
        "G_s", "alpha", "z0", "phi0")
    with pytest.raises(ValueError, match=r"`calibration.posterior` must be one of 'grid', "
                                         r"'sampler', but got 'nested'"):
        load_plan(PLAN, {"calibration.posterior": "nested"})


def test_a_sampled_rank_is_the_share_of_draws_below_the_truth(rng):
    from scipy import stats

    from bayesart.posterior.calibration import sampled_rank

    draws = rng.normal([0.0, 10.0], [1.0, 2.0], size=(200_000, 2))
    truth = np.array([0.5, 6.0])
    F, covered = sampled_rank(draws, truth, (0.5, 0.9))
    assert F == pytest.approx(stats.norm.cdf([0.5, -2.0]), abs=4e-3)  # 4 sd of a share
    # 0.5 lies inside both intervals of N(0, 1) (+-0.67 and +-1.64); 6 = 10 - 2 sd lies
    # outside both of N(10, 4) (10 +- 1.35 and 10 +- 3.29); 0.8 lies outside the 50 % one
    assert covered.tolist() == [[True, False], [True, False]]
    assert sampled_rank(draws, np.array([0.8, 10.0]), (0.5,))[1].tolist() == [[False, True]]


@pytest.mark.slow
def test_data_from_the_model_itself_give_calibrated_grid_posteriors(tmp_path, capsys):
    # source "same": the grid posteriors of the model's own data are exact posteriors, so
    # coverage is binomial around each probability and the truth's ranks are uniform, at
    # low and at high SNR (where a thin ridge must be resolved); the CSV holds what the
    # summary counts, and --resume reuses the finished SNRs
    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    args = ["run", str(ROOT / "models" / "coronary.toml"), str(PLAN), "--out", str(tmp_path),
            *sets, "--set", "calibration.source=same", "--set", 'calibration.error_models=["none"]',
            "--set", "calibration.datasets=60", "--set", "calibration.snr_db=[15.0, 60.0]"]
    assert main(args) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["source"] == "the model itself" and "calibration: " in out
    cells = s["coverage"]
    assert len(cells) == 2 * 2 * 2  # SNRs x parameters x probabilities
    for c in cells:
        assert c["datasets"] == 60
        assert abs(c["coverage"] - c["probability"]) <= 3 * c["binomial_sd"], c
        assert c["rank_pvalue"] > 1e-3, c
    rows = read_table(tmp_path / "calibration.csv")
    assert len(rows) == 2 * 60
    for c in cells:
        sel = [r for r in rows if r["snr_db"] == c["snr_db"]]
        flag = f"{c['parameter']}_covered_{c['probability']:g}"
        assert np.mean([r[flag] in (True, "True") for r in sel]) == pytest.approx(c["coverage"])
    assert (tmp_path / "coverage.png").stat().st_size > 0
    assert all((tmp_path / f).exists() for f in s["files"]), s["files"]
    assert "# Simulation-based calibration" in (tmp_path / "report.md").read_text()
    assert s["calibrated"] == ("every judged coverage within" in s["verdict"]
                               and "every rank p-value above" in s["verdict"])
    # the plan's misfit is the checked interpolant: it passes its check at 15 dB
    assert {r["likelihood"] for r in rows if r["snr_db"] == 15.0} == {"interpolated"}
    # a run stopped inside an SNR resumes from its last finished chunk, and gets the
    # same rows (each dataset is seeded by its SNR and number)
    (tmp_path / "parts" / "snr_1_2.json").unlink()
    assert main([*args, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "SNR 15 dB: 60 datasets x 1 error models (60 rows done before)" in out
    assert "SNR 60 dB: 60 datasets x 1 error models (40 rows done before)" in out
    again = json.loads((tmp_path / "summary.json").read_text())
    assert [c["coverage"] for c in again["coverage"]] == [c["coverage"] for c in cells]
    assert all(math.isfinite(c["seconds_median"]) for c in cells)


@pytest.mark.slow
def test_sampled_posteriors_rank_the_truth_as_the_grid_does(tmp_path, capsys):
    # calibration.posterior = "sampler" runs emcee on each dataset; on two parameters the
    # same datasets (seeded by SNR and number) give the grid's ranks within the chains'
    # Monte Carlo error (F from thousands of draws, >= 400 effective: sd <= 0.025)
    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    args = ["run", str(ROOT / "models" / "coronary.toml"), str(PLAN), *sets,
            "--set", "calibration.source=same", "--set", 'calibration.error_models=["none"]',
            "--set", "calibration.datasets=4", "--set", "calibration.snr_db=[30.0]",
            "--set", "sampler.max_steps=2500", "--set", "sampler.check_every=500"]
    assert main([*args, "--out", str(tmp_path / "grid")]) == 0
    assert main([*args, "--out", str(tmp_path / "sampler"),
                 "--set", "calibration.posterior=sampler"]) == 0
    capsys.readouterr()
    grid = read_table(tmp_path / "grid" / "calibration.csv")
    chains = read_table(tmp_path / "sampler" / "calibration.csv")
    assert [r["dataset"] for r in grid] == [r["dataset"] for r in chains]
    for g, c in zip(grid, chains, strict=True):
        assert float(c["r_hat_max"]) <= 1.01, c
        for p in ("G_s", "alpha"):
            assert float(c[f"{p}_truth"]) == float(g[f"{p}_truth"])
            assert abs(float(c[f"{p}_rank"]) - float(g[f"{p}_rank"])) <= 0.1, (p, g, c)
    s = json.loads((tmp_path / "sampler" / "summary.json").read_text())
    met = sum(c["converged"] in (True, "True") for c in chains)
    assert {c["converged"] for c in s["coverage"]} == {met}
    assert f"emcee posteriors (32 walkers, at most 2500 steps; {met} of 4 chains met the " \
        "stopping rule" in (tmp_path / "sampler" / "report.md").read_text()
