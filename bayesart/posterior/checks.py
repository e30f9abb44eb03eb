r"""Posterior predictive checks: whether the model fits the data to the noise.

From a run's DataTree (``observed_data`` and ``posterior_predictive`` of its thinned
draws, the groups ArviZ reads), per modality and per measurement time: each measured
scalar y_i is standardized by its posterior predictive mean and sd, z_i = (y_i -
E[y_rep,i]) / sd[y_rep,i], and the group's discrepancy T = sum z_i^2 over its n entries
is set against

- the model's band: with the model right, the predictive distribution of y_i is
  close to N(E[y_rep,i], sd^2) (the noise's, widened by the posterior's spread), so
  T / n ~ chi^2_n / n: its central ``level`` range is the band of the mean square;
- its posterior predictive p-value P(T(y_rep) >= T(y) | y), taken in the same
  Gaussian approximation of the predictive distribution: the chi^2_n upper tail at T.
  (Counting the draws' own replicates instead resolves only one over their number,
  and it understates T(y_rep)'s spread, since the mean and sd it is standardized
  with come from the same draws: at 400 draws and n = 1800 it gave p = 0 to a mean
  square of 1.07, a two-sigma event.)

With an approximation-error model (the tree's ``constant_data`` holds its factor F on
the rows: the error's covariance F F^T) the scalars are correlated: the error is low
rank, and standardizing each entry by its own sd leaves T behaving like chi^2_q / q with
q the error's rank, not chi^2_n / n (rank 3 at twice the noise's sd put 86 % of
correct-model datasets outside a 99.9 % band). So the residuals and the replicates are
first whitened with the covariance the model gives them, Sigma = diag(sigma_k^2) + F F^T,
by its symmetric inverse square root (which keeps each coordinate at its own entry,
less a low-rank part): the whitened coordinates are independent N(0, 1) under the model,
so every group, a time's as well as the whole, is chi^2 of its size. An error the model
does not describe (outside F's span, or larger) is left in the whitened residuals.

A group whose mean square lies above its band does not fit: the model's own error
(discretization, reduction, missing physics) or an error in the data exceeds the
noise there, and the posterior's intervals are too narrow. A mean square below
the band says the noise is overstated. The check reads only the tree, so it
applies to any ``posterior.nc`` and any noise treatment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import xarray as xr
from scipy import stats

__all__ = ["FitCheck", "GroupFit", "predictive_check", "squared_residuals", "whitening"]


@dataclass(frozen=True)
class GroupFit:
    """One group of :func:`predictive_check`: a modality at one time (or at all).

    Attributes
    ----------
    modality : str
    time : float
        The measurement time, s (nan: every time together).
    n : int
        Measured scalars in the group.
    mean_square : float
        Mean of z_i^2 (1 when the model fits to the noise).
    band : (float, float)
        The central ``level`` range of chi^2_n / n.
    p_value : float
        Posterior predictive P(T(y_rep) >= T(y)): the chi^2_n upper tail at n mean_square.
    """

    modality: str
    time: float
    n: int
    mean_square: float
    band: tuple[float, float]
    p_value: float

    @property
    def verdict(self) -> str:
        """``"fits"``, ``"misfit"`` (above the band) or ``"overfit"`` (below it)."""
        return ("misfit" if self.mean_square > self.band[1] else
                "overfit" if self.mean_square < self.band[0] else "fits")

    def as_dict(self) -> dict:
        """The group's figures, JSON-ready (time None for every time)."""
        return {"modality": self.modality,
                "time": None if math.isnan(self.time) else self.time, "n": self.n,
                "mean_square": self.mean_square, "band": list(self.band),
                "p_value": self.p_value, "verdict": self.verdict}


@dataclass(frozen=True)
class FitCheck:
    """Result of :func:`predictive_check`.

    Attributes
    ----------
    groups : tuple of GroupFit
        Per modality: every time together first, then each time.
    level : float
        Probability of each band.
    draws : int
        Posterior predictive draws used.
    """

    groups: tuple[GroupFit, ...]
    level: float
    draws: int

    @property
    def fits(self) -> bool:
        """No group above its band."""
        return all(g.verdict != "misfit" for g in self.groups)

    def message(self) -> str:
        """One line: that the model fits, or where it does not and by how much."""
        bad = [g for g in self.groups if g.verdict == "misfit" and not math.isnan(g.time)]
        bad += [g for g in self.groups if g.verdict == "misfit" and math.isnan(g.time)
                and not any(b.modality == g.modality for b in bad)]
        low = sorted({g.modality for g in self.groups if g.verdict == "overfit"})
        p = f"{self.level:.3g}"
        if not bad:
            s = (f"the model fits the data to the noise: every modality's and time's mean "
                 f"squared standardized residual lies inside its {p} chi-square band")
            return s + (f" (below it for the {' and '.join(low)}: its noise is overstated)"
                        if low else "")
        out = []
        for m in dict.fromkeys(g.modality for g in bad):
            gs = [g for g in bad if g.modality == m]
            worst = max(gs, key=lambda g: g.mean_square / g.band[1])
            when = ("at every time together" if math.isnan(worst.time) else
                    f"at {len(gs)} of {sum(1 for g in self.groups if g.modality == m) - 1} "
                    f"times (worst t = {worst.time:.4g} s)")
            pv = f"p = {worst.p_value:.2g}"
            out.append(f"the {m} {when}: mean square {worst.mean_square:.3g} against at most "
                       f"{worst.band[1]:.3g} ({pv})")
        return ("the model does not fit the data to the noise, so its intervals are too "
                "narrow: " + "; ".join(out))

    def as_dict(self) -> dict:
        """The check, JSON-ready."""
        return {"fits": self.fits, "message": self.message(), "level": self.level,
                "draws": self.draws, "groups": [g.as_dict() for g in self.groups]}


