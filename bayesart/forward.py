"""The forward run of a scene: solve and write ``forward.json`` and the fields."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .io import write_flow_vtu, write_json, write_solid_vtu
from .operators import FullOrderOperator
from .physics import solve_solid
from .scene import Scene

__all__ = ["run_forward"]


def run_forward(scene: Scene, out: str | Path) -> dict[str, Any]:
    """Solve the forward model of ``scene``; write ``forward.json`` and the ``.vtu`` fields.

    ``forward.json`` (all values SI: m, m/s, Pa, s) holds the solid under the
    lumen pressure at its peak (``max_wall_displacement``,
    ``lumen_radial_displacement_mean``), and the predicted measurements of the
    full-order operator at the scene's parameters: ``displacement`` (n_u, 3, p)
    at ``displacement_points``, ``velocity`` (n_v, 3, p) at ``velocity_points``,
    ``times``. ``solid.vtu`` holds the solid at the peak lumen pressure,
    ``flow.vtu`` (when the scene observes velocity) the base flow and its
    perturbation at the measurement time of highest pressure.

    Returns
    -------
    dict
        The content of ``forward.json``.
    """
    out = Path(out)
    start = time.perf_counter()
    op = FullOrderOperator(scene)
    model = op.solid
    setup = time.perf_counter() - start
    g = scene.config.wall.shear_modulus
    theta = {"G_s": g.G_s, "alpha": g.alpha}
    t0 = time.perf_counter()
    measurements = op.predict(theta)
    predict_time = time.perf_counter() - t0
    result = solve_solid(scene, model=model)
    G = model.shear_modulus()
    u, du = op.solve_displacement(theta)
    per_time = [
        {
            "time": float(t),
            "lumen_pressure": float(p),
            "max_wall_displacement": model.max_displacement(u[:, j]),
            "lumen_radial_displacement_mean": model.mean_radial_displacement(u[:, j]),
        }
        for j, (t, p) in enumerate(zip(result.times, result.lumen_pressure, strict=True))
    ]
    q = model.spaces.region.quality
    report = {
        "scene": scene.name,
        "units": {"length": "m", "pressure": "Pa", "time": "s", "velocity": "m/s"},
        "dofs": int(result.dofs),
        "displacement_dofs": int(model.spaces.n_displacement),
        "pressure_dofs": int(model.spaces.n_pressure),
        "flow_dofs": int(op.flow.n_unknowns) if op.flow is not None else 0,
        "elements": int(q.n_elements),
        "mesh_quality": {"min": q.min_quality, "median": q.median_quality,
                         "min_jacobian_ratio": q.min_jacobian_ratio},
        "womersley_number": scene.womersley_number,
        "peak_pressure": result.peak_pressure,
        "max_wall_displacement": result.max_wall_displacement,
        "lumen_radial_displacement_mean": result.lumen_radial_displacement_mean,
        "times": result.times,
        "lumen_pressure": result.lumen_pressure,
        "per_time": per_time,
        "shear_modulus_range": [float(np.min(G)), float(np.max(G))],
        "displacement_points": measurements.displacement_points,
        "velocity_points": measurements.velocity_points,
        "displacement": measurements.displacement,
        "velocity": measurements.velocity,
        "setup_time_s": setup,
        "predict_time_s": predict_time,
        "wall_time_s": time.perf_counter() - start,
    }
    write_solid_vtu(out / "solid.vtu", model, result.peak_pressure * result.unit_displacement, G)
    if op.flow is not None:
        j = int(np.argmax(result.lumen_pressure))
        v0 = op.base_flow.velocity[j]
        v1 = op.perturbation(j, u[:, j], du[:, j])
        write_flow_vtu(out / "flow.vtu", op.flow, {"base_velocity": v0, "perturbation": v1,
                                                   "velocity": v0 + v1})
    write_json(out / "forward.json", report)
    return report
