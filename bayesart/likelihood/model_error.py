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

The conditional (enhanced) version, :meth:`ModelError.fit`, lets the error's
mean depend on theta through the model's own predictions: with x(theta) the
predictions of both modalities (centred and scaled per modality) and
phi = V_K x(theta) their K leading principal components over the draws,

    e | theta ~ N(e_bar + C phi(theta), C_r),

C fitted by least squares over the draws, the number of components per modality
chosen by leave-one-out cross-validation, and C_r the covariance of the
leave-one-out residuals (the error at a draw the fit has not seen: the principal
components, their centring and scaling are computed again without that draw, so
the left-out draw shapes neither the features nor the fit). Since phi
is linear in the predictions, the corrected model a + C phi(a) is still linear
in the reduced states: the projected misfit keeps its cost, its Jacobian is
(I + C V_K) J.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ..measure.observation import MODALITIES, Observation
from ..operators.protocol import ForwardOperator
from .regression import cross_validated, leading_eigenpairs, loo_folds, standardized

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
    coefficients : dict or None
        The conditional model (:meth:`fit`): modality -> (E, K) coefficients C of the
        features (columns past the modality's own count are zero).
    features : dict or None
        Modality -> (K, E) rows F of phi = F_u a_u + F_v a_v - center, on the dense
        predictions a.
    center : ndarray or None
        (K,) the features' offset.
    samples : dict or None
        Modality -> (predictions (N, E), discrepancies (N, E)) of the draws, so that the
        conditional model at a subset of the points is fitted again there.
    options : dict
        The fit's settings (``energy``, ``rank``, ``max_features``).
    """

    mean: dict
    basis: dict
    variances: dict
    draws: int
    reference: str
    energy: dict
    seconds: float = 0.0
    coefficients: dict | None = None
    features: dict | None = None
    center: np.ndarray | None = None
    samples: dict | None = None
    options: dict = field(default_factory=dict)

    @property
    def conditional(self) -> bool:
        """Whether the mean depends on theta (the enhanced model of :meth:`fit`)."""
        return self.center is not None and len(self.center) > 0

    @property
    def n_features(self) -> dict:
        """Modality -> number of features its conditional mean uses (0: a constant mean)."""
        if not self.conditional:
            return dict.fromkeys(MODALITIES, 0)
        return {m: int(np.count_nonzero(np.any(self.coefficients[m] != 0, axis=0)))
                for m in MODALITIES}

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
            basis[m], var[m], kept[m] = leading_eigenpairs((E - mean[m]) / math.sqrt(N - 1), energy,
                                                 min(N - 1, rank if rank is not None else N))
        return cls(mean, basis, var, int(N), reference, kept, seconds,
                   options={"energy": energy, "rank": rank})

    @classmethod
    def fit(cls, predictions: Mapping[str, np.ndarray], discrepancies: Mapping[str, np.ndarray],
            reference: str = "", energy: float = 0.9999, rank: int | None = None,
            max_features: int | None = None, seconds: float = 0.0) -> ModelError:
        """The conditional error model e | theta of draws' predictions and discrepancies.

        Parameters
        ----------
        predictions, discrepancies : mapping
            Modality -> (N, E): the model's dense predictions at each draw, and the
            reference's less the model's.
        reference : str
        energy : float
            Fraction of the leave-one-out residuals' variance the covariance keeps.
        rank : int, optional
            At most this many eigenpairs of it per modality.
        max_features : int, optional
            At most this many principal components of the predictions (default
            (N - 1) // 3, so that every fit has three draws per coefficient).
        seconds : float

        Returns
        -------
        ModelError
            With ``coefficients``, ``features`` and ``center``; ``n_features`` holds the
            count cross-validation chose for each modality (0 keeps a constant mean).
        """
        if not 0 < energy <= 1:
            raise ValueError(f"`energy` must be in (0, 1], but got {energy}")
        if rank is not None and not (isinstance(rank, int) and rank >= 0):
            raise ValueError(f"`rank` must be an integer >= 0, but got {rank!r}")
        A, E = ({m: np.atleast_2d(np.asarray(d[m], dtype=float)) for m in MODALITIES}
                for d in (predictions, discrepancies))
        N = len(E[MODALITIES[0]])
        for m in MODALITIES:
            if A[m].shape != E[m].shape or len(E[m]) != N or N < 4 or not (
                    np.all(np.isfinite(A[m])) and np.all(np.isfinite(E[m]))):
                raise ValueError(f"`predictions[{m!r}]` and `discrepancies[{m!r}]` must be "
                                 f"finite with the same shape (N >= 4, E) and N as the other "
                                 f"modality's, but got {A[m].shape} and {E[m].shape}")
        if max_features is not None and not (isinstance(max_features, int) and max_features >= 0):
            raise ValueError(f"`max_features` must be an integer >= 0, but got {max_features!r}")
        center, scale, X = standardized(A)
        U, sv, Vt = np.linalg.svd(X, full_matrices=False)
        K = int(np.count_nonzero(sv > 1e-10 * sv[0])) if sv.size else 0
        K = min(K, (N - 1) // 3 if max_features is None else max_features)
        U, sv, Vt = U[:, :K], sv[:K], Vt[:K]
        folds = loo_folds(A, K)
        mean, basis, var, kept, coef = {}, {}, {}, {}, {}
        for m in MODALITIES:
            mean[m] = E[m].mean(axis=0)
            Ec = E[m] - mean[m]
            k, R = cross_validated(folds, E[m])
            coef[m] = np.zeros((Ec.shape[1], K))
            coef[m][:, :k] = (Ec.T @ U[:, :k]) / sv[:k]  # phi_j = U_j s_j at the draws
            basis[m], var[m], kept[m] = leading_eigenpairs(R / math.sqrt(N), energy,
                                                 min(N - 1, rank if rank is not None else N))
        features, offset, start = {}, np.zeros(K), 0
        for m in MODALITIES:
            width = A[m].shape[1] if scale[m] > 0 else 0
            F = np.zeros((K, A[m].shape[1]))
            if width:
                F = Vt[:, start:start + width] / scale[m]
            start += width
            features[m] = np.ascontiguousarray(F)
            offset += F @ center[m]
        return cls(mean, basis, var, int(N), reference, kept, seconds, coef, features, offset,
                   {m: (A[m], E[m]) for m in MODALITIES},
                   {"energy": energy, "rank": rank, "max_features": max_features})

    def features_of(self, prediction_u: np.ndarray, prediction_v: np.ndarray) -> np.ndarray:
        """The features without their offset, F_u a_u + F_v a_v, of dense predictions (or columns)."""
        return self.features["displacement"] @ prediction_u + self.features["velocity"] @ (
            prediction_v)

    def mean_at(self, prediction) -> dict:
        """The error's mean at a prediction (:class:`~bayesart.measure.Measurements`), dense."""
        if not self.conditional:
            return dict(self.mean)
        phi = self.features_of(np.asarray(prediction.displacement).ravel(),
                               np.asarray(prediction.velocity).ravel()) - self.center
        return {m: self.mean[m] + self.coefficients[m] @ phi for m in MODALITIES}

    def on(self, observation: Observation, noise: Mapping[str, float]) -> RowError:
        """The error on a dataset's rows, whitened with its reference variances ``noise``."""
        parts, lift = {}, {}
        K = len(self.center) if self.conditional else 0
        for m in MODALITIES:
            rows = observation.rows(m)
            if rows.size == 0:
                parts[m] = (np.zeros(0), np.zeros((0, 0)), np.zeros(0), 0.0)
                lift[m] = np.zeros((0, K))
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
            if self.conditional:  # the features' offset joins the constant shift
                lift[m] = Sw @ self.coefficients[m]
                shift = shift - lift[m] @ self.center
            B = Sw @ (self.basis[m] * np.sqrt(self.variances[m]))  # any directions, not only
            # orthonormal ones (a subset of the points' rows)
            Q, sv, _ = np.linalg.svd(B, full_matrices=False) if B.size else (
                np.zeros((rows.size, 0)), np.zeros(0), None)
            mu = sv**2
            d = 1.0 - np.sqrt(s2 / (s2 + mu))
            parts[m] = (shift, np.ascontiguousarray(Q), d, float(np.sum(np.log1p(mu / s2))))
        if not self.conditional:
            return RowError(parts)
        return RowError(parts, lift, self.features)

    def observing(self, points: Mapping[str, tuple[int, np.ndarray | None]]) -> ModelError:
        """The error at a subset of the points: ``{modality: (n_points, indices or None)}``.

        Rows of the mean and of the scaled directions are selected (the directions are
        no longer orthonormal; :meth:`on` re-orthonormalizes what it is given).
        """
        if self.conditional:  # its features are of all the points: fit it again at these
            pred, disc = {}, {}
            for m in MODALITIES:
                A, E = self.samples[m]
                n, idx = points.get(m, (1, None))
                cols = _entry_rows(idx, len(self.mean[m]) // max(n, 1))
                pred[m], disc[m] = (A, E) if cols is None else (A[:, cols], E[:, cols])
            return type(self).fit(pred, disc, self.reference, seconds=self.seconds,
                                  **self.options)
        mean, basis = dict(self.mean), dict(self.basis)
        for m, (n, idx) in points.items():
            if idx is None or len(self.mean[m]) == 0:
                continue
            rows = _entry_rows(idx, len(self.mean[m]) // n)  # 3 p entries per point
            mean[m], basis[m] = self.mean[m][rows], self.basis[m][rows]
        return type(self)(mean, basis, dict(self.variances), self.draws, self.reference,
                          dict(self.energy), self.seconds, options=dict(self.options))

    def summary(self) -> dict:
        """What the error model is, JSON-ready."""
        return {"reference": self.reference, "draws": self.draws,
                "rank": {m: len(self.variances[m]) for m in MODALITIES},
                "energy": dict(self.energy),
                "sd": {m: float(math.sqrt(self.variances[m].sum() / max(len(self.mean[m]), 1)))
                       for m in MODALITIES},
                "mean_rms": {m: float(np.sqrt(np.mean(self.mean[m] ** 2)))
                             if len(self.mean[m]) else 0.0 for m in MODALITIES},
                "conditional": self.conditional, "features": self.n_features,
                "seconds": self.seconds}

    def save(self, path) -> None:
        """Write the error model to ``path`` (``.npz``)."""
        from ..cache import atomic_path

        arrays = {f"{k}_{m}": getattr(self, k)[m] for k in ("mean", "basis", "variances")
                  for m in MODALITIES}
        if self.conditional:
            arrays |= {f"{k}_{m}": getattr(self, k)[m] for k in ("coefficients", "features")
                       for m in MODALITIES}
            arrays |= {f"{k}_{m}": self.samples[m][i] for i, k in enumerate(
                ("predictions", "discrepancies")) for m in MODALITIES}
            arrays["center"] = self.center
        options = np.array([json.dumps(self.options)])
        with atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, draws=self.draws, reference=self.reference, seconds=self.seconds,
                     energy=np.array([self.energy[m] for m in MODALITIES]), options=options,
                     **arrays)

    @classmethod
    def load(cls, path) -> ModelError:
        """Read an error model written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as f:
            extra = {}
            if "center" in f:
                extra = {k: {m: f[f"{k}_{m}"] for m in MODALITIES}
                         for k in ("coefficients", "features")}
                extra["center"] = f["center"]
                extra["samples"] = {m: (f[f"predictions_{m}"], f[f"discrepancies_{m}"])
                                    for m in MODALITIES}
            return cls(*({m: f[f"{k}_{m}"] for m in MODALITIES}
                         for k in ("mean", "basis", "variances")),
                       int(f["draws"]), str(f["reference"]),
                       dict(zip(MODALITIES, f["energy"].tolist(), strict=True)),
                       float(f["seconds"]), options=json.loads(str(f["options"][0])), **extra)


class RowError:
    """A :class:`ModelError` on one dataset's whitened rows: its shift and its whitening W.

    Parameters
    ----------
    parts : dict
        Modality -> (shift (K,), Q (K, q), d (q,), log_det), as :meth:`ModelError.on`
        makes them.
    lift, features : dict, optional
        The conditional model's modality -> sqrt(w) S C (rows, K), and its feature rows F.
    """

    def __init__(self, parts: Mapping[str, tuple], lift: Mapping[str, np.ndarray] | None = None,
                 features: Mapping[str, np.ndarray] | None = None):
        self.parts = dict(parts)
        self.lift, self.features = lift, features

    @property
    def conditional(self) -> bool:
        """Whether the mean error depends on the prediction."""
        return self.lift is not None

    def correct(self, modality: str, rows: np.ndarray, prediction_u: np.ndarray,
                prediction_v: np.ndarray) -> np.ndarray:
        """Predicted rows plus the conditional mean's part linear in the prediction.

        ``rows`` are sqrt(w) S a of ``modality``; the dense predictions (vectors, or
        columns such as a Jacobian's) give phi = F_u a_u + F_v a_v, and the result is
        rows + sqrt(w) S C phi. Without a conditional mean, ``rows`` unchanged.
        """
        if self.lift is None:
            return rows
        phi = self.features["displacement"] @ prediction_u + self.features["velocity"] @ (
            prediction_v)
        return rows + self.lift[modality] @ phi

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


def _entry_rows(idx, per: int) -> np.ndarray | None:
    """The dense entries of the points ``idx`` (``per`` = 3 p entries each), or None for all."""
    if idx is None:
        return None
    return (np.asarray(idx, dtype=int)[:, None] * per + np.arange(per)).ravel()


def approximation_error(model: ForwardOperator, reference: ForwardOperator, draws: np.ndarray,
                        energy: float = 0.9999, rank: int | None = None, name: str = "",
                        conditional: bool = False, max_features: int | None = None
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
    conditional : bool
        Fit the conditional model (:meth:`ModelError.fit`; N >= 4) instead of a
        constant mean.
    max_features : int, optional
        Its most principal components of the predictions.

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
    A, E = {m: [] for m in MODALITIES}, {m: [] for m in MODALITIES}
    for t in T:
        a, b = model.predict(t), reference.predict(t)
        for m in MODALITIES:
            A[m].append(np.asarray(getattr(a, m)).ravel())
            E[m].append(np.asarray(getattr(b, m)).ravel() - A[m][-1])
    A, E = ({m: np.array(d[m]) for m in MODALITIES} for d in (A, E))
    name = name or type(reference).__name__
    if conditional:
        return ModelError.fit(A, E, name, energy, rank, max_features, time.perf_counter() - start)
    return ModelError.from_discrepancies(E, name, energy, rank, time.perf_counter() - start)
