"""Inference plans and ``bayesart run``."""

import json
import math
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from conftest import COARSE

from bayesart.cli import main
from bayesart.plan import load_plan

ROOT = Path(__file__).resolve().parents[1]
PLAN = ROOT / "inference" / "posterior.toml"


@pytest.mark.parametrize("path", sorted((ROOT / "inference").glob("*.toml")), ids=lambda p: p.name)
def test_every_plan_in_inference_loads(path):
    plan = load_plan(path)
    assert plan.name == path.stem and plan.parameters


def test_the_default_plan_loads_with_its_priors():
    plan = load_plan(PLAN)
    assert plan.parameters == ("G_s", "alpha")
    assert plan.priors["G_s"].support == (3e6, 1.5e7)
    assert plan.priors["alpha"].kind == "log-uniform"
    assert plan.config.sampler.walkers == 32
    assert plan.config.estimators.methods == ("ls-nelder-mead", "ls-trust-region", "mle")


def test_a_plan_reads_through_its_typed_view_and_cannot_be_changed(tmp_path):
    import dataclasses
    import pickle

    plan = load_plan(PLAN, {"sampler.walkers": 40, "estimators.methods": ["mle"]})
    # the typed view holds the validated values, one frozen dataclass per section
    for section, table in plan.values.items():
        view = getattr(plan.config, section)
        if section == "scene_values":
            assert dict(view) == dict(table)
            continue
        for key, value in table.items():
            assert getattr(view, key) == value, (section, key)
    assert plan.config.sampler.walkers == 40 and plan.config.estimators.methods == ("mle",)
    with pytest.raises(AttributeError):
        _ = plan.config.sampler.walker  # a misspelt key fails where it is read
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.config.sampler.walkers = 8
    with pytest.raises(TypeError):
        plan.values["sampler"]["walkers"] = 8
    back = pickle.loads(pickle.dumps(plan))
    assert back.config == plan.config and back.source == plan.source
    # a changed copy keeps its source, and the original is unchanged
    more = plan.with_scene_values({"mesh.size": 0.9})
    assert more.source == plan.source and dict(more.config.scene_values) == {"mesh.size": 0.9}
    assert dict(plan.config.scene_values) == {}


@pytest.mark.parametrize("override, message", [
    ({"sampler.walkers": 3}, r"plan key `sampler.walkers` must be an integer in \[4, 10000\], "
                             r"but got 3"),
    ({"noise.treatment": "guess"}, r"`noise.treatment` must be one of 'known', 'marginal', "
                                   r"'sample', but got 'guess'"),
    ({"estimators.methods": ["bfgs"]}, r"`estimators.methods` must name methods from"),
    ({"sampler.speed": 1}, r"unknown plan key `sampler.speed`.* \(the keys of \[sampler\] are "),
    ({"parameters.E": {"kind": "uniform", "low": 1, "high": 2}},
     r"plan key `parameters.E` is not a parameter a run can free; allowed: G_s, alpha, z0, "
     r"phi0, r0, G_0$"),
    ({"parameters.alpha": {"kind": "log-uniform", "low": -1, "high": 2}},
     r"prior `parameters.alpha`: needs 0 < low < high"),
    ({"reduced.tol": 2.0}, r"plan key `reduced.tol` must be a finite number in \(0, 1\)"),
    ({"data.source": "measured"}, r"`data.source` must be one of 'finer', 'same'"),
    ({"design.n": 10}, r"plan section \[design\] is for `plan.kind` = 'design', but the plan's "
                       r"kind is 'posterior'"),
    ({"likelihood.model_error": "bias"}, r"`likelihood.model_error` must be one of 'none', "
                                         r"'approximation', 'conditional', but got 'bias'"),
    ({"likelihood.model_error": "approximation"}, r"`estimators.methods` holds 'mle', which "
                                                  r"estimates the noise"),
    ({"likelihood.model_error": "approximation", "noise.treatment": "marginal",
      "estimators.methods": ["ls-trust-region"]}, r"`noise.treatment` must be 'known', but got "
                                                  r"'marginal'"),
    ({"likelihood.draws": 1}, r"plan key `likelihood.draws` must be an integer in \[2, 10000\]"),
])
def test_bad_plan_values_are_named(override, message):
    with pytest.raises(ValueError, match=message):
        load_plan(PLAN, override)


