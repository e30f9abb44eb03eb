"""Tetrahedral meshes of the vessel from a scene, generated with gmsh.

The result is a :class:`RawMesh`: plain arrays (nodes, 10- or 4-node
tetrahedra, boundary triangles) with named subdomains and boundaries. It is
cached on disk, keyed by the scene values it depends on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cache import build_lock, cache_dir, load_npz, save_npz
from ..scene import Scene

__all__ = ["RawMesh", "VOLUMES", "SURFACES", "export_msh", "generate_mesh", "read_msh",
           "solid_volumes"]

VOLUMES = ("blood", "wall", "muscle")
SURFACES = (
    "inlet", "outlet", "lumen_surface", "interface", "outer",
    "wall_inlet", "wall_outlet", "muscle_inlet", "muscle_outlet",
)
MESH_FORMAT_VERSION = 1


@dataclass(frozen=True)
class RawMesh:
    """A vessel mesh as plain arrays (SI units).

    Attributes
    ----------
    points : ndarray, shape (3, N)
        Node coordinates in metres (vertices and, for order 2, edge nodes).
    tets : ndarray, shape (4 or 10, E)
        Tetrahedra in gmsh node order (vertices first, then edge nodes
        (0,1), (1,2), (0,2), (0,3), (2,3), (1,3)).
    tet_volume : ndarray, shape (E,)
        Index into :data:`VOLUMES` of each tetrahedron.
    triangles : ndarray, shape (3, F)
        Vertex indices of the named boundary triangles.
    triangle_surface : ndarray, shape (F,)
        Index into :data:`SURFACES` of each triangle.
    """

    points: np.ndarray
    tets: np.ndarray
    tet_volume: np.ndarray
    triangles: np.ndarray
    triangle_surface: np.ndarray

    @property
    def order(self) -> int:
        """Geometric order of the tetrahedra (1 or 2)."""
        return 2 if self.tets.shape[0] == 10 else 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by name, for saving."""
        return {k: getattr(self, k) for k in
                ("points", "tets", "tet_volume", "triangles", "triangle_surface")}


def generate_mesh(scene: Scene, use_cache: bool = True) -> RawMesh:
    """Mesh the scene's geometry (or read its mesh file), with caching.

    Parameters
    ----------
    scene : Scene
    use_cache : bool
        Reuse a mesh cached for the same geometry and mesh values.

    Returns
    -------
    RawMesh
    """
    import gmsh

    geometry = scene.config.geometry
    extra = [MESH_FORMAT_VERSION, gmsh.__version__]
    if geometry.kind == "mesh":
        path = Path(geometry.mesh_file)
        if not path.is_file():
            raise ValueError(
                f"scene key `geometry.mesh_file` must name an existing .msh file, "
                f"but got {str(path)!r}"
            )
        extra.append(path.stat().st_mtime_ns)
    key = scene.digest(("scene", "geometry", "mesh"), extra=extra)
    path_npz = cache_dir("mesh") / f"mesh-{key}.npz"
    if use_cache:
        arrays = load_npz(path_npz)
        if arrays is not None:
            return RawMesh(**arrays)
    with build_lock(path_npz):  # one process meshes, the others wait and load
        arrays = load_npz(path_npz) if use_cache else None
        if arrays is not None:
            return RawMesh(**arrays)
        if geometry.kind == "mesh":
            raw = read_msh(Path(geometry.mesh_file), unit=scene.unit)
        else:
            raw = _mesh_with_gmsh(scene)
        save_npz(path_npz, raw.arrays())
    return raw


def solid_volumes(scene: Scene, raw: RawMesh) -> tuple[str, ...]:
    """The solid's volumes: the scene's, or with a user mesh the ones its file holds.

    With ``geometry.kind = "mesh"`` the file decides: a muscle present in the mesh is
    kept even when ``geometry.muscle_outer_radius`` is absent; the key given for a mesh
    without a muscle is refused.

    Raises
    ------
    ValueError
        Naming ``geometry.muscle_outer_radius`` when it contradicts the mesh.
    """
    if scene.config.geometry.kind != "mesh":
        return ("wall", "muscle") if scene.has_muscle else ("wall",)
    present = {VOLUMES[i] for i in np.unique(raw.tet_volume)}
    if scene.has_muscle and "muscle" not in present:
        raise ValueError("scene key `geometry.muscle_outer_radius` is given, but the mesh "
                         f"{scene.config.geometry.mesh_file} has no `muscle` volume: "
                         "drop the key, or add the muscle to the mesh")
    return tuple(v for v in ("wall", "muscle") if v in present)


