r"""One dataset's Gaussian misfit as quadratic forms in the reduced states.

The predictions are linear in the reduced states z(theta) (all states and times
stacked), y_hat = C z + v0 w^T, so each modality's sum of squares is

    ||y - y_hat||^2 = ||y - v0 w^T||^2 - 2 g.z + z.H z,

with H and g projected once per dataset: each misfit then costs O(r^2), whatever
the number of points. This is the reduced operator's
:class:`~bayesart.operators.protocol.Projection`; :class:`~bayesart.likelihood.GaussianMisfit`
uses it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from ..measure.measurements import Measurements
from ..operators.protocol import Theta, theta_rows

if TYPE_CHECKING:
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

    def __init__(self, op: ReducedOperator, data: Measurements):
        p = len(op.times)
        yu = np.asarray(data.displacement, dtype=float).reshape(-1, p)
        yv = np.asarray(data.velocity, dtype=float).reshape(-1, p)
        if yu.shape != (3 * op.n_displacement, p) or yv.shape != (3 * op.n_velocity, p):
            raise ValueError(
                f"`data` must hold displacement ({op.n_displacement}, 3, {p}) and velocity "
                f"({op.n_velocity}, 3, {p}), but got {np.shape(data.displacement)} and "
                f"{np.shape(data.velocity)}")
        self.op, self.data = op, data
        ns, r = op.disp_coef.shape[0], op.size
        # the compressed maps of `predict` (C = left @ right), so that the misfit is predict's
        disp, vel = op.output_maps()
        # displacement: y_j ~ sum_s coef[s, j] C z_s
        CtC = disp.right.T @ (disp.left.T @ disp.left) @ disp.right
        Hu = np.kron(op.disp_coef @ op.disp_coef.T, CtC)
        gu = ((disp.right.T @ (disp.left.T @ yu)) @ op.disp_coef.T).T.ravel()  # state-major
        cu = float(np.sum(yu**2))
        Hv = np.zeros((ns * r, ns * r))
        gv = np.zeros(ns * r)
        cv = 0.0
        if op.n_velocity:
            yv = yv - np.outer(op.v0, op.basis.w)
            cv = float(np.sum(yv**2))
            G = vel.left.T @ vel.left
            blocks = [vel.right[:, m * r:(m + 1) * r] for m in range(len(op.M))]
            for m, Pm in enumerate(blocks):
                gv += ((Pm.T @ (vel.left.T @ yv)) @ op.vel_coef[m].T).T.ravel()
                for m2, Pm2 in enumerate(blocks):
                    cross = op.vel_coef[m] @ op.vel_coef[m2].T  # (ns, ns)
                    Hv += np.kron(cross, Pm.T @ G @ Pm2)
        self.H = np.ascontiguousarray(np.stack([Hu, Hv]))
        self.g = np.ascontiguousarray(np.stack([gu, gv]))
        self.c = np.array([cu, cv])
        self.n = {"displacement": yu.size, "velocity": yv.size}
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

    def _quadratic(self, T: np.ndarray, H: np.ndarray, g: np.ndarray) -> np.ndarray:
        """z^T H z - 2 g^T z for the states z of each row of T (one form, or stacked)."""
        single = np.ndim(g) == 1
        H = np.ascontiguousarray(H[None] if single else H)
        g = np.ascontiguousarray(g[None] if single else g)
        out = self.op.kernels.quadratic_batch(*self.op.columns(T), H, g)
        return out[:, 0] if single else out

    def direct(self, theta: Theta) -> tuple[float, float]:
        """The two sums over the predicted entries (no projection)."""
        pred = self.op.predict(np.asarray(theta, dtype=float))
        ru = np.asarray(self.data.displacement) - pred.displacement
        rv = np.asarray(self.data.velocity) - pred.velocity
        return float(np.sum(ru**2)), float(np.sum(rv**2))

    def sum(self, theta: Theta) -> tuple[float, float]:
        """||y_u - a_u||^2 and ||y_v - a_v||^2 at one theta."""
        z = self.op.states(theta).T.ravel()
        su = self.c[0] - 2 * self.g[0] @ z + z @ self.H[0] @ z
        sv = self.c[1] - 2 * self.g[1] @ z + z @ self.H[1] @ z
        if su < CANCELLATION * self.c[0] or sv < CANCELLATION * self.c[1]:
            return self.direct(theta)
        return float(su), float(sv)

    def sums(self, thetas: ArrayLike) -> np.ndarray:
        """Both sums for each row of ``thetas``: shape (n, 2), one states computation per row."""
        T = theta_rows(thetas, self.op.parameters)
        out = self._quadratic(T, self.H, self.g) + self.c
        cu, cv = self.c
        small = np.flatnonzero((out[:, 0] < CANCELLATION * cu) | (out[:, 1] < CANCELLATION * cv))
        for i in small:
            out[i] = self.direct(T[i])
        return out

    def weighted(self, thetas: ArrayLike, weights: tuple[float, float]) -> np.ndarray:
        """w_u ||y_u - a_u||^2 + w_v ||y_v - a_v||^2 for the rows of ``thetas``."""
        T = theta_rows(thetas, self.op.parameters)
        wu, wv = (float(w) for w in weights)
        total = wu * self.c[0] + wv * self.c[1]
        out = self._quadratic(T, *self._form(wu, wv)) + total
        for i in np.flatnonzero(out < CANCELLATION * total):
            su, sv = self.direct(T[i])
            out[i] = wu * su + wv * sv
        return out
