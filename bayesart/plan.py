"""Inference plans (TOML in ``inference/``): free parameters and priors, noise, estimators, sampler.

A plan is data: loading one parses and validates it and executes nothing. Every
key has a type, a default and an allowed range; a bad value is a ``ValueError``
naming the key, the allowed values and the value received.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .estimation.estimators import METHODS
from .plan_schema import (
    DEFAULT_METHODS,
    ERROR_MODELS,
    LIST_KEYS,
    PLAN_KINDS,
    PLAN_SCHEMA,
    SWEEPS,
)
from .posterior.priors import Priors, prior_from_dict
from .reduced.offline import REDUCED_PARAMETERS
from .scene.config import config_type, freeze, from_values, thaw
from .scene.scene import read_toml
from .scene.schema import SCHEMA, check_value, did_you_mean, scene_overrides

__all__ = ["ERROR_MODELS", "PLAN_KINDS", "PLAN_SCHEMA", "SWEEPS", "Plan", "PlanConfig", "load_plan",
           "plan_keys"]


def plan_keys() -> list[str]:
    """Every dotted plan key (the [parameters] tables aside), e.g. ``sampler.walkers``."""
    return [f"{section}.{key}" for section, fields in PLAN_SCHEMA.items()
            for key in (*fields, *LIST_KEYS.get(section, {}),
                        *(("methods",) if section == "estimators" else ()))]


PlanConfig = config_type("Plan", PLAN_SCHEMA, extra={
    "estimators": {"methods": tuple[str, ...]},
    **{section: dict.fromkeys(keys, tuple[str, ...]) for section, keys in LIST_KEYS.items()},
    "scene_values": {}})
"""The typed view of a plan's values: ``plan.config.sampler.walkers``."""


@dataclass(frozen=True)
class Plan:
    """A validated inference plan.

    Attributes
    ----------
    values : mapping
        ``{section: {key: value}}`` with every key of :data:`PLAN_SCHEMA`, plus
        ``estimators.methods`` and ``scene_values``; read-only (lists become tuples).
    priors : Priors
        One prior per free parameter, in the plan's order.
    source : str or None
        The file it came from.
    config : PlanConfig
        The typed view of ``values``: ``plan.config.sampler.walkers``,
        ``plan.config.data.source``.
    """

    values: Mapping[str, Mapping[str, Any]]
    priors: Priors
    source: str | None = None
    config: PlanConfig = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", freeze(self.values))
        object.__setattr__(self, "config", from_values(PlanConfig, self.values))

    def __reduce__(self):
        """Pickled as plain dictionaries (read-only mappings do not pickle), frozen again."""
        return (type(self), (thaw(self.values), self.priors, self.source))

    @property
    def name(self) -> str:
        """The plan's name."""
        return self.config.plan.name

    @property
    def kind(self) -> str:
        """The plan's kind (:data:`PLAN_KINDS`)."""
        return self.config.plan.kind

    @property
    def parameters(self) -> tuple[str, ...]:
        """The free parameters."""
        return self.priors.parameters

    @property
    def reduced(self) -> dict[str, Any]:
        """The reduced operator's build options (``tol``, ``max_size``, ``tiles``), as keywords.

        ``tiles`` (the tiles along z0 and phi0) only when the plan splits its box.
        """
        r = self.config.reduced
        out: dict[str, Any] = {"tol": float(r.tol), "max_size": int(r.max_size)}
        tiles = {k: int(n) for k, n in (("z0", r.tiles_z0), ("phi0", r.tiles_phi0)) if n > 1}
        if tiles:
            out["tiles"] = tiles
        return out

    def with_scene_values(self, extra: dict[str, Any]) -> Plan:
        """The same plan setting also the scene keys ``extra`` (they win over its own)."""
        values = thaw(self.values)
        values["scene_values"] = {**values["scene_values"], **extra}
        return Plan(values, self.priors, self.source)

    def as_dict(self) -> dict[str, Any]:
        """All values, with the priors as tables (for reports)."""
        out = thaw(self.values)
        out["parameters"] = self.priors.as_dict()
        return out


