"""Writing results: JSON (atomic) and VTU fields for ParaView."""

from .results import write_json
from .vtu import write_solid_vtu

__all__ = ["write_json", "write_solid_vtu"]
