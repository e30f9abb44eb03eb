"""scikit-fem meshes of vessel regions (solid: wall + muscle; blood), with names and quality."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skfem import MeshTet1, MeshTet2

from .generate import SURFACES, VOLUMES, RawMesh

__all__ = ["MeshQuality", "RegionMesh", "region_mesh"]

# gmsh's 10-node tetrahedron: the edge node k + 4 sits on the edge between these vertices
GMSH_TET10_EDGES = np.array([(0, 1), (1, 2), (0, 2), (0, 3), (2, 3), (1, 3)])
MIN_QUALITY = 1e-3


@dataclass(frozen=True)
class MeshQuality:
    """Element quality of a mesh.

    ``min_quality``/``median_quality`` are the mean-ratio shape measure of the
    straight tetrahedra (1 for a regular tetrahedron, 0 for a degenerate one);
    ``min_jacobian_ratio`` is the smallest ratio of the smallest to the largest
    Jacobian determinant inside an element (1 for straight elements; <= 0 means
    a curved element is inverted).
    """

    n_elements: int
    min_quality: float
    median_quality: float
    min_jacobian_ratio: float

    def check(self, where: str) -> None:
        """Raise ``ValueError`` for a degenerate or inverted element."""
        if not self.min_quality > MIN_QUALITY:
            raise ValueError(
                f"the {where} mesh has a degenerate element: quality {self.min_quality:.3g} "
                f"(must be > {MIN_QUALITY:g}); refine or repair the mesh"
            )
        if not self.min_jacobian_ratio > 0:
            raise ValueError(
                f"the {where} mesh has an inverted curved element: Jacobian ratio "
                f"{self.min_jacobian_ratio:.3g} (must be > 0); use `mesh.order = 1` or refine"
            )


@dataclass(frozen=True)
class RegionMesh:
    """The scikit-fem mesh of some vessel volumes.

    Attributes
    ----------
    mesh : skfem.MeshTet1 or skfem.MeshTet2
        With ``mesh.subdomains`` (element indices of each volume) and
        ``mesh.boundaries`` (facet indices of each named surface).
    volumes : tuple of str
        The volumes it holds.
    quality : MeshQuality
    """

    mesh: MeshTet1
    volumes: tuple[str, ...]
    quality: MeshQuality

    def element_volume(self) -> np.ndarray:
        """Index into ``volumes`` of each element."""
        out = np.empty(self.mesh.nelements, dtype=np.int64)
        for k, name in enumerate(self.volumes):
            out[self.mesh.subdomains[name]] = k
        return out


def region_mesh(raw: RawMesh, volumes: tuple[str, ...]) -> RegionMesh:
    """Build the scikit-fem mesh of the named volumes of ``raw``.

    Parameters
    ----------
    raw : RawMesh
    volumes : tuple of str
        Names from :data:`~bayesart.mesh.generate.VOLUMES`.

    Raises
    ------
    ValueError
        When a volume is absent from the mesh, or an element is degenerate or
        inverted.
    """
    ids = []
    for name in volumes:
        vid = VOLUMES.index(name)
        if not np.any(raw.tet_volume == vid):
            raise ValueError(f"the mesh has no `{name}` volume (it has "
                             + ", ".join(VOLUMES[i] for i in np.unique(raw.tet_volume)) + ")")
        ids.append(vid)
    keep = np.isin(raw.tet_volume, ids)
    tets = raw.tets[:, keep]
    vert = np.unique(tets[:4])
    local = np.full(raw.points.shape[1], -1, dtype=np.int64)
    local[vert] = np.arange(len(vert))
    t = local[tets[:4]]
    m1 = MeshTet1(np.ascontiguousarray(raw.points[:, vert]), np.ascontiguousarray(t))
    mesh = m1 if raw.order == 1 else _quadratic(m1, tets, local, raw.points)
    vol_of_element = raw.tet_volume[keep]
    subdomains = {name: np.nonzero(vol_of_element == vid)[0].astype(np.int32)
                  for name, vid in zip(volumes, ids, strict=True)}
    boundaries = _boundaries(mesh, raw, local)
    mesh = mesh.with_subdomains(subdomains).with_boundaries(boundaries)
    quality = _quality(mesh)
    quality.check("+".join(volumes))
    return RegionMesh(mesh=mesh, volumes=tuple(volumes), quality=quality)


def _pair_keys(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    return lo.astype(np.int64) * n + hi


def _quadratic(m1: MeshTet1, tets: np.ndarray, local: np.ndarray, points: np.ndarray) -> MeshTet2:
    """The curved mesh: gmsh's edge nodes replace the straight edge midpoints."""
    m2 = MeshTet2.from_mesh(m1)
    nv = m1.nvertices
    keys, nodes = [], []
    for k, (i, j) in enumerate(GMSH_TET10_EDGES):
        keys.append(_pair_keys(local[tets[i]], local[tets[j]], nv))
        nodes.append(tets[4 + k])
    keys, nodes = np.concatenate(keys), np.concatenate(nodes)
    keys, first = np.unique(keys, return_index=True)
    nodes = nodes[first]
    edge_keys = _pair_keys(m2.edges[0], m2.edges[1], nv)
    pos = np.searchsorted(keys, edge_keys)
    if np.any(pos >= len(keys)) or np.any(keys[np.minimum(pos, len(keys) - 1)] != edge_keys):
        raise ValueError("the quadratic mesh has edges without an edge node")
    doflocs = m2.doflocs.copy()
    mid = doflocs[:, nv:]
    new = points[:, nodes[pos]]
    edge_len = np.linalg.norm(m1.p[:, m2.edges[0]] - m1.p[:, m2.edges[1]], axis=0)
    if np.any(np.linalg.norm(new - mid, axis=0) > 0.25 * edge_len):
        raise ValueError("an edge node of the quadratic mesh lies far from its edge "
                         "(node order not understood)")
    doflocs[:, nv:] = new
    return MeshTet2(np.ascontiguousarray(doflocs), np.ascontiguousarray(m2.t))


