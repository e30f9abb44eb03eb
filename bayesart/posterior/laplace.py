"""The Laplace approximation of the posterior, in the sampling coordinates."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize as so

from ..estimation import Dataset, cramer_rao, estimate
from ..estimation.crlb import SINGULAR_COND
from ..operators.protocol import ForwardOperator, Tiled
from .density import COORDINATES, LogPosterior, SamplingCoordinates
from .priors import Priors
from .results import Posterior

__all__ = ["Laplace", "laplace"]


@dataclass(frozen=True)
class Laplace:
    """Gaussian approximation of the posterior at its mode, in the sampling coordinates.

    The Gaussian is of u, each parameter in its prior's coordinate (log alpha for a
    log-uniform prior, see :class:`~bayesart.posterior.density.SamplingCoordinates`),
    where the prior is flat or normal and the posterior closest to a Gaussian; in a
    log coordinate it implies a log-normal distribution of the parameter.

    Attributes
    ----------
    mode : ndarray
        The mode of the posterior density of u, in the parameters' units.
    cov : ndarray
        Covariance of u: the inverse of the Hessian of -log p(u | data) at the mode
        (central differences, steps a twentieth of the Fisher-information sd).
    parameters : tuple of str
    transforms : tuple of str
        Each parameter's coordinate (``"identity"`` or ``"log"``).
    noise : dict
        The noise variances used for the mode and the curvature alike.
    """

    mode: np.ndarray
    cov: np.ndarray
    parameters: tuple[str, ...]
    transforms: tuple[str, ...] = ()
    noise: dict = field(default_factory=dict)

    @property
    def theta(self) -> dict[str, float]:
        """The mode by name, as every result gives theta."""
        return dict(zip(self.parameters, np.asarray(self.mode, dtype=float).tolist(), strict=True))

    def _logs(self) -> np.ndarray:
        t = self.transforms or ("identity",) * len(self.parameters)
        return np.array([x == "log" for x in t])

    @property
    def mode_sampling(self) -> np.ndarray:
        """The mode in sampling coordinates (log of the log parameters)."""
        return np.where(self._logs(), np.log(np.abs(self.mode)), self.mode)

    @property
    def sd_sampling(self) -> np.ndarray:
        """Standard deviations in sampling coordinates."""
        return np.sqrt(np.diag(self.cov))

    @property
    def sd(self) -> np.ndarray:
        """Standard deviations of the parameters themselves (log-normal where u is a log)."""
        s = self.sd_sampling.copy()
        logs = self._logs()
        # log-normal of median exp(u): sd = exp(u) sqrt(exp(s^2) - 1) exp(s^2 / 2)
        s[logs] = self.mode[logs] * np.sqrt(np.expm1(s[logs] ** 2)) * np.exp(s[logs] ** 2 / 2)
        return s

    def compare(self, posterior: Posterior) -> dict[str, dict[str, float]]:
        """Differences to the sampled posterior, in the sampling coordinates.

        ``mean_difference_in_sd``: (posterior mean - mode) over the posterior sd;
        ``sd_ratio``: Laplace sd over posterior sd; ``sd_ratio_natural``: the same of
        the parameters themselves.
        """
        out = {}
        logs = self._logs()
        for i, p in enumerate(self.parameters):
            x = posterior.draws[:, posterior.names.index(p)]
            u = np.log(x) if logs[i] else x
            sd = float(np.std(u, ddof=1))
            out[p] = {"mean_difference_in_sd": float((np.mean(u) - self.mode_sampling[i]) / sd),
                      "sd_ratio": float(self.sd_sampling[i] / sd),
                      "sd_ratio_natural": float(self.sd[i] / posterior.sd[p])}
        return out


def laplace(operator: ForwardOperator, data: Dataset, priors: Priors | Mapping,
            noise: dict[str, float] | None = None, start=None, coordinates: str = "prior") -> Laplace:
    """Laplace approximation in the sampling coordinates: the mode, and the inverse Hessian.

    Parameters
    ----------
    operator : ForwardOperator
    data : Dataset
    priors : Priors or mapping
    noise : dict, optional
        Noise variances, used both to find the mode and for the curvature. By
        default the dataset's; when those are unknown (not positive), the variances
        the maximum-likelihood estimate finds.
    start : array_like, optional
        Where the mode search starts (by default a least-squares estimate).
    coordinates : {"prior", "natural"}
        Approximate in each prior's own coordinate (log alpha for a log-uniform
        prior; the default, as the sampler moves) or in the parameters as they are.

    Returns
    -------
    Laplace

    Raises
    ------
    ValueError
        When the mode lies on the prior's bound, or the curvature scaled to unit
        diagonal is not positive definite there.
    """
    if coordinates not in COORDINATES:
        raise ValueError(f"`coordinates` must be one of {COORDINATES}, but got {coordinates!r}")
    if not isinstance(priors, Priors):
        priors = Priors(priors)
    priors = priors.ordered(operator.parameters)
    active = [m for m, n in data.n_entries.items() if n > 0]
    if noise is None:
        noise = dict(data.noise)
        if not all(noise.get(m, math.nan) > 0 for m in active):  # unknown: the MLE's
            noise = dict(estimate(operator, data, method="mle", box=priors.box()).noise)
    noise = {m: float(v) for m, v in noise.items()}
    bad = [m for m in active if not (noise.get(m, math.nan) > 0)]
    if bad:
        raise ValueError(f"`noise[{bad[0]!r}]` must be a positive variance for the Laplace "
                         f"approximation, but got {noise.get(bad[0])}")
    known = dataclasses.replace(data, noise=noise)
    coords = SamplingCoordinates(LogPosterior(operator, known, priors, "known"),
                                 natural=coordinates == "natural")
    box = priors.box()
    names = operator.parameters
    lo = coords.sampling(np.array([[box[p][0] for p in names]]))[0]
    hi = coords.sampling(np.array([[box[p][1] for p in names]]))[0]
    scale = hi - lo
    if start is None:
        start = estimate(operator, known, method="ls-trust-region", box=box).x
    u0 = coords.sampling(np.asarray(start, dtype=float)[None, :])[0]
    s = _mode(coords, (u0 - lo) / scale, lo, scale)
    if isinstance(operator, Tiled):  # the mode and the curvature of one tile's density
        coords, s = _one_tile(operator, coords, known, priors, coordinates == "natural",
                              s, lo, scale)
    u = lo + s * scale
    edge = [p for p, x in zip(names, s, strict=True) if min(x, 1 - x) < 1e-6]
    if edge:
        raise ValueError(f"the Laplace approximation is not defined: the posterior mode lies on "
                         f"the prior's bound in {', '.join(edge)}")
    mode = coords.natural(u[None, :])[0]
    crb = cramer_rao(operator, mode, noise)
    # d theta / d u at the mode: the Fisher information in u is D I D; its scale sets the
    # steps of the Hessian of the log-posterior (the observed curvature, which the
    # Laplace approximation is: with misfitting data or a skewed posterior it is not the
    # expected one)
    D = np.array([m if t == "log" else 1.0 for m, t in zip(mode, coords.transforms,
                                                            strict=True)])
    H_fisher = crb.information * np.outer(D, D) + np.diag(_prior_curvature(priors, coords, u))
    scale_u = np.sqrt(np.clip(np.diag(H_fisher), 0, None))
    if not np.all(scale_u > 0):
        raise ValueError("the Laplace approximation is not defined: the data carry no "
                         f"information on a parameter at the mode ({crb.message})")
    H = _hessian(coords, u, 0.05 / scale_u)
    if not np.all(np.isfinite(H)):
        raise ValueError("the Laplace approximation is not defined: the posterior mode lies "
                         "within a twentieth of a standard deviation of the prior's bound")
    d = np.sqrt(np.clip(np.diag(H), 0, None))
    ev = np.linalg.eigvalsh(0.5 * (H + H.T) / np.outer(d, d)) if np.all(d > 0) else [0.0]
    if not ev[0] > ev[-1] / SINGULAR_COND:
        raise ValueError("the Laplace approximation is not defined: the curvature of the "
                         "log-posterior at its mode, scaled to unit diagonal, is not positive "
                         f"definite (smallest eigenvalue {ev[0]:.3g}; {crb.message})")
    cov = np.linalg.inv(H / np.outer(d, d)) / np.outer(d, d)
    return Laplace(mode=mode, cov=0.5 * (cov + cov.T), parameters=tuple(names),
                   transforms=coords.transforms, noise=noise)


def _mode(coords: SamplingCoordinates, s0: np.ndarray, lo: np.ndarray, scale: np.ndarray
          ) -> np.ndarray:
    """The posterior mode in the prior box scaled to [0, 1] (Nelder-Mead from ``s0``)."""
    res = so.minimize(lambda s: -float(coords(lo + s * scale)[0]), np.clip(s0, 0, 1),
                      method="Nelder-Mead", bounds=[(0, 1)] * len(s0),
                      options={"xatol": 1e-10, "fatol": 1e-12, "maxfev": 4000})
    return res.x


def _one_tile(operator: Tiled, coords: SamplingCoordinates, data: Dataset, priors: Priors,
              natural: bool, s: np.ndarray, lo: np.ndarray, scale: np.ndarray
              ) -> tuple[SamplingCoordinates, np.ndarray]:
    """The density of the tile that holds the mode, and that density's own mode.

    Across a tile's edge the tiled density jumps (by the tiles' approximation errors):
    a mode search can stop on the edge, and a Hessian differenced across it adds about
    jump / h^2 to the curvature (a jump of 0.06 nats made a unit Gaussian's Laplace sd
    0.20). One tile's density is smooth and extends a little past its box, so the mode
    and the curvature are both taken on it: from the tile of the tiled mode, and if that
    tile's own mode lies in another tile, that tile's (each tile at most once; a mode on
    the edge itself ends with the last tile tried). ``coords`` is the tiled density's.
    """
    def tile(x):
        return int(operator.tile_of(coords.natural((lo + x * scale)[None, :]))[0])

    i, tried, piece = tile(s), set(), coords
    while i not in tried:
        tried.add(i)
        piece = SamplingCoordinates(LogPosterior(operator.tiles[i], data, priors, "known"),
                                    natural=natural)
        s = _mode(piece, s, lo, scale)
        i = tile(s)
    return piece, s


def _hessian(f, u: np.ndarray, h: np.ndarray) -> np.ndarray:
    """-d^2 f / du^2 at ``u`` by central differences with steps ``h``, in one batched call."""
    k = len(u)
    E = np.diag(h)
    rows = [u]
    for i in range(k):
        rows += [u + E[i], u - E[i]]
    for i in range(k):
        for j in range(i + 1, k):
            rows += [u + E[i] + E[j], u + E[i] - E[j], u - E[i] + E[j], u - E[i] - E[j]]
    v = f(np.array(rows))
    H = np.zeros((k, k))
    for i in range(k):
        H[i, i] = -(v[1 + 2 * i] - 2 * v[0] + v[2 + 2 * i]) / h[i] ** 2
    n = 1 + 2 * k
    for i in range(k):
        for j in range(i + 1, k):
            pp, pm, mp, mm = v[n:n + 4]
            n += 4
            H[i, j] = H[j, i] = -(pp - pm - mp + mm) / (4 * h[i] * h[j])
    return H


def _prior_curvature(priors, coords, u: np.ndarray) -> np.ndarray:
    """-d^2/du^2 of log pi(theta(u)) + log |d theta / du| per coordinate, at ``u``.

    Zero for a prior flat in its coordinate (uniform; log-uniform in log); central
    differences otherwise (the priors are smooth).
    """
    out = np.zeros(len(u))
    for i, (p, t) in enumerate(zip(priors.parameters, coords.transforms, strict=True)):
        prior = priors[p]
        if t == "identity":
            out[i] = prior.curvature(u[i])
            continue

        def g(x, prior=prior):
            return float(prior.logpdf(math.exp(x))) + x

        h = 1e-4 * max(1.0, abs(u[i]))
        out[i] = -(g(u[i] + h) - 2 * g(u[i]) + g(u[i] - h)) / h**2
    return out
