"""Vessel meshes: gmsh generation, user meshes, scikit-fem regions, quality checks."""

from .generate import SURFACES, VOLUMES, RawMesh, export_msh, generate_mesh, read_msh, solid_volumes
from .vessel import MeshQuality, RegionMesh, region_mesh

__all__ = ["SURFACES", "VOLUMES", "MeshQuality", "RawMesh", "RegionMesh", "export_msh",
           "generate_mesh", "read_msh", "region_mesh", "solid_volumes"]
