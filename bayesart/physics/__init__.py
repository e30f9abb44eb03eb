"""Physics blocks: the solid (wall + muscle)."""

from .solid import SolidModel, SolidResult, solve_solid
from .spaces import SolidSpaces

__all__ = ["SolidModel", "SolidResult", "SolidSpaces", "solve_solid"]
