"""Property tests: a mutated scene, plan or dataset either loads or is refused naming the key."""

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bayesart import load_scene
from bayesart.estimation import Dataset
from bayesart.plan import PLAN_SCHEMA, load_plan
from bayesart.scene import SCHEMA

KEYS = [f"{section}.{key}" for section, fields in SCHEMA.items() for key in fields
        if not key.endswith("_file") and key != "mesh_file"]

ODD_VALUES = st.one_of(
    st.just(float("nan")), st.just(float("inf")), st.just(-float("inf")),
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.integers(min_value=-10**12, max_value=10**12),
    st.booleans(), st.text(max_size=8), st.just(""),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.just([]), st.just({"nested": 1.0}),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(KEYS), value=ODD_VALUES)
def test_mutated_value_loads_or_names_the_key(models_dir, key, value):
    try:
        scene = load_scene(models_dir / "coronary.toml", {key: value})
    except ValueError as exc:
        assert f"`{key}`" in str(exc), (key, value, str(exc))
        return
    # accepted: the value is stored as validated and no non-finite number slipped in
    section, name = key.rsplit(".", 1)
    stored = scene.values[section][name]
    for v in stored if isinstance(stored, list) else [stored]:
        if isinstance(v, float):
            assert math.isfinite(v)


@settings(max_examples=200, deadline=None)
@given(cut=st.integers(min_value=0, max_value=2000))
def test_truncated_scene_file_loads_or_is_refused(models_dir, tmp_path_factory, cut):
    text = (models_dir / "coronary.toml").read_text()[:cut]
    path = tmp_path_factory.mktemp("cut") / "scene.toml"
    path.write_text(text)
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        with pytest.raises(ValueError, match="not valid TOML"):
            load_scene(path)
        return
    try:
        load_scene(path)  # a valid prefix: defaults fill the rest, or a named refusal
    except ValueError as exc:
        assert "scene key" in str(exc) or "scene section" in str(exc), str(exc)


@settings(max_examples=200, deadline=None)
@given(section=st.sampled_from(sorted(SCHEMA)),  # identifiers drawn directly: no filtering
       key=st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,11}", fullmatch=True))
def test_unknown_keys_are_refused_by_name(models_dir, section, key):
    if key in SCHEMA[section] or f"{section}.{key}" in SCHEMA:
        return
    with pytest.raises(ValueError, match="unknown scene"):
        load_scene(models_dir / "coronary.toml", {f"{section}.{key}": 1.0})


# --- plans -------------------------------------------------------------------------------------
PLAN_KEYS = [f"{section}.{key}" for section, fields in PLAN_SCHEMA.items() for key in fields]
PLAN_KEYS += ["estimators.methods", "stability.groups", "stability.measurements",
              "calibration.error_models",
              "parameters.G_s.low", "parameters.alpha.kind", "parameters.alpha.high"]


@pytest.fixture(scope="module")
def plans_dir():
    return Path(__file__).resolve().parents[1] / "inference"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=st.sampled_from(["posterior.toml", "snr_velocity.toml", "stability.toml",
                             "calibration.toml"]),
       key=st.sampled_from(PLAN_KEYS), value=ODD_VALUES)
def test_mutated_plan_loads_or_names_the_key(plans_dir, plan, key, value):
    try:
        loaded = load_plan(plans_dir / plan, {key: value})
    except ValueError as exc:
        # the key, or for a prior its table, or the section the key needs
        section, name = key.split(".", 1)
        names = (f"`{key}`", f"`{key.rsplit('.', 1)[0]}`", f"[{section}]", f"`{section}`")
        assert any(n in str(exc) for n in names), (key, value, str(exc))
        return
    for section in loaded.values.values():
        for v in section.values():
            for x in v if isinstance(v, list) else [v]:
                if isinstance(x, float):
                    assert math.isfinite(x), (key, value, x)
    for prior in loaded.priors.priors.values():
        lo, hi = prior.support
        assert lo < hi


# --- datasets ------------------------------------------------------------------------------------
ARRAYS = ("times", "displacement", "velocity", "displacement_points", "velocity_points", "noise")


def _dataset_arrays(rng):
    p, nu, nv = 2, 4, 3
    return {"times": np.array([0.25, 0.5]), "displacement": rng.normal(size=(nu, 3, p)) * 1e-6,
            "velocity": rng.normal(size=(nv, 3, p)) * 0.1,
            "displacement_points": rng.normal(size=(nu, 3)) * 1e-3,
            "velocity_points": rng.normal(size=(nv, 3)) * 1e-3, "noise": np.array([1e-14, 1e-4])}


