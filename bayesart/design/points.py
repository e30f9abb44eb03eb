r"""Where to measure: n tagged-MRI (or Doppler) points out of candidates.

Each candidate is a point of the operator's points of one modality, measured in
all three components at every time (``per_time``: a point at one time, so that
the times are chosen too); its Fisher information block is J_i^T J_i / sigma^2
with J_i the derivatives of its entries. The other modality's points are measured
anyway: their information is the design's base F_0.

The noise is the instrument's, not the design's: sigma^2 is fixed from the SNR
per entry over *all* candidates (mean of y^2 over them / 10^(SNR/10)), so that a
design which picks the points that move most is credited with their larger
signal, as a real examination would be. Random placement, the baseline, draws n
of the candidates uniformly (the scene draws its displacement points uniformly by
volume in the wall and muscle, section by section, and its velocity points in the
lumen). A Doppler candidate here is a point velocity; the beam component and the
sample volume of measured data (:mod:`bayesart.measure.files`) are not yet
candidates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from ..estimation.crlb import parameter_scales
from ..measure.dataset import noise_variances
from ..operators.protocol import ForwardOperator, HasJacobian, parse_theta
from .optimal import Design, criterion_value, optimal_design

__all__ = ["MODALITIES", "PointDesign", "design_points", "point_information", "relative_sd",
           "sd_along", "smallest_n", "snr_needed"]

MODALITIES = ("displacement", "velocity")


@dataclass(frozen=True)
class PointDesign:
    """Result of :func:`design_points`.

    Attributes
    ----------
    design : Design
        The chosen candidates, the criterion and its bounds.
    modality : str
        What the candidates measure (``displacement`` or ``velocity``).
    points : ndarray, shape (n, 3)
        The chosen points, m.
    times : ndarray, shape (n,)
        The time each chosen candidate is measured at, s; NaN for every time (a
        design of points, not of ``per_time`` pairs).
    parameters : tuple of str
    theta : ndarray, shape (m, k)
        Where the information was taken (one row: a local design; more: prior draws).
    noise : dict
        Per-entry noise variances used (``displacement`` fixed over all candidates).
    sd : ndarray, shape (k,)
        Cramér-Rao sd of each parameter at the design (at the first theta), relative
        to its scale (:func:`relative_sd`).
    random_sd : ndarray, shape (n_random, k)
        The same for random placements of n candidates.
    random_value : ndarray, shape (n_random,)
        The criterion of each random placement.
    seconds : float
        Time of the selection (greedy, exchanges and bound).
    blocks : ndarray, shape (m, N, k, k)
        Each candidate's information, per theta.
    base : ndarray, shape (m, k, k)
        The information of what is measured anyway (the other modality).
    """

    design: Design
    modality: str
    points: np.ndarray
    times: np.ndarray
    parameters: tuple[str, ...]
    theta: np.ndarray
    noise: dict
    sd: np.ndarray
    random_sd: np.ndarray
    random_value: np.ndarray
    seconds: float
    blocks: np.ndarray = field(repr=False)
    base: np.ndarray = field(repr=False)

    @property
    def random_median_sd(self) -> np.ndarray:
        """Median over the random placements of each parameter's relative sd."""
        return np.median(self.random_sd, axis=0)


