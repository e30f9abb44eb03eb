"""Reduced operators over tiles of the box: a moving spot served by local bases.

A spot that moves is the hard case of linear reduction: over locate.toml's window (z0
over 2 mm, phi0 over 0.8 rad) one basis needs about 100 vectors and 214 EIM terms for a
relative error of 1e-4 (docs/benchmarks.md), more than the error bound's pieces and the
online cost allow. Over a quarter of the window it needs about 50 vectors and 140 terms.
:class:`TiledOperator` splits the box along some free parameters (``tiles = {"z0": 2,
"phi0": 2}``), builds one :class:`ReducedOperator` per tile (each certified over its own
box, cached on its own) and serves each theta by the tile that holds it.

The likelihood is the tile's: across a tile's edge the prediction jumps by the difference
of the two tiles' errors there. Each tile's output "bounds" are estimators of its error
(norms estimated from below; see :class:`~bayesart.reduced.bound.ErrorBound`), so they
estimate the jump's size, they do not bound it; a posterior sampled across edges sees a
misfit discontinuous by that much (docs/api.md: median 0.06 nats, at most 0.28 near the
truth at 30 dB).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..measure.measurements import Measurements
from ..measure.observation import Observation
from ..operators.protocol import (
    Theta,
    check_box,
    check_inside,
    outside_box,
    theta_array,
    theta_rows,
    wrap_periodic,
)
from ..scene import Scene
from .bound import ErrorBound
from .operator import ReducedOperator

__all__ = ["TiledOperator", "TiledProjection", "describe", "reduced_operator", "tile_boxes"]


def _splits(parameters: Sequence[str], tiles: Mapping[str, int]) -> dict[str, int]:
    """``tiles`` checked: free parameters with integer counts >= 1 (the others 1)."""
    if not isinstance(tiles, Mapping):
        raise ValueError(f"`tiles` must be a table of parameter = number of tiles, but got "
                         f"{tiles!r}")
    for k, n in tiles.items():
        if k not in parameters:
            raise ValueError(f"`tiles` names {k!r}, which is not a free parameter; the free "
                             f"parameters are {tuple(parameters)}")
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"`tiles[{k!r}]` must be an integer >= 1, but got {n!r}")
    return {k: int(tiles.get(k, 1)) for k in parameters}


def _edges(name: str, lo: float, hi: float, n: int) -> np.ndarray:
    """The tiles' edges along one parameter: even in log for alpha, else linear.

    Rounded to 1e-12 of the box's width, so that a tile's box reads as it would be written
    (z0 in [6.2, 6.8], not [6.2, 6.800000000000001]; phi0 0, not 1e-17) and a plan over
    it shares its build; the ends are the box's own.
    """
    e = (np.exp(np.linspace(np.log(lo), np.log(hi), n + 1)) if name == "alpha"
         else np.linspace(lo, hi, n + 1))
    e = np.round(e, 12 - int(np.floor(np.log10(hi - lo))))
    e[0], e[-1] = lo, hi
    return e


def tile_boxes(box: Mapping[str, tuple[float, float]], tiles: Mapping[str, int]
               ) -> list[dict[str, tuple[float, float]]]:
    """The boxes of the tiles of ``box``, split ``tiles[k]`` times along each parameter k.

    In C order of the parameters of ``box`` (the last varies fastest); edges even in the
    parameter (in log alpha). A parameter ``tiles`` leaves out is not split.
    """
    names = tuple(box)
    n = _splits(names, tiles)
    edges = {k: _edges(k, *box[k], n[k]) for k in names}
    out = []
    for index in np.ndindex(*(n[k] for k in names)):
        out.append({k: (float(edges[k][i]), float(edges[k][i + 1]))
                    for k, i in zip(names, index, strict=True)})
    return out


class TiledProjection:
    """The misfit of one dataset, each row of theta through its tile's projection."""

    def __init__(self, parts: Sequence, edges: Sequence[np.ndarray], parameters: Sequence[str]):
        self.parts, self._edges, self.parameters = list(parts), list(edges), tuple(parameters)

    def _by_tile(self, thetas: ArrayLike, part: Callable[[Any, np.ndarray], np.ndarray],
                 shape: tuple[int, ...]) -> np.ndarray:
        """``part(projection, rows)`` of each tile's rows of ``thetas``, put back in order.

        ``thetas`` is checked here, once: each tile's projection gets its rows as checked.
        """
        T = theta_rows(thetas, self.parameters)
        out = np.empty((len(T), *shape))
        tile = _tile_index(self._edges, T, self.parameters)
        for t in np.unique(tile):
            rows = tile == t
            out[rows] = part(self.parts[t], T[rows])
        return out

    def sums(self, thetas: ArrayLike) -> np.ndarray:
        """||y_u - a_u||^2 and ||y_v - a_v||^2 for each row of ``thetas``, shape (n, 2)."""
        return self._by_tile(thetas, lambda p, T: p.sums(T, checked=True), (2,))

    def sum(self, theta: Theta) -> tuple[float, float]:
        """The two sums of squares at one theta."""
        s = self.sums(theta_array(theta, self.parameters)[None])[0]
        return float(s[0]), float(s[1])

    def weighted(self, thetas: ArrayLike, weights: tuple[float, float]) -> np.ndarray:
        """w_u S_u + w_v S_v for each row of ``thetas``, shape (n,)."""
        return self._by_tile(thetas, lambda p, T: p.weighted(T, weights, checked=True), ())


