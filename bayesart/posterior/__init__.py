"""Bayesian posterior: priors, emcee sampling with checkpoints, ArviZ summaries, Laplace."""

from .calibration import Calibration, simulation_based_calibration
from .grid import GridPosterior, grid_posterior
from .priors import KINDS, LogNormal, LogUniform, Normal, Prior, Priors, TruncatedNormal, Uniform
from .results import Laplace, Posterior, laplace
from .sampler import NOISE_MODES, LogPosterior, sample_posterior

__all__ = ["KINDS", "NOISE_MODES", "Calibration", "GridPosterior", "Laplace", "LogNormal",
           "LogPosterior", "LogUniform", "Normal", "Posterior", "Prior", "Priors",
           "TruncatedNormal", "Uniform", "grid_posterior", "laplace", "sample_posterior",
           "simulation_based_calibration"]
