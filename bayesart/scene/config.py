"""Typed views of validated values: one frozen dataclass per section of a schema.

A scene or a plan is validated against its schema (:data:`~bayesart.scene.schema.SCHEMA`,
:data:`~bayesart.plan_schema.PLAN_SCHEMA`) into ``{section: {key: value}}``. The
working code reads it through the typed view that :func:`config_type` builds from the
same schema: ``scene.config.load.period``, ``plan.config.sampler.walkers``. A
misspelt section or key is an ``AttributeError`` where it is read, each attribute
carries the type its field declares, and the view is immutable (lists become tuples).
A dotted section such as ``wall.shear_modulus`` is an attribute of its parent:
``scene.config.wall.shear_modulus.G_0``.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from .schema import Field

__all__ = ["as_dict", "config_type", "freeze", "from_values", "thaw"]

_TYPES: dict[str, Any] = {"float": float, "int": int, "str": str, "bool": bool,
                          "vec3": tuple[float, float, float], "floats": tuple[float, ...]}


def _class_name(*parts: str) -> str:
    return "".join(w.capitalize() for p in parts for w in p.replace(".", "_").split("_"))


def config_type(name: str, schema: Mapping[str, Mapping[str, Field]],
                extra: Mapping[str, Mapping[str, Any]] | None = None) -> type:
    """A frozen dataclass with one attribute per section of ``schema``.

    Parameters
    ----------
    name : str
        Prefix of the class names (``"Scene"`` gives ``SceneConfig``, ``SceneLoad``, ...).
    schema : mapping
        ``{section: {key: Field}}``; a section ``"a.b"`` becomes attribute ``b`` of ``a``.
    extra : mapping, optional
        ``{section: {key: type}}``: keys that a section holds outside the schema (lists
        of names, tables); a section of ``extra`` alone is a plain mapping.

    Returns
    -------
    type
        The configuration class. Build an instance with :func:`from_values`.
    """
    extra = extra or {}
    keys: dict[str, list[tuple[str, Any]]] = {}
    for section, fields in schema.items():
        keys[section] = [(k, _TYPES[f.kind] | None if f.default is None else _TYPES[f.kind])
                         for k, f in fields.items()]
        keys[section] += list(extra.get(section, {}).items())
    classes: dict[str, type] = {}
    for section in sorted(keys, key=lambda s: -s.count(".")):  # children before parents
        children = [(s.rpartition(".")[2], classes[s],
                     dataclasses.field(metadata={"section": s}))
                    for s in classes if s.rpartition(".")[0] == section]
        classes[section] = dataclasses.make_dataclass(
            _class_name(name, section), keys[section] + children, frozen=True)
    top = [(s, classes[s], dataclasses.field(metadata={"section": s}))
           for s in schema if "." not in s]
    top += [(s, Mapping[str, Any], dataclasses.field(metadata={"section": s}))
            for s in extra if s not in schema]
    return dataclasses.make_dataclass(f"{name}Config", top, frozen=True)


def from_values(cls: type, values: Mapping[str, Mapping[str, Any]]) -> Any:
    """An instance of a :func:`config_type` class from validated ``{section: {key: value}}``."""

    def build(c: type, table: Mapping[str, Any]) -> Any:
        out = {}
        for f in dataclasses.fields(c):
            section = f.metadata.get("section")
            if section is None:
                out[f.name] = freeze(table[f.name])
            elif dataclasses.is_dataclass(f.type):
                out[f.name] = build(f.type, values[section])
            else:
                out[f.name] = freeze(values[section])
        return c(**out)

    return build(cls, {})


def as_dict(section: Any) -> dict[str, Any]:
    """The keys of one section (not its child sections) as a dictionary, e.g. for ``**``."""
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(section)
            if "section" not in f.metadata}


def freeze(v: Any) -> Any:
    """Lists as tuples and tables as read-only mappings, recursively."""
    if isinstance(v, list | tuple):
        return tuple(freeze(x) for x in v)
    if isinstance(v, Mapping):
        return MappingProxyType({k: freeze(x) for k, x in v.items()})
    return v


def thaw(v: Any) -> Any:
    """The inverse of :func:`freeze`: plain lists and dictionaries (a deep copy)."""
    if isinstance(v, tuple):
        return [thaw(x) for x in v]
    if isinstance(v, Mapping):
        return {k: thaw(x) for k, x in v.items()}
    return copy.deepcopy(v)
