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

Both models share the scene's G_0: the comparison asks whether the data need a spot on
a wall whose healthy modulus is known.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .measure.dataset import Dataset
from .posterior import LogPosterior, Priors, bayes_factor, grid_posterior, nested_evidence
from .reduced import ReducedOperator
from .scene import Scene

__all__ = ["check_healthy_in_prior", "compare_with_healthy", "healthy_theta"]


def healthy_theta(scene: Scene, priors: Priors, parameters: tuple[str, ...]) -> np.ndarray:
    """The parameters of the healthy wall: G_s = G_0, the others at their prior medians."""
    G_0 = scene.values["wall.shear_modulus"]["G_0"]
    return np.array([G_0 if p == "G_s" else float(priors[p].ppf(0.5)) for p in parameters])


def check_healthy_in_prior(scene: Scene, priors: Priors) -> None:
    """Refuse a G_s prior whose support leaves out G_0 (the healthy wall would be outside)."""
    G_0 = scene.values["wall.shear_modulus"]["G_0"]
    lo, hi = priors["G_s"].support
    if not lo <= G_0 <= hi:
        raise ValueError(f"plan key `evidence.compare` = 'healthy' evaluates the model at G_s = "
                         f"G_0 = {G_0:g} Pa (scene key `wall.shear_modulus.G_0`), but the prior "
                         f"`parameters.G_s` has support [{lo:g}, {hi:g}]: widen it to hold G_0")


def compare_with_healthy(rom: ReducedOperator, data: Dataset, priors: Priors, scene: Scene,
                         ev: dict, noise: str, likelihood: str, checkpoint: Path | None,
                         say: Callable[[str], None]) -> dict:
    """The evidence of both models, their Bayes factor and the probability of a spot.

    ``ev`` holds the plan's [evidence] values. Returns the summary's ``evidence`` entry.
    """
    names = tuple(rom.parameters)
    log_post = LogPosterior(rom, data, priors, noise)
    theta = healthy_theta(scene, log_post.priors, names)[None, :]
    healthy = float(log_post.log_likelihood_of(theta)[0])
    start = time.perf_counter()
    nested = nested_evidence(rom, data, priors, noise=noise, likelihood=likelihood,
                             n_live=ev["live_points"], dlogz=ev["dlogz"], seed=ev["seed"],
                             checkpoint=checkpoint)
    bf = bayes_factor(nested.log_evidence, nested.log_evidence_err, healthy, 0.0,
                      ev["prior_odds"])
    say(f"evidence: one spot log Z = {nested.log_evidence:.2f} +- "
        f"{nested.log_evidence_err:.2f} (dynesty, {nested.n_calls} likelihood calls, "
        f"{nested.wall_s:.1f} s); healthy wall {healthy:.2f}; log Bayes factor "
        f"{bf['log_bayes_factor']:.2f}, P(spot) = {bf['probability']:.4g}")
    out = {"compare": "healthy", "healthy_theta": dict(zip(names, theta[0].tolist(),
                                                            strict=True)),
           "log_evidence": {"spot": nested.log_evidence, "healthy": healthy},
           "log_evidence_err": {"spot": nested.log_evidence_err, "healthy": 0.0},
           "information_nats": nested.information, "live_points": nested.n_live,
           "likelihood_calls": nested.n_calls, "nested_s": nested.wall_s,
           "prior_odds": ev["prior_odds"], **bf, "grid": None}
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
