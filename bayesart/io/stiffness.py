"""Where the wall is stiff: the posterior of the shear-modulus field G(x), for ParaView.

G(x) = (G_s - G_0) exp(-alpha |x - x0|^2) + G_0 in the wall (the muscle keeps its own
modulus). Each posterior draw of the free parameters (the rest from the scene) gives one
field; over the draws every point gets a mean, an sd, the 2.5 % and 97.5 % quantiles and
the probability that it is stiffened, P(G(x) > threshold G_0).

:func:`write_stiffness_vtu` writes them as point arrays ``G_mean``, ``G_sd``, ``G_q025``,
``G_q975`` (Pa) and ``P_stiff`` on the solid's mesh (vertices; a node the wall and the
muscle share takes the wall's value, and the cell array ``layer`` (0 wall, 1 muscle)
separates them); :func:`write_residuals_vtp` writes the measured scalars with their
standardized residuals as VTK PolyData (``.vtp``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import meshio
import numpy as np

from ..cache import atomic_path
from ..mesh import generate_mesh, region_mesh, solid_volumes
from ..posterior.results import Posterior
from ..posterior.tree import row_coordinates
from ..scene import Scene
from ..scene.parameters import centre
from .vtp import write_vtp

__all__ = ["STIFFNESS_ARRAYS", "stiffness_draws", "stiffness_summary", "write_residuals_vtp",
           "write_stiffness_vtu"]

STIFFNESS_ARRAYS = ("G_mean", "G_sd", "G_q025", "G_q975", "P_stiff")


def _draw_rows(post: Posterior, draws: int) -> np.ndarray:
    """``draws`` evenly spaced rows of the posterior's draws (all when fewer)."""
    d = post.draws
    idx = np.unique(np.linspace(0, len(d) - 1, min(draws, len(d))).round().astype(int))
    return d[idx]


def stiffness_draws(scene: Scene, post: Posterior, x: np.ndarray, draws: int = 1000
                    ) -> np.ndarray:
    """G(x) (Pa) of ``draws`` posterior draws at points ``x`` (m, shape (3, N)): (D, N).

    Each draw's field is :meth:`~bayesart.scene.Scene.stiffness` at its parameters:
    the spot's stiffness, width, healthy wall and centre, whichever the run freed.
    """
    rows = _draw_rows(post, draws)
    value = {k: np.full(len(rows), v) for k, v in scene.parameter_values.items()}
    for i, p in enumerate(post.parameters):
        value[p] = rows[:, i]
    u = scene.unit
    if {"z0", "phi0", "r0"} & set(post.parameters):
        c = centre(value["r0"], value["phi0"], value["z0"]) * u
    else:  # the scene's own centre, exactly
        c = np.broadcast_to(np.asarray(scene.shear_modulus.center), (len(rows), 3))
    r2 = np.sum((x[None, :, :] - c[:, :, None]) ** 2, axis=1)  # (D, N)
    G_0 = value["G_0"][:, None]
    alpha = value["alpha"][:, None] / u**2  # m^-2
    return (value["G_s"][:, None] - G_0) * np.exp(-alpha * r2) + G_0


def stiffness_summary(scene: Scene, post: Posterior, x: np.ndarray, threshold: float = 1.1,
                      draws: int = 1000, chunk: int = 20000) -> dict[str, np.ndarray]:
    """``G_mean``, ``G_sd``, ``G_q025``, ``G_q975`` (Pa) and ``P_stiff`` at points ``x`` (m)."""
    if not threshold > 1:
        raise ValueError(f"`threshold` must be > 1 (a multiple of G_0), but got {threshold}")
    out = {k: np.empty(x.shape[1]) for k in STIFFNESS_ARRAYS}
    G_0 = scene.shear_modulus.G_0
    if "G_0" in post.parameters:  # each draw's own healthy wall
        G_0 = _draw_rows(post, draws)[:, post.parameters.index("G_0")][:, None]
    for a in range(0, x.shape[1], chunk):
        G = stiffness_draws(scene, post, x[:, a:a + chunk], draws)
        out["G_mean"][a:a + chunk] = G.mean(axis=0)
        out["G_sd"][a:a + chunk] = G.std(axis=0, ddof=1) if len(G) > 1 else 0.0
        q = np.quantile(G, [0.025, 0.975], axis=0)
        out["G_q025"][a:a + chunk], out["G_q975"][a:a + chunk] = q
        out["P_stiff"][a:a + chunk] = np.mean(G > threshold * G_0, axis=0)
    return out