@pytest.mark.parametrize("override, message", [
    ({"design.target": "z0"}, r"`design.target` must be a free parameter \('G_s', 'alpha'\), "
                              r"but got 'z0'"),
    ({"design.n": 6000}, r"`design.n` must be at most `design.candidates` = 5000, but got 6000"),
    ({"design.criterion": "E"}, r"`design.criterion` must be one of 'D', 'A', 'c'"),
])
def test_bad_design_plan_values_are_named(override, message):
    with pytest.raises(ValueError, match=message):
        load_plan(PLAN.parent / "design.toml", override)


def test_a_plan_is_data(tmp_path):
    # TOML has no code: a string that looks like code stays a string, and is refused by name
    bad = tmp_path / "p.toml"
    bad.write_text('[parameters]\nG_s = {kind = "uniform", low = 3e6, high = 1.5e7}\n'
                   '[plan]\nkind = "__import__(\'os\').system(\'false\')"\n')
    with pytest.raises(ValueError, match="plan key `plan.kind` must be one of 'posterior'"):
        load_plan(bad)
    (tmp_path / "q.toml").write_text("[plan\nname = 1")
    with pytest.raises(ValueError, match="is not valid TOML"):
        load_plan(tmp_path / "q.toml")
    (tmp_path / "r.toml").write_text("[plan]\nname = 'x'\n")
    with pytest.raises(ValueError, match=r"\[parameters\] must give a prior"):
        load_plan(tmp_path / "r.toml")


@pytest.mark.slow
def test_run_writes_the_summary_report_and_resumes(rom, tmp_path, capsys):
    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    args = ["run", str(ROOT / "models" / "coronary.toml"), str(PLAN), "--out", str(tmp_path),
            *sets, "--set", "reduced.tol=1e-4", "--set", "data.source=same",
            "--set", "sampler.walkers=16", "--set", "data.snr_db_velocity=50",
            "--set", "data.snr_db_displacement=50"]
    mask = os.umask(0o022)
    try:
        assert main(args) == 0
    finally:
        os.umask(mask)
    out = capsys.readouterr().out
    assert f"report: {tmp_path / 'report.md'}" in out and "posterior: " in out
    # files get the umask's permissions (-rw-r--r-- under 022), not mkstemp's owner-only
    modes = {f.name: stat.filemode(f.stat().st_mode) for f in tmp_path.iterdir() if f.is_file()}
    assert set(modes.values()) == {"-rw-r--r--"}, modes
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("truth", "estimates", "credible_intervals", "posterior_mean", "crlb",
                "diagnostics", "timing"):
        assert key in s, key
    lap = s["laplace"]
    assert lap["coordinates"] == {"G_s": "identity", "alpha": "log"}, lap["message"]
    for p in ("G_s", "alpha"):
        lo, hi = s["credible_intervals"][p]["hdi95"]
        assert lo <= s["truth"][p] <= hi  # seeded data: the truth inside the 95 % interval
        assert s["diagnostics"]["r_hat"][p] <= 1.01 and s["diagnostics"]["ess_bulk"][p] >= 400
        # at 50 dB the coarse scene's 60 + 60 points make the posterior near Gaussian (its
        # MSE meets the Cramér-Rao bound there): the Laplace sd is the posterior's within
        # 15 % (the sample sd's Monte-Carlo error at ess >= 400 is about 3.5 %)
        ratio = lap["difference"][p]["sd_ratio"]
        print(f"{p}: Laplace sd / posterior sd {ratio:.3f}")
        assert ratio == pytest.approx(1.0, abs=0.15), p
        assert s["crlb"]["variance"][p] > 0
    # at 50 dB both parameters contract far from their priors
    assert s["identification"]["verdict"] == {"G_s": "identified", "alpha": "identified"}
    assert len(s["modes"]) == 1 and s["modes"][0]["mass"] > 0.99  # one ridge, one mode
    assert set(s["estimates"]) == {"ls-nelder-mead", "ls-trust-region", "mle"}
    assert all(e["wall_time_s"] > 0 and e["evaluations"] > 0 for e in s["estimates"].values())
    for f in s["files"]:
        assert (tmp_path / f).stat().st_size > 0, f
    assert "![pair](pair.png)" in (tmp_path / "report.md").read_text()
    # data from the operator itself fit it to the noise, at every time and in both modalities
    fit = s["predictive_check"]
    assert fit["fits"] and {g["verdict"] for g in fit["groups"]} == {"fits"}, fit["message"]
    assert f"predictive check: {fit['message']}" in out
    assert f"Predictive check: {fit['message']}." in (tmp_path / "report.md").read_text()
    _check_the_arviz_file_and_reload(tmp_path, s)
    _check_the_fields_and_figures(tmp_path, s)
    _check_arviz_compares_two_runs(tmp_path, args)
    # resume: the checkpoint of the finished run is complete, so the run ends at once
    capsys.readouterr()
    assert main(["-q", *args, "--resume"]) == 0  # quiet: the result lines, no progress
    quiet = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in quiet] == ["truth inside the 95 % intervals", "report"]
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["sampler"]["start"] == "checkpoint"
    assert again["posterior_mean"] == s["posterior_mean"]
    # the same run through the Python API: one result type, whatever the plan's kind
    from bayesart import load_scene
    from bayesart.plan import load_plan
    from bayesart.run import run_plan

    plan = load_plan(PLAN, {"reduced.tol": 1e-4, "data.source": "same", "sampler.walkers": 16,
                            "data.snr_db_velocity": 50, "data.snr_db_displacement": 50})
    done = run_plan(load_scene(ROOT / "models" / "coronary.toml", COARSE), plan, tmp_path,
                    resume=True, say=lambda _: None, progress=False)
    assert done.kind == "posterior" and done.report == tmp_path / "report.md"
    assert dict(done.summary["posterior_mean"]) == s["posterior_mean"]
    assert done.passed is True  # the truth inside both intervals of both parameters (above)
    assert {f.name for f in done.files} == set(s["files"]) and all(f.exists() for f in done.files)
    assert done.load().posterior.mean == pytest.approx(s["posterior_mean"], rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "draws"), [("approximation", 3), ("conditional", 4)])
