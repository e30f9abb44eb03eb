"""Writing results: JSON (atomic) and VTU fields for ParaView."""

from .results import write_json
from .vtu import write_flow_vtu, write_p2_vtu, write_solid_vtu

__all__ = ["write_flow_vtu", "write_json", "write_p2_vtu", "write_solid_vtu"]