def _validate(data: dict[str, Any]) -> Plan:
    if not isinstance(data, dict):
        raise ValueError(f"a plan must be a TOML table, but got {type(data).__name__}")
    data = copy.deepcopy(data)
    params = data.pop("parameters", None)
    allowed = REDUCED_PARAMETERS
    if not isinstance(params, dict) or not params:
        raise ValueError("plan section [parameters] must give a prior for each free parameter "
                         f"(a subset of {allowed}), e.g. G_s = {{kind = \"uniform\", low = 3e6, "
                         "high = 1.5e7}")
    bad = [k for k in params if k not in allowed]
    if bad:
        raise ValueError(f"plan key `parameters.{bad[0]}` is not a parameter a run can free; "
                         f"allowed: {', '.join(allowed)}")
    priors = Priors({k: prior_from_dict(f"parameters.{k}", v) for k, v in params.items()})
    values: dict[str, dict[str, Any]] = {
        "scene_values": scene_overrides(data.pop("scene_values", {}), "scene_values")}
    given_sections = set(data)
    for section, fields in PLAN_SCHEMA.items():
        given = data.pop(section, {})
        if not isinstance(given, dict):
            raise ValueError(f"plan key `{section}` must be a table such as [{section}], but got "
                             f"{given!r}")
        given = dict(given)
        methods = given.pop("methods", None) if section == "estimators" else None
        lists = {k: given.pop(k, None) for k in LIST_KEYS.get(section, {})}
        unknown = sorted(set(given) - set(fields))
        if unknown:
            keys = sorted(fields) + (["methods"] if section == "estimators" else []) + \
                sorted(LIST_KEYS.get(section, {}))
            bad = f"{section}.{unknown[0]}"
            raise ValueError(f"unknown plan key `{bad}`{did_you_mean(bad, plan_keys())} (the "
                             f"keys of [{section}] are {', '.join(keys)})")
        out = {}
        for key, spec in fields.items():
            if key in given and given[key] is not None:
                out[key] = check_value(f"{section}.{key}", spec, given[key], what="plan")
            else:
                out[key] = spec.default
        if section == "estimators":
            out["methods"] = _methods(methods)
        for key, choices in LIST_KEYS.get(section, {}).items():
            out[key] = _names(f"{section}.{key}", lists[key], choices)
        values[section] = out
    if data:
        bad = sorted(data)[0]
        raise ValueError(f"unknown plan section `[{bad}]`{did_you_mean(bad, PLAN_SCHEMA)}; "
                         "allowed sections are "
                         + ", ".join(f"[{s}]" for s in ("parameters", *PLAN_SCHEMA)))
    _check_study(values, "study" in given_sections)
    d = values["data"]
    if (d["source"] == "file") != (d["file"] is not None):
        raise ValueError("plan keys `data.source` = 'file' and `data.file` go together (measured "
                         f"data), but got source {d['source']!r} and file {d['file']!r}")
    if d["source"] == "file" and values["plan"]["kind"] != "posterior":
        raise ValueError("plan key `data.file`: measured data are for `plan.kind` = 'posterior' "
                         f"plans, but the plan's kind is {values['plan']['kind']!r}")
    if d["source"] == "file" and any(d[k] is not None for k in ("snr_db_velocity",
                                                               "snr_db_displacement")):
        raise ValueError("plan keys `data.snr_db_*` set the noise of synthetic data; measured "
                         "data (`data.source` = 'file') have their own")
    kind = values["plan"]["kind"]
    for section in ("design", "calibration", "detection", "stability"):  # one kind's own
        if section in given_sections and kind != section:
            raise ValueError(f"plan section [{section}] is for `plan.kind` = '{section}', but the "
                             f"plan's kind is {kind!r}")
    if kind == "design":
        dz = values["design"]
        if dz["target"] not in priors.parameters:
            raise ValueError(f"plan key `design.target` must be a free parameter "
                             f"{priors.parameters}, but got {dz['target']!r}")
        if dz["monte_carlo"] and dz["per_time"]:
            raise ValueError("plan key `design.monte_carlo` checks a design of points measured "
                             "at every time; it needs `design.per_time` = false")
        if dz["n"] > dz["candidates"] and not dz["per_time"]:
            raise ValueError(f"plan key `design.n` must be at most `design.candidates` = "
                             f"{dz['candidates']}, but got {dz['n']}")
    if values["likelihood"]["model_error"] != "none":
        if values["noise"]["treatment"] != "known":
            raise ValueError(f"plan key `likelihood.model_error` = "
                             f"{values['likelihood']['model_error']!r} whitens with "
                             "the known noise: `noise.treatment` must be 'known', but got "
                             f"{values['noise']['treatment']!r}")
        if "mle" in values["estimators"]["methods"]:
            raise ValueError("plan key `estimators.methods` holds 'mle', which estimates the "
                             "noise; with an error model (`likelihood.model_error`) use "
                             "'ls-trust-region' and 'ls-nelder-mead' (the error-inclusive MLE "
                             "of known noise)")
    if kind == "calibration":
        if values["calibration"]["posterior"] == "grid" and len(priors.parameters) > 2:
            raise ValueError(f"plan key `calibration.posterior` = 'grid' computes grid posteriors "
                             f"of 1 or 2 free parameters, but [parameters] frees "
                             f"{len(priors.parameters)}: {', '.join(priors.parameters)}; set "
                             "`calibration.posterior` = 'sampler' for emcee's")
        if values["noise"]["treatment"] != "known":
            raise ValueError("a calibration plan's posteriors (and its error models) take "
                             "the known noise: `noise.treatment` must be 'known', but got "
                             f"{values['noise']['treatment']!r}")
    if values["evidence"]["compare"] != "none":
        if kind != "posterior":
            raise ValueError(f"plan key `evidence.compare` is for `plan.kind` = 'posterior', but "
                             f"the plan's kind is {kind!r}")
        if values["noise"]["treatment"] == "sample":
            raise ValueError("plan key `evidence.compare` needs `noise.treatment` 'known' or "
                             "'marginal' (sampled variances have improper priors, which an "
                             "evidence cannot have), but got 'sample'")
        if "G_s" not in priors.parameters:
            raise ValueError("plan key `evidence.compare` = 'healthy' compares with G_s = G_0: "
                             "[parameters] must free G_s, but frees "
                             f"{', '.join(priors.parameters)}")
    if kind == "detection":
        if "G_s" not in priors.parameters or len(priors.parameters) > 2:
            raise ValueError("a detection plan's grid evidences need G_s and at most one more "
                             f"free parameter, but [parameters] frees "
                             f"{', '.join(priors.parameters)}")
        if values["noise"]["treatment"] != "known":
            raise ValueError("a detection plan's evidences take the known noise: "
                             "`noise.treatment` must be 'known', but got "
                             f"{values['noise']['treatment']!r}")
    for key in ("tiles_z0", "tiles_phi0"):
        n = values["reduced"][key]
        if n > 1 and key[6:] not in priors.parameters:
            raise ValueError(f"plan key `reduced.{key}` = {n} tiles the box along "
                             f"{key[6:]!r}, which the plan does not free (its free parameters: "
                             f"{priors.parameters}): set it to 1 or free {key[6:]}")
        if n > 1 and kind not in ("posterior", "calibration"):
            raise ValueError(f"plan key `reduced.{key}` (a tiled reduced operator) is served by "
                             f"`plan.kind` = 'posterior' or 'calibration' only so far, but the "
                             f"plan's kind is {kind!r}: set it to 1")
        c = values["calibration"]
        if n > 1 and kind == "calibration" and (c["source"] != "same"
                                                or list(c["error_models"]) != ["none"]):
            raise ValueError(f"plan key `reduced.{key}`: a calibration on tiles takes the tiles' "
                             "own data without an error model (`calibration.source` = 'same', "
                             "`calibration.error_models` = ['none']), but got "
                             f"{c['source']!r} and {list(c['error_models'])}")
    s = values["sampler"]
    ndim = len(priors.parameters) + (2 if values["noise"]["treatment"] == "sample" else 0)
    if s["walkers"] < 2 * ndim:
        raise ValueError(f"plan key `sampler.walkers` must be at least twice the number of "
                         f"sampled coordinates ({2 * ndim}), but got {s['walkers']}")
    if values["study"]["posterior_walkers"] < 2 * ndim:
        raise ValueError(f"plan key `study.posterior_walkers` must be at least twice the number "
                         f"of sampled coordinates ({2 * ndim}), but got "
                         f"{values['study']['posterior_walkers']}")
    return Plan(values, priors)


