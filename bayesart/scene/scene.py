"""Scenes: the mathematical model of one experiment (thesis ch. 2-3), in SI units."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from .config import config_type, freeze, from_values, thaw
from .parameters import centre, check_parameter, scene_parameters
from .schema import LENGTH_UNITS, SCHEMA, did_you_mean, scene_keys, validate

__all__ = ["Scene", "SceneConfig", "ShearModulusField", "load_scene", "parse_override"]

SceneConfig = config_type("Scene", SCHEMA)
"""The typed view of a scene's values: ``scene.config.load.period``."""


@dataclass(frozen=True)
class ShearModulusField:
    r"""Wall shear modulus G(x) = (G_s - G_0) exp(-alpha |x - x0|^2) + G_0 (thesis eq. 3.3).

    All values SI: ``G_0``, ``G_s`` in Pa, ``alpha`` in m^-2, ``center`` in m.
    """

    G_0: float
    G_s: float
    alpha: float
    center: tuple[float, float, float]

    def shape(self, x: np.ndarray, alpha: float | None = None) -> np.ndarray:
        """Stiffening profile exp(-alpha |x - x0|^2) at points ``x`` of shape (3, ...)."""
        a = self.alpha if alpha is None else alpha
        x0 = np.asarray(self.center).reshape((3,) + (1,) * (x.ndim - 1))
        return np.exp(-a * np.sum((x - x0) ** 2, axis=0))

    def __call__(
        self, x: np.ndarray, G_s: float | None = None, alpha: float | None = None
    ) -> np.ndarray:
        """Evaluate G at points ``x`` (shape (3, ...)), optionally at other (G_s, alpha)."""
        gs = self.G_s if G_s is None else G_s
        return (gs - self.G_0) * self.shape(x, alpha) + self.G_0


@dataclass(frozen=True)
class Scene:
    """A validated scene, all quantities in SI units.

    Build one with :func:`load_scene`. ``values`` holds the validated file
    values (in the file's ``length_unit``); ``config`` is their typed view
    (``scene.config.load.period``, ``scene.config.wall.shear_modulus.G_0``); the
    other attributes hold SI values. A scene is immutable: ``values`` is a read-only
    mapping of read-only sections (lists become tuples); :meth:`with_values` makes a
    changed copy.
    """

    values: Mapping[str, Mapping[str, Any]]
    source: str | None = None
    unit: float = field(init=False)
    config: SceneConfig = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(
            {s: MappingProxyType({k: freeze(v) for k, v in t.items()})
             for s, t in self.values.items()}))
        object.__setattr__(self, "unit", LENGTH_UNITS[self.values["scene"]["length_unit"]])
        object.__setattr__(self, "config", from_values(SceneConfig, self.values))

    def __reduce__(self):
        """Pickled as plain dictionaries (read-only mappings do not pickle), frozen again."""
        return (type(self), ({s: dict(t) for s, t in self.values.items()}, self.source))

    # --- convenience accessors, SI -------------------------------------------------
    @property
    def name(self) -> str:
        """Scene name."""
        return self.values["scene"]["name"]

    def length(self, key: str) -> float | None:
        """A ``[geometry]`` length in metres (``None`` when absent)."""
        v = self.values["geometry"][key]
        return None if v is None else v * self.unit

    @property
    def radii(self) -> tuple[float, ...]:
        """Lumen, wall outer and (if present) muscle outer radius, in metres."""
        keys = ["lumen_radius", "wall_outer_radius"]
        if self.has_muscle:
            keys.append("muscle_outer_radius")
        return tuple(self.length(k) for k in keys)

    @property
    def has_muscle(self) -> bool:
        """Whether the scene has a muscle layer around the wall."""
        return self.values["geometry"]["muscle_outer_radius"] is not None

    @property
    def parameter_values(self) -> dict[str, float]:
        """Every stiffness parameter as the scene fixes it, in the scene's units."""
        return scene_parameters(self.values)

    @property
    def shear_modulus(self) -> ShearModulusField:
        """The wall shear-modulus field (SI) the scene fixes."""
        return self.stiffness()

    def stiffness(self, theta: Mapping[str, float] | None = None) -> ShearModulusField:
        """The wall shear-modulus field (SI) at the parameters ``theta``.

        Parameters
        ----------
        theta : mapping, optional
            Any of :data:`~bayesart.scene.parameters.PARAMETERS` in the scene's units
            (alpha per length_unit^2, z0 and r0 in length_unit, phi0 in rad); the
            others take the scene's values.

        Raises
        ------
        ValueError
            Naming the parameter, for a value outside its domain or a centre outside
            the geometry (z0 outside [0, `geometry.length`], r0 beyond the outer radius).
        """
        g = self.values["wall.shear_modulus"]
        base = scene_parameters(self.values)
        p = dict(base)
        for k, v in (theta or {}).items():
            check_parameter(k, v)
            p[k] = float(v)
        u = self.unit
        if any(p[k] != base[k] for k in ("z0", "phi0", "r0")):
            geo = self.values["geometry"]
            L = geo["length"]
            outer = geo["muscle_outer_radius"] or geo["wall_outer_radius"]
            for k, hi in (("z0", L), ("r0", outer)):
                if not 0.0 <= p[k] <= hi:
                    raise ValueError(f"`theta[{k!r}]` must lie in [0, {hi:g}] (inside the "
                                     f"geometry, {self.values['scene']['length_unit']}), "
                                     f"but got {p[k]!r}")
            center = tuple(float(c) * u for c in centre(p["r0"], p["phi0"], p["z0"]))
        else:  # the scene's own centre, exactly
            center = tuple(c * u for c in g["center"])
        return ShearModulusField(G_0=p["G_0"], G_s=p["G_s"], alpha=p["alpha"] / u**2,
                                 center=center)

    def get(self, dotted: str) -> Any:
        """Value of a dotted key, in the file's units (``"load.period"``)."""
        section, key = _split(dotted)
        return self.values[section][key]

    def pressure(self, t: np.ndarray | float) -> np.ndarray:
        """Lumen pressure p(t) = dp (3/2 - cos(2 pi t / T) / 2) in Pa (thesis eq. 3.1)."""
        ld = self.values["load"]
        t = np.asarray(t, dtype=float)
        return ld["pressure_amplitude"] * (1.5 - 0.5 * np.cos(2 * np.pi * t / ld["period"]))

    @property
    def times(self) -> np.ndarray:
        """Measurement times in s."""
        return np.asarray(self.values["measurements"]["times"], dtype=float)

    @property
    def womersley_number(self) -> float:
        """Womersley number R sqrt(omega rho / mu) of the lumen."""
        b = self.values["blood"]
        omega = 2 * math.pi / self.values["load"]["period"]
        return self.length("lumen_radius") * math.sqrt(omega * b["density"] / b["viscosity"])

    def digest(self, sections: tuple[str, ...] | None = None, extra: Any = None,
               ignore: tuple[str, ...] = ()) -> str:
        """Hash of the values of some sections (all by default), for cache keys.

        ``ignore`` lists dotted keys that do not enter what is cached.
        """
        chosen = {k: dict(v) for k, v in self.values.items() if sections is None or k in sections}
        for dotted in ignore:
            section, _, key = dotted.rpartition(".")
            chosen.get(section, {}).pop(key, None)
        if "scene" in chosen:  # the name and description change no computed result
            chosen["scene"] = {"length_unit": chosen["scene"]["length_unit"]}
        if chosen.get("blood", {}).get("model") == "stokes":  # nothing to stabilize
            chosen["blood"].pop("stabilization", None)
        blob = json.dumps([chosen, extra], sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_values(self, overrides: dict[str, Any]) -> Scene:
        """A new scene with dotted-key overrides applied and validated (None: the default)."""
        return _build(_nested(self.values), overrides, self.source)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], source: str | None = None) -> Scene:
        """A scene from nested values (as :meth:`to_toml_dict` gives), validated like a file."""
        return _build(dict(values), None, source)

    def to_toml_dict(self) -> dict[str, Any]:
        """The validated values as a nested mapping (absent keys dropped)."""
        return _nested(self.values)


