import numpy as np
import pytest

from bayesart import load_scene
from bayesart.physics import SolidModel
from bayesart.verification.finite_strain import solve_finite_strain


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    """The wall alone (no muscle), with the stiff spot, on a coarse mesh."""
    path = tmp_path_factory.mktemp("tube") / "tube.toml"
    path.write_text("[geometry]\nlength = 13.0\nlumen_radius = 1.25\nwall_outer_radius = 1.75\n"
                    "[mesh]\nsize = 0.8\nrefine_radius = 0.0\n")
    model = SolidModel.from_scene(load_scene(path))
    G = model.shear_modulus()
    u_linear, _ = model.solve(G)
    return model, G, u_linear


@pytest.mark.slow
def test_gap_to_linear_model_shrinks_linearly_with_load(tube):
    model, G, u_linear = tube
    gaps, strains = [], []
    for load in (16000.0, 8000.0):
        r = solve_finite_strain(model, G, load)
        ref = load * u_linear
        gaps.append(np.linalg.norm(r.displacement - ref) / np.linalg.norm(ref))
        strains.append(r.max_strain)
        assert abs(r.min_jacobian - 1) < 1e-2  # incompressible
    ratio = gaps[0] / gaps[1]
    assert ratio == pytest.approx(2.0, rel=0.1), gaps
    assert strains[0] / strains[1] == pytest.approx(2.0, rel=0.1)
    # at the thesis loads the small-strain model is accurate to a fraction of a percent
    assert gaps[0] < 1e-2


@pytest.mark.slow
def test_tiny_load_reproduces_the_linear_model(tube):
    model, G, u_linear = tube
    r = solve_finite_strain(model, G, 1.0)  # 1 Pa: strain ~ 1e-7
    np.testing.assert_allclose(r.displacement, u_linear, rtol=0, atol=1e-5 * np.abs(u_linear).max())
    assert r.newton_iterations[0] <= 3


@pytest.mark.slow
def test_non_convergence_is_reported(tube):
    model, G, _ = tube
    with pytest.raises(RuntimeError, match="did not converge: reached 0 Pa"):
        solve_finite_strain(model, G, 5e8, max_iterations=2, max_halvings=1)
    with pytest.raises(ValueError, match="`steps` must be >= 1"):
        solve_finite_strain(model, G, 1.0, steps=0)


def test_the_tensor_assembly_of_the_tangent_equals_the_form(rng):
    """tangent_uu_matrix against scikit-fem's assembly of the same form, at a strained state."""
    from skfem import Basis, ElementTetP2, ElementVector, MeshTet, asm

    from bayesart.verification.finite_strain import _tangent_uu, kinematics, tangent_uu_matrix

    mesh = MeshTet().refined(2)
    ub = Basis(mesh, ElementVector(ElementTetP2()))
    u = 1e-2 * rng.standard_normal(ub.N)
    uk = ub.interpolate(u)
    G = 1e6 * (1 + rng.random(ub.dx.shape))
    pk = ub.interpolate(rng.standard_normal(ub.N))[0] * 1e5  # any field of shape (E, Q)
    kin = dict(zip(("FmFinvT", "Jm1", "FinvT"), kinematics(uk.grad), strict=True))
    ref = asm(_tangent_uu, ub, uk=uk, pk=pk, G=G, **kin).tocsr()
    new = tangent_uu_matrix(ub, G, pk, kin["Jm1"], kin["FinvT"], chunk=97)
    assert abs(new - ref).max() <= 1e-12 * abs(ref).max()


@pytest.mark.slow
def test_a_solve_started_at_another_pressure_reaches_the_same_state(tube):
    # two paths to the dead-load state at 16 kPa: from rest, and from the 8 kPa state
    model, G, _ = tube
    low = solve_finite_strain(model, G, 8000.0, follower=False)
    direct = solve_finite_strain(model, G, 16000.0, follower=False)
    continued = solve_finite_strain(model, G, 16000.0, follower=False, start=low)
    scale = np.abs(direct.displacement).max()
    np.testing.assert_allclose(continued.displacement, direct.displacement, rtol=0,
                               atol=1e-8 * scale)
    with pytest.raises(ValueError, match="`start` must be at a lower pressure"):
        solve_finite_strain(model, G, 4000.0, follower=False, start=low)


@pytest.mark.slow
def test_the_finite_strain_correction_is_second_order_in_the_load(tube):
    # c(p) = u(p) - p u_1 under a dead load: the solid's own nonlinearity, O(p^2)
    model, G, u_linear = tube
    c = [solve_finite_strain(model, G, p, follower=False).displacement - p * u_linear
         for p in (4000.0, 8000.0, 16000.0)]
    ratios = [np.linalg.norm(c[i + 1]) / np.linalg.norm(c[i]) for i in range(2)]
    np.testing.assert_allclose(ratios, 4.0, rtol=0.05)
    # its shape converges: c(2p) / 4 - c(p) is third order, small against c(p)
    assert np.linalg.norm(c[2] / 4 - c[1]) < 0.1 * np.linalg.norm(c[1])


@pytest.mark.slow
def test_the_finite_strain_model_adds_the_nonlinearity_to_the_prediction():
    # on the coarse scene: the displacement gains C_u c_j at each time, with c_j growing as
    # the square of the time's lumen pressure; the velocity changes by the moved lumen only
    from conftest import COARSE, MODELS

    from bayesart.estimation.finite_strain import FiniteStrainModel

    model = FiniteStrainModel(load_scene(MODELS / "coronary.toml", COARSE), ("G_s", "alpha"))
    theta = [3e6, 0.2]
    base = model.operator.predict(theta)
    pred = model.predict(theta)
    shift = pred.displacement - base.displacement
    size = [np.linalg.norm(shift[..., j]) for j in range(len(pred.times))]
    p = model.pressures
    i, k = int(np.argmin(p)), int(np.argmax(p))
    assert size[k] / size[i] == pytest.approx((p[k] / p[i]) ** 2, rel=0.05)
    assert 1e-4 < model.last["relative_correction"] < 1e-2
    assert model.last["max_strain"] < 0.05
    dv = np.abs(pred.velocity - base.velocity).max()
    assert 0 < dv < 1e-3 * np.abs(base.velocity).max()
