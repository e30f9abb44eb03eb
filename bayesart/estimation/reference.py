"""The approximation-error model of a scene's reduced operator against a reference model.

The reference is the data-generating model of ``data.source = "finer"``: the
scene's full-order model with every element size times ``FINER_FACTOR``. Each
prior draw costs one reference solve, cached on disk by scene and draw as the
synthetic data are (:func:`~bayesart.estimation.data.noise_free`), so an
interrupted build resumes and a second run costs only the reduced predictions.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from ..likelihood.model_error import MODALITIES, ModelError
from ..operators.protocol import ForwardOperator
from ..scene import Scene
from .data import FINER_FACTOR, noise_free

if TYPE_CHECKING:  # posterior imports estimation
    from ..posterior.priors import Priors

__all__ = ["REFERENCES", "scene_model_error"]

REFERENCES = ("finer",)


def scene_model_error(scene: Scene, model: ForwardOperator, priors: Priors, draws: int = 20,
                      seed: int = 0, energy: float = 0.9999, reference: str = "finer",
                      say: Callable[[str], None] | None = None) -> ModelError:
    """The discrepancy of ``model`` to the scene's reference model over ``draws`` prior draws.

    Parameters
    ----------
    scene : Scene
        Its points and times are the model's.
    model : ForwardOperator
        The operator the likelihood uses (the reduced operator).
    priors : Priors
        Of ``model.parameters``: where the draws come from.
    draws, seed : int
    energy : float
        Fraction of the discrepancy's variance the covariance keeps.
    reference : {"finer"}
    say : callable, optional
        Progress lines.

    Returns
    -------
    ModelError
    """
    if reference not in REFERENCES:
        raise ValueError(f"`reference` must be one of {REFERENCES}, but got {reference!r}")
    if not (isinstance(draws, int) and draws >= 2):
        raise ValueError(f"`draws` must be an integer >= 2, but got {draws!r}")
    say = say or (lambda s: None)
    start = time.perf_counter()
    params = tuple(model.parameters)
    T = priors.ordered(params).sample(np.random.default_rng(seed), draws)
    E = {m: [] for m in MODALITIES}
    for i, t in enumerate(T):
        t0 = time.perf_counter()
        ref, _ = noise_free(scene, dict(zip(params, t.tolist(), strict=True)), source="finer")
        own = model.predict(t)
        for m in MODALITIES:
            E[m].append(np.asarray(getattr(ref, m)).ravel() - np.asarray(getattr(own, m)).ravel())
        say(f"  reference draw {i + 1}/{draws} [{time.perf_counter() - t0:.1f} s]")
    name = f"finer full-order model (element sizes x {FINER_FACTOR})"
    return ModelError.from_discrepancies({m: np.array(E[m]) for m in MODALITIES}, name, energy,
                                         seconds=time.perf_counter() - start)
