"""A study's trials: the swept point, what every trial shares, and one trial.

A trial is a pure function of the study seed, the sweep index and the trial number, so
trials can run anywhere (a dask worker, this process), in any order.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .estimation import estimate, goodness_of_fit
from .measure.dataset import Dataset, add_noise
from .posterior import sample_posterior

if TYPE_CHECKING:
    from .reduced import ReducedOperator

__all__ = ["POSTERIOR_MEAN", "StudyPoint", "TrialSpec", "finite_or_none", "run_trial"]

POSTERIOR_MEAN = "posterior-mean"


@dataclass(frozen=True)
class StudyPoint:
    """One swept value: what its trials need.

    Attributes
    ----------
    index : int
        Position in the sweep.
    value : float
        The swept value (dB, or a number of points).
    clean : Measurements
        Noise-free data at the observed points.
    noise : dict
        Per-entry noise variance of each modality.
    snr_db : dict
        SNR of each modality.
    displacement, velocity : ndarray or None
        Indices of the observed points among the reduced operator's (None: all).
    basis_size : int or None
        The reduced operator truncated to this many basis vectors (None: all).
    """

    index: int
    value: float
    clean: Any
    noise: dict[str, float]
    snr_db: dict[str, float]
    displacement: np.ndarray | None = None
    velocity: np.ndarray | None = None
    basis_size: int | None = None
    noise_stream: int | None = None  # trials of points with the same stream share their noise

    def model_error(self, rom: ReducedOperator, error):
        """``error`` (a ModelError at the operator's points) at this point's, or None."""
        if error is None:
            return None
        return error.observing({"displacement": (rom.n_displacement, self.displacement),
                                "velocity": (rom.n_velocity, self.velocity)})

    def operator(self, rom: ReducedOperator) -> ReducedOperator:
        """The reduced operator this point's trials use."""
        if self.basis_size is not None and self.basis_size < rom.size:
            rom = rom.truncated(self.basis_size)
        if self.displacement is None and self.velocity is None:
            return rom
        return rom.observing(self.displacement, self.velocity)


@dataclass(frozen=True)
class TrialSpec:
    """What every trial of a study shares (a trial is a pure function of it and its seed).

    Attributes
    ----------
    seed : int
        The study seed.
    methods : tuple of str
        The classical estimators run on each dataset.
    box : dict
        Bounds of each free parameter (the estimators' start-point grid).
    grid : int
        Start-point grid points per parameter.
    truth : dict
        The free parameters' true values.
    priors : Priors
    parameters : tuple of str
    noise_treatment : {"known", "marginal", "sample"}
    posterior_mean : bool
        Whether the posterior mean is estimated too (emcee), and then
        ``posterior_steps``, ``posterior_walkers``, ``tau_multiple`` and ``likelihood``.
    model_error : ModelError or None
        The approximation-error model every trial's likelihood adds (at the operator's
        points; each point of the sweep observes its own).
    """

    seed: int
    methods: tuple[str, ...]
    box: dict[str, tuple[float, float]]
    grid: int
    truth: dict[str, float]
    priors: Any
    parameters: tuple[str, ...]
    noise_treatment: str = "known"
    posterior_mean: bool = False
    posterior_steps: int = 2000
    posterior_walkers: int = 16
    tau_multiple: float = 50.0
    likelihood: str = "exact"
    model_error: Any = None  # a ModelError of the full operator's points, or None


def _trial_seed(seed: int, index: int, trial: int) -> list[int]:
    return [int(seed), int(index), int(trial)]


def run_trial(rom: ReducedOperator, point: StudyPoint, trial: int, spec: TrialSpec
              ) -> list[dict]:
    """One trial of a study: draw the noise, run each estimator; one table row per estimator.

    Parameters
    ----------
    rom : ReducedOperator
        The study's operator (all points); the trial observes ``point``'s.
    point : StudyPoint
    trial : int
        Trial number (with the study seed and the sweep index, it seeds everything).
    spec : TrialSpec
    """
    op = point.operator(rom)
    stream = point.index if point.noise_stream is None else point.noise_stream
    rng = np.random.default_rng(_trial_seed(spec.seed, stream, trial))
    noisy = add_noise(point.clean, point.noise, rng)
    data = Dataset(noisy, dict(point.noise), dict(spec.truth), dict(point.snr_db), "study",
                   None, point.clean, model_error=point.model_error(rom, spec.model_error))
    base = {"index": point.index, "value": point.value, "trial": trial}
    rows, mle = [], None
    for method in spec.methods:
        est = estimate(op, data, method=method, box=spec.box, grid=spec.grid)
        if method == "mle":
            mle = est.x
        rows.append({**base, "method": method, **est.theta, "success": bool(est.success),
                     "evaluations": int(est.n_evaluations), "wall_time_s": est.wall_time_s,
                     "fit": goodness_of_fit(op.predict(est.x), noisy),
                     "noise_displacement": finite_or_none(est.noise.get("displacement")),
                     "noise_velocity": finite_or_none(est.noise.get("velocity"))})
    if spec.posterior_mean:
        start = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            post = sample_posterior(
                op, data, spec.priors, noise=spec.noise_treatment,
                n_walkers=spec.posterior_walkers, max_steps=spec.posterior_steps,
                check_every=spec.posterior_steps, tau_multiple=spec.tau_multiple,
                seed=int(rng.integers(2**31)), start=mle,
                likelihood=spec.likelihood)
        diag = post.diagnostics(warn=False)
        x = [post.mean[p] for p in spec.parameters]
        rhat = max(diag["r_hat"].values())
        ess = min(diag["ess_bulk"].values())
        rows.append({**base, "method": POSTERIOR_MEAN, **dict(zip(spec.parameters, x,
                                                                   strict=True)),
                     "success": bool(rhat <= 1.05 and ess >= 100),
                     "evaluations": int(post.run.get("steps", 0)) * spec.posterior_walkers,
                     "wall_time_s": time.perf_counter() - start,
                     "fit": goodness_of_fit(op.predict(x), noisy),
                     "noise_displacement": None, "noise_velocity": None,
                     "r_hat": rhat, "ess_bulk": ess, "warnings": len(caught)})
    return rows


def finite_or_none(x) -> float | None:
    """A finite float, or None (for JSON and CSV cells)."""
    return None if x is None or not math.isfinite(x) else float(x)


# --- the study -----------------------------------------------------------------------------
