"""Classical estimation: synthetic data, least squares, maximum likelihood, Cramér-Rao bounds."""

from ..measure.dataset import Dataset, add_noise, noise_variances
from .crlb import CramerRao, cramer_rao, fisher_information, van_trees
from .data import noise_free, simulate
from .estimators import METHODS, Estimate, estimate, grid_start
from .metrics import ModelMisfitWarning, Performance, goodness_of_fit, misfit_ratio, performance

__all__ = ["METHODS", "CramerRao", "Dataset", "Estimate", "ModelMisfitWarning", "Performance",
           "add_noise", "cramer_rao", "estimate", "fisher_information", "goodness_of_fit",
           "grid_start", "misfit_ratio", "noise_free", "noise_variances", "performance",
           "simulate", "van_trees"]
