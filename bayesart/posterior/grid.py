r"""The posterior of one or two free parameters on a dense grid: the reference for the sampler.

The grid lies in each parameter's prior quantile u_i = F_i(theta_i) when its prior
is bounded, and in its normal score z_i = Phi^-1(u_i) when it is not: a cell's prior
mass is then its length in u (or its Phi-increment in z), so the posterior mass of
a cell is the likelihood at its midpoint times that mass, with no prior density to
evaluate. The grid follows the prior's scale (log-spaced for a log-uniform prior),
and an unbounded prior keeps its resolution in its far tail, where a posterior of
data from another model can sit (1 - 1e-19 is not a double; 9 in z is).

The first pass covers [0, 1] in u or [-12, 12] in z (2e-33 of the prior beyond); each
later pass zooms in on the range that holds all but ``tail`` of the mass, so that a
posterior much narrower than its prior is still resolved by ``n`` cells. With two
parameters the grid is made of columns: the outer parameter's range is zoomed by
its marginal, and each column's range of the inner parameter by that column's own
mass (interpolated to the next pass's columns, and padded). A posterior that is a
thin curved ridge (the two parameters nearly confounded, as at high SNR) is then
followed column by column, where a rectangle around it would spend nearly every
cell off the ridge. The marginal of the outer parameter is the columns' sums; the
grid is computed once with each parameter outside, for both marginals.

A pass whose mass lies in fewer cells than the grid has along an axis
(1 / sum w^2 < n) zooms on the tempered posterior p^(1/T), T the least that spreads
it so: a ridge thinner than a cell is then kept whole. The passes stop when no zoom
would narrow the outer range below ``RESOLVED`` of its width nor a column's below
``RESOLVED_INNER`` of its own, or after ``zoom`` of them. A posterior with long tails
to the prior's bounds cannot be narrowed: when its mass is still in fewer than n / 4
cells (4 with one parameter), the cells are halved instead (up to ``REFINE`` times
finer); a final mass in fewer cells warns. The mass
left outside is at most ``tail`` per side per range per pass (reported).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import special

from ..measure.dataset import Dataset
from ..operators.protocol import ForwardOperator
from .density import LogPosterior
from .priors import Priors

__all__ = ["REFINE", "RESOLVED", "RESOLVED_INNER", "GridPosterior", "grid_posterior"]

RESOLVED = 0.9  # a zoom that keeps more than this fraction of the outer range is not taken
RESOLVED_INNER = 0.5  # nor one that keeps more than this of every column's (padded) range
REFINE = 4  # a posterior no zoom can narrow has its cells halved, up to this factor
SCORE = 12.0  # the first grid's normal scores: a prior mass 2e-33 beyond each side


@dataclass(frozen=True)
class GridPosterior:
    """Result of :func:`grid_posterior`.

    Attributes
    ----------
    parameters : tuple of str
    axes : tuple of ndarray
        Cell midpoints of each parameter's marginal (in its own units), increasing.
    edges : tuple of ndarray
        Cell edges of each marginal (``len(axes[i]) + 1``).
    marginals : tuple of ndarray
        Posterior mass of each marginal cell (each sums to 1).
    points : ndarray
        The cells' midpoints of the joint grid, shape ``(n, k)`` or ``(n, n, k)``
        (columns of the first parameter).
    mass : ndarray
        Posterior mass of each of those cells, shape ``(n,)`` or ``(n, n)``, summing to 1.
    log_density_max : float
        Largest log-likelihood on the grid.
    neglected : float
        Upper bound on the mass outside the final grid (sum over the zoom passes).
    likelihood : str
        The misfit in use: ``"exact"``, or ``"interpolated"`` when its interpolant passed
        its check.
    log_evidence : float
        log Z = log int L(theta) pi(theta) dtheta by the final pass's midpoint rule in the
        prior's coordinates (each cell's likelihood times its prior mass), the mass the
        passes left outside added as ``neglected`` of it. L is the misfit's log-likelihood
        (:meth:`~bayesart.posterior.LogPosterior.log_likelihood`).
    log_evidence_spread : float
        With two parameters, |log Z| of the grid with the other parameter outside less
        this one's: the quadrature's own error scale (0 with one parameter).
    """

    parameters: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    edges: tuple[np.ndarray, ...]
    marginals: tuple[np.ndarray, ...]
    points: np.ndarray
    mass: np.ndarray
    log_density_max: float
    neglected: float
    likelihood: str = "exact"
    log_evidence: float = math.nan
    log_evidence_spread: float = 0.0

    def marginal(self, name: str) -> np.ndarray:
        """Posterior mass of each cell of ``name``'s axis."""
        return self.marginals[self._index(name)]

    def cdf(self, name: str, x: float) -> float:
        """Posterior probability that ``name`` is below ``x`` (linear within a cell)."""
        i = self._index(name)
        edges = self.edges[i]
        F = np.concatenate([[0.0], np.cumsum(self.marginal(name))])
        return float(np.interp(x, edges, F))

    def quantile(self, name: str, q) -> np.ndarray:
        """Inverse of :meth:`cdf` (linear within a cell)."""
        i = self._index(name)
        F = np.concatenate([[0.0], np.cumsum(self.marginal(name))])
        return np.interp(np.asarray(q, dtype=float), F, self.edges[i])

    @property
    def mean(self) -> dict[str, float]:
        """Posterior mean of each parameter (midpoint rule)."""
        return {p: float(self.marginal(p) @ self.axes[i]) for i, p in enumerate(self.parameters)}

    @property
    def sd(self) -> dict[str, float]:
        """Posterior standard deviation of each parameter (midpoint rule)."""
        m = self.mean
        return {p: float(np.sqrt(self.marginal(p) @ (self.axes[i] - m[p]) ** 2))
                for i, p in enumerate(self.parameters)}

    def interval(self, prob: float = 0.9) -> dict[str, tuple[float, float]]:
        """Equal-tailed credible interval of each parameter."""
        if not 0 < prob < 1:
            raise ValueError(f"`prob` must be in (0, 1), but got {prob}")
        lo, hi = (1 - prob) / 2, (1 + prob) / 2
        return {p: tuple(float(v) for v in self.quantile(p, [lo, hi])) for p in self.parameters}

    def _index(self, name: str) -> int:
        if name not in self.parameters:
            raise ValueError(f"`name` must be one of {self.parameters}, but got {name!r}")
        return self.parameters.index(name)


