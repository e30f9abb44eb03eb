"""The a-posteriori error bound (energy) and error estimators (outputs) of the reduced operator."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..operators.protocol import Theta, outside_box
from .coefficients import SPOT_PARAMETERS

if TYPE_CHECKING:
    from .operator import ReducedOperator

__all__ = ["ErrorBound", "energy_bounds", "error_bound"]


@dataclass(frozen=True)
class ErrorBound:
    """A-posteriori error bound (energy) and estimates (outputs) of one reduced evaluation.

    What is rigorous and what is estimated:

    - the energy error of the unit-load state ``a`` is bounded by the residual's dual
      norm (exact, from the Gram matrix of its affine pieces) and the coercivity lower
      bound min(1, G_s / G_ref, G_0 / G_ref), G_ref the wall's reference modulus, plus
      the EIM error of the field. That term is the EIM's largest error over check
      points of the trained box of the spot's shape and centre (2001 along alpha alone,
      512 with the centre free), not its supremum over the box, so the energy bound is
      rigorous only with the field fixed (G_s or G_0 alone free: one exact term), and
      otherwise as far as those points find the box's worst case (outside the box
      :meth:`ReducedOperator.error_bound` refuses);
    - the correction states add gamma times that error, with gamma from 15 power
      iterations (a Ritz value: it converges from below), an estimate;
    - the output errors multiply by the norms of the output maps: sigma_u from a
      Lanczos Ritz value (from below), the mesh-derivative velocity map's norm from
      the largest ratio seen on the basis vectors, the viscous correction's norm ten
      times the largest value seen. So ``displacement`` and ``velocity`` are error
      *estimators*, checked against the full-order operator (``bayesart bench``:
      ``error_bound_min_ratio``), not certificates.

    Attributes
    ----------
    displacement, velocity : float
        Estimates of ||y_full - y_reduced|| / ||y_reduced|| of the displacement and
        the velocity at the points (all times; velocity 0 without points).
    energy : float
        Rigorous bound on the energy-norm error of the unit-load displacement ``a``,
        relative to its norm.
    coercivity : float
        The coercivity lower bound min_x G(x; theta) / G_ref(x) used.
    estimated : tuple of str
        The ingredients that are estimates, not bounds.
    """

    displacement: float
    velocity: float
    energy: float
    coercivity: float
    estimated: tuple[str, ...] = ("sigma_u (Lanczos)", "gamma (power iteration)",
                                  "sigma_v of the mesh derivative (ratio on the basis)",
                                  "viscous correction norm (10 x largest seen)")


def error_bound(op: ReducedOperator, theta: Theta) -> ErrorBound:
    """A-posteriori bound and estimates of the reduced prediction (see :class:`ErrorBound`).

    The energy error of each state is bounded by its residual's dual norm
    (from the precomputed Gram matrix of the residual's affine pieces),
    plus the EIM error of the field, over the coercivity lower bound
    min(1, G_s / G_0); errors of the correction states add the propagated
    error of ``a``. The output bounds multiply by the norms of the output
    maps.
    """
    if not np.isfinite(op.basis.sigma_u):
        raise ValueError("this operator observes displacement points it was not built for "
                         "(`at_displacement_points`): its error bound is not certified")
    if not np.isfinite(op.basis.eim_error):
        raise ValueError("this operator keeps fewer EIM terms than were built "
                         "(`truncated`): its error bound is not certified")
    values = np.atleast_1d(np.asarray(
        [theta[k] for k in op.parameters] if isinstance(theta, Mapping) else theta, dtype=float))
    spot = {k: op.box[k] for k in SPOT_PARAMETERS if k in op.parameters}
    if (where := outside_box(values, op.parameters, spot)) is not None:
        # the EIM error is known over the trained box only
        raise ValueError(f"{where}, the range the EIM of this operator was trained on: no "
                         "error bound there")
    c, p = op.coefficients(theta)
    G_s, G_0 = p[0], p[5]
    Z = op.states(theta)
    r, ns = Z.shape
    gram = op.basis.gram
    Q = 1 + len(c)
    cq = np.concatenate([[1.0], c])
    beta = min(1.0, G_s / op.G_0, G_0 / op.G_0)
    eim = abs(G_s - G_0) / op.G_0 * op.basis.eim_error
    gamma = op.basis.gamma

    def residual_norm(wvec):
        return np.sqrt(max(float(wvec @ gram @ wvec), 0.0))

    n = gram.shape[0]
    w = np.zeros(n)
    w[0] = 1.0
    w[1:1 + Q * r] = -np.outer(cq, Z[:, 0]).ravel()
    delta = [(residual_norm(w) + eim * np.linalg.norm(Z[:, 0])) / beta]
    for i in range(ns - 1):
        w = np.zeros(n)
        w[1:1 + Q * r] = -np.outer(cq, Z[:, i + 1]).ravel()
        start = 1 + Q * r + i * r
        w[start:start + r] = Z[:, 0]
        delta.append((residual_norm(w) + eim * np.linalg.norm(Z[:, i + 1])
                      + gamma[i] * delta[0]) / beta)
    delta = np.array(delta)
    disp, vel = op.outputs(Z)
    disp_map, vel_map = op.output_maps()
    Ru, Uu, R, Uk = disp_map.R, disp_map.U, vel_map.R, vel_map.U
    eu = op.basis.sigma_u * np.abs(op.disp_coef).T @ delta  # per time
    RY = Ru @ (Z @ op.disp_coef)  # plus the compression's truncation, exactly
    eu = eu + np.linalg.norm(RY - Uu @ (Uu.T @ RY), axis=0)
    rel_u = float(np.linalg.norm(eu) / np.linalg.norm(disp)) if disp.size else 0.0
    rel_v = 0.0
    if op.n_velocity:
        sig = op.basis.sigma_v
        ev = sum(sig[m] * np.abs(op.vel_coef[m]).T @ delta for m in range(len(op.M)))
        if len(R):  # plus the compression's truncation, exactly
            RW = R @ op.stacked_states(Z)
            ev = ev + np.linalg.norm(RW - Uk @ (Uk.T @ RW), axis=0)
        rel_v = float(np.linalg.norm(ev) / np.linalg.norm(vel))
    return ErrorBound(displacement=rel_u, velocity=rel_v,
                      energy=float(delta[0] / np.linalg.norm(Z[:, 0])), coercivity=beta)


def energy_bounds(arrays, C: np.ndarray, Gs: np.ndarray, G0: np.ndarray, G_ref: float,
                  eim_error: float) -> np.ndarray:
    """Bounds on the relative energy error of ``a`` at each row of coefficients ``C`` (n, Q).

    The residual's dual norm is w^T Gram w with w = [1, -c (x) a(c)] (the Gram matrix
    of [f | K_q V]), for all rows in one product; ``Gs`` and ``G0`` the rows' G_s and
    G_0, ``G_ref`` the reference wall modulus of the energy norm.
    """
    A = arrays["A_base"] + np.einsum("nq,qij->nij", C[:, 1:], arrays["A_terms"])
    a = np.linalg.solve(A, np.broadcast_to(arrays["f"], (len(C), len(arrays["f"])))[..., None]
                        )[..., 0]
    n, r = a.shape
    Q = C.shape[1]
    W = np.zeros((n, arrays["gram"].shape[0]))
    W[:, 0] = 1.0
    W[:, 1:1 + Q * r] = -(C[:, :, None] * a[:, None, :]).reshape(n, Q * r)
    res2 = np.maximum(np.einsum("ni,ni->n", W @ arrays["gram"], W), 0.0)
    beta = np.minimum(1.0, np.minimum(Gs, G0) / G_ref)
    norm = np.linalg.norm(a, axis=1)
    return (np.sqrt(res2) + np.abs(Gs - G0) / G_ref * eim_error * norm) / beta / norm
