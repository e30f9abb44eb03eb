r"""The lumen pressure's time course: the thesis's cosine, or a measured trace.

The inlet pressure is p_in(t) = A w(t) and the outlet pressure (A - Delta p) w(t), with A
``load.pressure_amplitude`` and Delta p ``load.axial_pressure_drop``. By default

    w(t) = 3/2 - cos(2 pi t / T) / 2                       (thesis eq. 3.1),

and with ``load.pressure_file`` (a CSV of ``time`` in s and ``pressure`` in Pa over
one period T, header row required) w(t) = p(t) / A with p the periodic cubic spline
through the trace, so that p_in is the measured pressure. Its first and second
derivatives are the spline's.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

__all__ = ["read_pressure_trace", "waveform"]


def waveform(scene, t, derivative: int = 0) -> np.ndarray:
    """w(t), or its ``derivative``-th time derivative (0, 1 or 2), at the times ``t`` (s)."""
    ld = scene.config.load
    T = ld.period
    t = np.asarray(t, dtype=float)
    if ld.pressure_file is not None:
        spline = _spline(str(ld.pressure_file), float(T), Path(ld.pressure_file).stat()
                         .st_mtime_ns)
        A = ld.pressure_amplitude
        return spline(np.mod(t, T), derivative) / A
    k = 2 * math.pi / T
    if derivative == 0:
        return 1.5 - 0.5 * np.cos(k * t)
    if derivative == 1:
        return 0.5 * k * np.sin(k * t)
    return 0.5 * k**2 * np.cos(k * t)


def read_pressure_trace(path: str | Path, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and pressures (Pa) of a trace over one period, checked (errors name the key).

    The times must increase from 0 and stay within the period; the pressures be finite
    and positive. A last time equal to the period must repeat the first pressure (the
    trace is periodic); otherwise the first value closes the period.
    """
    key = "scene key `load.pressure_file`"
    path = Path(path)
    try:
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{key}: cannot read {path} as a CSV of time, pressure with a header "
                         f"row: {exc}") from None
    if a.shape[1] != 2 or len(a) < 4:
        raise ValueError(f"{key}: {path} must hold two columns (time s, pressure Pa) and at "
                         f"least 4 rows, but has shape {a.shape}")
    t, p = a[:, 0], a[:, 1]
    if not (np.all(np.isfinite(a)) and np.all(p > 0)):
        raise ValueError(f"{key}: {path} must hold finite times and positive pressures")
    if t[0] != 0 or np.any(np.diff(t) <= 0) or t[-1] > period * (1 + 1e-12):
        raise ValueError(f"{key}: the times of {path} must increase from 0 to at most "
                         f"`load.period` = {period:g} s, but run {t[0]:g}..{t[-1]:g}")
    if abs(t[-1] - period) <= 1e-12 * period:
        if abs(p[-1] - p[0]) > 1e-9 * abs(p[0]):
            raise ValueError(f"{key}: the trace is periodic, so its value at the period "
                             f"({p[-1]:g} Pa) must repeat the first ({p[0]:g} Pa)")
        p = p.copy()
        p[-1] = p[0]
    else:
        t, p = np.append(t, period), np.append(p, p[0])
    return t, p


@functools.lru_cache(maxsize=8)
def _spline(path: str, period: float, mtime: int) -> CubicSpline:
    t, p = read_pressure_trace(path, period)
    return CubicSpline(t, p, bc_type="periodic")
