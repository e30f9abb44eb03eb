"""The design plan (``plan.kind = "design"``): where to put n tagged-MRI (or Doppler) points.

``bayesart run SCENE inference/design.toml --out DIR`` draws ``design.candidates``
points of ``design.modality`` the way the scene draws its own, builds (or reads) the
reduced operator at them, chooses ``design.n`` by the plan's criterion
(:func:`~bayesart.design.points.design_points`; with ``design.per_time`` the
candidates are (point, time) pairs), and writes

- ``design.csv``: the chosen points at their times (every time, unless the times
  were chosen too) in every component, in the measured-data format (``value``
  empty: to be measured; ``sigma`` the noise sd the design assumed), so an
  examination's file can follow it row by row;
- ``design.vtp``: the chosen points for ParaView (``rank``: the greedy step that chose
  each, n for one that an exchange brought in);
- ``design.png``: the candidates, the chosen and a random set on the unrolled wall;
- ``sd_vs_n.png``: each parameter's relative Cramér-Rao sd against the number of
  points, optimal (the greedy's order) and random (median of random orders);
- ``summary.json`` and ``report.md``: the figures, what it takes to reach
  ``design.target_sd`` (the smallest n, or the SNR that would), and the posterior
  sd the design can expect: besides the Cramér-Rao sd at the truth, the mean
  posterior sd of ``design.forecast_datasets`` simulated datasets
  (:mod:`bayesart.design.forecast`), which the bound underestimates at low SNR. Both
  are taken at the design's first theta: the scene's values, or for a Bayesian design
  its first prior draw (where its noise was fixed).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..cache import atomic_write_bytes
from ..estimation.crlb import parameter_scales
from ..io import write_json
from ..io.vtp import write_vtp
from ..measure.files import write_csv
from ..plan import Plan
from ..reduced import ReducedOperator
from ..scene import Scene
from .forecast import PosteriorForecast, forecast_posterior_sd
from .optimal import optimal_design
from .points import PointDesign, design_points, sd_along, smallest_n, snr_needed

__all__ = ["design_table", "run_design", "unrolled_wall_figure"]

log = logging.getLogger(__name__)


def design_table(d: PointDesign, scene: Scene) -> dict[str, np.ndarray]:
    """The rows of an examination at a design's points: values empty, ``sigma`` its noise."""
    sigma = float(np.sqrt(d.noise[d.modality]))
    rows = [(t, x, c) for x, when in zip(d.points / scene.unit, d.times, strict=True)
            for t in (scene.times if np.isnan(when) else [when]) for c in "xyz"]
    return {"modality": np.array([d.modality] * len(rows)),
            "time": np.array([r[0] for r in rows], dtype=float),
            **{a: np.array([r[1][i] for r in rows]) for i, a in enumerate("xyz")},
            "component": np.array([r[2] for r in rows]),
            "value": np.full(len(rows), np.nan), "sigma": np.full(len(rows), sigma)}


def unrolled_wall_figure(scene: Scene, candidates: np.ndarray, chosen: np.ndarray,
                         random: np.ndarray | None = None):
    """Candidates, chosen (and random) points on the unrolled wall: angle against z."""
    from ..reports.figures import figure

    def unroll(x):
        return np.degrees(np.arctan2(x[:, 1], x[:, 0])), x[:, 2] / scene.unit

    fig, ax = figure(figsize=(7.0, 3.8))
    ax.scatter(*unroll(candidates), s=1, c="0.8", label="candidates")
    if random is not None:
        ax.scatter(*unroll(random), s=6, marker="x", c="tab:blue", label="random")
    ax.scatter(*unroll(chosen), s=8, c="tab:red", label="chosen")
    ax.scatter(*unroll(np.array(scene.shear_modulus.center)[None]), s=120, marker="*", c="k",
               label="spot centre")
    ax.set_xlabel("angle around the axis [deg]")
    ax.set_ylabel(f"axial position z [{scene.config.scene.length_unit}]")
    ax.legend(fontsize=7, loc="upper right", markerscale=2)
    fig.tight_layout()
    return fig


