"""Predicted or measured data at the measurement points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Measurements", "point_indices", "time_indices"]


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

    def subset(self, displacement=None, velocity=None, times=None) -> Measurements:
        """The values at some of the points (and times) only.

        Parameters
        ----------
        displacement, velocity : array_like of int, optional
            Indices of the points kept (all when None).
        times : array_like of int, optional
            Indices of the time instants kept (all when None; at least one).
        """
        du = point_indices(displacement, len(self.displacement_points), "displacement")
        dv = point_indices(velocity, len(self.velocity_points), "velocity")
        dt = time_indices(times, len(self.times))
        return Measurements(self.times[dt], self.displacement[du][..., dt],
                            self.velocity[dv][..., dt], self.displacement_points[du],
                            self.velocity_points[dv])


def point_indices(idx, n: int, what: str) -> np.ndarray:
    """Checked point indices (all n when ``idx`` is None)."""
    if idx is None:
        return np.arange(n)
    out = np.asarray(idx)
    if out.ndim != 1 or (out.size and not np.issubdtype(out.dtype, np.integer)):
        raise ValueError(f"`{what}` must be a 1-D array of point indices, but got {idx!r}")
    if out.size and (out.min() < 0 or out.max() >= n):
        raise ValueError(f"`{what}` indices must lie in [0, {n - 1}], but got "
                         f"{int(out.min())}..{int(out.max())}")
    return out.astype(np.int64)


def time_indices(idx, n: int) -> np.ndarray:
    """Checked time indices: all n when ``idx`` is None, never none."""
    out = point_indices(idx, n, "times")
    if out.size == 0:
        raise ValueError("`times` must keep at least one time instant, but got none")
    return out
