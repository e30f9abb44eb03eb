r"""Datasets: measurements with their noise variances (and the truth, when simulated).

Noise follows the per-entry signal-to-noise ratio of each modality,

    SNR = 10 log10(mean(y^2) / sigma^2),

with the mean over all entries (points, directions, times) of the noise-free
data. The thesis writes SNR = 10 log10(sum ||y||^2 / sigma^2) (its eq. 5.3,
5.4) with its sigma^2 the noise power of the whole vector at one time instant,
(1/p) sum_j ||e_j||^2 (eq. 5.1, 4.34), that is 3 n times the per-entry
variance. Its SNR is therefore the per-entry SNR plus 10 log10 p: +6 dB at the
p = 4 time instants of the default scene, whatever the number of points.
``SNR = inf`` is noise-free data.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..cache import save_npz
from .measurements import Measurements
from .observation import Observation

if TYPE_CHECKING:
    from ..likelihood.model_error import ModelError, RowError

__all__ = ["MODALITIES", "Dataset", "add_noise", "measurements_from_arrays", "noise_variances"]

MODALITIES = ("displacement", "velocity")


@dataclass(frozen=True)
class Dataset:
    """Measured or simulated data with the noise variances that go with them.

    Attributes
    ----------
    measurements : Measurements
        Noisy values at the points and times (SI).
    noise : dict
        Per-entry noise variance of ``"displacement"`` (m^2) and ``"velocity"``
        (m^2/s^2); 0 for noise-free data, ``nan`` when unknown (measured data).
    truth : dict or None
        The parameters the data were simulated with (``G_s`` Pa, ``alpha`` per
        length_unit^2).
    snr_db : dict
        SNR of each modality used to draw the noise (``inf``: noise-free).
    source : str
        ``"finer"``, ``"same"``, ``"operator"`` or ``"measured"``.
    seed : int or None
        Seed of the noise draw.
    clean : Measurements or None
        The noise-free values the noise was added to.
    observation : Observation or None
        What was measured, when it is not every entry of ``measurements`` (measured
        files: components, beams, sample volumes, missing values, per-entry sds).
    counts : dict or None
        For a file: ``{modality: {"entries": rows, "used": finite values}}``.
    file : str or None
        The file the data were read from.
    model_error : ModelError or None
        The approximation-error model the likelihood adds to the noise
        (:mod:`bayesart.likelihood.model_error`; not written by :meth:`save`).
    """

    measurements: Measurements
    noise: dict[str, float]
    truth: dict[str, float] | None = None
    snr_db: dict[str, float] = field(default_factory=dict)
    source: str = "measured"
    seed: int | None = None
    clean: Measurements | None = None
    observation: Observation | None = None
    counts: dict[str, dict[str, int]] | None = None
    file: str | None = None
    model_error: ModelError | None = None

    @cached_property
    def observed(self) -> Observation:
        """The observation operator: the file's, or every finite entry of ``measurements``.

        Computed once per dataset, so that every misfit of it shares one projection.
        """
        if self.observation is not None:
            return self.observation
        return Observation.entries(self.measurements)

    @cached_property
    def row_error(self) -> RowError | None:
        """The approximation-error model on the observed rows (None without one), computed once."""
        if self.model_error is None:
            return None
        return self.model_error.on(self.observed, self.noise)

    @property
    def n_entries(self) -> dict[str, int]:
        """Number of measured scalars of each modality (missing values not counted)."""
        if self.observation is not None:
            return self.observation.n_entries
        return {"displacement": int(np.isfinite(self.measurements.displacement).sum()),
                "velocity": int(np.isfinite(self.measurements.velocity).sum())}

    def save(self, path: str | Path) -> Path:
        """Write the dataset to ``path`` (``.npz``, atomically)."""
        path = Path(path)
        m = self.measurements
        arrays = {"times": m.times, "displacement": m.displacement, "velocity": m.velocity,
                  "displacement_points": m.displacement_points,
                  "velocity_points": m.velocity_points,
                  "noise": np.array([self.noise[k] for k in MODALITIES]),
                  "snr_db": np.array([self.snr_db.get(k, np.nan) for k in MODALITIES]),
                  "source": np.array(self.source), "seed": np.array(-1 if self.seed is None
                                                                     else self.seed)}
        if self.truth is not None:
            arrays["truth_names"] = np.array(list(self.truth), dtype="U8")
            arrays["truth_values"] = np.array(list(self.truth.values()), dtype=float)
        if self.clean is not None:
            arrays["clean_displacement"] = self.clean.displacement
            arrays["clean_velocity"] = self.clean.velocity
        save_npz(path, arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a dataset written by :meth:`save`, or measured data in the same layout.

        Required arrays: ``times`` (p,), ``displacement`` (n_u, 3, p), ``velocity``
        (n_v, 3, p), ``displacement_points`` (n_u, 3), ``velocity_points``
        (n_v, 3), all SI; ``noise`` (variances of displacement and velocity) is
        optional. Shapes and finiteness are checked; the error names the array.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"dataset file {path} does not exist")
        try:
            with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
                a = {k: f[k] for k in f.files}
        except Exception as exc:  # zip, header or dtype problems of a bad file
            raise ValueError(f"dataset file {path} cannot be read as .npz: {exc}") from None
        for k in ("times", "displacement", "velocity", "displacement_points", "velocity_points"):
            if k not in a:
                raise ValueError(f"dataset file {path} lacks the array {k!r}")
        meas = measurements_from_arrays(a, str(path))
        noise = {k: math.nan for k in MODALITIES}
        if "noise" in a:
            v = _floats(a, "noise", str(path))
            if v.shape != (2,) or np.any(v < 0) or np.any(np.isinf(v)):
                raise ValueError(f"`noise` in {path} must be two finite variances >= 0 "
                                 f"(displacement, velocity; nan: unknown), but got {v}")
            noise = dict(zip(MODALITIES, v.tolist(), strict=True))
        truth = None
        if "truth_names" in a:
            truth = dict(zip(a["truth_names"].tolist(), a["truth_values"].tolist(), strict=True))
        snr = (dict(zip(MODALITIES, a["snr_db"].tolist(), strict=True)) if "snr_db" in a else {})
        clean = None
        if "clean_displacement" in a:
            clean = Measurements(meas.times, a["clean_displacement"], a["clean_velocity"],
                                 meas.displacement_points, meas.velocity_points)
        seed = int(a["seed"]) if "seed" in a and int(a["seed"]) >= 0 else None
        return cls(meas, noise, truth, snr, str(a.get("source", "measured")), seed, clean)


def _floats(a: Mapping[str, np.ndarray], key: str, where: str) -> np.ndarray:
    """``a[key]`` as floats; an array of another kind is refused by name."""
    x = np.asarray(a[key])
    if x.dtype.kind not in "biuf":
        raise ValueError(f"`{key}` in {where} must hold numbers, but has dtype {x.dtype}")
    return x.astype(float)


def measurements_from_arrays(a: Mapping[str, np.ndarray], where: str,
                             allow_missing: bool = False) -> Measurements:
    """Measurements from arrays, with shapes and finiteness checked (errors name the array).

    With ``allow_missing``, ``nan`` values (not points or times) are missing entries.
    """
    t = _floats(a, "times", where)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"`times` in {where} must be a non-empty 1-D array, but has shape "
                         f"{t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"`times` in {where} must be finite, but got {t.tolist()}")
    p = t.size
    out = {"times": t}
    for k, pts in (("displacement", "displacement_points"), ("velocity", "velocity_points")):
        x = _floats(a, pts, where)
        x = x.reshape(-1, 3) if x.size == 0 else x
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"`{pts}` in {where} must have shape (n, 3), but has {x.shape}")
        y = _floats(a, k, where)
        if y.size == 0 and len(x) == 0:
            y = y.reshape(0, 3, p)
        if y.shape != (len(x), 3, p):
            raise ValueError(f"`{k}` in {where} must have shape ({len(x)}, 3, {p}) to match "
                             f"`{pts}` and `times`, but has {y.shape}")
        for name, arr in ((k, y), (pts, x)):
            if allow_missing and name == k:
                if np.any(np.isinf(arr)):
                    bad = np.argwhere(np.isinf(arr))[0]
                    raise ValueError(f"`{name}` in {where} has an infinite value at index "
                                     f"{tuple(int(i) for i in bad)}")
                if arr.size and not np.isfinite(arr).any():
                    raise ValueError(f"`{name}` in {where}: every value is missing (nan)")
                continue
            if not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                raise ValueError(f"`{name}` in {where} has a non-finite value at index "
                                 f"{tuple(int(i) for i in bad)}")
        out[k], out[pts] = y, x
    if out["displacement"].size + out["velocity"].size == 0:
        raise ValueError(f"{where} holds no displacement and no velocity values")
    return Measurements(**out)


def noise_variances(clean: Measurements, snr_db: Mapping[str, float]) -> dict[str, float]:
    """Per-entry noise variances sigma^2 = mean(y^2) / 10^(SNR/10) of each modality."""
    out = {}
    for k in MODALITIES:
        y = np.asarray(getattr(clean, k))
        snr = float(snr_db[k])
        if math.isnan(snr):
            raise ValueError(f"`snr_db[{k!r}]` must be a number of dB or inf, but got nan")
        out[k] = 0.0 if (y.size == 0 or math.isinf(snr) and snr > 0) else \
            float(np.mean(y**2)) / 10 ** (snr / 10)
        if math.isinf(out[k]):
            raise ValueError(f"`snr_db[{k!r}]` = {snr} gives infinite noise")
    return out


def add_noise(clean: Measurements, noise: Mapping[str, float],
              rng: np.random.Generator) -> Measurements:
    """``clean`` plus independent Gaussian noise of the given per-entry variances."""
    values = {}
    for k in MODALITIES:
        y = np.asarray(getattr(clean, k))
        values[k] = y + np.sqrt(noise[k]) * rng.standard_normal(y.shape)
    return Measurements(clean.times, values["displacement"], values["velocity"],
                        clean.displacement_points, clean.velocity_points)