def grid_posterior(operator: ForwardOperator, data: Dataset, priors: Priors,
                   noise: str = "known", n: int = 201, zoom: int = 12, tail: float = 1e-10,
                   likelihood: str = "exact") -> GridPosterior:
    """The posterior of the free parameters of ``operator`` on a midpoint grid in prior quantile.

    Parameters
    ----------
    operator : ForwardOperator
        With one or two free parameters.
    data : Dataset
    priors : Priors or mapping
    noise : {"known", "marginal"}
        As in :func:`~bayesart.posterior.sample_posterior` (sampled variances would add
        dimensions; use ``"marginal"``).
    n : int
        Cells per parameter (``n**k`` evaluations per pass).
    zoom : int
        At most this many passes after the first that narrow the grid to the posterior
        mass (they stop when it is resolved).
    tail : float
        Marginal mass per side left out by a zoom.
    likelihood : {"exact", "interpolated"}
        As in :class:`~bayesart.posterior.LogPosterior`: the reduced operator's misfit, or
        its checked interpolant (which falls back to the exact misfit, with a warning, when
        its check fails).

    Returns
    -------
    GridPosterior
    """
    if not isinstance(priors, Priors):
        priors = Priors(priors)
    k = len(operator.parameters)
    if k not in (1, 2):
        raise ValueError(f"a grid posterior needs 1 or 2 free parameters, but the operator has "
                         f"{k}: {tuple(operator.parameters)}")
    if noise not in ("known", "marginal"):
        raise ValueError(f"`noise` must be 'known' or 'marginal' on a grid, but got {noise!r}")
    for name, v, low in (("n", n, 3), ("zoom", zoom, 0)):
        if not isinstance(v, int | np.integer) or v < low:
            raise ValueError(f"`{name}` must be an integer >= {low}, but got {v!r}")
    if not 0 < tail < 0.01:
        raise ValueError(f"`tail` must be in (0, 0.01), but got {tail}")
    log_post = LogPosterior(operator, data, priors, noise, likelihood=likelihood)
    pri = [log_post.priors[p] for p in operator.parameters]

    coords = [_Coordinate(pr) for pr in pri]

    def log_lik(U: np.ndarray) -> np.ndarray:  # at grid coordinates U (..., k)
        T = np.column_stack([c.value(U[..., i].ravel()) for i, c in enumerate(coords)])
        return log_post.log_likelihood_of(T).reshape(U.shape[:-1])

    runs = [_columns(log_lik, coords, outer, n, zoom, tail) for outer in range(k)]
    axes, edges, marginals = [], [], []
    for i, (uedges, col, *_) in enumerate(runs):
        umid = 0.5 * (uedges[1:] + uedges[:-1])
        axes.append(coords[i].value(umid))
        # finite outer edges where a support is unbounded (z = -12, 12)
        edges.append(coords[i].value(uedges))
        marginals.append(col)
    _, _, U, w, top, neglected, log_z = runs[0]
    points = np.stack([c.value(U[..., i]) for i, c in enumerate(coords)], axis=-1)
    return GridPosterior(parameters=tuple(operator.parameters), axes=tuple(axes),
                         edges=tuple(edges), marginals=tuple(marginals), points=points, mass=w,
                         log_density_max=max(r[4] for r in runs),
                         neglected=max(r[5] for r in runs),
                         likelihood=log_post.likelihood_info["method"], log_evidence=log_z,
                         log_evidence_spread=abs(runs[-1][6] - log_z))


