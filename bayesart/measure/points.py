"""Measurement points: Doppler sample volumes in the lumen, tagged-MRI points in the solid.

Both sets are drawn from the scene's seed, so a scene always gives the same
points. Displacement points are stratified over ``displacement_sections``
equal axial sections (thesis Fig. 4.1): each section gets its share of
``displacement_points``, drawn uniformly by volume in wall and muscle; within a
section a candidate set of size share / ``displacement_fraction`` is drawn and
the first ``displacement_fraction`` of it kept, so the fraction is the share of
tag positions that are observed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..scene import Scene

__all__ = ["displacement_points", "load_points", "lumen_radius_at", "velocity_points"]

WALL_CLEARANCE = 0.05  # sample volumes stay this fraction of the radius off the wall


def lumen_radius_at(scene: Scene, z: np.ndarray) -> np.ndarray:
    """Lumen radius at axial positions ``z`` (m), the stenosis narrowing included."""
    a = scene.length("lumen_radius")
    g = scene.config.geometry
    z = np.asarray(z, dtype=float)
    if g.kind != "stenosis":
        return np.full(z.shape, a)
    zc, w = g.stenosis_center_z * scene.unit, g.stenosis_width * scene.unit
    return a * (1.0 - g.stenosis_severity * np.exp(-(((z - zc) / w) ** 2)))


def _rng(scene: Scene, stream: int) -> np.random.Generator:
    return np.random.default_rng([scene.config.measurements.seed, stream])


def _annulus(rng, n: int, r_in: np.ndarray | float, r_out: float, z: np.ndarray) -> np.ndarray:
    r = np.sqrt(rng.uniform(np.asarray(r_in) ** 2, r_out**2, n))
    th = rng.uniform(0.0, 2 * np.pi, n)
    return np.vstack([r * np.cos(th), r * np.sin(th), z])


def load_points(path: str | Path, unit: float, key: str) -> np.ndarray:
    """Points from a ``.npy`` (n, 3) or ``.csv`` (x, y, z columns, optional header) file.

    Coordinates are in the scene's length unit; returns shape (n, 3) in m.

    Raises
    ------
    ValueError
        Naming ``key`` when the file cannot be read, is empty, has the wrong
        shape, or holds non-finite values.
    """
    path = Path(path)
    try:
        if path.suffix.lower() == ".npy":
            data = np.load(path, allow_pickle=False)
        else:
            data = np.loadtxt(path, delimiter=",", ndmin=2,
                              skiprows=1 if _has_header(path) else 0)
    except (OSError, ValueError) as exc:
        raise ValueError(f"scene key `{key}`: cannot read points from {path}: {exc}") from None
    data = np.asarray(data, dtype=float)
    if data.ndim != 2 or data.shape[1] != 3 or data.shape[0] == 0:
        raise ValueError(f"scene key `{key}`: {path} must hold rows of x, y, z (shape (n, 3) "
                         f"with n >= 1), but has shape {data.shape}")
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"scene key `{key}`: row {i} of {path} is not finite: {data[i].tolist()}")
    return data * unit


def _has_header(path: Path) -> bool:
    with open(path) as fh:
        first = fh.readline()
    try:
        [float(v) for v in first.split(",")]
    except ValueError:
        return True
    return False


def _given_points(scene: Scene, kind: str) -> np.ndarray | None:
    """Points from ``measurements.<kind>_points_file``, or None when they are to be drawn."""
    key = f"{kind}_points_file"
    path = getattr(scene.config.measurements, key)
    if path is not None:
        return load_points(path, scene.unit, f"measurements.{key}")
    if getattr(scene.config.measurements, f"{kind}_points") == 0:
        return np.zeros((0, 3))
    if scene.config.geometry.kind == "mesh":
        raise ValueError(f"scene key `measurements.{key}` is required when "
                         "`geometry.kind` = 'mesh' (points cannot be drawn in a user mesh)")
    return None


def velocity_points(scene: Scene) -> np.ndarray:
    """The ``measurements.velocity_points`` sample volumes in the lumen, shape (n_v, 3), m.

    Read from ``measurements.velocity_points_file`` when it is given.
    """
    given = _given_points(scene, "velocity")
    if given is not None:
        return given
    n = scene.config.measurements.velocity_points
    rng = _rng(scene, 1)
    L = scene.length("length")
    z = rng.uniform(0.0, L, n)
    # uniform by volume: r^2 uniform up to the local radius
    rmax = (1 - WALL_CLEARANCE) * lumen_radius_at(scene, z)
    r = rmax * np.sqrt(rng.uniform(0.0, 1.0, n))
    th = rng.uniform(0.0, 2 * np.pi, n)
    return np.column_stack([r * np.cos(th), r * np.sin(th), z])


def displacement_points(scene: Scene) -> np.ndarray:
    """The ``measurements.displacement_points`` in wall and muscle, shape (n_u, 3), m.

    Read from ``measurements.displacement_points_file`` when it is given.
    """
    given = _given_points(scene, "displacement")
    if given is not None:
        return given
    m = scene.config.measurements
    n, sections, fraction = m.displacement_points, m.displacement_sections, \
        m.displacement_fraction
    rng = _rng(scene, 2)
    L = scene.length("length")
    outer = scene.radii[-1]
    edges = np.linspace(0.0, L, sections + 1)
    share = np.diff(np.round(np.linspace(0, n, sections + 1)).astype(int))
    out = []
    for k in range(sections):
        pool = int(np.ceil(share[k] / fraction))
        z = rng.uniform(edges[k], edges[k + 1], pool)
        r_in = lumen_radius_at(scene, z) * (1 + 1e-3)  # tags sit just off the surfaces
        candidates = _annulus(rng, pool, r_in, outer * (1 - 1e-3), z)
        out.append(candidates[:, : share[k]])
    return np.hstack(out).T if out else np.zeros((0, 3))