def test_a_run_with_the_approximation_error(rom, tmp_path, capsys, kind, draws):
    # data from the finer model at 60 dB on the coarse scene, a few reference draws: the
    # run names the error model, its bound is the error-inclusive one (wider than the
    # plain bound of the same rows), and posterior.nc has no factorized log-likelihood
    import bayesart
    from bayesart.likelihood import GaussianMisfit

    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    assert main(["run", str(ROOT / "models" / "coronary.toml"), str(PLAN), "--out",
                 str(tmp_path), *sets, "--set", "reduced.tol=1e-4", "--set",
                 "data.snr_db_velocity=60", "--set", "data.snr_db_displacement=60",
                 "--set", f"likelihood.model_error={kind}", "--set", f"likelihood.draws={draws}",
                 "--set", 'estimators.methods=["ls-trust-region"]', "--set",
                 "output.displacement_series=false"]) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "summary.json").read_text())
    me = s["model_error"]
    assert me["draws"] == draws and me["conditional"] == (kind == "conditional")
    assert me["reference"].startswith("finer full-order model") and me["seconds"] > 0
    report = (tmp_path / "report.md").read_text()
    if kind == "approximation":  # three draws span two directions
        assert me["rank"] == {"displacement": 2, "velocity": 2}
        assert "approximation error: rank 2 (displacement) and 2 (velocity)" in out
        assert "Likelihood with the approximation error against the finer" in report
    else:  # at most (4 - 1) // 3 = 1 feature, chosen by cross-validation (the first three
        # reference draws are the approximation run's, from the cache)
        assert all(0 <= f <= 1 for f in me["features"].values())
        assert (f"conditional on {me['features']['displacement']} and "
                f"{me['features']['velocity']} features") in out
        assert "Likelihood with the conditional approximation error" in report
    run = bayesart.load_run(tmp_path)
    assert "log_likelihood" not in run.tree["thinned"].children
    assert "posterior_predictive" in run.tree["thinned"].children
    assert {"displacement_error_factor", "velocity_error_factor"} <= set(
        run.tree["constant_data"].data_vars)
    theta = [s["truth"]["G_s"], s["truth"]["alpha"]]
    plain = bayesart.cramer_rao(rom, theta, run.data.noise, observation=run.data.observed)
    for i, p in enumerate(("G_s", "alpha")):
        assert s["crlb"]["variance"][p] > plain.crlb[i, i]
    assert isinstance(GaussianMisfit.of(rom, run.data).error, type(None))  # not in data.npz


