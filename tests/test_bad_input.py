"""Property tests: any mutated scene either loads or is refused naming the mutated key."""

import math
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bayesart import load_scene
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
@given(section=st.sampled_from(sorted(SCHEMA)), key=st.text(min_size=1, max_size=12).filter(
    lambda k: k.isidentifier()))
def test_unknown_keys_are_refused_by_name(models_dir, section, key):
    if key in SCHEMA[section] or f"{section}.{key}" in SCHEMA:
        return
    with pytest.raises(ValueError, match="unknown scene"):
        load_scene(models_dir / "coronary.toml", {f"{section}.{key}": 1.0})
