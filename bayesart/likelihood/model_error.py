r"""The approximation-error model: the model's own error as Gaussian noise it knows about.

Kaipio and Somersalo's Bayesian approximation error. A reference model (finer,
or with more physics) predicts y_ref(theta), the model in use y(theta); over
draws theta_j of the prior the discrepancy e_j = y_ref(theta_j) - y(theta_j) has a
mean e_bar and a covariance C_e. The data are then modelled as

    y = S (a(theta) + e) + noise,    e ~ N(e_bar, C_e),

so the measured scalars have mean S (a(theta) + e_bar) and covariance
sigma^2 W^-1 + S C_e S^T (W the entries' relative weights): the likelihood of a
model that does not claim to be the truth.

:func:`approximation_error` takes the draws in the operators' dense entries, per
modality, and keeps the leading eigenpairs of C_e (``energy``, at most the draws
less one): C_e = U diag(lambda) U^T. :meth:`ModelError.on` puts it on a dataset's
rows in their whitened coordinates (rows sqrt(w) S): there, with B = sqrt(w) S U
diag(sqrt(lambda)) = Q diag(sqrt(mu)) R (Q orthonormal), the covariance is
sigma^2 (I + Q diag(mu / sigma^2) Q^T), and

    W = I - Q diag(d) Q^T,   d = 1 - sqrt(sigma^2 / (sigma^2 + mu)),

whitens it: ||W r||^2 / sigma^2 = r^T Sigma^-1 r and log det Sigma = n log sigma^2
+ sum log(1 + mu / sigma^2) - sum log w. Every residual, Jacobian and projected form
of :class:`~bayesart.likelihood.GaussianMisfit` passes through W once, so each
misfit still costs what it did (O(r^2) projected). W depends on sigma^2: the
error model needs known noise. The two modalities' errors are taken as
independent (their cross-covariance is left out).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..measure.observation import MODALITIES, Observation
from ..operators.protocol import ForwardOperator

__all__ = ["ModelError", "RowError", "approximation_error"]


@dataclass(frozen=True)
class ModelError:
    """The discrepancy of a model to its reference, per modality, in dense entries.

    Attributes
    ----------
    mean : dict
        Modality -> (E,) mean discrepancy of each dense entry (flattened (n, 3, p)).
    basis : dict
        Modality -> (E, q) orthonormal directions of its covariance.
    variances : dict
        Modality -> (q,) their variances (decreasing).
    draws : int
        Prior draws it was estimated from.
    reference : str
        What the reference model is.
    energy : dict
        Modality -> fraction of the discrepancies' variance kept.
    seconds : float
        Time to compute it (the reference's evaluations included).
    """

    mean: dict
    basis: dict
    variances: dict
    draws: int
    reference: str
    energy: dict
    seconds: float = 0.0

    @classmethod
    def from_discrepancies(cls, discrepancies: Mapping[str, np.ndarray], reference: str = "",
                           energy: float = 0.9999, rank: int | None = None, seconds: float = 0.0
                           ) -> ModelError:
        """Mean and leading covariance of discrepancy draws (each modality (N, E))."""
        if not 0 < energy <= 1:
            raise ValueError(f"`energy` must be in (0, 1], but got {energy}")
        if rank is not None and not (isinstance(rank, int) and rank >= 0):
            raise ValueError(f"`rank` must be an integer >= 0, but got {rank!r}")
        mean, basis, var, kept, N = {}, {}, {}, {}, None
        for m in MODALITIES:
            E = np.atleast_2d(np.asarray(discrepancies[m], dtype=float))
            if N is None:
                N = len(E)
            if len(E) != N or N < 2 or not np.all(np.isfinite(E)):
                raise ValueError(f"`discrepancies[{m!r}]` must be finite with the same number "
                                 f">= 2 of draws as the other modality, but got shape {E.shape}")
            mean[m] = E.mean(axis=0)
            if E.shape[1] == 0:
                basis[m], var[m], kept[m] = np.zeros((0, 0)), np.zeros(0), 1.0
                continue
            _, s, Vt = np.linalg.svd((E - mean[m]) / math.sqrt(N - 1), full_matrices=False)
            lam = s**2
            total = float(lam.sum())
            q = (int(np.searchsorted(np.cumsum(lam) / total, energy * (1 - 1e-12))) + 1
                 if total > 0 else 0)
            q = min(q, N - 1, len(lam), rank if rank is not None else len(lam))
            basis[m], var[m] = np.ascontiguousarray(Vt[:q].T), lam[:q]
            kept[m] = float(lam[:q].sum() / total) if total > 0 else 1.0
        return cls(mean, basis, var, int(N), reference, kept, seconds)

    def on(self, observation: Observation, noise: Mapping[str, float]) -> RowError:
        """The error on a dataset's rows, whitened with its reference variances ``noise``."""
        parts = {}
        for m in MODALITIES:
            rows = observation.rows(m)
            if rows.size == 0:
                parts[m] = (np.zeros(0), np.zeros((0, 0)), np.zeros(0), 0.0)
                continue
            s2 = float(noise.get(m, math.nan))
            if not (math.isfinite(s2) and s2 > 0):
                raise ValueError(f"the approximation-error model needs a known noise: "
                                 f"`noise[{m!r}]` must be a positive finite variance, but got "
                                 f"{noise.get(m)}")
            Sw, _ = rows.whitened()
            if Sw.shape[1] != len(self.mean[m]):
                raise ValueError(f"the error model's {m} has {len(self.mean[m])} entries, but "
                                 f"the data's rows act on {Sw.shape[1]}")
            shift = Sw @ self.mean[m]
            B = Sw @ (self.basis[m] * np.sqrt(self.variances[m]))  # any directions, not only
            # orthonormal ones (a subset of the points' rows)
            Q, sv, _ = np.linalg.svd(B, full_matrices=False) if B.size else (
                np.zeros((rows.size, 0)), np.zeros(0), None)
            mu = sv**2
            d = 1.0 - np.sqrt(s2 / (s2 + mu))
            parts[m] = (shift, np.ascontiguousarray(Q), d, float(np.sum(np.log1p(mu / s2))))
        return RowError(parts)

    def observing(self, points: Mapping[str, tuple[int, np.ndarray | None]]) -> ModelError:
        """The error at a subset of the points: ``{modality: (n_points, indices or None)}``.

        Rows of the mean and of the scaled directions are selected (the directions are
        no longer orthonormal; :meth:`on` re-orthonormalizes what it is given).
        """
        mean, basis = dict(self.mean), dict(self.basis)
        for m, (n, idx) in points.items():
            if idx is None or len(self.mean[m]) == 0:
                continue
            per = len(self.mean[m]) // n  # 3 p entries per point
            rows = (np.asarray(idx, dtype=int)[:, None] * per + np.arange(per)).ravel()
            mean[m], basis[m] = self.mean[m][rows], self.basis[m][rows]
        return type(self)(mean, basis, dict(self.variances), self.draws, self.reference,
                          dict(self.energy), self.seconds)

    def summary(self) -> dict:
        """What the error model is, JSON-ready."""
        return {"reference": self.reference, "draws": self.draws,
                "rank": {m: len(self.variances[m]) for m in MODALITIES},
                "energy": dict(self.energy),
                "sd": {m: float(math.sqrt(self.variances[m].sum() / max(len(self.mean[m]), 1)))
                       for m in MODALITIES},
                "mean_rms": {m: float(np.sqrt(np.mean(self.mean[m] ** 2)))
                             if len(self.mean[m]) else 0.0 for m in MODALITIES},
                "seconds": self.seconds}

    def save(self, path) -> None:
        """Write the error model to ``path`` (``.npz``)."""
        from ..cache import atomic_path

        arrays = {f"{k}_{m}": getattr(self, k)[m] for k in ("mean", "basis", "variances")
                  for m in MODALITIES}
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, draws=self.draws, reference=self.reference, seconds=self.seconds,
                     energy=np.array([self.energy[m] for m in MODALITIES]), **arrays)

    @classmethod
    def load(cls, path) -> ModelError:
        """Read an error model written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as f:
            return cls(*({m: f[f"{k}_{m}"] for m in MODALITIES}
                         for k in ("mean", "basis", "variances")),
                       int(f["draws"]), str(f["reference"]),
                       dict(zip(MODALITIES, f["energy"].tolist(), strict=True)),
                       float(f["seconds"]))


class RowError:
    """A :class:`ModelError` on one dataset's whitened rows: its shift and its whitening W.

    Parameters
    ----------
    parts : dict
        Modality -> (shift (K,), Q (K, q), d (q,), log_det), as :meth:`ModelError.on`
        makes them.
    """

    def __init__(self, parts: Mapping[str, tuple]):
        self.parts = dict(parts)

    def shift(self, modality: str) -> np.ndarray:
        """sqrt(w) S e_bar: the mean error of each row."""
        return self.parts[modality][0]

    def whiten(self, modality: str, X: np.ndarray) -> np.ndarray:
        """W X = X - Q diag(d) Q^T X for a vector or the columns of a matrix."""
        _, Q, d, _ = self.parts[modality]
        if Q.shape[1] == 0:
            return X
        X = np.asarray(X, dtype=float)
        return X - Q @ ((Q.T @ X) * (d if X.ndim == 1 else d[:, None]))

    def log_det(self, modality: str) -> float:
        """The log det the error adds to the covariance's: sum log(1 + mu / sigma^2)."""
        return self.parts[modality][3]


