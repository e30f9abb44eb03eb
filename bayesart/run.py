"""``bayesart run SCENE PLAN``: data, classical estimates, Cramér-Rao bound and the posterior.

For a posterior plan the run writes, in ``out``:

- ``summary.json``: truth, estimates (per estimator: values, wall time,
  evaluations), 95 % credible intervals (HDI and equal-tailed), posterior mean,
  sd and MAP, the Cramér-Rao variances, sampler diagnostics (r_hat, ess_bulk,
  ess_tail), the Laplace approximation and its difference to the samples,
  the approximation-error model when the plan has one (``likelihood.model_error``:
  reference, draws, rank, sd, cost), the posterior predictive check per modality and time
  (:mod:`bayesart.posterior.checks`: whether the model fits the data to the noise),
  what the sampler did, the reduced operator used and the timing;
- ``data.npz`` (the dataset), ``chain.h5`` (the sampler checkpoint),
  ``posterior.nc`` (the ArviZ DataTree of :mod:`bayesart.posterior.tree`: posterior,
  sample_stats (the whole chain), observed_data, prior, constant_data, and the child tree
  ``thinned`` (log_likelihood, posterior_predictive of the thinned draws);
  :func:`bayesart.load_run` reads a run back), ``trace.png``, ``pair.png``,
  ``marginals.png``;
- ``report.md``, which shows all of it with the plots.

Every file is written through a temporary file and a rename. With ``resume``
an existing checkpoint of the same run is continued; without it the run
starts afresh.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .cache import atomic_path, atomic_write_bytes
from .estimation import cramer_rao, estimate, misfit_ratio, simulate
from .estimation.reference import plan_model_error
from .evidence import check_healthy_in_prior, compare_with_healthy
from .io import write_json
from .io.fields import write_displacement_series
from .io.stiffness import write_residuals_vtp, write_stiffness_vtu
from .likelihood.noise import known_variances
from .measure.files import load_for_plan
from .operators.protocol import outside_box
from .plan import Plan
from .posterior import laplace, sample_posterior
from .posterior.checks import predictive_check
from .posterior.identification import identification
from .posterior.modes import find_modes
from .posterior.tree import inference_tree
from .reduced import TiledOperator, describe, reduced_operator
from .reports.posterior_plots import run_figures
from .reports.run import run_report
from .runs import Run, load_run
from .scene import Scene
from .scene.config import freeze
from .stability import run_stability
from .study import run_study

__all__ = ["PlanRun", "run_plan"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanRun:
    """What :func:`run_plan` did, the same for every kind of plan.

    Attributes
    ----------
    kind : str
        The plan's kind (:data:`~bayesart.plan_schema.PLAN_KINDS`).
    path : Path
        The output folder.
    summary : mapping
        The content of ``summary.json`` (read-only).
    """

    kind: str
    path: Path
    summary: Mapping[str, Any]

    def __post_init__(self) -> None:
        object.__setattr__(self, "summary", freeze(self.summary))

    @property
    def report(self) -> Path:
        """``report.md``, which shows the results with their plots."""
        return self.path / "report.md"

    @property
    def files(self) -> tuple[Path, ...]:
        """Every file the run wrote (summary.json names them)."""
        return tuple(self.path / f for f in self.summary.get("files", ()))

    @property
    def passed(self) -> bool | None:
        """The run's check, where its kind has one (None otherwise).

        Stability: no case wrong or faulted. Posterior on simulated data: the truth is
        inside both 95 % intervals of every parameter (None on measured data).
        Calibration: every judged coverage within its tolerance (the plain likelihood's
        only on the model's own data, where the rank p-values must also exceed 0.01).
        """
        if self.kind == "stability":
            return bool(self.summary["ok"])
        if self.kind == "calibration":
            return bool(self.summary["calibrated"])
        if self.kind == "posterior" and self.summary["truth_inside_95"] is not None:
            return all(v["hdi"] and v["eti"] for v in self.summary["truth_inside_95"].values())
        return None

    def load(self) -> Run:
        """The posterior run read back (:func:`bayesart.load_run`): posterior plans only."""
        if self.kind != "posterior":
            raise ValueError(f"only a posterior run can be loaded as a Run, but this is a "
                             f"{self.kind} run (its results: {self.path / 'summary.json'})")
        return load_run(self.path)


def run_plan(scene: Scene, plan: Plan, out: str | Path, resume: bool = False,
             say: Callable[[str], None] | None = None, scheduler: str | None = None,
             workers: int | None = None, progress: bool | None = None) -> PlanRun:
    """Run ``plan`` on ``scene`` and write its results to ``out`` (see the module notes).

    A study plan (``plan.kind = "study"``) runs its trials on dask
    (:func:`bayesart.study.run_study`: ``scheduler``, ``workers``). Progress lines go to
    ``say`` (default: this module's logger, at INFO); ``progress`` shows progress bars on
    the sampler and the trials (default: when stderr is a terminal).

    Returns
    -------
    PlanRun
        The kind, the folder and the summary, whatever the plan's kind.
    """
    return PlanRun(plan.kind, Path(out), _dispatch(scene, plan, out, resume, say, scheduler,
                                                   workers, progress))


def _dispatch(scene: Scene, plan: Plan, out: str | Path, resume: bool, say, scheduler,
              workers, progress) -> dict[str, Any]:
    say = say or log.info
    progress = sys.stderr.isatty() if progress is None else progress
    if plan.config.scene_values:  # the plan's scene keys (e.g. its measurement points)
        scene = scene.with_values(dict(plan.config.scene_values))
    if plan.kind == "study":
        return run_study(scene, plan, out, resume=resume, scheduler=scheduler,
                         workers=workers, say=say, progress=progress)
    if scheduler is not None or workers is not None:
        raise ValueError("--scheduler and --workers are for study plans (plan.kind = 'study'); "
                         f"a {plan.kind} plan runs in this process")
    if plan.kind == "stability":
        return run_stability(scene, plan, out, resume=resume, say=say)
    if plan.kind == "design":
        from .design.workflow import run_design
        return run_design(scene, plan, out, say=say)
    if plan.kind == "calibration":
        from .calibration import run_calibration
        return run_calibration(scene, plan, out, resume=resume, say=say)
    if plan.kind == "detection":
        from .detection import run_detection
        return run_detection(scene, plan, out, resume=resume, say=say)
    return _run_posterior(scene, plan, Path(out), resume, say, progress)


def _check_truth_in_box(scene: Scene, parameters, box) -> None:
    """Refuse ``data.source = "same"`` at a scene value outside the prior's box."""
    truth = np.array([scene.parameter_values[p] for p in parameters])
    if (where := outside_box(truth, parameters, box)) is not None:
        raise ValueError(f"plan key `data.source` = 'same' predicts the data with the "
                         f"reduced operator at the scene's values, but {where}, the support "
                         "of the prior (`parameters`) and the box that operator is built on: "
                         "widen the prior or move the scene's value inside it")


def _run_posterior(scene: Scene, plan: Plan, out: Path, resume: bool, say,
                   progress: bool) -> dict[str, Any]:

    start = time.perf_counter()
    timing: dict[str, float] = {}
    v = plan.config
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / "chain.h5"
    if not resume:
        checkpoint.unlink(missing_ok=True)
    priors = plan.priors
    box = priors.box()
    if v.evidence.compare == "healthy":  # before any numerics
        check_healthy_in_prior(scene, priors)
    if v.data.source == "same":  # the reduced operator will predict the truth
        _check_truth_in_box(scene, plan.parameters, box)
    given_scene = scene  # before a data file's points enter it
    d = v.data
    measured = None
    if d.source == "file":  # read and check the file before any numerics
        t = time.perf_counter()
        measured, scene = load_for_plan(d.file, scene, v.noise.treatment)
        timing["data_s"] = time.perf_counter() - t
        c = measured.counts
        say(f"data: {d.file}: " + ", ".join(
            f"{m} {c[m]['used']} of {c[m]['entries']} values" for m in c if c[m]["entries"])
            + f" at {len(measured.observed.times)} times [{timing['data_s']:.1f} s]")
    # --- the forward model ---------------------------------------------------------
    t = time.perf_counter()
    rom = reduced_operator(scene, parameters=plan.parameters, box=box, **plan.reduced,
                           progress=lambda s: say(f"  {s}"))
    timing["reduced_operator_s"] = time.perf_counter() - t
    rep = rom.report
    how = ("loaded from the cache" if "cached_load_s" in rep else
           "the cached basis read at a new point set" if rep.get("new_point_set") else "built")
    say(f"reduced operator: {describe(rom)} ({how} in {timing['reduced_operator_s']:.1f} s)")
    if rep.get("new_point_set"):
        say(f"  new point set: output maps in {rep['output_maps_s']:.1f} s (of which the "
            f"full-order set-up {rep['output_maps_setup_s']:.1f} s), "
            f"{100 * rep['output_maps_s'] / rep['offline_build_s']:.1f} % of the offline "
            f"build's {rep['offline_build_s']:.0f} s")
    # --- data -----------------------------------------------------------------------
    if measured is not None:
        data = measured
        data_file = out / f"data{Path(d.file).suffix.lower()}"
        atomic_write_bytes(data_file, Path(d.file).read_bytes())
        truth = None
    else:
        t = time.perf_counter()
        snr = {k: getattr(d, f"snr_db_{k}") for k in ("displacement", "velocity")
               if getattr(d, f"snr_db_{k}") is not None}
        data = simulate(scene, seed=d.seed, source=d.source, snr_db=snr or None,
                        operator=rom if d.source == "same" else None)
        data_file = data.save(out / "data.npz")
        timing["data_s"] = time.perf_counter() - t
        truth = {p: data.truth[p] for p in plan.parameters}
        say(f"data: {d.source} model, SNR {data.snr_db['velocity']:g} dB (velocity), "
            f"{data.snr_db['displacement']:g} dB (displacement), seed {d.seed} "
            f"[{timing['data_s']:.1f} s]")
    if v.likelihood.model_error != "none":
        unknown = [m for m in ("displacement", "velocity")
                   if data.n_entries[m] and not (data.noise[m] > 0)]
        if unknown:  # before the reference solves
            raise ValueError(f"plan key `likelihood.model_error` = "
                             f"{v.likelihood.model_error!r} needs the noise variances, "
                             f"but the data's {' and '.join(unknown)} noise is unknown: give "
                             "the file's `sigma` column")
    err, model_error = plan_model_error(scene, rom, v, priors, say)
    if err is not None:
        data = replace(data, model_error=err)
        timing["model_error_s"] = model_error["seconds"]
    # --- classical estimates and the bound -----------------------------------------------
    estimates = {}
    for method in v.estimators.methods:
        est = estimate(rom, data, method=method, box=box, grid=v.estimators.grid)
        # residual over noise variance: ~1 when the model fits to the noise (warns if not)
        ratio = misfit_ratio(rom, data, est.x)
        estimates[method] = {"value": est.theta, "success": est.success,
                             "message": est.message, "wall_time_s": est.wall_time_s,
                             "evaluations": est.n_evaluations,
                             "noise": known_variances(est.noise),
                             "misfit_ratio": ratio}
        say(f"{method:16s} " + ", ".join(f"{k} = {x:.4g}" for k, x in est.theta.items())
            + f"  ({est.wall_time_s * 1e3:.0f} ms, {est.n_evaluations} evaluations)")
    # the bound at the truth with the data's noise; for measured data at the MLE, with the
    # MLE's noise where the file gives no sds
    at = truth if truth is not None else estimates.get("mle", next(iter(estimates.values())))[
        "value"]
    bound_noise = {m: (s2 if math.isfinite(s2) else
                       (estimates.get("mle", {}).get("noise", {}).get(m) or math.nan))
                   for m, s2 in data.noise.items()}
    crb = cramer_rao(rom, [at[p] for p in plan.parameters], bound_noise,
                     observation=data.observed,
                     error=None if data.model_error is None else
                     data.model_error.on(data.observed, bound_noise))
    crlb = {"at": "truth" if truth is not None else "mle", "identifiable": crb.identifiable,
            "message": crb.message,
            "condition": crb.condition if math.isfinite(crb.condition) else None,
            "variance": (dict(zip(plan.parameters, np.diag(crb.crlb).tolist(), strict=True))
                         if crb.identifiable else None),
            "information_share": {k: dict(zip(plan.parameters, s.tolist(), strict=True))
                                  for k, s in crb.share.items()}}
    # --- the posterior ---------------------------------------------------------------------
    t = time.perf_counter()
    s = v.sampler
    post = sample_posterior(rom, data, priors, noise=v.noise.treatment,
                            n_walkers=s.walkers, max_steps=s.max_steps,
                            check_every=s.check_every, tau_multiple=s.tau_multiple,
                            burn_in_tau=s.burn_in_tau, checkpoint=checkpoint,
                            seed=s.seed, ball=s.ball, likelihood=s.likelihood,
                            coordinates=s.coordinates, moves=s.moves,
                            progress=progress, measure_cost=True)
    timing["sampling_s"] = time.perf_counter() - t
    say(f"posterior: {post.run['message']} [{timing['sampling_s']:.1f} s]")
    diag = post.diagnostics()
    ident = identification(post.draws[:, :len(plan.parameters)], priors.ordered(plan.parameters))
    say(f"identification: {ident.message}")
    modes = find_modes(post.draws[:, :len(plan.parameters)], post.log_prob.ravel(),
                       plan.parameters, seed=s.seed)
    say(f"posterior modes: {len(modes)} (masses "
        + ", ".join(f"{m.mass:.3f}" for m in modes) + ")")
    hdi, eti = post.interval(0.95, "hdi"), post.interval(0.95, "eti")
    # one noise for the mode and the curvature: the dataset's when the posterior took it
    # as known, else the maximum-likelihood variances
    lap_noise = None if v.noise.treatment == "known" else \
        estimates.get("mle", {}).get("noise")
    try:
        lap_fit = laplace(rom, data, priors, noise=lap_noise,
                          start=[post.map[p] for p in plan.parameters],
                          coordinates=s.coordinates)
        lap = {"mode": dict(zip(plan.parameters, lap_fit.mode.tolist(), strict=True)),
               "sd": dict(zip(plan.parameters, lap_fit.sd.tolist(), strict=True)),
               "coordinates": dict(zip(plan.parameters, lap_fit.transforms, strict=True)),
               "sd_sampling": dict(zip(plan.parameters, lap_fit.sd_sampling.tolist(),
                                       strict=True)),
               "difference": lap_fit.compare(post),
               "message": "the Laplace approximation at the posterior mode, in the sampling "
                          "coordinates (" + ", ".join(
                              f"{'log ' if t == 'log' else ''}{p}" for p, t in
                              zip(plan.parameters, lap_fit.transforms, strict=True)) + ")"}
    except ValueError as exc:  # a mode on the prior's bound, or a flat direction
        lap = {"message": str(exc)}
    say(lap["message"])
    evidence = None
    if v.evidence.compare == "healthy":
        t = time.perf_counter()
        saved = out / "evidence.dynesty"  # dynesty's checkpoint while it runs
        if not resume:
            saved.unlink(missing_ok=True)
        evidence = compare_with_healthy(rom, data, priors, scene, v.evidence,
                                        v.noise.treatment, s.likelihood, saved, say)
        saved.unlink(missing_ok=True)
        timing["evidence_s"] = time.perf_counter() - t
    t = time.perf_counter()
    o = v.output
    tree = inference_tree(post, rom, data, noise=v.noise.treatment, unit=scene.unit,
                          unit_name=scene.config.scene.length_unit,
                          draws=o.draws, prior_draws=o.prior_draws,
                          seed=s.seed, attrs={
                              "scene": scene.name, "scene_digest": scene.digest(),
                              "plan": plan.name, "bayesart_version": __version__,
                              "reduced_operator": f"basis {rom.size}, {rom.n_terms} affine "
                                                  f"terms, {rep.get('cache_file')}"})
    with atomic_path(out / "posterior.nc", suffix=".nc") as tmp:
        tree.to_netcdf(tmp, engine="h5netcdf")
    timing["posterior_file_s"] = time.perf_counter() - t
    fit = predictive_check(tree).as_dict() if o.draws else None
    if fit:
        say(f"predictive check: {fit['message']}")
    # --- where the wall is stiff, and how well the model fits -------------------------------
    t = time.perf_counter()
    write_stiffness_vtu(out / "stiffness.vtu", given_scene, post,
                        threshold=o.stiff_threshold)
    mean = [post.mean[p] for p in plan.parameters]
    write_residuals_vtp(out / "points.vtp", data.observed,
                        data.observed.predicted(rom.predict(mean)), bound_noise, scene.unit)
    series = []
    if o.displacement_series:
        tile = rom.at(mean) if isinstance(rom, TiledOperator) else rom  # the fields' basis
        pvd = write_displacement_series(out, tile, mean)
        series = [pvd.name] + [f"displacement_{j:03d}.vtu" for j in range(len(rom.times))]
    figures = run_figures(out, given_scene, post, tree, threshold=o.stiff_threshold)
    timing["fields_and_figures_s"] = time.perf_counter() - t
    marks = {m.upper().replace("LS-", "LS "): e["value"] for m, e in estimates.items()}
    plots = post.plot(out, marks=marks, crlb=crb.crlb if crb.identifiable else None,
                      center=np.array([at[p] for p in plan.parameters]),
                      unit_name=scene.config.scene.length_unit) + figures
    timing["total_s"] = time.perf_counter() - start
    inside = None if truth is None else {
        p: {"hdi": hdi[p][0] <= truth[p] <= hdi[p][1], "eti": eti[p][0] <= truth[p] <= eti[p][1]}
        for p in plan.parameters}
    summary = {
        "scene": scene.name, "scene_values": given_scene.to_toml_dict(),
        "plan": plan.as_dict(), "truth": truth,
        "parameters": list(plan.parameters),
        "noise": data.noise, "snr_db": data.snr_db, "n_entries": data.n_entries,
        "data": {"source": d.source, "file": d.file, "counts": data.counts,
                 "times": [float(x) for x in data.observed.times],
                 "points": {m: len(getattr(data.observed, f"{m}_points")) for m in
                            ("displacement", "velocity")}},
        "estimates": estimates,
        "credible_intervals": {p: {"hdi95": list(hdi[p]), "eti95": list(eti[p])}
                               for p in post.names},
        "truth_inside_95": inside,
        "posterior_mean": post.mean, "posterior_sd": post.sd, "map": post.map,
        "crlb": crlb, "identification": ident.as_dict(),
        "modes": [m.as_dict() for m in modes], "diagnostics": diag, "laplace": lap,
        "sampler": post.run,
        "predictive_check": fit, "model_error": model_error, "evidence": evidence,
        "reduced_operator": {"basis_size": rom.size, "affine_terms": rom.n_terms,
                             "training_bound": rep.get("training_bound"),
                             "offline_build_s": rep.get("offline_build_s"),
                             "output_maps_s": rep.get("output_maps_s"),
                             "new_point_set": bool(rep.get("new_point_set")),
                             "cache_file": rep.get("cache_file"),
                             "outputs_file": rep.get("outputs_file"),
                             "tiles": rep.get("splits"), "basis_sizes": rep.get("basis_sizes")},
        "timing": timing,
        "files": sorted(["summary.json", "report.md", data_file.name, "chain.h5", "posterior.nc",
                         "stiffness.vtu", "points.vtp", *series]
                        + [p.name for p in plots]),
    }
    write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "report.md", run_report(summary).encode())
    say(f"wrote {out / 'summary.json'}; report: {out / 'report.md'}")
    return summary
