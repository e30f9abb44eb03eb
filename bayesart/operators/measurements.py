"""Predicted or measured data at the measurement points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Measurements"]


@dataclass(frozen=True)
class Measurements:
    """Displacement and velocity at the measurement points and times (SI).

    Attributes
    ----------
    times : ndarray, shape (p,)
        s.
    displacement : ndarray, shape (n_u, 3, p)
        m, at ``displacement_points``.
    velocity : ndarray, shape (n_v, 3, p)
        m/s, at ``velocity_points``.
    displacement_points : ndarray, shape (n_u, 3)
        m.
    velocity_points : ndarray, shape (n_v, 3)
        m.
    """

    times: np.ndarray
    displacement: np.ndarray
    velocity: np.ndarray
    displacement_points: np.ndarray
    velocity_points: np.ndarray

    def as_vector(self) -> np.ndarray:
        """All predicted values in one vector: displacements first, then velocities."""
        return np.concatenate([self.displacement.ravel(), self.velocity.ravel()])
