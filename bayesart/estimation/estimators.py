r"""Classical estimators of the wall parameters: weighted least squares and maximum likelihood.

All work on any :class:`~bayesart.operators.protocol.ForwardOperator`, through
its :class:`~bayesart.likelihood.GaussianMisfit`; they use the Jacobian when the
operator has one (:class:`~bayesart.operators.protocol.HasJacobian`, the reduced
operator), and a projected operator's O(r^2) misfit makes the start-point grid
search and Nelder-Mead cheap.

Weighted least squares minimizes (thesis eq. 4.38)

    C_LS(theta) = A ||y_v - a_v(theta)||^2 + B ||y_u - a_u(theta)||^2,

by default with A, B the inverse per-entry noise variances. Maximum
likelihood with unknown variances minimizes the profile (thesis eq.
4.32-4.35, with the variances per entry rather than per time instant)

    N_u log ||y_u - a_u||^2 + N_v log ||y_v - a_v||^2,

whose stationary points are those of least squares with the weights
N_u / ||y_u - a_u||^2 and N_v / ||y_v - a_v||^2: it is solved by least squares
re-weighted until the weights settle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize as so

from ..likelihood import GaussianMisfit
from ..measure.dataset import MODALITIES, Dataset
from ..measure.measurements import Measurements
from ..measure.observation import Observation
from ..operators.protocol import ForwardOperator, HasBox, HasJacobian

__all__ = ["METHODS", "Estimate", "estimate", "grid_start"]

METHODS = ("ls-nelder-mead", "ls-trust-region", "mle")


@dataclass(frozen=True)
class Estimate:
    """Result of :func:`estimate`.

    Attributes
    ----------
    x : ndarray
        Estimated free parameters, in the order of ``parameters`` (by name:
        :attr:`theta`).
    parameters : tuple of str
    method : str
    cov : ndarray or None
        Asymptotic covariance (Gauss-Newton, inverse of J^T W J with the
        known or estimated noise variances); None without a Jacobian or when
        singular.
    success : bool
    message : str
    n_evaluations : int
        Forward evaluations, the start-point search included.
    wall_time_s : float
    noise : dict
        Noise variances used for the weights or (``mle``) estimated.
    cost : float
        Final value of the objective.
    x0 : ndarray
        Starting point.
    """

    x: np.ndarray
    parameters: tuple[str, ...]
    method: str
    cov: np.ndarray | None
    success: bool
    message: str
    n_evaluations: int
    wall_time_s: float
    noise: dict[str, float]
    cost: float
    x0: np.ndarray = field(repr=False, default=None)

    @property
    def theta(self) -> dict[str, float]:
        """The estimate by name, as every result gives theta (``x`` is the array)."""
        return dict(zip(self.parameters, self.x.tolist(), strict=True))


def _box_of(operator: ForwardOperator, box) -> np.ndarray:
    if box is None and isinstance(operator, HasBox):
        box = operator.box
    if box is None:
        raise ValueError("`box` (bounds of each free parameter) is needed: this operator "
                         "has none")
    out = []
    for k in operator.parameters:
        if k not in box:
            raise ValueError(f"`box` needs bounds for {k!r}, but has {sorted(box)}")
        lo, hi = (float(v) for v in box[k])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"`box[{k!r}]` must be finite with low < high, but got {box[k]}")
        out.append((lo, hi))
    return np.array(out)


def grid_start(operator: ForwardOperator, data: Observation | Measurements, weights: tuple[float, float],
               box=None, n: int = 9, misfit: GaussianMisfit | None = None) -> np.ndarray:
    """The best point of an ``n``-per-parameter grid over ``box`` for the weighted misfit.

    G_s is spaced linearly, alpha geometrically. With the reduced operator
    the whole grid is one batched O(r^2)-per-point call.
    """
    b = _box_of(operator, box)
    axes = [np.geomspace(lo, hi, n) if k == "alpha" and lo > 0 else np.linspace(lo, hi, n)
            for k, (lo, hi) in zip(operator.parameters, b, strict=True)]
    T = np.column_stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")])
    cost = (misfit or GaussianMisfit(operator, data)).weighted(T, weights)
    return T[int(np.argmin(cost))]


def _weights(data: Dataset, weights) -> tuple[float, float]:
    """(w_u, w_v): given, or inverse noise variances, or inverse mean squares for noise-free data."""
    if weights is not None:
        w = tuple(float(x) for x in weights)
        if len(w) != 2 or any(not math.isfinite(x) or x < 0 for x in w) or sum(w) == 0:
            raise ValueError("`weights` must be two finite numbers >= 0 (displacement, "
                             f"velocity), not both 0, but got {weights}")
        return w
    out = []
    obs = data.observed
    for k in MODALITIES:
        s2 = data.noise.get(k, math.nan)
        y = obs.rows(k).value
        if y.size == 0:
            out.append(0.0)
        elif math.isfinite(s2) and s2 > 0:
            out.append(1.0 / s2)
        else:  # noise-free or unknown: weigh each modality by its size
            out.append(1.0 / max(float(np.mean(y**2)), np.finfo(float).tiny))
    return out[0], out[1]


def estimate(operator: ForwardOperator, data: Dataset | Measurements, method: str = "mle", x0=None,
             weights: tuple[float, float] | None = None, box: Mapping | None = None,
             grid: int = 9, xtol: float = 1e-10, max_evaluations: int = 2000) -> Estimate:
    """Estimate the free parameters of ``operator`` from ``data``.

    Parameters
    ----------
    operator : ForwardOperator
        With a Jacobian (:class:`~bayesart.operators.protocol.HasJacobian`) for the
        trust-region method and MLE (the reduced operator has one).
    data : Dataset or Measurements
    method : {"ls-nelder-mead", "ls-trust-region", "mle"}
    x0 : array_like, optional
        Starting point; by default the best point of a ``grid`` x ``grid``
        search over ``box``.
    weights : (float, float), optional
        Weights (B, A) of the displacement and velocity misfits of eq. 4.38;
        by default the inverse noise variances of ``data``.
    box : mapping, optional
        Bounds of each free parameter; by default the operator's ``box``.
    grid : int
        Points per parameter of the start-point search.
    xtol : float
        Tolerance on the parameters, relative to the box (Nelder-Mead uses at
        least ``NM_XATOL`` = 1e-8: finer than that its cost differences are
        round-off).
    max_evaluations : int
        Budget of forward evaluations of the optimizer.

    Returns
    -------
    Estimate
    """
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, but got {method!r}")
    if not isinstance(grid, int | np.integer) or grid < 2:
        raise ValueError(f"`grid` must be an integer >= 2, but got {grid!r}")
    dataset = data if isinstance(data, Dataset) else Dataset(
        data, {k: math.nan for k in MODALITIES})
    w = _weights(dataset, weights)
    b = _box_of(operator, box)
    k = len(operator.parameters)
    if dataset.model_error is not None and method == "mle":
        raise ValueError("method 'mle' estimates the noise, but the dataset's approximation-error "
                         "model is whitened with its known noise: use 'ls-trust-region' or "
                         "'ls-nelder-mead' (the error-inclusive MLE of known noise)")
    prob = GaussianMisfit.of(operator, dataset)
    start = time.perf_counter()
    if x0 is None:
        x0 = grid_start(operator, dataset.observed, w, box=dict(zip(
            operator.parameters, b.tolist(), strict=True)), n=grid, misfit=prob)
    x0 = np.asarray(x0, dtype=float).ravel()
    if x0.shape != (k,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"`x0` must hold {k} finite values {operator.parameters}, but got {x0}")
    outside = (x0 < b[:, 0]) | (x0 > b[:, 1])
    if np.any(outside):
        i = int(np.argmax(outside))
        raise ValueError(f"`x0[{operator.parameters[i]!r}]` = {x0[i]} is outside the box "
                         f"[{b[i, 0]}, {b[i, 1]}]")
    scale = b[:, 1] - b[:, 0]
    if method == "ls-nelder-mead":
        x, ok, msg, cost = _nelder_mead(prob, x0, w, b, scale, xtol, max_evaluations)
        noise = _noise_used(dataset, w, weights)
    elif method == "ls-trust-region":
        x, ok, msg, cost = _trust_region(prob, x0, w, b, scale, xtol, max_evaluations)
        noise = _noise_used(dataset, w, weights)
    else:
        x, ok, msg, cost, noise = _mle(prob, x0, w, b, scale, xtol, max_evaluations)
    cov = _covariance(prob, x, noise)
    return Estimate(x=x, parameters=tuple(operator.parameters), method=method, cov=cov,
                    success=ok, message=msg, n_evaluations=prob.evaluations,
                    wall_time_s=time.perf_counter() - start, noise=noise, cost=cost, x0=x0)


def _noise_used(dataset: Dataset, w, given) -> dict[str, float]:
    if given is None:
        return {k: (1.0 / wk if wk > 0 else math.nan) for k, wk in zip(MODALITIES, w, strict=True)}
    return dict(dataset.noise)


NM_XATOL = 1e-8  # ~sqrt(machine epsilon), in units of the box
NM_FATOL = 1e-11  # of the cost at the start


def _nelder_mead(prob: GaussianMisfit, x0, w, b, scale, xtol, budget):
    lo = b[:, 0]

    def f(s):
        return float(prob.weighted(np.atleast_2d(lo + s * scale), w)[0])

    s0 = (x0 - lo) / scale
    f0 = f(s0)
    # a simplex cannot resolve the minimum finer than sqrt(eps) of the box, nor the cost
    # finer than its round-off (the projected misfit carries ~1e-12 of the start's cost
    # at 40 dB): asking for more only spends the budget
    res = so.minimize(lambda s: f(s) / f0 if f0 > 0 else f(s), s0, method="Nelder-Mead",
                      bounds=[(0.0, 1.0)] * len(x0),
                      options={"xatol": max(xtol, NM_XATOL), "fatol": NM_FATOL,
                               "maxfev": budget,
                               "adaptive": len(x0) > 2})
    x = lo + res.x * scale
    return x, bool(res.success), str(res.message), float(res.fun * (f0 if f0 > 0 else 1.0))


def _trust_region(prob: GaussianMisfit, x0, w, b, scale, xtol, budget):
    su, sv = math.sqrt(w[0]), math.sqrt(w[1])

    def residual(x):
        ru, rv = prob.residuals(x)
        return np.concatenate([su * ru, sv * rv])

    def jac(x):
        J = prob.jacobian(x)
        if J is None:
            raise ValueError("method 'ls-trust-region' needs an operator with `jacobian`")
        nu = prob.n["displacement"]
        return -np.vstack([su * J[:nu], sv * J[nu:]])

    if not isinstance(prob.operator, HasJacobian):
        raise ValueError("methods 'ls-trust-region' and 'mle' need an operator with `jacobian`")
    res = so.least_squares(residual, x0, jac=jac, bounds=(b[:, 0], b[:, 1]), method="trf",
                           x_scale=scale, xtol=xtol, ftol=1e-15, gtol=1e-15,
                           max_nfev=budget)
    ok = res.status > 0
    return res.x, ok, str(res.message), float(2 * res.cost)


def _mle(prob: GaussianMisfit, x0, w, b, scale, xtol, budget, max_rounds: int = 50):
    """Least squares re-weighted by N / SS of each modality until the weights settle."""
    n = prob.n
    x = x0
    ok, msg, cost = False, "", math.nan
    active = [k for k in MODALITIES if n[k] > 0]
    for _ in range(max_rounds):
        x, ok_ls, msg, _ = _trust_region(prob, x, w, b, scale, xtol, budget)
        su, sv = prob.sum(x)
        ss = {"displacement": su, "velocity": sv}
        if any(ss[k] <= 0 for k in active):
            msg = "a modality fits exactly (zero residual): its variance estimate is 0"
            ok = False
            break
        new = tuple((n[k] / ss[k] if n[k] else 0.0) for k in MODALITIES)
        settled = all(abs(a - c) <= 1e-9 * a for a, c in zip(new, w, strict=True) if a > 0)
        w = new
        if settled:
            ok = ok_ls
            msg = f"weights settled; last least squares: {msg}"
            break
    else:
        msg = f"weights did not settle in {max_rounds} rounds"
    su, sv = prob.sum(x)
    noise = {"displacement": su / n["displacement"] if n["displacement"] else math.nan,
             "velocity": sv / n["velocity"] if n["velocity"] else math.nan}
    cost = sum(n[k] * math.log(s) for k, s in zip(MODALITIES, (su, sv), strict=True)
               if n[k] and s > 0)
    return x, ok, msg, float(cost), noise


def _covariance(prob: GaussianMisfit, x, noise) -> np.ndarray | None:
    J = prob.jacobian(x)
    if J is None:
        return None
    nu = prob.n["displacement"]
    F = np.zeros((J.shape[1], J.shape[1]))
    for rows, k in ((slice(0, nu), "displacement"), (slice(nu, None), "velocity")):
        s2 = noise.get(k, math.nan)
        if J[rows].size and math.isfinite(s2) and s2 > 0:
            F += J[rows].T @ J[rows] / s2
    d = np.sqrt(np.clip(np.diag(F), 0, None))
    if np.any(d == 0):
        return None
    Fs = F / np.outer(d, d)
    if np.linalg.cond(Fs) > 1e12:
        return None
    return np.linalg.inv(Fs) / np.outer(d, d)
