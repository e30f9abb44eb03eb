"""Monte-Carlo studies: every estimator's error over a sweep, against the Cramér-Rao bound.

A study plan (``plan.kind = "study"``) sweeps one quantity (an SNR, or a
number of velocity or displacement points) and at each swept value draws
``study.trials`` noisy datasets from one noise-free prediction of the truth
(by default a finer full-order model than the one that inverts). Each trial
runs every estimator of the plan (and the posterior mean when asked) on the
reduced operator. A trial is a pure function of the study seed, the sweep
index and the trial number, so trials can run anywhere, in any order.

Trials run on dask.distributed: a ``LocalCluster`` sized to the machine by
default, an existing cluster given by its scheduler address, or in this
process (``workers = 0``). Each finished trial is written at once to
``out/trials/``; with ``resume`` the written trials are kept and only the
others run, so a killed study loses nothing and ends with the same table as an
uninterrupted one. A study writes, in ``out``:

- ``study.json``: what the study is (checked on resume);
- ``trials/``: one JSON file per finished trial;
- ``trials.csv``: the tidy table of all trials (one row per trial and estimator);
- ``summary.json``: per swept value and estimator, bias, relative MSE,
  MSE / CRLB, convergence and run time; the Cramér-Rao bound; the findings;
- ``mse.png``, ``efficiency.png``, ``fit.png`` and ``report.md``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .cache import atomic_write_bytes
from .estimation import cramer_rao, performance
from .estimation.data import noise_free
from .estimation.reference import plan_model_error
from .io import write_json
from .measure.dataset import noise_variances
from .measure.observation import Observation
from .outputs import csv_text, prepare_output, read_table, run_identity
from .plan import Plan
from .reduced import ReducedOperator
from .reports.study import study_findings, study_plots, study_report
from .scene import Scene
from .trials import POSTERIOR_MEAN, StudyPoint, TrialSpec, run_trial

__all__ = ["POSTERIOR_MEAN", "StudyPoint", "TrialSpec", "read_table", "run_study", "run_trial"]

log = logging.getLogger(__name__)

SNR_SWEEPS = {"snr_db_velocity": ("velocity",), "snr_db_displacement": ("displacement",),
              "snr_db": ("velocity", "displacement")}
TIMING_COLUMNS = ("wall_time_s",)  # the columns that differ between two runs of one study
STUDY_VERSION = "1"


def _points(scene: Scene, plan: Plan, rom: ReducedOperator, clean) -> list[StudyPoint]:
    """The study points of the sweep (noise levels, or subsets of the points)."""
    st, d = plan.config.study, plan.config.data
    m = scene.config.measurements
    snr = {"displacement": m.snr_db_displacement, "velocity": m.snr_db_velocity}
    snr.update({k: getattr(d, f"snr_db_{k}") for k in snr
                if getattr(d, f"snr_db_{k}") is not None})
    sweep = st.sweep
    out = []
    order = {k: np.random.default_rng([st.seed, 7, i]).permutation(n) for i, (k, n) in
             enumerate((("displacement", rom.n_displacement), ("velocity", rom.n_velocity)))}
    for i, value in enumerate(st.values):
        s = dict(snr)
        keep: dict[str, np.ndarray | None] = {"displacement": None, "velocity": None}
        size = None
        if sweep in SNR_SWEEPS:
            s.update({k: float(value) for k in SNR_SWEEPS[sweep]})
            c = clean
        elif sweep == "basis_size":  # a value >= the basis size is the whole operator
            size, c = min(int(value), rom.size), clean
        else:  # nested random subsets of the scene's points: the same design grows
            k = sweep.removesuffix("_points")
            keep[k] = np.sort(order[k][:int(value)])
            c = clean.subset(keep["displacement"], keep["velocity"])
        # fidelities are compared on the same noise draws (common random numbers)
        out.append(StudyPoint(i, float(value), c, noise_variances(c, s), s,
                              keep["displacement"], keep["velocity"], size,
                              0 if sweep == "basis_size" else None))
    return out


def _check_sweep(scene: Scene, plan: Plan) -> None:
    """Refuse a sweep the scene cannot give, before any expensive work."""
    st = plan.config.study
    if st.sweep.endswith("_points"):
        key = f"measurements.{st.sweep}"
        n = getattr(scene.config.measurements, st.sweep)
        if not isinstance(n, int | np.integer):
            raise ValueError(f"a `{st.sweep}` sweep takes subsets of the scene's random points; "
                             f"scene key `{key}` must be a number, but got {n!r}")
        if max(st.values) > n:
            raise ValueError(f"plan key `study.values` asks for up to {max(st.values)} "
                             f"points, but scene key `{key}` gives {n}; raise it (e.g. --set "
                             f"{key}={max(st.values)})")


def _trial_path(folder: Path, index: int, trial: int) -> Path:
    return folder / f"p{index:03d}-t{trial:05d}.json"


def _done(folder: Path, n_points: int, trials: int) -> dict[tuple[int, int], list[dict]]:
    """Finished trials on disk (a file that does not parse is not finished)."""
    out = {}
    for i in range(n_points):
        for k in range(trials):
            path = _trial_path(folder, i, k)
            if path.exists():
                try:
                    out[(i, k)] = json.loads(path.read_text())["rows"]
                except (ValueError, KeyError):
                    path.unlink()
    return out


def _executor(scheduler: str | None, workers: int | None):
    """A dask client (and the cluster it owns), or None to run in this process."""
    if scheduler is None and workers == 0:
        return None, None
    from distributed import Client, LocalCluster

    if scheduler is not None:
        return Client(scheduler), None
    n = workers or os.cpu_count() or 1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None,
                           env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                                "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"})
    return Client(cluster), cluster


def _run_trials(rom: ReducedOperator, points: list[StudyPoint], todo: list[tuple[int, int]],
                spec: TrialSpec,
                folder: Path, scheduler: str | None, workers: int | None,
                progress: bool) -> Iterable[tuple[tuple[int, int], list[dict]]]:
    """Run the trials ``todo``; yield each one as it finishes (written to disk first)."""
    from tqdm.auto import tqdm

    bar = tqdm(total=len(todo), desc="trials", unit="trial", disable=not progress)

    def finished(key, rows):
        write_json(_trial_path(folder, *key), {"rows": rows})
        bar.update()
        return key, rows

    client, cluster = _executor(scheduler, workers)
    try:
        if client is None:
            for i, k in todo:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    yield finished((i, k), run_trial(rom, points[i], k, spec))
            return
        from distributed import as_completed

        # everything the trials share is sent once, not with each task (an error model's
        # draws are tens of MB: a copy per task filled the memory)
        rom_f = client.scatter(rom, broadcast=True)
        point_f = [client.scatter(p, broadcast=True) for p in points]
        spec_f = client.scatter(spec, broadcast=True)
        futures = {client.submit(run_trial, rom_f, point_f[i], k, spec_f, pure=False): (i, k)
                   for i, k in todo}
        for fut in as_completed(futures):
            yield finished(futures[fut], fut.result())
    finally:
        bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


def run_study(scene: Scene, plan: Plan, out: str | Path, resume: bool = False,
              scheduler: str | None = None, workers: int | None = None,
              say: Callable[[str], None] | None = None,
              progress: bool | None = None) -> dict[str, Any]:
    """Run a study plan on ``scene`` and write its results to ``out`` (see the module notes).

    Parameters
    ----------
    scene : Scene
    plan : Plan
        ``plan.kind = "study"``.
    out : path
        Output folder.
    resume : bool
        Keep the trials already written in ``out`` (of the same study) and run the rest.
    scheduler : str, optional
        Address of a running dask scheduler.
    workers : int, optional
        Workers of the ``LocalCluster`` (default: one per core); 0 runs the
        trials in this process.
    say : callable, optional
        Where progress lines go (default: this module's logger, at INFO).
    progress : bool, optional
        Show a progress bar over trials (default: when stderr is a terminal).

    Returns
    -------
    dict
        The content of ``summary.json``.
    """
    say = say or log.info
    progress = sys.stderr.isatty() if progress is None else progress
    if plan.config.plan.kind != "study":
        raise ValueError(f"`plan` must be a study plan (plan.kind = 'study'), but its kind is "
                         f"{plan.config.plan.kind!r}")
    if workers is not None and (not isinstance(workers, int) or workers < 0):
        raise ValueError(f"`workers` must be an integer >= 0, but got {workers!r}")
    _check_sweep(scene, plan)
    start = time.perf_counter()
    out = Path(out)
    folder = out / "trials"
    prepare_output(out, folder, run_identity(scene, plan, "study", STUDY_VERSION), resume,
                   "study")
    v, st = plan.config, plan.config.study
    box = plan.priors.box()
    t = time.perf_counter()
    rom = ReducedOperator.build(scene, parameters=plan.parameters, box=box, **plan.reduced,
                                progress=lambda s: say(f"  {s}"))
    timing = {"reduced_operator_s": time.perf_counter() - t}
    say(f"reduced operator: basis {rom.size}, {rom.n_terms} affine terms "
        f"[{timing['reduced_operator_s']:.1f} s]")
    t = time.perf_counter()
    source = v.data.source
    clean, truth_all = noise_free(scene, source=source,
                                  operator=rom if source == "same" else None)
    truth = {p: truth_all[p] for p in plan.parameters}
    timing["data_s"] = time.perf_counter() - t
    points = _points(scene, plan, rom, clean)
    theta = [truth[p] for p in plan.parameters]
    err, model_error = plan_model_error(scene, rom, v, plan.priors, say)
    # the bound of the data, by the full reduced operator (a truncated one is what is tested);
    # with an error model, that of the error-inclusive model
    bounds = [_bound(rom, p, theta, err) for p in points]
    fidelity = _fidelity(rom, points, plan) if st.sweep == "basis_size" else None
    methods = list(v.estimators.methods) + ([POSTERIOR_MEAN] if st.posterior_mean
                                                  else [])
    spec = TrialSpec(seed=st.seed, methods=tuple(v.estimators.methods), box=box,
                     grid=v.estimators.grid, truth=truth, priors=plan.priors,
                     parameters=tuple(plan.parameters), noise_treatment=v.noise.treatment,
                     posterior_mean=st.posterior_mean, posterior_steps=st.posterior_steps,
                     posterior_walkers=st.posterior_walkers,
                     tau_multiple=v.sampler.tau_multiple,
                     likelihood=v.sampler.likelihood, model_error=err)
    done = _done(folder, len(points), st.trials) if resume else {}
    todo = [(i, k) for i in range(len(points)) for k in range(st.trials) if (i, k) not in done]
    say(f"study {plan.name}: {st.sweep} over {list(st.values)}, {st.trials} trials each, "
        f"estimators {', '.join(methods)}; {len(done)} trials on disk, {len(todo)} to run "
        + ("in this process" if workers == 0 and scheduler is None else
           f"on {scheduler or 'a LocalCluster'}"))
    t = time.perf_counter()
    for key, rows in _run_trials(rom, points, todo, spec, folder, scheduler, workers, progress):
        done[key] = rows
    timing["trials_s"] = time.perf_counter() - t
    rows = [r for key in sorted(done) for r in done[key]]
    columns = _columns(plan.parameters, rows)
    atomic_write_bytes(out / "trials.csv", csv_text(rows, columns).encode())
    summary = _summarize(scene, plan, points, bounds, rows, truth, methods)
    if fidelity is not None:
        for entry, f in zip(summary["points"], fidelity, strict=True):
            entry["forward"] = f
    summary["n_trials_run"] = len(todo)
    summary["model_error"] = model_error
    timing["total_s"] = time.perf_counter() - start
    summary["timing"] = timing
    summary["reduced_operator"] = {"basis_size": rom.size, "affine_terms": rom.n_terms,
                                   "training_bound": rom.report.get("training_bound")}
    plots = study_plots(summary, out)
    summary["files"] = sorted(["study.json", "trials.csv", "summary.json", "report.md"]
                              + [p.name for p in plots])
    write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "report.md", study_report(summary).encode())
    for line in summary["findings"]:
        say(line)
    say(f"wrote {out / 'summary.json'}; report: {out / 'report.md'}")
    return summary


def _bound(rom: ReducedOperator, p: StudyPoint, theta, err):
    op = dataclasses.replace(p, basis_size=None).operator(rom)
    if err is None:
        return cramer_rao(op, theta, p.noise)
    obs = Observation.entries(p.clean)
    return cramer_rao(op, theta, p.noise, observation=obs,
                      error=p.model_error(rom, err).on(obs, p.noise))


def _fidelity(rom: ReducedOperator, points: list[StudyPoint], plan: Plan, n_theta: int = 20,
              seed: int = 0) -> list[dict[str, float]]:
    """Forward error and time per prediction of each truncated reduced operator.

    The error is the largest relative error of each modality over ``n_theta``
    prior draws against the full reduced operator, which is itself certified
    to its training bound against the full-order model.
    """
    import timeit

    thetas = plan.priors.sample(np.random.default_rng(seed), n_theta)
    full = [rom.predict(t) for t in thetas]
    out = []
    for p in points:
        op = p.operator(rom)
        err = {}
        for k in ("displacement", "velocity"):
            e = [float(np.linalg.norm(getattr(op.predict(t), k) - getattr(f, k))
                       / np.linalg.norm(getattr(f, k)))
                 for t, f in zip(thetas, full, strict=True) if getattr(f, k).size]
            err[k] = max(e) if e else 0.0
        per = float(np.median(timeit.repeat(lambda op=op: op.predict(thetas[0]), number=50,
                                            repeat=5))) / 50
        out.append({"basis_size": op.size, "max_relative_error": max(err.values()),
                    "max_relative_error_displacement": err["displacement"],
                    "max_relative_error_velocity": err["velocity"], "predict_s": per})
    return out


# --- the table -----------------------------------------------------------------------------
def _columns(parameters, rows) -> list[str]:
    base = ["index", "value", "trial", "method", *parameters, "success", "evaluations",
            "wall_time_s", "fit", "noise_displacement", "noise_velocity"]
    extra = sorted({k for r in rows for k in r} - set(base))
    return base + extra


# --- what the trials say -------------------------------------------------------------------
def _summarize(scene, plan, points, bounds, rows, truth, methods) -> dict[str, Any]:

    ps = list(plan.parameters)
    t = np.array([truth[p] for p in ps])
    sweep = []
    for p, crb in zip(points, bounds, strict=True):
        entry = {"value": p.value, "snr_db": p.snr_db, "noise": p.noise,
                 "n_points": {"displacement": len(p.clean.displacement_points),
                              "velocity": len(p.clean.velocity_points)},
                 "crlb": {"identifiable": crb.identifiable, "message": crb.message,
                          "variance": (dict(zip(ps, np.diag(crb.crlb).tolist(), strict=True))
                                       if crb.identifiable else None),
                          "relative": (dict(zip(ps, (np.diag(crb.crlb) / t**2).tolist(),
                                                strict=True)) if crb.identifiable else None)},
                 "fit_at_truth": _expected_fit(p), "methods": {}}
        for m in methods:
            rs = [r for r in rows if r["index"] == p.index and r["method"] == m]
            if not rs:
                continue
            E = np.array([[r[q] for q in ps] for r in rs], dtype=float)
            perf = performance(E, t, np.diag(crb.crlb) if crb.identifiable else None)
            entry["methods"][m] = {
                "trials": len(rs),
                "converged": float(np.mean([r["success"] for r in rs])),
                "bias": dict(zip(ps, perf.bias.tolist(), strict=True)),
                "relative_mse": dict(zip(ps, perf.relative_mse.tolist(), strict=True)),
                "relative_mse_se": dict(zip(ps, (perf.mse_standard_error / t**2).tolist(),
                                            strict=True)),
                "lumped_relative_mse": perf.lumped_relative_mse,
                "mse_over_crlb": (dict(zip(ps, perf.efficiency.tolist(), strict=True))
                                  if perf.efficiency is not None else None),
                "bias_in_crlb_sd": (dict(zip(ps, perf.bias_in_sd.tolist(), strict=True))
                                    if perf.bias_in_sd is not None else None),
                "fit": float(np.mean([r["fit"] for r in rs])),
                "median_wall_time_s": float(np.median([r["wall_time_s"] for r in rs])),
                "median_evaluations": float(np.median([r["evaluations"] for r in rs])),
            }
        sweep.append(entry)
    st = plan.config.study
    summary = {"scene": scene.name, "plan": plan.as_dict(), "truth": truth,
               "sweep": {"what": st.sweep, "values": st.values, "trials": st.trials},
               "methods": methods, "points": sweep}
    summary["findings"] = study_findings(summary)
    return summary


def _expected_fit(p: StudyPoint) -> float:
    """Mean of the goodness of fit (eq. 5.6) at the truth: the noise floor of the fit."""
    nu, nv = len(p.clean.displacement_points), len(p.clean.velocity_points)
    return 3 * (nu * p.noise["displacement"] + nv * p.noise["velocity"]) / max(nu + nv, 1)
