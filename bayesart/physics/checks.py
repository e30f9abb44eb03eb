"""Range checks of the solid model: small strain, and a stiffening the mesh can resolve.

Both are warnings, not errors: the numbers computed are the model's, but the
model (or its mesh) is outside the range where they describe the artery.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["SMALL_STRAIN_LIMIT", "Resolution", "SmallStrainWarning", "UnderResolvedWarning",
           "check_small_strain", "local_element_size", "resolution"]

SMALL_STRAIN_LIMIT = 0.05
"""Largest wall strain (|u| / lumen radius) at which the linearized model is trusted."""


class SmallStrainWarning(UserWarning):
    """The small-strain (linear) solid is used beyond its range."""


class UnderResolvedWarning(UserWarning):
    """The stiffening exp(-alpha d^2) is narrower than the mesh near its centre."""


def check_small_strain(strain: float, limit: float = SMALL_STRAIN_LIMIT,
                       stacklevel: int = 2) -> bool:
    """Warn when ``strain`` (|u| / lumen radius at the peak pressure) exceeds ``limit``.

    Returns
    -------
    bool
        True when the strain is within the range of the linear model.
    """
    if not math.isfinite(strain) or strain > limit:
        warnings.warn(
            f"the wall strain reaches {strain:.3g} at the peak pressure, beyond the "
            f"{limit:g} up to which the small-strain (linear) model holds: the linear model "
            "is out of its range here; use the finite-strain solver "
            "`bayesart.verification.finite_strain.solve_finite_strain`",
            SmallStrainWarning, stacklevel=stacklevel + 1)
        return False
    return True


def local_element_size(points: np.ndarray, elements: np.ndarray, center: np.ndarray,
                       radius: float) -> float:
    """Median longest edge of the tetrahedra within ``radius`` of ``center``.

    The nearest tetrahedron when none is that close; in the units of ``points``.

    Parameters
    ----------
    points : ndarray, shape (3, n_points)
    elements : ndarray, shape (>= 4, n_elements)
        Vertex indices in the first four rows.
    center : ndarray, shape (3,)
    radius : float
    """
    v = points[:, elements[:4]]  # (3, 4, E)
    edges = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    h = np.max([np.linalg.norm(v[:, i] - v[:, j], axis=0) for i, j in edges], axis=0)
    dist = np.linalg.norm(v.mean(axis=1) - np.asarray(center, dtype=float)[:, None], axis=0)
    near = dist <= radius + h
    if not np.any(near):
        near = dist == dist.min()
    return float(np.median(h[near]))


@dataclass(frozen=True)
class Resolution:
    """How well the mesh resolves exp(-alpha d^2) around its centre.

    Attributes
    ----------
    radius : float
        1 / sqrt(alpha), where the stiffening has fallen to 1/e, m (inf for alpha = 0).
    element_size : float
        Median longest edge of the elements within that radius of the centre, m.
    resolved : bool
        Whether element_size <= 2 radius: quadratic elements, each sampled by
        its quadrature points about every half edge, then see the feature.
    suggested_size : float
        An element size that resolves it (2 radius), m.
    """

    radius: float
    element_size: float
    resolved: bool
    suggested_size: float


def resolution(points: np.ndarray, elements: np.ndarray, center, alpha: float,
               unit: float = 1.0, warn: bool = True, stacklevel: int = 2) -> Resolution:
    """Check that the mesh resolves the stiffening exp(-alpha |x - center|^2).

    Parameters
    ----------
    points, elements : ndarray
        The solid mesh (SI coordinates; vertex indices in the first four rows).
    center : array_like
        Centre of the stiffening, m.
    alpha : float
        Decay constant, m^-2 (0: homogeneous, nothing to resolve).
    unit : float
        Length unit of the scene, m, for the message.
    warn : bool
        Issue an :class:`UnderResolvedWarning` when it is not resolved.
    """
    if not (math.isfinite(alpha) and alpha >= 0):
        raise ValueError(f"`alpha` must be finite and >= 0, but got {alpha}")
    radius = math.inf if alpha == 0 else 1.0 / math.sqrt(alpha)
    if radius == math.inf:
        return Resolution(radius, math.nan, True, math.inf)
    h = local_element_size(points, elements, np.asarray(center, dtype=float), radius)
    out = Resolution(radius, h, h <= 2.0 * radius, 2.0 * radius)
    if warn and not out.resolved:
        warnings.warn(
            f"the stiffening exp(-alpha d^2) with alpha = {alpha * unit**2:.4g} per "
            f"length_unit^2 falls to 1/e within {radius / unit:.3g} length units of its centre, "
            f"narrower than the elements there ({h / unit:.3g}): it is under-resolved; set "
            f"`mesh.refine_size` <= {out.suggested_size / unit:.3g} and `mesh.refine_radius` >= "
            f"{3 * radius / unit:.3g} to resolve it",
            UnderResolvedWarning, stacklevel=stacklevel + 1)
    return out
