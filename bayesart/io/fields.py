"""The displacement field of a reduced operator over the cycle, as a ParaView time series.

The reduced operator predicts the displacement u(t) = V Z(theta) d(t) on the solid's free
dofs (V the basis, Z the reduced states, d the waveform's coefficients), so the whole
field costs one reduced solve. :func:`write_displacement_series` writes one P2 ``.vtu``
per time instant and a ``.pvd`` collection that ParaView opens as a time series.
"""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from ..cache import atomic_write_bytes
from ..physics.solid import SolidModel
from .vtu import write_solid_vtu

__all__ = ["displacement_field", "write_displacement_series"]


def displacement_field(rom, theta, model: SolidModel) -> np.ndarray:
    """Displacement dofs (m) at each of the operator's times, shape (n_displacement, p)."""
    Z = rom.states(theta)
    u = np.zeros((model.spaces.n_displacement, len(rom.times)))
    u[model.free] = rom.basis.V @ (Z @ rom.basis.disp_coef)
    return u


def write_displacement_series(folder: str | Path, rom, theta, name: str = "displacement",
                              model: SolidModel | None = None) -> Path:
    """Write ``name_000.vtu``, ... (one per time) and ``name.pvd`` in ``folder``; the .pvd."""
    folder = Path(folder)
    model = model or SolidModel.from_scene(rom.scene)
    u = displacement_field(rom, theta, model)
    values = dict(zip(rom.parameters, np.atleast_1d(theta).tolist(), strict=True))
    if "alpha" in values:  # theta's alpha is per length_unit^2, the model's per m^2
        values["alpha"] /= rom.scene.unit**2
    G = model.shear_modulus(**values)
    root = ElementTree.Element("VTKFile", type="Collection", version="0.1")
    coll = ElementTree.SubElement(root, "Collection")
    for j, t in enumerate(rom.times):
        file = f"{name}_{j:03d}.vtu"
        write_solid_vtu(folder / file, model, u[:, j], G)
        ElementTree.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0",
                               file=file)
    path = folder / f"{name}.pvd"
    atomic_write_bytes(path, b'<?xml version="1.0"?>\n' + ElementTree.tostring(root))
    return path
