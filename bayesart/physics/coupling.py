"""Coupling blood and wall on the lumen surface: matching dofs, moving loads across."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .flow import FlowModel
from .solid import SolidModel

__all__ = ["LumenInterface"]


class LumenInterface:
    """The shared lumen-surface nodes of a flow and a solid model.

    The blood and solid meshes come from one gmsh mesh, so their P2 nodes on
    the lumen surface coincide; this pairs them (to 1e-9 of the vessel
    length) and moves nodal vectors from one side to the other.
    """

    def __init__(self, flow: FlowModel, solid: SolidModel):
        fl_nodes = np.unique(flow.wall_dofs // 3)
        mesh = solid.spaces.region.mesh
        so_nodes = np.unique(solid.spaces.u.get_dofs(mesh.boundaries["lumen_surface"]).flatten()
                             // 3)
        xf = flow.node_locations()[:, fl_nodes]
        xs = solid.spaces.scalar.doflocs[:, so_nodes]
        dist, idx = cKDTree(xf.T).query(xs.T)
        tol = 1e-9 * flow.scene.length("length")
        if len(fl_nodes) != len(so_nodes) or np.max(dist) > tol:
            raise ValueError(
                "the blood and solid meshes do not share their lumen-surface nodes "
                f"({len(fl_nodes)} vs {len(so_nodes)} nodes, largest gap {np.max(dist):.2e} m)")
        self.flow_nodes = fl_nodes[idx]
        self.solid_nodes = so_nodes
        self.n_flow, self.n_solid = flow.u.N, solid.spaces.n_displacement

    def to_solid(self, flow_vector: np.ndarray) -> np.ndarray:
        """A nodal vector (e.g. the wall force) on flow dofs, as solid dofs."""
        out = np.zeros(self.n_solid)
        for a in range(3):
            out[3 * self.solid_nodes + a] = flow_vector[3 * self.flow_nodes + a]
        return out

    def to_flow(self, solid_vector: np.ndarray) -> np.ndarray:
        """A nodal vector (e.g. the wall displacement) on solid dofs, as flow dofs."""
        out = np.zeros(self.n_flow)
        for a in range(3):
            out[3 * self.flow_nodes + a] = solid_vector[3 * self.solid_nodes + a]
        return out
