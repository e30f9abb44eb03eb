"""The likelihood: one Gaussian misfit, and the noise models that turn it into a density."""

from .gaussian import MODALITIES, GaussianMisfit, check_matches

__all__ = ["MODALITIES", "GaussianMisfit", "check_matches"]
