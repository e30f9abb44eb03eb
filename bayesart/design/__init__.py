"""Designing the measurement: which points (and times) make the stiff spot identifiable."""

from .forecast import PosteriorForecast, forecast_posterior_sd
from .optimal import CRITERIA, Design, criterion_value, optimal_design
from .points import (
    PointDesign,
    design_points,
    point_information,
    sd_along,
    smallest_n,
    snr_needed,
)

__all__ = ["CRITERIA", "Design", "PointDesign", "PosteriorForecast", "criterion_value",
           "design_points", "forecast_posterior_sd", "optimal_design", "point_information",
           "sd_along", "smallest_n", "snr_needed"]
