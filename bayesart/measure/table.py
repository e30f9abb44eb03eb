r"""Measured data as a long table, one row per measured scalar, and its observation operator.

The columns (every file format is read into them) are

==============  ======================================================================
``modality``    ``displacement`` or ``velocity``
``time``        s
``x, y, z``     the point, in the scene's ``length_unit``
``component``   ``x``, ``y``, ``z`` or ``beam`` (then ``bx, by, bz``: the beam's
                direction, normalised here)
``value``       SI (m, m/s); ``nan`` (or an empty CSV cell): missing, left out
``sigma``       the entry's noise sd, SI; ``nan`` (empty): unknown
``sample_radius``  optional: the Doppler sample volume's radius (scene units), 0: a point
==============  ======================================================================

A velocity with a sample radius R is the mean of the predicted velocity over the
ball of radius R about the point, clipped to the lumen: a degree-5 rule on the
sphere (14 directions, Lebedev) times a 3-node Gauss-Jacobi rule in r (weight r^2),
42 quadrature points exact for polynomials of degree 5 over the ball, of which those
outside the lumen are dropped and the weights renormalised. A displacement with
``measurements.reference_time`` set is u(t) - u(t_ref) (tagged MRI from its reference
frame, e.g. end-diastole).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import scipy.sparse as sp
from scipy.special import roots_jacobi

from ..scene import Scene
from ..scene.schema import LENGTH_UNITS
from .measurements import Measurements
from .observation import MODALITIES, Observation, Rows
from .points import lumen_radius_at

__all__ = ["COLUMNS", "COMPONENTS", "OPTIONAL_COLUMNS", "DataFileError", "observation_from_table",
           "sample_volume_rule"]

COLUMNS = ("modality", "time", "x", "y", "z", "component", "value", "sigma")
OPTIONAL_COLUMNS = ("bx", "by", "bz", "sample_radius")
COMPONENTS = ("x", "y", "z", "beam")
TEXT_COLUMNS = ("modality", "component")
POINT_TOL = 1e-9  # relative: points this close are one point


class DataFileError(ValueError):
    """A data file that cannot be used, with one line that names the file and what is wrong."""


def sample_volume_rule() -> tuple[np.ndarray, np.ndarray]:
    """Nodes (42, 3) in the unit ball and weights (summing to 1) of the ball's mean, degree 5."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) / math.sqrt(3)
    dirs = np.vstack([axes, corners])
    wdir = np.concatenate([np.full(6, 1 / 15), np.full(8, 3 / 40)])
    x, w = roots_jacobi(3, 0.0, 2.0)  # weight (1 + x)^2 on [-1, 1]: r^2 on [0, 1]
    r, wr = (1 + x) / 2, w / w.sum()
    nodes = (r[:, None, None] * dirs[None]).reshape(-1, 3)
    weights = (wr[:, None] * wdir[None]).ravel()
    return nodes, weights


def _fail(where: str, msg: str) -> DataFileError:
    return DataFileError(f"{where}: {msg}")


def _unit_hint(scene: Scene, xyz: np.ndarray) -> str:
    """' (they fit the geometry in <unit>: multiply by <factor>)' when another unit fits."""
    own = scene.config.scene.length_unit
    for name, size in LENGTH_UNITS.items():
        if name == own:
            continue
        factor = size / scene.unit
        if _outside(scene, xyz * factor, "any").sum() == 0:
            return (f"; they fit the geometry if read in {name}, not {own}: multiply them by "
                    f"{factor:g}")
    return ""


def _outside(scene: Scene, x: np.ndarray, where: str) -> np.ndarray:
    """Rows of ``x`` (scene units) outside the lumen (``"velocity"``), the solid or both."""
    if scene.config.geometry.kind == "mesh":  # located in the mesh by the operator
        return np.zeros(len(x), dtype=bool)
    u = scene.unit
    L = scene.config.geometry.length
    r = np.hypot(x[:, 0], x[:, 1])
    z = x[:, 2]
    tol = 1e-9 * L
    lumen = lumen_radius_at(scene, z * u) / u
    outer = scene.radii[-1] / u
    along = (z >= -tol) & (z <= L + tol)
    if where == "velocity":
        ok = along & (r < lumen)
    elif where == "displacement":
        ok = along & (r >= lumen * (1 - 1e-9)) & (r <= outer * (1 + 1e-9))
    else:
        ok = along & (r <= outer * (1 + 1e-9))
    return ~ok


def _column(table: Mapping[str, np.ndarray], name: str, where: str, n: int) -> np.ndarray:
    x = np.asarray(table[name])
    if name in TEXT_COLUMNS:
        return np.char.strip(np.char.lower(x.astype(str)))
    if x.dtype.kind not in "biuf":
        raise _fail(where, f"column `{name}` must hold numbers, but has {x.dtype}")
    if x.shape != (n,):
        raise _fail(where, f"column `{name}` has {x.shape} values, the others {n}")
    return x.astype(float)


