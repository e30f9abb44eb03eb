"""Reading and writing measured data: CSV (long format), NPZ and VTK (VTU, VTP) point data.

Every format is read into the long table of :mod:`bayesart.measure.table` and
checked there, so a file means the same whatever its format. Errors are one line
(:class:`~bayesart.measure.table.DataFileError`) naming the file and the column,
array or row at fault. Nothing is unpickled.

- **CSV**: a header row, then one row per measured scalar with the columns
  ``modality,time,x,y,z,component,value,sigma`` (optionally ``bx,by,bz`` and
  ``sample_radius``); empty ``value`` or ``sigma`` cells are missing values and
  unknown sds.
- **NPZ**: either the same columns as arrays (``modality`` and ``component`` as
  strings), or the dense layout of :meth:`bayesart.measure.Dataset.save`
  (``times``, ``displacement`` (n_u, 3, p), ``velocity`` (n_v, 3, p) and their
  ``*_points`` (n, 3) in m; ``nan``: missing), with optional per-entry sds
  ``displacement_sigma`` and ``velocity_sigma``.
- **VTU/VTK** (meshio) and **VTP** (ASCII PolyData, :mod:`bayesart.io.vtp`): one point
  per row of the long table; the point data hold the other columns (``modality`` as 0 =
  displacement, 1 = velocity; ``component`` as 0-3 = x, y, z, beam), the points the
  coordinates.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import math
from pathlib import Path

import meshio
import numpy as np

from ..cache import atomic_write_bytes, cache_dir, save_npz
from ..io.vtp import read_vtp, write_vtp
from ..scene import Scene
from .dataset import Dataset, measurements_from_arrays
from .measurements import Measurements
from .observation import MODALITIES, Observation
from .table import (
    COLUMNS,
    COMPONENTS,
    OPTIONAL_COLUMNS,
    TEXT_COLUMNS,
    DataFileError,
    check_columns,
    observation_from_table,
)

__all__ = ["FORMATS", "load_data", "load_for_plan", "read_table", "scene_for", "write_csv", "write_npz",
           "write_vtu"]

FORMATS = (".csv", ".npz", ".vtu", ".vtk", ".vtp")
DENSE_ARRAYS = ("times", "displacement", "velocity", "displacement_points", "velocity_points")
EMPTY_MEANS_NAN = ("value", "sigma", "bx", "by", "bz", "sample_radius")


def load_data(path: str | Path, scene: Scene) -> Dataset:
    """Measured data from ``path`` (CSV, NPZ, VTU/VTK/VTP), checked against ``scene``.

    The file's points, times and components define the measurement: the returned
    dataset's :attr:`~bayesart.measure.Dataset.observation` is the operator's
    observation, and its ``noise`` the reference variance of each modality whose
    sds the file gives (``nan``: unknown).

    Raises
    ------
    DataFileError
        One line naming the file and what is wrong with it.
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise DataFileError(f"{where}: no such data file")
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise DataFileError(f"{where}: unknown data format {suffix or '(no suffix)'!r}; "
                            f"allowed: {', '.join(FORMATS)}")
    arrays = _open_npz(path) if suffix == ".npz" else None
    table = _read_npz(path, arrays) if arrays is not None else read_table(path)
    if isinstance(table, Measurements):  # the dense NPZ layout, already in m and SI
        sigma = _dense_sigma(path, arrays, table)
        obs = Observation.entries(table, sigma)
        return _dataset(obs, table, {m: {"entries": int(np.size(getattr(table, m))),
                                         "used": obs.n_entries[m]} for m in MODALITIES},
                        where)
    obs, dense, counts = observation_from_table(table, scene, where)
    return _dataset(obs, dense, counts, where)


def load_for_plan(path: str | Path, scene: Scene, noise_treatment: str
                  ) -> tuple[Dataset, Scene]:
    """A data file and the scene at its points, for a plan's noise treatment.

    Read and checked before any numerics; known noise without the file's sds is refused,
    naming the plan key and the modality.
    """
    measured = load_data(path, scene)
    unknown = [m for m, n in measured.n_entries.items()
               if n and not math.isfinite(measured.noise[m])]
    if unknown and noise_treatment == "known":
        raise ValueError(f"plan key `noise.treatment` = 'known' needs the noise sds, but "
                         f"{path} gives no `sigma` for the {unknown[0]}: give them, or "
                         "use 'marginal' or 'sample'")
    return measured, scene_for(scene, measured.observed)


