"""Predict Doppler velocity and MRI displacement for two wall stiffnesses.

Run: python examples/forward_operator.py  (a coarse mesh, about half a minute)
"""

from pathlib import Path

import numpy as np

import bayesart
from bayesart.operators import FullOrderOperator

MODELS = Path(__file__).resolve().parents[1] / "models"


def main() -> dict:
    scene = bayesart.load_scene(MODELS / "coronary.toml",
                                {"mesh.size": 1.5, "mesh.refine_radius": 0.0,
                                 "measurements.velocity_points": 200,
                                 "measurements.displacement_points": 100})
    op = FullOrderOperator(scene, flow_perturbation="transpiration")
    healthy = op.predict({"G_s": 6e6, "alpha": 2.0})   # G_s = G_0: no stiff spot
    diseased = op.predict({"G_s": 1.5e7, "alpha": 2.0})
    j = 1  # t = T/2, the peak pressure
    u0 = np.linalg.norm(healthy.displacement[:, :, j], axis=1)
    u1 = np.linalg.norm(diseased.displacement[:, :, j], axis=1)
    dv = diseased.velocity[:, 2, j] - healthy.velocity[:, 2, j]
    summary = {
        "median_displacement_m": float(np.median(u0)),
        "displacement_change": float(np.median(u1 / u0 - 1)),
        "median_axial_velocity_m_s": float(np.median(healthy.velocity[:, 2, j])),
        "velocity_change_m_s": float(np.median(dv)),
    }
    for k, v in summary.items():
        print(f"{k:28s} {v: .4g}")
    return summary


if __name__ == "__main__":
    main()
