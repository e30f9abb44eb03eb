import time
from contextlib import contextmanager

import numpy as np
import pytest

from bayesart import load_scene
from bayesart.mesh import SURFACES, export_msh, generate_mesh, region_mesh

COARSE = {"mesh.size": 1.5, "mesh.refine_radius": 0.0}


@pytest.fixture(scope="module")
def coronary(models_dir):
    return load_scene(models_dir / "coronary.toml", COARSE)


def test_named_volumes_and_surfaces(coronary):
    raw = generate_mesh(coronary)
    solid = region_mesh(raw, ("wall", "muscle"))
    blood = region_mesh(raw, ("blood",))
    assert set(solid.mesh.subdomains) == {"wall", "muscle"}
    assert {"lumen_surface", "interface", "outer", "wall_inlet", "wall_outlet",
            "muscle_inlet", "muscle_outlet"} <= set(solid.mesh.boundaries)
    assert {"inlet", "outlet", "lumen_surface"} <= set(blood.mesh.boundaries)
    # the lumen surface is the same set of triangles seen from both sides
    assert len(blood.mesh.boundaries["lumen_surface"]) == len(solid.mesh.boundaries["lumen_surface"])
    a, b, c = coronary.radii
    L = coronary.length("length")
    for name, radius in (("lumen_surface", a), ("interface", b), ("outer", c)):
        x = solid.mesh.p[:, solid.mesh.facets[:, solid.mesh.boundaries[name]].ravel()]
        assert np.hypot(x[0], x[1]) == pytest.approx(radius, rel=1e-9)
    z = solid.mesh.p[2, solid.mesh.facets[:, solid.mesh.boundaries["wall_outlet"]].ravel()]
    assert z == pytest.approx(L, rel=1e-12)
    # curved (order 2) elements: edge nodes on the circles too
    nodes = solid.mesh.doflocs[:, solid.mesh.nvertices:]
    r = np.hypot(nodes[0], nodes[1])
    assert np.min(np.abs(r - a)) < 1e-12 * a


def test_volumes_match_the_geometry(coronary):
    raw = generate_mesh(coronary)
    from skfem import Basis, ElementTetP0

    a, b, c = coronary.radii
    L = coronary.length("length")
    solid = region_mesh(raw, ("wall", "muscle"))
    basis = Basis(solid.mesh, ElementTetP0(), intorder=2)
    vol = basis.dx.sum(axis=1)
    wall = vol[solid.mesh.subdomains["wall"]].sum()
    # curved elements: the volume is exact up to the O(h^4) error of quadratic arcs
    assert wall == pytest.approx(np.pi * (b**2 - a**2) * L, rel=1e-4)
    assert vol.sum() == pytest.approx(np.pi * (c**2 - a**2) * L, rel=1e-4)


def test_quality_is_reported_and_checked(coronary):
    q = region_mesh(generate_mesh(coronary), ("wall", "muscle")).quality
    assert 0.1 < q.min_quality <= q.median_quality <= 1.0
    assert q.min_jacobian_ratio > 0.2


def test_degenerate_element_is_an_error():
    from bayesart.mesh.vessel import MeshQuality

    with pytest.raises(ValueError, match="degenerate element"):
        MeshQuality(10, 1e-6, 0.8, 1.0).check("wall")
    with pytest.raises(ValueError, match="inverted curved element"):
        MeshQuality(10, 0.5, 0.8, -0.2).check("wall")


def test_mesh_cache_is_reused_and_keyed_by_values(coronary):
    first = generate_mesh(coronary)
    t = time.perf_counter()
    again = generate_mesh(coronary)
    assert time.perf_counter() - t < 1.0
    np.testing.assert_array_equal(first.tets, again.tets)
    finer = generate_mesh(coronary.with_values({"mesh.size": 1.2}))
    assert finer.tets.shape[1] > first.tets.shape[1]


def test_corrupt_cache_is_rebuilt(coronary, tmp_path, monkeypatch):
    monkeypatch.setenv("BAYESART_CACHE", str(tmp_path))
    generate_mesh(coronary)
    (path,) = (tmp_path / "mesh").glob("mesh-*.npz")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.warns(UserWarning, match="corrupt"):
        raw = generate_mesh(coronary)
    assert raw.tets.shape[0] == 10


def test_user_mesh_file_round_trip(coronary, tmp_path):
    path = tmp_path / "vessel.msh"
    export_msh(coronary, path)
    user = coronary.with_values({"geometry.kind": "mesh", "geometry.mesh_file": str(path)})
    raw = generate_mesh(user, use_cache=False)
    ref = generate_mesh(coronary)
    assert raw.tets.shape == ref.tets.shape
    np.testing.assert_allclose(np.sort(raw.points[2]), np.sort(ref.points[2]), atol=1e-12)
    assert set(region_mesh(raw, ("wall", "muscle")).mesh.boundaries) >= {"lumen_surface", "outer"}


