import warnings

import numpy as np
import pytest

from bayesart import load_scene
from bayesart.measure import gradient_observation_matrix, observation_matrix
from bayesart.mesh import generate_mesh, region_mesh
from bayesart.physics import SolidModel
from bayesart.physics.coupling import LumenInterface
from bayesart.physics.flow import FlowModel, QuasiSteadyWarning


@pytest.fixture(scope="module")
def scene(models_dir):
    return load_scene(models_dir / "homogeneous.toml")


@pytest.fixture(scope="module")
def flow(scene):
    return FlowModel.from_scene(scene)


def _poiseuille(scene):
    R, L = scene.length("lumen_radius"), scene.length("length")
    mu = scene.values["blood"]["viscosity"]
    dp = scene.values["load"]["axial_pressure_drop"]
    return dp, R, L, mu


@pytest.mark.parametrize("solver", ["stokes", "navier-stokes"])
def test_poiseuille_flow_rate_and_centreline(scene, flow, solver):
    dp, R, L, mu = _poiseuille(scene)
    p_out = 8000.0
    sol = (flow.solve_stokes if solver == "stokes" else flow.solve_navier_stokes)(p_out + dp, p_out)
    Q = np.pi * R**4 * dp / (8 * mu * L)
    assert flow.flow_rate(sol, "outlet") == pytest.approx(Q, rel=1e-2)
    assert flow.flow_rate(sol, "inlet") == pytest.approx(-Q, rel=1e-2)  # mass is conserved
    z = np.linspace(0.1 * L, 0.9 * L, 9)
    axis = np.column_stack([0 * z, 0 * z, z])
    v = (observation_matrix(flow.u, axis) @ sol.velocity).reshape(-1, 3)
    assert v[:, 2] == pytest.approx(dp * R**2 / (4 * mu * L), rel=1e-2)
    assert np.abs(v[:, :2]).max() < 1e-3 * v[:, 2].max()


def test_velocity_profile_is_parabolic(scene, flow, rng):
    dp, R, L, mu = _poiseuille(scene)
    sol = flow.solve_stokes(8000.0 + dp, 8000.0)
    n = 500
    r = R * np.sqrt(rng.uniform(0, 0.98, n))
    th = rng.uniform(0, 2 * np.pi, n)
    pts = np.column_stack([r * np.cos(th), r * np.sin(th), rng.uniform(0, L, n)])
    v = (observation_matrix(flow.u, pts) @ sol.velocity).reshape(-1, 3)[:, 2]
    exact = dp / (4 * mu * L) * (R**2 - r**2)
    assert np.max(np.abs(v - exact)) < 1e-2 * exact.max()


def test_a_tiny_drop_under_a_large_pressure_converges_to_stokes(scene, flow):
    """Re 0.016 under 8 kPa: the velocity is 1e-9 of the pressure's scale.

    The solvers work in the gauge p - p_out (a uniform pressure drives no flow), so
    Newton is not held above its tolerance by the roundoff of the uniform load. Galerkin
    Navier-Stokes: with no convection left it is the Stokes system itself.
    """
    flow = FlowModel(scene.with_values({"blood.stabilization": "none"}), flow.region)
    assert np.linalg.norm((flow.B.T @ np.ones(flow.p.N) - flow.end_load["inlet"]
                           - flow.end_load["outlet"])[flow.free]) \
        < 1e-12 * np.linalg.norm(flow.end_load["inlet"][flow.free])
    stokes = flow.solve_stokes(8000.01, 8000.0)
    sol = flow.solve_navier_stokes(8000.01, 8000.0)
    assert sol.iterations <= 3
    np.testing.assert_allclose(sol.velocity, stokes.velocity, rtol=0,
                               atol=1e-6 * np.abs(stokes.velocity).max())
    np.testing.assert_allclose(sol.pressure, stokes.pressure, rtol=1e-12)
    assert stokes.pressure.mean() == pytest.approx(8000.005, abs=0.01)  # the gauge added back


def test_navier_stokes_reports_reynolds_and_iterations(scene, flow):
    dp = scene.values["load"]["axial_pressure_drop"]
    sol = flow.solve_navier_stokes(8000.0 + dp, 8000.0)
    assert 1 <= sol.iterations <= 6
    assert 50 < flow.reynolds_number(sol) < 120  # ~80 for 0.15 m/s mean velocity


def test_navier_stokes_non_convergence_is_an_error(scene, flow):
    # one iteration of Galerkin, then one of the stabilized equations (the default "auto")
    with pytest.raises(RuntimeError, match="did not converge in 2 Newton iterations.*Reynolds"
                                           ".*Galerkin and stabilized"):
        flow.solve_navier_stokes(8000.0 + 50.0, 8000.0, max_iterations=1)


