"""Simulation-based calibration: truths drawn from the prior, ranks of the truth, coverage.

:func:`simulation_based_calibration` samples each posterior with emcee (it checks the
sampler too); :func:`grid_calibration` computes each on the zoomed grid of
:func:`~bayesart.posterior.grid.grid_posterior` (one or two free parameters), where the
truth's rank is its posterior distribution function, so that hundreds of datasets per
setting are cheap: the calibration of the model, for data from another one.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..operators.protocol import ForwardOperator
from .grid import GridPosterior, grid_posterior
from .priors import Priors
from .sampler import sample_posterior

__all__ = ["Calibration", "grid_calibration", "rank_pvalue", "sampled_rank",
           "simulation_based_calibration", "truth_rank"]


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`simulation_based_calibration`.

    Attributes
    ----------
    parameters : tuple of str
    truths : ndarray, shape (n, k)
    rank_deciles : ndarray, shape (n, k)
        Decile (0-9) of the truth's rank among the posterior draws of each dataset;
        uniform for a calibrated posterior.
    rank_pvalue : ndarray, shape (k,)
        Chi-square test of uniform deciles per parameter.
    coverage : ndarray, shape (k,)
        Share of datasets whose equal-tailed interval of probability ``prob`` holds the truth.
    prob : float
    """

    parameters: tuple[str, ...]
    truths: np.ndarray
    rank_deciles: np.ndarray
    rank_pvalue: np.ndarray
    coverage: np.ndarray
    prob: float

    def counts(self) -> np.ndarray:
        """Datasets per rank decile, shape (10, k)."""
        return np.stack([np.bincount(self.rank_deciles[:, i], minlength=10)
                         for i in range(self.rank_deciles.shape[1])], axis=1)