def test_user_mesh_missing_names_is_an_error(tmp_path, coronary):
    path = tmp_path / "bare.msh"
    with _gmsh_model(path) as gmsh:
        gmsh.model.occ.addBox(0, 0, 0, 1, 1, 1)
        gmsh.model.occ.synchronize()
        gmsh.model.addPhysicalGroup(3, [1], name="wall")
        gmsh.model.mesh.generate(3)
    user = coronary.with_values({"geometry.kind": "mesh", "geometry.mesh_file": str(path)})
    with pytest.raises(ValueError, match="lacks the physical names lumen_surface"):
        generate_mesh(user, use_cache=False)


def test_stenosis_narrows_the_lumen(models_dir):
    s = load_scene(models_dir / "coronary_stenosis.toml", COARSE)
    blood = region_mesh(generate_mesh(s), ("blood",))
    m = blood.mesh
    x = m.p[:, m.facets[:, m.boundaries["lumen_surface"]].ravel()]
    r, z = np.hypot(x[0], x[1]), x[2]
    a = s.length("lumen_radius")
    g = s.values["geometry"]
    expected = a * (1 - g["stenosis_severity"] * np.exp(-((z - g["stenosis_center_z"] * 1e-3)
                                                        / (g["stenosis_width"] * 1e-3)) ** 2))
    # the spline profile interpolates the Gaussian narrowing
    np.testing.assert_allclose(r, expected, rtol=2e-3)
    assert r.min() < 0.75 * a


def test_surface_names_are_known():
    assert "lumen_surface" in SURFACES and "inlet" in SURFACES


def test_the_finer_data_model_refines_every_region(models_dir):
    """Element counts grow as f^-3 in the blood, the wall and the muscle (f = FINER_FACTOR)."""
    from bayesart.estimation.data import FINER_FACTOR, finer_scene
    from bayesart.mesh.generate import VOLUMES

    scene = load_scene(models_dir / "coronary.toml")
    base, fine = generate_mesh(scene), generate_mesh(finer_scene(scene))
    expected = FINER_FACTOR**-3
    for name in ("blood", "wall", "muscle"):
        k = VOLUMES.index(name)
        ratio = np.sum(fine.tet_volume == k) / np.sum(base.tet_volume == k)
        print(f"{name}: {np.sum(base.tet_volume == k)} -> {np.sum(fine.tet_volume == k)} "
              f"elements, x{ratio:.2f} (f^-3 = {expected:.2f})")
        assert ratio == pytest.approx(expected, rel=0.3), name


def test_a_user_mesh_keeps_its_muscle_without_the_radius_key(coronary, tmp_path):
    """The mesh decides the solid's volumes; a key that contradicts it is refused by name."""
    from bayesart.mesh import solid_volumes
    from bayesart.physics import SolidModel

    path = tmp_path / "vessel.msh"
    export_msh(coronary, path)  # with its muscle
    user = coronary.with_values({"geometry.muscle_outer_radius": None,  # None: absent
                                 "geometry.kind": "mesh", "geometry.mesh_file": str(path)})
    assert not user.has_muscle  # the key is absent ...
    raw = generate_mesh(user, use_cache=False)
    assert solid_volumes(user, raw) == ("wall", "muscle")  # ... and the muscle is kept
    solid = SolidModel.from_scene(user)
    ref = SolidModel.from_scene(coronary)
    assert set(solid.spaces.region.mesh.subdomains) == {"wall", "muscle"}
    assert solid.sizes == ref.sizes
    # the muscle's own modulus there, as in the generated mesh
    muscle = solid.spaces.region.mesh.subdomains["muscle"]
    assert np.all(solid.shear_modulus()[muscle] == coronary.values["muscle"]["shear_modulus"])
    # a wall-only mesh with the key is refused, naming it
    no_muscle = coronary.with_values({"geometry.muscle_outer_radius": None})
    path2 = tmp_path / "wall.msh"
    export_msh(no_muscle, path2)
    wrong = coronary.with_values({"geometry.kind": "mesh", "geometry.mesh_file": str(path2)})
    with pytest.raises(ValueError, match="`geometry.muscle_outer_radius` is given, but the mesh"):
        solid_volumes(wrong, generate_mesh(wrong, use_cache=False))


def test_a_user_mesh_off_the_z_axis_is_refused(coronary, tmp_path):
    path = tmp_path / "vessel.msh"
    export_msh(coronary, path)
    tilted = tmp_path / "tilted.msh"
    with _gmsh_model(tilted) as gmsh:
        gmsh.open(str(path))
        c, s = np.cos(0.3), np.sin(0.3)  # 0.3 rad about the x axis
        gmsh.model.mesh.affineTransform([1, 0, 0, 0, 0, c, -s, 0, 0, s, c, 0])
    user = coronary.with_values({"geometry.kind": "mesh", "geometry.mesh_file": str(tilted)})
    with pytest.raises(ValueError, match="the vessel axis runs from the inlet centroid"):
        generate_mesh(user, use_cache=False)
    # the untilted file passes the same check
    ok = coronary.with_values({"geometry.kind": "mesh", "geometry.mesh_file": str(path)})
    assert generate_mesh(ok, use_cache=False).tets.size


@contextmanager
def _gmsh_model(path):
    """A gmsh session whose model is written to ``path`` at the end."""
    import gmsh

    gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        yield gmsh
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