def export_msh(scene: Scene, path: str | Path) -> None:
    """Mesh the scene with gmsh and write the ``.msh`` file (physical names included).

    The file can be given back as ``geometry.kind = "mesh"``; its coordinates
    are in the scene's ``length_unit``.
    """
    _mesh_with_gmsh(scene, write_to=Path(path))


def _mesh_with_gmsh(scene: Scene, write_to: Path | None = None) -> RawMesh:
    import gmsh

    g, m = scene.config.geometry, scene.config.mesh
    u = scene.unit
    L, a, b = g.length * u, g.lumen_radius * u, g.wall_outer_radius * u
    c = g.muscle_outer_radius * u if scene.has_muscle else None
    gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add(scene.name)
        occ = gmsh.model.occ
        if g.kind == "stenosis":
            volumes = _revolved_stenosis(occ, scene, L, a, b, c)
        else:
            volumes = [occ.addCylinder(0, 0, 0, 0, 0, L, r) for r in (a, b, c) if r]
        occ.fragment([(3, volumes[-1])], [(3, v) for v in volumes[:-1]])
        occ.synchronize()
        radii = [r for r in (a, b, c) if r]
        _name_entities(L, radii)
        _size_fields(scene, a, b)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
        gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.option.setNumber("Mesh.RandomSeed", 1.0)
        gmsh.model.mesh.generate(3)
        if m.order == 2:
            gmsh.model.mesh.setOrder(2)
        if write_to is not None:
            gmsh.model.mesh.affineTransform([1 / u, 0, 0, 0, 0, 1 / u, 0, 0, 0, 0, 1 / u, 0])
            gmsh.write(str(write_to))
        return _extract()
    finally:
        gmsh.finalize()


def _revolved_stenosis(occ, scene: Scene, L: float, a: float, b: float, c: float | None):
    """Blood, wall, muscle as solids of revolution of an (r, z) profile."""
    g = scene.config.geometry
    s, zc, w = g.stenosis_severity, g.stenosis_center_z * scene.unit, \
        g.stenosis_width * scene.unit
    zs = np.linspace(0.0, L, 41)
    rs = a * (1.0 - s * np.exp(-(((zs - zc) / w) ** 2)))
    profile = [occ.addPoint(r, 0.0, z) for r, z in zip(rs, zs, strict=True)]
    spline = occ.addSpline(profile)
    axis0, axisL = occ.addPoint(0, 0, 0), occ.addPoint(0, 0, L)
    p_in, p_out = profile[0], profile[-1]
    faces = [occ.addPlaneSurface([occ.addCurveLoop([
        occ.addLine(axis0, p_in), spline, occ.addLine(p_out, axisL), occ.addLine(axisL, axis0)
    ])])]
    inner_in, inner_out, inner = p_in, p_out, spline
    for r in (b, c):
        if r is None:
            break
        q_in, q_out = occ.addPoint(r, 0, 0), occ.addPoint(r, 0, L)
        outer = occ.addLine(q_in, q_out)
        faces.append(occ.addPlaneSurface([occ.addCurveLoop([
            occ.addLine(inner_in, q_in), outer, occ.addLine(q_out, inner_out), -inner
        ])]))
        inner_in, inner_out, inner = q_in, q_out, outer
    vols = []
    for f in faces:
        out = occ.revolve([(2, f)], 0, 0, 0, 0, 0, 1, 2 * math.pi)
        vols.append(next(tag for dim, tag in out if dim == 3))
    return vols


