"""Finite element spaces of the solid: Taylor-Hood P2-P1 with a pressure split per layer.

The displacement is continuous P2 (isoparametric on curved meshes). The
pressure is P1 inside each layer (wall, muscle) but not forced continuous
across their interface: the true pressure jumps there where the shear
modulus jumps, and a continuous P1 pressure would make the whole solution
only O(h) accurate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skfem import Basis, ElementTetP1, ElementTetP2, ElementVector, MeshTet1
from skfem.quadrature import get_quadrature

from ..mesh import RegionMesh

__all__ = ["SolidSpaces", "dof_components", "split_pressure_mesh"]


@dataclass
class SolidSpaces:
    """Displacement and pressure bases of the solid on one mesh.

    Attributes
    ----------
    region : RegionMesh
    u : skfem.CellBasis
        Vector P2 displacement; global dof ``3 * n + a`` is component ``a`` at node ``n``.
    p : skfem.CellBasis
        P1 pressure, discontinuous across the wall/muscle interface.
    scalar : skfem.CellBasis
        Scalar P2 on the same mesh and quadrature (node numbering of ``u``).
    quadrature_points : ndarray, shape (3, E, Q)
        Physical coordinates of the quadrature points.
    """

    region: RegionMesh
    u: Basis
    p: Basis
    scalar: Basis
    quadrature_points: np.ndarray

    @classmethod
    def build(cls, region: RegionMesh, quadrature_order: int = 4) -> SolidSpaces:
        """Build the spaces of ``region`` with a quadrature exact to ``quadrature_order``."""
        mesh = region.mesh
        quadrature = get_quadrature(mesh.elem.refdom, quadrature_order)
        u = Basis(mesh, ElementVector(ElementTetP2()), quadrature=quadrature)
        scalar = Basis(mesh, ElementTetP2(), quadrature=quadrature, mapping=u.mapping)
        split = split_pressure_mesh(region)
        p = Basis(split, ElementTetP1(), quadrature=quadrature, mapping=u.mapping)
        x = u.mapping.F(quadrature[0])
        return cls(region=region, u=u, p=p, scalar=scalar, quadrature_points=x)

    @property
    def n_displacement(self) -> int:
        """Number of displacement dofs."""
        return self.u.N

    @property
    def n_pressure(self) -> int:
        """Number of pressure dofs."""
        return self.p.N

    def element_layer(self) -> np.ndarray:
        """Index into ``region.volumes`` of each element."""
        return self.region.element_volume()


def dof_components(basis: Basis) -> np.ndarray:
    """Component (0, 1, 2) of each global dof of a vector basis (local dof 3 i + a is a)."""
    comp = np.empty(basis.N, dtype=np.int64)
    for k in range(basis.element_dofs.shape[0]):
        comp[basis.element_dofs[k]] = k % 3
    return comp


def split_pressure_mesh(region: RegionMesh) -> MeshTet1:
    """A straight P1 mesh whose muscle elements use copies of the interface vertices.

    Element order and local vertex order equal those of ``region.mesh``, so a
    P1 basis on it shares the geometry mapping and quadrature of the
    displacement basis.
    """
    mesh = region.mesh
    t = mesh.t.copy()
    p = mesh.p
    if "muscle" in region.volumes and "wall" in region.volumes:
        wall_vertices = np.unique(mesh.t[:, mesh.subdomains["wall"]])
        muscle = mesh.subdomains["muscle"]
        shared = np.intersect1d(wall_vertices, np.unique(mesh.t[:, muscle]))
        copy_of = np.full(mesh.nvertices, -1, dtype=np.int64)
        copy_of[shared] = mesh.nvertices + np.arange(len(shared))
        tm = t[:, muscle]
        moved = copy_of[tm]
        t[:, muscle] = np.where(moved >= 0, moved, tm)
        p = np.hstack([p, p[:, shared]])
    return MeshTet1(np.ascontiguousarray(p), np.ascontiguousarray(t), sort_t=False)
