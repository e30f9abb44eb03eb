import numpy as np
import pytest

from bayesart import load_scene
from bayesart.measure.points import displacement_points, velocity_points
from bayesart.operators import FullOrderOperator
from bayesart.physics.flow import FlowModel
from bayesart.verification.lame import lame_layered_displacement


@pytest.fixture(scope="module")
def homogeneous(models_dir):
    scene = load_scene(models_dir / "homogeneous.toml",
                       {"measurements.velocity_points": 300, "measurements.displacement_points": 100})
    return FullOrderOperator(scene)


@pytest.mark.slow
def test_shapes_and_points_are_reproducible(homogeneous, models_dir):
    op = homogeneous
    m = op.predict({"G_s": 6e6, "alpha": 2.0})
    assert m.displacement.shape == (100, 3, 4) and m.velocity.shape == (300, 3, 4)
    np.testing.assert_array_equal(m.velocity_points, velocity_points(op.scene))
    np.testing.assert_array_equal(m.displacement_points, displacement_points(op.scene))
    # points sit in their subdomains: velocity inside the lumen, displacement in the solid
    r_v = np.hypot(*m.velocity_points[:, :2].T)
    r_u = np.hypot(*m.displacement_points[:, :2].T)
    a, b, c = op.scene.radii
    assert r_v.max() < a and r_u.min() > a and r_u.max() < c
    # stratified: each of the 5 axial sections holds 20 displacement points
    counts = np.histogram(m.displacement_points[:, 2], bins=5, range=(0, 13e-3))[0]
    assert counts.tolist() == [20] * 5
    m2 = op.predict(np.array([6e6, 2.0]))  # an array theta means the same as the mapping
    # threaded PARDISO reproduces a solve to round-off of the whole field, not bit for bit:
    # a small transverse component carries the round-off of the axial flow (seen: 2e-12 m/s
    # on 0.5 m/s under load), so the absolute tolerance is relative to the field's size
    for k in ("velocity", "displacement"):
        a, b = getattr(m2, k), getattr(m, k)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-10 * np.abs(b).max(), err_msg=k)


