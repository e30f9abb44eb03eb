"""The scene-file schema: every key, its type, default and allowed range.

A scene file is data. :func:`validate` checks a parsed TOML mapping against
:data:`SCHEMA` and returns a complete mapping (defaults filled in) or raises a
``ValueError`` naming the key, the allowed values and the value received.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

_MISSING = object()


@dataclass(frozen=True)
class Field:
    """One scene key.

    Parameters
    ----------
    kind : str
        ``"float"``, ``"int"``, ``"str"``, ``"bool"``, ``"vec3"`` or ``"floats"``
        (a non-empty list of floats).
    default : object
        Value used when the key is absent; ``None`` means "absent is allowed and
        means off"; ``_MISSING`` means the key is required.
    low, high : float, optional
        Bounds of a number (or of each entry of a list).
    low_open, high_open : bool
        Whether a bound is excluded.
    choices : tuple of str, optional
        Allowed values of a string.
    """

    kind: str
    default: Any = _MISSING
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] | None = None
    doc: str = ""

    @property
    def required(self) -> bool:
        """Whether the key must be given (it has no default)."""
        return self.default is _MISSING

    def allowed(self) -> str:
        """Describe the allowed values in words."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        lo = "(" if self.low_open else "["
        hi = ")" if self.high_open else "]"
        low = "-inf" if self.low is None else f"{self.low:g}"
        high = "inf" if self.high is None else f"{self.high:g}"
        what = {
            "float": "a finite number",
            "int": "an integer",
            "str": "a string",
            "vec3": "a list of 3 finite numbers",
            "floats": "a non-empty list of finite numbers",
            "bool": "true or false",
        }[self.kind]
        if self.low is None and self.high is None:
            return what
        return f"{what} in {lo}{low}, {high}{hi}"


LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6}

POS = dict(low=0.0, low_open=True)
NONNEG = dict(low=0.0)
POISSON = dict(low=0.0, high=0.5, low_open=True)

SCHEMA: dict[str, dict[str, Field]] = {
    "scene": {
        "name": Field("str", "scene"),
        "description": Field("str", ""),
        "length_unit": Field("str", "mm", choices=tuple(LENGTH_UNITS)),
    },
    "geometry": {
        "kind": Field("str", "straight", choices=("straight", "stenosis", "mesh")),
        "length": Field("float", 13.0, **POS),
        "lumen_radius": Field("float", 1.25, **POS),
        "wall_outer_radius": Field("float", 1.75, **POS),
        "muscle_outer_radius": Field("float", None, **POS),
        "stenosis_severity": Field("float", 0.5, low=0.0, high=0.9,
                                   doc="fraction of the lumen radius taken by the plaque"),
        "stenosis_center_z": Field("float", None, **NONNEG),
        "stenosis_width": Field("float", 2.0, **POS),
        "mesh_file": Field("str", None),
    },
    "mesh": {
        "size": Field("float", 1.0, **POS),
        "refine_center": Field("vec3", None),
        "refine_radius": Field("float", 1.0, **NONNEG),
        "refine_size": Field("float", 0.35, **POS),
        "wall_layers": Field("int", 1, low=1, high=50,
                             doc="elements across the wall thickness, at least"),
        "order": Field("int", 2, low=1, high=2, doc="geometric order of the tetrahedra"),
        "refinement": Field("float", 1.0, low=0.05, high=10.0,
                            doc="every element size (lumen, wall, muscle, refinement ball) "
                                "times this; element counts grow about as its inverse cubed"),
    },
    "blood": {
        "density": Field("float", 1060.0, **POS),
        "viscosity": Field("float", 0.005, **POS),
        "model": Field("str", "stokes", choices=("stokes", "navier-stokes")),
        "stabilization": Field("str", "auto", choices=("auto", "supg", "none"),
                               doc="Navier-Stokes only: Galerkin, and SUPG/LSIC (residual-"
                                   "based, keeps Poiseuille flow exact) only where Galerkin's "
                                   "Newton and continuation fail (auto); SUPG/LSIC always "
                                   "(supg); Galerkin alone (none)"),
    },
    "wall": {
        "poisson_ratio": Field("float", 0.5, **POISSON),
    },
    "wall.shear_modulus": {
        "G_0": Field("float", 6e6, **POS),
        "G_s": Field("float", 8e6, **POS),
        "alpha": Field("float", 2.0, **NONNEG),
        "center": Field("vec3", [1.5, 0.0, 6.5]),
    },
    "muscle": {
        "shear_modulus": Field("float", 7e5, **POS),
        "poisson_ratio": Field("float", 0.5, **POISSON),
    },
    "load": {
        "pressure_amplitude": Field("float", 8000.0, **NONNEG),
        "period": Field("float", 1.0, **POS),
        "axial_pressure_drop": Field("float", 50.0, **NONNEG),
        "pressure_file": Field("str", None,
                               doc="CSV of time (s), pressure (Pa) over one period: the inlet "
                                   "pressure, periodic, instead of the cosine"),
        "ends": Field("str", "sliding", choices=("sliding", "clamped")),
        "outer": Field("str", "free", choices=("free", "fixed")),
    },
    "measurements": {
        "times": Field("floats", [0.25, 0.5, 0.75, 1.0], **NONNEG),
        "reference_time": Field("float", None, **NONNEG,
                                doc="measured displacements are u(t) - u(reference_time) "
                                    "(tagged MRI's reference frame); absent: from the "
                                    "unloaded state"),
        "velocity_points": Field("int", 1000, low=0, high=10**7),
        "displacement_points": Field("int", 250, low=0, high=10**7),
        "displacement_sections": Field("int", 5, low=1, high=10**4),
        "displacement_fraction": Field("float", 0.5, low=0.0, high=1.0, low_open=True),
        "snr_db_velocity": Field("float", 15.0),
        "snr_db_displacement": Field("float", 15.0),
        "seed": Field("int", 0, low=0),
        "velocity_points_file": Field("str", None,
                                      doc="CSV or NPY of x, y, z (length_unit); replaces drawing"),
        "displacement_points_file": Field("str", None,
                                          doc="CSV or NPY of x, y, z (length_unit)"),
    },
}


def check_value(key: str, spec: Field, value: Any, what: str = "scene") -> Any:
    """Check one value against its field; return it normalized (errors say ``what`` key)."""

    def fail(extra: str = "") -> ValueError:
        return ValueError(
            f"{what} key `{key}` must be {spec.allowed()}{extra}, but got {value!r}"
        )

    def number(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise fail()
        v = float(v)
        if not math.isfinite(v):
            raise fail()
        return v

    def bounded(v: float) -> float:
        if spec.low is not None and (v < spec.low or (spec.low_open and v == spec.low)):
            raise fail()
        if spec.high is not None and (v > spec.high or (spec.high_open and v == spec.high)):
            raise fail()
        return v

    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise fail()
        return value
    if spec.kind == "str":
        if not isinstance(value, str):
            raise fail()
        if spec.choices is not None and value not in spec.choices:
            raise fail()
        return value
    if spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise fail()
        bounded(float(value))
        return int(value)
    if spec.kind == "float":
        return bounded(number(value))
    if spec.kind in ("vec3", "floats"):
        if not isinstance(value, (list, tuple)) or len(value) == 0:
            raise fail()
        if spec.kind == "vec3" and len(value) != 3:
            raise fail()
        return [bounded(number(v)) for v in value]
    raise AssertionError(f"unknown field kind {spec.kind}")  # pragma: no cover


def validate(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Validate a parsed scene mapping and fill in defaults.

    Parameters
    ----------
    data : dict
        Nested mapping as parsed from TOML (``[wall.shear_modulus]`` is
        ``data["wall"]["shear_modulus"]``).

    Returns
    -------
    dict
        Flat-by-section mapping ``{section: {key: value}}`` with every key of
        :data:`SCHEMA`; optional keys that are absent hold ``None``.

    Raises
    ------
    ValueError
        For an unknown section or key, a value of the wrong type or out of
        range, or values that contradict each other.
    """
    if not isinstance(data, dict):
        raise ValueError(f"a scene must be a TOML table, but got {type(data).__name__}")
    sections = _flatten_sections(data)
    out: dict[str, dict[str, Any]] = {}
    for name, fields in SCHEMA.items():
        given = sections.pop(name, {})
        unknown = sorted(set(given) - set(fields))
        if unknown:
            raise ValueError(
                f"unknown scene key `{name}.{unknown[0]}`"
                + did_you_mean(f"{name}.{unknown[0]}", scene_keys())
                + f" (the keys of [{name}] are " + ", ".join(sorted(fields)) + ")"
            )
        section = {}
        for key, spec in fields.items():
            full = f"{name}.{key}"
            if key in given:
                section[key] = check_value(full, spec, given[key])
            elif spec.default is _MISSING:  # pragma: no cover - no required keys yet
                raise ValueError(f"scene key `{full}` is required ({spec.allowed()})")
            else:
                section[key] = _copy(spec.default)
        out[name] = section
    if sections:
        bad = sorted(sections)[0]
        raise ValueError(
            f"unknown scene section `[{bad}]`{did_you_mean(bad, SCHEMA)}; allowed sections are "
            + ", ".join(f"[{s}]" for s in SCHEMA)
        )
    _check_consistency(out)
    return out


def _copy(value: Any) -> Any:
    return list(value) if isinstance(value, list) else value


def _flatten_sections(data: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Turn ``{"wall": {"shear_modulus": {...}}}`` into ``{"wall.shear_modulus": {...}}``."""
    sections: dict[str, dict[str, Any]] = {}
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ValueError(
                f"scene key `{name}` must be a table such as [{name}], but got {table!r}"
            )
        plain = {}
        for key, value in table.items():
            sub = f"{name}.{key}"
            if isinstance(value, dict) and key not in SCHEMA.get(name, {}):
                if sub not in SCHEMA:
                    raise ValueError(
                        f"unknown scene section `[{sub}]`; allowed sections are "
                        + ", ".join(f"[{s}]" for s in SCHEMA)
                    )
                sections[sub] = dict(value)
            else:
                plain[key] = value
        sections[name] = plain
    return sections


def _check_consistency(s: dict[str, dict[str, Any]]) -> None:
    g = s["geometry"]
    a, b, c = g["lumen_radius"], g["wall_outer_radius"], g["muscle_outer_radius"]
    if b <= a:
        raise ValueError(
            "scene key `geometry.wall_outer_radius` must be greater than "
            f"`geometry.lumen_radius` = {a:g}, but got {b!r}"
        )
    if c is not None and c <= b:
        raise ValueError(
            "scene key `geometry.muscle_outer_radius` must be greater than "
            f"`geometry.wall_outer_radius` = {b:g} (or absent: no muscle), but got {c!r}"
        )
    if g["kind"] == "mesh" and not g["mesh_file"]:
        raise ValueError("scene key `geometry.mesh_file` is required when `geometry.kind` = 'mesh'")
    L = g["length"]
    if g["stenosis_center_z"] is None:
        g["stenosis_center_z"] = L / 2
    elif g["stenosis_center_z"] > L:
        raise ValueError(
            f"scene key `geometry.stenosis_center_z` must be in [0, {L:g}] "
            f"(0 to `geometry.length`), but got {g['stenosis_center_z']!r}"
        )
    outer = c if c is not None else b
    outer_key = "geometry.muscle_outer_radius" if c is not None else "geometry.wall_outer_radius"
    center = s["wall.shear_modulus"]["center"]
    r = math.hypot(center[0], center[1])
    if not (0.0 <= center[2] <= L) or r > outer:
        raise ValueError(
            "scene key `wall.shear_modulus.center` must lie inside the geometry "
            f"(0 <= z <= `geometry.length` = {L:g}, radius <= `{outer_key}` = {outer:g}), "
            f"but got {center!r}"
        )
    if s["mesh"]["refine_center"] is None:
        s["mesh"]["refine_center"] = list(center)
    m = s["measurements"]
    period = s["load"]["period"]
    ref = m.get("reference_time")
    if ref is not None and ref > period:
        raise ValueError(f"scene key `measurements.reference_time` must lie in [0, `load.period`"
                         f" = {period:g}], but got {ref!r}")
    for t in m["times"]:
        if t > period:
            raise ValueError(
                f"scene key `measurements.times` must hold times in [0, `load.period` = "
                f"{period:g}], but got {m['times']!r}"
            )
    if m["velocity_points_file"] is None and m["displacement_points_file"] is None and \
            m["velocity_points"] == 0 and m["displacement_points"] == 0:
        raise ValueError(
            "scene keys `measurements.velocity_points` and "
            "`measurements.displacement_points` cannot both be 0: nothing would be observed"
        )


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """``"; did you mean `x`?"`` for the known dotted name nearest ``name``, or ``""``.

    A name whose last part is a known key's (``G_s`` for ``wall.shear_modulus.G_s``)
    points at that key; otherwise the closest spelling (``difflib``) is suggested.
    """
    known = list(known)
    tail = name.rpartition(".")[2]
    same_tail = [k for k in known if k.rpartition(".")[2] == tail]
    best = same_tail if len(same_tail) == 1 else difflib.get_close_matches(name, known, 1, 0.7)
    if not best:
        tails = {k.rpartition(".")[2]: k for k in known}
        near = difflib.get_close_matches(tail, list(tails), 1, 0.75)
        best = [tails[near[0]]] if near else []
    return f"; did you mean `{best[0]}`?" if best else ""


def scene_keys() -> list[str]:
    """Every dotted scene key, e.g. ``wall.shear_modulus.G_s``."""
    return [f"{section}.{key}" for section, fields in SCHEMA.items() for key in fields]


def scene_overrides(given: Any, where: str) -> dict[str, Any]:
    """Scene keys and values from a table (dotted keys, or nested tables), checked by name.

    ``where`` names the table in the error. The values are checked when a scene takes
    them (:meth:`~bayesart.scene.Scene.with_values`).
    """
    if not isinstance(given, dict):
        raise ValueError(f"`{where}` must be a table of scene keys, e.g. "
                         f"[{where}] \"measurements.displacement_points\" = 1000, but got "
                         f"{given!r}")
    flat: dict[str, Any] = {}

    def walk(prefix: str, node: dict) -> None:
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(f"{key}.", v)
            else:
                flat[key] = v

    walk("", given)
    known = scene_keys()
    for key in flat:
        if key not in known:
            raise ValueError(f"`{where}.{key}` is not a scene key" + did_you_mean(key, known))
    return flat
