"""The measurement operator: points, their location in the mesh, observation matrices."""

from .locate import gradient_observation_matrix, locate_points, observation_matrix

__all__ = ["gradient_observation_matrix", "locate_points", "observation_matrix"]
