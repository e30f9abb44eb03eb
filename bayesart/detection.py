"""Detection plans: how well the evidence tells a stiff spot from a healthy wall.

At each SNR, ``detection.datasets`` healthy walls (G_s = G_0) and as many spots (truths
drawn from the priors) are simulated, from the model itself or from the finer scene's
reduced operator. Each dataset's log Bayes factor of the one-spot model against the
healthy wall (:mod:`bayesart.evidence`) is computed with the dense grid's log evidence.
The ROC curve plots, over every threshold on log B, the share of spots detected against
the share of healthy walls called stiff; its area (AUC) is the probability that a
spot's dataset has the larger log B of a random (spot, healthy) pair, with the
standard error of Hanley and McNeil (1982).

Outputs: ``detection.csv`` (one row per dataset), ``parts/`` (20 datasets at a time;
``--resume`` keeps them), ``summary.json``, ``roc.png`` and ``report.md``.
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
from .estimation.reference import finer_operator
from .evidence import check_healthy_in_prior, healthy_evidence, healthy_theta
from .io import write_json
from .measure.dataset import Dataset, add_noise, noise_variances
from .operators.protocol import ForwardOperator
from .outputs import csv_text, prepare_output, run_identity
from .plan import Plan
from .posterior import LogPosterior, Priors, grid_posterior
from .reduced import ReducedOperator
from .reports.figures import figure, save_png
from .reports.markdown import markdown_table
from .scene import Scene

__all__ = ["DETECTION_VERSION", "roc_auc", "run_detection"]

log = logging.getLogger(__name__)

DETECTION_VERSION = "1"
CHUNK = 20  # datasets per part file (the unit of --resume)
CLASSES = ("healthy", "spot")


def roc_auc(spot: np.ndarray, healthy: np.ndarray) -> tuple[float, float]:
    """Area under the ROC curve of scores (ties count one half), and its standard error.

    The standard error is Hanley and McNeil's, from the AUC and the two class sizes.
    """
    spot, healthy = np.asarray(spot, dtype=float), np.asarray(healthy, dtype=float)
    if len(spot) < 1 or len(healthy) < 1:
        raise ValueError("`spot` and `healthy` must hold a score each at least")
    a = float(np.mean(spot[:, None] > healthy[None, :])
              + 0.5 * np.mean(spot[:, None] == healthy[None, :]))
    n1, n0 = len(spot), len(healthy)
    q1, q2 = a / (2 - a), 2 * a * a / (1 + a)
    var = (a * (1 - a) + (n1 - 1) * (q1 - a * a) + (n0 - 1) * (q2 - a * a)) / (n1 * n0)
    return a, math.sqrt(max(var, 0.0))


def run_detection(scene: Scene, plan: Plan, out: str | Path, resume: bool = False,
                  say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run a detection plan (see the module notes) and return its summary."""
    say = say or log.info
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    v, c = plan.config, plan.config.detection
    names, priors = plan.parameters, plan.priors.ordered(plan.parameters)
    check_healthy_in_prior(scene, priors)
    prepare_output(out, out / "parts", run_identity(scene, plan, "detection",
                                                    DETECTION_VERSION), resume, "detection")
    t = time.perf_counter()
    rom = ReducedOperator.build(scene, parameters=names, box=priors.box(), **plan.reduced,
                                progress=lambda s: say(f"  {s}"))
    say(f"reduced operator: basis {rom.size} [{time.perf_counter() - t:.1f} s]")
    source: ForwardOperator = rom
    if c.source == "finer-reduced":
        source = finer_operator(scene, names, priors, v.reduced.tol, say)
    theta_h = healthy_theta(scene, priors, names)[0]
    rows = []
    for j, snr in enumerate(c.snr_db):
        t0 = time.perf_counter()
        for ci, label in enumerate(CLASSES):
            for k, first in enumerate(range(0, c.datasets, CHUNK)):
                part = out / "parts" / f"snr_{j}_{label}_{k}.json"
                if resume and part.exists():
                    chunk = json.loads(part.read_text())["rows"]
                else:
                    which = range(first, min(first + CHUNK, c.datasets))
                    chunk = [_dataset(rom, source, priors, theta_h, snr, j, ci, i, c)
                             for i in which]
                    write_json(part, {"snr_db": float(snr), "rows": chunk})
                rows += chunk
        b = _scores(rows, snr)
        auc, _ = roc_auc(b["spot"], b["healthy"])
        say(f"SNR {snr:g} dB: {c.datasets} healthy and {c.datasets} spot datasets, "
            f"AUC {auc:.3f} [{time.perf_counter() - t0:.0f} s]")
    summary = _summary(plan, rows, rom, time.perf_counter() - start)
    columns = ["snr_db", "class", "dataset", *[f"{p}_truth" for p in names], "log_bayes_factor",
               "log_evidence_spot", "log_evidence_healthy", "likelihood", "seconds"]
    atomic_write_bytes(out / "detection.csv", csv_text(rows, columns).encode())
    write_json(out / "summary.json", summary)
    _figure(summary, rows, out / "roc.png")
    atomic_write_bytes(out / "report.md", _report(summary).encode())
    say("detection: " + ", ".join(f"{r['snr_db']:g} dB AUC {r['auc']:.3f}"
                                  for r in summary["per_snr"]))
    return summary


