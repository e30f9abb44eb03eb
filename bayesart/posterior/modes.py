r"""The modes of a posterior sample: where its mass lies, and how much lies in each.

The spot's location can have several modes (a mirror angle when the measurement points
are nearly symmetric). The draws, standardized per coordinate, are split where the
sample is empty: single-linkage clustering cut at ``gap`` times the 99th percentile of
the nearest-neighbour distance. Inside a mode, however curved (the (G_s, alpha) ridge),
neighbours chain it together; between modes the nearest draws are many neighbour spacings
apart. Each mode is reported with its share of the draws (its posterior mass), its mean
and sd, and its highest log density.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial import cKDTree

__all__ = ["Mode", "find_modes"]


@dataclass(frozen=True)
class Mode:
    """One mode of a posterior sample.

    Attributes
    ----------
    mass : float
        Its share of the draws.
    mean, sd : dict
        Per parameter, over its draws.
    best : dict
        The draw of highest log density in it.
    log_prob : float
        That log density.
    """

    mass: float
    mean: dict[str, float]
    sd: dict[str, float]
    best: dict[str, float]
    log_prob: float

    def as_dict(self) -> dict:
        """For a run's summary."""
        return {"mass": self.mass, "mean": self.mean, "sd": self.sd, "best": self.best,
                "log_prob": self.log_prob}


def find_modes(draws: np.ndarray, log_prob: np.ndarray, names, max_draws: int = 4000,
               gap: float = 4.0, min_mass: float = 0.005, seed: int = 0) -> list[Mode]:
    """The modes of ``draws`` (n, k) with their masses, largest first.

    Parameters
    ----------
    draws : ndarray, shape (n, k)
        Posterior draws (in the coordinates the modes are to be told apart in).
    log_prob : ndarray, shape (n,)
    names : sequence of str
    max_draws : int
        A random subset of this many draws is clustered (the linkage is O(n^2)).
    gap : float
        A cut at this many 99th-percentile nearest-neighbour distances.
    min_mass : float
        Clusters below this share are not reported as modes (stray draws); the masses of
        the modes reported then sum to less than 1.
    """
    X = np.asarray(draws, dtype=float)
    lp = np.asarray(log_prob, dtype=float)
    if X.ndim != 2 or len(X) != len(lp) or X.shape[1] != len(names) or len(X) < 10:
        raise ValueError(f"`draws` must have shape (n >= 10, {len(names)}) and `log_prob` "
                         f"shape (n,), but got {X.shape} and {lp.shape}")
    if len(X) > max_draws:
        keep = np.random.default_rng(seed).choice(len(X), max_draws, replace=False)
        X, lp = X[keep], lp[keep]
    scale = X.std(axis=0)
    scale[scale == 0] = 1.0
    Z = (X - X.mean(axis=0)) / scale
    d, _ = cKDTree(Z).query(Z, k=2)
    cut = gap * float(np.quantile(d[:, 1], 0.99))
    labels = (fcluster(linkage(Z, "single"), t=cut, criterion="distance") if cut > 0
              else np.ones(len(Z), dtype=int))
    modes = []
    for lab in np.unique(labels):
        inside = labels == lab
        mass = float(inside.mean())
        if mass < min_mass:
            continue
        Xi, li = X[inside], lp[inside]
        top = int(np.argmax(li))
        modes.append(Mode(mass=mass,
                          mean=dict(zip(names, Xi.mean(axis=0).tolist(), strict=True)),
                          sd=dict(zip(names, Xi.std(axis=0).tolist(), strict=True)),
                          best=dict(zip(names, Xi[top].tolist(), strict=True)),
                          log_prob=float(li[top])))
    return sorted(modes, key=lambda m: -m.mass)