def _check_study(values: dict[str, dict[str, Any]], given: bool) -> None:
    kind, st = values["plan"]["kind"], values["study"]
    if kind != "study":
        if given:
            raise ValueError(f"plan section [study] is for `plan.kind` = 'study', but the plan's "
                             f"kind is {kind!r}")
        return
    for key in ("sweep", "values"):
        if st[key] is None:
            raise ValueError(f"plan key `study.{key}` is required when `plan.kind` = 'study'; "
                             + ("allowed: " + ", ".join(SWEEPS) if key == "sweep" else
                                "give a list of numbers, e.g. values = [0, 10, 20]"))
    if st["sweep"].endswith("_points") or st["sweep"] == "basis_size":
        bad = [x for x in st["values"] if x < 1 or not float(x).is_integer()]
        if bad:
            what = st["sweep"].replace("_", " ") + ("s" if st["sweep"] == "basis_size" else "")
            raise ValueError(f"plan key `study.values` must be whole numbers >= 1 of "
                             f"{what}, but got {bad[0]!r}")
        st["values"] = [int(x) for x in st["values"]]
    if len(set(st["values"])) != len(st["values"]):
        raise ValueError(f"plan key `study.values` must not repeat a value, but got "
                         f"{st['values']!r}")


def _names(key: str, names, choices: tuple[str, ...]) -> list[str]:
    """A list of names from ``choices`` (all of them when absent), in the given order."""
    if names is None:
        return list(choices)
    if not isinstance(names, list) or not all(isinstance(m, str) for m in names) or not names:
        raise ValueError(f"plan key `{key}` must be a non-empty list of names from {choices}, "
                         f"but got {names!r}")
    bad = [m for m in names if m not in choices]
    if bad:
        raise ValueError(f"plan key `{key}` must name entries of {choices}, but got {bad[0]!r}")
    return list(dict.fromkeys(names))


