"""The plan schema: every section and key of an inference plan, with its type, default and range.

Data only: :mod:`bayesart.plan` validates plans against it, and
:class:`bayesart.plan.PlanConfig` is the typed view of a validated plan.
"""

from __future__ import annotations

from .scene.schema import Field

__all__ = ["DEFAULT_METHODS", "ERROR_MODELS", "LIST_KEYS", "MEASUREMENT_CASES", "PLAN_KINDS",
           "PLAN_SCHEMA", "STABILITY_GROUPS", "SWEEPS"]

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
        "tiles_z0": Field("int", 1, low=1, high=64,
                          doc="tiles of the box along z0: one reduced operator per tile, each "
                              "theta served by its tile's (bayesart.reduced.TiledOperator)"),
        "tiles_phi0": Field("int", 1, low=1, high=64, doc="tiles of the box along phi0"),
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
    "stenosis_pressure_drop": Field("floats", [315.0], low=0.0, low_open=True,
                                    doc="drops of the Navier-Stokes cases in the scene's lumen "
                                        "narrowed by a 30 % stenosis (the stenosis scene's), Pa: "
                                        "against Galerkin on the finer mesh"),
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
    "posterior": Field("str", "grid", choices=("grid", "sampler"),
                       doc="each dataset's posterior: the zoomed grid (1 or 2 free parameters), "
                           "or emcee's chain with the plan's [sampler] (any number)"),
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
                    "snr_db", "navier_stokes", "navier_stokes_stenosis", "measurements")
MEASUREMENT_CASES = ("no-velocity", "no-displacement", "none", "one-time")
DEFAULT_METHODS = ["ls-nelder-mead", "ls-trust-region", "mle"]
LIST_KEYS = {"stability": {"groups": STABILITY_GROUPS, "measurements": MEASUREMENT_CASES},
             "calibration": {"error_models": ERROR_MODELS}}
