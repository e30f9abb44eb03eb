import math

import numpy as np
import pytest

from bayesart import load_scene
from bayesart.scene import SCHEMA, parse_override


def test_default_scene_values_in_si(models_dir):
    s = load_scene(models_dir / "coronary.toml")
    assert s.unit == 1e-3
    assert s.radii == pytest.approx((1.25e-3, 1.75e-3, 4e-3))
    f = s.shear_modulus
    assert (f.G_0, f.G_s) == (6e6, 8e6)
    assert f.alpha == pytest.approx(2e6)  # 2 mm^-2
    assert f.center == pytest.approx((1.5e-3, 0.0, 6.5e-3))
    # thesis eq. 3.1: 8 kPa at t = 0, 16 kPa at t = T/2
    assert s.pressure(0.0) == pytest.approx(8000.0)
    assert s.pressure(0.5) == pytest.approx(16000.0)
    assert s.times.tolist() == [0.25, 0.5, 0.75, 1.0]


def test_shear_modulus_field_peaks_at_center(models_dir):
    s = load_scene(models_dir / "coronary.toml")
    f = s.shear_modulus
    x = np.array(f.center)[:, None] + np.array([[0.0, 1e-3], [0.0, 0.0], [0.0, 0.0]])
    G = f(x)
    assert G[0] == pytest.approx(8e6)
    assert G[1] == pytest.approx(6e6 + 2e6 * math.exp(-2.0))  # alpha d^2 = 2 mm^-2 * 1 mm^2


def test_stiffness_at_a_moved_centre_is_the_field_of_that_cartesian_centre(models_dir):
    s = load_scene(models_dir / "coronary.toml")
    fixed = s.parameter_values
    assert fixed == {"G_s": 8e6, "alpha": 2.0, "z0": 6.5, "phi0": 0.0, "r0": 1.5, "G_0": 6e6}
    assert s.stiffness() == s.shear_modulus == s.stiffness(fixed)  # the scene's own, exactly
    theta = {"z0": 4.0, "phi0": 2.0, "r0": 1.4, "G_0": 5e6, "alpha": 3.0}
    f = s.stiffness(theta)
    c = (1.4 * math.cos(2.0), 1.4 * math.sin(2.0), 4.0)
    moved = load_scene(models_dir / "coronary.toml", {"wall.shear_modulus.center": list(c),
                                                     "wall.shear_modulus.G_0": 5e6,
                                                     "wall.shear_modulus.alpha": 3.0})
    x = np.random.default_rng(1).uniform(-2e-3, 2e-3, (3, 50)) + np.array([[0], [0], [5e-3]])
    np.testing.assert_allclose(f(x), moved.shear_modulus(x), rtol=1e-13)
    assert f(np.array(f.center)[:, None])[0] == pytest.approx(8e6)  # G_s at the centre
    # phi0 is periodic: a turn more is the same spot
    g = s.stiffness({**theta, "phi0": 2.0 + 2 * math.pi})
    np.testing.assert_allclose(g(x), f(x), rtol=1e-12)


@pytest.mark.parametrize("theta, message", [
    ({"z0": 14.0}, r"`theta\['z0'\]` must lie in \[0, 13\] \(inside the geometry, mm\), but "
                   r"got 14.0"),
    ({"r0": 4.5}, r"`theta\['r0'\]` must lie in \[0, 4\]"),
    ({"phi0": math.inf}, r"`theta\['phi0'\]` must be finite"),
    ({"G_0": 0.0}, r"`theta\['G_0'\]` must be finite and in \(0, inf\), but got 0.0"),
    ({"beta": 1.0}, r"`theta` has 'beta', which is not a parameter"),
])
def test_stiffness_parameters_are_checked_by_name(models_dir, theta, message):
    s = load_scene(models_dir / "coronary.toml")
    with pytest.raises(ValueError, match=message):
        s.stiffness(theta)


def test_shipped_scenes_load(models_dir):
    for name in ("coronary", "coronary_stenosis", "homogeneous"):
        s = load_scene(models_dir / f"{name}.toml")
        assert s.name == name
    assert load_scene(models_dir / "homogeneous.toml").shear_modulus.G_s == 6e6