def point_information(operator: ForwardOperator, theta, noise: Mapping[str, float],
                      modality: str = "displacement", per_time: bool = False
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Each candidate's Fisher block and the other modality's, at theta.

    Returns
    -------
    blocks : ndarray, shape (n_points, k, k), or (n_points * p, k, k) ``per_time``
        (candidate ``i p + j``: point i at time j).
    base : ndarray, shape (k, k)
        The information of the other modality's points.
    """
    if modality not in MODALITIES:
        raise ValueError(f"`modality` must be one of {MODALITIES}, but got {modality!r}")
    if not isinstance(operator, HasJacobian):
        raise TypeError("designing points needs an operator with a `jacobian` (the reduced "
                        f"operator), but got {type(operator).__name__}")
    J = dict(zip(MODALITIES, operator.jacobian(theta), strict=True))
    other = MODALITIES[1 - MODALITIES.index(modality)]
    Jc, Jo = J[modality], J[other]
    k = Jc.shape[-1]
    if per_time:
        blocks = np.einsum("natk,natl->ntkl", Jc, Jc).reshape(-1, k, k)
    else:
        blocks = np.einsum("natk,natl->nkl", Jc, Jc)
    base = (np.einsum("natk,natl->kl", Jo, Jo) / noise[other] if Jo.size
            else np.zeros((k, k)))
    return blocks / noise[modality], base


def relative_sd(F: np.ndarray, theta: np.ndarray, parameters) -> np.ndarray:
    """Cramér-Rao sd of each parameter from the Fisher information ``F``, relative to its scale.

    The scale is :func:`~bayesart.estimation.crlb.parameter_scales`: theta's value for the
    moduli and alpha, one length unit (z0, r0) or one radian (phi0) for the centre, whose
    value has no natural origin (phi0 = 0 is the default centre).
    """
    d = np.sqrt(np.diag(F))
    if np.any(d == 0):
        return np.full(len(theta), np.inf)
    C = np.linalg.inv(F / np.outer(d, d)) / np.outer(d, d)
    return np.sqrt(np.clip(np.diag(C), 0, None)) / parameter_scales(theta, parameters)


def design_points(operator: ForwardOperator, n: int, snr_db: Mapping[str, float],
                  modality: str = "displacement", per_time: bool = False, theta=None,
                  draws=None, criterion: str = "D", target: str | None = None,
                  n_random: int = 20, seed: int = 0, exchange: bool = True) -> PointDesign:
    """Choose ``n`` of the operator's points that make theta best determined.

    Parameters
    ----------
    operator : ForwardOperator
        With a jacobian (the reduced operator), whose points of ``modality`` are the
        candidates (build it for a scene with many ``measurements.displacement_points``,
        or velocity points).
    n : int
        Candidates to choose.
    snr_db : mapping
        Per-entry SNR of each modality (``displacement``, ``velocity``), dB.
    modality : {"displacement", "velocity"}
        What the candidates measure; the other modality's points are measured anyway.
    per_time : bool
        Candidates are (point, time) pairs, so that the times are chosen too.
    theta : array_like or mapping, optional
        Where to design (the scene's values by default): a local design.
    draws : array_like, shape (m, k), optional
        Prior draws instead: a Bayesian design averages the criterion over them; the
        noise is fixed at the first.
    criterion : {"D", "A", "c"}
    target : str, optional
        The parameter whose variance ``"c"`` minimizes.
    n_random : int
        Random placements of ``n`` candidates to compare with.
    seed : int
        Of the random placements.
    exchange : bool
        Exchange passes after the greedy selection.

    Returns
    -------
    PointDesign
    """
    params = tuple(operator.parameters)
    if draws is None:
        fixed = operator.scene.parameter_values
        values = parse_theta({} if theta is None else theta, params, fixed)
        T = np.array([[values[p] for p in params]])
    else:
        T = np.atleast_2d(np.asarray(draws, dtype=float))
        if T.shape[1] != len(params):
            raise ValueError(f"`draws` must have shape (m, {len(params)}) {params}, but got "
                             f"{T.shape}")
    if target is not None and target not in params:
        raise ValueError(f"`target` must be one of the free parameters {params}, but got "
                         f"{target!r}")
    if not (isinstance(n_random, int) and n_random >= 0):
        raise ValueError(f"`n_random` must be an integer >= 0, but got {n_random!r}")
    if modality not in MODALITIES:
        raise ValueError(f"`modality` must be one of {MODALITIES}, but got {modality!r}")
    points = (operator.displacement_points if modality == "displacement"
              else operator.velocity_points)
    p = len(operator.times)
    n_cand = len(points) * (p if per_time else 1)
    if not (isinstance(n, int | np.integer) and 1 <= n <= n_cand):
        raise ValueError(f"`n` must be an integer in [1, {n_cand}] (the candidates), "
                         f"but got {n!r}")
    noise = noise_variances(operator.predict(T[0]), snr_db)
    blocks, base = zip(*(point_information(operator, t, noise, modality, per_time)
                         for t in T), strict=True)
    B, F0 = np.array(blocks), np.array(base)
    start = time.perf_counter()
    scale = parameter_scales(T[0], params)
    d = optimal_design(B, int(n), criterion, base=F0, scale=scale,
                       target=None if target is None else params.index(target),
                       exchange=exchange)
    seconds = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    rsd, rval = [], []
    for _ in range(n_random):
        pick = rng.choice(n_cand, int(n), replace=False)
        F = F0 + B[:, pick].sum(axis=1)
        rsd.append(relative_sd(F[0], T[0], params))
        rval.append(float(criterion_value(F, criterion, scale, None if target is None
                                          else params.index(target)).mean()))
    where = d.chosen // p if per_time else d.chosen
    when = (np.asarray(operator.times)[d.chosen % p] if per_time
            else np.full(len(d.chosen), np.nan))
    return PointDesign(d, modality, points[where], when, params, T, noise,
                       relative_sd(d.information[0], T[0], params),
                       np.array(rsd).reshape(-1, len(params)), np.array(rval), seconds, B, F0)


def sd_along(order: np.ndarray, blocks: np.ndarray, base: np.ndarray, theta: np.ndarray,
             parameters) -> np.ndarray:
    """Relative Cramér-Rao sd after each of the candidates ``order`` is added: (len, k).

    ``blocks`` (N, k, k) and ``base`` (k, k) at one theta; row j is the design of the
    first j + 1 candidates.
    """
    F = base[None] + np.cumsum(blocks[np.asarray(order)], axis=0)
    return np.array([relative_sd(f, theta, parameters) for f in F])


def smallest_n(sd_path: np.ndarray, target_sd: float) -> int | None:
    """The first n (1-based) whose sd meets ``target_sd``, None when none does."""
    ok = np.flatnonzero(np.asarray(sd_path) <= target_sd)
    return int(ok[0]) + 1 if ok.size else None


def snr_needed(sd: float, snr_db: float, target_sd: float) -> float:
    """The SNR (dB) at which a Cramér-Rao sd of ``sd`` at ``snr_db`` becomes ``target_sd``.

    The bound's sd is proportional to the noise sd, 10^(-SNR/20).
    """
    if not (sd > 0 and target_sd > 0 and math.isfinite(sd)):
        raise ValueError(f"`sd` and `target_sd` must be positive and finite, but got {sd}, "
                         f"{target_sd}")
    return float(snr_db + 20 * math.log10(sd / target_sd))
