"""Solid fields as VTU (quadratic tetrahedra) for ParaView."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import meshio
import numpy as np

__all__ = ["write_solid_vtu"]


def write_solid_vtu(path: str | Path, model, displacement: np.ndarray,
                    shear_modulus: np.ndarray | None = None) -> Path:
    """Write the solid mesh with a displacement field (m) and the shear modulus (Pa).

    Parameters
    ----------
    path : str or Path
    model : SolidModel
    displacement : ndarray
        Displacement dofs of ``model``.
    shear_modulus : ndarray, optional
        G at the quadrature points (E, Q); written as the element mean.
    """
    path = Path(path)
    sp_ = model.spaces
    points = sp_.scalar.doflocs.T
    conn = sp_.scalar.element_dofs.T
    # scikit-fem's P2 order (vertices, then edges 01 12 02 03 13 23) is VTK's tetra10 order
    kind = "tetra10" if conn.shape[1] == 10 else "tetra"
    cell_data = {"layer": [sp_.element_layer().astype(np.int32)]}
    if shear_modulus is not None:
        cell_data["shear_modulus"] = [np.asarray(shear_modulus).mean(axis=1)]
    mesh = meshio.Mesh(points, [(kind, conn)],
                       point_data={"displacement": model.nodal_displacement(displacement).T},
                       cell_data=cell_data)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".vtu")
    os.close(fd)
    try:
        meshio.write(tmp, mesh, file_format="vtu")
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return path