def _zoomed(edges: np.ndarray, mass: np.ndarray, tail: float) -> tuple[float, float, float]:
    """The range of ``edges`` holding all but ``tail`` per side of ``mass``, and what it leaves."""
    total = mass.sum()
    if not total > 0:
        return float(edges[0]), float(edges[-1]), 0.0
    F = np.cumsum(mass) / total
    n = len(mass)
    a = max(int(np.searchsorted(F, tail)) - 1, 0)
    b = min(int(np.searchsorted(F, 1 - tail)) + 2, n)
    left = (F[a - 1] if a > 0 else 0.0) + (1 - F[b - 1] if b < n else 0.0)
    return float(edges[a]), float(edges[b]), float(left)


def _columns(log_lik, coords: list[_Coordinate], outer: int, n: int, zoom: int, tail: float):
    """The zoomed column grid with parameter ``outer`` outside.

    Returns the outer edges in u, the outer marginal, the cells' midpoints in u
    ((n, k) or (n, n, k)), their masses, the largest log-likelihood, the mass bound
    left outside and the log evidence (the last pass's, the mass outside added).
    """
    k = len(coords)
    co, ci = coords[outer], coords[1 - outer] if k == 2 else None
    (lo, hi), temperature = co.range, 1.0
    if k == 2:
        inner = np.tile(np.linspace(*ci.range, n + 1), (n, 1))  # each column's inner edges
    neglected = sum(c.beyond for c in coords)
    n0 = n
    need = n0 / 4 if k == 2 else 4  # cells the final mass must spread over
    for step in range(zoom + 1):
        oedges = np.linspace(lo, hi, n + 1)
        omid = 0.5 * (oedges[1:] + oedges[:-1])
        if k == 1:
            U, area, width = omid[:, None], co.mass(oedges), np.diff(oedges)
        else:
            imid = 0.5 * (inner[:, 1:] + inner[:, :-1])
            U = np.empty((n, n, 2))
            U[..., outer], U[..., 1 - outer] = omid[:, None], imid
            area = co.mass(oedges)[:, None] * np.array([ci.mass(e) for e in inner])
            width = np.diff(oedges)[:, None] * np.diff(inner, axis=1)
        ll = log_lik(U)
        if not np.any(np.isfinite(ll)):
            raise ValueError("the likelihood is zero (or not finite) everywhere on the grid")
        top = float(np.max(ll[np.isfinite(ll)]))
        d = np.where(np.isfinite(ll), ll - top, -np.inf)
        with np.errstate(divide="ignore"):  # the posterior's log density in z, per cell
            log_density = d + np.log(area) - np.log(width)
        temperature = _temperature(log_density, width, n if k == 2 else n / 4)
        w = _masses(d + np.log(area), 1.0, 1.0)
        col = w.sum(axis=1) if k == 2 else w
        if step == zoom:
            break
        # zoom on the tempered mass: it holds the posterior's, resolved or not
        wt = w if temperature == 1.0 else _masses(log_density, width, temperature)
        colt = wt.sum(axis=1) if k == 2 else wt
        # tempered by T >= 5, the mass's central 1 - 2e-3 holds the posterior's 1 - 2 tail
        # with room (a Gaussian's 3.1 sqrt(T) sd against its 6.4 sd)
        tail_t = max(tail, 1e-3) if temperature >= 5.0 else tail
        a, b, left = _zoomed(oedges, colt, tail_t)
        narrower = b - a < RESOLVED * (hi - lo)
        if k == 2:  # each column's own inner range
            ranges = np.array([_zoomed(inner[j], wt[j], tail_t) for j in range(n)])
            left += float(colt @ ranges[:, 2])
            span = inner[:, -1] - inner[:, 0]
            narrower |= bool(np.any((ranges[:, 1] - ranges[:, 0] < RESOLVED_INNER * span)
                                    & (colt > tail)))
        if not narrower:  # as resolved as a zoom can make it
            if 1.0 / float(np.sum(w**2)) >= need or n >= REFINE * n0:
                break  # this pass is the last
            # its tails reach the prior's bounds, but its core is in a few cells: finer cells
            n *= 2
            if k == 2:
                inner = np.linspace(np.repeat(inner[:, 0], 2), np.repeat(inner[:, -1], 2), n + 1,
                                    axis=1)
            continue
        neglected += left if temperature == 1.0 else 0.0  # tempered: the posterior's is less
        if k == 2:
            # each new column's inner range: the old columns' ranges interpolated to its
            # midpoint (a ridge's inner position moves with the outer parameter), with a
            # quarter of its width added on each side for the ridge's curvature
            mid = 0.5 * (oedges[1:] + oedges[:-1])
            new = np.linspace(a, b, n + 1)
            c = 0.5 * (new[1:] + new[:-1])
            rlo, rhi = np.interp(c, mid, ranges[:, 0]), np.interp(c, mid, ranges[:, 1])
            pad = 0.25 * (rhi - rlo)
            rlo, rhi = np.maximum(rlo - pad, ci.range[0]), np.minimum(rhi + pad, ci.range[1])
            inner = np.linspace(rlo, rhi, n + 1, axis=1)
        lo, hi = a, b
    spread = 1.0 / float(np.sum(w**2))
    if spread < need:
        warnings.warn(f"the grid posterior is not resolved after {step} zooms (its mass is in "
                      f"{spread:.1f} cells): raise `zoom` or `n`", RuntimeWarning, stacklevel=3)
    with np.errstate(divide="ignore"):
        log_z = top + float(special.logsumexp(d + np.log(area))) - math.log1p(-min(neglected, 0.5))
    return oedges, col, U, w, top, neglected, log_z


