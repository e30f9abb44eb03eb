"""The regression pieces of the approximation-error model (:mod:`.model_error`).

Principal components of the draws' predictions, leave-one-out cross-validation that
recomputes them in every fold, and the leading eigenpairs of a residual covariance.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..measure.observation import MODALITIES

__all__ = ["cross_validated", "leading_eigenpairs", "loo_folds", "standardized"]


def leading_eigenpairs(X: np.ndarray, energy: float, most: int
                       ) -> tuple[np.ndarray, np.ndarray, float]:
    """The fewest leading eigenpairs of X^T X holding ``energy`` (at most ``most``), and that share."""
    if X.shape[1] == 0:
        return np.zeros((0, 0)), np.zeros(0), 1.0
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    lam = s**2
    total = float(lam.sum())
    q = int(np.searchsorted(np.cumsum(lam) / total, energy * (1 - 1e-12))) + 1 if total > 0 else 0
    q = min(q, most, len(lam))
    return np.ascontiguousarray(Vt[:q].T), lam[:q], float(lam[:q].sum() / total) if total > 0 \
        else 1.0


def standardized(A: Mapping[str, np.ndarray]):
    """Each modality's predictions centred and scaled (one scalar per modality), side by side.

    Returns the centres, the scales and the (N, E_u + E_v) feature matrix.
    """
    N = len(A[MODALITIES[0]])
    center = {m: A[m].mean(axis=0) for m in MODALITIES}
    scale = {m: float(np.sqrt(np.mean((A[m] - center[m]) ** 2))) if A[m].size else 0.0
             for m in MODALITIES}
    X = np.hstack([(A[m] - center[m]) / scale[m] if scale[m] > 0 else np.zeros((N, 0))
                   for m in MODALITIES])
    return center, scale, X


def loo_folds(A: Mapping[str, np.ndarray], K: int) -> list[tuple]:
    """Per left-out draw i: the others' principal components, computed without draw i.

    Each fold is (others, U, s, phi): the indices of the other draws, their centred left
    singular vectors and singular values (K leading, fewer where the others' rank ends)
    and draw i's features phi_j = (x_i - x_bar) . v_j in those components (x centred and
    scaled by the others alone), so that U_j s_j at the others and phi_j at i are the
    same feature.
    """
    N = len(A[MODALITIES[0]])
    out = []
    for i in range(N):
        others = np.flatnonzero(np.arange(N) != i)
        center, scale, X = standardized({m: A[m][others] for m in MODALITIES})
        x = np.concatenate([(A[m][i] - center[m]) / scale[m] if scale[m] > 0 else np.zeros(0)
                            for m in MODALITIES])
        U, s, Vt = np.linalg.svd(X, full_matrices=False)
        r = min(K, int(np.count_nonzero(s > 1e-10 * s[0])) if s.size else 0)
        out.append((others, U[:, :r], s[:r], Vt[:r] @ x))
    return out


def cross_validated(folds: list[tuple], E: np.ndarray) -> tuple[int, np.ndarray]:
    """The number k of leading components with the least leave-one-out error, and its residuals.

    At each fold the discrepancies of the other draws are fitted on their k leading
    components (orthonormal U: coefficients (E_o - E_o_bar)^T U_j / s_j) and the fit
    predicts the left-out draw from its own features; the residual is the error at a
    draw the fit, its components included, has not seen. k stops where a fold's
    components end.
    """
    N = len(E)
    K = min(len(f[2]) for f in folds)
    R = np.empty((K + 1, N, E.shape[1]))
    for i, (others, U, s, phi) in enumerate(folds):
        Eo = E[others]
        bar = Eo.mean(axis=0)
        pred = bar.copy()
        R[0, i] = E[i] - pred
        for k in range(1, K + 1):
            pred = pred + ((Eo - bar).T @ U[:, k - 1]) * (phi[k - 1] / s[k - 1])
            R[k, i] = E[i] - pred
    press = np.sum(R**2, axis=(1, 2))
    best = int(np.argmin(press))
    return best, R[best]
