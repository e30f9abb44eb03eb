"""Inference plans (TOML in ``inference/``): free parameters and priors, noise, estimators, sampler.

A plan is data: loading one parses and validates it and executes nothing. Every
key has a type, a default and an allowed range; a bad value is a ``ValueError``
naming the key, the allowed values and the value received.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .estimation.estimators import METHODS
from .posterior.priors import Priors, prior_from_dict
from .reduced.offline import REDUCED_PARAMETERS
from .scene.scene import read_toml
from .scene.schema import SCHEMA, Field, check_value, did_you_mean, scene_overrides

__all__ = ["ERROR_MODELS", "PLAN_KINDS", "PLAN_SCHEMA", "SWEEPS", "Plan", "load_plan", "plan_keys"]

PLAN_KINDS = ("posterior", "study", "stability", "design", "calibration", "detection")
SWEEPS = ("snr_db_velocity", "snr_db_displacement", "snr_db", "velocity_points",
          "displacement_points", "basis_size")

PLAN_SCHEMA: dict[str, dict[str, Field]] = {
    "plan": {
        "name": Field("str", "plan"),
        "description": Field("str", ""),
        "kind": Field("str", "posterior", choices=PLAN_KINDS),
    },
    "data": {
        "source": Field("str", "finer", choices=("finer", "same", "finite-strain", "file"),
                        doc="data from a finer full-order model, from the inverting one, from "
                            "the scene's model with the wall at finite strain, or measured "
                            "(`data.file`)"),
        "file": Field("str", None, doc="measured data (CSV, NPZ, VTU/VTK/VTP; see "
                                       "bayesart.load_data); relative to the plan's folder"),
        "seed": Field("int", 1, low=0, doc="seed of the noise"),
        "snr_db_velocity": Field("float", None, doc="the scene's value when absent"),
        "snr_db_displacement": Field("float", None, doc="the scene's value when absent"),
    },
    "noise": {
        "treatment": Field("str", "known", choices=("known", "marginal", "sample")),
    },
    "estimators": {
        "grid": Field("int", 9, low=2, high=200, doc="start-point grid per parameter"),
    },
    "sampler": {
        "walkers": Field("int", 32, low=4, high=10**4),
        "max_steps": Field("int", 20000, low=1, high=10**8),
        "check_every": Field("int", 500, low=1, high=10**7),
        "tau_multiple": Field("float", 50.0, low=0.0, low_open=True),
        "burn_in_tau": Field("float", 2.0, low=2.0),
        "ball": Field("float", 1.0, low=0.0, low_open=True,
                      doc="start spread in estimated standard deviations"),
        "coordinates": Field("str", "prior", choices=("prior", "natural"),
                             doc="sample in each prior's own coordinate (log alpha for a "
                                 "log-uniform prior), or in the parameters as they are"),
        "seed": Field("int", 0, low=0),
        "moves": Field("str", "de", choices=("de", "stretch"),
                       doc="the walkers' proposal: differential evolution, or emcee's "
                           "stretch move"),
        "likelihood": Field("str", "exact", choices=("exact", "interpolated"),
                            doc="the reduced operator's misfit, or its checked Chebyshev "
                                "interpolant for the dataset"),
    },
    "likelihood": {
        "model_error": Field("str", "none", choices=("none", "approximation", "conditional"),
                             doc="the model's own error: none, Kaipio and Somersalo's "
                                 "approximation error against `likelihood.reference`, or its "
                                 "conditional version (a mean that follows the predictions)"),
        "reference": Field("str", "finer", choices=("finer", "finer-reduced", "finite-strain"),
                           doc="the reference model: the full-order model of the scene with "
                               "every element size times 0.75, its reduced operator, or the "
                               "scene's model with the wall at finite strain"),
        "draws": Field("int", 20, low=2, high=10**4,
                       doc="prior draws of the discrepancy (one reference solve each, cached)"),
        "energy": Field("float", 0.9999, low=0.0, high=1.0, low_open=True,
                        doc="fraction of the discrepancy's variance its covariance keeps"),
        "seed": Field("int", 0, low=0, doc="of the prior draws"),
    },
    "reduced": {
        "tol": Field("float", 1e-6, low=0.0, high=1.0, low_open=True, high_open=True),
        "max_size": Field("int", 150, low=2, high=10**4,
                          doc="largest basis size of the greedy (a moving spot's many EIM "
                              "terms may need a smaller one to fit in memory)"),
    },
    "evidence": {  # posterior plans: is there a stiff spot at all?
        "compare": Field("str", "none", choices=("none", "healthy"),
                         doc="compare the plan's model (one spot) with the healthy wall "
                             "(G = G_0 everywhere: the scene's G_0, or free with its prior "
                             "when the plan frees G_0) by their evidence"),
        "live_points": Field("int", 500, low=10, high=10**5,
                             doc="dynesty's live points (the log-evidence error falls as "
                                 "their inverse square root)"),
        "dlogz": Field("float", 0.01, low=0.0, high=10.0, low_open=True,
                       doc="stop when the live points could add at most this to log Z"),
        "prior_odds": Field("float", 1.0, low=0.0, low_open=True,
                            doc="P(spot) / P(healthy) before the data"),
        "seed": Field("int", 0, low=0, doc="of the nested sampler"),
    },
    "output": {
        "draws": Field("int", 256, low=0, high=10**5,
                       doc="draws (over all walkers) in posterior.nc, each with its pointwise "
                           "log-likelihood and predictive sample; 0 writes the whole chain "
                           "and neither"),
        "prior_draws": Field("int", 1000, low=0, high=10**6,
                             doc="draws of the prior in posterior.nc"),
        "displacement_series": Field("bool", True,
                                     doc="write displacement.pvd: the displacement field at "
                                         "the posterior mean at each time, for ParaView"),
        "stiff_threshold": Field("float", 1.1, low=1.0, low_open=True,
                                 doc="stiffness.vtu's P_stiff is the posterior probability "
                                     "that G(x) > stiff_threshold G_0"),
    },
    "study": {  # kind = "study" only: Monte-Carlo trials over a sweep
        "sweep": Field("str", None, choices=SWEEPS,
                       doc="what is swept: an SNR (dB; snr_db sets both), a number of points, "
                           "or the reduced basis size (error against run time)"),
        "values": Field("floats", None, doc="the swept values"),
        "trials": Field("int", 100, low=1, high=10**6, doc="noise draws per swept value"),
        "seed": Field("int", 0, low=0, doc="seeds every trial's noise and sampler"),
        "posterior_mean": Field("bool", True, doc="add the posterior mean as an estimator"),
        "posterior_steps": Field("int", 1500, low=50, high=10**7,
                                 doc="sampler steps per trial for the posterior mean"),
        "posterior_walkers": Field("int", 16, low=4, high=10**4),
    },
}
PLAN_SCHEMA["stability"] = {  # kind = "stability" only: the matrix of extreme cases
    "poisson_ratio": Field("floats", [0.3, 0.49, 0.499, 0.4999, 0.5], low=0.0, high=0.5,
                           low_open=True, doc="wall and muscle nu (homogeneous wall, Lamé)"),
    "shear_modulus": Field("floats", [1e3, 1e4, 1e5, 1e6, 1e7, 1e8], low=0.0, low_open=True,
                           doc="homogeneous wall G, Pa (Lamé)"),
    "contrast": Field("floats", [1e-3, 1e-2, 0.1, 1.0, 10.0, 100.0, 1000.0], low=0.0,
                      low_open=True, doc="G_s / G_0 (finer reference)"),
    "alpha": Field("floats", [0.0, 1e-3, 2.0, 50.0, 1e3], low=0.0,
                   doc="decay constant, per length_unit^2"),
    "snr_db": Field("floats", [-10.0, 0.0, 15.0, 40.0, 80.0], doc="both modalities, dB"),
    "noise_free": Field("bool", True, doc="add a noise-free case to the SNR group"),
    "pressure_drop": Field("floats", [50.0, 500.0, 5e3, 5e5], low=0.0, low_open=True,
                           doc="axial pressure drops of the Navier-Stokes cases, Pa"),
    "refinement": Field("float", 0.7, low=0.3, high=1.0, high_open=True,
                        doc="element-size factor of the finer reference"),
    "lame_tolerance": Field("float", 2e-2, low=0.0, low_open=True,
                            doc="relative error allowed against an analytic solution"),
    "reference_tolerance": Field("float", 5e-2, low=0.0, low_open=True,
                                 doc="relative error allowed against the finer model"),
    "sd_tolerance": Field("float", 4.0, low=0.0, low_open=True,
                          doc="estimate error allowed, in Cramér-Rao standard deviations"),
    "measurements_snr_db": Field("float", 40.0,
                                 doc="SNR of the missing-modality cases, dB (high enough that "
                                     "the prior box spans more than the tolerance in sd)"),
    "seed": Field("int", 0, low=0),
}
PLAN_SCHEMA["design"] = {  # kind = "design" only: where to measure the displacement
    "criterion": Field("str", "D", choices=("D", "A", "c"),
                       doc="D: log det of the Fisher information; A: the sum of the relative "
                           "variances; c: the relative variance of `design.target`"),
    "target": Field("str", "G_s", doc="the parameter of the 'c' criterion and of target_sd"),
    "target_sd": Field("float", 0.10, low=0.0, low_open=True,
                       doc="relative Cramér-Rao sd of `design.target` to reach: the smallest n, "
                           "or the SNR that would"),
    "modality": Field("str", "displacement", choices=("displacement", "velocity"),
                      doc="what the candidates measure (the other modality's points are "
                          "measured anyway)"),
    "per_time": Field("bool", False, doc="candidates are (point, time) pairs: the times are "
                                         "chosen too"),
    "candidates": Field("int", 5000, low=2, high=10**6,
                        doc="candidate points, drawn as the scene draws its points"),
    "n": Field("int", 250, low=1, high=10**6, doc="candidates to choose"),
    "random_sets": Field("int", 20, low=0, high=10**5,
                         doc="random placements of n candidates to compare with"),
    "prior_draws": Field("int", 0, low=0, high=10**4,
                         doc="0: a local design at the scene's parameters; else a Bayesian one "
                             "averaged over this many prior draws"),
    "seed": Field("int", 0, low=0, doc="of the random placements and the prior draws"),
    "forecast_datasets": Field("int", 50, low=0, high=10**5,
                               doc="simulated datasets whose grid posteriors forecast the "
                                   "posterior sd at the chosen points (0: none)"),
    "monte_carlo": Field("int", 0, low=0, high=10**5,
                         doc="datasets drawn at the chosen and at random points to check the "
                             "design (posterior sd and MLE error against its prediction)"),
}
PLAN_SCHEMA["calibration"] = {  # kind = "calibration" only: calibration under misspecification
    "snr_db": Field("floats", [15.0, 30.0, 40.0, 60.0],
                    doc="SNRs of the datasets (both modalities), dB"),
    "datasets": Field("int", 200, low=1, high=10**6,
                      doc="datasets per SNR, each at a truth drawn from the priors"),
    "source": Field("str", "finer-reduced", choices=("finer-reduced", "same"),
                    doc="where the data come from: the finer scene's reduced operator (the "
                        "model is misspecified), or the model itself (a check of the grid)"),
    "cells": Field("int", 61, low=11, high=2001,
                   doc="cells per parameter of each grid posterior"),
    "probabilities": Field("floats", [0.5, 0.9], low=0.0, high=1.0, low_open=True,
                           high_open=True, doc="of the equal-tailed intervals whose coverage "
                                               "is counted"),
    "seed": Field("int", 0, low=0, doc="of the truths and the noise"),
    "likelihood": Field("str", "exact", choices=("exact", "interpolated"),
                        doc="each grid's misfit: exact, or its checked interpolant (exact "
                            "where the check fails, as in the sampler)"),
}
PLAN_SCHEMA["detection"] = {  # kind = "detection" only: the ROC of the evidence
    "snr_db": Field("floats", [15.0, 20.0, 30.0], doc="SNRs of the datasets (both modalities), dB"),
    "datasets": Field("int", 100, low=2, high=10**6,
                      doc="datasets per SNR and class: healthy walls (G_s = G_0), and spots "
                          "at truths drawn from the priors"),
    "source": Field("str", "same", choices=("same", "finer-reduced"),
                    doc="where the data come from: the model itself, or the finer scene's "
                        "reduced operator"),
    "cells": Field("int", 61, low=11, high=2001,
                   doc="cells per parameter of each grid evidence"),
    "likelihood": Field("str", "interpolated", choices=("exact", "interpolated"),
                        doc="each grid's misfit: exact, or its checked interpolant"),
    "seed": Field("int", 0, low=0, doc="of the truths and the noise"),
}
ERROR_MODELS = ("none", "approximation", "conditional")
STABILITY_GROUPS = ("poisson_ratio", "shear_modulus", "contrast", "alpha", "identifiability",
                    "snr_db", "navier_stokes", "measurements")
MEASUREMENT_CASES = ("no-velocity", "no-displacement", "none", "one-time")
DEFAULT_METHODS = ["ls-nelder-mead", "ls-trust-region", "mle"]
LIST_KEYS = {"stability": {"groups": STABILITY_GROUPS, "measurements": MEASUREMENT_CASES},
             "calibration": {"error_models": ERROR_MODELS}}


def plan_keys() -> list[str]:
    """Every dotted plan key (the [parameters] tables aside), e.g. ``sampler.walkers``."""
    return [f"{section}.{key}" for section, fields in PLAN_SCHEMA.items()
            for key in (*fields, *LIST_KEYS.get(section, {}),
                        *(("methods",) if section == "estimators" else ()))]


@dataclass(frozen=True)
class Plan:
    """A validated inference plan.

    Attributes
    ----------
    values : dict
        ``{section: {key: value}}`` with every key of :data:`PLAN_SCHEMA`, plus
        ``estimators.methods``.
    priors : Priors
        One prior per free parameter, in the plan's order.
    source : str or None
        The file it came from.
    """

    values: dict[str, dict[str, Any]]
    priors: Priors
    source: str | None = None

    @property
    def name(self) -> str:
        """The plan's name."""
        return self.values["plan"]["name"]

    @property
    def parameters(self) -> tuple[str, ...]:
        """The free parameters."""
        return self.priors.parameters

    @property
    def reduced(self) -> dict[str, Any]:
        """The reduced operator's build options (``tol``, ``max_size``), as keywords."""
        r = self.values["reduced"]
        return {"tol": float(r["tol"]), "max_size": int(r["max_size"])}

    def with_scene_values(self, extra: dict[str, Any]) -> Plan:
        """The same plan setting also the scene keys ``extra`` (they win over its own)."""
        values = copy.deepcopy(self.values)
        values["scene_values"] = {**values["scene_values"], **extra}
        return Plan(values, self.priors)

    def as_dict(self) -> dict[str, Any]:
        """All values, with the priors as tables (for reports)."""
        out = copy.deepcopy(self.values)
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
        if len(priors.parameters) > 2:
            raise ValueError(f"a calibration plan computes grid posteriors of 1 or 2 free "
                             f"parameters, but [parameters] frees {len(priors.parameters)}: "
                             f"{', '.join(priors.parameters)}")
        if values["noise"]["treatment"] != "known":
            raise ValueError("a calibration plan's grid posteriors (and its error models) take "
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
    f = plan.values["data"]["file"]
    if f is not None and not Path(f).is_absolute():
        given = (overrides or {}).get("data.file")  # a command-line file is the caller's path
        plan.values["data"]["file"] = str(Path(f).resolve() if given is not None
                                          else (path.parent / f).resolve())
    return Plan(plan.values, plan.priors, str(path))