def _sd_figure(parameters, n_opt, sd_opt, n_rnd, sd_rnd, n: int):
    from ..reports.figures import figure

    fig, ax = figure(figsize=(6.4, 3.8))
    for i, p in enumerate(parameters):
        line, = ax.loglog(n_opt, sd_opt[:, i], label=f"{p}, optimal")
        ax.loglog(n_rnd, sd_rnd[:, i], ls="--", c=line.get_color(), label=f"{p}, random")
    ax.axvline(n, c="0.5", lw=0.8)
    ax.set_xlabel("candidates chosen n [1]")
    ax.set_ylabel("relative Cramér-Rao sd [1]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def run_design(scene: Scene, plan: Plan, out: str | Path,
               say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run a design plan on ``scene``; write its files to ``out`` (module notes).

    Returns
    -------
    dict
        The summary (also ``out/summary.json``).
    """
    say = say or log.info
    start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    v, dz = plan.config, plan.config.design
    m = scene.config.measurements
    snr = {k: getattr(m, f"snr_db_{k}") if getattr(v.data, f"snr_db_{k}") is None
           else getattr(v.data, f"snr_db_{k}") for k in ("displacement", "velocity")}
    mod = dz.modality
    cand = scene.with_values({f"measurements.{mod}_points": dz.candidates,
                              f"measurements.{mod}_points_file": None})
    t = time.perf_counter()
    rom = ReducedOperator.build(cand, parameters=plan.parameters, box=plan.priors.box(),
                                **plan.reduced, progress=lambda s: say(f"  {s}"))
    rom_s = time.perf_counter() - t
    say(f"reduced operator at {dz.candidates} candidate points [{rom_s:.1f} s]")
    rng = np.random.default_rng(dz.seed)
    draws = plan.priors.sample(rng, dz.prior_draws) if dz.prior_draws else None
    d = design_points(rom, dz.n, snr, mod, dz.per_time, draws=draws,
                      criterion=dz.criterion, target=dz.target,
                      n_random=dz.random_sets, seed=dz.seed)
    what = "(point, time) pairs" if dz.per_time else "points"
    say(f"{dz.criterion}-optimal {dz.n} {mod} {what} of {len(d.blocks[0])} at "
        f"{snr[mod]:g} dB chosen in {d.seconds:.1f} s: criterion {d.design.value:.5g}"
        f" (optimum at most {d.design.upper_bound:.5g})")
    for i, p in enumerate(d.parameters):
        say(f"  relative Cramér-Rao sd of {p}: chosen {d.sd[i]:.3g}, random "
            f"{d.random_median_sd[i]:.3g} (median of {len(d.random_sd)})")
    fc = _forecast(rom, d, plan, dz, say)
    forecast = None if fc is None else fc.as_dict()
    curves, takes = _what_it_takes(d, dz, snr[mod], rng)
    say(f"  sd({dz.target}) <= {dz.target_sd:g} (greedy for it, random orders): " + "; ".join(
        f"{k}: " + (f"n = {w['n']}" if w["n"] is not None else
                    f"not with all {len(d.blocks[0])} (SNR {w['snr_db_at_all']:.1f} dB would)")
        for k, w in takes.items()))
    check = None
    if dz.monte_carlo:
        from .check import check_design

        sv = v.sampler
        check = check_design(
            scene, d, rom, plan.priors, dz.monte_carlo, out / "check", seed=dz.seed,
            tol=v.reduced.tol, say=say,
            sampler={"n_walkers": sv.walkers, "max_steps": sv.max_steps,
                     "check_every": sv.check_every, "tau_multiple": sv.tau_multiple,
                     "burn_in_tau": sv.burn_in_tau, "moves": sv.moves,
                     "likelihood": sv.likelihood, "coordinates": sv.coordinates},
            forecasts=None if fc is None else {"design": fc}).summary()
    files = _write(out, scene, rom, d, curves, dz.n)
    summary = {"scene": scene.name, "plan": plan.name, "parameters": list(d.parameters),
               "criterion": dz.criterion, "modality": mod, "per_time": dz.per_time,
               "candidates": len(d.blocks[0]), "n": dz.n,
               "snr_db": snr, "noise": d.noise, "theta": d.theta.tolist(),
               "value": d.design.value, "upper_bound": d.design.upper_bound,
               "exchanges": d.design.exchanges,
               "sd": dict(zip(d.parameters, d.sd.tolist(), strict=True)),
               "random_sd_median": dict(zip(d.parameters, d.random_median_sd.tolist(),
                                            strict=True)),
               "random_sets": len(d.random_sd), "forecast": forecast,
               "target": dz.target,
               "target_sd": dz.target_sd, "what_it_takes": takes, "check": check,
               "design_check_datasets": dz.monte_carlo,
               "timing": {"reduced_operator_s": rom_s, "selection_s": d.seconds,
                          "total_s": time.perf_counter() - start},
               "files": sorted(p.name for p in files)}
    write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "report.md", _report(summary).encode())
    say(f"report: {out / 'report.md'}")
    return summary


def _forecast(rom: ReducedOperator, d: PointDesign, plan: Plan, dz: Any,
              say) -> PosteriorForecast | None:
    """The design's forecast posterior sd (None when it has no grid, or none was asked for)."""
    if not dz.forecast_datasets:
        return None
    if dz.per_time or len(d.parameters) > 2:
        say("  no posterior forecast: it needs points measured at every time and at most two "
            "free parameters")
        return None
    op = rom.observing(**{d.modality: d.design.chosen})
    f = forecast_posterior_sd(op, d.theta[0], d.noise, plan.priors, dz.forecast_datasets,
                              seed=dz.seed)
    say(f"  posterior sd forecast ({len(f.sd)} simulated datasets, grid posteriors) "
        f"[{f.seconds:.1f} s]: " + ", ".join(
            f"{p} {f.mean[i]:.3g} ± {f.standard_error[i]:.2g} (Cramér-Rao {f.cramer_rao_sd[i]:.3g})"
            for i, p in enumerate(d.parameters)))
    return f


def _what_it_takes(d: PointDesign, dz: Any, snr_db: float, rng) -> tuple[dict, dict]:
    """The sd against n (optimal and random orders), and the n or SNR that meets the target."""
    B, F0, theta = d.blocks[0], d.base[0], d.theta[0]
    j = d.parameters.index(dz.target)
    greedy = optimal_design(d.blocks, len(B), "c", base=d.base,
                            scale=parameter_scales(theta, d.parameters), target=j,
                            exchange=False, frank_wolfe=0)
    path = sd_along(greedy.order, B, F0, theta, d.parameters)
    rnd = np.median([sd_along(rng.permutation(len(B)), B, F0, theta, d.parameters)
                     for _ in range(max(len(d.random_sd), 1))], axis=0)
    takes = {}
    for label, sd in (("optimal", path[:, j]), ("random", rnd[:, j])):
        k = smallest_n(sd, dz.target_sd)
        takes[label] = {"n": k, "sd_at_n": float(sd[dz.n - 1]),
                        "snr_db_at_n": snr_needed(float(sd[dz.n - 1]), snr_db,
                                                  dz.target_sd),
                        "snr_db_at_all": snr_needed(float(sd[-1]), snr_db, dz.target_sd)}
    ns = np.arange(1, len(B) + 1)
    return {"n": ns, "optimal": path, "random": rnd}, takes


def _write(out: Path, scene: Scene, rom: ReducedOperator, d: PointDesign, curves: dict,
           n: int) -> list[Path]:
    import matplotlib.pyplot as plt

    files = [write_csv(out / "design.csv", design_table(d, scene)),
             write_vtp(out / "design.vtp", d.points, {"rank": _greedy_rank(d.design)})]
    cand = rom.displacement_points if d.modality == "displacement" else rom.velocity_points
    pick = np.random.default_rng(0).choice(len(cand), min(n, len(cand)), replace=False)
    for name, fig in (("design.png", unrolled_wall_figure(scene, cand, d.points, cand[pick])),
                      ("sd_vs_n.png", _sd_figure(d.parameters, curves["n"], curves["optimal"],
                                                 curves["n"], curves["random"], n))):
        fig.savefig(out / name, dpi=130)
        plt.close(fig)
        files.append(out / name)
    return files


def _greedy_rank(design) -> np.ndarray:
    """Each chosen candidate's step in the greedy (n for one an exchange brought in)."""
    step = {int(c): i for i, c in enumerate(design.order)}
    return np.array([step.get(int(c), len(design.order)) for c in design.chosen], dtype=float)


def _report(s: dict) -> str:
    other = "velocity" if s["modality"] == "displacement" else "displacement"
    what = "(point, time) pairs" if s["per_time"] else "points"
    lines = [f"# Measurement design: {s['plan']} on {s['scene']}", "",
             f"{s['criterion']}-optimal choice of {s['n']} {s['modality']} {what} out of "
             f"{s['candidates']} candidates, at {s['snr_db'][s['modality']]:g} dB "
             f"({s['modality']}) and {s['snr_db'][other]:g} dB ({other}, measured anyway). "
             f"Criterion {s['value']:.6g}; no choice of {s['n']} exceeds {s['upper_bound']:.6g}.",
             "", "| parameter | relative sd, chosen | random (median) |", "|---|---|---|"]
    for p in s["parameters"]:
        lines.append(f"| {p} | {s['sd'][p]:.3g} | {s['random_sd_median'][p]:.3g} |")
    if s["forecast"]:
        f = s["forecast"]
        lines += ["", f"The posterior sd to expect at the chosen points, over {f['datasets']} "
                  "simulated datasets (grid posteriors): " + "; ".join(
                      f"{p} {f[p]['forecast_sd']:.3g} ± {f[p]['standard_error']:.2g}, against "
                      f"the Cramér-Rao {f[p]['cramer_rao_sd']:.3g}" for p in s["parameters"])
                  + "."]
    lines += ["", f"To reach sd({s['target']}) <= {s['target_sd']:g}:", ""]
    for k, w in s["what_it_takes"].items():
        how = (f"the greedy for {s['target']}'s variance" if k == "optimal"
               else "random orders (median)")
        lines.append(f"- {how}: " + (f"n = {w['n']}" if w["n"] is not None else
                                              f"no n up to {s['candidates']}")
                     + f"; at n = {s['n']} it takes {w['snr_db_at_n']:.1f} dB")
    if s["check"]:
        lines += ["", f"Monte-Carlo check ({s['design_check_datasets']} datasets from the reduced "
                  "operator at the truth, the design's noise):", "",
                  "| placement | parameter | Cramér-Rao sd | forecast sd | mean posterior sd "
                  "| over Cramér-Rao | over forecast | MLE RMSE |",
                  "|---|---|---|---|---|---|---|---|"]
        for k, rows in s["check"].items():
            for p, r in rows.items():
                lines.append(f"| {k} | {p} | {r['predicted_sd']:.3g} | {r['forecast_sd']:.3g} "
                             f"± {r['forecast_se']:.2g} | {r['posterior_sd_mean']:.3g} ± "
                             f"{r['posterior_sd_se']:.2g} | {r['ratio']:.3g} | "
                             f"{r['forecast_ratio']:.3g} | {r['mle_rmse']:.3g} |")
    lines += ["", "![chosen points](design.png)", "", "![sd against n](sd_vs_n.png)", ""]
    return "\n".join(lines)
