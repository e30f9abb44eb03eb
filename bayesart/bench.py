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


def run_bench(scene: Scene, out: str | Path, repeats: int = 5, rom_tests: int = 50,
              rom_tol: float = 1e-6, seed: int = 0) -> dict[str, Any]:
    """Time set-up, stiffness refill (numba, NumPy), generic assembly, solid solve, FSI evaluation.

    With ``rom_tests`` > 0 also the reduced-order operator: offline build (or
    cached load), its error against the full-order operator and its bound at
    ``rom_tests`` random parameters of the box, and its online speed.
    Writes ``out/bench.json``; returns its content with printable ``lines``.
    """
    if repeats < 1:
        raise ValueError(f"`repeats` must be >= 1, but got {repeats}")
    if rom_tests < 0:
        raise ValueError(f"`rom_tests` must be >= 0, but got {rom_tests}")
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
    if rom_tests:
        _bench_reduced(scene, op, report, repeats, rom_tests, rom_tol, seed)
    write_json(out / "bench.json", {k: v for k, v in report.items() if k != "lines"})
    return report


def _bench_reduced(scene: Scene, op: FullOrderOperator, report: dict, repeats: int,
                   n_test: int, tol: float, seed: int) -> None:
    """Reduced-operator figures: accuracy and bound against ``op``, online speed."""
    import timeit

    from .reduced import ReducedOperator
    from .reduced.offline import DEFAULT_BOX

    rom = ReducedOperator.build(scene, tol=tol)
    rng = np.random.default_rng(seed)
    box = DEFAULT_BOX
    thetas = np.column_stack([rng.uniform(*box["G_s"], n_test),
                              np.exp(rng.uniform(*np.log(box["alpha"]), n_test))])
    errors, bounds = [], []
    for th in thetas:
        full, red = op.predict(th), rom.predict(th)
        e = [np.linalg.norm(red.displacement - full.displacement) / np.linalg.norm(full.displacement)]
        b = rom.error_bound(th)
        eb = [b.displacement]
        if rom.n_velocity:
            e.append(np.linalg.norm(red.velocity - full.velocity) / np.linalg.norm(full.velocity))
            eb.append(b.velocity)
        errors.append(e)
        bounds.append(eb)
    errors, bounds = np.array(errors), np.array(bounds)
    theta = thetas[0]
    number = 200

    def med(fn, n):
        fn()
        return float(np.median(timeit.repeat(fn, number=n, repeat=max(3, repeats)))) / n

    t_predict = med(lambda: rom.predict(theta), number)
    data = rom.predict(theta)
    noise = {k: float(np.mean(v**2)) * 0.03 if v.size else 1.0  # ~15 dB
             for k, v in (("displacement", data.displacement), ("velocity", data.velocity))}
    batch = thetas[:32] if len(thetas) >= 32 else np.resize(thetas, (32, 2))
    t_ll = med(lambda: rom.log_likelihood_batch(batch, data, noise), 50) / len(batch)
    t_ll1 = med(lambda: rom.log_likelihood(theta, data, noise), number)
    r = rom.report
    report.update({
        "rom_basis_size": rom.size, "rom_affine_terms": rom.n_terms,
        "rom_training_bound": r.get("training_bound"),
        "rom_test_points": n_test,
        "rom_max_relative_error": float(errors.max()),
        "rom_max_relative_error_displacement": float(errors[:, 0].max()),
        "rom_max_relative_error_velocity": float(errors[:, 1].max()) if errors.shape[1] > 1 else None,
        "error_bound_min_ratio": float(np.min(bounds / errors)),
        "error_bound_median_effectivity": float(np.median(bounds / errors)),
        "predict_median_s": t_predict,
        "loglik_median_s": t_ll1,
        "loglik_batched_median_s_per_theta": t_ll,
        "rom_speedup_vs_full_order": report["full_order_median_s"] / t_predict,
        "offline_build_s": r.get("offline_build_s"),
        "cached_load_s": r.get("cached_load_s"),
    })
    if r.get("cached_load_s") is None:  # time a reload from the cache just written
        start = time.perf_counter()
        ReducedOperator.build(scene, tol=tol)
        report["cached_load_s"] = time.perf_counter() - start
    report["lines"] += [
        f"reduced operator: basis {rom.size}, {rom.n_terms} affine terms, "
        f"offline {report['offline_build_s'] or float('nan'):.0f} s, "
        f"cached load {report['cached_load_s']:.2f} s",
        f"  max relative error vs full order ({n_test} random theta): "
        f"{report['rom_max_relative_error']:.2e}; bound/error min "
        f"{report['error_bound_min_ratio']:.2f}, "
        f"median {report['error_bound_median_effectivity']:.1f}",
        f"  predict {t_predict * 1e6:.1f} us, log-likelihood {t_ll1 * 1e6:.1f} us, batched "
        f"{t_ll * 1e6:.2f} us per theta; {report['rom_speedup_vs_full_order']:.2e} x faster",
    ]
