"""Reduced-order pieces: empirical interpolation, the affine solid, the reduced operator."""

from .affine import AffineSolid, spot_eim
from .bound import ErrorBound
from .eim import EmpiricalInterpolation, empirical_interpolation
from .operator import ReducedOperator

__all__ = ["AffineSolid", "EmpiricalInterpolation", "ErrorBound", "ReducedOperator",
           "empirical_interpolation", "spot_eim"]
