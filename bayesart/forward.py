"""The forward run of a scene: solve and write ``forward.json`` and the fields."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .io import write_json, write_solid_vtu
from .physics import SolidModel, solve_solid
from .scene import Scene

__all__ = ["run_forward"]


def run_forward(scene: Scene, out: str | Path) -> dict[str, Any]:
    """Solve the solid of ``scene`` and write ``out/forward.json`` and ``out/solid.vtu``.

    All values in ``forward.json`` are SI (m, Pa, s).

    Returns
    -------
    dict
        The content of ``forward.json``.
    """
    out = Path(out)
    start = time.perf_counter()
    model = SolidModel.from_scene(scene)
    setup = time.perf_counter() - start
    result = solve_solid(scene, model=model)
    G = model.shear_modulus()
    peak_u = result.peak_pressure * result.unit_displacement
    per_time = [
        {
            "time": float(t),
            "lumen_pressure": float(p),
            "max_wall_displacement": float(p * model.max_displacement(result.unit_displacement)),
            "lumen_radial_displacement_mean": float(
                p * model.mean_radial_displacement(result.unit_displacement)),
        }
        for t, p in zip(result.times, result.lumen_pressure, strict=True)
    ]
    q = model.spaces.region.quality
    report = {
        "scene": scene.name,
        "units": {"length": "m", "pressure": "Pa", "time": "s", "velocity": "m/s"},
        "dofs": int(result.dofs),
        "displacement_dofs": int(model.spaces.n_displacement),
        "pressure_dofs": int(model.spaces.n_pressure),
        "elements": int(q.n_elements),
        "mesh_quality": {"min": q.min_quality, "median": q.median_quality,
                         "min_jacobian_ratio": q.min_jacobian_ratio},
        "peak_pressure": result.peak_pressure,
        "max_wall_displacement": result.max_wall_displacement,
        "lumen_radial_displacement_mean": result.lumen_radial_displacement_mean,
        "times": result.times,
        "lumen_pressure": result.lumen_pressure,
        "per_time": per_time,
        "shear_modulus_range": [float(np.min(G)), float(np.max(G))],
        "setup_time_s": setup,
        "wall_time_s": time.perf_counter() - start,
    }
    write_solid_vtu(out / "solid.vtu", model, peak_u, G)
    write_json(out / "forward.json", report)
    return report
