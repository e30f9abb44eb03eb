"""The measurement operator: points, their location in the mesh, observation matrices."""

from .locate import locate_points, observation_matrix

__all__ = ["locate_points", "observation_matrix"]