def _split(dotted: str) -> tuple[str, str]:
    section, _, key = dotted.rpartition(".")
    if section not in SCHEMA or key not in SCHEMA[section]:
        hint = did_you_mean(dotted, scene_keys()) or (
            "; scene keys look like `section.key` in the sections "
            + ", ".join(f"[{s}]" for s in SCHEMA))
        raise ValueError(f"unknown scene key `{dotted}`{hint}")
    return section, key


def _nested(values: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for section, table in values.items():
        node = out
        for part in section.split("."):
            node = node.setdefault(part, {})
        node.update({k: thaw(v) for k, v in table.items() if v is not None})
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a command-line override ``key=value``; the value is read as TOML.

    A value that is not valid TOML (``model=stokes``) is taken as a string.
    """
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"an override must look like `section.key=value`, but got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.strip(), value


def _build(data: dict[str, Any], overrides: dict[str, Any] | None, source: str | None) -> Scene:
    data = copy.deepcopy(data)
    for dotted, value in (overrides or {}).items():
        section, key = _split(dotted)
        node = data
        for part in section.split("."):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"scene key `{section}` must be a table, but got {node!r}")
        if value is None:  # None: the key as if absent (its default)
            node.pop(key, None)
        else:
            node[key] = value
    return Scene(validate(data), source)


def read_toml(path: Path, what: str) -> dict[str, Any]:
    """Parse a TOML data file (nothing executes); errors say which ``what`` file and why."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} file {path} is not valid TOML: {exc}") from None


def load_scene(path: str | Path, overrides: dict[str, Any] | None = None) -> Scene:
    """Load and validate a scene file.

    Parameters
    ----------
    path : str or Path
        A TOML scene file (see ``models/coronary.toml``). Loading it executes
        nothing: it is parsed as data.
    overrides : dict, optional
        Dotted keys and values that replace file values, e.g.
        ``{"wall.shear_modulus.G_s": 1.2e7}``; validated like the file.

    Returns
    -------
    Scene

    Raises
    ------
    ValueError
        When the file is not valid TOML, or a key or value is not allowed. The
        message names the key, the allowed values and the value received.
    FileNotFoundError
        When ``path`` does not exist.
    """
    path = Path(path)
    data = read_toml(path, "scene")
    if "plan" in data or "parameters" in data:
        raise ValueError(f"{path} is an inference plan (it has a [plan] or [parameters] "
                         "table), not a scene: the scene comes first, e.g. `bayesart run "
                         "models/coronary.toml inference/posterior.toml`")
    scene = _build(data, overrides, str(path))
    resolved = {}
    for section, key in (("geometry", "mesh_file"), ("measurements", "velocity_points_file"),
                         ("measurements", "displacement_points_file"), ("load", "pressure_file")):
        name = scene.values[section][key]
        if name is not None and not Path(name).is_absolute():
            name = str((path.parent / name).resolve())
            resolved[f"{section}.{key}"] = name
        if name is not None and not Path(name).is_file():
            raise ValueError(f"scene key `{section}.{key}` must name an existing file, "
                             f"but got {name!r}")
    return scene.with_values(resolved) if resolved else scene
