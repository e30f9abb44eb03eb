"""Bayesian posterior: priors, emcee sampling with checkpoints, ArviZ summaries, Laplace."""

from ..likelihood.noise import NOISE_MODES
from .calibration import Calibration, simulation_based_calibration
from .checks import FitCheck, GroupFit, predictive_check
from .density import LogPosterior, SamplingCoordinates
from .grid import GridPosterior, grid_posterior
from .laplace import Laplace, laplace
from .priors import KINDS, LogNormal, LogUniform, Normal, Prior, Priors, TruncatedNormal, Uniform
from .results import Posterior
from .sampler import sample_posterior

__all__ = ["KINDS", "NOISE_MODES", "Calibration", "FitCheck", "GridPosterior", "GroupFit",
           "Laplace", "LogNormal", "LogPosterior", "LogUniform", "Normal", "Posterior", "Prior",
           "Priors", "SamplingCoordinates", "TruncatedNormal", "Uniform", "grid_posterior",
           "laplace", "predictive_check", "sample_posterior", "simulation_based_calibration"]