def _tile_index(edges: Sequence[np.ndarray], T: np.ndarray,
                parameters: Sequence[str]) -> np.ndarray:
    """The tile of each (checked) row of ``T``: the edge's theta to the tile above it.

    An angle is read at the turn nearest the box (phi0 + 2 pi is phi0's tile).
    """
    T = wrap_periodic(T, parameters, {k: (e[0], e[-1]) for k, e in zip(parameters, edges,
                                                                        strict=True)})
    index = [np.clip(np.searchsorted(e, T[:, j], side="right") - 1, 0, len(e) - 2)
             for j, e in enumerate(edges)]
    return np.ravel_multi_index(index, [len(e) - 1 for e in edges])


class TiledOperator:
    """One reduced operator per tile of the box; each theta served by the tile holding it.

    Parameters
    ----------
    tiles : sequence of ReducedOperator
        Built over the boxes of :func:`tile_boxes` (``box``, ``splits``), in its order, or
        over boxes that hold them (a cached larger build), for the same scene, free
        parameters, points and times.
    box : mapping
        The whole box.
    splits : mapping
        Number of tiles along each free parameter.

    Attributes
    ----------
    parameters, times, displacement_points, velocity_points
        As every forward operator's (the tiles').
    box : dict
        The whole box, which the tiles cover.
    """

    def __init__(self, tiles: Sequence[ReducedOperator], box: Mapping[str, tuple[float, float]],
                 splits: Mapping[str, int]):
        self.tiles = list(tiles)
        first = self.tiles[0]
        self.parameters = first.parameters
        self.box = check_box(self.parameters, box)
        self.splits = _splits(self.parameters, splits)
        expected = tile_boxes(self.box, self.splits)
        if len(expected) != len(self.tiles):
            raise ValueError(f"`tiles` holds {len(self.tiles)} operators, but `splits` "
                             f"{self.splits} make {len(expected)} tiles")
        for t, b in zip(self.tiles, expected, strict=True):  # a cached larger box serves too
            if t.parameters != self.parameters or not all(
                    t.box[k][0] <= b[k][0] + 1e-12 * (b[k][1] - b[k][0])
                    and t.box[k][1] >= b[k][1] - 1e-12 * (b[k][1] - b[k][0])
                    for k in self.parameters):
                raise ValueError(f"a tile's operator has parameters {t.parameters} over "
                                 f"{t.box}; expected {self.parameters} over {b}")
        self.scene: Scene = first.scene
        self.times = first.times
        self.displacement_points = first.displacement_points
        self.velocity_points = first.velocity_points
        self._edges = [_edges(k, *self.box[k], self.splits[k]) for k in self.parameters]

    @classmethod
    def build(cls, scene: Scene, parameters: Sequence[str], box: Mapping[str, tuple[float, float]],
              tiles: Mapping[str, int], tol: float = 1e-6, cache: bool = True,
              progress: Callable[[str], None] | None = None, **options) -> TiledOperator:
        """Build (or load from the cache) one :class:`ReducedOperator` per tile of ``box``.

        ``tol``, ``cache`` and ``**options`` are those of :meth:`ReducedOperator.build`;
        ``tiles`` the number of tiles along some free parameters, e.g. ``{"z0": 2,
        "phi0": 2}``. Each tile's build is cached on its own: a rerun after an
        interruption builds only the tiles not yet built.
        """
        parameters = tuple(parameters)
        box = check_box(parameters, box)
        splits = _splits(parameters, tiles)  # before any build
        say = progress or (lambda s: None)
        boxes = tile_boxes(box, splits)
        built = []
        for i, b in enumerate(boxes):
            say(f"tile {i + 1} of {len(boxes)}: "
                + ", ".join(f"{k} [{lo:g}, {hi:g}]" for k, (lo, hi) in b.items() if splits[k] > 1))
            tile = ReducedOperator.build(scene, parameters, box=b, tol=tol, cache=cache,
                                         progress=progress, **options)
            tile.release_full_order()  # ~1.5 GB each on the default mesh: not kept for all tiles
            built.append(tile)
        return cls(built, box, splits)

    def tile_of(self, thetas: ArrayLike) -> np.ndarray:
        """The tile of each row of ``thetas``, as an index into ``tiles``.

        A theta on an edge between tiles goes to the tile above it; a theta outside the
        box to the nearest tile (whose box then refuses an error bound).
        """
        return _tile_index(self._edges, theta_rows(thetas, self.parameters), self.parameters)

    def at(self, theta: Theta) -> ReducedOperator:
        """The tile's reduced operator that serves ``theta`` (its basis, its fields)."""
        return self.tiles[int(self.tile_of(theta_array(theta, self.parameters)[None])[0])]

    def predict(self, theta: Theta, *, extrapolate: bool = False) -> Measurements:
        """Predicted measurements at ``theta`` by the tile that holds it.

        Outside the tiles' box: refused unless ``extrapolate``, as by
        :meth:`ReducedOperator.predict`.
        """
        if not extrapolate:
            check_inside(theta_array(theta, self.parameters), self.parameters, self.box,
                         "this tiled operator")
        return self.at(theta).predict(theta, extrapolate=extrapolate)

    def jacobian(self, theta: Theta, *, extrapolate: bool = False
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Derivatives of the tile's predictions in theta (outside the box: as :meth:`predict`)."""
        if not extrapolate:
            check_inside(theta_array(theta, self.parameters), self.parameters, self.box,
                         "this tiled operator")
        return self.at(theta).jacobian(theta, extrapolate=extrapolate)

    def error_bound(self, theta: Theta) -> ErrorBound:
        """The error bound of the tile that holds ``theta`` (refused outside the box)."""
        T = theta_array(theta, self.parameters)
        if (where := outside_box(T, self.parameters, self.box)) is not None:
            raise ValueError(f"{where}, the box this tiled operator was built for: no error "
                             "bound there")
        return self.at(theta).error_bound(theta)

    def project(self, data: Observation | Measurements, error=None) -> TiledProjection:
        """The misfit of ``data`` projected by every tile (see :class:`TiledProjection`)."""
        parts = [t.project(data) if error is None else t.project(data, error=error)
                 for t in self.tiles]
        return TiledProjection(parts, self._edges, self.parameters)

    def at_displacement_points(self, points: np.ndarray) -> TiledOperator:
        """The same tiles observing displacement at ``points`` (m)."""
        return TiledOperator([t.at_displacement_points(points) for t in self.tiles], self.box,
                             self.splits)

    def observing(self, displacement=None, velocity=None, times=None) -> TiledOperator:
        """The same tiles observing a subset of the points and times (``ReducedOperator.observing``)."""
        return TiledOperator([t.observing(displacement, velocity, times) for t in self.tiles],
                             self.box, self.splits)

    @property
    def n_velocity(self) -> int:
        """Number of velocity points."""
        return self.tiles[0].n_velocity

    @property
    def size(self) -> int:
        """The largest basis size of the tiles."""
        return max(t.size for t in self.tiles)

    @property
    def n_terms(self) -> int:
        """The largest number of affine terms of the tiles."""
        return max(t.n_terms for t in self.tiles)

    @property
    def report(self) -> dict[str, Any]:
        """The tiles' build reports, summed (times) and at their worst (bounds)."""
        reps = [t.report for t in self.tiles]

        def total(key):
            vals = [r.get(key) for r in reps]
            return None if any(v is None for v in vals) else float(sum(vals))

        out: dict[str, Any] = {
            "tiles": len(reps), "splits": {k: n for k, n in self.splits.items() if n > 1},
            "basis_sizes": [t.size for t in self.tiles],
            "eim_terms_per_tile": [t.n_terms for t in self.tiles],
            "training_bound": max(float(r.get("training_bound", np.nan)) for r in reps),
            "offline_build_s": total("offline_build_s"),
            "output_maps_s": total("output_maps_s"),
        }
        for key in ("cached_load_s", "full_order_setup_s", "greedy_steps", "krylov_solves",
                    "corrections_skipped"):
            if total(key) is not None:
                out[key] = total(key)
        if all(r.get("krylov_iterations_max") is not None for r in reps):
            out["krylov_iterations_max"] = max(r["krylov_iterations_max"] for r in reps)
        stages = dict.fromkeys(k for r in reps for k in r  # in the builds' order
                               if k.startswith("stage_") and k.endswith("_s"))
        for k in stages:
            out[k] = float(sum(r.get(k, 0.0) for r in reps))
        return out


def reduced_operator(scene: Scene, parameters: Sequence[str],
                     box: Mapping[str, tuple[float, float]] | None = None, tol: float = 1e-6,
                     tiles: Mapping[str, int] | None = None, **kwargs
                     ) -> ReducedOperator | TiledOperator:
    """A :class:`ReducedOperator`, or a :class:`TiledOperator` when ``tiles`` split the box."""
    if tiles and any(n != 1 for n in _splits(tuple(parameters), tiles).values()):
        if box is None:
            raise ValueError("`tiles` split a box: give the box (`box`)")
        return TiledOperator.build(scene, parameters, box, tiles, tol=tol, **kwargs)
    return ReducedOperator.build(scene, parameters, box=box, tol=tol, **kwargs)


def describe(rom: ReducedOperator | TiledOperator) -> str:
    """A reduced operator's size as the log lines name it.

    "basis 32, 214 affine terms", or "4 tiles, basis up to 55, up to 141 affine terms".
    """
    if isinstance(rom, TiledOperator):
        return f"{len(rom.tiles)} tiles, basis up to {rom.size}, up to {rom.n_terms} affine terms"
    return f"basis {rom.size}, {rom.n_terms} affine terms"
