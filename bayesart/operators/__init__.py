"""Forward operators: parameters theta -> predicted measurements."""

from .full import PARAMETERS, FullOrderOperator
from .measurements import Measurements

__all__ = ["PARAMETERS", "FullOrderOperator", "Measurements"]
