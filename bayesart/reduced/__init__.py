"""Reduced-order pieces: empirical interpolation, the affine solid, the reduced operator."""

from .affine import AffineSolid, spot_eim
from .bound import ErrorBound
from .eim import EmpiricalInterpolation, empirical_interpolation
from .operator import ReducedOperator
from .tiles import TiledOperator, describe, reduced_operator, tile_boxes

__all__ = ["AffineSolid", "EmpiricalInterpolation", "ErrorBound", "ReducedOperator",
           "TiledOperator", "describe", "empirical_interpolation", "reduced_operator",
           "spot_eim", "tile_boxes"]
