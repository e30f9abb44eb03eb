"""Reduced FSI against the full partitioned FSI (moved lumen, Aitken fixed point)."""

import numpy as np
import pytest

from bayesart import load_scene
from bayesart.operators import FullOrderOperator
from bayesart.verification.partitioned import partitioned_fsi

THETA = {"G_s": 8e6, "alpha": 2.0}
PEAK = 1  # t = T/2, the peak pressure; at T/4 and 3T/4 (indices 0, 2) the wall moves


def _operator(models_dir, amplitude, **kwargs):
    # the coarse test mesh: the claims are orders in the load, not the mesh's accuracy
    scene = load_scene(models_dir / "coronary.toml",
                       {"load.pressure_amplitude": amplitude, "mesh.size": 2.0,
                        "mesh.refine_size": 0.7, "measurements.velocity_points": 300,
                        "measurements.displacement_points": 100})
    return FullOrderOperator(scene, **kwargs)


def _gap(reduced, full, j):
    return (np.linalg.norm(reduced.displacement[:, :, j] - full.displacement),
            np.linalg.norm(reduced.velocity[:, :, j] - full.velocity))


@pytest.mark.slow
def test_reduced_fsi_relative_gap_is_small_and_second_order_in_the_load(models_dir):
    times = (0, PEAK, 2)
    gaps, norms = {j: [] for j in times}, {j: [] for j in times}
    for amplitude in (8000.0, 4000.0):  # the wall load halves, the flow stays
        op = _operator(models_dir, amplitude)
        assert abs(op._dw[0]) > 1 and abs(op._dw[2]) > 1 and abs(op._dw[PEAK]) < 1e-12
        pred = op.predict(THETA)
        for j in times:
            full = partitioned_fsi(op, THETA, j)
            assert full.iterations <= 8 and full.residuals[-1] <= 1e-10
            gaps[j].append(_gap(pred, full, j))
            norms[j].append((np.linalg.norm(full.displacement), np.linalg.norm(full.velocity)))
            if amplitude == 8000.0 and j == PEAK:
                # the flow perturbation carries the wall's effect: the base flow alone is far off
                base = (op.C_v @ op.base_flow.velocity[j]).reshape(-1, 3)
                assert np.linalg.norm(base - full.velocity) > 10 * gaps[j][0][1]
                transpiration = FullOrderOperator(op.scene, flow_perturbation="transpiration")
                t_gap = _gap(transpiration.predict(THETA), full, j)
                assert t_gap[0] / norms[j][0][0] < 1e-3 and t_gap[1] / norms[j][0][1] < 1e-3
    for j in times:
        (gu, gv), (gu2, gv2) = gaps[j]
        n, n2 = norms[j]
        assert gu / n[0] < 1e-3 and gv / n[1] < 1e-3
        # relative gaps, each against its own solution: the displacement scales with the load
        # (its absolute gap is third order), the velocity is driven by the axial drop and stays
        rel_u = (gu / n[0]) / (gu2 / n2[0])
        rel_v = (gv / n[1]) / (gv2 / n2[1])
        print(f"t index {j}: relative gap falls x{rel_u:.3f} (displacement), x{rel_v:.3f} "
              f"(velocity) when the load halves")
        assert rel_u == pytest.approx(4.0, abs=0.6), j
        assert rel_v == pytest.approx(4.0, abs=0.6), j
        assert n[0] / n2[0] == pytest.approx(2.0, rel=0.01)


def test_navier_stokes_rejects_the_mesh_derivative(models_dir):
    scene = load_scene(models_dir / "coronary.toml", {"blood.model": "navier-stokes"})
    with pytest.raises(ValueError, match="'mesh-derivative' is built for `blood.model` = 'stokes'"):
        FullOrderOperator(scene, flow_perturbation="mesh-derivative")
    with pytest.raises(ValueError, match="`flow_perturbation` must be one of"):
        FullOrderOperator(scene, flow_perturbation="exact")
