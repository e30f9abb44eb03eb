"""``bayesart bench``: speed figures of the forward model, as medians over repeats."""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from .io import write_json
from .operators import FullOrderOperator
from .scene import Scene

__all__ = ["median_time", "run_bench"]


def median_time(fn, repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` over ``repeats`` calls (and all the times)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), times


def run_bench(scene: Scene, out: str | Path, repeats: int = 5) -> dict[str, Any]:
    """Time set-up, stiffness refill (numba, NumPy), generic assembly, solid solve, FSI evaluation.

    Writes ``out/bench.json``; returns its content with printable ``lines``.
    """
    if repeats < 1:
        raise ValueError(f"`repeats` must be >= 1, but got {repeats}")
    out = Path(out)
    start = time.perf_counter()
    op = FullOrderOperator(scene)
    model = op.solid
    setup = time.perf_counter() - start
    G = model.shear_modulus()
    model.stiffness_data(G, "numba")  # compile outside the timing
    t_numba, _ = median_time(lambda: model.stiffness_data(G, "numba"), repeats)
    t_numpy, _ = median_time(lambda: model.stiffness_data(G, "numpy"), max(1, repeats // 2))
    t_generic, _ = median_time(lambda: model.generic_stiffness(G), max(1, min(3, repeats)))
    scale = iter(1.0 + 1e-3 * np.arange(1, repeats + 1))  # a new matrix each time: no reused LU
    t_solve, _ = median_time(lambda: model.solve(G * next(scale)), max(1, min(3, repeats)))
    g = scene.values["wall.shear_modulus"]
    thetas = iter([{"G_s": g["G_s"] * (1 + 1e-3 * k), "alpha": g["alpha"]} for k in range(repeats)])
    t_fsi, _ = median_time(lambda: op.predict(next(thetas)), max(1, min(3, repeats)))
    report = {
        "scene": scene.name,
        "machine": {"processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "repeats": repeats,
        "elements": int(model.spaces.region.mesh.nelements),
        "dofs": int(model.n_unknowns),
        "solid_setup_s": setup,
        "refill_numba_median_s": t_numba,
        "refill_numpy_median_s": t_numpy,
        "generic_assembly_median_s": t_generic,
        "refill_speedup_vs_generic": t_generic / t_numba,
        "refill_speedup_vs_numpy": t_numpy / t_numba,
        "full_order_solid_solve_median_s": t_solve,
        "flow_dofs": int(op.flow.n_unknowns) if op.flow is not None else 0,
        "full_order_setup_s": setup,
        "full_order_median_s": t_fsi,
    }
    report["lines"] = [
        f"solid: {report['elements']} elements, {report['dofs']} unknowns, set-up {setup:.2f} s",
        f"stiffness refill, numba:        {t_numba * 1e3:9.1f} ms (median of {repeats})",
        f"stiffness refill, NumPy:        {t_numpy * 1e3:9.1f} ms",
        f"generic scikit-fem assembly:    {t_generic * 1e3:9.1f} ms",
        f"numba refill speed-up:          {t_generic / t_numba:9.1f} x vs generic, "
        f"{t_numpy / t_numba:.1f} x vs NumPy",
        f"full-order solid solve:         {t_solve:9.2f} s (refill + factorization)",
        f"full-order FSI evaluation:      {t_fsi:9.2f} s ({report['dofs']} solid + "
        f"{report['flow_dofs']} flow unknowns; set-up {setup:.1f} s, once)",
    ]
    write_json(out / "bench.json", {k: v for k, v in report.items() if k != "lines"})
    return report
