"""``bayesart bench``: speed figures of the forward model, as medians over repeats."""

from __future__ import annotations

import platform
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .bench_error import bench_mle_bias, bench_model_error, conditional_line
from .estimation.data import finer_scene
from .io import write_json
from .likelihood import GaussianMisfit
from .measure.dataset import Dataset, add_noise, noise_variances
from .operators import DEFAULT_PARAMETERS, FullOrderOperator
from .plan import Plan
from .posterior import LogPosterior, Priors
from .reduced import ReducedOperator, describe, reduced_operator
from .reduced.bound import ErrorBound
from .reduced.offline import DEFAULT_BOX, stage_summary
from .reports.figures import figure, save_png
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


# full-order rungs: every element size x these (`mesh.refinement`), a constant ratio 4/3
LADDER_MESH_FACTORS = (16 / 9, 4 / 3, 1.0)
REFERENCE_FACTOR = 0.75  # the fine reference of the ladder (as the synthetic data's model)


def run_bench(scene: Scene, out: str | Path, repeats: int = 5, rom_tests: int = 50,
              rom_tol: float = 1e-6, seed: int = 0, ladder: bool = True,
              ladder_thetas: int = 3, plan: Plan | None = None) -> dict[str, Any]:
    """Time set-up, stiffness refill (numba, NumPy), generic assembly, solid solve, FSI evaluation.

    With ``rom_tests`` > 0 also the reduced-order operator: offline build (or
    cached load), its error against the full-order operator and its bound at
    ``rom_tests`` random parameters of the box, and its online speed; with
    ``ladder`` the error against a fine full-order reference and the time per
    evaluation for full-order meshes and reduced operators of several sizes
    (``ladder.png``), the largest error over ``ladder_thetas`` random parameters.
    With a ``plan`` the reduced operator is the plan's: its free parameters, its priors'
    box, its ``[reduced]`` options and its scene keys; the test parameters are drawn over
    that box, and the ladder and the interpolated and error-model timings (which take
    G_s and alpha) are left out unless those are its free parameters.
    Writes ``out/bench.json``; returns its content with printable ``lines``.
    """
    for name, v, low in (("repeats", repeats, 1), ("rom_tests", rom_tests, 0),
                         ("ladder_thetas", ladder_thetas, 1)):
        if not isinstance(v, int | np.integer) or v < low:
            raise ValueError(f"`{name}` must be an integer >= {low}, but got {v!r}")
    out = Path(out)
    build = {"parameters": DEFAULT_PARAMETERS, "box": DEFAULT_BOX, "tol": rom_tol}
    if plan is not None:
        scene = scene.with_values(dict(plan.config.scene_values))
        build = {"parameters": plan.parameters, "box": plan.priors.box(), **plan.reduced}
        ladder = False
    start = time.perf_counter()
    op = FullOrderOperator(scene)  # the full-order timings at G_s and alpha
    model = op.solid
    setup = time.perf_counter() - start
    G = model.shear_modulus()
    model.stiffness_data(G, "numba")  # compile outside the timing
    t_numba, _ = median_time(lambda: model.stiffness_data(G, "numba"), repeats)
    t_numpy, _ = median_time(lambda: model.stiffness_data(G, "numpy"), max(1, repeats // 2))
    t_generic, _ = median_time(lambda: model.generic_stiffness(G), max(1, min(3, repeats)))
    scale = iter(1.0 + 1e-3 * np.arange(1, repeats + 1))  # a new matrix each time: no reused LU
    t_solve, _ = median_time(lambda: model.solve(G * next(scale)), max(1, min(3, repeats)))
    solvers = _bench_solvers(op, max(1, min(3, repeats)), seed)
    t_fsi = solvers["full_order_direct_median_s"]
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
        **{k: v for k, v in solvers.items() if k != "lines"},
    }
    report["lines"] = [
        f"solid: {report['elements']} elements, {report['dofs']} unknowns, set-up {setup:.2f} s",
        f"stiffness refill, numba:        {t_numba * 1e3:9.1f} ms (median of {repeats})",
        f"stiffness refill, NumPy:        {t_numpy * 1e3:9.1f} ms",
        f"generic scikit-fem assembly:    {t_generic * 1e3:9.1f} ms",
        f"numba refill speed-up:          {t_generic / t_numba:9.1f} x vs generic, "
        f"{t_numpy / t_numba:.1f} x vs NumPy",
        f"solid alone, SolidModel.solve:  {t_solve:9.2f} s (refill + a fresh general LU)",
        f"full-order FSI evaluation:      {t_fsi:9.2f} s ({report['dofs']} solid + "
        f"{report['flow_dofs']} flow unknowns; set-up {setup:.1f} s, once)",
        *solvers["lines"],
    ]
    if rom_tests:
        free = op if plan is None else FullOrderOperator(scene, build["parameters"])
        rom = _bench_reduced(scene, free, report, repeats, rom_tests, build, seed)
        if ladder:
            _bench_ladder(scene, op, rom, report, repeats, seed, out, n_theta=ladder_thetas)
        bench_mle_bias(scene, rom, report)
    write_json(out / "bench.json", {k: v for k, v in report.items() if k != "lines"})
    return report


def _bench_solvers(op: FullOrderOperator, repeats: int, seed: int) -> dict[str, Any]:
    """The full-order evaluation with the direct and the Krylov solid, side by side.

    The same ``repeats`` new theta of the box for both (direct first, so that its
    one-off analysis of the pattern is timed apart), the largest gap between their
    predictions, and the solid's first factorization against a refill of it.
    """
    from .linalg import Factorized

    rng = np.random.default_rng(seed + 1)
    box = DEFAULT_BOX
    thetas = [{"G_s": rng.uniform(*box["G_s"]), "alpha": float(np.exp(rng.uniform(
        *np.log(box["alpha"]))))} for _ in range(repeats)]
    solver = op.solver
    out: dict[str, Any] = {}
    preds: dict[str, list] = {}
    for name in ("direct", "krylov"):
        op.solver = name
        start = time.perf_counter()
        op.predict(thetas[0])  # the first: the pattern's analysis or the preconditioner
        first = time.perf_counter() - start
        times, preds[name], iterations, solid = [], [], [], []
        for th in thetas:
            start = time.perf_counter()
            preds[name].append(op.predict(th))
            times.append(time.perf_counter() - start)
            iterations += op.last_solve["iterations"]
            solid.append(op.last_solve["factorization_s"] + op.last_solve["solve_s"])
        out[f"full_order_{name}_median_s"] = float(np.median(times))
        # the solid's part: the three solves a snapshot of the offline greedy makes too
        out[f"snapshot_solid_{name}_median_s"] = float(np.median(solid))
        out[f"full_order_{name}_first_s"] = first
        if iterations:
            out["krylov_iterations_median"] = float(np.median(iterations))
    op.solver = solver
    gaps = []
    base = (np.stack([(op.C_v @ v).reshape(-1, 3) for v in op.base_flow.velocity], -1)
            if op.flow is not None else None)
    for a, b in zip(preds["direct"], preds["krylov"], strict=True):
        gaps.append(np.abs(b.displacement - a.displacement).max() / np.abs(a.displacement).max())
        if base is not None:
            gaps.append(np.abs(b.velocity - a.velocity).max() / np.abs(a.velocity - base).max())
    A = op.solid.system(op.shear_modulus(thetas[0]))
    fresh, _ = median_time(lambda: Factorized(A, symmetric=True).free(), repeats)
    F = Factorized(A, symmetric=True)
    refill, _ = median_time(lambda: F.refactorize(A), repeats)
    F.free()
    d, k = out["full_order_direct_median_s"], out["full_order_krylov_median_s"]
    out.update({"krylov_vs_direct_max_gap": float(max(gaps)),
                "krylov_over_direct_time": k / d,
                "solid_factorization_first_s": fresh, "solid_factorization_refill_s": refill})
    out["lines"] = [
        f"  solid solver, direct (pattern analysed once): {d:6.2f} s median of {repeats} new "
        f"theta; Krylov (GMRES, homogeneous-wall preconditioner): {k:.2f} s, "
        f"{out.get('krylov_iterations_median', float('nan')):.0f} iterations per solve; "
        f"Krylov/direct {k / d:.2f}; largest gap {max(gaps):.1e}",
        f"  solid factorization: first {fresh:.2f} s, refilled {refill:.2f} s "
        f"({fresh / refill:.1f} x); the solid's three solves of a snapshot: direct "
        f"{out['snapshot_solid_direct_median_s']:.2f} s, Krylov "
        f"{out['snapshot_solid_krylov_median_s']:.2f} s",
    ]
    return out


def _modality_errors(pred, ref) -> dict[str, float]:
    """Relative error of each observed modality."""
    out = {"displacement": float(np.linalg.norm(pred.displacement - ref.displacement)
                                 / np.linalg.norm(ref.displacement))}
    if ref.velocity.size:
        out["velocity"] = float(np.linalg.norm(pred.velocity - ref.velocity)
                                / np.linalg.norm(ref.velocity))
    return out


def convergence_order(factors, predictions) -> dict[str, float]:
    """Observed order p of each modality from full-order predictions on refined meshes.

    ``factors`` are the refinement factors of the rungs, coarse to fine, in a
    constant ratio; ``predictions[k][i]`` the prediction of rung k at parameter i.
    The differences of consecutive rungs, d_k = max_i ||y_k - y_(k+1)|| / ||y_(k+1)||,
    fall as f_k^p; p is the least-squares slope of log d_k against log f_k (no
    reference solution is needed).
    """
    f = np.asarray(factors, dtype=float)
    out = {}
    for m in ("displacement", "velocity"):
        d = []
        for k in range(len(f) - 1):
            errs = [_modality_errors(a, b).get(m) for a, b in
                    zip(predictions[k], predictions[k + 1], strict=True)]
            if any(e is None for e in errs):
                break
            d.append(max(errs))
        if len(d) >= 2 and all(x > 0 for x in d):
            out[m] = float(np.polyfit(np.log(f[:len(d)]), np.log(d), 1)[0])
    return out


def _relative_errors(pred, ref) -> float:
    """Largest relative error of the displacement and (when observed) the velocity."""
    return max(_modality_errors(pred, ref).values())


def _bench_ladder(scene: Scene, op: FullOrderOperator, rom: ReducedOperator, report: dict, repeats: int,
                  seed: int, out: Path, n_theta: int = 3) -> None:
    """Error against a fine full-order reference and time per evaluation, per fidelity."""
    import timeit


    rng = np.random.default_rng(seed + 1)
    box = DEFAULT_BOX
    thetas = np.column_stack([rng.uniform(*box["G_s"], n_theta),
                              np.exp(rng.uniform(*np.log(box["alpha"]), n_theta))])
    start = time.perf_counter()
    fine = FullOrderOperator(finer_scene(scene, REFERENCE_FACTOR))
    refs = [fine.predict(t) for t in thetas]
    report["ladder_reference"] = {"mesh_factor": REFERENCE_FACTOR,
                                  "mesh_size": scene.config.mesh.size * REFERENCE_FACTOR,
                                  "dofs": int(fine.solid.n_unknowns),
                                  "flow_dofs": int(fine.flow.n_unknowns) if fine.flow else 0,
                                  "time_s": (time.perf_counter() - start) / n_theta}
    del fine
    m = scene.config.mesh
    rungs, all_preds = [], []
    for factor in LADDER_MESH_FACTORS:
        with warnings.catch_warnings(record=True) as caught:  # a coarse rung may be
            warnings.simplefilter("always")                 # under-resolved: say so
            fom = op if factor == 1.0 else FullOrderOperator(finer_scene(scene, factor))
        t0 = time.perf_counter()
        preds = [fom.predict(t) for t in thetas]
        all_preds.append(preds)
        per = [_modality_errors(p, r) for p, r in zip(preds, refs, strict=True)]
        rungs.append({"model": "full-order", "mesh_size": m.size * factor,
                      "mesh_factor": factor, "basis_size": None, "eim_terms": None,
                      "dofs": int(fom.solid.n_unknowns),
                      "error": max(max(e.values()) for e in per),
                      "error_by_modality": {k: max(e[k] for e in per) for k in per[0]},
                      "warnings": sorted({str(w.message)[:200] for w in caught}),
                      "time_s": (time.perf_counter() - t0) / n_theta})
    order = convergence_order(LADDER_MESH_FACTORS + (REFERENCE_FACTOR,), all_preds + [refs])
    report["ladder_convergence_order"] = order
    R, Q = rom.size, rom.n_terms
    sizes = sorted({max(2, R // 8), max(2, R // 4), max(2, R // 2), R})
    terms = sorted({max(1, Q // 4), max(1, Q // 2), Q}) if "alpha" in rom.parameters else [Q]
    for q in terms:
        for r in sizes:
            sub = rom.truncated(size=r, eim_terms=q)
            sub.predict(thetas[0])
            t = float(np.median(timeit.repeat(lambda sub=sub: sub.predict(thetas[0]), number=200,
                                              repeat=max(3, repeats)))) / 200
            err = max(_relative_errors(sub.predict(th), ref)
                      for th, ref in zip(thetas, refs, strict=True))
            rungs.append({"model": "reduced", "mesh_size": m.size, "basis_size": r,
                          "eim_terms": q, "dofs": r, "error": err, "time_s": t})
    report["ladder"] = rungs
    report["lines"].append(f"fidelity ladder against the full-order model at {REFERENCE_FACTOR} x "
                           f"every element size ({n_theta} theta); observed order "
                           + ", ".join(f"{k} {v:.2f}" for k, v in order.items()) + ":")
    for g in rungs:
        what = (f"full order, mesh {g['mesh_size']:.2f}" if g["model"] == "full-order" else
                f"reduced, r = {g['basis_size']:3d}, EIM {g['eim_terms']:2d}")
        report["lines"].append(f"  {what:28s} error {g['error']:.2e}  time {g['time_s']:.2e} s")
    _plot_ladder(rungs, out / "ladder.png")


def _plot_ladder(rungs: list[dict], path: Path) -> None:
    fig, ax = figure(figsize=(6.4, 4.4))
    full = [g for g in rungs if g["model"] == "full-order"]
    ax.loglog([g["time_s"] for g in full], [g["error"] for g in full], "ks-",
              label="full order (mesh size)")
    for g in full:
        ax.annotate(f"h = {g['mesh_size']:.2g}", (g["time_s"], g["error"]), fontsize=7,
                    xytext=(4, 4), textcoords="offset points")
    for q in sorted({g["eim_terms"] for g in rungs if g["model"] == "reduced"}):
        sel = [g for g in rungs if g["model"] == "reduced" and g["eim_terms"] == q]
        ax.loglog([g["time_s"] for g in sel], [g["error"] for g in sel], "o-",
                  label=f"reduced, {q} EIM terms (basis size grows)")
    ax.set_xlabel("time per evaluation [s]")
    ax.set_ylabel("max relative error vs fine full order")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path, dpi=120)


def _bench_reduced(scene: Scene, op: FullOrderOperator, report: dict, repeats: int,
                   n_test: int, build: dict, seed: int):
    """Reduced-operator figures: accuracy and bound against ``op``, online speed."""
    import timeit

    rom = reduced_operator(scene, **build)  # one, or one per tile (`reduced.tiles_*`)
    rng = np.random.default_rng(seed)
    box = build["box"]
    thetas = np.column_stack([np.exp(rng.uniform(*np.log(box[k]), n_test)) if k == "alpha"
                              else rng.uniform(*box[k], n_test) for k in rom.parameters])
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

    clean = rom.predict(theta)  # noisy data: a misfit near 0 would time the exact fallback
    noise = noise_variances(clean, {"displacement": 15.0, "velocity": 15.0})
    data = add_noise(clean, noise, rng)
    noise = {k: v if v > 0 else 1.0 for k, v in noise.items()}
    batch = thetas[:32] if len(thetas) >= 32 else np.resize(thetas, (32, thetas.shape[1]))
    misfit = GaussianMisfit(rom, data)
    t_ll = med(lambda: misfit.log_likelihood(batch, noise), 50) / len(batch)
    t_ll1 = med(lambda: misfit.log_likelihood(theta[None], noise), number)
    interp = {}
    if tuple(rom.parameters) == DEFAULT_PARAMETERS:  # the interpolant, the error models
        interp = _bench_interpolated(rom, data, noise, batch, med)
        interp.update(bench_model_error(rom, data, noise, batch, thetas, med, t_ll))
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
        # the output "bounds" are estimators (see ErrorBound): checked here, not certified
        "error_bound_kind": "estimator of the output error (the energy of the unit-load "
                            "state is bounded, with the EIM's error taken as its largest "
                            "over check points of the box); estimated ingredients: "
                            + ", ".join(ErrorBound.estimated),
        "predict_median_s": t_predict,
        "loglik_median_s": t_ll1,
        "loglik_batched_median_s_per_theta": t_ll,
        **interp,
        "rom_speedup_vs_full_order": report["full_order_median_s"] / t_predict,
        "offline_build_s": r.get("offline_build_s"),
        "cached_load_s": r.get("cached_load_s"),
    })
    if r.get("cached_load_s") is None:  # time a reload from the cache just written
        start = time.perf_counter()
        reduced_operator(scene, **build)
        report["cached_load_s"] = time.perf_counter() - start
    report["lines"] += [
        f"reduced operator: {describe(rom)}, "
        f"offline {report['offline_build_s'] or float('nan'):.0f} s, "
        f"cached load {report['cached_load_s']:.2f} s; box "
        + ", ".join(f"{k} [{lo:g}, {hi:g}]" for k, (lo, hi) in box.items()),
        f"  max relative error vs full order ({n_test} random theta): "
        f"{report['rom_max_relative_error']:.2e}; estimator/error min "
        f"{report['error_bound_min_ratio']:.2f}, "
        f"median {report['error_bound_median_effectivity']:.1f}",
        f"  predict {t_predict * 1e6:.1f} us, log-likelihood {t_ll1 * 1e6:.1f} us, batched "
        f"{t_ll * 1e6:.2f} us per theta; {report['rom_speedup_vs_full_order']:.2e} x faster"]
    if interp:
        report["lines"] += [
            _interpolated_line(interp),
            f"  with an approximation-error model of rank {interp['model_error_rank']} per "
            f"modality: projection {interp['model_error_projection_s'] * 1e3:.0f} ms per "
            f"dataset, log-likelihood batched "
            f"{interp['loglik_model_error_batched_median_s_per_theta'] * 1e6:.2f} us per theta "
            f"({interp['loglik_model_error_ratio']:.2f} x without)",
            conditional_line(interp),
        ]
    stages = stage_summary(r)
    if stages:
        report["lines"].append("  " + stages)
        report.update({k: v for k, v in r.items() if k.startswith("stage_")})
        # a snapshot's solid in this build against a refilled factorization's three solves
        # (the full-order direct path's solid, timed above in this run)
        steps = r.get("greedy_steps") or 0
        direct = report.get("snapshot_solid_direct_median_s")
        if steps and direct:
            own = (r.get("stage_solid_factorization_s", 0.0)
                   + r.get("stage_solid_solves_s", 0.0)) / steps
            report["snapshot_solid_build_s"] = own
            report["snapshot_solid_build_over_direct"] = own / direct
            report["lines"].append(
                f"  a greedy snapshot's solid: {own:.2f} s in this build "
                f"({r.get('snapshot_solver', 'cached')}; {r.get('corrections_skipped', 0):.0f} "
                f"correction solves skipped by their bound) against {direct:.2f} s refilled "
                f"and solved directly: {own / direct:.2f}")
    return rom


def _interpolated_line(f: dict) -> str:
    us = {k: (f[k] * 1e6 if f[k] is not None else float("nan")) for k in (
        "loglik_interpolated_batched_median_s_per_theta",
        "logpost_exact_batched_median_s_per_theta",
        "logpost_interpolated_batched_median_s_per_theta")}
    return (f"  interpolated misfit ({f['interpolant_terms']} terms, built in "
            f"{f['interpolant_build_s'] or float('nan'):.2f} s, error "
            f"{f['interpolant_error_nats'] or float('nan'):.1e} nats): log-likelihood "
            f"{us['loglik_interpolated_batched_median_s_per_theta']:.2f} us per theta batched; "
            f"log-posterior {us['logpost_exact_batched_median_s_per_theta']:.2f} us exact, "
            f"{us['logpost_interpolated_batched_median_s_per_theta']:.2f} us interpolated")


def _bench_interpolated(rom: ReducedOperator, data, noise, batch, med) -> dict:
    """The sampler's log-likelihood through the misfit's interpolant, against the exact one."""
    priors = Priors({k: {"kind": "uniform", "low": lo, "high": hi}
                     for k, (lo, hi) in rom.box.items()})
    dataset = Dataset(data, dict(noise))
    exact = LogPosterior(rom, dataset, priors, "known")
    fast = LogPosterior(rom, dataset, priors, "known", likelihood="interpolated")
    info = fast.likelihood_info
    out = {"interpolant_terms": info.get("terms"), "interpolant_build_s": info.get("build_s"),
           "interpolant_error_nats": info.get("error_nats"),
           "logpost_exact_batched_median_s_per_theta": med(lambda: exact(batch), 50) / len(batch),
           "logpost_interpolated_batched_median_s_per_theta":
               med(lambda: fast(batch), 200) / len(batch),
           "loglik_interpolated_batched_median_s_per_theta": None}
    if fast.interpolant is not None:  # the likelihood alone: series and Gaussian terms
        it = fast.interpolant
        out["loglik_interpolated_batched_median_s_per_theta"] = med(
            lambda: fast.log_likelihood(it.evaluate(batch), batch), 200) / len(batch)
    return out
