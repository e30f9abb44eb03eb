import json

import meshio
import numpy as np
import pytest

from bayesart.cli import main

COARSE = ["--set", "mesh.size=1.5", "--set", "mesh.refine_radius=0"]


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


def test_bench_prints_and_writes_figures(models_dir, tmp_path, capsys):
    rc = main(["bench", str(models_dir / "coronary.toml"), "--out", str(tmp_path), "--repeats",
               "2", *COARSE])
    assert rc == 0
    bench = json.loads((tmp_path / "bench.json").read_text())
    assert bench["refill_numba_median_s"] > 0 and bench["generic_assembly_median_s"] > 0
    assert "speed-up" in capsys.readouterr().out