def _methods(methods) -> list[str]:
    if methods is None:
        return list(DEFAULT_METHODS)
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise ValueError(f"plan key `estimators.methods` must be a list of names from {METHODS}, "
                         f"but got {methods!r}")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"plan key `estimators.methods` must name methods from {METHODS}, but "
                         f"got {bad[0]!r}")
    return list(dict.fromkeys(methods))


def load_plan(path: str | Path, overrides: dict[str, Any] | None = None) -> Plan:
    """Load and validate an inference plan.

    Parameters
    ----------
    path : str or Path
        A TOML plan (see ``inference/posterior.toml``); parsed as data.
    overrides : dict, optional
        Dotted keys and values, e.g. ``{"sampler.walkers": 64}``.

    Returns
    -------
    Plan
    """
    path = Path(path)
    data = read_toml(path, "plan")
    scene_like = sorted(set(data) & {s.split(".")[0] for s in SCHEMA})
    if scene_like:
        raise ValueError(f"{path} is a scene (it has a [{scene_like[0]}] table), not an inference "
                         "plan: the plan comes second, e.g. `bayesart run models/coronary.toml "
                         "inference/posterior.toml`")
    for key, value in (overrides or {}).items():
        parts = key.split(".")
        if len(parts) < 2:
            raise ValueError(f"a plan override must look like `section.key=value`, but got "
                             f"{key!r}")
        node = data
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"plan override `{key}`: `{part}` is not a table")
        node[parts[-1]] = value
    plan = _validate(data)
    values = thaw(plan.values)
    f = values["data"]["file"]
    if f is not None and not Path(f).is_absolute():
        given = (overrides or {}).get("data.file")  # a command-line file is the caller's path
        values["data"]["file"] = str(Path(f).resolve() if given is not None
                                     else (path.parent / f).resolve())
    return Plan(values, plan.priors, str(path))
