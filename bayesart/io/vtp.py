"""VTK XML PolyData (``.vtp``) of points with point arrays: ASCII, written and read here.

meshio reads and writes no ``.vtp``; these points (measurements, residuals, designs) need
nothing more than vertices and their arrays. :func:`read_vtp` reads ASCII files (those of
:func:`write_vtp`, or ParaView's with "Data Mode: Ascii") and refuses binary ones by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from ..cache import atomic_write_bytes

__all__ = ["read_vtp", "write_vtp"]


def write_vtp(path: str | Path, points: np.ndarray, point_data: Mapping[str, np.ndarray]
              ) -> Path:
    """Write points (N, 3) with scalar or vector point arrays as VTK XML PolyData (ASCII)."""
    points = np.asarray(points, dtype=float)
    n = len(points)
    root = ElementTree.Element("VTKFile", type="PolyData", version="1.0",
                               byte_order="LittleEndian")
    piece = ElementTree.SubElement(ElementTree.SubElement(root, "PolyData"), "Piece",
                                   NumberOfPoints=str(n), NumberOfVerts=str(n),
                                   NumberOfLines="0", NumberOfStrips="0", NumberOfPolys="0")

    def array(parent, values, name=None, kind="Float64", components=1):
        a = ElementTree.SubElement(parent, "DataArray", type=kind, format="ascii",
                                   NumberOfComponents=str(components), **(
                                       {"Name": name} if name else {}))
        flat = np.asarray(values).ravel()
        a.text = " ".join(repr(float(v)) if kind == "Float64" else str(int(v)) for v in flat)

    pd = ElementTree.SubElement(piece, "PointData")
    for name, values in point_data.items():
        values = np.asarray(values, dtype=float)
        if values.shape[0] != n:
            raise ValueError(f"point array `{name}` has {values.shape[0]} values for {n} points")
        array(pd, values, name,
              components=1 if values.ndim == 1 else values.shape[1])
    array(ElementTree.SubElement(piece, "Points"), points, components=3)
    verts = ElementTree.SubElement(piece, "Verts")
    array(verts, np.arange(n), "connectivity", "Int64")
    array(verts, np.arange(1, n + 1), "offsets", "Int64")
    text = b'<?xml version="1.0"?>\n' + ElementTree.tostring(root)
    atomic_write_bytes(path, text)
    return Path(path)


def read_vtp(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Points (N, 3) and point arrays of an ASCII ``.vtp`` (one piece).

    Raises
    ------
    ValueError
        When the file is not XML PolyData, or an array is not ASCII.
    """
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as exc:
        raise ValueError(f"{path} is not an XML VTK file ({exc})") from None
    piece = root.find("PolyData/Piece")
    if root.tag != "VTKFile" or piece is None or piece.find("Points/DataArray") is None:
        raise ValueError(f"{path} is not VTK PolyData with points (no "
                         "VTKFile/PolyData/Piece/Points)")

    def values(a):
        if a.get("format", "ascii") != "ascii":
            raise ValueError(f"{path}: array `{a.get('Name', 'Points')}` is stored as "
                             f"{a.get('format')!r}; only ASCII .vtp is read (ParaView: Save "
                             "Data, Data Mode: Ascii)")
        k = int(a.get("NumberOfComponents", "1"))
        v = np.array((a.text or "").split(), dtype=float)
        return v if k == 1 else v.reshape(-1, k)

    points = values(piece.find("Points/DataArray"))
    data = {a.get("Name"): values(a) for a in piece.findall("PointData/DataArray")}
    return points, data
