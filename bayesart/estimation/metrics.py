"""Performance measures of estimators over Monte-Carlo trials (thesis eq. 5.5, 5.6)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..likelihood import MODALITIES, GaussianMisfit
from ..measure.measurements import Measurements
from ..operators.protocol import ForwardOperator

__all__ = ["ModelMisfitWarning", "Performance", "goodness_of_fit", "misfit_ratio", "performance"]


@dataclass(frozen=True)
class Performance:
    """Accuracy of estimates of one truth over trials.

    Attributes
    ----------
    n_trials : int
    bias : ndarray
        Mean of estimate - truth, per parameter.
    mse : ndarray
        E[(estimate - truth)^2] per parameter.
    relative_mse : ndarray
        mse / truth^2 per parameter.
    lumped_relative_mse : float
        Thesis eq. 5.5: E||estimate - truth||^2 / ||truth||^2 (dominated by the
        parameter with the largest value; kept for comparison with the thesis).
    efficiency : ndarray or None
        mse / CRLB per parameter (1 for an efficient unbiased estimator).
    bias_in_sd : ndarray or None
        bias / sqrt(CRLB) per parameter.
    mse_standard_error : ndarray
        Monte-Carlo standard error of ``mse``.
    """

    n_trials: int
    bias: np.ndarray
    mse: np.ndarray
    relative_mse: np.ndarray
    lumped_relative_mse: float
    efficiency: np.ndarray | None
    bias_in_sd: np.ndarray | None
    mse_standard_error: np.ndarray


def performance(estimates, truth, crlb=None) -> Performance:
    """Bias, MSE, relative MSE and efficiency of ``estimates`` (trials x parameters).

    ``crlb`` is the Cramér-Rao variance of each parameter (the diagonal, or the
    matrix). Trials with a non-finite estimate are an error, not dropped.
    """
    E = np.atleast_2d(np.asarray(estimates, dtype=float))
    t = np.atleast_1d(np.asarray(truth, dtype=float))
    if E.ndim != 2 or E.shape[1] != t.size or len(E) == 0:
        raise ValueError(f"`estimates` must have shape (n_trials, {t.size}), but got {E.shape}")
    if not np.all(np.isfinite(E)):
        raise ValueError(f"`estimates` has {int(np.sum(~np.isfinite(E)))} non-finite values")
    err = E - t
    sq = err**2
    mse = sq.mean(axis=0)
    se = sq.std(axis=0, ddof=1) / np.sqrt(len(E)) if len(E) > 1 else np.full(t.size, np.nan)
    eff = bias_sd = None
    if crlb is not None:
        c = np.asarray(crlb, dtype=float)
        c = np.diag(c) if c.ndim == 2 else np.atleast_1d(c)
        eff = mse / c
        bias_sd = err.mean(axis=0) / np.sqrt(c)
    return Performance(n_trials=len(E), bias=err.mean(axis=0), mse=mse, relative_mse=mse / t**2,
                       lumped_relative_mse=float(np.mean(np.sum(sq, axis=1)) / (t @ t)),
                       efficiency=eff, bias_in_sd=bias_sd, mse_standard_error=se)


def goodness_of_fit(predicted: Measurements, data: Measurements) -> float:
    """Thesis eq. 5.6: sum of squared residuals over p (n_v + n_u) (vector points)."""
    ru = np.asarray(predicted.displacement) - np.asarray(data.displacement)
    rv = np.asarray(predicted.velocity) - np.asarray(data.velocity)
    p = len(data.times)
    n = data.displacement.shape[0] + data.velocity.shape[0]
    return float((np.sum(ru**2) + np.sum(rv**2)) / (p * n))


class ModelMisfitWarning(UserWarning):
    """The fit leaves residuals well above the noise: the model's own error dominates."""


def misfit_ratio(operator: ForwardOperator, dataset, theta, warn: bool = True, sigmas: float = 5.0
                 ) -> dict[str, float]:
    """Residual mean square over the noise variance, per modality, at ``theta``.

    With the right model and known noise it is 1 within sqrt(2 / n) (chi-square
    over n entries). Far above that, the model's own error (discretization, a
    reduced operator, missing physics) exceeds the noise: estimates are biased
    by more than their Cramér-Rao sd says, and credible intervals are too narrow.

    Parameters
    ----------
    operator : ForwardOperator
    dataset : Dataset
        Its ``noise`` holds the variances (modalities with 0, nan or no entries
        are left out).
    theta : array_like or mapping
    warn : bool
        Issue a :class:`ModelMisfitWarning` when a ratio exceeds 1 by more than
        ``sigmas`` chi-square standard deviations.

    Returns
    -------
    dict
        ``{modality: ratio}`` for the modalities with a known noise variance.
    """
    import warnings

    misfit = GaussianMisfit.of(operator, dataset)
    ss = dict(zip(MODALITIES, misfit.sum(theta), strict=True))
    out = {}
    for k, s in ss.items():
        n = misfit.n[k]
        var = dataset.noise.get(k, float("nan"))
        if n == 0 or not np.isfinite(var) or var <= 0:
            continue
        out[k] = s / (n * var)
        limit = 1.0 + sigmas * np.sqrt(2.0 / n)
        if warn and out[k] > limit:
            warnings.warn(
                f"the {k} residual is {out[k]:.3g} times its noise variance (1 within "
                f"{limit - 1:.2g} expected): the model's own error exceeds the noise, so the "
                "estimate is biased by more than its Cramér-Rao sd and credible intervals are "
                "too narrow; use a finer model or trust only lower SNRs",
                ModelMisfitWarning, stacklevel=2)
    return out
