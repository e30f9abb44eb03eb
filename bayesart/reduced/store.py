"""The reduced operator's cache: one basis per scene and box, one set of outputs per point set.

The basis (the greedy's states, the affine pieces, the error bound's Gram matrix,
the flow fields of the velocity maps) does not depend on the measurement points or
times; the outputs (:data:`~bayesart.reduced.structure.OUTPUT_FIELDS`) do. They are
saved apart, so that a new set of points (measured data, a design) reads the cached
basis and computes only its outputs:

- ``reduced/<scene>-<basis key>.basis.npz``
- ``reduced/<scene>-<basis key>-<points key>.outputs.npz``

The basis key hashes every scene value that enters the model except the
``[measurements]`` section (of which only whether velocity is observed matters: the
flow is left out without it), the free parameters, box, tolerance and options; the
points key hashes the points (m) and times themselves, however they were given.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from ..cache import cache_dir, load_npz, save_npz
from ..measure.points import displacement_points, velocity_points
from ..physics.waveform import waveform
from ..scene import Scene
from .structure import OUTPUT_FIELDS

__all__ = ["ROM_VERSION", "basis_key", "cache_paths", "load_parts", "observes_velocity",
           "points_key", "save_parts"]

# 2: mesh derivative at fixed points; 3: the wall-velocity terms' rates; 4: basis and outputs
# apart, the flow fields kept
ROM_VERSION = "4"


def observes_velocity(scene: Scene) -> bool:
    """Whether the scene measures velocity (the flow is modelled only then)."""
    m = scene.values["measurements"]
    return m["velocity_points_file"] is not None or m["velocity_points"] > 0


def basis_key(scene: Scene, parameters, box, tol, options) -> str:
    """Hash of what the basis depends on (not the measurement points, times or SNRs)."""
    values = {k: dict(v) for k, v in scene.values.items()}
    values["measurements"] = {"observes_velocity": observes_velocity(scene)}
    # the basis is of unit load: the pressure's time course enters the outputs only
    values["load"] = {k: v for k, v in values["load"].items() if k != "pressure_file"}
    values.pop("scene")  # the name and description change nothing
    for k in parameters:  # the free parameters' scene values do not enter the ROM
        values["wall.shear_modulus"] = {**values["wall.shear_modulus"], k: None}
    extra = {"parameters": parameters, "box": box, "tol": tol, "options": options,
             "version": ROM_VERSION, "unit": scene.values["scene"]["length_unit"]}
    blob = json.dumps([values, extra], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def points_key(scene: Scene) -> str:
    """Hash of the measurement points (m) and times of ``scene``."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(displacement_points(scene), dtype=float).tobytes())
    h.update(b"|")
    if observes_velocity(scene):
        h.update(np.ascontiguousarray(velocity_points(scene), dtype=float).tobytes())
    h.update(b"|")
    h.update(np.ascontiguousarray(scene.times, dtype=float).tobytes())
    for k in range(3):  # the load's time course at the times (a measured trace's included)
        h.update(np.ascontiguousarray(waveform(scene, scene.times, k), dtype=float).tobytes())
    return h.hexdigest()[:16]


def cache_paths(scene: Scene, parameters, box, tol, options) -> tuple[Path, Path]:
    """The basis file and the outputs file of ``scene``'s points."""
    folder = cache_dir("reduced")
    b = basis_key(scene, parameters, box, tol, options)
    return (folder / f"{scene.name}-{b}.basis.npz",
            folder / f"{scene.name}-{b}-{points_key(scene)}.outputs.npz")


def _report(arrays: dict) -> dict[str, float]:
    return {k[7:]: float(v) for k, v in arrays.items() if k.startswith("report_")}


def load_parts(path: Path) -> tuple[dict, dict] | None:
    """The arrays and the report saved in ``path`` (None when absent, old or corrupt)."""
    arrays = load_npz(path)
    if arrays is None or str(arrays.get("version", "")) != ROM_VERSION:
        return None
    report = _report(arrays)
    return {k: v for k, v in arrays.items() if k != "version" and not k.startswith("report_")
            }, report


def save_parts(basis_path: Path | None, outputs_path: Path, arrays: dict, report: dict) -> None:
    """Save the basis arrays (unless ``basis_path`` is None) and the outputs apart."""
    tag = {"version": np.array(ROM_VERSION)}
    rep = {f"report_{k}": np.array(float(v)) for k, v in report.items()
           if isinstance(v, int | float)}
    if basis_path is not None:
        save_npz(basis_path, {**{k: v for k, v in arrays.items() if k not in OUTPUT_FIELDS},
                              **tag, **rep})
    save_npz(outputs_path, {**{k: arrays[k] for k in OUTPUT_FIELDS}, **tag, **rep})
