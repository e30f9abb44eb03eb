"""Reduced FSI against the full partitioned FSI (moved lumen, Aitken fixed point)."""

import numpy as np
import pytest

from bayesart import load_scene
from bayesart.operators import FullOrderOperator
from bayesart.operators.partitioned import partitioned_fsi

THETA = {"G_s": 8e6, "alpha": 2.0}
J = 1  # t = T/2, the peak pressure


def _operator(models_dir, amplitude, **kwargs):
    # the coarse test mesh: the claims are orders in the load, not the mesh's accuracy
    scene = load_scene(models_dir / "coronary.toml",
                       {"load.pressure_amplitude": amplitude, "mesh.size": 2.0,
                        "mesh.refine_size": 0.7, "measurements.velocity_points": 300,
                        "measurements.displacement_points": 100})
    return FullOrderOperator(scene, **kwargs)


def _gap(reduced, full):
    return (np.linalg.norm(reduced.displacement[:, :, J] - full.displacement),
            np.linalg.norm(reduced.velocity[:, :, J] - full.velocity))


@pytest.mark.slow
def test_reduced_fsi_relative_gap_is_small_and_second_order_in_the_load(models_dir):
    gaps, norms = [], []
    for amplitude in (8000.0, 4000.0):  # the wall load halves, the flow stays
        op = _operator(models_dir, amplitude)
        full = partitioned_fsi(op, THETA, J)
        assert full.iterations <= 8 and full.residuals[-1] <= 1e-10
        gaps.append(_gap(op.predict(THETA), full))
        norms.append((np.linalg.norm(full.displacement), np.linalg.norm(full.velocity)))
        if amplitude == 8000.0:
            # the flow perturbation carries the wall's effect: the base flow alone is far off
            base = (op.C_v @ op._base.velocity[J]).reshape(-1, 3)
            assert np.linalg.norm(base - full.velocity) > 10 * gaps[0][1]
            transpiration = FullOrderOperator(op.scene, flow_perturbation="transpiration")
            t_gap = _gap(transpiration.predict(THETA), full)
            assert t_gap[0] / norms[0][0] < 1e-3 and t_gap[1] / norms[0][1] < 1e-3
    (gu, gv), (gu2, gv2) = gaps
    assert gu / norms[0][0] < 1e-3 and gv / norms[0][1] < 1e-3
    # relative gaps, each against its own solution: the displacement scales with the load
    # (its absolute gap is third order), the velocity is driven by the axial drop and stays
    rel_u = (gu / norms[0][0]) / (gu2 / norms[1][0])
    rel_v = (gv / norms[0][1]) / (gv2 / norms[1][1])
    assert rel_u == pytest.approx(4.0, abs=0.6)
    assert rel_v == pytest.approx(4.0, abs=0.6)
    assert norms[0][0] / norms[1][0] == pytest.approx(2.0, rel=0.01)


def test_navier_stokes_rejects_the_mesh_derivative(models_dir):
    scene = load_scene(models_dir / "coronary.toml", {"blood.model": "navier-stokes"})
    with pytest.raises(ValueError, match="'mesh-derivative' is built for `blood.model` = 'stokes'"):
        FullOrderOperator(scene, flow_perturbation="mesh-derivative")
    with pytest.raises(ValueError, match="`flow_perturbation` must be one of"):
        FullOrderOperator(scene, flow_perturbation="exact")
