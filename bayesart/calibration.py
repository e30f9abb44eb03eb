"""Calibration under misspecification: ``bayesart run SCENE inference/calibration.toml``.

Simulation-based calibration whose data come from a reference model, not from the
model that inverts them: for each SNR of ``calibration.snr_db``, ``datasets`` truths
are drawn from the priors, their data are the reference's predictions (the finer
scene's reduced operator: every element size times 0.75) plus noise, and each
dataset's grid posterior (:func:`~bayesart.posterior.grid.grid_posterior`) is
computed under each error model of ``calibration.error_models``:

- ``"none"``: the plain likelihood, which takes the model for the truth;
- ``"approximation"``: Kaipio and Somersalo's approximation error (a constant mean
  and covariance of the discrepancy over prior draws, :mod:`bayesart.likelihood`);
- ``"conditional"``: its conditional version, whose mean follows the model's own
  predictions.

The error models come from the plan's ``[likelihood]`` section (``reference``,
``draws``, ``energy``, ``seed``). Each dataset gives the truth's posterior
distribution function F per parameter (uniform over datasets when the posterior is
calibrated) and whether each equal-tailed interval of ``probabilities`` holds it.

With ``calibration.likelihood = "interpolated"`` each grid uses the misfit's checked
interpolant where its check passes (as the sampler does), the exact misfit elsewhere; each
row records which.

Written in ``out``: ``calibration.json`` (what the run is; checked on resume),
``parts/snr_<i>_<k>.json`` (each chunk of ``CHUNK`` datasets as it finishes, atomically, so
``--resume`` skips it), ``calibration.csv`` (one row per dataset and error model), ``summary.json``
(coverage with its binomial sd, rank p-values, timings), ``report.md`` and
``coverage.png`` (coverage against SNR).
"""

from __future__ import annotations

import json
import logging
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .cache import atomic_write_bytes
from .estimation.reference import finer_operator, scene_model_error
from .io import write_json
from .measure.dataset import Dataset, add_noise, noise_variances
from .operators.protocol import ForwardOperator
from .outputs import csv_text, prepare_output, run_identity
from .plan import Plan
from .posterior.calibration import rank_pvalue, sampled_rank, truth_rank
from .posterior.grid import grid_posterior
from .posterior.sampler import sample_posterior
from .reduced import ReducedOperator, TiledOperator, describe, reduced_operator
from .reports.calibration import calibration_figure, calibration_report
from .scene import Scene

__all__ = ["CALIBRATION_VERSION", "run_calibration"]

log = logging.getLogger(__name__)

CALIBRATION_VERSION = "1"
TOLERANCE = 0.05  # coverage within the interval's probability +- this is calibrated
RANK_P = 0.01  # a rank p-value above this: uniform ranks
CHUNK = 20  # datasets per part file (the unit of --resume)


