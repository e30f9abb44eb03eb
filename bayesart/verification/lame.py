"""Closed-form solutions used to check the finite element models."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["lame_layered_displacement"]


def lame_layered_displacement(
    r: np.ndarray | float,
    radii: Sequence[float],
    shear_moduli: Sequence[float],
    poisson_ratios: Sequence[float] | float,
    pressure: float,
) -> np.ndarray:
    r"""Radial displacement of a layered thick-walled tube under inner pressure (plane strain).

    Each layer i (radii[i] < r < radii[i+1]) is linear isotropic with shear
    modulus G_i and Poisson ratio nu_i; the inner surface carries the
    pressure, the outer surface is free, and the axial strain is zero
    (sliding ends). In each layer u = A_i r + B_i / r. When every layer is
    incompressible (nu = 0.5), u = C / r with

        C = p / (2 sum_i G_i (r_i^-2 - r_{i+1}^-2)).

    Parameters
    ----------
    r : float or ndarray
        Radii at which to evaluate, inside [radii[0], radii[-1]].
    radii : sequence of float
        Inner radius, interfaces, outer radius (increasing), m.
    shear_moduli : sequence of float
        G of each layer, Pa.
    poisson_ratios : float or sequence of float
        nu of each layer, in (0, 0.5].
    pressure : float
        Inner pressure, Pa.

    Returns
    -------
    ndarray
        u_r at ``r``, m.
    """
    radii = np.asarray(radii, dtype=float)
    G = np.asarray(shear_moduli, dtype=float)
    n = len(G)
    nu = np.broadcast_to(np.asarray(poisson_ratios, dtype=float), (n,))
    if len(radii) != n + 1 or np.any(np.diff(radii) <= 0):
        raise ValueError(f"`radii` must be {n + 1} increasing values, but got {radii.tolist()}")
    r = np.asarray(r, dtype=float)
    layer = np.clip(np.searchsorted(radii, r, side="right") - 1, 0, n - 1)
    if np.all(nu == 0.5):
        C = pressure / (2.0 * np.sum(G * (radii[:-1] ** -2 - radii[1:] ** -2)))
        return C / r
    # sigma_rr = 2 (lambda + G) A - 2 G B / r^2 ; incompressible layers use (A = 0, B, p_h)
    lam = np.where(nu < 0.5, 2 * G * nu / np.maximum(1 - 2 * nu, 1e-300), 0.0)
    M = np.zeros((2 * n, 2 * n))
    rhs = np.zeros(2 * n)

    def stress_row(i: int, rr: float) -> np.ndarray:
        row = np.zeros(2 * n)
        if nu[i] < 0.5:
            row[2 * i] = 2 * (lam[i] + G[i])
        else:  # A_i is the hydrostatic pressure: sigma_rr = -p_h - 2 G B / r^2
            row[2 * i] = -1.0
        row[2 * i + 1] = -2 * G[i] / rr**2
        return row

    def disp_row(i: int, rr: float) -> np.ndarray:
        row = np.zeros(2 * n)
        row[2 * i] = rr if nu[i] < 0.5 else 0.0
        row[2 * i + 1] = 1.0 / rr
        return row

    M[0], rhs[0] = stress_row(0, radii[0]), -pressure
    for i in range(n - 1):
        rr = radii[i + 1]
        M[1 + 2 * i] = disp_row(i, rr) - disp_row(i + 1, rr)
        M[2 + 2 * i] = stress_row(i, rr) - stress_row(i + 1, rr)
    M[-1] = stress_row(n - 1, radii[-1])
    coef = np.linalg.solve(M, rhs)
    A, B = coef[0::2], coef[1::2]
    A = np.where(nu < 0.5, A, 0.0)
    return A[layer] * r + B[layer] / r
