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
import time
from pathlib import Path

import numpy as np

from ..cache import cache_dir, load_npz, save_npz
from ..measure.points import displacement_points, velocity_points
from ..operators.full import FullOrderOperator
from ..physics.waveform import waveform
from ..scene import Scene
from .structure import OUTPUT_FIELDS, Structure, output_arrays

__all__ = ["ROM_VERSION", "basis_key", "cache_paths", "covering_basis", "family_key",
           "load_parts", "observes_velocity", "outputs_at_new_points", "outputs_path_of",
           "points_key", "save_parts"]

# 2: mesh derivative at fixed points; 3: the wall-velocity terms' rates; 4: basis and outputs
# apart, the flow fields kept; 5: the exact mesh derivative, Krylov snapshots
ROM_VERSION = "6"


def observes_velocity(scene: Scene) -> bool:
    """Whether the scene measures velocity (the flow is modelled only then)."""
    m = scene.config.measurements
    return m.velocity_points_file is not None or m.velocity_points > 0


def basis_key(scene: Scene, parameters, box, tol, options) -> str:
    """Hash of what the basis depends on (not the measurement points, times or SNRs)."""
    return _key(scene, parameters, {"box": box, "tol": tol}, options)


def family_key(scene: Scene, parameters, options) -> str:
    """:func:`basis_key` without the box and the tolerance: bases that may stand in for others."""
    return _key(scene, parameters, {}, options)


def _key(scene: Scene, parameters, target: dict, options) -> str:
    values = {k: dict(v) for k, v in scene.values.items()}
    values["measurements"] = {"observes_velocity": observes_velocity(scene)}
    # the basis is of unit load: the pressure's time course enters the outputs only
    values["load"] = {k: v for k, v in values["load"].items() if k != "pressure_file"}
    values.pop("scene")  # the name and description change nothing
    if values["blood"]["model"] == "stokes":  # Stokes flow is never stabilized
        values["blood"].pop("stabilization", None)
    # the free parameters' scene values do not enter the ROM; the centre by its coordinates
    fixed = {k: (None if k in parameters else v) for k, v in scene.parameter_values.items()}
    values["wall.shear_modulus"] = fixed
    extra = {"parameters": parameters, **target, "options": options,
             "version": ROM_VERSION, "unit": scene.config.scene.length_unit}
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


def covering_basis(scene: Scene, parameters, box, tol, options) -> Path | None:
    """A cached basis of the same model whose box holds ``box`` and whose tol is <= ``tol``.

    Of several, the one with the smallest box (the product of its widths in the
    parameters' coordinates, log for alpha) is returned; None when there is none.
    """
    family = family_key(scene, parameters, options)
    best, size = None, np.inf
    for path in cache_dir("reduced").glob(f"{scene.name}-*.basis.npz"):
        try:
            with np.load(path, allow_pickle=False) as f:
                if str(f["version"]) != ROM_VERSION or str(f["family"]) != family:
                    continue
                their_box, their_tol = f["box"], float(f["tol"])
        except Exception:  # a partial or foreign file: not a candidate
            continue
        if their_tol > tol or their_box.shape != (len(parameters), 2):
            continue
        inside = all(lo >= b[0] * (1 - 1e-12) and hi <= b[1] * (1 + 1e-12)
                     for (lo, hi), b in zip((box[k] for k in parameters), their_box, strict=True))
        if not inside:
            continue
        widths = [np.log(b[1] / b[0]) if k == "alpha" else b[1] - b[0]
                  for k, b in zip(parameters, their_box, strict=True)]
        if float(np.prod(widths)) < size:
            best, size = path, float(np.prod(widths))
    return best


def outputs_path_of(basis_path: Path, scene: Scene) -> Path:
    """The outputs file of ``scene``'s points for the basis in ``basis_path``."""
    stem = basis_path.name[: -len(".basis.npz")]
    return basis_path.with_name(f"{stem}-{points_key(scene)}.outputs.npz")


def _report(arrays: dict) -> dict[str, float]:
    return {k[7:]: float(v) for k, v in arrays.items() if k.startswith("report_")}


def load_parts(path: Path) -> tuple[dict, dict] | None:
    """The arrays and the report saved in ``path`` (None when absent, old or corrupt)."""
    arrays = load_npz(path)
    if arrays is None or str(arrays.get("version", "")) != ROM_VERSION:
        return None
    report = _report(arrays)
    if "trained_box" not in arrays and "box" in arrays:  # saved before it was kept
        arrays = {**arrays, "trained_box": arrays["box"]}
    skip = {"version", "family", "box", "tol"}
    return {k: v for k, v in arrays.items() if k not in skip and not k.startswith("report_")
            }, report


def save_parts(basis_path: Path | None, outputs_path: Path, arrays: dict, report: dict,
               identity: dict | None = None) -> None:
    """Save the basis arrays (unless ``basis_path`` is None) and the outputs apart.

    ``identity`` (``family``, ``box``, ``tol``) goes into the basis file, so that
    :func:`covering_basis` can find it for a smaller box.
    """
    tag = {"version": np.array(ROM_VERSION)}
    rep = {f"report_{k}": np.array(float(v)) for k, v in report.items()
           if isinstance(v, int | float)}
    if basis_path is not None:
        save_npz(basis_path, {**{k: v for k, v in arrays.items() if k not in OUTPUT_FIELDS},
                              **tag, **rep, **(identity or {})})
    save_npz(outputs_path, {**{k: arrays[k] for k in OUTPUT_FIELDS}, **tag, **rep})


def outputs_at_new_points(scene: Scene, parameters: tuple, arrays: dict, report: dict,
                          outputs_path: Path) -> tuple[FullOrderOperator, dict, dict]:
    """A cached basis's output maps at ``scene``'s points and times (no greedy), saved.

    Returns the full-order operator set up for them, the basis's arrays with the new
    outputs, and the report.
    """
    start = time.perf_counter()
    op = FullOrderOperator(scene, parameters)
    st = Structure(op)
    if tuple(str(m) for m in np.atleast_1d(arrays["maps"])) != tuple(st.maps):
        raise ValueError("the cached basis has velocity maps "
                         f"{list(np.atleast_1d(arrays['maps']))}, the scene's model "
                         f"{st.maps}: rebuild it (remove {outputs_path.parent})")
    outputs = output_arrays(st, arrays["V"], arrays["flow_fields"], arrays["mesh_motion"])
    report = dict(report, output_maps_s=time.perf_counter() - start,
                  output_maps_setup_s=op.setup_time_s, new_point_set=1.0)
    save_parts(None, outputs_path, outputs, report)
    return op, {**arrays, **outputs}, dict(report, outputs_file=str(outputs_path))
