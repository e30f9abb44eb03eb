"""The solid's system as an affine sum in the stiffness parameters' coefficients.

In the wall G = G_0 + (G_s - G_0) g(x), g = exp(-alpha |x - x0|^2); the muscle's G
is constant. With an EIM of g over the spot's free parameters (or g itself when
none is free) the stiffness is

    K(theta) = K_fixed [+ G_0 K_wall] + (G_s - G_0) sum_m e_m(theta) K_m

(:mod:`bayesart.reduced.coefficients`). The other blocks of the saddle-point
system do not depend on theta when nu = 0.5 (incompressible).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..physics.assembly import refill_numba
from ..physics.solid import SolidModel
from ..scene.parameters import PARAMETERS, centre
from .coefficients import SPOT_PARAMETERS, SpotCoefficients
from .eim import EmpiricalInterpolation, empirical_interpolation

__all__ = ["AffineSolid", "eim_check_error", "si_row", "spot_eim", "spot_samples"]

def si_row(scene, theta: Mapping[str, float] | None = None) -> np.ndarray:
    """All six parameters in SI (alpha per m^2, lengths in m), PARAMETERS order.

    ``theta`` (scene units) overrides the scene's values.
    """
    p = {**scene.parameter_values, **(theta or {})}
    u = scene.unit
    scale = {"alpha": 1 / u**2, "z0": u, "r0": u}
    return np.array([float(p[k]) * scale.get(k, 1.0) for k in PARAMETERS])


def _wall_points(solid: SolidModel) -> tuple[np.ndarray, np.ndarray]:
    """The wall's elements and their quadrature points (n, 3), m."""
    wall = solid.spaces.region.mesh.subdomains["wall"]
    x = solid.spaces.quadrature_points[:, wall]
    return wall, x.reshape(3, -1).T


def spot_samples(scene, box: Mapping[str, tuple[float, float]], n: int, seed: int
                 ) -> np.ndarray:
    """``n`` SI rows of the six parameters with the spot's free ones drawn over ``box``.

    alpha alone is log-spaced (a one-dimensional family); several are drawn from a
    scrambled Sobol sequence (alpha log-uniform, the others uniform). ``box`` holds
    the free spot parameters in scene units.
    """
    free = [k for k in SPOT_PARAMETERS if k in box]
    rows = np.tile(si_row(scene), (n, 1))
    if free == ["alpha"]:
        vals = {"alpha": np.geomspace(*box["alpha"], n)}
    else:
        from scipy.stats import qmc

        U = qmc.Sobol(len(free), seed=seed).random(n)
        vals = {}
        for j, k in enumerate(free):
            lo, hi = box[k]
            vals[k] = (np.exp(np.log(lo) + U[:, j] * np.log(hi / lo)) if k == "alpha"
                       else lo + U[:, j] * (hi - lo))
    for k, v in vals.items():
        rows[:, PARAMETERS.index(k)] = si_row(scene, {k: 1.0})[PARAMETERS.index(k)] * v
    return rows


def _fields(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """exp(-alpha |x - x0|^2) at the points ``x`` (n, 3) for each SI row: (n, n_rows)."""
    x0 = centre(rows[:, 4], rows[:, 3], rows[:, 2])  # (n_rows, 3)
    out = np.empty((len(x), len(rows)))
    for j in range(len(rows)):
        out[:, j] = np.exp(-rows[j, 1] * np.sum((x - x0[j]) ** 2, axis=1))
    return out


def spot_eim(solid: SolidModel, box: Mapping[str, tuple[float, float]], tol: float = 1e-10,
             n_train: int | None = None, seed: int = 0,
             max_terms: int = 1000) -> tuple[EmpiricalInterpolation, np.ndarray]:
    """EIM of the spot's field over the wall's quadrature points and the free spot parameters.

    Parameters
    ----------
    solid : SolidModel
    box : mapping
        Bounds (scene units) of the free spot parameters (any of alpha, z0, phi0, r0).
    tol : float
        The greedy's max-norm tolerance over the training set.
    n_train : int, optional
        Training set size: 200 log-spaced alpha when alpha alone is free, else 4096
        Sobol points.
    seed : int
        Of the Sobol sequence.

    Returns
    -------
    eim : EmpiricalInterpolation
    x : ndarray, shape (M, 3)
        The magic points, m.
    """
    free = [k for k in SPOT_PARAMETERS if k in box]
    if not free:
        raise ValueError(f"`box` names no spot parameter ({SPOT_PARAMETERS}): the field is "
                         "fixed, one exact term, no EIM")
    for k in free:
        lo, hi = box[k]
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi) or (k == "alpha" and lo <= 0):
            raise ValueError(f"`box[{k!r}]` must be finite with low < high (alpha > 0), but "
                             f"got {box[k]}")
    n = n_train or (200 if free == ["alpha"] else 4096)
    _, x = _wall_points(solid)
    rows = spot_samples(solid.scene, box, n, seed)
    eim = empirical_interpolation(_fields(x, rows), tol=tol, max_terms=max_terms)
    return eim, x[eim.points]


