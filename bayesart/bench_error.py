"""``bayesart bench``: the MLE bias from the reduction; the misfit's cost with an error model."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from .estimation import cramer_rao, estimate
from .likelihood import GaussianMisfit, ModelError
from .measure.dataset import Dataset, noise_variances
from .operators import FullOrderOperator
from .posterior import LogPosterior, Priors

if TYPE_CHECKING:
    from .reduced import ReducedOperator
    from .reduced.tiles import TiledOperator
    from .scene import Scene

__all__ = ["bench_mle_bias", "bench_model_error", "conditional_line"]


def bench_model_error(rom: ReducedOperator, data, noise, batch, thetas, med, plain: float) -> dict:
    """The misfit's cost with an error model: its shape, not its physics (for timing only).

    The discrepancy draws are the reduced predictions at the test thetas less their mean
    (rank draws - 1), so the whitening has the rank a real error model of as many draws has.
    """
    preds = [rom.predict(t) for t in thetas[:20]]
    A = {m: np.array([np.ravel(getattr(p, m)) for p in preds]) for m in ("displacement",
                                                                          "velocity")}
    E = {m: a - a.mean(axis=0) for m, a in A.items()}
    err = ModelError.from_discrepancies(E, "timing only", energy=1.0)
    ds = Dataset(data, noise, model_error=err)
    start = time.perf_counter()
    misfit = GaussianMisfit.of(rom, ds)
    build = time.perf_counter() - start
    t = med(lambda: misfit.log_likelihood(batch, noise), 50) / len(batch)
    # the conditional model: its mean follows the predictions' components (as many as
    # 20 draws allow), the rest of the draws' variation is its covariance
    rng = np.random.default_rng(1)
    (lo, hi), (alo, ahi) = rom.box["G_s"], rom.box["alpha"]
    preds = [rom.predict(t) for t in np.column_stack([rng.uniform(lo, hi, 20), np.exp(
        rng.uniform(np.log(alo), np.log(ahi), 20))])]
    A = {m: np.array([np.ravel(getattr(p, m)) for p in preds]) for m in A}
    E = {m: a - a.mean(axis=0) for m, a in A.items()}
    E = {m: e + 0.1 * (np.std(e) if e.size else 0.0) * rng.standard_normal(e.shape)
         for m, e in E.items()}
    cond = ModelError.fit(A, E, "timing only", energy=1.0, max_features=6)
    start = time.perf_counter()
    cmisfit = GaussianMisfit.of(rom, Dataset(data, noise, model_error=cond))
    cbuild = time.perf_counter() - start
    tc = med(lambda: cmisfit.log_likelihood(batch, noise), 50) / len(batch)
    priors = Priors({k: {"kind": "uniform", "low": lo, "high": hi}
                     for k, (lo, hi) in rom.box.items()})
    fast = LogPosterior(rom, Dataset(data, dict(noise), model_error=cond), priors, "known",
                        likelihood="interpolated")
    ti = None
    if fast.interpolant is not None:
        it = fast.interpolant
        ti = med(lambda: fast.log_likelihood(it.evaluate(batch), batch), 200) / len(batch)
    return {"model_error_rank": max(len(v) for v in err.variances.values()),
            "model_error_projection_s": build,
            "loglik_model_error_batched_median_s_per_theta": t,
            "loglik_model_error_ratio": t / plain,
            "conditional_features": cond.n_features,
            "conditional_projection_s": cbuild,
            "loglik_conditional_batched_median_s_per_theta": tc,
            "loglik_conditional_interpolated_batched_median_s_per_theta": ti,
            "conditional_interpolant_build_s": fast.likelihood_info.get("build_s")}


def conditional_line(f: dict) -> str:
    """The bench report's line of the conditional error model's figures."""
    ti = f["loglik_conditional_interpolated_batched_median_s_per_theta"]
    return (f"  conditional error model ({f['conditional_features']['displacement']} and "
            f"{f['conditional_features']['velocity']} features): projection "
            f"{f['conditional_projection_s'] * 1e3:.0f} ms per dataset, log-likelihood batched "
            f"{f['loglik_conditional_batched_median_s_per_theta'] * 1e6:.2f} us per theta, "
            f"interpolated {ti * 1e6 if ti is not None else float('nan'):.2f} us (interpolant "
            f"{f['conditional_interpolant_build_s'] or float('nan'):.2f} s)")


def bench_mle_bias(scene: Scene, rom: ReducedOperator | TiledOperator,
                   report: dict, snr_db: float = 40.0,
                    n_displacement: int = 1000) -> None:
    """Bias the reduced operator's error puts into the MLE, in Cramér-Rao standard deviations.

    At the most demanding study point (``snr_db`` on both modalities,
    ``n_displacement`` displacement points and the scene's velocity points): the
    full-order operator's noise-free data at the scene's parameters are fitted
    by maximum likelihood with known variances (weighted least squares) with the
    reduced operator; the full-order fit of its own noise-free data is the truth. The
    truth is the scene's parameters, or where one lies outside the operator's box, the
    box's centre in it (geometric for alpha).
    """
    start = time.perf_counter()
    demanding = scene.with_values({"measurements.displacement_points": n_displacement})
    fom = FullOrderOperator(demanding, rom.parameters)
    truth = np.array([scene.parameter_values[p] for p in rom.parameters])
    for i, (lo, hi) in enumerate(rom.box.values()):
        if not lo <= truth[i] <= hi:
            truth[i] = np.sqrt(lo * hi) if rom.parameters[i] == "alpha" else 0.5 * (lo + hi)
    clean = fom.predict(truth)
    noise = noise_variances(clean, {"displacement": snr_db, "velocity": snr_db})
    red = rom.at_displacement_points(fom.displacement_points)
    est = estimate(red, Dataset(clean, noise), method="ls-trust-region", x0=truth)
    crb = cramer_rao(red, truth, noise)
    if not crb.identifiable:
        report["mle_bias_message"] = crb.message
        return
    bias = (est.x - truth) / crb.sd
    report.update({
        "mle_bias_in_crlb_sd": float(np.max(np.abs(bias))),
        "mle_bias_in_crlb_sd_per_parameter": dict(zip(rom.parameters, bias.tolist(), strict=True)),
        "mle_bias_point": {"snr_db": snr_db, "displacement_points": n_displacement,
                           "theta": dict(zip(rom.parameters, truth.tolist(), strict=True)),
                           "velocity_points": int(fom.n_velocity),
                           "crlb_sd": dict(zip(rom.parameters, crb.sd.tolist(), strict=True))},
        "mle_bias_time_s": time.perf_counter() - start,
    })
    report["lines"].append(
        f"MLE bias from the reduced operator's error at {snr_db:g} dB, {n_displacement} + "
        f"{fom.n_velocity} points: " + ", ".join(f"{p} {b:+.2e}" for p, b in
                                                zip(rom.parameters, bias, strict=True))
        + " Cramér-Rao sd")
