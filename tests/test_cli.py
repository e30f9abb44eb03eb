import json

import meshio
import numpy as np
import pytest

from bayesart.cli import main

COARSE = ["--set", "mesh.size=1.5", "--set", "mesh.refine_radius=0"]


@pytest.mark.slow
def test_forward_writes_json_and_vtu(models_dir, tmp_path, capsys):
    rc = main(["forward", str(models_dir / "coronary.toml"), "--out", str(tmp_path), *COARSE])
    assert rc == 0
    assert "forward.json" in capsys.readouterr().out
    report = json.loads((tmp_path / "forward.json").read_text())
    for key in ("dofs", "max_wall_displacement", "lumen_radial_displacement_mean", "times",
                "wall_time_s"):
        assert key in report
    # SI: micrometres of displacement on a millimetre vessel, a 16 kPa peak
    assert 1e-7 < report["max_wall_displacement"] < 1e-4
    assert report["peak_pressure"] == 16000.0
    per_time = report["per_time"]
    assert [p["lumen_pressure"] for p in per_time] == [12000.0, 16000.0, 12000.0, 8000.0]
    # nearly linear in the load: 8 kPa vs 16 kPa; the blood pushes on the moved, larger wall,
    # so the higher load displaces a little more than in proportion (a |delta| / R effect)
    ratio = per_time[3]["max_wall_displacement"] / per_time[1]["max_wall_displacement"]
    assert ratio < 0.5
    assert ratio == pytest.approx(0.5, rel=5 * report["max_wall_displacement"] / 1.25e-3)
    # the predicted measurements, at the scene's points
    assert np.array(report["displacement"]).shape == (250, 3, 4)
    assert np.array(report["velocity"]).shape == (1000, 3, 4)
    assert np.array(report["velocity_points"]).shape == (1000, 3)
    vz = np.array(report["velocity"])[:, 2, 1]
    assert 0 < np.median(vz) < 1.0  # downstream, tens of cm/s
    flow = meshio.read(tmp_path / "flow.vtu")
    assert {"base_velocity", "perturbation", "velocity"} <= set(flow.point_data)
    mesh = meshio.read(tmp_path / "solid.vtu")
    u = mesh.point_data["displacement"]
    assert np.max(np.linalg.norm(u, axis=1)) == pytest.approx(report["max_wall_displacement"],
                                                               rel=0.05)


