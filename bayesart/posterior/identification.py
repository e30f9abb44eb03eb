r"""Did the data identify each parameter? The posterior's contraction from its prior.

For each parameter, in the coordinate its prior is sampled in (log x for the log
priors),

    contraction = 1 - Var_posterior / Var_prior,

near 1 when the data pin the parameter down, near 0 when the posterior is still its
prior (Schad, Betancourt and Vasishth 2021). A spot far from every measurement point
leaves its centre and width at their priors: the run then says so, instead of
reporting a confident value. The verdicts:

===================  ======================  ==========================================
contraction          posterior sd / prior's  verdict
===================  ======================  ==========================================
>= 0.9               <= 0.32                 identified
[0.5, 0.9)           (0.32, 0.71]            weakly identified
< 0.5                > 0.71                  not identified (the prior speaks)
===================  ======================  ==========================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .priors import Priors

__all__ = ["IDENTIFIED", "WEAK", "Identification", "identification", "prior_sd"]

IDENTIFIED = 0.9
WEAK = 0.5


@dataclass(frozen=True)
class Identification:
    """The contraction of each parameter and its verdict.

    Attributes
    ----------
    contraction : dict
        1 - posterior variance / prior variance, in the sampling coordinates.
    verdict : dict
        "identified", "weakly identified" or "not identified".
    message : str
    """

    contraction: dict[str, float]
    verdict: dict[str, str]
    message: str

    def as_dict(self) -> dict:
        """For a run's summary."""
        return {"contraction": self.contraction, "verdict": self.verdict,
                "message": self.message}


def prior_sd(priors: Priors, name: str, n: int = 20000) -> float:
    """The prior's sd of ``name`` in its sampling coordinate (midpoint rule over quantiles)."""
    u = (np.arange(n) + 0.5) / n
    x = priors.to_sampling(np.column_stack([priors[p].ppf(u) for p in priors.parameters]))
    return float(np.std(x[:, priors.parameters.index(name)]))


def identification(draws: np.ndarray, priors: Priors) -> Identification:
    """The contraction and verdict of each parameter from posterior ``draws`` (n, k).

    ``draws`` hold the parameters in the order of ``priors.parameters``.
    """
    X = np.atleast_2d(np.asarray(draws, dtype=float))
    if X.shape[1] != len(priors.parameters) or len(X) < 2:
        raise ValueError(f"`draws` must have shape (n >= 2, {len(priors.parameters)}), but got "
                         f"{X.shape}")
    U = priors.to_sampling(X)
    contraction, verdict = {}, {}
    for i, p in enumerate(priors.parameters):
        c = 1.0 - float(np.var(U[:, i])) / prior_sd(priors, p) ** 2
        contraction[p] = c
        verdict[p] = ("identified" if c >= IDENTIFIED else
                      "weakly identified" if c >= WEAK else "not identified")
    weak = [p for p in priors.parameters if verdict[p] != "identified"]
    message = ("every parameter is identified (posterior sd at most 0.32 of the prior's)"
               if not weak else "; ".join(
                   f"{p} is {verdict[p]}: its posterior sd is {np.sqrt(max(1 - contraction[p], 0)):.2f} "
                   "of its prior's" for p in weak)
               + (" (the data say little about it: its interval is mostly the prior's)"
                  if any(verdict[p] == "not identified" for p in weak) else ""))
    return Identification(contraction, verdict, message)
