"""Range checks: small strain, and a stiffening narrower than the mesh resolves."""

import numpy as np
import pytest
from skfem import MeshTet

from bayesart import load_scene
from bayesart.physics import solve_solid
from bayesart.physics.checks import (
    SmallStrainWarning,
    UnderResolvedWarning,
    check_small_strain,
    local_element_size,
    resolution,
)

COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 0}


@pytest.fixture(scope="module")
def cube():
    """A unit cube of tetrahedra with edges of 1/8 along the axes (longest edge sqrt(3)/8)."""
    m = MeshTet.init_tensor(*(np.linspace(0.0, 1.0, 9),) * 3)
    return m.p, m.t


def test_local_element_size_is_the_longest_edge(cube):
    p, t = cube
    h = local_element_size(p, t, np.array([0.5, 0.5, 0.5]), 0.1)
    assert h == pytest.approx(np.sqrt(3) / 8, rel=1e-12)


def test_a_narrow_stiffening_warns_with_the_size_that_resolves_it(cube):
    p, t = cube
    h = np.sqrt(3) / 8
    wide = resolution(p, t, [0.5, 0.5, 0.5], alpha=(2.0 / h) ** 2 * 0.9)  # radius > h / 2
    assert wide.resolved
    with pytest.warns(UnderResolvedWarning, match=r"refine_size` <= 0\.0632") as record:
        narrow = resolution(p, t, [0.5, 0.5, 0.5], alpha=1e3, unit=1.0)
    assert not narrow.resolved and narrow.suggested_size == pytest.approx(2 / np.sqrt(1e3))
    assert len(record) == 1
    assert resolution(p, t, [0.5, 0.5, 0.5], alpha=0.0).resolved  # homogeneous
    with pytest.raises(ValueError, match="`alpha`"):
        resolution(p, t, [0.5, 0.5, 0.5], alpha=float("nan"))


def test_small_strain_limit():
    assert check_small_strain(0.01)
    with pytest.warns(SmallStrainWarning, match="finite-strain solver"):
        assert not check_small_strain(0.2)


@pytest.mark.slow
def test_a_soft_wall_is_out_of_the_linear_range(models_dir):
    """Strain scales as 1/G: 16 kPa strains a G = 6e6 wall by ~1e-3, a G = 1e4 wall by ~0.5."""
    stiff = load_scene(models_dir / "homogeneous.toml", COARSE)
    res = solve_solid(stiff)
    strain = res.max_wall_displacement / stiff.radii[0]
    assert 1e-4 < strain < 1e-2
    soft = stiff.with_values({"wall.shear_modulus.G_0": 1e4, "wall.shear_modulus.G_s": 1e4,
                              "muscle.shear_modulus": 7e5 / 600})
    with pytest.warns(SmallStrainWarning, match="out of its range"):
        soft_res = solve_solid(soft)
    # every modulus divided by 600: the displacement grows by the same factor
    assert soft_res.max_wall_displacement == pytest.approx(600 * res.max_wall_displacement,
                                                           rel=1e-6)


def test_the_full_order_operator_says_when_the_scene_is_under_resolved(models_dir):
    scene = load_scene(models_dir / "coronary.toml", {**COARSE, "wall.shear_modulus.alpha": 50.0})
    from bayesart.operators import FullOrderOperator

    with pytest.warns(UnderResolvedWarning, match="under-resolved"):
        op = FullOrderOperator(scene)
    assert not op.resolution.resolved


@pytest.mark.slow
def test_navier_stokes_at_a_high_cell_reynolds_number_says_it_is_under_resolved(models_dir):
    """Straight lumen, Poiseuille exact: at Re ~240 Galerkin on the default lumen mesh is 1 % off."""
    import math

    from bayesart.physics.flow import CELL_REYNOLDS_LIMIT, FlowModel, FlowResolutionWarning

    scene = load_scene(models_dir / "coronary.toml",
                       {**COARSE, "blood.model": "navier-stokes", "blood.stabilization": "none"})
    flow = FlowModel.from_scene(scene)
    calm = flow.solve_navier_stokes(50.0, 0.0)  # Re ~80: no warning (warnings are errors here)
    assert flow.cell_reynolds_number(calm) < CELL_REYNOLDS_LIMIT
    with pytest.warns(FlowResolutionWarning, match="wall_layers"):
        fast = flow.solve_navier_stokes(150.0, 0.0)
    R, L = scene.radii[0], scene.length("length")

    def error(sol, drop):  # relative error of the flow rate against Poiseuille
        return abs(flow.flow_rate(sol) / (math.pi * R**4 * drop / (8 * flow.viscosity * L)) - 1)

    # the error the warning is about: far larger than at Re ~80
    assert error(fast, 150.0) > 10 * error(calm, 50.0)