def simulation_based_calibration(operator: ForwardOperator, priors: Priors, simulate: Callable,
                                 n_datasets: int = 200, n_draws: int = 99, prob: float = 0.9,
                                 seed: int = 7,
                                 **sampler) -> Calibration:
    """Draw truths from the prior, data from ``simulate(truth, seed)``, and rank each truth.

    Parameters
    ----------
    operator : ForwardOperator
    priors : Priors
    simulate : callable
        ``simulate(theta, seed) -> Dataset`` for free values ``theta``.
    n_datasets, n_draws : int
        Datasets, and near-independent draws per posterior (taken 2 tau apart). A rank
        takes the n_draws + 1 values 0..n_draws, so its deciles are uniform only when
        n_draws + 1 is a multiple of 10 (9, 19, ..., 99, ...): other values are refused.
        A chain with fewer spaced draws gives the largest such number it has.
    prob : float
        Probability of the equal-tailed intervals whose coverage is counted.
    seed : int
    **sampler
        Passed to :func:`~bayesart.posterior.sample_posterior` (``n_walkers``,
        ``max_steps``, ...).
    """
    from scipy import stats

    if not (isinstance(n_draws, int) and n_draws >= 9 and (n_draws + 1) % 10 == 0):
        raise ValueError(f"`n_draws` must be 9, 19, 29, ... (n_draws + 1 a multiple of 10, "
                         f"so that the rank deciles are uniform), but got {n_draws!r}")
    priors = priors.ordered(operator.parameters)
    rng = np.random.default_rng(seed)
    k = len(operator.parameters)
    truths, deciles, covered = [], [], []
    for i in range(n_datasets):
        truth = priors.sample(rng, 1)[0]
        data = simulate(truth, i)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="the chain did not converge")
            post = sample_posterior(operator, data, priors, seed=i, **sampler)
        tau = int(np.ceil(np.nanmax(post.run["tau"])))
        spaced = post.chain[::max(1, 2 * tau), :, :k].reshape(-1, k)
        n = min(n_draws, 10 * ((len(spaced) + 1) // 10) - 1)  # n + 1 a multiple of 10
        if n < 9:
            raise ValueError(f"dataset {i}: the chain has {len(spaced)} draws 2 tau apart, "
                             "fewer than the 9 a rank decile needs: sample longer "
                             "(`max_steps`)")
        draws = spaced[rng.choice(len(spaced), n, replace=False)]
        deciles.append(np.sum(draws < truth, axis=0) * 10 // (n + 1))
        # equal-tailed interval: the quantiles of all draws after burn-in
        covered.append(sampled_rank(post.chain[:, :, :k].reshape(-1, k), truth, (prob,))[1][0])
        truths.append(truth)
    deciles = np.array(deciles)
    pvalues = np.array([stats.chisquare(np.bincount(deciles[:, j], minlength=10)).pvalue
                        for j in range(k)])
    return Calibration(parameters=tuple(operator.parameters), truths=np.array(truths),
                       rank_deciles=deciles, rank_pvalue=pvalues,
                       coverage=np.array(covered).mean(axis=0), prob=prob)


def grid_calibration(operator: ForwardOperator, priors: Priors, simulate: Callable,
                     n_datasets: int = 200, prob: float = 0.9, seed: int = 7, cells: int = 61
                     ) -> Calibration:
    """Truths from the prior, data from ``simulate(truth, i)``, posteriors on the grid.

    The rank decile of the truth is floor(10 F(truth)) with F its marginal posterior
    distribution function (uniform for a calibrated posterior); the coverage counts the
    equal-tailed intervals of probability ``prob`` that hold it. ``simulate`` may draw
    the data from another model than ``operator`` (and give the dataset a
    ``model_error``): the calibration under misspecification.
    """
    if not (isinstance(n_datasets, int) and n_datasets >= 1):
        raise ValueError(f"`n_datasets` must be an integer >= 1, but got {n_datasets!r}")
    if not 0 < prob < 1:
        raise ValueError(f"`prob` must be in (0, 1), but got {prob}")
    names = tuple(operator.parameters)
    priors = priors.ordered(names)
    rng = np.random.default_rng(seed)
    truths, ranks, covered = [], [], []
    for i in range(n_datasets):
        truth = priors.sample(rng, 1)[0]
        g = grid_posterior(operator, simulate(truth, i), priors, n=cells)
        F, hit = truth_rank(g, truth, (prob,))
        ranks.append(F)
        covered.append(hit[0])
        truths.append(truth)
    ranks = np.array(ranks)
    return Calibration(parameters=names, truths=np.array(truths),
                       rank_deciles=np.minimum((10 * ranks).astype(int), 9),
                       rank_pvalue=rank_pvalue(ranks), coverage=np.array(covered).mean(axis=0),
                       prob=prob)


def truth_rank(grid: GridPosterior, truth: np.ndarray, probs) -> tuple[np.ndarray, np.ndarray]:
    """The truth's posterior distribution function F per parameter, and its coverage.

    Returns
    -------
    F : ndarray, shape (k,)
        Uniform over datasets for a calibrated posterior.
    covered : ndarray of bool, shape (len(probs), k)
        Whether each equal-tailed interval of probability ``probs[i]`` holds the truth.
    """
    F = np.array([grid.cdf(p, truth[j]) for j, p in enumerate(grid.parameters)])
    covered = np.array([[(1 - q) / 2 <= f <= (1 + q) / 2 for f in F] for q in probs])
    return F, covered


def sampled_rank(draws: np.ndarray, truth: np.ndarray, probs) -> tuple[np.ndarray, np.ndarray]:
    """:func:`truth_rank` for a sampled posterior: F is the share of ``draws`` below the truth.

    Parameters
    ----------
    draws : ndarray, shape (n, k)
        Posterior draws after burn-in (correlated draws estimate F without bias).
    truth : ndarray, shape (k,)
    probs : sequence of float

    Returns
    -------
    F : ndarray, shape (k,)
    covered : ndarray of bool, shape (len(probs), k)
        Whether each equal-tailed interval (the draws' quantiles) holds the truth.
    """
    draws = np.asarray(draws, dtype=float)
    truth = np.asarray(truth, dtype=float)
    F = np.mean(draws < truth, axis=0)
    covered = np.array([(np.quantile(draws, (1 - q) / 2, axis=0) <= truth)
                        & (truth <= np.quantile(draws, (1 + q) / 2, axis=0)) for q in probs])
    return F, covered


def rank_pvalue(ranks: np.ndarray, bins: int = 10) -> np.ndarray:
    """Chi-square p-value of uniform ranks per column (``ranks`` in [0, 1], shape (n, k))."""
    from scipy import stats

    R = np.atleast_2d(np.asarray(ranks, dtype=float))
    return np.array([stats.chisquare(np.bincount(np.minimum((bins * r).astype(int), bins - 1),
                                                 minlength=bins)).pvalue for r in R.T])
