r"""The posterior of one or two free parameters on a dense grid: the reference for the sampler.

With u_i = F_i(theta_i), the prior's distribution function, the posterior mass of a
cell of the unit square is the likelihood times the cell's area in u (the prior's
density is the Jacobian of the map). A midpoint grid uniform in u therefore
needs no prior weights, follows the prior's scale (log-spaced for a log-uniform
prior) and handles unbounded supports through the quantile function.

The first pass covers the whole prior; each later pass zooms the grid in on the
u-range that holds all but ``tail`` of each marginal, so that a posterior much
narrower than its prior is still resolved by ``n`` cells. The mass left outside
the zoomed range is at most ``tail`` per parameter per pass (reported).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..measure.dataset import Dataset
from ..operators.protocol import ForwardOperator
from .density import LogPosterior
from .priors import Priors

__all__ = ["GridPosterior", "grid_posterior"]


@dataclass(frozen=True)
class GridPosterior:
    """Result of :func:`grid_posterior`.

    Attributes
    ----------
    parameters : tuple of str
    axes : tuple of ndarray
        Cell midpoints of each parameter (in its own units), increasing.
    edges : tuple of ndarray
        Cell edges of each parameter (``len(axes[i]) + 1``).
    mass : ndarray
        Posterior mass of each cell, shape ``(n,)`` or ``(n, n)``, summing to 1.
    log_density_max : float
        Largest log-likelihood on the grid.
    neglected : float
        Upper bound on the mass outside the final grid (sum over the zoom passes).
    """

    parameters: tuple[str, ...]
    axes: tuple[np.ndarray, ...]
    edges: tuple[np.ndarray, ...]
    mass: np.ndarray
    log_density_max: float
    neglected: float

    def marginal(self, name: str) -> np.ndarray:
        """Posterior mass of each cell of ``name``'s axis."""
        i = self._index(name)
        other = tuple(j for j in range(self.mass.ndim) if j != i)
        return self.mass.sum(axis=other) if other else self.mass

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
                   noise: str = "known", n: int = 201, zoom: int = 2, tail: float = 1e-10
                   ) -> GridPosterior:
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
        Passes after the first that narrow the grid to the posterior mass.
    tail : float
        Marginal mass per side left out by a zoom.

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
    log_post = LogPosterior(operator, data, priors, noise)
    pri = [log_post.priors[p] for p in operator.parameters]
    bounds = [(0.0, 1.0)] * k
    neglected = 0.0
    for step in range(zoom + 1):
        uedges = [np.linspace(lo, hi, n + 1) for lo, hi in bounds]
        umid = [0.5 * (e[1:] + e[:-1]) for e in uedges]
        axes = [np.asarray(pr.ppf(u), dtype=float) for pr, u in zip(pri, umid, strict=True)]
        mesh = np.meshgrid(*axes, indexing="ij")
        T = np.column_stack([m.ravel() for m in mesh])
        ll = log_post(T) - log_post.priors.logpdf(T)  # cells are equal in prior mass
        if not np.any(np.isfinite(ll)):
            raise ValueError("the likelihood is zero (or not finite) everywhere on the grid")
        top = float(np.max(ll[np.isfinite(ll)]))
        w = np.where(np.isfinite(ll), np.exp(ll - top), 0.0).reshape((n,) * k)
        if step < zoom:
            new = []
            for i in range(k):
                other = tuple(j for j in range(k) if j != i)
                m = w.sum(axis=other) if other else w
                F = np.cumsum(m) / m.sum()
                a = max(int(np.searchsorted(F, tail)) - 1, 0)
                b = min(int(np.searchsorted(F, 1 - tail)) + 2, n)
                new.append((uedges[i][a], uedges[i][b]))
                neglected += (F[a - 1] if a > 0 else 0.0) + (1 - F[b - 1] if b < n else 0.0)
            if new == bounds:
                break
            bounds = new
    # finite outer edges where a support is unbounded (a prior mass of 1e-12 beyond)
    edges = tuple(np.asarray(pr.ppf(np.clip(e, 1e-12, 1 - 1e-12)), dtype=float)
                  for pr, e in zip(pri, uedges, strict=True))
    return GridPosterior(parameters=tuple(operator.parameters), axes=tuple(axes), edges=edges,
                         mass=w / w.sum(), log_density_max=top, neglected=float(neglected))
