"""The displacement field of a reduced operator over the cycle, as a ParaView time series.

The reduced operator predicts the displacement u(t) = V Z(theta) d(t) on the solid's free
dofs (V the basis, Z the reduced states, d the waveform's coefficients), so the whole
field costs one reduced solve and the solid's function spaces (no assembly).
:func:`write_displacement_series` writes one P2 ``.vtu`` per time instant (the
displacement, m, at the nodes; the shear modulus, Pa, and the layer per element) and a
``.pvd`` collection that ParaView opens as a time series.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING
from xml.etree import ElementTree

import numpy as np

from ..cache import atomic_write_bytes
from ..mesh import generate_mesh, region_mesh, solid_volumes
from ..physics.solid import fixed_dofs
from ..physics.spaces import SolidSpaces
from .vtu import write_p2_vtu

if TYPE_CHECKING:
    from ..reduced import ReducedOperator

__all__ = ["displacement_field", "solid_spaces", "write_displacement_series"]


def solid_spaces(scene) -> SolidSpaces:
    """The solid's function spaces of ``scene`` (its cached mesh; nothing assembled)."""
    raw = generate_mesh(scene)
    return SolidSpaces.build(region_mesh(raw, solid_volumes(scene, raw)))


def displacement_field(rom: ReducedOperator, theta, spaces: SolidSpaces) -> np.ndarray:
    """Displacement dofs (m) at each of the operator's times, shape (n_displacement, p)."""
    nu = spaces.n_displacement
    free = np.setdiff1d(np.arange(nu), fixed_dofs(rom.scene, spaces))
    if len(free) != rom.basis.V.shape[0]:
        raise ValueError(f"the operator's basis has {rom.basis.V.shape[0]} free dofs, but the "
                         f"scene's solid has {len(free)}: they are of different scenes")
    u = np.zeros((nu, len(rom.times)))
    u[free] = rom.basis.V @ (rom.states(theta) @ rom.basis.disp_coef)
    return u


def write_displacement_series(folder: str | Path, rom: ReducedOperator, theta,
                              name: str = "displacement", spaces: SolidSpaces | None = None) -> Path:
    """Write ``name_000.vtu``, ... (one per time) and ``name.pvd`` in ``folder``; the .pvd."""
    folder = Path(folder)
    spaces = spaces or solid_spaces(rom.scene)
    u = displacement_field(rom, theta, spaces)
    values = dict(zip(rom.parameters, np.atleast_1d(theta).tolist(), strict=True))
    G = rom.scene.stiffness(values)(spaces.quadrature_points).mean(axis=1)
    layer = spaces.element_layer()
    if "muscle" in spaces.region.volumes:
        G[layer == spaces.region.volumes.index("muscle")] = \
            rom.scene.config.muscle.shear_modulus
    cells = {"layer": layer.astype(np.int32), "shear_modulus": G}
    root = ElementTree.Element("VTKFile", type="Collection", version="0.1")
    coll = ElementTree.SubElement(root, "Collection")
    for j, t in enumerate(rom.times):
        file = f"{name}_{j:03d}.vtu"
        write_p2_vtu(folder / file, spaces.scalar.doflocs, spaces.scalar.element_dofs,
                     {"displacement": u[:, j].reshape(-1, 3)}, cells)
        ElementTree.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0",
                               file=file)
    path = folder / f"{name}.pvd"
    atomic_write_bytes(path, b'<?xml version="1.0"?>\n' + ElementTree.tostring(root))
    return path