def _shown(name: str) -> str:
    """A column name as a message shows it, control characters escaped.

    A quoted CSV header may hold a line break.
    """
    return name if name.isprintable() else repr(name)[1:-1]


def check_columns(names, where: str, optional: bool = True) -> None:
    """Refuse a table whose columns are not :data:`COLUMNS` (plus the optional ones) by name."""
    names = list(names)
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise _fail(where, f"missing column `{missing[0]}`; the columns are "
                           f"{', '.join(COLUMNS)} (and optionally {', '.join(OPTIONAL_COLUMNS)})")
    allowed = COLUMNS + (OPTIONAL_COLUMNS if optional else ())
    extra = [c for c in names if c not in allowed]
    if extra:
        raise _fail(where, f"unknown column `{_shown(extra[0])}`; allowed: {', '.join(allowed)}")
    dup = sorted({c for c in names if names.count(c) > 1})
    if dup:
        raise _fail(where, f"column `{_shown(dup[0])}` appears more than once")


def observation_from_table(table: Mapping[str, np.ndarray], scene: Scene, where: str
                           ) -> tuple[Observation, Measurements, dict[str, dict[str, int]]]:
    """The observation operator, the dense values and the entry counts of a long table.

    Parameters
    ----------
    table : mapping
        Column name -> array (see the module notes); every check names ``where``.
    scene : Scene
        Its ``length_unit``, geometry and ``measurements.reference_time``.
    where : str
        The file's name, for the errors.

    Returns
    -------
    observation : Observation
    dense : Measurements
        The values that are one predicted entry each (x, y, z components of points
        without a sample volume) at their place, ``nan`` elsewhere.
    counts : dict
        ``{modality: {"entries": rows in the file, "used": finite values}}``.

    Raises
    ------
    DataFileError
        Naming the file, the column and the row (1-based, after the header) at fault.
    """
    check_columns(list(table), where)
    n = len(np.asarray(table["modality"]))
    if n == 0:
        raise _fail(where, "the file holds no rows")
    col = {c: _column(table, c, where, n) for c in table}
    row = lambda i: f"row {int(i) + 1}"  # noqa: E731
    bad = np.flatnonzero(~np.isin(col["modality"], MODALITIES))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `modality` must be one of {MODALITIES}, but is "
                           f"{col['modality'][bad[0]]!r}")
    bad = np.flatnonzero(~np.isin(col["component"], COMPONENTS))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `component` must be one of {COMPONENTS}, but is "
                           f"{col['component'][bad[0]]!r}")
    for c in ("time", "x", "y", "z"):
        bad = np.flatnonzero(~np.isfinite(col[c]))
        if len(bad):
            raise _fail(where, f"{row(bad[0])}: `{c}` must be a finite number, but is "
                               f"{col[c][bad[0]]}")
    period = scene.config.load.period
    bad = np.flatnonzero((col["time"] < 0) | (col["time"] > period))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `time` must lie in the pressure record [0, "
                           f"`load.period` = {period:g}] s, but is {col['time'][bad[0]]}")
    value, sigma = col["value"], col["sigma"]
    bad = np.flatnonzero(np.isinf(value))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `value` must be finite (or empty: missing), but is "
                           f"{value[bad[0]]}")
    with np.errstate(over="ignore", under="ignore"):  # its square must be a normal number
        s2 = sigma**2
        usable = (sigma > 0) & np.isfinite(s2) & (s2 >= np.finfo(float).tiny)
    bad = np.flatnonzero(~(np.isnan(sigma) | usable))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `sigma` must be a positive finite sd whose square is "
                           f"a normal number (or empty: unknown), but is {sigma[bad[0]]}")
    beam = col["component"] == "beam"
    direction = np.zeros((n, 3))
    for a, c in enumerate("xyz"):
        direction[col["component"] == c, a] = 1.0
    if beam.any():
        absent = [c for c in ("bx", "by", "bz") if c not in col]
        if absent:
            raise _fail(where, f"`component` = 'beam' needs the columns bx, by, bz, but "
                               f"`{absent[0]}` is missing")
        b = np.column_stack([col["bx"], col["by"], col["bz"]])[beam]
        norm = np.linalg.norm(b, axis=1)
        ok = np.isfinite(norm) & (norm > 0)
        if not ok.all():
            i = np.flatnonzero(beam)[np.argmin(ok)]
            raise _fail(where, f"{row(i)}: the beam direction (bx, by, bz) must be finite and "
                               f"non-zero, but is {b[np.argmin(ok)].tolist()}")
        direction[beam] = b / norm[:, None]
    radius = col.get("sample_radius", np.zeros(n))
    bad = np.flatnonzero(~(np.isfinite(radius) & (radius >= 0)))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `sample_radius` must be >= 0 (scene units), but is "
                           f"{radius[bad[0]]}")
    bad = np.flatnonzero((radius > 0) & (col["modality"] != "velocity"))
    if len(bad):
        raise _fail(where, f"{row(bad[0])}: `sample_radius` is for velocity rows (a Doppler "
                           f"sample volume), but this row is {col['modality'][bad[0]]!r}")
    xyz = np.column_stack([col["x"], col["y"], col["z"]])
    for m in MODALITIES:
        rows = col["modality"] == m
        out = _outside(scene, xyz[rows], m)
        if out.any():
            i = np.flatnonzero(rows)[np.argmax(out)]
            unit = scene.config.scene.length_unit
            what = "the lumen" if m == "velocity" else "the wall or muscle"
            raise _fail(where, f"{row(i)}: the {m} point {xyz[i].tolist()} ({unit}) lies outside "
                               f"{what}{_unit_hint(scene, xyz[rows])}")
    counts = {}
    for m in MODALITIES:
        rows = col["modality"] == m
        used = rows & np.isfinite(value)
        counts[m] = {"entries": int(rows.sum()), "used": int(used.sum())}
        if rows.any() and not used.any():
            raise _fail(where, f"every {m} `value` is missing (nan or empty): the modality "
                               "carries nothing; drop its rows or give values")
        s = sigma[used]
        if 0 < np.isfinite(s).sum() < len(s):
            i = np.flatnonzero(used)[np.argmax(np.isnan(s))]
            raise _fail(where, f"{row(i)}: `sigma` is empty here but given on other {m} rows; "
                               "give it on every row of a modality or on none")
    if not any(counts[m]["used"] for m in MODALITIES):
        raise _fail(where, "the file holds no measured value")
    return _assemble(scene, col, xyz, direction, radius, where, counts)


