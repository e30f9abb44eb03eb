"""The study's report: its findings in sentences with numbers, its figures and its tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import figure, save_png
from .markdown import markdown_table

__all__ = ["study_findings", "study_plots", "study_report", "sweep_label"]


def sweep_label(what: str) -> str:
    """The axis label of a sweep."""
    # per entry; the thesis's SNR (its eq. 5.1-5.4) is this + 10 log10(p)
    return {"snr_db_velocity": "velocity SNR per entry (dB; thesis: + 10 log10 p)",
            "snr_db_displacement": "displacement SNR per entry (dB; thesis: + 10 log10 p)",
            "snr_db": "SNR of both modalities per entry (dB; thesis: + 10 log10 p)",
            "velocity_points": "velocity points n_v",
            "basis_size": "reduced basis size r",
            "displacement_points": "displacement points n_u"}[what]


def study_findings(s: dict) -> list[str]:
    """The study's results in sentences with numbers."""
    ps = list(s["truth"])
    pts = s["points"]
    x = [p["value"] for p in pts]
    what = sweep_label(s["sweep"]["what"])
    lines = []
    for m in s["methods"]:
        have = [p for p in pts if m in p["methods"]]
        if not have:
            continue
        for q in ps:
            mse = [p["methods"][m]["relative_mse"][q] for p in have]
            falls = sum(b < a for a, b in zip(mse, mse[1:], strict=False))
            lines.append(f"{m}: relative MSE of {q} goes from {mse[0]:.3g} at {what} = "
                         f"{have[0]['value']:g} to {mse[-1]:.3g} at {have[-1]['value']:g} "
                         f"(falls at {falls} of {len(mse) - 1} steps).")
        conv = min(p["methods"][m]["converged"] for p in have)
        wall = np.median([p["methods"][m]["median_wall_time_s"] for p in have])
        lines.append(f"{m}: converged in at least {100 * conv:.1f} % of trials at every value; "
                     f"median run time {wall * 1e3:.0f} ms.")
        ratios = [p["methods"][m]["mse_over_crlb"] for p in have]
        if all(r is not None for r in ratios):
            under = sum(all(p["methods"][m]["relative_mse"][q] + 2 * p["methods"][m][
                "relative_mse_se"][q] >= p["crlb"]["relative"][q] for q in ps) for p in have)
            lines.append(f"{m}: the Cramér-Rao bound lies under the MSE (within 2 standard "
                         f"errors) at {under} of {len(have)} values.")
            # at the bound: MSE / CRLB = 1 within 2 Monte-Carlo standard errors plus 10 %
            at = [all(abs(r[q] - 1) <= 2 * p["methods"][m]["relative_mse_se"][q]
                      / p["crlb"]["relative"][q] + 0.1 for q in ps)
                  for p, r in zip(have, ratios, strict=True)]
            first = next((i for i in range(len(at)) if all(at[i:])), None)
            span = ", ".join(f"{q} {min(r[q] for r in ratios):.2f}-{max(r[q] for r in ratios):.2f}"
                             for q in ps)
            lines.append(
                f"{m}: MSE / CRLB ranges over {span}; it equals 1 (within 2 standard errors "
                "+ 10 %) for every parameter "
                + (f"from {what} = {have[first]['value']:g} on." if first is not None else
                   f"at no value up to {have[-1]['value']:g}."))
    if all("forward" in p for p in pts):
        for m in s["methods"]:
            have = [p for p in pts if m in p["methods"]]
            ref = have[-1]["methods"][m]
            ok = next((p for p in have if all(
                abs(p["methods"][m]["relative_mse"][q] - ref["relative_mse"][q])
                <= 2 * ref["relative_mse_se"][q] + 0.05 * ref["relative_mse"][q] for q in ps)), None)
            if ok is not None:
                lines.append(f"{m}: from basis size {ok['forward']['basis_size']} on (forward error "
                             f"{ok['forward']['max_relative_error']:.1e}) the MSE equals that of the "
                             f"full basis within its standard error; median estimate "
                             f"{ok['methods'][m]['median_wall_time_s'] * 1e3:.0f} ms vs "
                             f"{ref['median_wall_time_s'] * 1e3:.0f} ms with all "
                             f"{have[-1]['forward']['basis_size']} vectors.")
    if x and all(p["crlb"]["identifiable"] for p in pts):
        lines.append("Cramér-Rao relative bound: " + "; ".join(
            f"{q} from {pts[0]['crlb']['relative'][q]:.3g} to {pts[-1]['crlb']['relative'][q]:.3g}"
            for q in ps) + ".")
    return lines


