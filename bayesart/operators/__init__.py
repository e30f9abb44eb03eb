"""Forward operators: parameters theta -> predicted measurements."""

from ..measure.measurements import Measurements
from .full import PARAMETERS, FullOrderOperator
from .protocol import DEFAULT_PARAMETERS

__all__ = ["DEFAULT_PARAMETERS", "PARAMETERS", "FullOrderOperator", "Measurements"]