def _assemble(scene, col, xyz, direction, radius, where, counts):
    ref = scene.config.measurements.reference_time
    value, sigma = col["value"], col["sigma"]
    times = np.unique(col["time"])
    if ref is not None and col["modality"].tolist().count("displacement"):
        times = np.unique(np.append(times, float(ref)))
    p = len(times)
    tindex = {t: j for j, t in enumerate(times)}
    nodes, qw = sample_volume_rule()
    size = scene.config.geometry.length
    rows_out, points_out, dense = {}, {}, {}
    for m in MODALITIES:
        keep = np.flatnonzero((col["modality"] == m) & np.isfinite(value))
        point = _PointSet(POINT_TOL * size)
        entries: list[tuple[int, int, int, float]] = []  # (row, point, time column, weight)
        for k, i in enumerate(keep):
            j = tindex[col["time"][i]]
            if m == "velocity" and radius[i] > 0:
                q = xyz[i] + radius[i] * nodes
                inside = ~_outside(scene, q, "velocity")
                if not inside.any():
                    raise _fail(where, f"row {i + 1}: the sample volume of radius {radius[i]} "
                                       "about the point lies outside the lumen")
                w = qw[inside] / qw[inside].sum()
                for x, wq in zip(q[inside], w, strict=True):
                    entries.append((k, point(x), j, wq))
            else:
                entries.append((k, point(xyz[i]), j, 1.0))
        pts = point.points
        n_pts = len(pts)
        r_idx, c_idx, vals = [], [], []
        for k, ip, j, wq in entries:
            for a in range(3):
                d = direction[keep[k], a]
                if d == 0.0:
                    continue
                r_idx.append(k)
                c_idx.append((3 * ip + a) * p + j)
                vals.append(wq * d)
                if m == "displacement" and ref is not None:
                    r_idx.append(k)
                    c_idx.append((3 * ip + a) * p + tindex[float(ref)])
                    vals.append(-wq * d)
        S = sp.csr_matrix((np.array(vals, dtype=float), (np.array(r_idx, dtype=np.int64),
                                                         np.array(c_idx, dtype=np.int64))),
                          shape=(len(keep), 3 * n_pts * p))
        S.sum_duplicates()
        S.eliminate_zeros()
        rows_out[m] = Rows(S, value[keep], sigma[keep])
        points_out[m] = (np.array(pts) * scene.unit).reshape(-1, 3)
        d = np.full(3 * n_pts * p, np.nan)
        one = np.flatnonzero(np.diff(S.indptr) == 1)  # rows of one entry ...
        one = one[S.data[S.indptr[one]] == 1.0]  # ... taken as it is
        d[S.indices[S.indptr[one]]] = value[keep][one]
        dense[m] = d.reshape(n_pts, 3, p)
    obs = Observation(times, points_out["displacement"], points_out["velocity"],
                      rows_out["displacement"], rows_out["velocity"])
    meas = Measurements(times, dense["displacement"], dense["velocity"],
                        points_out["displacement"], points_out["velocity"])
    return obs, meas, counts


class _PointSet:
    """Distinct points in order of first appearance (points within ``tol`` are one)."""

    def __init__(self, tol: float):
        self.tol = tol
        self.points: list[np.ndarray] = []
        self.index: dict[tuple, int] = {}

    def __call__(self, x) -> int:
        key = tuple(np.round(np.asarray(x) / self.tol).astype(np.int64).tolist())
        if key not in self.index:
            self.index[key] = len(self.points)
            self.points.append(np.asarray(x, dtype=float))
        return self.index[key]
