"""What a forward operator is: the protocol, its capabilities, and one rule for theta.

Every forward operator (the full-order FSI model, the reduced operator, the linear
operator of the verification code) maps the free parameters theta to predicted
:class:`~bayesart.operators.Measurements`. What varies between them is expressed
as small protocols that code checks with ``isinstance``:

- :class:`ForwardOperator`: ``parameters``, ``times``, the points, ``predict``;
- :class:`HasJacobian`: ``jacobian(theta)``, the derivatives of the predictions;
- :class:`HasBox`: ``box``, the bounds an operator was built (and checked) for;
- :class:`Projecting`: ``project(data)``, the Gaussian misfit of one dataset in
  the operator's own coordinates (:class:`Projection`), so that a misfit costs
  less than a prediction.

Theta is one thing everywhere: the free values in the order of ``parameters``
(an array), or a mapping of them, in the units of
:mod:`bayesart.scene.parameters` (G_s in Pa, alpha per length_unit^2, z0 in
length_unit, phi0 in rad; the scene's unit, mm for the default scenes).
:func:`parse_theta` and :func:`theta_rows` hold the one validation rule. Results give
theta back the one way, as a mapping by name that every operator accepts:
``Estimate.theta``, ``Laplace.theta`` (its mode), ``Posterior.mean``,
``GridPosterior.mean``; their arrays (``Estimate.x``, ``Laplace.mode``) are in the
order of ``parameters``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from ..measure.measurements import Measurements
from ..measure.observation import Observation
from ..scene.parameters import (
    DEFAULT_PARAMETERS,
    PARAMETERS,
    PERIODIC,
    check_parameter,
    in_domain,
)

__all__ = ["DEFAULT_PARAMETERS", "PARAMETERS", "ForwardOperator", "HasBox", "HasJacobian",
           "Projecting", "Projection", "Theta", "Tiled", "check_box", "check_inside",
           "outside_box", "parse_theta", "theta_array", "theta_rows", "wrap_periodic"]

type Theta = ArrayLike | Mapping[str, float]
"""The free parameters: values in the order of ``parameters``, or a mapping of them."""

@runtime_checkable
class ForwardOperator(Protocol):
    """Free parameters -> predicted displacement and velocity at the measurement points.

    Attributes
    ----------
    parameters : tuple of str
        The free parameters, a subset of :data:`PARAMETERS`, in theta's order.
    times : ndarray, shape (p,)
        The time instants predicted, s.
    displacement_points, velocity_points : ndarray, shape (n, 3)
        The measurement points, m.
    """

    parameters: tuple[str, ...]
    times: np.ndarray
    displacement_points: np.ndarray
    velocity_points: np.ndarray

    def predict(self, theta: Theta) -> Measurements:
        """Predicted measurements at ``theta`` (SI)."""


@runtime_checkable
class HasJacobian(Protocol):
    """An operator that differentiates its predictions."""

    def jacobian(self, theta: Theta) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of displacement (n_u, 3, p, k) and velocity (n_v, 3, p, k) in theta."""


@runtime_checkable
class HasBox(Protocol):
    """An operator built for (and checked over) a box of the free parameters."""

    box: Mapping[str, tuple[float, float]]


@runtime_checkable
class Tiled(Protocol):
    """An operator made of pieces, each serving the thetas of its own part of the box.

    Across a piece's edge its predictions jump (by the pieces' approximation errors);
    each piece extends smoothly a little past its own part.
    """

    tiles: Sequence[ForwardOperator]

    def tile_of(self, thetas: ArrayLike) -> np.ndarray:
        """The index of the piece that serves each row of ``thetas``."""


@runtime_checkable
class Projection(Protocol):
    """The Gaussian misfit of one dataset, in an operator's own coordinates.

    ``sums`` returns ||y_u - a_u(theta)||^2 and ||y_v - a_v(theta)||^2 for each row of
    theta, ``weighted`` their combination w_u S_u + w_v S_v, ``sum`` the pair at one
    theta. The arithmetic may differ from summing the residuals (a quadratic form in
    reduced states, say); it must agree with it to rounding.
    """

    def sum(self, theta: Theta) -> tuple[float, float]:
        """The two sums of squares at one theta."""

    def sums(self, thetas: ArrayLike) -> np.ndarray:
        """The two sums for each row of ``thetas``, shape (n, 2)."""

    def weighted(self, thetas: ArrayLike, weights: tuple[float, float]) -> np.ndarray:
        """w_u S_u + w_v S_v for each row of ``thetas``, shape (n,)."""


