"""The approximation-error model of a scene's reduced operator against a reference model.

Two references, both of the finer scene (every element size times ``FINER_FACTOR``,
the data-generating model of ``data.source = "finer"``):

- ``"finer"``: its full-order model. Each prior draw costs one solve (about 50 s on
  the default scene), cached on disk by scene and draw as the synthetic data are
  (:func:`~bayesart.estimation.data.noise_free`), so an interrupted build resumes
  and a second run costs only the reduced predictions;
- ``"finer-reduced"``: its reduced operator, built once at the run's tolerance and
  cached like any other, whose own error (the greedy's target) is small against the
  gap it measures; then a draw costs two reduced predictions, and hundreds are cheap.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from ..likelihood.model_error import MODALITIES, ModelError
from ..operators.protocol import ForwardOperator
from ..reduced import ReducedOperator
from ..scene import Scene
from .data import FINER_FACTOR, finer_scene, noise_free
from .finite_strain import FiniteStrainModel

if TYPE_CHECKING:  # posterior imports estimation
    from ..posterior.priors import Priors

__all__ = ["REFERENCES", "finer_operator", "plan_model_error", "scene_model_error"]

REFERENCES = ("finer", "finer-reduced", "finite-strain")


def scene_model_error(scene: Scene, model: ForwardOperator, priors: Priors, draws: int = 20,
                      seed: int = 0, energy: float = 0.9999, reference: str = "finer",
                      say: Callable[[str], None] | None = None, tol: float = 1e-6,
                      conditional: bool = False, finer: ForwardOperator | None = None
                      ) -> ModelError:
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
    reference : {"finer", "finer-reduced", "finite-strain"}
        ``"finite-strain"``: the scene's own full-order model with the wall's
        finite-strain nonlinearity (about two minutes a draw on the default scene, cached
        by draw like ``"finer"``; :mod:`bayesart.estimation.finite_strain`).
    say : callable, optional
        Progress lines.
    tol : float
        The finer reduced operator's tolerance (``"finer-reduced"``).
    conditional : bool
        The conditional (enhanced) model, whose mean follows the model's predictions
        (:meth:`ModelError.fit`), instead of a constant mean.
    finer : ForwardOperator, optional
        The finer reduced operator when it is already built (``"finer-reduced"``).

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
    A, E = {m: [] for m in MODALITIES}, {m: [] for m in MODALITIES}
    if reference == "finer-reduced":
        finer = finer or finer_operator(scene, params, priors, tol, say)
        predict = finer.predict
        name = (f"finer reduced operator (element sizes x {FINER_FACTOR}, basis "
                f"{finer.size}, tol {tol:g})")
    else:
        # the finite-strain model, made once on the first draw not in the cache
        make = functools.cache(lambda: FiniteStrainModel(scene)) \
            if reference == "finite-strain" else None

        def predict(t):
            return noise_free(scene, dict(zip(params, t.tolist(), strict=True)),
                              source=reference, model=make)[0]
        name = (f"finer full-order model (element sizes x {FINER_FACTOR})"
                if reference == "finer" else
                "full-order model with the wall at finite strain (neo-Hookean)")
    for i, t in enumerate(T):
        t0 = time.perf_counter()
        ref, own = predict(t), model.predict(t)
        for m in MODALITIES:
            A[m].append(np.asarray(getattr(own, m)).ravel())
            E[m].append(np.asarray(getattr(ref, m)).ravel() - A[m][-1])
        if reference != "finer-reduced":
            say(f"  reference draw {i + 1}/{draws} [{time.perf_counter() - t0:.1f} s]")
    A, E = ({m: np.array(d[m]) for m in MODALITIES} for d in (A, E))
    if conditional:
        return ModelError.fit(A, E, name, energy, seconds=time.perf_counter() - start)
    return ModelError.from_discrepancies(E, name, energy, seconds=time.perf_counter() - start)


def finer_operator(scene: Scene, parameters: tuple, priors: Priors, tol: float,
                   say: Callable[[str], None] | None = None) -> ReducedOperator:
    """The reduced operator of the finer scene over the priors' box (built once, cached)."""
    say = say or (lambda s: None)
    return ReducedOperator.build(finer_scene(scene), parameters=parameters, box=priors.box(),
                                 tol=tol, progress=lambda s: say(f"  finer: {s}"))


def plan_model_error(scene: Scene, model: ForwardOperator, config: Any, priors: Priors,
                     say: Callable[[str], None]) -> tuple[ModelError | None, dict | None]:
    """The plan's ``[likelihood]`` error model (None when ``model_error = "none"``) and its summary.

    ``config`` is the plan's typed view (:attr:`bayesart.plan.Plan.config`; its
    ``likelihood`` and ``reduced`` sections).
    """
    le = config.likelihood
    if le.model_error == "none":
        return None, None
    start = time.perf_counter()
    say(f"approximation error ({le.model_error}): {le.draws} prior draws of the "
        f"{le.reference} reference")
    err = scene_model_error(scene, model, priors, le.draws, le.seed, le.energy,
                            le.reference, say=say, tol=config.reduced.tol,
                            conditional=le.model_error == "conditional")
    info = err.summary() | {"seconds": time.perf_counter() - start}
    features = (f", conditional on {info['features']['displacement']} and "
                f"{info['features']['velocity']} features of the predictions"
                if info["conditional"] else "")
    say(f"approximation error: rank {info['rank']['displacement']} (displacement) and "
        f"{info['rank']['velocity']} (velocity){features}; sd per entry "
        f"{info['sd']['displacement']:.3g} m and {info['sd']['velocity']:.3g} m/s "
        f"[{info['seconds']:.1f} s]")
    return err, info
