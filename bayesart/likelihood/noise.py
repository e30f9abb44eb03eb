r"""Noise models: what turns the two sums of squares into a log-likelihood.

Each model takes the sums of squares S = (S_u, S_v) of rows of theta (from a
:class:`~bayesart.likelihood.GaussianMisfit`, or its interpolant) and, for the
sampled variances, the extra coordinates of each row:

- :class:`KnownNoise`: the dataset's per-entry variances,
  -1/2 (S / sigma^2 + n log(2 pi sigma^2) - sum_k log w_k) per modality;
- :class:`MarginalNoise`: each variance integrated out under the Jeffreys prior
  p(sigma^2) ~ 1/sigma^2, which leaves -1/2 (n log S - sum_k log w_k) per modality;
- :class:`SampledNoise`: log sigma_u^2, log sigma_v^2 sampled with the parameters
  (flat in the log, the same Jeffreys prior), named ``log_var_displacement`` and
  ``log_var_velocity``.

sum_k log w_k are the dataset's ``log_weights`` (the misfit's: the per-entry weights' log
sum, less the log det an approximation-error model adds), so that with known noise
the log-likelihood is the normalized density of the data and evidences compare across
weightings and error models; a model without them takes every weight as 1.

``error_weights`` converts an error of S to an error of the log-likelihood (nats per
unit of S), for the check of the misfit's interpolant.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from .gaussian import MODALITIES

__all__ = ["LOG_VAR_NAMES", "NOISE_MODES", "KnownNoise", "MarginalNoise", "NoiseModel",
           "SampledNoise", "known_variances", "noise_model"]

NOISE_MODES = ("known", "marginal", "sample")
LOG_VAR_NAMES = ("log_var_displacement", "log_var_velocity")


@runtime_checkable
class NoiseModel(Protocol):
    """A treatment of the noise variances.

    Attributes
    ----------
    name : str
        One of :data:`NOISE_MODES`.
    names : tuple of str
        The extra sampled coordinates (log-variances), empty when none.
    """

    name: str
    names: tuple[str, ...]

    def log_likelihood(self, S: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """Log-likelihood of rows with sums of squares ``S`` (n, 2) and coordinates ``extra``."""

    def error_weights(self, minimum: np.ndarray) -> np.ndarray:
        """|d log L / d S| bound per modality, given the smallest S over the region (2,)."""


class _Noise:
    name = ""
    names: tuple[str, ...] = ()

    def __init__(self, n: Mapping[str, int], log_weights: Mapping[str, float] | None = None):
        self.n = {m: int(n[m]) for m in MODALITIES}
        self.active = [m for m in MODALITIES if self.n[m] > 0]
        lw = log_weights or {}
        # +1/2 sum_k log w_k of the active modalities: the density's normalization
        self.constant = 0.5 * sum(float(lw.get(m, 0.0)) for m in self.active)

    def error_weights(self, minimum: np.ndarray) -> np.ndarray:
        """The bound n / (2 S_min) per modality.

        The derivative of n/2 log S, and of S / (2 sigma^2) where the sampled sigma^2
        is near S / n; both are largest at the smallest S.
        """
        return np.array([0.5 * self.n[m] / max(float(minimum[j]), np.finfo(float).tiny)
                         if self.n[m] else 0.0 for j, m in enumerate(MODALITIES)])


class KnownNoise(_Noise):
    """Per-entry variances known: ``{"displacement": m^2, "velocity": m^2/s^2}``."""

    name = "known"

    def __init__(self, n: Mapping[str, int], variances: Mapping[str, float],
                 log_weights: Mapping[str, float] | None = None):
        super().__init__(n, log_weights)
        bad = [m for m in self.active if not (variances.get(m, math.nan) > 0)]
        if bad:
            raise ValueError(f"`noise` = 'known' needs a positive variance of {bad[0]} in "
                             f"the dataset, but it has {variances.get(bad[0])}; use "
                             "'marginal' or 'sample' for unknown noise")
        self.variances = {m: float(variances[m]) for m in self.active}

    def log_likelihood(self, S: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """-1/2 (S / sigma^2 + n log(2 pi sigma^2) - sum log w), summed over the modalities."""
        ll = np.full(len(S), self.constant)
        for j, m in enumerate(MODALITIES):
            if self.n[m]:
                s2 = self.variances[m]
                ll -= 0.5 * (S[:, j] / s2 + self.n[m] * math.log(2 * math.pi * s2))
        return ll

    def error_weights(self, minimum: np.ndarray) -> np.ndarray:
        """1 / (2 sigma^2) per modality."""
        return np.array([0.5 / self.variances[m] if self.n[m] else 0.0 for m in MODALITIES])


class MarginalNoise(_Noise):
    """Each variance integrated out under the Jeffreys prior: -n/2 log S per modality."""

    name = "marginal"

    def log_likelihood(self, S: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """-1/2 (n log S - sum log w), summed over the modalities."""
        ll = np.full(len(S), self.constant)
        for j, m in enumerate(MODALITIES):
            if self.n[m]:
                ll -= 0.5 * self.n[m] * np.log(np.maximum(S[:, j], np.finfo(float).tiny))
        return ll


class SampledNoise(_Noise):
    """Log-variances sampled with the parameters, flat in the log."""

    name = "sample"

    def __init__(self, n: Mapping[str, int], log_weights: Mapping[str, float] | None = None):
        super().__init__(n, log_weights)
        self.names = tuple(LOG_VAR_NAMES[MODALITIES.index(m)] for m in self.active)

    def log_likelihood(self, S: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """-1/2 (S e^-v + n (v + log 2 pi) - sum log w), v each modality's sampled log-variance."""
        ll = np.full(len(S), self.constant)
        for j, m in enumerate(MODALITIES):
            if self.n[m]:
                lv = extra[:, self.active.index(m)]
                ll -= 0.5 * (S[:, j] * np.exp(-lv) + self.n[m] * (lv + math.log(2 * math.pi)))
        return ll


def noise_model(name: str, n: Mapping[str, int], variances: Mapping[str, float],
                log_weights: Mapping[str, float] | None = None) -> NoiseModel:
    """The noise model called ``name`` for a dataset with ``n`` entries and ``variances``.

    ``log_weights`` (the misfit's, :attr:`GaussianMisfit.log_weights`) normalize it.
    """
    if name not in NOISE_MODES:
        raise ValueError(f"`noise` must be one of {NOISE_MODES}, but got {name!r}")
    if name == "known":
        return KnownNoise(n, variances, log_weights)
    cls = MarginalNoise if name == "marginal" else SampledNoise
    return cls(n, log_weights)


def known_variances(noise: Mapping[str, float]) -> dict[str, float | None]:
    """Noise variances per modality with None for one not known (nan: no data), for JSON."""
    return {m: (float(v) if math.isfinite(v) else None) for m, v in noise.items()}
