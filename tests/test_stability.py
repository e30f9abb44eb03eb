"""The stability study: every extreme case is right within its tolerance or clearly stopped."""

import json

import numpy as np
import pytest
from conftest import COARSE, MODELS

from bayesart import load_scene
from bayesart import stability as stab
from bayesart.plan import load_plan

PLAN = MODELS.parent / "inference" / "stability.toml"

SMALL = {  # each kind of outcome, on the coarse test scene (the range checks themselves, the
    # under-resolved stiffening and Navier-Stokes that does not converge, are in test_checks
    # and test_flow)
    "stability.groups": ["poisson_ratio", "shear_modulus", "navier_stokes", "identifiability",
                         "snr_db", "measurements"],
    "stability.poisson_ratio": [0.4999], "stability.shear_modulus": [1e3],
    "stability.pressure_drop": [50.0], "stability.snr_db": [15.0, 40.0],
    "stability.noise_free": False, "reduced.tol": 1e-4,
    # data from the inverting model: on this coarse mesh the gap to a finer one biases the
    # 40 dB estimate by more than 4 Cramér-Rao sd (measured 4.4), which the default scene's
    # table shows where it happens
    "data.source": "same",
}
EXPECTED = {  # a-priori outcome of each case and a phrase its message must hold
    "poisson_ratio=0.4999": ("right", ""),
    "shear_modulus=1000": ("warned", "finite-strain solver"),
    "navier_stokes=50": ("right", ""),
    "identifiability=G_s = G_0": ("warned", "not identifiable"),
    "snr_db=15": ("not judged", "the verdict could not fail"),  # box within 4 sd
    "snr_db=40": ("right", ""),
    "measurements=no-velocity": ("right", ""),
    # the velocity alone (60 points) cannot place the estimate outside 4 sd, even at 40 dB
    "measurements=no-displacement": ("not judged", "could not fail"),
    "measurements=none": ("refused", "cannot both be 0"),
    "measurements=one-time": ("right", ""),
}


def test_the_stability_plan_loads_and_bad_values_are_named():
    plan = load_plan(PLAN)
    st = plan.config.stability
    assert st.poisson_ratio[-1] == 0.5 and st.contrast == (1e-3, 1e-2, 0.1, 1, 10, 100, 1e3)
    assert len(stab._cases(st)) == 5 + 6 + 7 + 5 + 1 + 6 + 5 + 1 + 4
    with pytest.raises(ValueError, match=r"`stability.groups`.*'flow'"):
        load_plan(PLAN, {"stability.groups": ["flow"]})
    with pytest.raises(ValueError, match=r"`stability.poisson_ratio`"):
        load_plan(PLAN, {"stability.poisson_ratio": [0.6]})
    with pytest.raises(ValueError, match=r"\[stability\] is for `plan.kind` = 'stability'"):
        load_plan(PLAN, {"plan.kind": "posterior"})


@pytest.mark.slow
def test_every_case_is_right_or_clearly_stopped_and_a_rerun_resumes(rom, tmp_path, monkeypatch):
    scene = load_scene(MODELS / "coronary.toml", COARSE)
    plan = load_plan(PLAN, SMALL)
    summary = stab.run_stability(scene, plan, tmp_path, say=lambda s: None)
    got = {r["case"]: r for r in summary["cases"]}
    assert sorted(got) == sorted(EXPECTED)
    for name, (status, phrase) in EXPECTED.items():
        r = got[name]
        assert r["status"] == status, (name, r)
        assert phrase in r["message"], (name, r["message"])
        if status == "right":
            assert r["error"] <= r["tolerance"]
    assert summary["ok"] and summary["counts"]["fault"] == summary["counts"]["wrong"] == 0
    # conditioning: equilibration takes the SI saddle-point matrix from ~1e23 to ~1e7
    nu = got["poisson_ratio=0.4999"]
    assert nu["condition"] > 1e15 * nu["condition_scaled"]
    assert nu["residual"] < 1e-12 and nu["scaling_change"] < 1e-10
    text = (tmp_path / "report.md").read_text()
    assert "| measurements=none | refused |" in text
    assert json.loads((tmp_path / "summary.json").read_text())["counts"] == summary["counts"]
    # a rerun with resume computes nothing and gives the same table

    def no_run(*args):
        raise AssertionError("a finished case was run again")

    monkeypatch.setattr(stab, "run_case", no_run)
    again = stab.run_stability(scene, plan, tmp_path, resume=True, say=lambda s: None)
    assert again["cases"] == summary["cases"]
    with pytest.raises(ValueError, match="holds another stability run"):
        stab.run_stability(scene, load_plan(PLAN, {**SMALL, "stability.seed": 1}), tmp_path,
                           resume=True)


@pytest.mark.slow  # the coarse reduced operator (minutes on an empty cache)
def test_the_misfit_ratio_is_one_with_the_right_model_and_warns_without(rom):
    from bayesart.estimation import ModelMisfitWarning, misfit_ratio, simulate

    truth = {"G_s": 8e6, "alpha": 2.0}
    data = simulate(rom.scene, truth, seed=4, source="same", operator=rom,
                    snr_db={"displacement": 60.0, "velocity": 60.0})
    right = misfit_ratio(rom, data, [8e6, 2.0])
    for k, r in right.items():  # chi-square over n entries: 1 within 5 sqrt(2 / n)
        n = getattr(data.measurements, k).size
        assert abs(r - 1) < 5 * np.sqrt(2 / n), (k, r)
    with pytest.warns(ModelMisfitWarning, match="displacement residual"):
        wrong = misfit_ratio(rom, data, [8.4e6, 2.0])  # 5 % off: far above 60 dB noise
    # the ratio grows by the squared change of the prediction over the noise, up to the
    # cross term with the noise (sd 2 sqrt(D var) / (n var))
    shift = rom.predict([8.4e6, 2.0]).displacement - rom.predict([8e6, 2.0]).displacement
    n, var = shift.size, data.noise["displacement"]
    D = float(np.sum(shift**2))
    expected = right["displacement"] + D / (n * var)
    assert expected > 2
    assert abs(wrong["displacement"] - expected) < 5 * 2 * np.sqrt(D * var) / (n * var)