def _check_the_arviz_file_and_reload(out: Path, s: dict) -> None:
    """ArviZ's own LOO, summary and predictive plot run on posterior.nc; load_run reads it."""
    import arviz as az
    import arviz_plots as azp

    import bayesart

    dt = az.from_netcdf(out / "posterior.nc")
    assert {"posterior", "sample_stats", "observed_data", "prior", "constant_data",
            "thinned"} <= set(dt.children)
    thin = dt["thinned"]
    assert {"posterior", "observed_data", "log_likelihood",
            "posterior_predictive"} <= set(thin.children)
    assert dt["posterior"]["G_s"].attrs["units"] == "Pa"
    assert dt["posterior"]["alpha"].attrs["units"] == "1/mm^2"
    assert dt["observed_data"]["velocity"].attrs["units"] == "m/s"
    # the root's posterior is the whole chain after burn-in: ArviZ's own summary of the
    # file is the run's (its mean, r_hat and ESS are computed from the same draws)
    assert dt["posterior"].sizes["draw"] == s["sampler"]["steps"] - s["sampler"]["burn_in"]
    summary = az.summary(dt, var_names=["G_s", "alpha"], round_to="none")
    for p in ("G_s", "alpha"):
        assert summary.loc[p, "mean"] == pytest.approx(s["posterior_mean"][p], rel=1e-12)
        assert abs(summary.loc[p, "r_hat"] - s["diagnostics"]["r_hat"][p]) < 1e-9, p
        assert summary.loc[p, "ess_bulk"] == pytest.approx(s["diagnostics"]["ess_bulk"][p],
                                                           rel=1e-9)
    n = thin["observed_data"]["displacement"].size
    assert thin["log_likelihood"]["displacement"].dtype == np.float64
    for m in ("displacement", "velocity"):  # ArviZ's LOO on the thinned draws of each modality
        loo = az.loo(thin, var_name=m)
        assert loo.n_samples == thin["posterior"].sizes["draw"] * 16
        assert loo.n_data_points == thin["observed_data"][m].size
        assert math.isfinite(loo.elpd) and np.mean(loo.pareto_k.values < 0.7) > 0.95
    # the observed displacement predicted: its posterior-predictive distribution holds it
    pp = thin["posterior_predictive"]["displacement"].values.reshape(-1, n)
    y = thin["observed_data"]["displacement"].values
    inside = np.mean((np.quantile(pp, 0.025, axis=0) <= y) & (y <= np.quantile(pp, 0.975,
                                                                               axis=0)))
    assert 0.9 < inside <= 1.0, inside
    pc = azp.plot_ppc_dist(thin, var_names=["displacement"], backend="matplotlib")
    pc.savefig(out / "ppc_check.png")
    (out / "ppc_check.png").unlink()
    run = bayesart.load_run(out)
    assert run.summary == s
    # the thinned draws are the chain's; load_run's posterior is the whole chain, the root's
    draws = thin["posterior"]["draw"].values
    np.testing.assert_array_equal(run.posterior.chain[draws, :, 0],
                                  thin["posterior"]["G_s"].values.T)
    np.testing.assert_array_equal(run.posterior.chain[:, :, 0], dt["posterior"]["G_s"].values.T)
    assert run.posterior.mean == pytest.approx(s["posterior_mean"], rel=1e-12)
    assert run.posterior.interval(0.95, "hdi")["G_s"] == pytest.approx(
        tuple(s["credible_intervals"]["G_s"]["hdi95"]), rel=1e-12)
    np.testing.assert_array_equal(run.data.measurements.displacement,
                                  bayesart.Dataset.load(out / "data.npz").measurements.displacement)
    assert run.scene.name == s["scene"]


def _check_arviz_compares_two_runs(out: Path, args: list[str]) -> None:
    """arviz.compare of two runs' files (known noise against its variance integrated out)
    ranks them by the same ELPD that arviz.loo gives each file."""
    import arviz as az

    other = out / "marginal"
    i = args.index("--out")
    assert main(["-q", *args[:i + 1], str(other), *args[i + 2:],
                 "--set", "noise.treatment=marginal"]) == 0
    trees = {"known": az.from_netcdf(out / "posterior.nc")["thinned"],
             "marginal": az.from_netcdf(other / "posterior.nc")["thinned"]}
    for m in ("displacement", "velocity"):
        table = az.compare(trees, var_name=m, round_to="none")
        assert set(table.index) == {"known", "marginal"}
        assert table["weight"].sum() == pytest.approx(1.0, abs=1e-9)
        for name, tree in trees.items():
            assert table.loc[name, "elpd"] == pytest.approx(az.loo(tree, var_name=m).elpd,
                                                            rel=1e-12)
        best = table["elpd"].max()  # elpd_diff: each model's distance to the best one
        for name in trees:
            assert abs(table.loc[name, "elpd_diff"]) == pytest.approx(
                best - table.loc[name, "elpd"], abs=1e-9)
        assert np.isfinite(table["dse"]).all()