def approximation_error(model: ForwardOperator, reference: ForwardOperator, draws: np.ndarray,
                        energy: float = 0.9999, rank: int | None = None, name: str = ""
                        ) -> ModelError:
    """The approximation-error model of ``model`` against ``reference`` over prior draws.

    Parameters
    ----------
    model, reference : ForwardOperator
        With the same parameters, points and times.
    draws : array_like, shape (N, k)
        Prior draws of the free parameters (N >= 2), in ``model.parameters``' order.
    energy : float
        Fraction of the discrepancies' variance the kept eigenpairs hold.
    rank : int, optional
        At most this many eigenpairs per modality.
    name : str
        What the reference is (for the summary).

    Returns
    -------
    ModelError
    """
    T = np.atleast_2d(np.asarray(draws, dtype=float))
    if tuple(model.parameters) != tuple(reference.parameters):
        raise ValueError(f"the reference's parameters {tuple(reference.parameters)} must be the "
                         f"model's {tuple(model.parameters)}")
    if T.shape[1] != len(model.parameters) or len(T) < 2:
        raise ValueError(f"`draws` must have shape (N >= 2, {len(model.parameters)}), but got "
                         f"{T.shape}")
    for a in ("times", "displacement_points", "velocity_points"):
        if np.shape(getattr(model, a)) != np.shape(getattr(reference, a)) or not np.allclose(
                getattr(model, a), getattr(reference, a), rtol=1e-9, atol=0):
            raise ValueError(f"the reference's `{a}` must be the model's")
    start = time.perf_counter()
    E = {m: [] for m in MODALITIES}
    for t in T:
        a, b = model.predict(t), reference.predict(t)
        for m in MODALITIES:
            E[m].append(np.asarray(getattr(b, m)).ravel() - np.asarray(getattr(a, m)).ravel())
    return ModelError.from_discrepancies({m: np.array(E[m]) for m in MODALITIES}, name or type(
        reference).__name__, energy, rank, time.perf_counter() - start)
