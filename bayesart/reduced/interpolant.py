"""Chebyshev interpolation of one dataset's misfit over the reduced operator's box.

For fixed data the sums of squares ``S_j(theta) = ||y_j - a_j(theta)||^2`` (one per
modality) are analytic in theta over the box the reduced operator was built for: the
reduced states solve an SPD system whose coefficients are exponentials of alpha and affine
in G_s, and the nearest singularity lies at G_s <= 0. A tensor Chebyshev series (G_s
linear, alpha in log) therefore converges geometrically, and a few dozen terms per
parameter reach rounding level. Built once per dataset from exact evaluations of the
projected misfit, it gives the likelihood of any theta in the box in about a microsecond,
independent of the basis size and of the number of measurement points.

The interpolant is checked, not trusted: :func:`interpolate_misfit` compares it with the
exact misfit at random points of the box and keeps the errors; the sampler converts them
into log-likelihood units and uses the interpolant only when they are negligible. Outside
the box the exact misfit is used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np
from scipy.fft import dct

from ..likelihood import GaussianMisfit
from ..likelihood.model_error import RowError
from ..measure.measurements import Measurements
from ..operators.protocol import ForwardOperator, HasBox

__all__ = ["MisfitInterpolant", "interpolate_misfit"]

LOG_COORDINATE = ("alpha",)  # parameters interpolated in log (decay constants span decades)


@dataclass(frozen=True)
class MisfitInterpolant:
    """Tensor Chebyshev interpolant of the sums of squares of one dataset.

    Attributes
    ----------
    parameters : tuple of str
        The free parameters, in the operator's order.
    box : dict
        Bounds of each parameter; :meth:`evaluate` returns NaN outside.
    log : tuple of bool
        Whether each parameter's coordinate is its logarithm.
    coefficients : ndarray, shape (2, n_1, n_2)
        Chebyshev coefficients of the displacement and velocity sums of squares
        (``n_2 = 1`` with one parameter).
    check_points : ndarray, shape (m, k)
        Random points of the box where the interpolant was checked.
    check_values : ndarray, shape (m, 2)
        The exact sums of squares there.
    check_error : ndarray, shape (m, 2)
        ``|interpolant - exact|`` there.
    minimum : ndarray, shape (2,)
        The smallest exact sum of squares of each modality over the interpolation
        grid and the check points (where a likelihood that divides by the sum, the
        marginal or sampled noise, is most sensitive to the interpolant's error).
    evaluations : int
        Exact misfit evaluations spent on building and checking.
    build_s : float
        Wall time of the build, s.
    backend : {"numba", "numpy"}
        How :meth:`evaluate` sums the series.
    """

    parameters: tuple[str, ...]
    box: dict[str, tuple[float, float]]
    log: tuple[bool, ...]
    coefficients: np.ndarray
    check_points: np.ndarray
    check_values: np.ndarray
    check_error: np.ndarray
    minimum: np.ndarray
    evaluations: int
    build_s: float
    backend: str = "numba"

    @property
    def degrees(self) -> tuple[int, ...]:
        """Number of Chebyshev terms kept per parameter."""
        return self.coefficients.shape[1:1 + len(self.parameters)]

    @property
    def max_relative_error(self) -> np.ndarray:
        """Largest ``|interpolant - exact| / exact`` at the check points, per modality."""
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(self.check_values > 0, self.check_error / self.check_values, 0.0)
        return rel.max(axis=0)

    def coordinates(self, T) -> np.ndarray:
        """Chebyshev coordinates in [-1, 1] of the rows of ``T``, shape (n, k)."""
        T = np.atleast_2d(np.asarray(T, dtype=float))
        if T.ndim != 2 or T.shape[1] != len(self.parameters):
            raise ValueError(f"`T` must have shape (n, {len(self.parameters)}) (columns "
                             f"{self.parameters}), but got {np.shape(T)}")
        x = np.zeros((len(T), 2))
        for i, name in enumerate(self.parameters):
            lo, hi = self.box[name]
            t = T[:, i]
            if self.log[i]:
                lo, hi = np.log(lo), np.log(hi)
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.log(t)
            x[:, i] = (2 * t - (lo + hi)) / (hi - lo)
        return x

    def inside(self, T) -> np.ndarray:
        """Whether each row of ``T`` lies in the box (boolean, shape (n,))."""
        x = self.coordinates(T)
        return np.all((x >= -1.0) & (x <= 1.0), axis=1)

    def evaluate(self, T) -> np.ndarray:
        """Interpolated sums of squares of the rows of ``T``, shape (n, 2); NaN outside the box."""
        if self.backend == "numpy":
            x = self.coordinates(T)
            ok = np.all((x >= -1.0) & (x <= 1.0), axis=1)
            out = np.full((len(x), 2), np.nan)
            out[ok] = _evaluate_numpy(self.coefficients, x[ok])
            return out
        T = np.atleast_2d(np.asarray(T, dtype=float))
        k = len(self.parameters)
        if T.ndim != 2 or T.shape[1] != k:
            self.coordinates(T)  # raises the shape error
        lo, hi, log = self._bounds
        return _series_numba(self.coefficients, np.ascontiguousarray(T), lo, hi, log)

    @cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lower and upper bounds of each coordinate (log bounds where ``log``), and ``log``."""
        log = np.array(self.log, dtype=bool)
        b = np.array([self.box[k] for k in self.parameters], dtype=float)
        b[log] = np.log(b[log])
        return np.ascontiguousarray(b[:, 0]), np.ascontiguousarray(b[:, 1]), log


def _basis(x: np.ndarray, n: int) -> np.ndarray:
    """T_0..T_{n-1} at the points x in [-1, 1], shape (len(x), n)."""
    return np.cos(np.arccos(np.clip(x, -1.0, 1.0))[:, None] * np.arange(n))


def _evaluate_numpy(coef: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The series of ``coef`` (2, n_1, n_2) at the rows of ``x`` (n, 2), shape (n, 2)."""
    _, n1, n2 = coef.shape
    T1, T2 = _basis(x[:, 0], n1), _basis(x[:, 1], n2)
    # (n, n1) @ (n1, 2 n2) -> (n, 2, n2), then the dot with T2 per row
    inner = (T1 @ coef.transpose(1, 0, 2).reshape(n1, 2 * n2)).reshape(len(x), 2, n2)
    return np.einsum("imb,ib->im", inner, T2)


@numba.njit(cache=True)
def _chebyshev_numba(T, t):
    """T[k] = T_k(t) by the three-term recurrence."""
    T[0] = 1.0
    if len(T) > 1:
        T[1] = t
    for k in range(2, len(T)):
        T[k] = 2.0 * t * T[k - 1] - T[k - 2]


@numba.njit(cache=True)
def _series_numba(coef, T, lo, hi, log):
    """:meth:`MisfitInterpolant.evaluate` in one pass, NaN outside the box.

    Coordinates, box test and the series, its basis by the three-term recurrence.
    """
    nm, n1, n2 = coef.shape
    k = T.shape[1]
    out = np.empty((T.shape[0], nm))
    T1 = np.empty(n1)
    T2 = np.empty(n2)
    x = np.zeros(2)
    for i in range(T.shape[0]):
        ok = True
        for d in range(k):
            t = T[i, d]
            if log[d]:
                t = np.log(t) if t > 0 else -np.inf
            x[d] = (2.0 * t - (lo[d] + hi[d])) / (hi[d] - lo[d])
            if not (-1.0 <= x[d] <= 1.0):  # also NaN
                ok = False
        if not ok:
            out[i, :] = np.nan
            continue
        _chebyshev_numba(T1, x[0])
        _chebyshev_numba(T2, x[1])
        for m in range(nm):
            s = 0.0
            for a in range(n1):
                row = 0.0
                for b in range(n2):
                    row += coef[m, a, b] * T2[b]
                s += T1[a] * row
            out[i, m] = s
    return out


def _coefficients(F: np.ndarray) -> np.ndarray:
    """Chebyshev coefficients of values on the Chebyshev-Lobatto grid (axes 1..k of F)."""
    c = F
    for axis in range(1, F.ndim):
        n = F.shape[axis] - 1
        c = dct(c, type=1, axis=axis) / n
        first = [slice(None)] * F.ndim
        first[axis] = 0
        c[tuple(first)] /= 2
        first[axis] = -1
        c[tuple(first)] /= 2
    return c


def _tails(c: np.ndarray, scale: np.ndarray, width: int = 3) -> list[float]:
    """Largest coefficient among the last ``width`` of each parameter, relative to ``scale``."""
    rel = np.abs(c) / scale.reshape((-1,) + (1,) * (c.ndim - 1))
    out = []
    for axis in range(1, c.ndim):
        tail = np.take(rel, range(c.shape[axis] - width, c.shape[axis]), axis=axis)
        out.append(float(tail.max()))
    return out


def _chop(c: np.ndarray, scale: np.ndarray, tol: float) -> np.ndarray:
    """Drop trailing coefficients below ``tol / 10`` of ``scale`` in every parameter."""
    rel = np.abs(c) / scale.reshape((-1,) + (1,) * (c.ndim - 1))
    keep = []
    for axis in range(1, c.ndim):
        other = tuple(a for a in range(c.ndim) if a != axis)
        big = np.flatnonzero(rel.max(axis=other) > tol / 10)
        keep.append(int(big[-1]) + 1 if len(big) else 1)
    return np.ascontiguousarray(c[(slice(None),) + tuple(slice(0, k) for k in keep)])


def interpolate_misfit(operator: ForwardOperator, data: Measurements, tol: float = 1e-10,
                       max_terms: int = 257,
                       n_check: int = 256, seed: int = 0, backend: str = "numba",
                       error: RowError | None = None) -> MisfitInterpolant:
    """Build the Chebyshev interpolant of ``data``'s sums of squares over ``operator.box``.

    Parameters
    ----------
    operator : ForwardOperator
        With a box (:class:`~bayesart.operators.protocol.HasBox`); its
        :class:`~bayesart.likelihood.GaussianMisfit` gives the sums (batched when the
        operator projects them, as the reduced operator does).
    data : Measurements
    tol : float
        The series is refined (the number of terms doubled, per parameter) until its last
        three coefficients are below ``tol`` times the smallest value of each sum on the
        grid: a relative accuracy at the minimum, where the likelihood lives.
    max_terms : int
        Refinement stops with an error beyond this many terms per parameter.
    n_check : int
        Random points of the box (uniform in the coordinates) where it is checked.
    seed : int
        Seed of the check points.
    backend : {"numba", "numpy"}
        Of the interpolant's evaluation.

    Returns
    -------
    MisfitInterpolant

    Raises
    ------
    ValueError
        On a bad argument, or when the series has not converged at ``max_terms``.
    """
    if not (isinstance(tol, float | int) and 0 < tol < 1):
        raise ValueError(f"`tol` must be in (0, 1), but got {tol!r}")
    if not (isinstance(max_terms, int) and max_terms >= 9):
        raise ValueError(f"`max_terms` must be an integer >= 9, but got {max_terms!r}")
    if backend not in ("numba", "numpy"):
        raise ValueError(f"`backend` must be 'numba' or 'numpy', but got {backend!r}")
    if not (isinstance(n_check, int) and n_check >= 1):
        raise ValueError(f"`n_check` must be a positive integer, but got {n_check!r}")
    if not isinstance(operator, HasBox):
        raise ValueError("the misfit is interpolated over the operator's box, but a "
                         f"{type(operator).__name__} has none")
    misfit = GaussianMisfit(operator, data, error)
    start = time.perf_counter()
    names = tuple(operator.parameters)
    if not 1 <= len(names) <= 2:
        raise ValueError(f"the misfit is interpolated in one or two parameters, but the "
                         f"operator has {len(names)}: {names}")
    box = {k: tuple(float(b) for b in operator.box[k]) for k in names}
    log = tuple(k in LOG_COORDINATE and box[k][0] > 0 for k in names)
    for k, (lo, hi) in box.items():
        if not hi > lo:
            raise ValueError(f"the operator's box of {k!r} is empty: {box[k]}")

    def to_theta(x: np.ndarray, i: int) -> np.ndarray:
        lo, hi = box[names[i]]
        if log[i]:
            return np.exp(np.log(lo) + (x + 1) / 2 * (np.log(hi) - np.log(lo)))
        return lo + (x + 1) / 2 * (hi - lo)

    terms = [17] * len(names)
    evaluations = 0
    previous = [np.inf] * len(names)
    values, doubled = None, []  # the last grid's sums, and the parameters refined since
    while True:
        axes = [to_theta(np.cos(np.pi * np.arange(n) / (n - 1)), i) for i, n in enumerate(terms)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(names))
        known = np.zeros(tuple(terms), dtype=bool)
        S = np.empty(tuple(terms) + (2,))
        if values is not None:  # Chebyshev-Lobatto points nest: every other point is known
            old = tuple(slice(None, None, 2) if i in doubled else slice(None)
                        for i in range(len(names)))
            known[old] = True
            S[old] = values
        new = ~known.ravel()
        S.reshape(-1, 2)[new] = misfit.sums(grid[new])
        evaluations += int(new.sum())
        values = S
        F = np.moveaxis(S, -1, 0)  # (2, n_1[, n_2])
        scale = np.abs(F).reshape(2, -1).min(axis=1)  # relative accuracy at the minimum
        scale = np.where(scale > 0, scale, np.abs(F).reshape(2, -1).max(axis=1))
        scale = np.where(scale > 0, scale, 1.0)  # a modality with no values
        c = _coefficients(F)
        tails = _tails(c, scale)
        unhappy = [i for i, t in enumerate(tails) if t > tol]
        if not unhappy:
            break
        stalled = [i for i in unhappy if tails[i] > previous[i] / 10]  # a rounding floor
        if stalled or any(2 * terms[i] - 1 > max_terms for i in unhappy):
            why = "stopped falling" if stalled else f"did not reach it with {max_terms} terms"
            raise ValueError(
                f"the misfit's Chebyshev series {why} (`tol` = {tol:g} of the smallest sum; "
                "last coefficients " + ", ".join(f"{names[i]}: {tails[i]:.2g}" for i in unhappy)
                + f" with {terms} terms): the exact misfit's own rounding is above `tol` "
                "(misfits far below ||y||^2), or it is not smooth here; raise `tol` or use "
                "the exact misfit")
        previous = tails
        doubled = unhappy
        for i in unhappy:
            terms[i] = 2 * terms[i] - 1
    c = _chop(c, scale, tol)
    if c.ndim == 2:
        c = np.ascontiguousarray(c[:, :, None])
    rng = np.random.default_rng(seed)
    xc = np.zeros((n_check, 2))
    xc[:, :len(names)] = rng.uniform(-1.0, 1.0, size=(n_check, len(names)))
    Tc = np.column_stack([to_theta(xc[:, i], i) for i in range(len(names))])
    exact = misfit.sums(Tc)
    evaluations += n_check
    err = np.abs(_evaluate_numpy(c, xc) - exact)
    minimum = np.minimum(values.reshape(-1, 2).min(axis=0), exact.min(axis=0))
    return MisfitInterpolant(parameters=names, box=box, log=log, coefficients=c,
                             check_points=Tc, check_values=exact, check_error=err,
                             minimum=minimum,
                             evaluations=evaluations, build_s=time.perf_counter() - start,
                             backend=backend)