def test_overrides_change_values_and_are_validated(models_dir):
    s = load_scene(models_dir / "coronary.toml", {"wall.shear_modulus.G_s": 1.2e7})
    assert s.shear_modulus.G_s == 1.2e7
    s2 = s.with_values({"load.ends": "clamped"})
    assert s2.values["load"]["ends"] == "clamped" and s.values["load"]["ends"] == "sliding"
    with pytest.raises(ValueError, match=r"wall\.shear_modulus\.G_s.*\(0, inf\].*-1"):
        load_scene(models_dir / "coronary.toml", {"wall.shear_modulus.G_s": -1.0})
    with pytest.raises(ValueError, match=r"unknown scene key `wall\.shear_modulus\.Gs`"):
        load_scene(models_dir / "coronary.toml", {"wall.shear_modulus.Gs": 1.0})


def test_parse_override():
    assert parse_override("wall.shear_modulus.G_s=1.2e7") == ("wall.shear_modulus.G_s", 1.2e7)
    assert parse_override("blood.model=navier-stokes") == ("blood.model", "navier-stokes")
    assert parse_override("measurements.times=[0.5]") == ("measurements.times", [0.5])
    with pytest.raises(ValueError, match="section.key=value"):
        parse_override("G_s")


BAD = [
    ("scene.length_unit", "furlong", r"scene\.length_unit.*'m', 'cm', 'mm', 'um'.*furlong"),
    ("geometry.length", -13.0, r"geometry\.length.*\(0, inf\].*-13"),
    ("geometry.lumen_radius", "1.25", r"geometry\.lumen_radius.*finite number.*'1.25'"),
    ("geometry.wall_outer_radius", 1.0, r"wall_outer_radius.*greater than.*1.25.*1\.0"),
    ("geometry.muscle_outer_radius", 1.5, r"muscle_outer_radius.*greater than.*1.75"),
    ("wall.poisson_ratio", 0.6, r"wall\.poisson_ratio.*\(0, 0.5\].*0\.6"),
    ("wall.poisson_ratio", 0.0, r"wall\.poisson_ratio.*\(0, 0.5\]"),
    ("muscle.shear_modulus", 0.0, r"muscle\.shear_modulus.*\(0, inf\]"),
    ("wall.shear_modulus.G_0", float("nan"), r"G_0.*finite.*nan"),
    ("wall.shear_modulus.alpha", float("inf"), r"alpha.*finite"),
    ("wall.shear_modulus.center", [1.5, 0.0, 20.0], r"center.*inside the geometry.*20"),
    ("wall.shear_modulus.center", [5.0, 0.0, 6.5], r"center.*inside the geometry"),
    ("wall.shear_modulus.center", [1.0, 2.0], r"center.*list of 3"),
    ("blood.model", "euler", r"blood\.model.*'stokes', 'navier-stokes'.*euler"),
    ("load.ends", "glued", r"load\.ends.*'sliding', 'clamped'"),
    ("measurements.velocity_points", 2.5, r"velocity_points.*integer.*2\.5"),
    ("measurements.times", [], r"measurements\.times.*non-empty"),
    ("measurements.times", [2.0], r"measurements\.times.*\[0, `load.period` = 1\]"),
    ("mesh.order", 3, r"mesh\.order.*\[1, 2\]"),
    ("geometry.kind", "mesh", r"geometry\.mesh_file.*required"),
]


@pytest.mark.parametrize(("key", "value", "message"), BAD)
def test_bad_values_name_key_range_and_value(models_dir, key, value, message):
    with pytest.raises(ValueError, match=message):
        load_scene(models_dir / "coronary.toml", {key: value})


def test_nothing_observed_is_an_error(models_dir):
    with pytest.raises(ValueError, match="cannot both be 0"):
        load_scene(models_dir / "coronary.toml",
                   {"measurements.velocity_points": 0, "measurements.displacement_points": 0})