def _boundaries(mesh: MeshTet1, raw: RawMesh, local: np.ndarray) -> dict[str, np.ndarray]:
    nv = mesh.nvertices
    if nv >= 2_000_000:
        raise ValueError(f"meshes with more than 2e6 vertices are not supported (got {nv})")
    f = np.sort(mesh.facets, axis=0).astype(np.int64)
    fkeys = (f[0] * nv + f[1]) * nv + f[2]
    order = np.argsort(fkeys)
    fkeys_sorted = fkeys[order]
    out = {}
    for sid, name in enumerate(SURFACES):
        tri = raw.triangles[:, raw.triangle_surface == sid]
        if tri.size == 0:
            continue
        lt = local[tri]
        lt = lt[:, np.all(lt >= 0, axis=0)]
        if lt.size == 0:
            continue
        lt = np.sort(lt, axis=0)
        k = (lt[0] * nv + lt[1]) * nv + lt[2]
        pos = np.searchsorted(fkeys_sorted, k)
        ok = fkeys_sorted[np.minimum(pos, len(fkeys_sorted) - 1)] == k
        if not np.all(ok):
            raise ValueError(f"{np.count_nonzero(~ok)} triangles of `{name}` are not facets of "
                             "the volume mesh (the mesh is not conforming)")
        out[name] = np.sort(order[pos]).astype(np.int32)
    return out


def _quality(mesh: MeshTet1) -> MeshQuality:
    p = mesh.p[:, mesh.t]  # (3, 4, E)
    e = [p[:, j] - p[:, i] for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]
    vol = np.abs(np.einsum("ik,ik->k", e[0], np.cross(e[1], e[2], axis=0))) / 6.0
    sum_l2 = sum(np.sum(v * v, axis=0) for v in e)
    q = 12.0 * (3.0 * vol) ** (2.0 / 3.0) / sum_l2
    ratio = 1.0
    if isinstance(mesh, MeshTet2):
        X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1],
                      [0.25, 0.25, 0.25], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5],
                      [0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5]], dtype=float).T
        det = mesh._mapping().detDF(X)  # (E, nX)
        lo, hi = det.min(axis=1), det.max(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            same = np.where(hi < 0, hi / lo, lo / hi)
        ratio = float(np.min(np.nan_to_num(same, nan=0.0, posinf=0.0, neginf=0.0)))
    return MeshQuality(
        n_elements=mesh.nelements,
        min_quality=float(q.min()),
        median_quality=float(np.median(q)),
        min_jacobian_ratio=ratio,
    )
