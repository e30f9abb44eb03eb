"""Checking a design by Monte Carlo: data at the chosen points, and what they give.

Datasets are drawn from the reduced operator at a design's points (and at one
random placement of as many points), at the truth the design was made for, with
the noise the design assumed; each gets the maximum-likelihood estimate (the
weighted least squares of known noise) and the posterior (emcee). What the design
predicted is set beside the posterior sd (its mean over the datasets) and the
MLE's root mean squared error: the Cramér-Rao sd at the truth, and the forecast of
:mod:`bayesart.design.forecast` (grid posteriors of as many datasets of their own
noise).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..estimation.crlb import parameter_scales
from ..estimation.estimators import estimate
from ..measure.dataset import Dataset, add_noise
from ..posterior.priors import Priors
from ..posterior.sampler import sample_posterior
from ..reduced import ReducedOperator
from ..scene import Scene
from .forecast import forecast_posterior_sd
from .points import PointDesign

__all__ = ["DesignCheck", "check_design"]


@dataclass(frozen=True)
class DesignCheck:
    """Result of :func:`check_design`: one row per placement (``design``, ``random``).

    Attributes
    ----------
    predicted_sd : dict
        Placement -> relative Cramér-Rao sd at the truth, per parameter.
    forecast : dict
        Placement -> its :class:`~bayesart.design.forecast.PosteriorForecast`.
    posterior_sd : dict
        Placement -> (datasets, k) relative posterior sd of each dataset.
    mle : dict
        Placement -> (datasets, k) MLEs.
    truth : ndarray, shape (k,)
    parameters : tuple of str
    seconds : float
    """

    predicted_sd: dict
    forecast: dict
    posterior_sd: dict
    mle: dict
    truth: np.ndarray
    parameters: tuple[str, ...]
    seconds: float

    def summary(self) -> dict:
        """Per placement: the predictions, the mean posterior sd, their ratios, the MLE's RMSE.

        ``ratio`` is the mean posterior sd over the Cramér-Rao sd at the truth,
        ``forecast_ratio`` over the forecast; ``posterior_sd_se`` is the Monte-Carlo
        standard error of the mean posterior sd.
        """
        out = {}
        for k, pred in self.predicted_sd.items():
            sd = self.posterior_sd[k]
            post = sd.mean(axis=0)
            se = sd.std(axis=0, ddof=1) / np.sqrt(len(sd)) if len(sd) > 1 else np.full_like(
                post, np.nan)
            fc = self.forecast[k]
            rmse = (np.sqrt(np.mean((self.mle[k] - self.truth) ** 2, axis=0))
                    / parameter_scales(self.truth, self.parameters))
            out[k] = {p: {"predicted_sd": float(pred[i]), "forecast_sd": float(fc.mean[i]),
                          "forecast_se": float(fc.standard_error[i]),
                          "posterior_sd_mean": float(post[i]), "posterior_sd_se": float(se[i]),
                          "posterior_sd_median": float(np.median(sd[:, i])),
                          "ratio": float(post[i] / pred[i]),
                          "forecast_ratio": float(post[i] / fc.mean[i]),
                          "mle_rmse": float(rmse[i])}
                      for i, p in enumerate(self.parameters)}
        return out


def _operator_at(scene: Scene, d: PointDesign, points: np.ndarray, folder: Path, name: str,
                 rom: ReducedOperator, tol: float) -> ReducedOperator:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}_points.csv"
    np.savetxt(path, points / scene.unit, delimiter=",", header="x,y,z", comments="")
    key = f"measurements.{d.modality}_points_file"
    return ReducedOperator.build(scene.with_values({key: str(path)}), parameters=d.parameters,
                                 box=rom.box, tol=tol)


def check_design(scene: Scene, d: PointDesign, rom: ReducedOperator, priors: Priors,
                 datasets: int, folder: str | Path, seed: int = 0, tol: float = 1e-6,
                 sampler: dict | None = None, say: Callable[[str], None] | None = None,
                 forecasts: dict | None = None) -> DesignCheck:
    """Draw ``datasets`` datasets at the design's points and at random ones; estimate each.

    Parameters
    ----------
    scene : Scene
        The scene the design was made on (its other modality's points stay).
    d : PointDesign
        A design of points (not of (point, time) pairs).
    rom : ReducedOperator
        The candidates' operator (its box and tolerance are reused).
    priors : Priors
    datasets : int
    folder : path
        Where the placements' point files go.
    seed : int
        Of the noise, the random placement and the samplers.
    tol : float
        The reduced operator's tolerance (the candidates' basis is read at new points).
    sampler : dict, optional
        Keyword arguments of :func:`~bayesart.posterior.sampler.sample_posterior`.
    forecasts : dict, optional
        Placement -> a :class:`~bayesart.design.forecast.PosteriorForecast` already made
        with ``seed`` at those points (used when it has ``datasets`` datasets).
    """
    if np.any(np.isfinite(d.times)):
        raise ValueError("a Monte-Carlo check needs a design of points measured at every "
                         "time (`per_time` = false)")
    if not (isinstance(datasets, int) and datasets >= 1):
        raise ValueError(f"`datasets` must be an integer >= 1, but got {datasets!r}")
    say = say or (lambda s: None)
    start = time.perf_counter()
    folder = Path(folder)
    theta = d.theta[0]
    truth = dict(zip(d.parameters, theta.tolist(), strict=True))
    cand = rom.displacement_points if d.modality == "displacement" else rom.velocity_points
    rng = np.random.default_rng(seed)
    placements = {"design": d.points,
                  "random": cand[np.sort(rng.choice(len(cand), len(d.points), replace=False))]}
    pred, fcast, post_sd, mles = {}, {}, {}, {}
    for name, pts in placements.items():
        op = _operator_at(scene, d, pts, folder, name, rom, tol)
        clean = op.predict(theta)
        given = (forecasts or {}).get(name)
        fcast[name] = (given if given is not None and len(given.sd) == datasets else
                       forecast_posterior_sd(op, theta, d.noise, priors, datasets, seed=seed))
        pred[name] = fcast[name].cramer_rao_sd
        sds, est = [], []
        for i in range(datasets):
            y = add_noise(clean, d.noise, np.random.default_rng([seed, i]))
            ds = Dataset(y, d.noise, truth, {}, "same", i, clean)
            est.append(estimate(op, ds, method="ls-trust-region").x)
            post = sample_posterior(op, ds, priors, seed=seed + i, **(sampler or {}))
            sds.append([post.sd[p] for p in d.parameters])
        post_sd[name] = np.array(sds) / parameter_scales(theta, d.parameters)
        mles[name] = np.array(est)
        say(f"  {name} placement: " + ", ".join(
            f"{p} sd: Cramér-Rao {pred[name][j]:.3g}, forecast {fcast[name].mean[j]:.3g}, "
            f"posterior {post_sd[name][:, j].mean():.3g}"
            for j, p in enumerate(d.parameters)) + f" ({datasets} datasets)")
    return DesignCheck(pred, fcast, post_sd, mles, theta, d.parameters,
                       time.perf_counter() - start)
