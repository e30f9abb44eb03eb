import runpy
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.slow
def test_forward_operator_example(capsys):
    summary = runpy.run_path(str(EXAMPLES / "forward_operator.py"))["main"]()
    # a stiff spot makes the wall move less and so the lumen widen less: slower blood
    assert summary["displacement_change"] < 0
    assert summary["velocity_change_m_s"] < 0
    assert 1e-7 < summary["median_displacement_m"] < 1e-4
    assert 0.05 < summary["median_axial_velocity_m_s"] < 1.0
    assert "velocity_change_m_s" in capsys.readouterr().out


@pytest.mark.slow
def test_quickstart_example(rom, capsys):  # `rom`: the same coarse operator, built once
    s = runpy.run_path(str(EXAMPLES / "quickstart.py"))["main"]()
    for p in ("G_s", "alpha"):
        lo, hi = s["hdi"][p]
        assert lo <= s["truth"][p] <= hi  # seeded data: the truth inside the 95 % interval
        assert s["diagnostics"]["r_hat"][p] <= 1.01
    # 60 + 60 points at 30 dB: G_s lies on a ridge with alpha, and its 95 % interval is
    # wider than the local bound's (measured 1.8 x); a sampler stuck near the mode is not
    lo, hi = s["hdi"]["G_s"]
    assert hi - lo > 2 * 1.959964 * s["crlb_sd"]["G_s"]
    assert "95 % HDI" in capsys.readouterr().out


@pytest.mark.slow
def test_crlb_vs_mse_example(rom):
    rows = runpy.run_path(str(EXAMPLES / "crlb_vs_mse.py"))["main"](snrs=(30.0, 50.0), trials=60)
    # the bound falls 10x per 10 dB, and the MSE approaches it from above as the SNR grows
    assert rows[1]["relative_crlb"][0] < 0.02 * rows[0]["relative_crlb"][0]
    assert all(0.6 < e < 1.6 for e in rows[1]["efficiency"])


@pytest.mark.slow
def test_calibration_example(rom, capsys):  # a few datasets of the coarse operator
    # the example runs and prints what it computed; calibration itself (400 datasets) is
    # checked by test_posterior's SBC tests, which a handful of datasets cannot be
    s = runpy.run_path(str(EXAMPLES / "calibration.py"))["main"](n_datasets=4, coarse=True)
    out = capsys.readouterr().out
    for p, c in zip(s["parameters"], s["coverage"], strict=True):
        assert f"{p:6s} rank deciles" in out and f"90 % coverage {c:.1%}" in out


@pytest.mark.slow
def test_measured_data_example(rom, tmp_path, capsys):  # `rom`: the coarse basis, built once
    import bayesart
    from bayesart.measure.files import load_data

    s = runpy.run_path(str(EXAMPLES / "measured_data.py"))["main"](
        coarse=True, out=tmp_path, formats=("csv",))
    assert 0.03 < s["missing"] < 0.07  # 5 % of the entries left out
    summary = s["summaries"]["csv"]
    for p in ("G_s", "alpha"):  # data of another model: the truth inside the 95 % HDI
        assert s["inside"][p], (p, summary["credible_intervals"][p], s["truth"][p])
        assert summary["diagnostics"]["r_hat"][p] <= 1.01
    counts = summary["data"]["counts"]
    assert counts["velocity"]["used"] < counts["velocity"]["entries"]
    # the new point set read the cached basis (its cost is printed by the run, not timed here)
    rom_info = summary["reduced_operator"]
    assert Path(rom_info["outputs_file"]).is_file() and rom_info["output_maps_s"] > 0
    # the example's VTU and VTP files hold the CSV's observation, entry for entry (missing
    # ones too), so a run on either is the CSV's run (test_data_files: the four formats)
    scene = bayesart.load_run(tmp_path / "run-csv").scene
    ref = load_data(s["files"]["csv"], scene).observed
    for kind in ("vtu", "vtp", "npz"):
        obs = load_data(s["files"][kind], scene).observed
        assert np.array_equal(obs.times, ref.times), kind
        for m in ("displacement", "velocity"):
            assert np.array_equal(getattr(obs, f"{m}_points"), getattr(ref, f"{m}_points"))
            a, b = obs.rows(m), ref.rows(m)
            assert (a.matrix != b.matrix).nnz == 0
            assert np.array_equal(a.value, b.value, equal_nan=True), (kind, m)
            assert np.array_equal(a.sigma, b.sigma, equal_nan=True), (kind, m)
    assert "truth inside: yes" in capsys.readouterr().out


@pytest.mark.slow
def test_design_points_example(rom, tmp_path, capsys):  # `rom`: the coarse basis, built once
    from conftest import COARSE

    from bayesart.io.vtp import read_vtp
    from bayesart.measure.files import read_table

    overrides = {k: v for k, v in COARSE.items() if k != "measurements.displacement_points"}
    s = runpy.run_path(str(EXAMPLES / "design_points.py"))["main"](
        candidates=300, n=20, out=tmp_path, overrides=overrides, tol=1e-4)
    d = s["design"]
    out = capsys.readouterr().out
    assert f"Cramer-Rao sd of G_s   : D-optimal {d.sd[0]:.1%}" in out
    table = read_table(s["files"][0])  # the plan of the examination, in the data format
    scene_unit = 1e-3
    pts = np.column_stack([table[c] for c in "xyz"])[::12] * scene_unit  # 3 components x 4 times
    np.testing.assert_allclose(pts, d.points, rtol=1e-12)
    assert np.isnan(table["value"]).all() and len(table["value"]) == 20 * 12
    points, data = read_vtp(s["files"][1])
    np.testing.assert_allclose(points, d.points, rtol=1e-12)
    assert s["files"][2].stat().st_size > 10_000  # the picture
