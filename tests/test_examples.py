import runpy
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_forward_operator_example(capsys):
    summary = runpy.run_path(str(EXAMPLES / "forward_operator.py"))["main"]()
    # a stiff spot makes the wall move less and so the lumen widen less: slower blood
    assert summary["displacement_change"] < 0
    assert summary["velocity_change_m_s"] < 0
    assert 1e-7 < summary["median_displacement_m"] < 1e-4
    assert 0.05 < summary["median_axial_velocity_m_s"] < 1.0
    assert "velocity_change_m_s" in capsys.readouterr().out
