"""``bayesart bench``: the misfit's cost with an approximation-error model (constant and conditional)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from .likelihood import GaussianMisfit, ModelError
from .measure.dataset import Dataset
from .posterior import LogPosterior, Priors

if TYPE_CHECKING:
    from .reduced import ReducedOperator

__all__ = ["bench_model_error", "conditional_line"]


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
