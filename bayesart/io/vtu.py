"""Fields on quadratic tetrahedra as VTU, for ParaView."""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np

from ..cache import atomic_path

__all__ = ["write_flow_vtu", "write_p2_vtu", "write_solid_vtu"]


def write_p2_vtu(path: str | Path, nodes: np.ndarray, element_nodes: np.ndarray,
                 point_data: dict[str, np.ndarray], cell_data: dict[str, np.ndarray]) -> Path:
    """Write a P2 tetrahedral mesh with nodal and element fields, atomically.

    Parameters
    ----------
    nodes : ndarray, shape (3, n)
    element_nodes : ndarray, shape (10, E)
        In scikit-fem's P2 order (vertices, then edges 01 12 02 03 13 23), which is
        VTK's tetra10 order.
    point_data : dict of ndarray, each (n,) or (n, k)
    cell_data : dict of ndarray, each (E,)
    """
    path = Path(path)
    kind = "tetra10" if element_nodes.shape[0] == 10 else "tetra"
    mesh = meshio.Mesh(nodes.T, [(kind, element_nodes.T)], point_data=point_data,
                       cell_data={k: [v] for k, v in cell_data.items()})
    with atomic_path(path, suffix=".vtu") as tmp:
        meshio.write(tmp, mesh, file_format="vtu")
    return path


def write_solid_vtu(path: str | Path, model, displacement: np.ndarray,
                    shear_modulus: np.ndarray | None = None) -> Path:
    """Write the solid with a displacement (m), the shear modulus (Pa) and the layer."""
    sp_ = model.spaces
    cells = {"layer": sp_.element_layer().astype(np.int32)}
    if shear_modulus is not None:
        cells["shear_modulus"] = np.asarray(shear_modulus).mean(axis=1)
    return write_p2_vtu(path, sp_.scalar.doflocs, sp_.scalar.element_dofs,
                        {"displacement": model.nodal_displacement(displacement).T}, cells)


def write_flow_vtu(path: str | Path, flow, velocity: dict[str, np.ndarray]) -> Path:
    """Write the lumen with velocity fields (m/s), e.g. base flow and perturbation."""
    nodes = flow.node_locations()
    element_nodes = flow.u.element_dofs[0::3] // 3
    data = {name: flow.nodal_velocity(v).T for name, v in velocity.items()}
    return write_p2_vtu(path, nodes, element_nodes, data, {})
