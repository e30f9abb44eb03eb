import numpy as np
import pytest

from bayesart import load_scene
from bayesart.physics import SolidModel, solve_solid
from bayesart.physics.assembly import refill_numba, refill_numpy
from bayesart.verification.lame import lame_layered_displacement


@pytest.fixture(scope="module")
def homogeneous(models_dir):
    scene = load_scene(models_dir / "homogeneous.toml")
    return scene, solve_solid(scene)


def test_layered_lame_at_default_mesh(homogeneous):
    """Incompressible plane strain: u(a) = C / a, C = p / (2 sum G_i (r_i^-2 - r_{i+1}^-2))."""
    scene, result = homogeneous
    a, b, c = scene.radii
    G = [6e6, 7e5]
    p = result.peak_pressure
    assert p == 16000.0
    C = p / (2 * (G[0] * (a**-2 - b**-2) + G[1] * (b**-2 - c**-2)))
    assert result.lumen_radial_displacement_mean == pytest.approx(C / a, rel=5e-3)
    u = p * result.unit_displacement
    assert result.model.mean_radial_displacement(u, "interface") == pytest.approx(C / b, rel=5e-3)
    assert result.model.mean_radial_displacement(u, "outer") == pytest.approx(C / c, rel=5e-3)
    # the wall's largest displacement is at the lumen; small strain holds (1e-3 of the radius)
    assert result.max_wall_displacement == pytest.approx(C / a, rel=0.02)
    assert result.max_wall_displacement / a < 5e-3


def test_incompressibility_holds_exactly(homogeneous):
    _, result = homogeneous
    m = result.model
    from skfem import asm

    from bayesart.physics.solid import _divergence

    B = asm(_divergence, m.spaces.u, m.spaces.p)
    # the discrete constraint int q div u = 0 for every pressure test function
    residual = B @ result.unit_displacement
    scale = np.abs(B).sum(axis=1).A1 * np.abs(result.unit_displacement).max()
    assert np.max(np.abs(residual) / scale) < 1e-9


def test_pressure_is_split_across_the_interface(homogeneous):
    _, result = homogeneous
    sp = result.model.spaces
    # the pressure space has copies of the interface vertices for the muscle
    assert sp.n_pressure > result.model.spaces.region.mesh.nvertices
    # and the solid pressure really jumps there (the two layers differ in G)
    split = sp.p.mesh
    n0 = sp.region.mesh.nvertices
    copies = np.arange(n0, split.nvertices)
    wall_t = sp.region.mesh.t[:, sp.region.mesh.subdomains["muscle"]]
    split_t = split.t[:, sp.region.mesh.subdomains["muscle"]]
    original = wall_t[split_t >= n0]
    jump = result.unit_pressure[split_t[split_t >= n0]] - result.unit_pressure[original]
    assert len(copies) > 0 and np.median(np.abs(jump)) > 0.05


@pytest.mark.slow
@pytest.mark.parametrize("nu", [0.3, 0.49, 0.499, 0.4999, 0.5])
def test_no_locking_as_nu_tends_to_half(models_dir, nu):
    scene = load_scene(models_dir / "homogeneous.toml",
                       {"wall.poisson_ratio": nu, "muscle.poisson_ratio": nu})
    result = solve_solid(scene)
    a, _, c = scene.radii
    p = result.peak_pressure
    exact_a = lame_layered_displacement(a, scene.radii, [6e6, 7e5], nu, p)
    exact_c = lame_layered_displacement(c, scene.radii, [6e6, 7e5], nu, p)
    u = p * result.unit_displacement
    assert result.lumen_radial_displacement_mean == pytest.approx(exact_a, rel=1e-2)
    assert result.model.mean_radial_displacement(u, "outer") == pytest.approx(exact_c, rel=1e-2)


def _l2_error(scene, result):
    """Relative L2 error of the displacement field against the Lamé field u_r(r) e_r."""
    m = result.model
    basis = m.spaces.u
    u = result.peak_pressure * result.unit_displacement
    uh = np.asarray(basis.interpolate(u))  # (3, E, Q)
    x = m.spaces.quadrature_points
    r = np.hypot(x[0], x[1])
    G = [6e6, 7e5][: len(scene.radii) - 1]
    ur = lame_layered_displacement(r, scene.radii, G, 0.5, result.peak_pressure)
    exact = np.stack([ur * x[0] / r, ur * x[1] / r, 0 * r])
    dx = basis.dx
    return np.sqrt(np.sum(np.sum((uh - exact) ** 2, axis=0) * dx) / np.sum(np.sum(exact**2, 0) * dx))


