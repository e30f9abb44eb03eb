"""Scene files: geometry, materials, loads and measurement design (TOML, data only)."""

from .scene import Scene, ShearModulusField, load_scene, parse_override
from .schema import LENGTH_UNITS, SCHEMA

__all__ = ["LENGTH_UNITS", "SCHEMA", "Scene", "ShearModulusField", "load_scene", "parse_override"]
