"""The likelihood: one Gaussian misfit, and the noise models that turn it into a density."""

from .gaussian import MODALITIES, GaussianMisfit, check_matches
from .model_error import ModelError, RowError, approximation_error

__all__ = ["MODALITIES", "GaussianMisfit", "ModelError", "RowError", "approximation_error",
           "check_matches"]