def _mutate(x: np.ndarray, how: str, rng) -> np.ndarray | None:
    if how == "delete":
        return None
    if how in ("nan", "inf", "-inf", "huge"):
        y = np.array(x, dtype=float, copy=True)
        if y.size:
            y.flat[rng.integers(y.size)] = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf,
                                            "huge": 1e308}[how]
        return y
    if how == "negative":
        return -np.abs(x) - 1.0
    if how == "transpose":
        return np.asarray(x).T
    if how == "flatten":
        return np.asarray(x).ravel()
    if how == "extra-axis":
        return np.asarray(x)[None]
    if how == "empty":
        return np.zeros((0,))
    if how == "strings":
        return np.array(["a"] * max(np.size(x), 1))
    if how == "scalar":
        return np.array(1.0)
    if how == "integers":
        return np.asarray(x).astype(np.int64)
    raise AssertionError(how)


MUTATIONS = ("delete", "nan", "inf", "-inf", "huge", "negative", "transpose", "flatten",
             "extra-axis", "empty", "strings", "scalar", "integers")


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(ARRAYS), how=st.sampled_from(MUTATIONS),
       seed=st.integers(0, 2**32 - 1))
def test_mutated_dataset_loads_or_names_the_array(tmp_path_factory, key, how, seed):
    rng = np.random.default_rng(seed)
    arrays = _dataset_arrays(rng)
    new = _mutate(arrays[key], how, rng)
    if new is None:
        del arrays[key]
    else:
        arrays[key] = new
    path = tmp_path_factory.mktemp("data") / "data.npz"
    np.savez(path, **arrays)
    try:
        data = Dataset.load(path)
    except ValueError as exc:
        assert f"`{key}`" in str(exc) or f"{key!r}" in str(exc), (key, how, str(exc))
        return
    m = data.measurements
    p = len(m.times)
    assert m.displacement.shape == (len(m.displacement_points), 3, p)
    assert m.velocity.shape == (len(m.velocity_points), 3, p)
    for a in (m.times, m.displacement, m.velocity, m.displacement_points, m.velocity_points):
        assert np.all(np.isfinite(a))
    for v in data.noise.values():
        assert math.isnan(v) or (math.isfinite(v) and v >= 0)


@settings(max_examples=200, deadline=None)
@given(cut=st.integers(min_value=0, max_value=4000), junk=st.binary(max_size=64))
def test_a_truncated_or_garbled_dataset_file_is_refused(tmp_path_factory, cut, junk):
    arrays = _dataset_arrays(np.random.default_rng(0))
    folder = tmp_path_factory.mktemp("cut")
    whole = folder / "whole.npz"
    np.savez(whole, **arrays)
    raw = whole.read_bytes()
    if cut >= len(raw):
        return
    path = folder / "data.npz"
    path.write_bytes(raw[:cut] + junk)
    try:
        data = Dataset.load(path)
    except ValueError as exc:
        assert str(path) in str(exc), str(exc)
        return
    np.testing.assert_array_equal(data.measurements.times, arrays["times"])


def test_data_from_other_points_or_times_are_refused_before_any_numerics(rng):
    from bayesart.estimation import estimate
    from bayesart.verification.linear import LinearOperator

    op = LinearOperator(0.3 * rng.standard_normal((6, 3, 2, 2)),
                        0.2 * rng.standard_normal((8, 3, 2, 2)), parameters=("a", "b"),
                        box={"a": (-5.0, 5.0), "b": (-5.0, 5.0)})
    clean = op.predict([1.0, 2.0])
    data = Dataset(clean, {"displacement": 0.01, "velocity": 0.01})
    assert estimate(op, data, method="ls-trust-region").success
    fewer = Dataset(clean.subset(velocity=[0, 1, 2]), data.noise)
    with pytest.raises(ValueError, match=r"`velocity_points` have shape \(3, 3\), the "
                                         r"operator's \(8, 3\)"):
        estimate(op, fewer)
    moved = Dataset(dataclasses.replace(clean, displacement_points=clean.displacement_points
                                        + 1e-3), data.noise)
    with pytest.raises(ValueError, match="`displacement_points` differ from the operator's"):
        estimate(op, moved)
    later = Dataset(dataclasses.replace(clean, times=clean.times + 0.1), data.noise)
    with pytest.raises(ValueError, match="`times` differ"):
        estimate(op, later)