class _Coordinate:
    """A parameter's grid coordinate: its prior quantile u if bounded, else its normal score z.

    In u the prior is uniform on [0, 1], and a bounded support has no tail to lose; in
    z = Phi^-1(u) the prior is the standard normal on [-12, 12], and a far tail keeps
    its digits.
    """

    def __init__(self, prior):
        self.prior = prior
        self.bounded = all(math.isfinite(v) for v in prior.support)
        self.range = (0.0, 1.0) if self.bounded else (-SCORE, SCORE)

    def value(self, x: np.ndarray) -> np.ndarray:
        """The parameter at coordinates ``x``."""
        if self.bounded:
            return np.asarray(self.prior.ppf(x), dtype=float)
        return np.asarray(self.prior.from_score(x), dtype=float)

    def mass(self, edges: np.ndarray) -> np.ndarray:
        """The prior mass of the cells between ``edges`` (from the nearer tail in z)."""
        if self.bounded:
            return np.diff(edges)
        a, b = edges[:-1], edges[1:]
        return np.where(a > 0, special.ndtr(-a) - special.ndtr(-b),
                        special.ndtr(b) - special.ndtr(a))

    @property
    def beyond(self) -> float:
        """The prior mass outside the first grid."""
        return 0.0 if self.bounded else 2 * float(special.ndtr(-SCORE))


def _masses(log_density: np.ndarray, width, temperature: float) -> np.ndarray:
    """Normalized cell masses of the density p^(1/T) (cells of ``width`` in z)."""
    with np.errstate(invalid="ignore"):
        w = np.exp((log_density - np.max(log_density)) / temperature) * width
    w = np.where(np.isfinite(w), w, 0.0)
    return w / w.sum()


def _temperature(log_density: np.ndarray, width: np.ndarray, cells: float) -> float:
    """The least temperature T >= 1 at which the mass is spread over ``cells`` cells or more.

    The spread is the masses' effective number 1 / sum w^2. A posterior thinner than
    the grid's cells puts its mass in a cell or two, and zooming on that could keep a
    part of it only; tempered, p^(1/T) keeps every cell near the ridge. The whole
    posterior density p in z is tempered, its prior part too: a tempered likelihood
    alone would drift to the prior's bulk when the data sit in its tail.
    """
    def spread(t: float) -> float:
        w = _masses(log_density, width, t)
        return 1.0 / float(np.sum(w**2))

    if spread(1.0) >= cells:
        return 1.0
    lo, hi = 0.0, 50.0  # log T
    if spread(math.exp(hi)) < cells:
        return math.exp(hi)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spread(math.exp(mid)) < cells else (lo, mid)
    return math.exp(hi)