def run_calibration(scene: Scene, plan: Plan, out: str | Path, resume: bool = False,
                    say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run a calibration plan (see the module notes) and return its summary."""
    say = say or log.info
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    v, c = plan.config, plan.config.calibration
    prepare_output(out, out / "parts", run_identity(scene, plan, "calibration",
                                                    CALIBRATION_VERSION), resume, "calibration")
    names, priors = plan.parameters, plan.priors.ordered(plan.parameters)
    timing: dict[str, float] = {}
    t = time.perf_counter()
    rom = reduced_operator(scene, parameters=names, box=priors.box(), **plan.reduced,
                           progress=lambda s: say(f"  {s}"))
    timing["reduced_operator_s"] = time.perf_counter() - t
    say(f"reduced operator: {describe(rom)} [{timing['reduced_operator_s']:.1f} s]")
    t = time.perf_counter()
    finer = None
    if c.source == "finer-reduced" or (v.likelihood.reference == "finer-reduced"
                                       and set(c.error_models) != {"none"}):
        finer = finer_operator(scene, names, priors, v.reduced.tol, say)
        say(f"finer reduced operator: basis {finer.size} [{time.perf_counter() - t:.1f} s]")
    timing["reference_s"] = time.perf_counter() - t
    source = finer if c.source == "finer-reduced" else rom
    errors, error_info = {}, {}
    le = v.likelihood
    for kind in c.error_models:
        if kind == "none":
            errors[kind] = None
            continue
        err = scene_model_error(scene, rom, priors, le.draws, le.seed, le.energy,
                                le.reference, say=say, tol=v.reduced.tol,
                                conditional=kind == "conditional", finer=finer)
        errors[kind], error_info[kind] = err, err.summary()
        say(f"error model {kind!r}: rank {error_info[kind]['rank']}, features "
            f"{error_info[kind]['features']} [{err.seconds:.1f} s]")
    rows = []
    for j, snr in enumerate(c.snr_db):
        t0, before = time.perf_counter(), 0
        for k, first in enumerate(range(0, c.datasets, CHUNK)):
            part = out / "parts" / f"snr_{j}_{k}.json"
            if resume and part.exists():
                chunk = json.loads(part.read_text())["rows"]
                before += len(chunk)
            else:
                chunk = _datasets(rom, source, errors, priors, snr, j,
                                  range(first, min(first + CHUNK, c.datasets)), c, v.sampler)
                write_json(part, {"snr_db": float(snr), "rows": chunk})
            rows += chunk
        say(f"SNR {snr:g} dB: {c.datasets} datasets x {len(errors)} error models"
            + (f" ({before} rows done before)" if before else "")
            + f" [{time.perf_counter() - t0:.0f} s]")
    summary = _summary(plan, rows, error_info, timing, time.perf_counter() - start, rom, finer)
    columns = ["snr_db", "error_model", "dataset", "seconds", "likelihood",
               *(["steps", "converged", "r_hat_max"] if c.posterior == "sampler" else []),
               *[f"{p}_{k}" for p in names for k in ("truth", "rank")],
               *[f"{p}_covered_{q:g}" for p in names for q in c.probabilities]]
    atomic_write_bytes(out / "calibration.csv", csv_text(rows, columns).encode())
    write_json(out / "summary.json", summary)
    calibration_figure(summary, out / "coverage.png")
    atomic_write_bytes(out / "report.md", calibration_report(summary).encode())
    say(f"calibration: {summary['verdict']} [{summary['wall_time_s']:.0f} s]")
    return summary


def _datasets(rom: ReducedOperator | TiledOperator, source: ForwardOperator, errors: dict, priors,
              snr: float, j: int, which: range, c: Any, sampler: Any) -> list[dict]:
    """The rows of datasets ``which`` of SNR number ``j`` under every error model."""
    rows = []
    names = tuple(rom.parameters)
    for i in which:
        rng = np.random.default_rng([c.seed, j, i])
        truth = priors.sample(rng, 1)[0]
        clean = source.predict(truth)
        noise = noise_variances(clean, {"displacement": snr, "velocity": snr})
        y = add_noise(clean, noise, rng)
        for kind, err in errors.items():
            t = time.perf_counter()
            data = Dataset(y, noise, model_error=err)
            if c.posterior == "grid":
                with warnings.catch_warnings():  # an interpolant that fails its check: the row
                    warnings.filterwarnings("ignore", "the misfit's interpolant is not used")
                    g = grid_posterior(rom, data, priors, n=c.cells, likelihood=c.likelihood)
                F, hit = truth_rank(g, truth, c.probabilities)
                extra: dict[str, Any] = {"likelihood": g.likelihood}
            else:
                F, hit, extra = _sampled(rom, data, priors, truth, c.probabilities, sampler,
                                         seed=i)
            row: dict[str, Any] = {"snr_db": float(snr), "error_model": kind, "dataset": i,
                                   "seconds": time.perf_counter() - t, **extra}
            for k, p in enumerate(names):
                row[f"{p}_truth"], row[f"{p}_rank"] = float(truth[k]), float(F[k])
                for a, q in enumerate(c.probabilities):
                    row[f"{p}_covered_{q:g}"] = bool(hit[a, k])
            rows.append(row)
    return rows


def _sampled(rom: ReducedOperator | TiledOperator, data: Dataset, priors, truth: np.ndarray, probs,
             s: Any, seed: int) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The truth's rank and coverage in an emcee posterior run with the plan's [sampler]."""
    with warnings.catch_warnings():  # a chain that stops at max_steps: the row says so
        warnings.filterwarnings("ignore", "the chain did not converge")
        post = sample_posterior(rom, data, priors, noise="known", n_walkers=s.walkers,
                                max_steps=s.max_steps, check_every=s.check_every,
                                tau_multiple=s.tau_multiple, burn_in_tau=s.burn_in_tau,
                                seed=seed, ball=s.ball, likelihood=s.likelihood,
                                coordinates=s.coordinates, moves=s.moves)
    k = len(rom.parameters)
    F, hit = sampled_rank(post.draws[:, :k], truth, probs)
    r_hat = post.diagnostics(warn=False)["r_hat"]
    return F, hit, {"likelihood": post.run["likelihood"]["method"],
                    "steps": int(post.run["steps"]), "converged": post.run["stopping"] == "converged",
                    "r_hat_max": float(np.nanmax(list(r_hat.values())))}


def _summary(plan: Plan, rows: list[dict], error_info: dict, timing: dict, wall: float,
             rom: ReducedOperator | TiledOperator, finer: ReducedOperator | None
             ) -> dict[str, Any]:
    """Coverage per SNR, error model, parameter and probability, with binomial sds and verdicts."""
    c = plan.config.calibration
    names = plan.parameters
    cells = []
    for snr in c.snr_db:
        for kind in c.error_models:
            sel = [r for r in rows if r["snr_db"] == float(snr) and r["error_model"] == kind]
            n = len(sel)
            ranks = np.array([[r[f"{p}_rank"] for p in names] for r in sel])
            pv = rank_pvalue(ranks) if n else np.full(len(names), math.nan)
            for k, p in enumerate(names):
                for q in c.probabilities:
                    cov = float(np.mean([r[f"{p}_covered_{q:g}"] for r in sel])) if n else math.nan
                    cells.append({"snr_db": float(snr), "error_model": kind, "parameter": p,
                                  "probability": q, "coverage": cov, "datasets": n,
                                  "binomial_sd": math.sqrt(q * (1 - q) / n) if n else math.nan,
                                  "calibrated": bool(abs(cov - q) <= TOLERANCE),
                                  "rank_pvalue": float(pv[k]),
                                  "interpolated": sum(r.get("likelihood") == "interpolated"
                                                      for r in sel),
                                  "seconds_median": float(np.median(
                                      [r["seconds"] for r in sel])) if n else math.nan,
                                  **({"converged": sum(r["converged"] for r in sel),
                                      "r_hat_max": max(r["r_hat_max"] for r in sel)}
                                     if c.posterior == "sampler" and n else {})})
    # data from the model itself (simulation-based calibration): every posterior, the plain
    # one too, is exact, so its coverage and its ranks are judged; data from another model:
    # the error models' coverage (their ranks are uniform only as far as the error model is
    # the truth)
    same = c.source == "same"
    judged = [x for x in cells if x["error_model"] != "none" or same]
    misfit = [x for x in judged if not x["calibrated"]]
    ranks = [x for x in judged if same and not x["rank_pvalue"] > RANK_P]
    verdict = ("every judged coverage within ±5 % of its probability at every SNR"
               if not misfit else
               f"{len(misfit)} of {len(judged)} judged coverages outside ±5 % (e.g. "
               f"{misfit[0]['error_model']}, {misfit[0]['parameter']}, "
               f"{misfit[0]['snr_db']:g} dB: {misfit[0]['coverage']:.3f} for "
               f"{misfit[0]['probability']:g})")
    if same:
        verdict += ("; every rank p-value above " if not ranks else
                    f"; {len({(x['snr_db'], x['error_model'], x['parameter']) for x in ranks})} "
                    "rank p-values at or below ") + f"{RANK_P:g}"
    return {"plan": plan.as_dict(), "parameters": list(names), "coverage": cells,
            "verdict": verdict, "calibrated": not misfit and not ranks,
            "tolerance": TOLERANCE, "rank_p": RANK_P, "error_models": error_info,
            "source": (f"the finer reduced operator (basis {finer.size})"
                       if c.source == "finer-reduced" else "the model itself"),
            "reduced_operator": {"basis_size": rom.size,
                                 **({"tiles": rom.report["splits"],
                                     "basis_sizes": rom.report["basis_sizes"]}
                                    if isinstance(rom, TiledOperator) else {})},
            "timing": timing, "wall_time_s": wall,
            "files": ["calibration.csv", "coverage.png", "parts/", "report.md", "summary.json"]}