def eim_check_error(solid: SolidModel, eim: EmpiricalInterpolation, rows: np.ndarray) -> float:
    """The EIM's largest max-norm error of the field over the SI ``rows`` (a check set)."""
    _, x = _wall_points(solid)
    err = 0.0
    for chunk in np.array_split(np.arange(len(rows)), max(1, len(rows) // 250)):
        exact = _fields(x, rows[chunk])
        err = max(err, float(np.max(np.abs(exact - eim.approximate(exact[eim.points])))))
    return err


class AffineSolid:
    """Affine decomposition of the solid system in the free parameters.

    Parameters
    ----------
    solid : SolidModel
        Incompressible (nu = 0.5 in every layer).
    parameters : sequence of str
        The free parameters. With G_0 free the wall's unit-modulus stiffness is a term
        of its own (coefficient G_0).
    eim : EmpiricalInterpolation, optional
        Of the spot's field over its free parameters (:func:`spot_eim`), with ``x``
        the magic points (m). Without it the field is fixed at the scene's and the
        spot has a single term, exactly.
    x : ndarray, optional
        The EIM's magic points, m.

    Attributes
    ----------
    base_data : ndarray
        CSR data of K_fixed (with the saddle point's static blocks).
    reference_data : ndarray
        CSR data of the system at the reference wall modulus G_ref (the scene's G_0).
    positions : ndarray
        The positions in the CSR data that the wall's elements fill: a term is zero
        elsewhere, and is stored only there.
    terms : ndarray, shape (n_terms, len(positions))
        CSR data of the terms at ``positions``, in the order of the coefficients.
    coef : SpotCoefficients
    """

    def __init__(self, solid: SolidModel, parameters=(), eim: EmpiricalInterpolation | None = None,
                 x: np.ndarray | None = None):
        if not solid.incompressible:
            raise ValueError("the affine decomposition needs `poisson_ratio` = 0.5 in every "
                             "layer (the pressure block is not affine in G otherwise)")
        self.solid, self.eim = solid, eim
        sc = solid.scene
        self.G_ref = float(sc.config.wall.shear_modulus.G_0)
        self.row = si_row(sc)
        wall, xq = _wall_points(solid)
        shape = solid.spaces.p.dx.shape
        g0_free = "G_0" in parameters
        # G_0 in the wall (or nothing there, G_0 free), the muscle's own G
        base = solid.shear_modulus({"G_s": self.G_ref, "G_0": self.G_ref})
        if g0_free:
            base[wall] = 0.0
        self.base_data = solid.stiffness_data(base)

        wall_pattern, self.positions = solid.elasticity.restricted(wall)
        wall_shape = (len(wall), shape[1])

        def term(values, out):  # the wall's elements alone: a term is zero elsewhere
            out[:] = 0.0
            refill_numba(wall_pattern, values.reshape(wall_shape), out)

        if eim is None:
            fields = [_fields(xq, self.row[None])[:, 0]]
            self.coef = SpotCoefficients(np.ones((1, 1)), centre(*self.row[[4, 3, 2]])[None],
                                         g0_free)
        else:
            fields = list(eim.basis.T)
            self.coef = SpotCoefficients(eim.basis[eim.points], np.asarray(x, dtype=float),
                                         g0_free)
        if g0_free:
            fields = [np.ones(len(xq))] + fields
        self.terms = np.empty((len(fields), len(self.positions)))
        for k, f in enumerate(fields):
            term(f, self.terms[k])
        self.reference_data = self.base_data.copy()
        if g0_free:
            self.reference_data[self.positions] += self.G_ref * self.terms[0]

    @property
    def n_terms(self) -> int:
        """Number of theta-dependent terms."""
        return len(self.terms)

    def coefficients(self, row: np.ndarray) -> np.ndarray:
        """Coefficients of the terms at one SI row of the six parameters."""
        return self.coef.batch(np.asarray(row, dtype=float)[None])[0]

    def system_data(self, row: np.ndarray) -> np.ndarray:
        """CSR data of the saddle-point matrix at one SI row of the six parameters."""
        out = self.base_data.copy()
        out[self.positions] += self.coefficients(row) @ self.terms
        return out
