r"""What was measured: each measured scalar as a linear functional of the predicted fields.

A forward operator predicts full vectors at its points and times, the dense layout
of :class:`~bayesart.measure.Measurements` (n, 3, p), flattened as index
(3 i + a) p + j for point i, component a, time j. A measured scalar is a linear
combination of those entries: one component (``x``, ``y``, ``z``), the component
along a Doppler beam b (b . v), an average over a sample volume's quadrature
points, a displacement relative to a reference time, u(t_j) - u(t_ref). Each
modality's measurements are then

    y_k = (S a(theta))_k + e_k,    e_k ~ N(0, sigma_k^2),

with S sparse, one row per measured scalar, and missing values left out (no row).

Known per-entry sds enter through relative weights: with sigma_ref^2 =
1 / mean(1 / sigma_k^2) the modality's reference variance (equal to sigma^2 when
all are equal), w_k = sigma_ref^2 / sigma_k^2 and

    sum_k (y_k - (S a)_k)^2 / sigma_k^2 = sum_k w_k (y_k - (S a)_k)^2 / sigma_ref^2,

so every noise treatment sees one variance per modality and weighted sums.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .measurements import Measurements

__all__ = ["Observation", "Rows"]

MODALITIES = ("displacement", "velocity")


@dataclass(frozen=True)
class Rows:
    """The measured scalars of one modality.

    Attributes
    ----------
    matrix : scipy.sparse.csr_matrix, shape (K, 3 n p)
        Row k maps the dense prediction of the modality (flattened (n, 3, p)) to the
        k-th measured scalar.
    value : ndarray, shape (K,)
        The measured values (SI).
    sigma : ndarray, shape (K,)
        Per-entry noise sd (SI); all ``nan`` when unknown.
    """

    matrix: sp.csr_matrix
    value: np.ndarray
    sigma: np.ndarray

    def __post_init__(self):
        K = len(self.value)
        if self.matrix.shape[0] != K or self.sigma.shape != (K,):
            raise ValueError(f"rows: the matrix has {self.matrix.shape[0]} rows, the values "
                             f"{K} and the sds {self.sigma.shape}: they must agree")
        known = np.isfinite(self.sigma)
        if known.any() and not known.all():
            raise ValueError("rows: the sds must be given for every entry of a modality or for "
                             f"none, but {int(known.sum())} of {K} are given")
        if known.any() and not np.all(self.sigma > 0):
            raise ValueError("rows: the sds must be positive, but the smallest is "
                             f"{float(self.sigma.min())}")

    @property
    def size(self) -> int:
        """Number of measured scalars."""
        return len(self.value)

    @property
    def known_sigma(self) -> bool:
        """Whether the file gave the entries' sds."""
        return bool(self.size) and bool(np.isfinite(self.sigma[0]))

    @property
    def reference_variance(self) -> float:
        """sigma_ref^2 = 1 / mean(1 / sigma_k^2) (nan when the sds are unknown)."""
        if not self.known_sigma:
            return math.nan
        return float(1.0 / np.mean(1.0 / self.sigma**2))

    @property
    def weights(self) -> np.ndarray:
        """w_k = sigma_ref^2 / sigma_k^2 (ones when the sds are unknown)."""
        if not self.known_sigma:
            return np.ones(self.size)
        return self.reference_variance / self.sigma**2

    def whitened(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """sqrt(w) S and sqrt(w) y: plain sums of squares of these are the weighted sums."""
        return self._whitened

    @functools.cached_property
    def _whitened(self) -> tuple[sp.csr_matrix, np.ndarray]:  # once per rows, not per user
        s = np.sqrt(self.weights)
        return sp.csr_matrix(sp.diags(s) @ self.matrix), s * self.value


@dataclass(frozen=True)
class Observation:
    """The observation operator of a dataset: points, times and the rows of each modality.

    Attributes
    ----------
    times : ndarray, shape (p,)
        s; the times at which the operator predicts.
    displacement_points, velocity_points : ndarray, shape (n_u, 3) and (n_v, 3)
        m; the points at which the operator predicts (sample-volume quadrature points
        included).
    displacement, velocity : Rows
    """

    times: np.ndarray
    displacement_points: np.ndarray
    velocity_points: np.ndarray
    displacement: Rows
    velocity: Rows

    def __post_init__(self):
        p = len(self.times)
        for m in MODALITIES:
            n = len(getattr(self, f"{m}_points"))
            cols = getattr(self, m).matrix.shape[1]
            if cols != 3 * n * p:
                raise ValueError(f"the {m} rows act on {cols} predicted entries, but {n} points "
                                 f"and {p} times have {3 * n * p}")

    @classmethod
    def entries(cls, data: Measurements, sigma: dict[str, np.ndarray] | None = None
                ) -> Observation:
        """Every finite entry of dense ``data`` as one row (non-finite entries: missing).

        Parameters
        ----------
        data : Measurements
        sigma : dict, optional
            Per-entry sds of each modality, shaped like its values.
        """
        rows = {}
        for m in MODALITIES:
            y = np.asarray(getattr(data, m), dtype=float).ravel()
            keep = np.flatnonzero(np.isfinite(y))
            S = sp.csr_matrix((np.ones(len(keep)), (np.arange(len(keep)), keep)),
                              shape=(len(keep), y.size))
            s = (np.full(len(keep), math.nan) if sigma is None or m not in sigma
                 else np.asarray(sigma[m], dtype=float).ravel()[keep])
            rows[m] = Rows(S, y[keep], s)
        return cls(np.asarray(data.times, dtype=float), np.asarray(data.displacement_points),
                   np.asarray(data.velocity_points), rows["displacement"], rows["velocity"])

    def rows(self, modality: str) -> Rows:
        """The rows of ``modality`` (``"displacement"`` or ``"velocity"``)."""
        if modality not in MODALITIES:
            raise ValueError(f"`modality` must be one of {MODALITIES}, but got {modality!r}")
        return getattr(self, modality)

    @property
    def n_entries(self) -> dict[str, int]:
        """Number of measured scalars of each modality."""
        return {m: self.rows(m).size for m in MODALITIES}

    def predicted(self, pred: Measurements) -> tuple[np.ndarray, np.ndarray]:
        """S a of each modality: the measured scalars that ``pred`` predicts."""
        return (self.displacement.matrix @ np.asarray(pred.displacement).ravel(),
                self.velocity.matrix @ np.asarray(pred.velocity).ravel())