def test_bad_override_is_a_clear_error(models_dir, tmp_path, capsys):
    rc = main(["forward", str(models_dir / "coronary.toml"), "--out", str(tmp_path),
               "--set", "wall.poisson_ratio=0.7"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "wall.poisson_ratio" in err and "(0, 0.5]" in err and "0.7" in err
    assert not (tmp_path / "forward.json").exists()


@pytest.mark.slow
def test_reduce_builds_then_loads_from_the_cache(models_dir, tmp_path, capsys):
    args = ["reduce", str(models_dir / "coronary.toml"), "--out", str(tmp_path),
            "--parameters", "G_s", "--tol", "1e-5", *COARSE,
            "--set", "measurements.velocity_points=0"]
    assert main(args) == 0
    first = json.loads((tmp_path / "reduce.json").read_text())
    out = capsys.readouterr().out
    # the snapshots by Krylov from the basis: no factorization of their own
    assert "built in" in out and "offline build by stage: solid system" in out
    assert "Krylov solves of" in out and "solid factorization" not in out
    assert first["snapshot_solver"] == "krylov" and first["krylov_solves"] >= 1
    assert first["stage_solid_factorization_s"] == 0
    stages = [v for k, v in first.items() if k.startswith("stage_")]
    assert len(stages) == 9 and all(v >= 0 for v in stages)  # with the affine terms' (and EIM)
    assert sum(stages) + first["output_maps_s"] <= first["offline_build_s"]
    assert first["affine_terms"] == 1 and first["training_bound"] <= 1e-5
    assert main(args) == 0
    assert "loaded from the cache" in capsys.readouterr().out
    second = json.loads((tmp_path / "reduce.json").read_text())
    assert second["basis_size"] == first["basis_size"]


def test_reduce_rejects_an_unknown_parameter(models_dir, tmp_path, capsys):
    rc = main(["reduce", str(models_dir / "coronary.toml"), "--out", str(tmp_path),
               "--parameters", "G_s,beta"])
    assert rc == 2
    assert "`parameters` must be distinct names" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_reports_the_reduced_operator(models_dir, tmp_path, capsys):
    rc = main(["bench", str(models_dir / "coronary.toml"), "--out", str(tmp_path), "--repeats",
               "1", "--rom-tests", "3", "--rom-tol", "1e-3", "--ladder-thetas", "1", *COARSE,
               "--set", "measurements.velocity_points=0"])
    assert rc == 0
    bench = json.loads((tmp_path / "bench.json").read_text())
    assert bench["refill_numba_median_s"] > 0 and bench["generic_assembly_median_s"] > 0
    for key in ("rom_max_relative_error", "error_bound_min_ratio", "error_bound_median_effectivity",
                "predict_median_s", "loglik_batched_median_s_per_theta", "full_order_median_s",
                "offline_build_s", "cached_load_s", "loglik_interpolated_batched_median_s_per_theta",
                "logpost_exact_batched_median_s_per_theta",
                "logpost_interpolated_batched_median_s_per_theta", "interpolant_build_s",
                "loglik_model_error_batched_median_s_per_theta", "model_error_projection_s",
                "loglik_conditional_batched_median_s_per_theta",
                "loglik_conditional_interpolated_batched_median_s_per_theta"):
        assert bench[key] is not None and bench[key] > 0, key
    assert bench["error_bound_min_ratio"] >= 1.0  # the bound holds at every test point
    assert bench["interpolant_error_nats"] <= 1e-6
    assert bench["model_error_rank"] == 2  # three test thetas less their mean span two
    # the two solid solvers side by side: the same predictions, both timed
    assert bench["krylov_vs_direct_max_gap"] < 1e-8
    assert bench["full_order_krylov_median_s"] > 0 and bench["krylov_iterations_median"] >= 1
    assert bench["solid_factorization_refill_s"] > 0
    out = capsys.readouterr().out
    assert "conditional error model (" in out
    assert "speed-up" in out and "reduced operator: basis" in out
    assert "Krylov/direct" in out and "offline build by stage: solid system" in out
    assert "a greedy snapshot's solid" in out and bench["snapshot_solid_build_s"] > 0
    ladder = bench["ladder"]
    assert {"mesh_size", "basis_size", "eim_terms", "error", "time_s"} <= set(ladder[0])
    full = sorted((g for g in ladder if g["model"] == "full-order"), key=lambda g: -g["mesh_size"])
    errors = [g["error"] for g in full]
    assert len(full) == 3 and errors == sorted(errors, reverse=True)  # finer mesh, smaller error
    # every region is refined: the rungs converge with a positive observed order (P2
    # displacement; a ladder that left the wall alone gave an order near 0)
    print("observed order", bench["ladder_convergence_order"])
    assert bench["ladder_convergence_order"]["displacement"] > 1.0
    reduced = sorted((g for g in ladder if g["model"] == "reduced"), key=lambda g: g["basis_size"])
    assert reduced[-1]["error"] <= reduced[0]["error"]
    assert reduced[-1]["time_s"] < full[-1]["time_s"]
    assert (tmp_path / "ladder.png").stat().st_size > 0
    assert bench["mle_bias_point"]["displacement_points"] == 1000
    assert np.isfinite(bench["mle_bias_in_crlb_sd"])


def test_version_help_and_python_dash_m(capsys):
    import subprocess
    import sys

    import bayesart

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"bayesart {bayesart.__version__}"
    r = subprocess.run([sys.executable, "-m", "bayesart", "--help"], capture_output=True,
                       text=True, check=False)
    assert r.returncode == 0, r.stderr
    assert "serve" in r.stdout and "exit codes" in r.stdout
    assert "``" not in r.stdout and ":class:" not in r.stdout  # no reStructuredText markup


@pytest.mark.parametrize("key, nearest", [
    ("G_s=1e7", "wall.shear_modulus.G_s"),
    ("walkers=64", "sampler.walkers"),
    ("wall.shear_modulus.Gs=1e7", "wall.shear_modulus.G_s"),
    ("sampler.walker=64", "sampler.walkers"),
    ("samplr.walkers=64", "sampler.walkers"),
    ("mesh.sise=1.0", "mesh.size"),
])
def test_an_unknown_key_suggests_the_nearest_known_one(models_dir, tmp_path, capsys, key,
                                                       nearest):
    rc = main(["run", str(models_dir / "coronary.toml"),
               str(models_dir.parent / "inference" / "posterior.toml"), "--out", str(tmp_path),
               "--set", key])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"did you mean `{nearest}`?" in err
    assert err.count(",") < 15  # a suggestion, not the list of every key
    assert not any(tmp_path.iterdir())


def test_a_plan_where_the_scene_belongs_is_named(models_dir, tmp_path, capsys):
    scene, plan = models_dir / "coronary.toml", models_dir.parent / "inference" / "posterior.toml"
    assert main(["run", str(plan), str(scene), "--out", str(tmp_path)]) == 2
    assert "is a scene (it has a [" in capsys.readouterr().err
    assert main(["run", str(plan), str(plan), "--out", str(tmp_path)]) == 2
    assert "is an inference plan (it has a [plan] or [parameters] table), not a scene" in \
        capsys.readouterr().err


@pytest.mark.slow
def test_run_a_design_plan(rom, models_dir, tmp_path, capsys):  # `rom`: the coarse basis
    from conftest import COARSE as C

    from bayesart.io.vtp import read_vtp
    from bayesart.measure.files import read_table

    sets = [x for k, v in C.items() if k != "measurements.displacement_points"
            for x in ("--set", f"{k}={v}")]
    root = models_dir.parent
    rc = main(["run", str(models_dir / "coronary.toml"), str(root / "inference" / "design.toml"),
               "--out", str(tmp_path), *sets, "--set", "design.candidates=300",
               "--set", "design.n=20", "--set", "reduced.tol=1e-4",
               "--set", "design.forecast_datasets=2"])
    assert rc == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    f = s["forecast"]
    assert f["datasets"] == 2
    for p in ("G_s", "alpha"):  # the bound at the chosen points is the design's own sd
        assert f[p]["cramer_rao_sd"] == pytest.approx(s["sd"][p], rel=1e-8)
        assert f[p]["forecast_sd"] > 0
    assert set(s["files"]) == {"design.csv", "design.vtp", "design.png", "sd_vs_n.png"}
    assert s["value"] <= s["upper_bound"]
    for p in ("G_s", "alpha"):  # the chosen points beat the median random placement
        assert s["sd"][p] < s["random_sd_median"][p]
    table = read_table(tmp_path / "design.csv")
    points, _ = read_vtp(tmp_path / "design.vtp")
    np.testing.assert_allclose(np.column_stack([table[c] for c in "xyz"])[::12] * 1e-3, points,
                               rtol=1e-12)
    assert len(points) == 20 and "report:" in capsys.readouterr().out
    w = s["what_it_takes"]["optimal"]  # the SNR that would meet the target at n, from the sd
    assert w["snr_db_at_n"] == pytest.approx(15.0 + 20 * np.log10(w["sd_at_n"] / 0.10))


@pytest.mark.slow
def test_bench_of_a_plan_reports_its_own_reduced_operator(models_dir, tmp_path, capsys):
    """The plan's free set (G_0 free: one exact term more), box and scene keys."""
    plan = tmp_path / "g0.toml"
    plan.write_text('[plan]\nname = "g0"\nkind = "posterior"\n'
                    '[scene_values]\n"measurements.velocity_points" = 0\n'
                    '[parameters]\nG_s = {kind = "uniform", low = 4e6, high = 1.2e7}\n'
                    'G_0 = {kind = "uniform", low = 5e6, high = 7e6}\n'
                    '[reduced]\ntol = 1e-5\n')
    rc = main(["bench", str(models_dir / "coronary.toml"), "--out", str(tmp_path / "b"),
               "--repeats", "1", "--rom-tests", "3", "--plan", str(plan), *COARSE])
    assert rc == 0
    bench = json.loads((tmp_path / "b" / "bench.json").read_text())
    assert bench["rom_affine_terms"] == 2  # the wall at unit modulus, the spot's one field
    assert bench["error_bound_min_ratio"] >= 1.0 and bench["rom_max_relative_error"] < 1e-3
    assert "ladder" not in bench and bench["mle_bias_in_crlb_sd"] < 0.2
    assert set(bench["mle_bias_in_crlb_sd_per_parameter"]) == {"G_s", "G_0"}
    out = capsys.readouterr().out
    assert "box G_s [4e+06, 1.2e+07], G_0 [5e+06, 7e+06]" in out


def test_a_truth_outside_the_box_is_refused_before_the_reduced_operator(models_dir, tmp_path,
                                                                        capsys, monkeypatch):
    # data from the reduced operator itself at a G_s above the prior's support: its
    # prediction there would be an extrapolation; refused before anything is built
    monkeypatch.setenv("BAYESART_CACHE", str(tmp_path / "empty-cache"))
    assert main(["run", str(models_dir / "coronary.toml"),
                 str(models_dir.parent / "inference" / "posterior.toml"), "--out",
                 str(tmp_path / "out"), "--set", "wall.shear_modulus.G_s=2e7",
                 "--set", "data.source=same"]) == 2
    err = capsys.readouterr().err
    assert "`data.source` = 'same'" in err
    assert "`theta['G_s']` = 2e+07 lies outside [3e+06, 1.5e+07]" in err
    cache = tmp_path / "empty-cache"  # nothing was built
    assert not cache.exists() or not any(cache.rglob("*.npz"))


@pytest.mark.parametrize(("option", "message"), [
    (["--host", "nonsense.invalid"], "`--host` 'nonsense.invalid' is not an address"),
    (["--port", "0"], r"`--port` must be in \[1, 65535\], but got 0"),
    (["--port", "70000"], r"`--port` must be in \[1, 65535\], but got 70000")])
def test_a_server_address_it_cannot_listen_on_is_refused_before_the_build(
        models_dir, tmp_path, capsys, monkeypatch, option, message):
    import re

    monkeypatch.setenv("BAYESART_CACHE", str(tmp_path / "empty-cache"))
    assert main(["serve", str(models_dir / "coronary.toml"),
                 str(models_dir.parent / "inference" / "posterior.toml"), *option]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "empty-cache").exists() or not any(
        (tmp_path / "empty-cache").rglob("*.npz"))