def whitening(sigma: np.ndarray, factor: np.ndarray | None):
    """The map x -> Sigma^-1/2 x for Sigma = diag(sigma^2) + F F^T (symmetric root), on rows.

    With U = F / sigma (each row by its sd) = Q diag(s) R, Sigma = D^1/2 (I + Q s^2 Q^T)
    D^1/2 and its symmetric inverse root is (I - Q diag(1 - 1/sqrt(1 + s^2)) Q^T) D^-1/2.

    Parameters
    ----------
    sigma : ndarray, (n,)
        Each entry's noise sd (positive).
    factor : ndarray, (n, q), optional
        The correlated part's factor F (None: the diagonal alone).

    Returns
    -------
    callable
        Whitening of an array whose last axis has length n.
    """
    sigma = np.asarray(sigma, dtype=float)
    if factor is None or np.size(factor) == 0:
        return lambda x: x / sigma
    Q, sv, _ = np.linalg.svd(np.asarray(factor, dtype=float) / sigma[:, None],
                             full_matrices=False)
    d = 1.0 - 1.0 / np.sqrt(1.0 + sv**2)

    def white(x):
        x = x / sigma
        return x - ((x @ Q) * d) @ Q.T
    return white


def squared_residuals(y: np.ndarray, replicates: np.ndarray, sigma: np.ndarray | None = None,
                      factor: np.ndarray | None = None) -> np.ndarray:
    """z_i^2 of each measured scalar against its replicates (module notes), shape (n,).

    Parameters
    ----------
    y : ndarray, (n,)
    replicates : ndarray, (draws, n)
        Posterior predictive draws of y.
    sigma, factor : ndarray, optional
        The noise sd of each entry and the approximation-error model's factor F on the
        entries: with F, residuals and replicates are whitened with diag(sigma^2) + F F^T
        first (``sigma`` is then needed).
    """
    y, rep = np.asarray(y, dtype=float), np.asarray(replicates, dtype=float)
    if factor is not None:
        if sigma is None:
            raise ValueError("whitening with an error model's factor needs each entry's sd "
                             "(`sigma`)")
        white = whitening(sigma, factor)
        y, rep = white(y), white(rep)
    mean, sd = rep.mean(axis=0), rep.std(axis=0, ddof=1)
    return ((y - mean) / sd) ** 2


def predictive_check(tree: xr.DataTree, level: float = 0.999) -> FitCheck:
    """Check a posterior's fit to its data, per modality and measurement time (module notes).

    Parameters
    ----------
    tree : xarray.DataTree
        A run's ``posterior.nc``: its ``thinned`` tree (or the tree itself) with
        ``observed_data`` (and its ``{modality}_time`` coordinates) and
        ``posterior_predictive``; the root's ``constant_data`` gives an
        approximation-error model's factor and the rows' sds.
    level : float
        Probability of the chi-square band of each group's mean square.

    Returns
    -------
    FitCheck
    """
    from .tree import thinned_tree

    if not 0 < level < 1:
        raise ValueError(f"`level` must be in (0, 1), but got {level}")
    const = tree["constant_data"] if "constant_data" in tree.children else None
    thin = thinned_tree(tree)
    for g in ("observed_data", "posterior_predictive"):
        if g not in thin.children:
            raise ValueError(f"a predictive check needs the tree's {g!r} group (a run with "
                             f"`output.draws` > 0), but the tree has {sorted(thin.children)}")
    obs = thin["observed_data"]
    groups, draws = [], 0
    for m in ("displacement", "velocity"):
        if m not in obs.data_vars:
            continue
        y = np.asarray(obs[m].values, dtype=float)
        rep = np.asarray(thin["posterior_predictive"][m].values, dtype=float).reshape(-1, y.size)
        if len(rep) < 2:
            raise ValueError(f"a predictive check needs at least 2 draws, but the tree has "
                             f"{len(rep)}")
        draws = len(rep)
        factor = sigma = None
        if const is not None and f"{m}_error_factor" in const.data_vars:
            factor = np.asarray(const[f"{m}_error_factor"].values, dtype=float)
            if f"{m}_sigma" not in const.data_vars:
                raise ValueError(f"the tree's constant_data has the error model's "
                                 f"{m}_error_factor but not the rows' sds ({m}_sigma)")
            sigma = np.asarray(const[f"{m}_sigma"].values, dtype=float)
        z2 = squared_residuals(y, rep, sigma, factor)
        t = np.asarray(obs[f"{m}_time"].values, dtype=float)
        for when in (math.nan, *np.unique(t)):
            sel = np.ones(y.size, bool) if math.isnan(when) else t == when
            n = int(sel.sum())
            T = float(z2[sel].sum())
            band = tuple(float(x) / n for x in stats.chi2.ppf([(1 - level) / 2, (1 + level) / 2],
                                                              n))
            groups.append(GroupFit(m, float(when), n, T / n, band, float(stats.chi2.sf(T, n))))
    if not groups:
        raise ValueError("the tree's observed_data holds neither displacement nor velocity")
    return FitCheck(tuple(groups), level, draws)