def study_plots(s: dict, out: Path) -> list[Path]:
    """The study's figures (PNG, written atomically to ``out``): MSE, efficiency, fit, error vs time."""
    ps = list(s["truth"])
    pts = s["points"]
    x = np.array([p["value"] for p in pts])
    xlabel = sweep_label(s["sweep"]["what"])
    logx = s["sweep"]["what"].endswith("_points")
    files = []

    def style(ax, ylabel):
        ax.set_yscale("log")
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)

    def save(fig, name):
        files.append(save_png(fig, out / name))

    fig, axes = figure(1, len(ps), figsize=(5.2 * len(ps), 4), squeeze=False)
    for ax, q in zip(axes[0], ps, strict=True):
        for m in s["methods"]:
            have = [p for p in pts if m in p["methods"]]
            y = np.array([p["methods"][m]["relative_mse"][q] for p in have])
            e = np.array([p["methods"][m]["relative_mse_se"][q] for p in have])
            ax.errorbar([p["value"] for p in have], y, yerr=2 * e, marker="o", ms=3,
                        capsize=2, label=m)
        if all(p["crlb"]["identifiable"] for p in pts):
            ax.plot(x, [p["crlb"]["relative"][q] for p in pts], "k--", label="Cramér-Rao")
        style(ax, f"relative MSE of {q}")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    save(fig, "mse.png")
    if all(p["crlb"]["identifiable"] for p in pts):
        fig, axes = figure(1, len(ps), figsize=(5.2 * len(ps), 3.6), squeeze=False)
        for ax, q in zip(axes[0], ps, strict=True):
            for m in s["methods"]:
                have = [p for p in pts if m in p["methods"]]
                ax.plot([p["value"] for p in have],
                        [p["methods"][m]["mse_over_crlb"][q] for p in have], marker="o", ms=3,
                        label=m)
            ax.axhline(1.0, color="k", ls="--", lw=1)
            style(ax, f"MSE / CRLB of {q}")
        axes[0][0].legend(fontsize=8)
        fig.tight_layout()
        save(fig, "efficiency.png")
    if all("forward" in p for p in pts):
        save(_error_vs_time(s), "error_vs_time.png")
    fig, ax = figure(figsize=(5.2, 3.6))
    for m in s["methods"]:
        have = [p for p in pts if m in p["methods"]]
        ax.plot([p["value"] for p in have], [p["methods"][m]["fit"] for p in have], marker="o",
                ms=3, label=m)
    ax.plot(x, [p["fit_at_truth"] for p in pts], "k--", label="at the truth (noise floor)")
    style(ax, "goodness of fit (eq. 5.6)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save(fig, "fit.png")
    return files


def _error_vs_time(s: dict):
    """Estimator error against its run time, and forward error against time, per fidelity."""
    ps = list(s["truth"])
    pts = s["points"]
    fig, axes = figure(1, len(ps) + 1, figsize=(5.0 * (len(ps) + 1), 4), squeeze=False)
    for ax, q in zip(axes[0], ps, strict=False):
        for m in s["methods"]:
            have = [p for p in pts if m in p["methods"]]
            t = [p["methods"][m]["median_wall_time_s"] for p in have]
            y = [p["methods"][m]["relative_mse"][q] for p in have]
            ax.plot(t, y, marker="o", ms=3, label=m)
            for p, ti, yi in zip(have, t, y, strict=True):
                ax.annotate(f"r={p['forward']['basis_size']}", (ti, yi), fontsize=6)
        if all(p["crlb"]["identifiable"] for p in pts):
            ax.axhline(pts[-1]["crlb"]["relative"][q], color="k", ls="--", lw=1,
                       label="Cramér-Rao")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("median wall time per estimate (s)")
        ax.set_ylabel(f"relative MSE of {q}")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    ax = axes[0][-1]
    f = [p["forward"] for p in pts]
    for k in ("displacement", "velocity"):  # the whole operator (error 0) is left off
        keep = [x for x in f if x[f"max_relative_error_{k}"] > 0]
        ax.plot([x["predict_s"] for x in keep], [x[f"max_relative_error_{k}"] for x in keep],
                "o-", ms=3, label=k)
        for x in keep:
            ax.annotate(f"r={x['basis_size']}", (x["predict_s"], x[f"max_relative_error_{k}"]),
                        fontsize=6)
    ax.legend(fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per prediction (s)")
    ax.set_ylabel("forward error vs the full reduced operator")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def study_report(s: dict) -> str:
    """The study's ``report.md``."""
    ps = list(s["truth"])
    st = s["plan"]["study"]
    what = sweep_label(st["sweep"])
    lines = [f"# Study `{s['plan']['plan']['name']}` on scene `{s['scene']}`", "",
             s["plan"]["plan"]["description"], "",
             f"{what} over {st['values']}; {st['trials']} trials per value; truth "
             + ", ".join(f"{q} = {s['truth'][q]:.4g}" for q in ps)
             + f"; data from the {s['plan']['data']['source']} model. Reduced operator: basis "
             f"{s['reduced_operator']['basis_size']}, {s['reduced_operator']['affine_terms']} "
             "affine terms.", "", "## Findings", ""]
    lines += [f"- {line}" for line in s["findings"]]
    lines += ["", "![MSE](mse.png)", ""]
    if "error_vs_time.png" in s.get("files", []):
        lines += ["![error against run time](error_vs_time.png)", ""]
        lines += markdown_table(
            ["basis size", "displacement error", "velocity error", "time per prediction"],
            [[f["basis_size"], f"{f['max_relative_error_displacement']:.2e}",
              f"{f['max_relative_error_velocity']:.2e}", f"{f['predict_s'] * 1e6:.0f} µs"]
             for f in (p["forward"] for p in s["points"])])
        lines.append("")
    if "efficiency.png" in s.get("files", []):
        lines += ["![MSE / CRLB](efficiency.png)", ""]
    lines += ["![fit](fit.png)", "", "## Table", "",
              "Relative MSE (MSE / truth²) per parameter, MSE / CRLB, converged share and "
              "median run time.", ""]
    header = ["value", "estimator", *(c for q in ps for c in (f"rel. MSE {q}", f"MSE/CRLB {q}")),
              "converged", "median ms"]
    rows = []
    for p in s["points"]:
        crb = p["crlb"]
        rows.append([f"{p['value']:g}", "Cramér-Rao",
                     *(c for q in ps for c in ((f"{crb['relative'][q]:.3g}", "1")
                                               if crb["identifiable"] else ("—", "—"))), "", ""])
        for m, e in p["methods"].items():
            rows.append([f"{p['value']:g}", m,
                         *(c for q in ps for c in (
                             f"{e['relative_mse'][q]:.3g}",
                             f"{e['mse_over_crlb'][q]:.2f}" if e["mse_over_crlb"] else "—")),
                         f"{100 * e['converged']:.1f} %", f"{e['median_wall_time_s'] * 1e3:.0f}"])
    lines += markdown_table(header, rows)
    lines += ["", "Timing: " + ", ".join(f"{k} {v:.1f} s" for k, v in s["timing"].items()) + ".",
              ""]
    return "\n".join(lines)
