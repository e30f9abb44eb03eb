"""Reduced-order pieces: empirical interpolation and the affine solid."""

from .affine import AffineSolid, stiffening_eim
from .eim import EmpiricalInterpolation, empirical_interpolation

__all__ = ["AffineSolid", "EmpiricalInterpolation", "empirical_interpolation", "stiffening_eim"]
