"""Bayesian posterior: priors, emcee sampling with checkpoints, ArviZ summaries, Laplace, evidence."""

from ..likelihood.noise import NOISE_MODES
from .calibration import Calibration, simulation_based_calibration
from .checks import FitCheck, GroupFit, predictive_check
from .density import LogPosterior, SamplingCoordinates
from .grid import GridPosterior, grid_posterior
from .laplace import Laplace, laplace
from .nested import NestedEvidence, bayes_factor, nested_evidence
from .priors import KINDS, LogNormal, LogUniform, Normal, Prior, Priors, TruncatedNormal, Uniform
from .results import Posterior
from .sampler import sample_posterior

__all__ = ["KINDS", "NOISE_MODES", "Calibration", "FitCheck", "GridPosterior", "GroupFit",
           "Laplace", "LogNormal", "LogPosterior", "LogUniform", "NestedEvidence", "Normal", "Posterior",
           "Prior", "Priors", "SamplingCoordinates", "TruncatedNormal", "Uniform", "bayes_factor",
           "grid_posterior", "laplace", "nested_evidence", "predictive_check", "sample_posterior",
           "simulation_based_calibration"]