@runtime_checkable
class Projecting(Protocol):
    """An operator that projects a dataset's misfit into its own coordinates."""

    def project(self, data: Observation | Measurements, error=None) -> Projection:
        """The :class:`Projection` of ``data``'s misfit (with an approximation error's rows)."""


def parse_theta(theta: Theta, parameters: Sequence[str], fixed: Mapping[str, float]
                ) -> dict[str, float]:
    """Every parameter's value (:data:`PARAMETERS`) from a mapping or an array of free values.

    Parameters
    ----------
    theta : array_like or mapping
        The free values in the order of ``parameters``, or a mapping of some of them.
    parameters : sequence of str
        The free parameters.
    fixed : mapping
        The values of the parameters that are not given (the scene's:
        :func:`~bayesart.scene.parameters.scene_parameters`).

    Raises
    ------
    ValueError
        Naming the parameter, for a wrong shape, name or value.
    """
    parameters = tuple(parameters)
    if isinstance(theta, Mapping):
        values = {k: float(theta[k]) for k in theta}
        extra = sorted(set(values) - set(parameters))
        if extra:
            raise ValueError(f"`theta` has {extra[0]!r}, which is not a free parameter "
                             f"(free: {parameters})")
    else:
        arr = np.atleast_1d(np.asarray(theta, dtype=float))
        if arr.shape != (len(parameters),):
            raise ValueError(f"`theta` must hold {len(parameters)} values "
                             f"{parameters}, but got shape {arr.shape}")
        values = dict(zip(parameters, arr.tolist(), strict=True))
    for k, v in values.items():
        check_parameter(k, v)
    return {p: values.get(p, fixed[p]) for p in PARAMETERS}


def theta_array(theta: Theta, parameters: Sequence[str]) -> np.ndarray:
    """The free values of ``theta`` as an array in the order of ``parameters``.

    A mapping must give every free parameter (and nothing else); values are not
    checked here (:func:`parse_theta` does that where theta is used).
    """
    if isinstance(theta, Mapping):
        missing = [p for p in parameters if p not in theta]
        extra = sorted(set(theta) - set(parameters))
        if missing or extra:
            raise ValueError(f"`theta` must give the free parameters {tuple(parameters)}, but "
                             f"got {sorted(theta)}")
        return np.array([float(theta[p]) for p in parameters])
    return np.asarray(theta, dtype=float)


def theta_rows(thetas: ArrayLike, parameters: Sequence[str]) -> np.ndarray:
    """Rows of free values, shape (n, k), checked by the rule of :func:`parse_theta`."""
    T = np.atleast_2d(np.asarray(thetas, dtype=float))
    k = len(parameters)
    if T.ndim != 2 or T.shape[1] != k:
        raise ValueError(f"`thetas` must have shape (n, {k}), but got {np.shape(thetas)}")
    low, high = _domain(tuple(parameters))
    if np.all((T >= low) & (T <= high)):  # every row in the domain: one pass (NaN fails it)
        return T
    for i, name in enumerate(parameters):
        v = T[:, i]
        known = name in PARAMETERS  # an operator of the verification code has its own names
        bad = ~in_domain(name, v) if known else ~np.isfinite(v)
        if np.any(bad):
            row = int(np.argmax(bad))
            if not known:
                raise ValueError(f"`theta[{name!r}]` must be finite, but row {row} got {v[row]}")
            check_parameter(name, float(v[row]), f"row {row} ")
    return T


