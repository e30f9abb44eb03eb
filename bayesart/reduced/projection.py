r"""One dataset's Gaussian misfit as quadratic forms in the reduced states.

The predictions are linear in the reduced states z(theta) (all states and times
stacked), a = C z + v0 w^T, and the measured scalars are rows S a of them (the
dataset's :class:`~bayesart.measure.Observation`, whitened by its per-entry
weights), so with Phi = S C each modality's sum of squares is

    ||y - S a||^2 = ||y - S v0 w^T||^2 - 2 g.z + z.H z,   H = Phi^T Phi, g = Phi^T (y - S v0 w^T),

projected once per dataset: each misfit then costs O(r^2), whatever
the number of points. This is the reduced operator's
:class:`~bayesart.operators.protocol.Projection`; :class:`~bayesart.likelihood.GaussianMisfit`
uses it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from ..measure.measurements import Measurements
from ..measure.observation import Observation
from ..operators.protocol import Theta, theta_rows

if TYPE_CHECKING:
    from ..likelihood.model_error import RowError
    from .operator import ReducedOperator

__all__ = ["CANCELLATION", "ReducedProjection"]

CANCELLATION = 1e-8  # misfits below this fraction of ||y||^2 are summed over the entries


class ReducedProjection:
    """The projected misfit of ``data`` on the reduced operator ``op``.

    Attributes
    ----------
    H, g : ndarray
        The two modalities' forms stacked, shapes (2, n_s r, n_s r) and (2, n_s r).
    c : ndarray
        ||y_u||^2 and ||y_v - v0 w^T||^2.
    n : dict
        Number of entries per modality.

    Notes
    -----
    The projected form loses digits to cancellation when the misfit is far below
    ||y||^2 (near noise-free data): below ``CANCELLATION`` ||y||^2 the sum is taken
    over the predicted entries instead.
    """

    def __init__(self, op: ReducedOperator, data: Observation | Measurements,
                 error: RowError | None = None):
        self.source, self.error = data, error  # as passed (dense measurements: every entry a row)
        data = data if isinstance(data, Observation) else Observation.entries(data)
        p = len(op.times)
        shapes = (3 * op.n_displacement * p, 3 * op.n_velocity * p)
        got = (data.displacement.matrix.shape[1], data.velocity.matrix.shape[1])
        if got != shapes:
            raise ValueError(f"`data` must observe displacement ({op.n_displacement}, 3, {p}) "
                             f"and velocity ({op.n_velocity}, 3, {p}) entries, but its rows act "
                             f"on {got[0]} and {got[1]}")
        self.op, self.data = op, data
        (Su, yu), (Sv, yv) = data.displacement.whitened(), data.velocity.whitened()
        self.rows = (Su, Sv)
        self.y = (yu, yv)
        Phi_u, Phi_v = _state_maps(op, Su, Sv)
        base = np.outer(op.v0, op.basis.w).ravel() if op.n_velocity else np.zeros(0)
        if op.n_velocity and len(yv):
            yv = yv - Sv @ base
        if error is not None:  # the error-inclusive covariance: W (y - e_bar), W Phi
            if error.conditional:  # its mean's part C F a = C F (Psi z + base), in the forms
                Fu, Fv = (sp.csr_matrix(error.features[m]) for m in ("displacement", "velocity"))
                Pu, Pv = _state_maps(op, Fu, Fv)
                F_Psi, F_base = Pu + Pv, Fv @ base
                Phi_u = Phi_u + error.lift["displacement"] @ F_Psi
                yu = yu - error.lift["displacement"] @ F_base
                Phi_v = Phi_v + error.lift["velocity"] @ F_Psi
                yv = yv - error.lift["velocity"] @ F_base
            yu = error.whiten("displacement", yu - error.shift("displacement"))
            Phi_u = error.whiten("displacement", Phi_u)
            if len(yv):
                yv = error.whiten("velocity", yv - error.shift("velocity"))
                Phi_v = error.whiten("velocity", Phi_v)
        cv = float(yv @ yv)
        self.H = np.ascontiguousarray(np.stack([Phi_u.T @ Phi_u, Phi_v.T @ Phi_v]))
        self.g = np.ascontiguousarray(np.stack([Phi_u.T @ yu, Phi_v.T @ yv]))
        self.c = np.array([float(yu @ yu), cv])
        self.n = {"displacement": len(yu), "velocity": len(yv)}
        self._weighted: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}

    def _form(self, wu: float, wv: float) -> tuple[np.ndarray, np.ndarray]:
        """w_u H_u + w_v H_v and w_u g_u + w_v g_v (cached by the weights)."""
        key = (wu, wv)
        if key not in self._weighted:
            if len(self._weighted) > 8:
                self._weighted.clear()
            self._weighted[key] = (np.ascontiguousarray(wu * self.H[0] + wv * self.H[1]),
                                   np.ascontiguousarray(wu * self.g[0] + wv * self.g[1]))
        return self._weighted[key]

    def _quadratic(self, P: np.ndarray, H: np.ndarray, g: np.ndarray) -> np.ndarray:
        """z^T H z - 2 g^T z for the states z of each row of P (``op.rows``; one form, or stacked)."""
        single = np.ndim(g) == 1
        H = np.ascontiguousarray(H[None] if single else H)
        g = np.ascontiguousarray(g[None] if single else g)
        out = self.op.kernels.quadratic_batch(P, H, g)
        return out[:, 0] if single else out

    def direct(self, theta: Theta) -> tuple[float, float]:
        """The two sums over the predicted entries (no projection)."""
        # the projected forms extend past the box as they are; so does this exact twin
        pred = self.op.predict(np.asarray(theta, dtype=float), extrapolate=True)
        pu, pv = np.asarray(pred.displacement).ravel(), np.asarray(pred.velocity).ravel()
        au, av = self.rows[0] @ pu, self.rows[1] @ pv
        if self.error is None:
            ru, rv = self.y[0] - au, self.y[1] - av
        else:
            e = self.error
            ru, rv = (e.whiten(m, y - e.shift(m) - e.correct(m, a, pu, pv)) if len(y) else y
                      for m, y, a in zip(("displacement", "velocity"), self.y, (au, av),
                                         strict=True))
        return float(ru @ ru), float(rv @ rv)

    def sum(self, theta: Theta) -> tuple[float, float]:
        """||y_u - a_u||^2 and ||y_v - a_v||^2 at one theta."""
        z = self.op.states(theta).T.ravel()
        su = self.c[0] - 2 * self.g[0] @ z + z @ self.H[0] @ z
        sv = self.c[1] - 2 * self.g[1] @ z + z @ self.H[1] @ z
        if su < CANCELLATION * self.c[0] or sv < CANCELLATION * self.c[1]:
            return self.direct(theta)
        return float(su), float(sv)

    def sums(self, thetas: ArrayLike, checked: bool = False) -> np.ndarray:
        """Both sums for each row of ``thetas``: shape (n, 2), one states computation per row.

        ``checked``: ``thetas`` is an array that :func:`theta_rows` returned.
        """
        P = self.op.rows(thetas, checked)  # checked, once
        out = self._quadratic(P, self.H, self.g) + self.c
        cu, cv = self.c
        small = np.flatnonzero((out[:, 0] < CANCELLATION * cu) | (out[:, 1] < CANCELLATION * cv))
        if len(small):
            T = theta_rows(thetas, self.op.parameters)
            for i in small:
                out[i] = self.direct(T[i])
        return out

    def weighted(self, thetas: ArrayLike, weights: tuple[float, float],
                 checked: bool = False) -> np.ndarray:
        """w_u ||y_u - a_u||^2 + w_v ||y_v - a_v||^2 for the rows of ``thetas`` (as in ``sums``)."""
        P = self.op.rows(thetas, checked)  # checked, once
        wu, wv = (float(w) for w in weights)
        total = wu * self.c[0] + wv * self.c[1]
        out = self._quadratic(P, *self._form(wu, wv)) + total
        small = np.flatnonzero(out < CANCELLATION * total)
        if len(small):
            T = theta_rows(thetas, self.op.parameters)
            for i in small:
                su, sv = self.direct(T[i])
                out[i] = wu * su + wv * sv
        return out


def _state_maps(op: ReducedOperator, Su, Sv) -> tuple[np.ndarray, np.ndarray]:
    """Rows Su, Sv of the dense predictions as maps of the stacked states z (wall part).

    The compressed maps of ``predict`` (C = left @ right), so that the misfit is
    predict's: entry (c, j) of the displacement is sum_s coef[s, j] (C z_s)[c], and the
    velocity's sums the same over the stacked maps (its base flow v0 w^T left out).
    """
    p, ns, r = len(op.times), op.disp_coef.shape[0], op.size
    disp, vel = op.output_maps()
    Phi_u = np.hstack([(_scaled(Su, op.disp_coef[s], p) @ disp.left) @ disp.right
                       for s in range(ns)]) if ns else np.zeros((Su.shape[0], 0))
    Phi_v = np.zeros((Sv.shape[0], ns * r))
    if op.n_velocity and Sv.shape[0]:
        for m in range(len(op.M)):
            right = vel.right[:, m * r:(m + 1) * r]
            for s in range(ns):
                Phi_v[:, s * r:(s + 1) * r] += (_scaled(Sv, op.vel_coef[m, s], p)
                                                @ vel.left) @ right
    return Phi_u, Phi_v


def _scaled(S: sp.csr_matrix, coef: np.ndarray, p: int) -> sp.csr_matrix:
    """S acting on a (rows, p) prediction as ``sum_j coef[j] column j``: (K, rows) matrix.

    Column (c, j) of S (flattened c p + j) becomes column c with its value times coef[j].
    """
    S = S.tocoo()
    out = sp.csr_matrix((S.data * coef[S.col % p], (S.row, S.col // p)),
                        shape=(S.shape[0], S.shape[1] // p))
    out.sum_duplicates()
    return out