def test_theta_is_validated(homogeneous):
    with pytest.raises(ValueError, match=r"`theta\['G_s'\]` must be finite and in \(0, inf\)"):
        homogeneous.predict({"G_s": -1.0})
    with pytest.raises(ValueError, match="must hold 2 values"):
        homogeneous.predict([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="'G_0', which is not a free parameter"):
        homogeneous.predict({"G_0": 1.0})
    with pytest.raises(ValueError, match="`parameters` must be distinct names"):
        FullOrderOperator(homogeneous.scene, parameters=("G_s", "beta"))


def test_compliance_matches_layered_lame(homogeneous):
    """dA/dp of the lumen from the solid equals 2 pi a du_a/dp of the Lamé solution (1 %)."""
    op = homogeneous
    solid = op.solid
    u, _ = op.solve_displacement({"G_s": 6e6, "alpha": 2.0})
    a = op.scene.radii[0]
    j = 1  # t = T/2: the peak pressure 16 kPa (minus half the 50 Pa axial drop at the middle)
    load = op.scene.pressure(op.times[j])
    dA_dp = 2 * np.pi * a * solid.mean_radial_displacement(u[:, j]) / load
    exact = 2 * np.pi * a * lame_layered_displacement(a, op.scene.radii, [6e6, 7e5], 0.5, 1.0)
    assert dA_dp == pytest.approx(exact, rel=1e-2)


@pytest.mark.slow
def test_velocity_follows_the_lumen_radius(homogeneous):
    """First order, straight vessel, uniform wall (alpha = 0: G = G_s everywhere).

    Poiseuille at fixed end pressures with the radius R + d: v_z = V_c ((R + d)^2 - r^2) / R^2,
    so a change of the wall's radial displacement by dd changes the velocity at every point by
    dv_z = 2 V_c dd / R (a plug), V_c = drop R^2 / (4 mu L). At t = T/2 the wall is at rest.
    """
    op = homogeneous
    soft, stiff = {"G_s": 5e6, "alpha": 0.0}, {"G_s": 7e6, "alpha": 0.0}
    j = 1
    m0, m1 = op.predict(soft), op.predict(stiff)
    u0, _ = op.solve_displacement(soft)
    u1, _ = op.solve_displacement(stiff)
    dd = op.solid.mean_radial_displacement(u1[:, j]) - op.solid.mean_radial_displacement(u0[:, j])
    assert dd < 0  # the stiffer wall moves less
    sc = op.scene
    R, L = sc.length("lumen_radius"), sc.length("length")
    drop = sc.values["load"]["axial_pressure_drop"] * 2.0  # w(T/2) = 2
    Vc = drop * R**2 / (4 * sc.values["blood"]["viscosity"] * L)
    dv = m1.velocity[:, 2, j] - m0.velocity[:, 2, j]
    expected = 2 * Vc * dd / R
    z = m0.velocity_points[:, 2]
    inner = (z > 0.2 * L) & (z < 0.8 * L)  # away from the sliding ends
    assert np.median(dv[inner] / expected) == pytest.approx(1.0, abs=0.05)
    assert np.all(np.sign(dv[inner]) == -1)


def test_no_flow_is_solved_without_velocity_points(models_dir, monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("the flow solver was called")

    monkeypatch.setattr(FlowModel, "solve_stokes", forbidden)
    monkeypatch.setattr(FlowModel, "solve_navier_stokes", forbidden)
    monkeypatch.setattr(FlowModel, "from_scene", forbidden)
    scene = load_scene(models_dir / "coronary.toml",
                       {"measurements.velocity_points": 0, "mesh.size": 1.5,
                        "mesh.refine_radius": 0.0})
    op = FullOrderOperator(scene)
    m = op.predict({"G_s": 8e6, "alpha": 2.0})
    assert m.velocity.shape == (0, 3, 4) and m.displacement.shape == (250, 3, 4)
    assert op.flow is None


@pytest.mark.slow
def test_displacement_without_observing_it(models_dir):
    scene = load_scene(models_dir / "coronary.toml",
                       {"measurements.displacement_points": 0, "measurements.velocity_points": 50,
                        "mesh.size": 1.5, "mesh.refine_radius": 0.0})
    op = FullOrderOperator(scene)
    m = op.predict({"G_s": 8e6, "alpha": 2.0})
    assert m.displacement.shape == (0, 3, 4)
    # velocity still depends on the (unobserved) wall displacement
    m2 = op.predict({"G_s": 1.5e7, "alpha": 2.0})
    assert np.abs(m2.velocity - m.velocity).max() > 1e-6 * np.abs(m.velocity).max()


def test_user_point_files(models_dir, tmp_path):
    vel = tmp_path / "doppler.csv"
    vel.write_text("x,y,z\n0.0,0.0,6.5\n0.5,0.2,3.0\n")
    disp = tmp_path / "tags.npy"
    np.save(disp, np.array([[1.5, 0.0, 6.5], [0.0, -3.0, 2.0], [2.0, 2.0, 9.0]]))
    scene = load_scene(models_dir / "coronary.toml",
                       {"measurements.velocity_points_file": str(vel),
                        "measurements.displacement_points_file": str(disp),
                        "mesh.size": 1.5, "mesh.refine_radius": 0.0})
    op = FullOrderOperator(scene, flow_perturbation="transpiration")
    m = op.predict({"G_s": 8e6, "alpha": 2.0})
    assert m.velocity.shape == (2, 3, 4) and m.displacement.shape == (3, 3, 4)
    np.testing.assert_allclose(m.velocity_points[1], [0.5e-3, 0.2e-3, 3.0e-3])
    assert m.velocity[0, 2, 1] > m.velocity[1, 2, 1] > 0  # the axis is fastest


def test_bad_point_files_are_named(models_dir, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("0.0,0.0\n")
    with pytest.raises(ValueError, match=r"velocity_points_file.*shape \(n, 3\).*\(1, 2\)"):
        scene = load_scene(models_dir / "coronary.toml",
                           {"measurements.velocity_points_file": str(bad)})
        velocity_points(scene)
    nan = tmp_path / "nan.csv"
    nan.write_text("0.0,0.0,1.0\nnan,0.0,1.0\n")
    scene = load_scene(models_dir / "coronary.toml", {"measurements.velocity_points_file": str(nan)})
    with pytest.raises(ValueError, match="row 1 .* is not finite"):
        velocity_points(scene)
    with pytest.raises(ValueError, match="must name an existing file"):
        load_scene(models_dir / "coronary.toml",
                   {"measurements.velocity_points_file": str(tmp_path / "missing.csv")})
    outside = tmp_path / "outside.csv"
    outside.write_text("3.0,0.0,6.5\n")  # in the muscle, not the lumen
    scene = load_scene(models_dir / "coronary.toml",
                       {"measurements.velocity_points_file": str(outside),
                        "mesh.size": 1.5, "mesh.refine_radius": 0.0})
    with pytest.raises(ValueError, match=r"velocity point 0 at \[0.003, 0, 0.0065\] m lies outside"):
        FullOrderOperator(scene)


@pytest.mark.slow
def test_mesh_derivative_is_linear_in_the_wall_motion(homogeneous):
    # the flow's change at fixed points, wall moved by d, is linear in d (the derivative is
    # exact, no difference quotient): the reduced operator's sum of responses to basis
    # modes is then the response to their sum, also for walls moved 10 and 40 times as far
    # (velocity points cross element faces)
    op = homogeneous
    u, _ = op.solve_displacement({"G_s": 9e6, "alpha": 2.0})
    w, _ = op.solve_displacement({"G_s": 4e6, "alpha": 0.5})
    lumen = op.moving_lumen()
    p_in, p_out, _, _ = op.end_pressures(1)
    base = op.base_flow.velocity[1]
    d1 = lumen.wall_only(op.interface.to_flow(u[:, 1]))
    d2 = lumen.wall_only(op.interface.to_flow(w[:, 3]))

    def change(d):
        return op.mesh_derivative(d, p_in, p_out, base)

    def gap(a, b):
        return np.abs(a - b).max() / np.abs(a).max()

    (v1, f1), (v2, f2), (v12, f12) = change(d1), change(d2), change(d1 + 2 * d2)
    assert gap(v12, v1 + 2 * v2) < 1e-12
    assert gap(f12, f1 + 2 * f2) < 1e-12
    for s in (10, 40):
        vs, fs = change(s * d1)
        assert gap(vs, s * v1) < 1e-12 and gap(fs, s * f1) < 1e-12


@pytest.fixture(scope="module")
def coarse_pair(models_dir):
    """The coarse default scene's full-order operator with the direct and the Krylov solid."""
    from conftest import COARSE

    scene = load_scene(models_dir / "coronary.toml", COARSE)
    return FullOrderOperator(scene), FullOrderOperator(scene, solver="krylov")


@pytest.mark.slow
def test_krylov_and_direct_solid_solves_agree_across_the_box(coarse_pair, rng):
    # the corners of the box (the largest contrast to the homogeneous preconditioner: G_s
    # from half to 2.5 times G_0, the narrowest and the widest spot) and random points
    direct, krylov = coarse_pair
    thetas = [(3e6, 0.2), (3e6, 10.0), (1.5e7, 0.2), (1.5e7, 10.0)]
    thetas += [(rng.uniform(3e6, 1.5e7), np.exp(rng.uniform(np.log(0.2), np.log(10.0))))
               for _ in range(2)]
    base = np.stack([(direct.C_v @ v).reshape(-1, 3) for v in direct.base_flow.velocity], -1)
    for theta in thetas:
        a, b = direct.predict(theta), krylov.predict(theta)
        assert krylov.last_solve["solver"] == "krylov"
        assert max(krylov.last_solve["iterations"]) < 40
        gap_u = np.abs(b.displacement - a.displacement).max() / np.abs(a.displacement).max()
        # the velocity less the base flow: the part the wall's stiffness changes
        change = a.velocity - base
        gap_v = np.abs(b.velocity - a.velocity).max() / np.abs(change).max()
        assert gap_u < 1e-8 and gap_v < 1e-8, (theta, gap_u, gap_v)
    with pytest.raises(ValueError, match=r"`solver` must be one of \('direct', 'krylov'\), but "
                                         r"got 'cg'"):
        FullOrderOperator(direct.scene, solver="cg")


@pytest.mark.slow
def test_the_mesh_derivative_equals_the_difference_of_flows_on_moved_lumens(coarse_pair):
    # the derivative from the reference lumen's factorization and the residual's exact
    # change equals the central difference of flows solved (and factorized) on each moved
    # lumen, and the residual's change equals the difference of residuals on moved meshes
    op = coarse_pair[0]
    u, _ = op.solve_displacement({"G_s": 9e6, "alpha": 2.0})
    lumen = op.moving_lumen()
    p_in, p_out, _, _ = op.end_pressures(1)
    d = lumen.wall_only(op.interface.to_flow(u[:, 1]))
    dv, motion, force = op.mesh_derivative_fields(d, p_in, p_out)
    step = 0.1
    (fp, sp_), (fm, sm) = (lumen.solve(h * d, None, p_in, p_out) for h in (step, -step))
    dv_fd = (sp_.velocity - sm.velocity) / (2 * step)
    force_fd = op.interface.to_solid(fp.wall_force(sp_) - fm.wall_force(sm))[op.solid.free] / (
        2 * step)
    assert np.abs(dv - dv_fd).max() < 1e-7 * np.abs(dv_fd).max()
    assert np.abs(force - force_fd).max() < 1e-7 * np.abs(force_fd).max()
    np.testing.assert_allclose(motion, lumen.extend(d), rtol=0, atol=0)
    flow = op.flow
    lu, _, keep = op.base_flow.solvers[0]
    x0 = lu.solve(np.concatenate([flow._load(p_in, p_out), np.zeros(flow.p.N)])[keep])
    u0 = np.zeros(flow.u.N)
    u0[flow.free] = x0[:len(flow.free)]
    exact = lumen.residual_derivative(d, u0, x0[len(flow.free):], p_in, p_out)
    for h, tol in ((0.1, 1e-9), (0.01, 1e-9)):
        difference = lumen.residual_difference(d, u0, x0[len(flow.free):], p_in, p_out, h)
        for a, b in zip(exact, difference, strict=True):
            assert np.abs(a - b).max() < tol * np.abs(b).max()


@pytest.mark.slow
def test_a_free_centre_and_healthy_wall_predict_as_a_scene_that_fixes_them(coarse_pair):
    # two paths that must agree: the spot moved (and the healthy wall changed) through theta,
    # and a scene whose `wall.shear_modulus` puts them there (same mesh: the scene's
    # `mesh.refine_center` is explicit, so the mesh does not follow the spot)
    import math

    from bayesart.operators import PARAMETERS

    scene = coarse_pair[0].scene
    op = FullOrderOperator(scene, PARAMETERS)
    assert op.parameters == ("G_s", "alpha", "z0", "phi0", "r0", "G_0")
    own = op.predict(scene.parameter_values)
    ref = coarse_pair[0].predict({})
    for k in ("displacement", "velocity"):
        np.testing.assert_allclose(getattr(own, k), getattr(ref, k), rtol=0,
                                   atol=1e-9 * np.abs(getattr(ref, k)).max(), err_msg=k)
    theta = {"G_s": 1.1e7, "alpha": 1.5, "z0": 5.0, "phi0": 2.5, "r0": 1.5, "G_0": 5e6}
    moved = FullOrderOperator(scene.with_values({
        "wall.shear_modulus.center": [1.5 * math.cos(2.5), 1.5 * math.sin(2.5), 5.0],
        "wall.shear_modulus.G_0": 5e6}))
    a, b = op.predict(theta), moved.predict({"G_s": 1.1e7, "alpha": 1.5})
    for k in ("displacement", "velocity"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=0,
                                   atol=1e-9 * np.abs(getattr(b, k)).max(), err_msg=k)
    # the move is seen: the displacement differs from the spot at the scene's centre
    c = op.predict({**scene.parameter_values, "G_s": 1.1e7, "alpha": 1.5, "G_0": 5e6})
    assert np.abs(a.displacement - c.displacement).max() > 1e-3 * np.abs(c.displacement).max()
    with pytest.raises(ValueError, match=r"`theta\['z0'\]` must lie in \[0, 13\]"):
        op.predict({**theta, "z0": -1.0})
