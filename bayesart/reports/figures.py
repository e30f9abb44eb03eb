"""Figures for files: matplotlib ``Figure`` objects that never touch pyplot or the backend.

Library code draws on :class:`matplotlib.figure.Figure` directly (the way matplotlib
recommends for code embedded in other programs), so a notebook's inline backend and
its open figures are left alone.
"""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib.figure import Figure

from ..cache import atomic_write_bytes

__all__ = ["figure", "save_png"]


def figure(nrows: int = 1, ncols: int = 1, figsize: tuple[float, float] = (6.4, 4.8),
           **subplots) -> tuple[Figure, object]:
    """A new figure and its axes (``Figure.subplots``: one Axes, or an array of them)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_png(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (a kill never leaves half a picture)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path