@functools.cache
def _domain(parameters: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Closed bounds of each parameter's domain (:func:`in_domain`) as float64 arrays.

    Finite means within +-the largest float; a modulus > 0 means >= the smallest one.
    """
    big, tiny = np.finfo(float).max, np.nextafter(0.0, 1.0)
    low = [tiny if k in ("G_s", "G_0") else 0.0 if k in ("alpha", "r0") else -big
           for k in parameters]
    return np.array(low), np.full(len(parameters), big)


def wrap_periodic(T: np.ndarray, parameters: Sequence[str],
                  box: Mapping[str, Sequence[float]]) -> np.ndarray:
    """Rows ``T`` with each angle (phi0) moved by whole turns to lie nearest its box's centre.

    phi0 and phi0 + 2 pi are the same centre: a box's angle window reads each at the
    turn that is closest to it (inside the box when the angle is). Other columns are
    returned as they are; ``T`` is not changed.
    """
    cols = [j for j, k in enumerate(parameters) if k in PERIODIC and k in box]
    if not cols:
        return T
    T = np.array(T, dtype=float, copy=True)
    for j in cols:
        lo, hi = (float(x) for x in box[parameters[j]])
        c = 0.5 * (lo + hi)
        d = T[..., j] - c
        far = np.abs(d) > np.pi  # only those: an angle within half a turn keeps its bits
        T[..., j] = np.where(far, c + np.mod(d + np.pi, 2 * np.pi) - np.pi, T[..., j])
    return T


def outside_box(T: np.ndarray, parameters: Sequence[str], box: Mapping[str, Sequence[float]]
                ) -> str | None:
    """The first value of rows ``T`` (free values, (n, k) or (k,)) outside ``box``, or None.

    Said as "`theta['k']` = v lies outside [lo, hi]" for an error message. Only the
    parameters ``box`` has are checked. An angle is read at the turn nearest the box
    (:func:`wrap_periodic`); a bound holds to 1e-12 of the box's scale (the round-off of
    a point computed on the edge), and a value that is not finite is outside every box.
    """
    T = np.atleast_2d(wrap_periodic(np.asarray(T, dtype=float), parameters, box))
    for j, k in enumerate(parameters):
        if k not in box:
            continue
        lo, hi = (float(x) for x in box[k])
        slack = 1e-12 * max(abs(lo), abs(hi), hi - lo)
        col = T[:, j]
        bad = ~((col >= lo - slack) & (col <= hi + slack))
        if bad.any():
            return f"`theta[{k!r}]` = {float(col[np.argmax(bad)]):.6g} lies outside " \
                   f"[{lo:.6g}, {hi:.6g}]"
    return None


def check_inside(T: np.ndarray, parameters: Sequence[str],
                 box: Mapping[str, Sequence[float]], what: str = "this operator") -> None:
    """Refuse rows ``T`` with a value outside ``box`` (:func:`outside_box`), by name."""
    if (where := outside_box(T, parameters, box)) is not None:
        raise ValueError(f"{where}, the box {what} was built on: its prediction there is an "
                         "extrapolation that no error bound covers (pass `extrapolate=True` "
                         "to have it anyway)")


def check_box(parameters: Sequence[str], box: Mapping[str, Sequence[float]]
              ) -> dict[str, tuple[float, float]]:
    """Finite bounds low < high for each of ``parameters``, as floats.

    The moduli and alpha need 0 < low (their boxes are sampled in log coordinates),
    z0 and r0 need 0 <= low, and an angle's box spans at most one turn (2 pi).
    """
    out = {}
    for k in parameters:
        if k not in box:
            raise ValueError(f"`box` needs bounds for {k!r}, but has {sorted(box)}")
        lo, hi = (float(x) for x in box[k])
        if k in PERIODIC:
            ok, rule = lo < hi <= lo + 2 * np.pi, "low < high <= low + 2 pi"
        elif k in ("z0", "r0"):
            ok, rule = 0 <= lo < hi, "0 <= low < high < inf"
        else:
            ok, rule = 0 < lo < hi, "0 < low < high < inf"
        if not (np.isfinite(lo) and np.isfinite(hi) and ok):
            raise ValueError(f"`box[{k!r}]` must be {rule}, but got {box[k]}")
        out[k] = (lo, hi)
    return out
