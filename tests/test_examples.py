import runpy
from pathlib import Path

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
        assert s["hdi"][p][0] < s["mean"][p] < s["hdi"][p][1]
        assert s["diagnostics"]["r_hat"][p] <= 1.01
    assert "95 % HDI" in capsys.readouterr().out


@pytest.mark.slow
def test_crlb_vs_mse_example(rom):
    rows = runpy.run_path(str(EXAMPLES / "crlb_vs_mse.py"))["main"](snrs=(30.0, 50.0), trials=60)
    # the bound falls 10x per 10 dB, and the MSE approaches it from above as the SNR grows
    assert rows[1]["relative_crlb"][0] < 0.02 * rows[0]["relative_crlb"][0]
    assert all(0.6 < e < 1.6 for e in rows[1]["efficiency"])


@pytest.mark.slow
def test_calibration_example(rom, capsys):  # a few datasets of the coarse operator
    s = runpy.run_path(str(EXAMPLES / "calibration.py"))["main"](n_datasets=4, coarse=True)
    assert s["parameters"] == ("G_s", "alpha")
    assert all(sum(col) == 4 for col in zip(*s["counts"], strict=True))
    assert all(0 <= c <= 1 for c in s["coverage"])
    assert "90 % coverage" in capsys.readouterr().out
