"""Is there a stiff spot at all? The evidence of the one-spot model against the healthy wall.

The plan's model frees the spot (G_s and its other parameters, G_0 the scene's). The
healthy wall, G = G_0 everywhere, is the same model at G_s = G_0, where no other spot
parameter has any effect (the stiffening's amplitude G_s - G_0 is zero): it has no free
parameter, and its evidence is its likelihood there, exactly. The one-spot model's
evidence is an integral over its prior, by nested sampling
(:func:`~bayesart.posterior.nested_evidence`), checked with one or two free parameters
by the dense grid's (:attr:`~bayesart.posterior.GridPosterior.log_evidence`). Their
difference is the log Bayes factor; with the plan's prior odds it gives the posterior
probability that the wall has a spot.

With G_0 fixed both models share the scene's: the comparison asks whether the data need
a spot on a wall whose healthy modulus is known. A plan that frees G_0 asks whether they
need a spot on a wall whose healthy modulus is itself unknown: the healthy model then
has G_0 as its one free parameter, with the same prior, and its evidence is a
one-dimensional integral over the prior's quantile, by an adaptive midpoint rule
(:func:`healthy_evidence`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .measure.dataset import Dataset
from .posterior import LogPosterior, Priors, bayes_factor, grid_posterior, nested_evidence
from .reduced import ReducedOperator
from .scene import Scene

__all__ = ["check_healthy_in_prior", "compare_with_healthy", "healthy_evidence", "healthy_theta"]


def healthy_theta(scene: Scene, priors: Priors, parameters: tuple[str, ...],
                  G_0: np.ndarray | float | None = None) -> np.ndarray:
    """Rows of the healthy wall's parameters: G_s = G_0, the others at their prior medians.

    ``G_0`` (one value or an array of them, when it is free) defaults to the scene's.
    """
    G = np.atleast_1d(scene.config.wall.shear_modulus.G_0 if G_0 is None else G_0)
    rows = np.tile([float(priors[p].ppf(0.5)) if p not in ("G_s", "G_0") else 0.0
                    for p in parameters], (len(G), 1))
    for i, p in enumerate(parameters):
        if p in ("G_s", "G_0"):
            rows[:, i] = G
    return rows


def check_healthy_in_prior(scene: Scene, priors: Priors) -> None:
    """Refuse a G_s prior whose support leaves out the healthy G_0.

    That is the scene's G_0, or the support of G_0's prior when it is free.
    """
    lo, hi = priors["G_s"].support
    if "G_0" in priors.parameters:
        g_lo, g_hi = priors["G_0"].support
        if not lo <= g_lo < g_hi <= hi:
            raise ValueError(f"plan key `evidence.compare` = 'healthy' with G_0 free evaluates "
                             f"the model at G_s = G_0 over the support of `parameters.G_0`, "
                             f"[{g_lo:g}, {g_hi:g}], but the prior `parameters.G_s` has "
                             f"support [{lo:g}, {hi:g}]: widen it to hold that of G_0")
        return
    G_0 = scene.config.wall.shear_modulus.G_0
    if not lo <= G_0 <= hi:
        raise ValueError(f"plan key `evidence.compare` = 'healthy' evaluates the model at G_s = "
                         f"G_0 = {G_0:g} Pa (scene key `wall.shear_modulus.G_0`), but the prior "
                         f"`parameters.G_s` has support [{lo:g}, {hi:g}]: widen it to hold G_0")


def healthy_evidence(log_post: LogPosterior, scene: Scene, n: int = 2000) -> dict:
    """The healthy model's log evidence, exactly or as a one-dimensional integral.

    With G_0 fixed it is the likelihood at the healthy wall. With G_0 free it is
    log of the integral over u in (0, 1) of L(G_0 = F^-1(u)), F the CDF of G_0's prior:
    a midpoint rule of ``n // 4`` points locates where the likelihood lives (within
    50 nats of its largest value), then ``n`` midpoints over that range of u give the
    integral; the same rule with half the points gives ``spread``, the difference.

    Returns
    -------
    dict
        ``log_evidence``, ``spread`` (0 when exact), ``G_0`` (the healthy G_0 of the
        largest likelihood) and ``theta`` (the healthy parameters there).
    """
    priors, names = log_post.priors, tuple(log_post.op.parameters)
    if "G_0" not in names:
        theta = healthy_theta(scene, priors, names)
        return {"log_evidence": float(log_post.log_likelihood_of(theta)[0]), "spread": 0.0,
                "G_0": float(scene.config.wall.shear_modulus.G_0), "theta": theta[0]}
    prior = priors["G_0"]

    def loglik(u):
        return log_post.log_likelihood_of(healthy_theta(scene, priors, names, prior.ppf(u)))

    def midpoint(lo, hi, m):
        u = lo + (np.arange(m) + 0.5) * (hi - lo) / m
        ll = loglik(u)
        return float(np.logaddexp.reduce(ll) + np.log((hi - lo) / m)), u, ll

    _, u, ll = midpoint(0.0, 1.0, max(n // 4, 50))
    keep = np.flatnonzero(ll > ll.max() - 50)
    step = u[1] - u[0]
    lo, hi = max(u[keep[0]] - step, 0.0), min(u[keep[-1]] + step, 1.0)
    fine, u, ll = midpoint(lo, hi, n)
    half, _, _ = midpoint(lo, hi, n // 2)
    best = float(prior.ppf(u[int(np.argmax(ll))]))
    return {"log_evidence": fine, "spread": abs(fine - half), "G_0": best,
            "theta": healthy_theta(scene, priors, names, best)[0]}


def compare_with_healthy(rom: ReducedOperator, data: Dataset, priors: Priors, scene: Scene,
                         ev: Any, noise: str, likelihood: str, checkpoint: Path | None,
                         say: Callable[[str], None]) -> dict:
    """The evidence of both models, their Bayes factor and the probability of a spot.

    ``ev`` is the plan's ``[evidence]`` section (``plan.config.evidence``). Returns the
    summary's ``evidence`` entry.
    """
    names = tuple(rom.parameters)
    log_post = LogPosterior(rom, data, priors, noise)
    h = healthy_evidence(log_post, scene)
    healthy = h["log_evidence"]
    start = time.perf_counter()
    nested = nested_evidence(rom, data, priors, noise=noise, likelihood=likelihood,
                             n_live=ev.live_points, dlogz=ev.dlogz, seed=ev.seed,
                             checkpoint=checkpoint)
    bf = bayes_factor(nested.log_evidence, nested.log_evidence_err, healthy, h["spread"],
                      ev.prior_odds)
    say(f"evidence: one spot log Z = {nested.log_evidence:.2f} +- "
        f"{nested.log_evidence_err:.2f} (dynesty, {nested.n_calls} likelihood calls, "
        f"{nested.wall_s:.1f} s); healthy wall {healthy:.2f}"
        + (f" (G_0 free, most likely {h['G_0']:.4g} Pa)" if "G_0" in names else "")
        + f"; log Bayes factor "
        f"{bf['log_bayes_factor']:.2f}, P(spot) = {bf['probability']:.4g}")
    out = {"compare": "healthy", "healthy_theta": dict(zip(names, h["theta"].tolist(),
                                                            strict=True)),
           "healthy_G_0_free": "G_0" in names,
           "log_evidence": {"spot": nested.log_evidence, "healthy": healthy},
           "log_evidence_err": {"spot": nested.log_evidence_err, "healthy": h["spread"]},
           "information_nats": nested.information, "live_points": nested.n_live,
           "likelihood_calls": nested.n_calls, "nested_s": nested.wall_s,
           "prior_odds": ev.prior_odds, **bf, "grid": None}
    if len(names) <= 2:  # the check: the dense grid's log Z of the same integrand
        t = time.perf_counter()
        grid = grid_posterior(rom, data, priors, noise=noise, likelihood=likelihood)
        gap = nested.log_evidence - grid.log_evidence
        out["grid"] = {"log_evidence": grid.log_evidence, "spread": grid.log_evidence_spread,
                       "seconds": time.perf_counter() - t, "nested_minus_grid": gap,
                       "in_sd": gap / nested.log_evidence_err}
        say(f"  the dense grid's log Z = {grid.log_evidence:.2f}: nested sampling is "
            f"{gap:+.3f} ({gap / nested.log_evidence_err:+.2f} of its sd) from it")
    out["seconds"] = time.perf_counter() - start
    return out