def test_unknown_section_and_bad_toml(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[geometri]\nlength = 1.0\n")
    with pytest.raises(ValueError, match=r"unknown scene section `\[geometri\]`"):
        load_scene(p)
    p.write_text("[geometry\nlength = 1.0\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_scene(p)
    with pytest.raises(FileNotFoundError):
        load_scene(tmp_path / "missing.toml")


def test_absent_muscle_means_no_muscle(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[geometry]\nlength = 13.0\n")
    s = load_scene(p)
    assert not s.has_muscle and len(s.radii) == 2


def test_every_schema_section_is_in_the_default_scene(models_dir):
    import tomllib

    data = tomllib.loads((models_dir / "coronary.toml").read_text())
    for section in SCHEMA:
        node = data
        for part in section.split("."):
            node = node[part]
        assert isinstance(node, dict)


def test_digest_ignores_name_but_not_values(models_dir):
    a = load_scene(models_dir / "coronary.toml")
    b = a.with_values({"scene.name": "other"})
    c = a.with_values({"mesh.size": 0.9})
    assert a.digest() == b.digest() != c.digest()
    # a key with no effect on the scene's model enters no cache key: Stokes is not stabilized
    d = a.with_values({"blood.stabilization": "none"})
    assert d.digest() == a.digest()
    ns = a.with_values({"blood.model": "navier-stokes"})
    assert ns.with_values({"blood.stabilization": "none"}).digest() != ns.digest()


def test_a_scene_cannot_be_changed_in_place_and_pickles_whole(models_dir):
    import pickle

    sc = load_scene(models_dir / "coronary.toml")
    with pytest.raises(TypeError):
        sc.values["load"]["period"] = 2.0
    with pytest.raises(TypeError):
        sc.values["load"] = {}
    times = sc.values["measurements"]["times"]
    assert isinstance(times, tuple)  # a list would be changeable in place
    changed = sc.with_values({"load.period": 2.0})
    assert changed.values["load"]["period"] == 2.0 and sc.values["load"]["period"] == 1.0
    back = pickle.loads(pickle.dumps(sc))
    assert back.digest() == sc.digest() and back.source == sc.source
    with pytest.raises(TypeError):
        back.values["load"]["period"] = 2.0


def test_a_scene_reads_through_its_typed_view(models_dir):
    import dataclasses

    from bayesart.scene.schema import SCHEMA

    sc = load_scene(models_dir / "coronary.toml")
    for section, fields in SCHEMA.items():  # every key of the schema, at its dotted place
        view = sc.config
        for part in section.split("."):
            view = getattr(view, part)
        for key in fields:
            assert getattr(view, key) == sc.values[section][key], (section, key)
    assert sc.config.wall.shear_modulus.center == (1.5, 0.0, 6.5)
    assert sc.with_values({"load.period": 2.0}).config.load.period == 2.0
    with pytest.raises(AttributeError):
        _ = sc.config.load.periode
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.config.load.period = 2.0


def test_the_stiffness_draws_of_a_free_centre_are_the_scene_s_field_at_each_draw(models_dir):
    # the vectorized field of a run's draws (stiffness.vtu) equals Scene.stiffness draw by draw
    from bayesart.io.stiffness import stiffness_draws
    from bayesart.posterior.results import Posterior

    s = load_scene(models_dir / "coronary.toml")
    rng = np.random.default_rng(0)
    names = ("G_s", "alpha", "z0", "phi0", "G_0")
    chain = np.column_stack([rng.uniform(7e6, 9e6, 40), rng.uniform(1, 3, 40),
                             rng.uniform(4, 9, 40), rng.uniform(-3, 3, 40),
                             rng.uniform(5e6, 7e6, 40)]).reshape(40, 1, 5)
    post = Posterior(chain, np.zeros((40, 1)), names, names, run={"burn_in": 0})
    x = rng.uniform(-2e-3, 2e-3, (3, 30)) + np.array([[0.0], [0.0], [6e-3]])
    G = stiffness_draws(s, post, x, draws=40)
    ref = np.array([s.stiffness(dict(zip(names, d, strict=True)))(x) for d in post.draws])
    np.testing.assert_allclose(G, ref, rtol=1e-13)