def write_stiffness_vtu(path: str | Path, scene: Scene, post: Posterior,
                        threshold: float = 1.1, draws: int = 1000) -> Path:
    """Write the posterior of G(x) on the solid's mesh (see the module notes)."""
    raw = generate_mesh(scene)
    region = region_mesh(raw, solid_volumes(scene, raw))
    mesh = region.mesh
    tets = mesh.t[:4]
    p = mesh.p
    layer = region.element_volume()  # index into region.volumes
    wall = region.volumes.index("wall")
    in_wall = np.zeros(p.shape[1], dtype=bool)
    in_wall[np.unique(tets[:, layer == wall])] = True
    used = np.unique(tets)
    arrays = {k: np.zeros(p.shape[1]) for k in STIFFNESS_ARRAYS}
    nodes = np.flatnonzero(in_wall)
    for k, v in stiffness_summary(scene, post, p[:, nodes], threshold, draws).items():
        arrays[k][nodes] = v
    muscle = np.setdiff1d(used, nodes)
    if len(muscle):
        Gm = scene.config.muscle.shear_modulus
        for k in ("G_mean", "G_q025", "G_q975"):
            arrays[k][muscle] = Gm
    vertices = np.unique(tets)
    local = np.full(p.shape[1], -1)
    local[vertices] = np.arange(len(vertices))
    out = meshio.Mesh(p[:, vertices].T / scene.unit, [("tetra", local[tets].T)],
                      point_data={k: v[vertices] for k, v in arrays.items()},
                      cell_data={"layer": [layer.astype(np.int32)]})
    with atomic_path(path, suffix=".vtu") as tmp:
        meshio.write(tmp, out, file_format="vtu")
    return Path(path)


def write_residuals_vtp(path: str | Path, obs, predicted: tuple[np.ndarray, np.ndarray],
                        variances: Mapping[str, float], unit: float) -> Path:
    """The measured scalars as points: where, when, value, prediction, standardized residual.

    Parameters
    ----------
    path : path
        The ``.vtp`` to write.
    obs : Observation
    predicted : (ndarray, ndarray)
        S a(theta) of each modality (e.g. at the posterior mean).
    variances : mapping
        sigma_ref^2 of each modality (the row's sd is sigma_ref / sqrt(w_k)).
    unit : float
        The scene's length unit, m (the points are written in it).
    """
    pts, data = [], {k: [] for k in ("modality", "time", "reference_time", "value",
                                      "predicted", "standardized_residual")}
    direction = []
    for i, m in enumerate(("displacement", "velocity")):
        rows = obs.rows(m)
        if not rows.size:
            continue
        c = row_coordinates(obs, m, unit)
        pts.append(np.column_stack([c["x"], c["y"], c["z"]]))
        direction.append(np.column_stack([c["dir_x"], c["dir_y"], c["dir_z"]]))
        sd = np.sqrt(variances[m] / rows.weights)
        for k, v in (("modality", np.full(rows.size, float(i))), ("time", c["time"]),
                     ("reference_time", c["reference_time"]), ("value", rows.value),
                     ("predicted", predicted[i]),
                     ("standardized_residual", (rows.value - predicted[i]) / sd)):
            data[k].append(v)
    arrays = {k: np.concatenate(v) for k, v in data.items()}
    arrays["direction"] = np.vstack(direction)
    return write_vtp(path, np.vstack(pts), arrays)