def test_womersley_warning(scene):
    fast = scene.with_values({"load.period": 0.1,  # alpha = 1.44 sqrt(10) = 4.6
                              "measurements.times": [0.025, 0.05, 0.075, 0.1]})
    assert fast.womersley_number == pytest.approx(np.sqrt(10) * scene.womersley_number)
    assert scene.womersley_number == pytest.approx(1.44, abs=0.01)
    with pytest.warns(QuasiSteadyWarning, match="Womersley number 4.5"):
        FlowModel.from_scene(fast, region=region_mesh(generate_mesh(scene), ("blood",)))


def test_resting_blood_loads_the_wall_like_a_uniform_pressure(scene, flow):
    """The fluid reaction at uniform pressure equals the solid's pressure load vector."""
    solid = SolidModel.from_scene(scene)
    interface = LumenInterface(flow, solid)
    sol = flow.solve_stokes(8000.0, 8000.0)
    # at rest up to round-off on the velocity scale p R / mu of the pressure
    R, mu = scene.length("lumen_radius"), scene.values["blood"]["viscosity"]
    assert np.abs(sol.velocity).max() < 1e-12 * 8000.0 * R / mu
    np.testing.assert_allclose(sol.pressure, 8000.0, rtol=1e-10)
    load = interface.to_solid(flow.wall_force(sol))
    expected = 8000.0 * solid.unit_load
    assert np.abs(load - expected).max() < 1e-9 * np.abs(expected).max()


def test_flowing_blood_adds_the_axial_pressure_gradient_and_shear(scene, flow):
    solid = SolidModel.from_scene(scene)
    interface = LumenInterface(flow, solid)
    dp = scene.values["load"]["axial_pressure_drop"]
    sol = flow.solve_stokes(8000.0 + dp, 8000.0)
    force = interface.to_solid(flow.wall_force(sol)).reshape(-1, 3)
    # wall shear stress tau = dp R / (2 L) pulls the wall downstream
    R, L = scene.length("lumen_radius"), scene.length("length")
    axial = force[:, 2].sum()
    assert axial == pytest.approx(dp * R / (2 * L) * 2 * np.pi * R * L, rel=1e-2)


def test_point_outside_is_named(flow):
    pts = np.array([[0.0, 0.0, 1e-3], [2e-3, 0.0, 6e-3]])  # the second is in the wall
    with pytest.raises(ValueError, match=r"velocity point 1 at \[0.002, 0, 0.006\] m lies outside"):
        observation_matrix(flow.u, pts, what="velocity point")


def test_gradient_observation_is_exact_for_linear_fields(flow, scene, rng):
    # a linear field lies in the isoparametric P2 space, so its sampled gradient is exact
    M = rng.normal(size=(3, 3))
    c = rng.normal(size=3)
    nodes = flow.node_locations()
    field = (M @ nodes + c[:, None]).T.ravel()
    R, L = scene.length("lumen_radius"), scene.length("length")
    n = 200
    r = R * np.sqrt(rng.uniform(0, 1.0, n))
    th = rng.uniform(0, 2 * np.pi, n)
    pts = np.column_stack([r * np.cos(th), r * np.sin(th), rng.uniform(0, L, n)])
    G = (gradient_observation_matrix(flow.u, pts) @ field).reshape(n, 3, 3)
    np.testing.assert_allclose(G, np.broadcast_to(M, G.shape), rtol=0, atol=1e-9 * np.abs(M).max())
    # and it is the gradient of what observation_matrix samples (central differences)
    h = 1e-6 * R
    sol = flow.solve_stokes(8000.0 + 100.0, 8000.0)
    inner = pts[r < 0.9 * R][:20]
    G = (gradient_observation_matrix(flow.u, inner) @ sol.velocity).reshape(-1, 3, 3)
    for b in range(3):
        e = np.zeros((1, 3))
        e[0, b] = h
        fd = ((observation_matrix(flow.u, inner + e) - observation_matrix(flow.u, inner - e))
              @ sol.velocity).reshape(-1, 3) / (2 * h)
        np.testing.assert_allclose(G[:, :, b], fd, rtol=0, atol=1e-5 * np.abs(G).max())


