import numpy as np
import pytest

from bayesart import load_scene
from bayesart.operators import FullOrderOperator
from bayesart.physics.partitioned import partitioned_fsi

THETA = {"G_s": 8e6, "alpha": 2.0}


def _gaps(models_dir, amplitude):
    scene = load_scene(models_dir / "coronary.toml",
                       {"load.pressure_amplitude": amplitude,
                        "measurements.velocity_points": 300,
                        "measurements.displacement_points": 100})
    op = FullOrderOperator(scene)
    reduced = op.predict(THETA)
    j = 1  # t = T/2, the peak pressure
    full = partitioned_fsi(op, THETA, j)
    return op, reduced, full, j


@pytest.mark.slow
def test_reduced_fsi_agrees_with_partitioned_fsi(models_dir):
    op, reduced, full, j = _gaps(models_dir, 8000.0)
    assert full.iterations <= 8 and full.residuals[-1] <= 1e-10
    gap_u = np.linalg.norm(reduced.displacement[:, :, j] - full.displacement)
    gap_v = np.linalg.norm(reduced.velocity[:, :, j] - full.velocity)
    assert gap_u / np.linalg.norm(full.displacement) < 1e-3
    assert gap_v / np.linalg.norm(full.velocity) < 1e-3
    # the flow perturbation carries the wall's effect: the base flow alone is 10x further off
    base = (op.C_v @ op._base.velocity[j]).reshape(-1, 3)
    assert np.linalg.norm(base - full.velocity) > 10 * gap_v
