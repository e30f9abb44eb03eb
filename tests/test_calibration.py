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
    assert "Calibration under misspecification" in (tmp_path / "report.md").read_text()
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
    assert all(math.isfinite(c["grid_seconds_median"]) for c in cells)
