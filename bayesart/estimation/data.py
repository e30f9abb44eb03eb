r"""Synthetic datasets: noise-free data of a finer (or the same) model, and noise.

The noise follows the per-entry SNR of each modality; its definition, and its offset
from the thesis's SNR, are in :mod:`bayesart.measure.dataset`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..cache import build_lock, cache_dir, load_npz, save_npz
from ..measure.dataset import MODALITIES, Dataset, add_noise, measurements_from_arrays, noise_variances
from ..measure.measurements import Measurements
from ..operators import FullOrderOperator
from ..operators.protocol import PARAMETERS, ForwardOperator, parse_theta
from ..scene import Scene
from .finite_strain import FiniteStrainModel

__all__ = ["FINER_FACTOR", "SOURCES", "finer_scene", "noise_free", "simulate"]

SOURCES = ("finer", "same", "finite-strain")
FINER_FACTOR = 0.75  # element sizes of the data-generating model, relative to the scene's


def finer_scene(scene: Scene, factor: float = FINER_FACTOR) -> Scene:
    """The scene with every element size multiplied by ``factor`` (same points, same truth).

    Every region is refined (``mesh.refinement``): the lumen, the wall, the muscle and
    the ball around the stiff spot; element counts grow about as ``factor``^-3.
    """
    return scene.with_values({"mesh.refinement": scene.config.mesh.refinement * factor})


def noise_free(scene: Scene, theta=None, source: str = "finer",
               operator: ForwardOperator | None = None,
               cache: bool = True, model: Callable[[], Any] | None = None
               ) -> tuple[Measurements, dict[str, float]]:
    """Noise-free measurements at ``theta`` (the scene's values by default) and the truth.

    ``source = "finer"`` predicts with a full-order model whose element sizes
    are ``FINER_FACTOR`` times the scene's (no inverse crime); ``"same"``
    with the scene's own full-order model, or with ``operator`` when given;
    ``"finite-strain"`` with the scene's own full-order model plus the wall's
    finite-strain nonlinearity (:class:`~bayesart.estimation.finite_strain.FiniteStrainModel`).
    Full-order results are cached on disk by scene and truth; ``model`` makes the
    data-generating model (all parameters free) on a cache miss, so a caller with many
    truths can build it once (``functools.cache``).
    """
    if source not in SOURCES:
        raise ValueError(f"`source` must be one of {SOURCES}, but got {source!r}")
    truth = parse_theta({} if theta is None else theta, PARAMETERS,
                        scene.parameter_values)
    if operator is not None:
        if source != "same":
            raise ValueError("an `operator` gives data of the model that inverts: pass "
                             f"source='same', not {source!r}")
        free = {k: truth[k] for k in operator.parameters}
        return operator.predict(free), truth
    model_scene = finer_scene(scene) if source == "finer" else scene
    # the noise-free values do not depend on the SNRs: one cache entry for every SNR
    # (the reference time enters the observation of measured data only; a pressure trace by
    # its content)
    f = model_scene.config.load.pressure_file
    trace = [] if f is None else [hashlib.sha256(Path(f).read_bytes()).hexdigest()]
    key = model_scene.with_values({"measurements.snr_db_velocity": 0.0,
                                   "measurements.snr_db_displacement": 0.0}
                                  ).digest(extra=["noise_free", truth, "3", *trace],
                                           ignore=("measurements.reference_time",))
    path = cache_dir("data") / f"{scene.name}-{source}-{key}.npz"

    def build():
        if model is not None:
            return model()
        if source == "finite-strain":
            return FiniteStrainModel(model_scene)
        return FullOrderOperator(model_scene, PARAMETERS)

    if not cache:
        return build().predict(truth), truth
    a = load_npz(path)
    if a is None:
        with build_lock(path):  # one process solves, the others wait and load
            a = load_npz(path)
            if a is None:
                pred = build().predict(truth)
                save_npz(path, {"times": pred.times, "displacement": pred.displacement,
                                "velocity": pred.velocity,
                                "displacement_points": pred.displacement_points,
                                "velocity_points": pred.velocity_points})
                return pred, truth
    return measurements_from_arrays(a, str(path)), truth


def simulate(scene: Scene, theta=None, seed: int | None = 0, source: str = "finer",
             operator: ForwardOperator | None = None, snr_db: Mapping[str, float] | None = None,
             clean: Measurements | None = None) -> Dataset:
    """Synthetic noisy data of ``scene`` at ``theta``.

    Parameters
    ----------
    scene : Scene
    theta : mapping or None
        Values of ``G_s`` (Pa) and ``alpha`` (per length_unit^2); the scene's
        values by default.
    seed : int or None
        Seed of the noise (``numpy.random.default_rng``).
    source : {"finer", "same"}
        The data-generating model (see :func:`noise_free`).
    operator : ForwardOperator, optional
        With ``source = "same"``, the operator that predicts the data.
    snr_db : mapping, optional
        ``{"displacement": dB, "velocity": dB}``; the scene's
        ``measurements.snr_db_*`` by default. ``inf`` gives noise-free data.
    clean : Measurements, optional
        Noise-free values computed before (skips the forward model; studies
        reuse one for many seeds).

    Returns
    -------
    Dataset
    """
    m = scene.config.measurements
    snr = {"displacement": m.snr_db_displacement, "velocity": m.snr_db_velocity}
    if snr_db is not None:
        bad = sorted(set(snr_db) - set(MODALITIES))
        if bad:
            raise ValueError(f"`snr_db` keys must be in {MODALITIES}, but got {bad[0]!r}")
        snr.update({k: float(v) for k, v in snr_db.items()})
    if clean is None:
        clean, truth = noise_free(scene, theta, source, operator)
    else:
        truth = parse_theta({} if theta is None else theta, PARAMETERS,
                        scene.parameter_values)
    noise = noise_variances(clean, snr)
    data = add_noise(clean, noise, np.random.default_rng(seed))
    return Dataset(data, noise, truth, snr, "operator" if operator is not None else source,
                   seed, clean)