def scene_for(scene: Scene, observation: Observation) -> Scene:
    """``scene`` measuring at ``observation``'s points and times (its operators predict there).

    The points are written once to content-addressed ``.npy`` files in the cache
    (``$BAYESART_CACHE/points``, scene units) and named by
    ``measurements.*_points_file``; a modality without rows gets no points.
    """
    over: dict = {"measurements.times": [float(t) for t in observation.times]}
    for m in MODALITIES:
        x = np.asarray(getattr(observation, f"{m}_points"), dtype=float) / scene.unit
        if len(x) == 0 or observation.rows(m).size == 0:
            over[f"measurements.{m}_points"] = 0
            over[f"measurements.{m}_points_file"] = None
            continue
        blob = np.ascontiguousarray(x).tobytes()
        path = cache_dir("points") / f"{m}-{hashlib.sha256(blob).hexdigest()[:16]}.npy"
        if not path.is_file():
            buf = io.BytesIO()
            np.save(buf, x, allow_pickle=False)
            atomic_write_bytes(path, buf.getvalue())
        over[f"measurements.{m}_points_file"] = str(path)
        over[f"measurements.{m}_points"] = len(x)
    return scene.with_values(over)


def _dataset(obs: Observation, dense: Measurements, counts, where: str) -> Dataset:
    noise = {m: obs.rows(m).reference_variance for m in MODALITIES}
    return Dataset(dense, noise, source="measured", observation=obs,
                   counts=counts, file=where)


