"""Monte-Carlo studies: plans, trials on dask, resume, and the subsets of points they sweep."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import COARSE

from bayesart import load_scene
from bayesart.cli import main
from bayesart.likelihood import GaussianMisfit
from bayesart.plan import load_plan
from bayesart.study import TIMING_COLUMNS, read_table, run_study

ROOT = Path(__file__).resolve().parents[1]
STUDIES = {"snr_velocity": "snr_db_velocity", "snr_displacement": "snr_db_displacement",
           "snr_one_parameter": "snr_db", "points_velocity": "velocity_points",
           "points_displacement": "displacement_points", "error_vs_runtime": "basis_size"}

SMALL = """
[plan]
name = "small"
kind = "study"
description = "a small study for the tests"
[parameters]
G_s = {kind = "uniform", low = 3e6, high = 1.5e7}
alpha = {kind = "log-uniform", low = 0.2, high = 10.0}
[data]
source = "same"
[estimators]
methods = ["ls-trust-region", "mle"]
[study]
sweep = "snr_db"
values = [10, 30]
trials = 3
posterior_steps = 200
[reduced]
tol = 1e-4
"""


@pytest.fixture
def small_plan(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.mark.parametrize("name", STUDIES)
def test_the_study_plans_load(name):
    plan = load_plan(ROOT / "inference" / f"{name}.toml")
    assert plan.values["plan"]["kind"] == "study"
    assert plan.values["study"]["sweep"] == STUDIES[name]
    assert plan.parameters == (("G_s",) if name == "snr_one_parameter" else ("G_s", "alpha"))
    assert len(plan.values["study"]["values"]) >= 3


@pytest.mark.parametrize("override, message", [
    ({"study.sweep": "mesh"}, r"plan key `study.sweep` must be one of 'snr_db_velocity'"),
    ({"study.values": []}, r"plan key `study.values` must be a non-empty list"),
    ({"study.values": [10, 10]}, r"must not repeat a value"),
    ({"study.sweep": "velocity_points", "study.values": [100, 2.5]},
     r"`study.values` must be whole numbers >= 1 of velocity points, but got 2.5"),
    ({"study.posterior_mean": "yes"}, r"`study.posterior_mean` must be true or false"),
    ({"study.trials": 0}, r"`study.trials` must be an integer in \[1, 1e\+06\]"),
    ({"plan.kind": "posterior"}, r"plan section \[study\] is for `plan.kind` = 'study'"),
])
def test_bad_study_values_are_named(small_plan, override, message):
    with pytest.raises(ValueError, match=message):
        load_plan(small_plan, override)


def test_a_study_without_a_sweep_is_refused(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(SMALL.replace('sweep = "snr_db"\n', ""))
    with pytest.raises(ValueError, match=r"plan key `study.sweep` is required"):
        load_plan(path)


def test_a_points_sweep_beyond_the_scene_is_refused_before_any_work(small_plan, models_dir,
                                                                     tmp_path, monkeypatch):
    from bayesart.reduced import ReducedOperator

    def no_build(*args, **kwargs):
        raise AssertionError("the reduced operator was built before the plan was checked")

    monkeypatch.setattr(ReducedOperator, "build", no_build)
    plan = load_plan(small_plan, {"study.sweep": "displacement_points",
                                  "study.values": [100, 500]})
    scene = load_scene(models_dir / "coronary.toml", COARSE)
    with pytest.raises(ValueError, match=r"asks for up to 500 points, but scene key "
                                         r"`measurements.displacement_points` gives 60"):
        run_study(scene, plan, tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_subsets_of_points_predict_the_same_values(rom, rng):
    du = np.sort(rng.choice(rom.n_displacement, 17, replace=False))
    dv = np.sort(rng.choice(rom.n_velocity, 23, replace=False))
    sub = rom.observing(du, dv)
    theta = [8e6, 1.5]
    whole, part = rom.predict(theta), sub.predict(theta)
    np.testing.assert_array_equal(part.displacement_points, whole.displacement_points[du])
    np.testing.assert_allclose(part.displacement, whole.displacement[du], rtol=1e-12, atol=0)
    np.testing.assert_allclose(part.velocity, whole.velocity[dv], rtol=1e-12, atol=0)
    cut = whole.subset(du, dv)
    np.testing.assert_array_equal(cut.velocity, whole.velocity[dv])
    Ju, Jv = sub.jacobian(theta)
    Wu, Wv = rom.jacobian(theta)
    np.testing.assert_allclose(Ju, Wu[du], rtol=1e-10, atol=1e-12 * np.abs(Wu).max())
    np.testing.assert_allclose(Jv, Wv[dv], rtol=1e-10, atol=1e-12 * np.abs(Wv).max())
    # the projected likelihood of the subset equals the direct sum over its entries
    noisy = whole.subset(du, dv)
    ss = GaussianMisfit(sub, noisy).sums(np.array([[9e6, 1.0]]))[0]
    direct = sub.project(noisy).direct([9e6, 1.0])
    np.testing.assert_allclose(ss, direct, rtol=1e-8)
    with pytest.raises(ValueError, match=r"`velocity` indices must lie in \[0, 59\]"):
        rom.observing(velocity=[0, 60])


@pytest.mark.slow
def test_one_time_instant_predicts_that_column(rom):
    theta = [8e6, 1.5]
    whole = rom.predict(theta)
    for keep in ([2], [0, 3]):
        sub = rom.observing(times=keep)
        part = sub.predict(theta)
        np.testing.assert_array_equal(part.times, whole.times[keep])
        np.testing.assert_allclose(part.displacement, whole.displacement[..., keep], rtol=1e-12)
        np.testing.assert_allclose(part.velocity, whole.velocity[..., keep], rtol=1e-12)
        cut = whole.subset(times=keep)
        ss = GaussianMisfit(sub, cut).sums(np.array([[9e6, 1.0]]))[0]
        np.testing.assert_allclose(ss, sub.project(cut).direct([9e6, 1.0]), rtol=1e-8)
        # the bound's absolute size on fewer columns is at most that on all of them
        kept = sub.error_bound(theta).displacement * np.linalg.norm(part.displacement)
        whole_bound = rom.error_bound(theta).displacement * np.linalg.norm(whole.displacement)
        assert 0 < kept <= whole_bound * (1 + 1e-12)
    none = rom.observing(velocity=[])
    assert none.predict(theta).velocity.shape == (0, 3, len(rom.times))
    with pytest.raises(ValueError, match="at least one time instant"):
        rom.observing(times=[])


def _untimed(x):
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k != "median_wall_time_s"}
    return [_untimed(v) for v in x] if isinstance(x, list) else x


def _table(path):
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS}
            for row in read_table(path)]


@pytest.mark.slow
def test_a_study_gives_the_same_table_in_process_and_on_a_cluster(rom, small_plan, models_dir,
                                                                  tmp_path):
    from distributed import LocalCluster

    scene = load_scene(models_dir / "coronary.toml", COARSE)
    plan = load_plan(small_plan)
    here = run_study(scene, plan, tmp_path / "here", workers=0, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        there = run_study(scene, plan, tmp_path / "there", scheduler=cluster.scheduler_address,
                          progress=False)
    a, b = _table(tmp_path / "here" / "trials.csv"), _table(tmp_path / "there" / "trials.csv")
    assert len(a) == 2 * 3 * 3  # values x trials x (two estimators and the posterior mean)
    assert a == b
    assert _untimed(here["points"]) == _untimed(there["points"])
    s = json.loads((tmp_path / "here" / "summary.json").read_text())
    for p in s["points"]:  # MSE and CRLB per parameter, from the rows of the table
        crb = p["crlb"]
        assert crb["identifiable"]
        rows = [r for r in a if r["value"] == p["value"] and r["method"] == "mle"]
        mse = np.mean([(r["G_s"] - s["truth"]["G_s"]) ** 2 for r in rows])
        assert p["methods"]["mle"]["relative_mse"]["G_s"] == pytest.approx(
            mse / s["truth"]["G_s"] ** 2, rel=1e-12)
        assert p["methods"]["mle"]["mse_over_crlb"]["G_s"] == pytest.approx(
            mse / crb["variance"]["G_s"], rel=1e-12)
    # the bound falls as the noise does (both SNRs swept by 20 dB: variance / 100)
    v = [p["crlb"]["variance"]["G_s"] for p in s["points"]]
    assert v[1] == pytest.approx(v[0] / 100, rel=1e-6)
    for name in ("mse.png", "efficiency.png", "fit.png", "report.md"):
        assert (tmp_path / "here" / name).stat().st_size > 0


@pytest.mark.slow
def test_a_killed_study_resumes_to_the_same_table(rom, small_plan, tmp_path):
    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    base = [sys.executable, "-m", "bayesart.cli", "run", str(ROOT / "models" / "coronary.toml"),
            str(small_plan), *sets, "--workers", "0"]
    whole = tmp_path / "whole"
    subprocess.run([*base, "--out", str(whole)], check=True, capture_output=True, timeout=900)
    out = tmp_path / "killed"
    proc = subprocess.Popen([*base, "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((out / "trials").glob("*.json"))) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the study ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = {p.name for p in (out / "trials").glob("*.json")}
    assert 2 <= len(kept) < 6 and not (out / "trials.csv").exists()
    for p in (out / "trials").glob("*.json"):  # every file there is whole
        json.loads(p.read_text())
    run = subprocess.run([*base, "--out", str(out), "--resume"], check=True,
                         capture_output=True, timeout=900, text=True)
    assert f"{len(kept)} trials on disk, {6 - len(kept)} to run" in run.stdout
    assert _table(out / "trials.csv") == _table(whole / "trials.csv")
    # another study in the same folder is refused on --resume
    bad = subprocess.run([*base, "--out", str(out), "--resume", "--set", "study.trials=4"],
                         capture_output=True, timeout=300, text=True)
    assert bad.returncode != 0 and "holds another study" in bad.stderr


@pytest.mark.slow
def test_error_against_run_time_over_the_basis_size(rom, small_plan, models_dir, tmp_path):
    scene = load_scene(models_dir / "coronary.toml", COARSE)
    plan = load_plan(small_plan, {"study.sweep": "basis_size", "study.values": [3, 16, 1000],
                                  "study.trials": 3, "study.posterior_mean": False,
                                  "data.snr_db_velocity": 40, "data.snr_db_displacement": 40})
    s = run_study(scene, plan, tmp_path / "b", workers=0, progress=False)
    f = [p["forward"] for p in s["points"]]
    assert [x["basis_size"] for x in f] == [3, 16, rom.size]  # 1000 is the whole operator
    for k in ("displacement", "velocity"):
        err = [x[f"max_relative_error_{k}"] for x in f]
        assert err[0] > err[1] > err[2] == 0.0
    # fidelities are compared on the same noise draws: with r = 16 the estimates are those
    # of the whole operator to a small part of their Cramér-Rao sd (the truncation's bias)
    rows = _table(tmp_path / "b" / "trials.csv")
    sd = {q: np.sqrt(s["points"][-1]["crlb"]["variance"][q]) for q in ("G_s", "alpha")}
    for q in ("G_s", "alpha"):
        est = {v: np.array([r[q] for r in rows if r["value"] == v and r["method"] == "mle"])
               for v in (16, 1000)}
        assert len(est[1000]) == 3
        assert np.max(np.abs(est[16] - est[1000])) < 0.2 * sd[q]
    assert (tmp_path / "b" / "error_vs_time.png").stat().st_size > 0
    assert "| 16 |" in (tmp_path / "b" / "report.md").read_text()


@pytest.mark.slow
def test_a_freshly_built_operator_pickles_without_its_full_order(rom, rng):
    import pickle

    assert rom.full_order is not None  # a fresh build keeps one (unpicklable factorizations)
    theta = [8e6, 2.0]
    view = rom.observing(displacement=np.arange(0, rom.n_displacement, 2))
    for op in (rom, view):
        back = pickle.loads(pickle.dumps(op))
        assert back._full_order is None
        a, b = op.predict(theta), back.predict(theta)
        np.testing.assert_array_equal(a.displacement, b.displacement)
        np.testing.assert_array_equal(a.velocity, b.velocity)


@pytest.mark.slow
def test_a_study_on_a_cluster_with_an_operator_built_in_the_run(small_plan, models_dir,
                                                                tmp_path, monkeypatch):
    # an empty cache: run_study builds the operator in this process, then scatters it
    from distributed import LocalCluster

    monkeypatch.setenv("BAYESART_CACHE", str(tmp_path / "cache"))
    scene = load_scene(models_dir / "coronary.toml", COARSE)
    path = tmp_path / "one.toml"  # G_s alone: no EIM, the cheapest build
    path.write_text("\n".join(line for line in SMALL.splitlines()
                              if not line.startswith("alpha")))
    plan = load_plan(path, {"study.trials": 2, "study.values": [20],
                            "study.posterior_mean": False})
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        s = run_study(scene, plan, tmp_path / "there", scheduler=cluster.scheduler_address,
                      progress=False)
    # built in this run: one basis and the outputs at the plan's points
    assert len(list((tmp_path / "cache").glob("reduced/*.basis.npz"))) == 1
    assert len(list((tmp_path / "cache").glob("reduced/*.outputs.npz"))) == 1
    rows = _table(tmp_path / "there" / "trials.csv")
    assert len(rows) == 2 * 2 and all(r["success"] for r in rows)
    assert s["points"][0]["crlb"]["identifiable"]


@pytest.mark.slow
def test_a_study_with_the_approximation_error(rom, small_plan, tmp_path):
    # data from the finer model, two reference draws: the study names its error model and
    # bounds every point by the error-inclusive model, wider than the plain study's bound
    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    base = ["run", str(ROOT / "models" / "coronary.toml"), str(small_plan), *sets,
            "--workers", "0", "--set", "data.source=finer",
            "--set", 'estimators.methods=["ls-trust-region"]']
    assert main([*base, "--out", str(tmp_path / "plain")]) == 0
    assert main([*base, "--out", str(tmp_path / "error"), "--set",
                 "likelihood.model_error=approximation", "--set", "likelihood.draws=2"]) == 0
    plain, error = (json.loads((tmp_path / k / "summary.json").read_text())
                    for k in ("plain", "error"))
    assert plain["model_error"] is None
    assert error["model_error"]["draws"] == 2
    assert error["model_error"]["rank"] == {"displacement": 1, "velocity": 1}
    for a, b in zip(plain["points"], error["points"], strict=True):
        for p in ("G_s", "alpha"):
            assert b["crlb"]["variance"][p] > a["crlb"]["variance"][p]
    assert _table(tmp_path / "plain" / "trials.csv") != _table(tmp_path / "error" / "trials.csv")
