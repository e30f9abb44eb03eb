r"""Model evidence by nested sampling (dynesty), for comparing models of the same data.

The evidence of a model M with free parameters theta is

    Z = p(y | M) = int L(theta) pi(theta) dtheta,

and the Bayes factor of two models is the ratio of their evidences. Nested sampling
(Skilling 2006) integrates it over the prior's mass: it keeps ``n_live`` points drawn
from the prior above a rising likelihood contour and shrinks the contour's prior
volume by about exp(-1 / n_live) per step. dynesty's static sampler does it here, with
multi-ellipsoid bounds (which hold several modes) and the prior transform from the unit
cube given by each prior's quantile function; an angle (``phi0``) is periodic in it when
its prior spans the whole turn (over a window it is not: u = 0 and u = 1 differ).

L is the misfit's log-likelihood as :class:`~bayesart.posterior.LogPosterior` defines it,
the same function :func:`~bayesart.posterior.grid_posterior` integrates for its own
``log_evidence``, which is the check of this one with one or two free parameters. With
known noise L is the normalized density of the data (the per-entry weights and an
approximation-error model's log det included), so Z is a probability density of the data
and compares across weightings and error models; with
``noise = "marginal"`` (the variances integrated out under Jeffreys' improper prior) Z
is defined up to a factor shared by every model of the same dataset, which a Bayes
factor cancels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..measure.dataset import Dataset
from ..operators.protocol import ForwardOperator
from ..scene.parameters import PERIODIC
from .density import LogPosterior
from .priors import Priors

__all__ = ["NestedEvidence", "bayes_factor", "nested_evidence", "periodic_coordinates"]


@dataclass(frozen=True)
class NestedEvidence:
    """Result of :func:`nested_evidence`.

    Attributes
    ----------
    parameters : tuple of str
    log_evidence, log_evidence_err : float
        log Z and dynesty's estimate of its standard error (the statistical error of the
        shrinkage, from the information H: about sqrt(H / n_live)).
    information : float
        H = int p(theta | y) log(p(theta | y) / pi(theta)), nats: how much the data
        narrowed the prior.
    samples : ndarray, (n, k)
        The dead and final live points.
    weights : ndarray, (n,)
        Their posterior weights (summing to 1).
    n_live, n_calls : int
    wall_s : float
    """

    parameters: tuple[str, ...]
    log_evidence: float
    log_evidence_err: float
    information: float
    samples: np.ndarray
    weights: np.ndarray
    n_live: int
    n_calls: int
    wall_s: float

    @property
    def mean(self) -> dict[str, float]:
        """Posterior mean of each parameter."""
        m = self.weights @ self.samples
        return dict(zip(self.parameters, (float(v) for v in m), strict=True))

    @property
    def sd(self) -> dict[str, float]:
        """Posterior standard deviation of each parameter."""
        m = self.weights @ self.samples
        v = self.weights @ (self.samples - m) ** 2
        return dict(zip(self.parameters, (float(np.sqrt(x)) for x in v), strict=True))

    def interval(self, prob: float = 0.9) -> dict[str, tuple[float, float]]:
        """Equal-tailed credible interval of each parameter (weighted quantiles)."""
        if not 0 < prob < 1:
            raise ValueError(f"`prob` must be in (0, 1), but got {prob}")
        out = {}
        for i, p in enumerate(self.parameters):
            order = np.argsort(self.samples[:, i])
            F = np.cumsum(self.weights[order])
            q = np.interp([(1 - prob) / 2, (1 + prob) / 2], F, self.samples[order, i])
            out[p] = (float(q[0]), float(q[1]))
        return out


def nested_evidence(operator: ForwardOperator, data: Dataset, priors: Priors,
                    noise: str = "known", likelihood: str = "exact", n_live: int = 500,
                    dlogz: float = 0.01, seed: int = 0,
                    checkpoint: str | Path | None = None) -> NestedEvidence:
    """The log evidence of the model (operator, priors) for ``data``, by nested sampling.

    Parameters
    ----------
    operator : ForwardOperator
    data : Dataset
    priors : Priors or mapping
        One proper prior per free parameter of ``operator``.
    noise : {"known", "marginal"}
        As in :func:`~bayesart.posterior.sample_posterior`; sampled variances would be
        parameters with improper priors, which an evidence cannot have.
    likelihood : {"exact", "interpolated"}
        As in :class:`~bayesart.posterior.LogPosterior`.
    n_live : int
        Live points: the error of log Z falls as 1 / sqrt(n_live).
    dlogz : float
        Stop when the live points could add at most this much to log Z.
    seed : int
        Of the sampler's ``numpy.random.Generator``.
    checkpoint : path, optional
        dynesty's checkpoint file, written every minute; a run that finds one resumes
        from it (same operator, data and priors).

    Returns
    -------
    NestedEvidence
    """
    import dynesty  # a dependency of the evidence only

    if not isinstance(priors, Priors):
        priors = Priors(priors)
    if noise not in ("known", "marginal"):
        raise ValueError(f"`noise` must be 'known' or 'marginal' for an evidence, but got "
                         f"{noise!r}")
    if not isinstance(n_live, int | np.integer) or n_live < 10:
        raise ValueError(f"`n_live` must be an integer >= 10, but got {n_live!r}")
    if not (isinstance(dlogz, int | float) and 0 < dlogz <= 10):
        raise ValueError(f"`dlogz` must be in (0, 10], but got {dlogz!r}")
    log_post = LogPosterior(operator, data, priors, noise, likelihood=likelihood)
    names = tuple(operator.parameters)
    log_lik, transform = _LogLikelihood(log_post), _PriorTransform(log_post.priors)

    periodic = periodic_coordinates(log_post.priors, names) or None
    path = None if checkpoint is None else str(checkpoint)
    start = time.perf_counter()
    if path is not None and Path(path).exists():
        sampler = dynesty.NestedSampler.restore(path)
        sampler.run_nested(dlogz=dlogz, print_progress=False, checkpoint_file=path, resume=True)
    else:
        sampler = dynesty.NestedSampler(log_lik, transform, len(names), nlive=n_live,
                                        periodic=periodic, rstate=np.random.default_rng(seed))
        sampler.run_nested(dlogz=dlogz, print_progress=False, checkpoint_file=path)
    res = sampler.results
    logw = np.asarray(res["logwt"]) - float(res["logz"][-1])
    w = np.exp(logw - np.max(logw))
    return NestedEvidence(
        parameters=names, log_evidence=float(res["logz"][-1]),
        log_evidence_err=float(res["logzerr"][-1]),
        information=float(res["information"][-1]), samples=np.asarray(res["samples"]),
        weights=w / w.sum(), n_live=int(n_live), n_calls=int(np.sum(res["ncall"])),
        wall_s=time.perf_counter() - start)


def periodic_coordinates(priors: Priors, names) -> list[int]:
    """The coordinates dynesty may wrap: an angle whose prior spans exactly one turn.

    dynesty's periodic boundary glues u = 0 to u = 1, that is the prior's two ends. They
    are the same angle only when the support is one turn long: over a window (less than
    2 pi), a longer interval or an unbounded prior they are different angles.
    """
    out = []
    for i, p in enumerate(names):
        if p in PERIODIC:
            lo, hi = priors[p].support
            if math.isfinite(hi - lo) and abs((hi - lo) - 2 * math.pi) <= 1e-9 * 2 * math.pi:
                out.append(i)
    return out


class _LogLikelihood:
    """log L(theta) of one point (picklable, for dynesty's checkpoints)."""

    def __init__(self, log_post: LogPosterior):
        self.log_post = log_post

    def __call__(self, x: np.ndarray) -> float:
        return float(self.log_post.log_likelihood_of(x)[0])


class _PriorTransform:
    """The unit cube to the priors, by their quantile functions (picklable)."""

    def __init__(self, priors: Priors):
        self.priors = [priors[p] for p in priors.parameters]

    def __call__(self, u: np.ndarray) -> np.ndarray:
        return np.array([float(p.ppf(ui)) for p, ui in zip(self.priors, u, strict=True)])


def bayes_factor(log_z_1: float, err_1: float, log_z_0: float, err_0: float,
                 prior_odds: float = 1.0) -> dict[str, float]:
    """The Bayes factor log B_10 = log Z_1 - log Z_0, its error, and P(model 1 | y).

    ``prior_odds`` is P(M_1) / P(M_0). The errors add in quadrature (independent runs).
    """
    if not (prior_odds > 0 and math.isfinite(prior_odds)):
        raise ValueError(f"`prior_odds` must be positive and finite, but got {prior_odds!r}")
    log_b = log_z_1 - log_z_0
    log_odds = log_b + math.log(prior_odds)
    return {"log_bayes_factor": log_b, "log_bayes_factor_err": math.hypot(err_1, err_0),
            "probability": 1.0 / (1.0 + math.exp(-log_odds)) if log_odds > -700 else 0.0}