def _poiseuille_gap(flow, sol, drop, R, L, mu):
    """Largest |v_z - Poiseuille| over 135 points of the lumen, over v_max."""
    z = np.linspace(0.1 * L, 0.9 * L, 9)
    pts = np.array([[r * np.cos(a), r * np.sin(a), zi] for zi in z
                    for r in np.linspace(0.0, 0.9 * R, 5) for a in (0.0, 2.1, 4.2)])
    v = (observation_matrix(flow.u, pts) @ sol.velocity).reshape(-1, 3)
    exact = drop / (4 * mu * L) * (R**2 - pts[:, 0] ** 2 - pts[:, 1] ** 2)
    return np.max(np.abs(v[:, 2] - exact)) / exact.max()


@pytest.mark.slow
def test_stabilized_navier_stokes_matches_poiseuille_at_reynolds_1000(scene, flow):
    """Poiseuille flow is exact for Navier-Stokes in the straight lumen, and SUPG/LSIC keeps
    it a solution. On this lumen mesh (cell Reynolds number about 320) Galerkin does not
    converge at Re 1000 (continuation stalls at Re ~955), so the default solves it again
    stabilized: within 3 % of v_max of Poiseuille (measured 0.52 %; 2.2 % with PSPG; flow
    rate 0.17 % off).
    """
    from bayesart.physics.flow import FlowResolutionWarning

    dp, R, L, mu = _poiseuille(scene)
    drop = 640.0
    ns = FlowModel(scene.with_values({"blood.model": "navier-stokes"}), flow.region)
    assert ns.scene.values["blood"]["stabilization"] == "auto"  # the default
    with pytest.warns(FlowResolutionWarning, match="cell Reynolds number"):
        sol = ns.solve_navier_stokes(8000.0 + drop, 8000.0)
    re, gap = ns.reynolds_number(sol), _poiseuille_gap(ns, sol, drop, R, L, mu)
    print(f"Re {re:.0f}: {sol.iterations} Newton iterations (Galerkin's failed ones included), "
          f"stabilized {sol.stabilized}, largest gap to Poiseuille {gap:.2%} of v_max")
    assert sol.stabilized and re > 1000 and gap < 0.03
    assert ns.flow_rate(sol, "outlet") == pytest.approx(-ns.flow_rate(sol, "inlet"), rel=1e-9)
    # at Re 1 Galerkin converges and is used (0.18 % of v_max off Poiseuille: the mesh's
    # own error); the stabilized flow differs from it by less than that (0.083 %)
    slow = ns.solve_navier_stokes(8000.5, 8000.0)
    assert not slow.stabilized and _poiseuille_gap(ns, slow, 0.5, R, L, mu) < 2e-3
    supg = FlowModel(ns.scene.with_values({"blood.stabilization": "supg"}), flow.region)
    forced = supg.solve_navier_stokes(8000.5, 8000.0)
    v_max = np.abs(slow.velocity).max()
    assert forced.stabilized and np.abs(forced.velocity - slow.velocity).max() < 2e-3 * v_max


@pytest.mark.slow
def test_navier_stokes_converges_in_the_stenosis_at_reynolds_500(models_dir):
    # the drop that drives Re 500 through the unobstructed lumen (about 80 per 50 Pa)
    sc = load_scene(models_dir / "coronary_stenosis.toml",
                    {"blood.model": "navier-stokes", "load.axial_pressure_drop": 315.0})
    flow = FlowModel.from_scene(sc)
    from bayesart.physics.flow import FlowResolutionWarning

    with pytest.warns(FlowResolutionWarning, match="cell Reynolds number"):  # the throat
        sol = flow.solve_navier_stokes(8000.0 + 315.0, 8000.0)
    q_in, q_out = -flow.flow_rate(sol, "inlet"), flow.flow_rate(sol, "outlet")
    assert q_out == pytest.approx(q_in, rel=1e-9) and q_out > 0
    # Galerkin converges here, and the default uses it: within 3 % of Galerkin on a mesh
    # refined x0.6 (measured 0.24 % below; SUPG/LSIC 2.9 % below, 9.5 % with PSPG)
    assert not sol.stabilized
    fine = FlowModel.from_scene(sc.with_values({"blood.stabilization": "none",
                                                "mesh.refinement": 0.6}))
    with warnings.catch_warnings():  # the finer throat may or may not warn
        warnings.simplefilter("ignore", FlowResolutionWarning)
        ref = fine.solve_navier_stokes(8000.0 + 315.0, 8000.0)
    q_ref = fine.flow_rate(ref, "outlet")
    print(f"stenosis at 315 Pa: flow rate {q_out:.6e}, x0.6 Galerkin {q_ref:.6e} "
          f"({(q_out - q_ref) / q_ref:+.2%})")
    assert q_out == pytest.approx(q_ref, rel=0.03)
