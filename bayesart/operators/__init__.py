"""Forward operators: parameters theta -> predicted measurements."""

from ..measure.measurements import Measurements
from .full import PARAMETERS, FullOrderOperator

__all__ = ["PARAMETERS", "FullOrderOperator", "Measurements"]
