"""The calibration plan's report and its coverage-against-SNR figure."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .figures import figure, save_png
from .markdown import markdown_table

__all__ = ["calibration_figure", "calibration_report"]

STYLES = {"none": ("tab:red", "o"), "approximation": ("tab:blue", "s"),
          "conditional": ("tab:green", "^")}


def _cells(s: dict, kind: str, p: str, q: float) -> list[dict]:
    return [c for c in s["coverage"]
            if c["error_model"] == kind and c["parameter"] == p and c["probability"] == q]


def calibration_figure(s: dict, path: str | Path) -> Path:
    """Coverage of each interval probability against SNR: one panel per parameter."""
    ps = s["parameters"]
    c = s["plan"]["calibration"]
    fig, axes = figure(1, len(ps), figsize=(5.2 * len(ps), 4), squeeze=False)
    for ax, p in zip(axes[0], ps, strict=True):
        for q in c["probabilities"]:
            snr = np.array(c["snr_db"], dtype=float)
            ax.fill_between(snr, q - s["tolerance"], q + s["tolerance"], color="0.9")
            ax.axhline(q, color="k", lw=0.8, ls="--")
            for kind in c["error_models"]:
                rows = _cells(s, kind, p, q)
                color, marker = STYLES.get(kind, ("k", "x"))
                ax.errorbar([r["snr_db"] for r in rows], [r["coverage"] for r in rows],
                            yerr=[2 * r["binomial_sd"] for r in rows], color=color, marker=marker,
                            ms=4, capsize=2, lw=1, label=kind if q == c["probabilities"][-1]
                            else None)
        ax.set_xlabel("SNR (dB)")
        ax.set_ylabel(f"coverage of {p}'s intervals")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, title="error model")
    fig.suptitle(f"Data from {s['source']}: coverage (2 binomial sd), ±{s['tolerance']:g} band")
    fig.tight_layout()
    return save_png(fig, path)


def calibration_report(s: dict) -> str:
    """Markdown: what was run, the verdict, the coverage table and the error models."""
    c = s["plan"]["calibration"]
    title = ("Simulation-based calibration" if c["source"] == "same"
             else "Calibration under misspecification")
    if c.get("posterior", "grid") == "grid":
        how = f"grid posteriors of {c['cells']} cells per parameter"
    else:
        sp = s["plan"]["sampler"]
        # one cell per SNR and error model counts its chains (every parameter's is the same)
        conv = sum(x["converged"] for x in s["coverage"] if x["parameter"] == s["parameters"][0]
                   and x["probability"] == c["probabilities"][0])
        how = (f"emcee posteriors ({sp['walkers']} walkers, at most {sp['max_steps']} steps; "
               f"{conv} of {len(c['snr_db']) * len(c['error_models']) * c['datasets']} "
               f"chains met the stopping rule, worst r_hat "
               f"{max(x.get('r_hat_max', math.nan) for x in s['coverage']):.3f})")
    lines = [f"# {title}: `{s['plan']['plan']['name']}`", "",
             f"Data from {s['source']}; {c['datasets']} datasets per SNR, truths from the "
             f"priors; {how}. Verdict: {s['verdict']}.", ""]
    header = ["SNR (dB)", "error model"] + [f"{p} {q:g}" for p in s["parameters"]
                                            for q in c["probabilities"]] + \
        [f"{p} rank p" for p in s["parameters"]]
    rows = []
    for snr in c["snr_db"]:
        for kind in c["error_models"]:
            cov = [next(iter(_cells_at(s, snr, kind, p, q))) for p in s["parameters"]
                   for q in c["probabilities"]]
            ranks = [next(iter(_cells_at(s, snr, kind, p, c["probabilities"][0])))["rank_pvalue"]
                     for p in s["parameters"]]
            rows.append([f"{snr:g}", kind, *(f"{x['coverage']:.3f} ± {x['binomial_sd']:.3f}"
                                              for x in cov), *(f"{r:.2g}" for r in ranks)])
    lines += markdown_table(header, rows) + [""]
    lines += ["Coverage: the share of datasets whose equal-tailed interval holds the truth "
              "(± its binomial sd); rank p: the chi-square test of the truth's posterior "
              "distribution function in deciles (uniform when calibrated).", ""]
    if c.get("likelihood") == "interpolated":
        per = {(x["snr_db"], x["error_model"]): (x["interpolated"], x["datasets"])
               for x in s["coverage"]}
        lines += ["Misfit: the checked interpolant where its check passed, the exact misfit "
                  "elsewhere; interpolated grids per SNR: " + ", ".join(
                      f"{snr:g} dB {sum(per[(float(snr), k)][0] for k in c['error_models'])}"
                      f"/{sum(per[(float(snr), k)][1] for k in c['error_models'])}"
                      for snr in c["snr_db"]) + ".", ""]
    for kind, me in s["error_models"].items():
        lines.append(f"- `{kind}`: {me['draws']} prior draws of the {me['reference']}; rank "
                     f"{me['rank']['displacement']} and {me['rank']['velocity']}, features "
                     f"{me['features']['displacement']} and {me['features']['velocity']} "
                     f"(displacement, velocity) [{me['seconds']:.1f} s].")
    t = s["timing"]
    lines += ["", f"Reduced operator {t['reduced_operator_s']:.0f} s, reference "
              f"{t['reference_s']:.0f} s, whole run {s['wall_time_s']:.0f} s.", "",
              "![coverage](coverage.png)", ""]
    return "\n".join(lines)


def _cells_at(s: dict, snr: float, kind: str, p: str, q: float) -> list[dict]:
    return [x for x in _cells(s, kind, p, q) if x["snr_db"] == float(snr)]