def _check_the_fields_and_figures(out: Path, s: dict) -> None:
    """stiffness.vtu's five arrays, points.vtp's residuals, units on the pictures' axes."""
    import meshio

    import bayesart
    from bayesart.io.stiffness import STIFFNESS_ARRAYS
    from bayesart.io.vtp import read_vtp
    from bayesart.reports.posterior_plots import predictive_figure, stiffness_profile_figure

    mesh = meshio.read(out / "stiffness.vtu")
    assert set(STIFFNESS_ARRAYS) <= set(mesh.point_data)
    G, P = mesh.point_data["G_mean"], mesh.point_data["P_stiff"]
    wall = np.unique(mesh.cells_dict["tetra"][mesh.cell_data_dict["layer"]["tetra"] == 0])
    r = np.linalg.norm(mesh.points - np.array([1.5, 0.0, 6.5]), axis=1)  # mm, the centre
    far = wall[r[wall] > 6.0]  # exp(-alpha r^2) < 1e-15 for the posterior's alpha
    np.testing.assert_allclose(G[far], 6e6, rtol=1e-12)
    assert np.all(P[far] == 0)
    near = wall[np.argmin(r[wall])]  # the spot: G_s ~ 8 MPa > 1.1 G_0 = 6.6 MPa in every draw
    assert P[near] == 1.0 and G[near] > 6.6e6
    lo, hi, sd = (mesh.point_data[k] for k in ("G_q025", "G_q975", "G_sd"))
    assert np.all(lo <= hi) and np.all(sd >= 0) and np.all((P >= 0) & (P <= 1))
    points, arrays = read_vtp(out / "points.vtp")
    n = sum(s["n_entries"].values())
    assert points.shape == (n, 3) and arrays["direction"].shape == (n, 3)
    z = arrays["standardized_residual"]  # data of the same operator: N(0, 1) at the mean
    assert abs(z.mean()) < 0.15 and 0.85 < z.std() < 1.15
    run = bayesart.load_run(out)
    labels = [a.get_xlabel() + a.get_ylabel() for a in predictive_figure(run.tree).axes]
    assert any("[µm]" in t for t in labels) and any("[cm/s]" in t for t in labels)
    fig = stiffness_profile_figure(run.scene, run.posterior)
    assert fig.axes[0].get_ylabel() == "shear modulus G [MPa]"
    figs = run.posterior.figures()
    assert figs["pair"].axes[0].get_xlabel() == "G_s [MPa]"
    assert figs["pair"].axes[0].get_ylabel() == "α [mm⁻²]"
    for name in ("predictive", "stiffness", "prior_posterior", "rank"):
        assert f"{name}.png" in s["files"] and (out / f"{name}.png").stat().st_size > 5000


def _outputs_are_whole(out: Path) -> None:
    """Every output present is complete: JSON parses, netCDF and HDF5 open, npz loads."""
    import arviz as az
    import h5py

    from bayesart.estimation import Dataset

    if (out / "summary.json").exists():
        json.loads((out / "summary.json").read_text())
    if (out / "posterior.nc").exists():
        az.from_netcdf(out / "posterior.nc")
    if (out / "chain.h5").exists():
        with h5py.File(out / "chain.h5", "r") as f:
            assert f.attrs["complete"] and f["chain"].shape[0] == f.attrs["iteration"]
    if (out / "data.npz").exists():
        Dataset.load(out / "data.npz")


