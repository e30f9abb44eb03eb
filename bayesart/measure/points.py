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

import numpy as np

from ..scene import Scene

__all__ = ["displacement_points", "lumen_radius_at", "velocity_points"]

WALL_CLEARANCE = 0.05  # sample volumes stay this fraction of the radius off the wall


def lumen_radius_at(scene: Scene, z: np.ndarray) -> np.ndarray:
    """Lumen radius at axial positions ``z`` (m), the stenosis narrowing included."""
    a = scene.length("lumen_radius")
    g = scene.values["geometry"]
    z = np.asarray(z, dtype=float)
    if g["kind"] != "stenosis":
        return np.full(z.shape, a)
    zc, w = g["stenosis_center_z"] * scene.unit, g["stenosis_width"] * scene.unit
    return a * (1.0 - g["stenosis_severity"] * np.exp(-(((z - zc) / w) ** 2)))


def _rng(scene: Scene, stream: int) -> np.random.Generator:
    return np.random.default_rng([scene.values["measurements"]["seed"], stream])


def _annulus(rng, n: int, r_in: np.ndarray | float, r_out: float, z: np.ndarray) -> np.ndarray:
    r = np.sqrt(rng.uniform(np.asarray(r_in) ** 2, r_out**2, n))
    th = rng.uniform(0.0, 2 * np.pi, n)
    return np.vstack([r * np.cos(th), r * np.sin(th), z])


def velocity_points(scene: Scene) -> np.ndarray:
    """The ``measurements.velocity_points`` sample volumes in the lumen, shape (3, n_v), m."""
    n = scene.values["measurements"]["velocity_points"]
    if scene.values["geometry"]["kind"] == "mesh":
        raise ValueError("velocity points for `geometry.kind = 'mesh'` must be given as a file")
    rng = _rng(scene, 1)
    L = scene.length("length")
    z = rng.uniform(0.0, L, n)
    # uniform by volume: r^2 uniform up to the local radius
    rmax = (1 - WALL_CLEARANCE) * lumen_radius_at(scene, z)
    r = rmax * np.sqrt(rng.uniform(0.0, 1.0, n))
    th = rng.uniform(0.0, 2 * np.pi, n)
    return np.vstack([r * np.cos(th), r * np.sin(th), z])


def displacement_points(scene: Scene) -> np.ndarray:
    """The ``measurements.displacement_points`` in wall and muscle, shape (3, n_u), m."""
    m = scene.values["measurements"]
    n, sections, fraction = m["displacement_points"], m["displacement_sections"], \
        m["displacement_fraction"]
    if scene.values["geometry"]["kind"] == "mesh":
        raise ValueError("displacement points for `geometry.kind = 'mesh'` must be given as a file")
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
    return np.hstack(out) if out else np.zeros((3, 0))
