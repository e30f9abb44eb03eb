"""A linear forward operator with a closed-form answer, to check the estimators and bounds."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..measure.measurements import Measurements
from ..measure.observation import Observation
from ..operators.protocol import Theta, theta_array

__all__ = ["LinearOperator", "LinearProjection"]


class LinearOperator:
    """Predictions y = offset + G theta for displacement and velocity entries.

    Parameters
    ----------
    design_displacement : ndarray, shape (n_u, 3, p, k)
    design_velocity : ndarray, shape (n_v, 3, p, k)
        d prediction / d theta.
    offset_displacement, offset_velocity : ndarray, optional
        Predictions at theta = 0 (zeros by default).
    parameters : sequence of str
    box : mapping, optional
        Bounds of each parameter, for the estimators' start-point search.
    """

    def __init__(self, design_displacement: np.ndarray, design_velocity: np.ndarray,
                 offset_displacement: np.ndarray | None = None,
                 offset_velocity: np.ndarray | None = None,
                 parameters: Sequence[str] = ("G_s", "alpha"),
                 box: Mapping[str, tuple[float, float]] | None = None):
        self.Gu = np.asarray(design_displacement, dtype=float)
        self.Gv = np.asarray(design_velocity, dtype=float)
        self.parameters = tuple(parameters)
        k = len(self.parameters)
        p = self.Gu.shape[2] if self.Gu.size else self.Gv.shape[2]
        for name, G in (("design_displacement", self.Gu), ("design_velocity", self.Gv)):
            if G.ndim != 4 or G.shape[1] != 3 or G.shape[3] != k or G.shape[2] != p:
                raise ValueError(f"`{name}` must have shape (n, 3, {p}, {k}), but got {G.shape}")
        self.times = np.arange(1, p + 1) / p
        self.bu = np.zeros(self.Gu.shape[:3]) if offset_displacement is None else \
            np.asarray(offset_displacement, dtype=float)
        self.bv = np.zeros(self.Gv.shape[:3]) if offset_velocity is None else \
            np.asarray(offset_velocity, dtype=float)
        self.box = None if box is None else dict(box)
        self.displacement_points = np.zeros((len(self.Gu), 3))
        self.velocity_points = np.zeros((len(self.Gv), 3))

    def predict(self, theta: Theta) -> Measurements:
        """Predicted entries at ``theta`` (an array, or a mapping of every free parameter)."""
        t = theta_array(theta, self.parameters)
        return Measurements(self.times, self.bu + self.Gu @ t, self.bv + self.Gv @ t,
                            self.displacement_points, self.velocity_points)

    def jacobian(self, theta: Theta) -> tuple[np.ndarray, np.ndarray]:
        """The design arrays (the Jacobian does not depend on ``theta``)."""
        return self.Gu, self.Gv

    def project(self, data: Observation | Measurements, error=None) -> LinearProjection:
        """The misfit of ``data`` (and its error rows), for many theta in one matrix product."""
        return LinearProjection(self, data, error)

    def generalized_least_squares(self, data: Measurements, weights: tuple[float, float]
                                  ) -> np.ndarray:
        """Closed-form minimizer of w_u ||y_u - a_u||^2 + w_v ||y_v - a_v||^2."""
        k = len(self.parameters)
        Gu, Gv = self.Gu.reshape(-1, k), self.Gv.reshape(-1, k)
        ru = (np.asarray(data.displacement) - self.bu).ravel()
        rv = (np.asarray(data.velocity) - self.bv).ravel()
        H = weights[0] * Gu.T @ Gu + weights[1] * Gv.T @ Gv
        return np.linalg.solve(H, weights[0] * Gu.T @ ru + weights[1] * Gv.T @ rv)


class LinearProjection:
    """The sums of squares of one dataset under a :class:`LinearOperator`, batched."""

    def __init__(self, op: LinearOperator, data: Observation | Measurements, error=None):
        data = data if isinstance(data, Observation) else Observation.entries(data)
        k = len(op.parameters)
        self.op = op
        self.parts = []
        dense = [(np.ravel(b), G.reshape(-1, k)) for G, b in ((op.Gu, op.bu), (op.Gv, op.bv))]
        for m, (b, G), rows in zip(("displacement", "velocity"), dense,
                                   (data.displacement, data.velocity), strict=True):
            S, y = rows.whitened()  # the measured rows S a = S (G theta + b)
            r0, A = y - S @ b, S @ G
            if error is not None and len(y):  # W (y - e_bar - S (b + C F b)), W S (G + C F G)
                r0 = error.whiten(m, y - error.shift(m) - error.correct(
                    m, S @ b, dense[0][0], dense[1][0]))
                A = error.whiten(m, error.correct(m, A, dense[0][1], dense[1][1]))
            self.parts.append((r0.reshape(-1, 1), A))

    def sums(self, thetas) -> np.ndarray:
        """||y_u - a_u||^2 and ||y_v - a_v||^2 for each row of ``thetas``, shape (n, 2)."""
        T = np.atleast_2d(np.asarray(thetas, dtype=float))
        out = np.zeros((len(T), 2))
        for j, (y, G) in enumerate(self.parts):
            if G.size:
                R = y - G @ T.T
                out[:, j] = np.einsum("ij,ij->j", R, R)
        return out

    def sum(self, theta: Theta) -> tuple[float, float]:
        """Both sums at one theta."""
        su, sv = self.sums(theta_array(theta, self.op.parameters)[None, :])[0]
        return float(su), float(sv)

    def weighted(self, thetas, weights: tuple[float, float]) -> np.ndarray:
        """w_u S_u + w_v S_v for each row of ``thetas``."""
        S = self.sums(thetas)
        return weights[0] * S[:, 0] + weights[1] * S[:, 1]
