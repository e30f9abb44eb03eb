"""Designing the measurement: which points (and times) make the stiff spot identifiable."""

from .optimal import CRITERIA, Design, criterion_value, optimal_design
from .points import (
    PointDesign,
    design_points,
    point_information,
    sd_along,
    smallest_n,
    snr_needed,
)

__all__ = ["CRITERIA", "Design", "PointDesign", "criterion_value", "design_points",
           "optimal_design", "point_information", "sd_along", "smallest_n", "snr_needed"]