@pytest.mark.slow
def test_a_killed_run_leaves_no_corrupt_output_and_resumes(rom, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    sets = [x for k, v in COARSE.items() for x in ("--set", f"{k}={v}")]
    base = [sys.executable, "-m", "bayesart.cli", "run", str(ROOT / "models" / "coronary.toml"),
            str(PLAN), *sets, "--set", "reduced.tol=1e-4", "--set", "data.source=same",
            "--set", "sampler.walkers=16", "--set", "sampler.check_every=200",
            "--set", "sampler.max_steps=2000"]
    whole = tmp_path / "whole"
    subprocess.run([*base, "--out", str(whole)], check=True, capture_output=True, timeout=600)
    reference = json.loads((whole / "summary.json").read_text())
    out = tmp_path / "killed"
    rng = np.random.default_rng(3)
    for delay in sorted(rng.uniform(2.0, 12.0, 3)):  # several moments of one run
        proc = subprocess.Popen([*base, "--out", str(out), "--resume"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        _outputs_are_whole(out)
    subprocess.run([*base, "--out", str(out), "--resume"], check=True, capture_output=True,
                   timeout=600)
    _outputs_are_whole(out)
    final = json.loads((out / "summary.json").read_text())
    assert final["posterior_mean"] == reference["posterior_mean"]
    assert final["credible_intervals"] == reference["credible_intervals"]


def test_a_plan_sets_scene_keys_and_the_command_line_wins(models_dir):
    from bayesart import load_scene
    from bayesart.plan import load_plan

    plan = load_plan(PLAN, {"scene_values.measurements.displacement_points": 40})
    assert plan.values["scene_values"] == {"measurements.displacement_points": 40}
    both = plan.with_scene_values({"measurements.displacement_points": 30,
                                   "mesh.refine_radius": 2.0})
    assert both.values["scene_values"] == {"measurements.displacement_points": 30,
                                           "mesh.refine_radius": 2.0}
    scene = load_scene(models_dir / "coronary.toml").with_values(dict(both.values["scene_values"]))
    assert scene.values["measurements"]["displacement_points"] == 30
    with pytest.raises(ValueError, match=r"`scene_values.measurements.displacement_point` is not "
                                         r"a scene key; did you mean "
                                         r"`measurements.displacement_points`\?"):
        load_plan(PLAN, {"scene_values.measurements.displacement_point": 40})


def test_the_four_parameter_calibration_calibrates_the_locate_plans_reduced_operator():
    # the same scene values, priors' box and build options: one basis key, one cached build
    from bayesart.reduced.store import basis_key
    from bayesart.reduced.tiles import tile_boxes
    from bayesart.scene import load_scene

    keys = []
    for name in ("locate", "locate_calibration"):
        plan = load_plan(ROOT / "inference" / f"{name}.toml")
        scene = load_scene(ROOT / "models" / "coronary.toml", dict(plan.config.scene_values))
        options = {k: v for k, v in plan.reduced.items() if k not in ("tol", "tiles")}
        keys.append([basis_key(scene, plan.parameters, box, plan.reduced["tol"], options)
                     for box in tile_boxes(plan.priors.box(), plan.reduced.get("tiles", {}))])
    assert len(keys[0]) == 4 and keys[0] == keys[1]  # each tile's


def test_a_plan_tiles_the_box_of_a_free_centre_only():
    plan = load_plan(ROOT / "inference" / "locate.toml", {"reduced.tiles_phi0": 3})
    assert plan.reduced == {"tol": 2.5e-4, "max_size": 60, "tiles": {"z0": 2, "phi0": 3}}
    assert "tiles" not in load_plan(ROOT / "inference" / "locate.toml",
                                    {"reduced.tiles_z0": 1, "reduced.tiles_phi0": 1}).reduced
    with pytest.raises(ValueError, match=r"`reduced.tiles_z0` = 2 tiles the box along 'z0', "
                                         r"which the plan does not free"):
        load_plan(PLAN, {"reduced.tiles_z0": 2})
    with pytest.raises(ValueError, match=r"`reduced.tiles_z0` \(a tiled reduced operator\) "
                                         r"is served by `plan.kind` = 'posterior' or "
                                         r"'calibration' only so far, but the plan's kind is "
                                         r"'design'"):
        load_plan(ROOT / "inference" / "locate.toml", {"plan.kind": "design"})
    calibration = ROOT / "inference" / "locate_calibration.toml"
    with pytest.raises(ValueError, match=r"`reduced.tiles_z0`: a calibration on tiles takes the "
                                         r"tiles' own data .* but got 'finer-reduced' and "
                                         r"\['none'\]"):
        load_plan(calibration, {"calibration.source": "finer-reduced"})
    with pytest.raises(ValueError, match=r"but got 'same' and \['none', 'approximation'\]"):
        load_plan(calibration, {"calibration.error_models": ["none", "approximation"]})
    with pytest.raises(ValueError, match=r"`reduced.tiles_z0`"):
        load_plan(ROOT / "inference" / "locate.toml", {"reduced.tiles_z0": 0})