def _name_entities(L: float, radii: list[float]) -> None:
    """Physical groups by geometry: volumes by outer radius, surfaces by place."""
    import gmsh

    tol = 1e-3 * L
    vols = gmsh.model.getEntities(3)
    rmax = {tag: gmsh.model.getBoundingBox(3, tag)[3] for _, tag in vols}
    by_radius = sorted(rmax, key=rmax.get)
    for name, tag in zip(VOLUMES, by_radius, strict=False):
        gmsh.model.addPhysicalGroup(3, [tag], name=name)
    groups: dict[str, list[int]] = {}
    for _, tag in gmsh.model.getEntities(2):
        x0, y0, z0, x1, y1, z1 = gmsh.model.getBoundingBox(2, tag)
        layer = int(np.argmin([abs(max(abs(x0), abs(x1)) - r) for r in radii]))
        if z1 - z0 < tol:
            end = "inlet" if abs(z0) < tol else "outlet"
            name = end if layer == 0 else f"{VOLUMES[layer]}_{end}"
        else:
            name = ("lumen_surface", "interface", "outer")[layer]
            if layer == len(radii) - 1:
                name = "outer"
        groups.setdefault(name, []).append(tag)
    for name in SURFACES:
        if name in groups:
            gmsh.model.addPhysicalGroup(2, groups[name], name=name)


def _size_fields(scene: Scene, a: float, b: float) -> None:
    import gmsh

    m = scene.config.mesh
    u = scene.unit
    f = m.refinement  # scales every size below, the wall's and the lumen's too
    size, fine = m.size * u * f, m.refine_size * u * f
    wall_h = min(m.size * u, (b - a) / m.wall_layers) * f
    field = gmsh.model.mesh.field
    ball = field.add("Ball")
    cx, cy, cz = (v * u for v in m.refine_center)
    for k, v in dict(XCenter=cx, YCenter=cy, ZCenter=cz, Radius=m.refine_radius * u,
                     Thickness=m.refine_radius * u, VIn=fine, VOut=size).items():
        field.setNumber(ball, k, v)
    cyl = field.add("Cylinder")
    for k, v in dict(Radius=b * (1 + 1e-3), VIn=wall_h, VOut=size, XAxis=0, YAxis=0,
                     ZAxis=2 * scene.length("length"), ZCenter=0).items():
        field.setNumber(cyl, k, v)
    fields = [ball, cyl]
    if scene.has_muscle:
        # grade the muscle from the wall's size at the interface to `size` at the outside
        interface = [t for d, t in gmsh.model.getPhysicalGroups(2)
                     if gmsh.model.getPhysicalName(d, t) == "interface"]
        surfaces = list(gmsh.model.getEntitiesForPhysicalGroup(2, interface[0])) if interface else []
        dist = field.add("Distance")
        field.setNumbers(dist, "SurfacesList", surfaces)
        grade = field.add("Threshold")
        c = scene.length("muscle_outer_radius")
        for k, v in dict(InField=dist, SizeMin=wall_h, SizeMax=size, DistMin=0.0,
                         DistMax=c - b).items():
            field.setNumber(grade, k, v)
        fields.append(grade)
    both = field.add("Min")
    field.setNumbers(both, "FieldsList", fields)
    field.setAsBackgroundMesh(both)


def _extract() -> RawMesh:
    """Arrays of the current gmsh model, node tags compacted."""
    import gmsh

    tags, coords, _ = gmsh.model.mesh.getNodes()
    index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(len(tags))
    points = coords.reshape(-1, 3).T.copy()
    tets, tet_volume = [], []
    for dim, ptag in gmsh.model.getPhysicalGroups(3):
        vid = VOLUMES.index(gmsh.model.getPhysicalName(dim, ptag))
        for ent in gmsh.model.getEntitiesForPhysicalGroup(dim, ptag):
            types, _, nodes = gmsh.model.mesh.getElements(3, ent)
            for etype, en in zip(types, nodes, strict=True):
                npe = {4: 4, 11: 10}[int(etype)]
                conn = index[en.astype(np.int64)].reshape(-1, npe).T
                tets.append(conn)
                tet_volume.append(np.full(conn.shape[1], vid, dtype=np.int8))
    tris, tri_surface = [], []
    for dim, ptag in gmsh.model.getPhysicalGroups(2):
        sid = SURFACES.index(gmsh.model.getPhysicalName(dim, ptag))
        for ent in gmsh.model.getEntitiesForPhysicalGroup(dim, ptag):
            types, _, nodes = gmsh.model.mesh.getElements(2, ent)
            for etype, en in zip(types, nodes, strict=True):
                npe = {2: 3, 9: 6}[int(etype)]
                conn = index[en.astype(np.int64)].reshape(-1, npe).T[:3]
                tris.append(conn)
                tri_surface.append(np.full(conn.shape[1], sid, dtype=np.int8))
    return RawMesh(
        points=points,
        tets=np.hstack(tets),
        tet_volume=np.concatenate(tet_volume),
        triangles=np.hstack(tris),
        triangle_surface=np.concatenate(tri_surface),
    )


