r"""The Gaussian misfit of one dataset under one forward operator.

Every estimator, the sampler, the misfit's interpolant, the Cramér-Rao code and
``misfit_ratio`` compute the data's fit through this one class: the residuals
y - S a(theta) per modality (S the data's :class:`~bayesart.measure.Observation`: one
row per measured scalar), their weighted sums of squares S_u, S_v (weights
sigma_ref^2 / sigma_k^2 for known per-entry sds, else 1), weighted combinations
w_u S_u + w_v S_v, and the Gaussian log-likelihood with the reference variances

    log L = -1/2 sum_m (S_m / sigma_m^2 + n_m log(2 pi sigma_m^2) - sum_k log w_k).

An operator that projects the misfit into its own coordinates (the reduced
operator, :class:`~bayesart.operators.protocol.Projecting`) supplies the sums in
O(r^2) each; any other operator is evaluated entry by entry.

With an approximation-error model (:mod:`bayesart.likelihood.model_error`, a
dataset's ``model_error``) every residual is y - e_bar - S a whitened by its low-rank
W, and W's log determinant joins the weights': the sums and the log-likelihood
above are then those of the error-inclusive covariance. A conditional error model
adds its mean's part linear in the prediction, S C phi(a), to each prediction.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike

from ..measure.dataset import MODALITIES, Dataset
from ..measure.measurements import Measurements
from ..measure.observation import Observation
from ..operators.protocol import ForwardOperator, HasJacobian, Projecting, Projection, Theta, theta_array
from .model_error import RowError

__all__ = ["MODALITIES", "GaussianMisfit", "check_matches"]


def check_matches(operator: ForwardOperator, data: Measurements | Observation) -> None:
    """Refuse data whose points or times are not the operator's (before any numerics).

    Raises
    ------
    ValueError
        Naming the array that differs, with both shapes (or the largest gap).
    """
    for name in ("times", "displacement_points", "velocity_points"):
        mine = np.asarray(getattr(operator, name), dtype=float)
        theirs = np.asarray(getattr(data, name), dtype=float)
        if name != "times":  # points are rows (n, 3) on both sides
            mine, theirs = mine.reshape(-1, 3), theirs.reshape(-1, 3)
        if mine.shape != theirs.shape:
            raise ValueError(f"the data's `{name}` have shape {theirs.shape}, the operator's "
                             f"{mine.shape}: build the operator for the data's points and times "
                             "(`measurements.*_points_file`), or subset it (`observing`)")
        scale = max(float(np.max(np.abs(mine))) if mine.size else 0.0, 1e-300)
        gap = float(np.max(np.abs(mine - theirs))) if mine.size else 0.0
        if not gap <= 1e-9 * scale:
            raise ValueError(f"the data's `{name}` differ from the operator's (largest gap "
                             f"{gap:.3g}, {gap / scale:.2g} of their size): build the operator "
                             "for the data's points and times, or subset it (`observing`)")


class GaussianMisfit:
    """Residuals, sums of squares and the Gaussian log-likelihood of ``data`` under ``operator``.

    Parameters
    ----------
    operator : ForwardOperator
        Checked against the data's points and times.
    data : Observation or Measurements
        What was measured (dense measurements: every finite entry).

    Attributes
    ----------
    observation : Observation
    n : dict
        Number of measured scalars per modality.
    log_weights : dict
        sum_k log w_k of each modality (0 without per-entry sds).
    projection : Projection or None
        The operator's projected misfit, when it has one.
    evaluations : int
        Sums of squares (or predictions) computed so far, one per theta.
    """

    def __init__(self, operator: ForwardOperator, data: Observation | Measurements,
                 error: RowError | None = None):
        obs = data if isinstance(data, Observation) else Observation.entries(data)
        check_matches(operator, obs)
        self.operator, self.observation, self.error = operator, obs, error
        (self.Su, self.yu), (self.Sv, self.yv) = (obs.rows(m).whitened() for m in MODALITIES)
        self.n = obs.n_entries
        self.log_weights = {m: float(np.sum(np.log(obs.rows(m).weights))) for m in MODALITIES}
        if error is not None:  # y - e_bar, whitened by W; W's log det joins the weights'
            self.yu = error.whiten("displacement", self.yu - error.shift("displacement"))
            self.yv = error.whiten("velocity", self.yv - error.shift("velocity"))
            for m in MODALITIES:
                self.log_weights[m] -= error.log_det(m)
        self.projection: Projection | None = None
        if isinstance(operator, Projecting):  # an error model's rows only where there is one
            self.projection = (operator.project(obs) if error is None
                               else operator.project(obs, error=error))
        self.evaluations = 0

    @classmethod
    def of(cls, operator: ForwardOperator, data: Dataset) -> GaussianMisfit:
        """The misfit of a dataset: its observation, with its approximation-error model."""
        return cls(operator, data.observed, data.row_error)

    @property
    def k(self) -> int:
        """Number of free parameters."""
        return len(self.operator.parameters)

    def residuals(self, theta: Theta) -> tuple[np.ndarray, np.ndarray]:
        """Y - a(theta) of the displacement and of the velocity, flat."""
        self.evaluations += 1
        pred = self.operator.predict(theta_array(theta, self.operator.parameters))
        pu, pv = np.asarray(pred.displacement).ravel(), np.asarray(pred.velocity).ravel()
        au, av = self.Su @ pu, self.Sv @ pv
        if self.error is not None:
            e = self.error
            au = e.whiten("displacement", e.correct("displacement", au, pu, pv))
            av = e.whiten("velocity", e.correct("velocity", av, pu, pv))
        return self.yu - au, self.yv - av

    def residual(self, theta: Theta) -> np.ndarray:
        """All residuals in one vector, displacements first (for least squares)."""
        return np.concatenate(self.residuals(theta))

    def sum(self, theta: Theta) -> tuple[float, float]:
        """||y_u - a_u||^2 and ||y_v - a_v||^2 at one theta."""
        if self.projection is not None:
            self.evaluations += 1
            return self.projection.sum(theta_array(theta, self.operator.parameters))
        ru, rv = self.residuals(theta)
        return float(ru @ ru), float(rv @ rv)

    def sums(self, thetas: ArrayLike) -> np.ndarray:
        """Both sums of squares for each row of ``thetas``, shape (n, 2)."""
        T = np.atleast_2d(np.asarray(thetas, dtype=float))
        if self.projection is not None:
            self.evaluations += len(T)
            return self.projection.sums(T)
        return np.array([self.sum(t) for t in T]).reshape(len(T), 2)

    def weighted(self, thetas: ArrayLike, weights: tuple[float, float]) -> np.ndarray:
        """w_u S_u + w_v S_v for each row of ``thetas``, shape (n,)."""
        T = np.atleast_2d(np.asarray(thetas, dtype=float))
        if self.projection is not None:
            self.evaluations += len(T)
            return self.projection.weighted(T, weights)
        S = self.sums(T)
        return weights[0] * S[:, 0] + weights[1] * S[:, 1]

    def log_likelihood(self, thetas: ArrayLike, variances: Mapping[str, float]) -> np.ndarray:
        """Gaussian log-likelihood of each row of ``thetas`` with per-entry ``variances``.

        Parameters
        ----------
        thetas : array_like, shape (n, k)
        variances : mapping
            ``{"displacement": m^2, "velocity": m^2/s^2}``; each modality with entries
            needs a positive finite variance.
        """
        s2 = self.variances(variances)
        w = tuple(1.0 / s2[m] if self.n[m] else 0.0 for m in MODALITIES)
        const = sum(self.n[m] * math.log(2 * math.pi * s2[m]) - self.log_weights[m]
                    for m in MODALITIES if self.n[m])
        return -0.5 * (self.weighted(thetas, w) + const)

    def variances(self, variances: Mapping[str, float]) -> dict[str, float]:
        """The variances of the modalities with entries, checked (positive, finite)."""
        if not isinstance(variances, Mapping):
            raise ValueError("the noise must map 'displacement' and 'velocity' to variances "
                             f"(m^2, m^2/s^2), but got {variances!r}")
        out = {}
        for m in MODALITIES:
            if self.n[m] == 0:
                continue
            v = float(variances.get(m, math.nan))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"`noise[{m!r}]` must be a positive finite variance, but got "
                                 f"{variances.get(m)}")
            out[m] = v
        return out

    def jacobian(self, theta: Theta) -> np.ndarray | None:
        """D (S a) / d theta of the whitened rows (displacements first), (N, k); None without one."""
        if not isinstance(self.operator, HasJacobian):
            return None
        Ju, Jv = self.operator.jacobian(theta_array(theta, self.operator.parameters))
        k = Ju.shape[-1]
        Ju, Jv = Ju.reshape(-1, k), Jv.reshape(-1, k)
        rows = self.Su @ Ju, self.Sv @ Jv
        if self.error is not None:
            rows = tuple(self.error.whiten(m, self.error.correct(m, r, Ju, Jv))
                         for m, r in zip(MODALITIES, rows, strict=True))
        return np.vstack(rows)