def read_table(path: Path) -> dict[str, np.ndarray] | Measurements:
    """The long table of a CSV, NPZ or VTK file (the dense NPZ layout as Measurements)."""
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _read_csv(path)
    if suffix == ".npz":
        return _read_npz(path, _open_npz(path))
    return _read_vtk(path)


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    where = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFileError(f"{where}: cannot be read as a CSV text file ({exc})") from None
    lines = [ln for ln in csv.reader(io.StringIO(text)) if ln and any(c.strip() for c in ln)]
    if not lines:
        raise DataFileError(f"{where}: empty file; a header row "
                            f"({','.join(COLUMNS)}) and data rows are expected")
    header = [h.strip().lower() for h in lines[0]]
    if all(_is_number(h) for h in header):
        raise DataFileError(f"{where}: the first row must be the header "
                            f"({','.join(COLUMNS)}), but it holds numbers")
    check_columns(header, where)
    cols: dict[str, list] = {h: [] for h in header}
    for n, ln in enumerate(lines[1:], start=1):
        if len(ln) != len(header):
            raise DataFileError(f"{where}: row {n} has {len(ln)} fields, the header "
                                f"{len(header)}")
        for h, cell in zip(header, ln, strict=True):
            cell = cell.strip()
            if h in TEXT_COLUMNS:
                cols[h].append(cell)
                continue
            if cell == "" and h in EMPTY_MEANS_NAN:
                cols[h].append(math.nan)
                continue
            try:
                cols[h].append(float(cell))
            except ValueError:
                raise DataFileError(f"{where}: row {n}: `{h}` must be a number, but is "
                                    f"{cell!r}") from None
    return {h: np.array(v, dtype=str if h in TEXT_COLUMNS else float) for h, v in cols.items()}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _open_npz(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as fh:
        if fh.read(4) != b"PK\x03\x04":  # numpy would try it as a pickle
            raise DataFileError(f"{path}: cannot be read as .npz (not a zip archive of arrays)")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            raise DataFileError(f"{path}: holds arrays of Python objects, which are not read "
                                "(save numbers and strings only)") from None
        raise DataFileError(f"{path}: cannot be read as .npz ({exc})") from None
    except Exception as exc:  # zip or header problems of a file that is not an npz
        raise DataFileError(f"{path}: cannot be read as .npz ({exc})") from None


def _read_npz(path: Path, a: dict[str, np.ndarray]) -> dict[str, np.ndarray] | Measurements:
    if "modality" in a:
        check_columns(list(a), str(path))
        return a
    if "times" in a:
        missing = [k for k in DENSE_ARRAYS if k not in a]
        if missing:
            raise DataFileError(f"{path}: the dense layout lacks the array `{missing[0]}` "
                                f"(needs {', '.join(DENSE_ARRAYS)})")
        try:
            return measurements_from_arrays(a, str(path), allow_missing=True)
        except ValueError as exc:
            raise DataFileError(str(exc)) from None
    raise DataFileError(f"{path}: neither the long-table columns ({', '.join(COLUMNS)}) nor the "
                        f"dense arrays ({', '.join(DENSE_ARRAYS)}); it has "
                        f"{', '.join(sorted(a)) or 'no arrays'}")


def _dense_sigma(path: Path, a: dict[str, np.ndarray], m: Measurements
                 ) -> dict[str, np.ndarray] | None:
    out = {}
    for k in MODALITIES:
        name = f"{k}_sigma"
        if name not in a:
            continue
        s = np.asarray(a[name])
        if s.dtype.kind not in "biuf" or s.shape != np.shape(getattr(m, k)):
            raise DataFileError(f"{path}: `{name}` must be numbers shaped like `{k}` "
                                f"{np.shape(getattr(m, k))}, but has {s.dtype} {s.shape}")
        s = s.astype(float)
        finite = np.isfinite(np.asarray(getattr(m, k)))
        if np.any(s[finite] <= 0) or not np.all(np.isfinite(s[finite])):
            raise DataFileError(f"{path}: `{name}` must be positive finite sds where `{k}` is "
                                "given")
        out[k] = s
    return out or None


def _vtk_points(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Points (N, 3) and point data of a VTU/VTK (meshio) or an ASCII VTP file."""
    if path.suffix.lower() == ".vtp":
        try:
            return read_vtp(path)
        except (OSError, ValueError) as exc:
            raise DataFileError(f"{path}: cannot be read as VTK point data ({exc})") from None
    said = io.StringIO()
    try:  # meshio prints and exits on some bad files: keep its words for the error
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            mesh = meshio.read(path)
    except (Exception, SystemExit) as exc:  # meshio raises many kinds on a file that is not VTK
        why = str(exc) if not isinstance(exc, SystemExit) else said.getvalue().strip()
        raise DataFileError(f"{path}: cannot be read as VTK point data "
                            f"({' '.join(why.split()) or type(exc).__name__})") from None
    return np.asarray(mesh.points), dict(mesh.point_data)


def _read_vtk(path: Path) -> dict[str, np.ndarray]:
    points, pd = _vtk_points(path)
    need = [c for c in COLUMNS if c not in ("x", "y", "z")]
    missing = [c for c in need if c not in pd]
    if missing:
        raise DataFileError(f"{path}: lacks the point-data array `{missing[0]}` (needs "
                            f"{', '.join(need)})")
    check_columns(list(pd) + ["x", "y", "z"], str(path))
    table = {c: np.asarray(v, dtype=float).ravel() for c, v in pd.items()}
    for c, names in (("modality", MODALITIES), ("component", COMPONENTS)):
        code = table[c]
        ok = np.isfinite(code) & (code == np.round(code)) & (code >= 0) & (code < len(names))
        if not ok.all():
            raise DataFileError(f"{path}: point-data `{c}` must be codes 0..{len(names) - 1} "
                                f"({', '.join(names)}), but point {int(np.argmin(ok))} has "
                                f"{code[np.argmin(ok)]}")
        table[c] = np.array(names)[code.astype(int)]
    for a, c in enumerate("xyz"):
        table[c] = np.asarray(points[:, a], dtype=float)
    return table


# --- writing ------------------------------------------------------------------------------

def _check_table(table) -> dict[str, np.ndarray]:
    check_columns(list(table), "the table to write")
    return {c: np.asarray(table[c]) for c in COLUMNS + OPTIONAL_COLUMNS if c in table}


def write_csv(path: str | Path, table) -> Path:
    """Write a long table (column name -> array) as CSV, atomically; ``nan`` as an empty cell."""
    t = _check_table(table)
    names = list(t)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(names)
    for i in range(len(t["modality"])):
        w.writerow([t[c][i] if c in TEXT_COLUMNS else
                    ("" if not np.isfinite(t[c][i]) else repr(float(t[c][i]))) for c in names])
    path = Path(path)
    atomic_write_bytes(path, out.getvalue().encode())
    return path


def write_npz(path: str | Path, table) -> Path:
    """Write a long table as the columns of an ``.npz`` (strings as unicode), atomically."""
    t = _check_table(table)
    arrays = {c: (np.asarray(v, dtype=str) if c in TEXT_COLUMNS else np.asarray(v, dtype=float))
              for c, v in t.items()}
    path = Path(path)
    save_npz(path, arrays)
    return path


def write_vtu(path: str | Path, table) -> Path:
    """Write a long table as a VTU (``.vtk``, ``.vtp``) of vertices, the columns as point data."""
    t = _check_table(table)
    points = np.column_stack([np.asarray(t[c], dtype=float) for c in "xyz"])
    pd = {}
    for c, v in t.items():
        if c in ("x", "y", "z"):
            continue
        if c in TEXT_COLUMNS:
            names = list(MODALITIES if c == "modality" else COMPONENTS)
            v = np.array([names.index(s) for s in np.asarray(v, dtype=str)], dtype=float)
        pd[c] = np.asarray(v, dtype=float)
    path = Path(path)
    if path.suffix.lower() == ".vtp":
        return write_vtp(path, points, pd)
    cells = [("vertex", np.arange(len(points)).reshape(-1, 1))]
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    meshio.write(tmp, meshio.Mesh(points, cells, point_data=pd))
    tmp.replace(path)
    return path