def read_msh(path: Path, unit: float = 1.0) -> RawMesh:
    """Read a user's gmsh ``.msh`` file with the physical names of :data:`VOLUMES`/:data:`SURFACES`.

    Parameters
    ----------
    path : Path
        The mesh file; coordinates are in the scene's ``length_unit``.
    unit : float
        Metres per file length unit.

    Raises
    ------
    ValueError
        When the file cannot be read, has no tetrahedra, or lacks the
        required names (``blood`` or ``wall``, ``lumen_surface``); the message
        lists the names missing and the names found.
    """
    import gmsh

    gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        try:
            gmsh.open(str(path))
        except Exception as exc:  # gmsh raises a bare Exception on unreadable files
            raise ValueError(f"scene key `geometry.mesh_file`: cannot read {path}: {exc}") from None
        found = {gmsh.model.getPhysicalName(d, t) for d, t in gmsh.model.getPhysicalGroups()}
        unknown = sorted(found - set(VOLUMES) - set(SURFACES))
        required = {"wall", "lumen_surface"}
        missing = sorted(required - found)
        if missing or not (found & {"wall", "muscle"}):
            raise ValueError(
                f"mesh file {path} lacks the physical names {', '.join(missing)}; "
                f"it has {', '.join(sorted(found)) or 'none'} (names allowed: "
                f"{', '.join(VOLUMES + SURFACES)})"
            )
        if unknown:
            for d, t in gmsh.model.getPhysicalGroups():
                if gmsh.model.getPhysicalName(d, t) in unknown:
                    gmsh.model.removePhysicalGroups([(d, t)])
        raw = _extract()
    finally:
        gmsh.finalize()
    if raw.tets.size == 0:
        raise ValueError(f"mesh file {path} has no tetrahedra in its named volumes")
    _check_axis(raw, path)
    return RawMesh(raw.points * unit, raw.tets, raw.tet_volume, raw.triangles,
                   raw.triangle_surface)


def _check_axis(raw: RawMesh, path: Path, tol: float = 1e-3) -> None:
    """Refuse a mesh whose vessel axis (inlet to outlet centroid) is not the z axis.

    The model takes the axis as z (inlet at z = 0, outlet at z = length, the stiff spot's
    centre and the points in those coordinates); the ends are the blood's ``inlet`` and
    ``outlet`` faces, else the wall's.
    """
    for ends in (("inlet", "outlet"), ("wall_inlet", "wall_outlet")):
        ids = [SURFACES.index(e) for e in ends]
        if all(np.any(raw.triangle_surface == i) for i in ids):
            break
    else:
        return  # no named ends: nothing to check against
    c = [raw.points[:, raw.triangles[:, raw.triangle_surface == i].ravel()].mean(axis=1)
         for i in ids]
    axis = c[1] - c[0]
    length = float(np.linalg.norm(axis))
    off = max(float(np.hypot(*c[0][:2])), float(np.hypot(*c[1][:2])))
    if length == 0 or np.hypot(axis[0], axis[1]) > tol * length or axis[2] <= 0 \
            or off > tol * length or abs(c[0][2]) > tol * length:
        where = ", ".join(f"{v:.4g}" for v in c[0])
        to = ", ".join(f"{v:.4g}" for v in c[1])
        raise ValueError(f"mesh file {path}: the vessel axis runs from the {ends[0]} centroid "
                         f"({where}) to the {ends[1]} centroid ({to}), but the model needs it "
                         "on the z axis from z = 0 (x = y = 0, outlet at larger z): rotate "
                         "and shift the mesh")