@pytest.mark.slow
def test_mesh_refinement_order(tmp_path):
    """Wall alone under lumen pressure: errors fall at least as h^1.8 (P2: h^3 expected)."""
    path = tmp_path / "tube.toml"
    path.write_text("[geometry]\nlength = 13.0\nlumen_radius = 1.25\nwall_outer_radius = 1.75\n"
                    "[wall.shear_modulus]\nG_s = 6e6\ncenter = [1.5, 0.0, 6.5]\n")
    h = np.array([0.5, 0.35, 0.25])
    err_mean, err_l2 = [], []
    for size in h:
        scene = load_scene(path, {"mesh.size": float(size), "mesh.refine_radius": 0.0})
        result = solve_solid(scene)
        a, b = scene.radii
        exact = lame_layered_displacement(a, scene.radii, [6e6], 0.5, result.peak_pressure)
        err_mean.append(abs(result.lumen_radial_displacement_mean / exact - 1))
        err_l2.append(_l2_error(scene, result))
    order_mean = np.polyfit(np.log(h), np.log(err_mean), 1)[0]
    order_l2 = np.polyfit(np.log(h), np.log(err_l2), 1)[0]
    assert order_mean >= 1.8, (err_mean, order_mean)
    assert order_l2 >= 1.8, (err_l2, order_l2)


@pytest.fixture(scope="module")
def coarse_model(models_dir):
    scene = load_scene(models_dir / "coronary.toml", {"mesh.size": 1.5, "mesh.refine_radius": 0.0})
    return SolidModel.from_scene(scene)


def test_numba_refill_equals_numpy_and_generic_assembly(coarse_model, rng):
    m = coarse_model
    G = m.shear_modulus({"G_s": 1.1e7, "alpha": 5}) * rng.uniform(0.5, 1.5,
                                                                  size=m.spaces.p.dx.shape)
    d_numba = np.zeros(m.pattern.nnz)
    d_numpy = np.zeros(m.pattern.nnz)
    refill_numba(m.elasticity, G, d_numba)
    refill_numpy(m.elasticity, G, d_numpy)
    scale = np.abs(d_numpy).max()
    assert np.max(np.abs(d_numba - d_numpy)) <= 1e-12 * scale
    K = m.pattern.copy()
    K.data = d_numba
    nf = len(m.free)
    generic = m.generic_stiffness(G)
    assert abs(K[:nf, :nf] - generic).max() <= 1e-12 * scale


def test_a_restricted_refill_is_the_refill_with_the_modulus_zero_elsewhere(coarse_model, rng):
    m = coarse_model
    wall = m.spaces.region.mesh.subdomains["wall"]
    G = np.zeros(m.spaces.p.dx.shape)
    G[wall] = rng.uniform(1e6, 2e7, size=G[wall].shape)
    whole = np.zeros(m.pattern.nnz)
    refill_numba(m.elasticity, G, whole)
    sub, positions = m.elasticity.restricted(wall)
    assert np.all(np.diff(positions) > 0) and positions[-1] < m.pattern.nnz
    part, twin = np.zeros(len(positions)), np.zeros(len(positions))
    refill_numba(sub, G[wall], part)
    assert np.array_equal(part, whole[positions])  # the same sums, element by element
    refill_numpy(sub, G[wall], twin)
    assert np.max(np.abs(twin - part)) <= 1e-12 * np.abs(part).max()
    outside = np.ones(m.pattern.nnz, dtype=bool)
    outside[positions] = False
    assert np.all(whole[outside] == 0.0)  # nothing the wall does not fill


def test_system_refill_matches_fresh_setup_at_other_parameters(coarse_model):
    m = coarse_model
    u1, _ = m.solve(m.shear_modulus({"G_s": 1.2e7, "alpha": 1}))
    u0, _ = m.solve(m.shear_modulus({"G_s": 6e6}))
    # a stiffer wall displaces less; the homogeneous field is the same for any alpha
    assert m.mean_radial_displacement(u1) < m.mean_radial_displacement(u0)
    u0b, _ = m.solve(m.shear_modulus({"G_s": 6e6, "alpha": 9}))
    np.testing.assert_allclose(u0b, u0, rtol=0, atol=1e-12 * np.abs(u0).max())


def test_stiffening_is_local(coarse_model):
    """The stiff spot (centre (1.5, 0, 6.5) mm) reduces the displacement most near it."""
    m = coarse_model
    u_soft, _ = m.solve(m.shear_modulus({"G_s": 6e6}))
    u_stiff, _ = m.solve(m.shear_modulus({"G_s": 1.5e7, "alpha": 2}))
    nodes = m.nodal_displacement(u_soft)
    xs = m.spaces.scalar.doflocs
    lumen = np.abs(np.hypot(xs[0], xs[1]) - 1.25e-3) < 1e-9
    near = lumen & (np.abs(xs[2] - 6.5e-3) < 0.5e-3) & (xs[0] > 0)
    far = lumen & (np.abs(xs[2] - 6.5e-3) > 4e-3)
    ratio = np.linalg.norm(m.nodal_displacement(u_stiff), axis=0) / np.linalg.norm(nodes, axis=0)
    assert np.median(ratio[near]) < np.median(ratio[far]) - 0.05