def _scores(rows: list[dict], snr: float) -> dict[str, np.ndarray]:
    """The log Bayes factors of each class at one SNR."""
    return {lab: np.array([r["log_bayes_factor"] for r in rows
                           if r["snr_db"] == snr and r["class"] == lab]) for lab in CLASSES}


def _dataset(rom: ReducedOperator, source: ForwardOperator, priors: Priors,
             theta_h: np.ndarray, snr: float, j: int, ci: int, i: int, c: Any) -> dict:
    """One dataset's row: its truth and the evidences of both models."""
    t = time.perf_counter()
    rng = np.random.default_rng([c.seed, j, ci, i])
    truth = theta_h if CLASSES[ci] == "healthy" else priors.sample(rng, 1)[0]
    clean = source.predict(truth)
    noise = noise_variances(clean, {"displacement": snr, "velocity": snr})
    data = Dataset(add_noise(clean, noise, rng), noise)
    with warnings.catch_warnings():  # an interpolant that fails its check: the row says so
        warnings.filterwarnings("ignore", "the misfit's interpolant is not used")
        grid = grid_posterior(rom, data, priors, n=c.cells, likelihood=c.likelihood)
    healthy = healthy_evidence(LogPosterior(rom, data, priors), rom.scene)["log_evidence"]
    row = {"snr_db": float(snr), "class": CLASSES[ci], "dataset": i,
           "log_bayes_factor": grid.log_evidence - healthy,
           "log_evidence_spot": grid.log_evidence, "log_evidence_healthy": healthy,
           "likelihood": grid.likelihood, "seconds": time.perf_counter() - t}
    row.update({f"{p}_truth": float(x) for p, x in zip(rom.parameters, truth, strict=True)})
    return row


def _summary(plan: Plan, rows: list[dict], rom: ReducedOperator, wall: float) -> dict:
    per = []
    for snr in plan.config.detection.snr_db:
        b = _scores(rows, snr)
        auc, se = roc_auc(b["spot"], b["healthy"])
        per.append({"snr_db": float(snr), "auc": auc, "auc_se": se,
                    "detected_at_0": float(np.mean(b["spot"] > 0)),
                    "false_alarms_at_0": float(np.mean(b["healthy"] > 0)),
                    "detected_at_3": float(np.mean(b["spot"] > 3)),
                    "false_alarms_at_3": float(np.mean(b["healthy"] > 3)),
                    "median_log_bf": {lab: float(np.median(b[lab])) for lab in CLASSES},
                    "interpolated": int(sum(r["likelihood"] == "interpolated" for r in rows
                                            if r["snr_db"] == snr))})
    return {"plan": plan.as_dict(), "parameters": list(plan.parameters), "per_snr": per,
            "reduced_operator": {"basis_size": rom.size}, "wall_time_s": wall,
            "datasets": len(rows),
            "files": ["detection.csv", "parts/", "report.md", "roc.png", "summary.json"]}


def _figure(s: dict, rows: list[dict], path: Path) -> Path:
    fig, ax = figure(1, 1, figsize=(5.2, 4.6))
    for r in s["per_snr"]:
        b = _scores(rows, r["snr_db"])
        thresholds = np.concatenate([[np.inf], np.sort(np.concatenate(list(b.values())))[::-1],
                                     [-np.inf]])
        tpr = [np.mean(b["spot"] > th) for th in thresholds]
        fpr = [np.mean(b["healthy"] > th) for th in thresholds]
        ax.plot(fpr, tpr, label=f"{r['snr_db']:g} dB (AUC {r['auc']:.3f})")
    ax.plot([0, 1], [0, 1], color="0.7", lw=0.8, ls="--")
    ax.set_xlabel("healthy walls called stiff (false-positive rate)")
    ax.set_ylabel("spots detected (true-positive rate)")
    ax.set_title("ROC of the log Bayes factor, spot against healthy")
    ax.legend(loc="lower right")
    return save_png(fig, path)


def _report(s: dict) -> str:
    c = s["plan"]["detection"]
    rows = [[f"{r['snr_db']:g} dB", f"{r['auc']:.3f} ± {r['auc_se']:.3f}",
             f"{r['detected_at_0']:.2f} / {r['false_alarms_at_0']:.2f}",
             f"{r['detected_at_3']:.2f} / {r['false_alarms_at_3']:.2f}",
             f"{r['median_log_bf']['spot']:.3g} / {r['median_log_bf']['healthy']:.3g}"]
            for r in s["per_snr"]]
    lines = [f"# Detection of a stiff spot: plan `{s['plan']['plan']['name']}`", "",
             f"{c['datasets']} healthy walls (G_s = G_0) and {c['datasets']} spots (truths from "
             f"the priors of {', '.join(s['parameters'])}) per SNR, data from "
             f"{'the model itself' if c['source'] == 'same' else 'the finer reduced operator'}; "
             f"each dataset's log Bayes factor of one spot against the healthy wall from the "
             f"grid evidence ({c['cells']} cells). {s['datasets']} datasets in "
             f"{s['wall_time_s']:.0f} s.", "",
             *markdown_table(["SNR", "ROC AUC", "detected / false alarms at log B > 0",
                              "at log B > 3", "median log B (spot / healthy)"], rows),
             "", "![ROC](roc.png)", ""]
    return "\n".join(lines)
