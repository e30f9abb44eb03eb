r"""What posterior sd a design can expect: its preposterior mean over simulated datasets.

The Cramér-Rao sd at the truth, sqrt(diag F(theta)^-1), is what the optimal design
maximizes; it is the posterior sd only when the posterior is Gaussian with the
information of the truth. At the thesis's 15 dB it is not: the posterior of
(G_s, alpha) follows a curved ridge whose width changes along it, and over 50
datasets at the D-optimal points the mean posterior sd was 1.57 (G_s) and 1.47
(alpha) times the bound at the truth (``docs/api.md``). Averaging the bound over
simulated estimates does not mend this (1.40 times, the estimates' own spread
being wider than the bound).

The forecast here is the Bayesian design's own quantity, the expected posterior
sd E_y[sd(theta | y)] for y drawn at the truth: ``datasets`` noise draws at the
design's points, each posterior computed on the zoomed quantile grid of
:func:`~bayesart.posterior.grid.grid_posterior` (exact up to the grid, no
sampler), and the mean of their sds with its Monte-Carlo standard error. Its
noise draws are a stream of their own (``seed``, 1, i), not those of a check's
datasets.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..estimation.crlb import fisher_information, parameter_scales
from ..measure.dataset import Dataset, add_noise
from ..operators.protocol import ForwardOperator
from ..posterior.grid import grid_posterior
from ..posterior.priors import Priors
from .points import relative_sd

__all__ = ["PosteriorForecast", "forecast_posterior_sd"]


@dataclass(frozen=True)
class PosteriorForecast:
    """Result of :func:`forecast_posterior_sd`.

    Attributes
    ----------
    parameters : tuple of str
    theta : ndarray, shape (k,)
        The truth the datasets were drawn at.
    sd : ndarray, shape (datasets, k)
        Each simulated dataset's posterior sd, relative to each parameter's scale
        (:func:`~bayesart.design.points.relative_sd`).
    cramer_rao_sd : ndarray, shape (k,)
        The Cramér-Rao sd at theta (the local prediction), relative the same way.
    cells : int
        Grid cells per parameter.
    seconds : float
    """

    parameters: tuple[str, ...]
    theta: np.ndarray
    sd: np.ndarray
    cramer_rao_sd: np.ndarray
    cells: int
    seconds: float

    @property
    def mean(self) -> np.ndarray:
        """The forecast: mean relative posterior sd over the datasets, per parameter."""
        return self.sd.mean(axis=0)

    @property
    def standard_error(self) -> np.ndarray:
        """Monte-Carlo standard error of :attr:`mean` (nan for one dataset)."""
        n = len(self.sd)
        return self.sd.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.full(len(self.theta),
                                                                                np.nan)

    def as_dict(self) -> dict:
        """Per parameter: the forecast, its standard error and the Cramér-Rao sd."""
        return {p: {"forecast_sd": float(self.mean[i]),
                    "standard_error": float(self.standard_error[i]),
                    "cramer_rao_sd": float(self.cramer_rao_sd[i])}
                for i, p in enumerate(self.parameters)} | {
            "datasets": len(self.sd), "cells": self.cells, "seconds": self.seconds}


def forecast_posterior_sd(operator: ForwardOperator, theta, noise: Mapping[str, float],
                          priors: Priors | Mapping, datasets: int = 50, seed: int = 0,
                          cells: int = 61, zoom: int = 12) -> PosteriorForecast:
    """The posterior sd expected at ``operator``'s points: its mean over simulated datasets.

    Parameters
    ----------
    operator : ForwardOperator
        Observing the design's points (for example ``rom.observing(displacement=chosen)``),
        with one or two free parameters (the grid's limit).
    theta : array_like, shape (k,)
        The truth, in the order of ``operator.parameters``.
    noise : mapping
        Per-entry noise variance of each modality (the design's).
    priors : Priors or mapping
    datasets : int
        Simulated datasets.
    seed : int
        Of their noise (the stream ``(seed, 1, i)``).
    cells, zoom : int
        Of each dataset's :func:`~bayesart.posterior.grid.grid_posterior`.

    Returns
    -------
    PosteriorForecast
    """
    params = tuple(operator.parameters)
    theta = np.asarray(theta, dtype=float).ravel()
    if theta.shape != (len(params),) or not np.all(np.isfinite(theta)):
        raise ValueError(f"`theta` must hold {len(params)} finite values {params}, but got "
                         f"{theta}")
    if len(params) > 2:
        raise ValueError(f"a forecast on the grid needs 1 or 2 free parameters, but the "
                         f"operator has {len(params)}: {params}")
    if not (isinstance(datasets, int | np.integer) and datasets >= 1):
        raise ValueError(f"`datasets` must be an integer >= 1, but got {datasets!r}")
    if not isinstance(priors, Priors):
        priors = Priors(priors)
    start = time.perf_counter()
    clean = operator.predict(theta)
    truth = dict(zip(params, theta.tolist(), strict=True))
    sd = []
    for i in range(int(datasets)):
        y = add_noise(clean, noise, np.random.default_rng([seed, 1, i]))
        g = grid_posterior(operator, Dataset(y, dict(noise), truth, {}, "same", i, clean),
                           priors, n=cells, zoom=zoom)
        sd.append([g.sd[p] for p in params])
    info = fisher_information(operator, theta, noise)
    crb = relative_sd(info["displacement"] + info["velocity"], theta, params)
    return PosteriorForecast(params, theta, np.array(sd) / parameter_scales(theta, params), crb, cells,
                             time.perf_counter() - start)
