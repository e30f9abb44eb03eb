"""The posterior run's report: estimates, posterior summaries, bounds and diagnostics."""

from __future__ import annotations

import math

from .markdown import fmt, markdown_table

__all__ = ["run_report"]


def _fmt(x) -> str:
    return fmt(x, ".4g")


def run_report(s: dict) -> str:
    """The posterior run's ``report.md``."""
    ps = list(s["parameters"])
    if s["data"]["source"] == "file":
        c = s["data"]["counts"]
        data = (f"Data: measured, `{s['data']['file']}`: " + ", ".join(
            f"{m} {c[m]['used']} of {c[m]['entries']} values" for m in c if c[m]["entries"])
            + f" at {len(s['data']['times'])} times")
    else:
        data = (f"Data: {s['data']['source']} model, SNR {s['snr_db']['velocity']:g} dB "
                f"(velocity, {s['n_entries']['velocity']} values), "
                f"{s['snr_db']['displacement']:g} dB (displacement, "
                f"{s['n_entries']['displacement']} values)")
    lines = [f"# Posterior of {', '.join(ps)}: scene `{s['scene']}`, plan "
             f"`{s['plan']['plan']['name']}`", "",
             f"{data}; noise {s['plan']['noise']['treatment']}. Reduced operator: basis "
             f"{s['reduced_operator']['basis_size']}, {s['reduced_operator']['affine_terms']} "
             "affine terms.", ""]
    me = s.get("model_error")
    if me:
        kind = ("conditional approximation error (its mean follows "
                f"{me['features']['displacement']} and {me['features']['velocity']} features of "
                "the predictions)" if me.get("conditional") else "approximation error")
        lines += [f"Likelihood with the {kind} against the {me['reference']}: "
                  f"{me['draws']} prior draws, rank {me['rank']['displacement']} (displacement) "
                  f"and {me['rank']['velocity']} (velocity), sd per entry "
                  f"{me['sd']['displacement']:.3g} m and {me['sd']['velocity']:.3g} m/s, "
                  f"built in {me['seconds']:.1f} s.", ""]
    rows = [["truth", *(_fmt(s["truth"][p]) for p in ps)]] if s["truth"] else []
    rows += [[f"{m} ({e['wall_time_s'] * 1e3:.0f} ms)", *(_fmt(e["value"][p]) for p in ps)]
             for m, e in s["estimates"].items()]
    ci = s["credible_intervals"]
    rows += [["posterior mean", *(_fmt(s["posterior_mean"][p]) for p in ps)],
             ["posterior sd", *(_fmt(s["posterior_sd"][p]) for p in ps)],
             ["95 % HDI", *(f"[{_fmt(ci[p]['hdi95'][0])}, {_fmt(ci[p]['hdi95'][1])}]"
                            for p in ps)],
             ["95 % equal-tailed", *(f"[{_fmt(ci[p]['eti95'][0])}, {_fmt(ci[p]['eti95'][1])}]"
                                     for p in ps)]]
    var = s["crlb"]["variance"]
    rows.append([f"Cramér-Rao sd at the {'truth' if s['crlb']['at'] == 'truth' else 'MLE'}",
                 *(_fmt(math.sqrt(var[p]) if var else None) for p in ps)])
    if "sd" in s["laplace"]:
        rows.append(["Laplace sd", *(_fmt(s["laplace"]["sd"][p]) for p in ps)])
        rows.append(["Laplace sd / posterior sd (sampled coordinate)",
                     *(f"{s['laplace']['difference'][p]['sd_ratio']:.3f}" for p in ps)])
    ident = s.get("identification")
    if ident:
        rows.append(["contraction from the prior",
                     *(f"{ident['contraction'][p]:.3f}" for p in ps)])
    d = s["diagnostics"]
    rows.append(["r_hat", *(f"{d['r_hat'][p]:.4f}" for p in ps)])
    rows.append(["ess_bulk", *(f"{d['ess_bulk'][p]:.0f}" for p in ps)])
    lines += markdown_table(["", *ps], rows)
    inside = s["truth_inside_95"]
    if inside is not None:
        lines += ["", "Truth inside the 95 % intervals: " + "; ".join(
            f"{p}: HDI {'yes' if inside[p]['hdi'] else 'no'}, equal-tailed "
            f"{'yes' if inside[p]['eti'] else 'no'}" for p in ps) + "."]
    ev = s.get("evidence")
    if ev:
        z, e = ev["log_evidence"], ev["log_evidence_err"]
        check = ev["grid"]
        lines += ["", "Is there a stiff spot? Evidence of the one-spot model against the healthy "
                  f"wall (G = G_0 everywhere): log Z = {z['spot']:.2f} ± {e['spot']:.2f} (nested "
                  f"sampling, {ev['live_points']} live points, {ev['likelihood_calls']} "
                  f"likelihood calls"
                  + (f"; the dense grid gives {check['log_evidence']:.2f}, "
                     f"{check['in_sd']:+.2f} sd from it" if check else "")
                  + f") against {z['healthy']:.2f}. Log Bayes factor "
                  f"{ev['log_bayes_factor']:.2f} ± {ev['log_bayes_factor_err']:.2f}; at prior "
                  f"odds {ev['prior_odds']:g} the probability of a spot is "
                  f"{ev['probability']:.4g}."]
    fit = s.get("predictive_check")
    if fit:
        lines += ["", f"Predictive check: {fit['message']}.", "",
                  *markdown_table(["modality", "time [s]", "values", "mean square", "band "
                                   f"({fit['level']:.3g})", "p", "verdict"],
                                  [[g["modality"], "all" if g["time"] is None else
                                    f"{g['time']:.4g}", str(g["n"]), f"{g['mean_square']:.4g}",
                                    f"[{g['band'][0]:.4g}, {g['band'][1]:.4g}]",
                                    f"{g['p_value']:.2g}", g["verdict"]]
                                   for g in fit["groups"]])]
    modes = s.get("modes") or []
    if len(modes) > 1:
        lines += ["", f"The posterior has {len(modes)} modes (draws split where the sample is "
                  "empty):", "", *markdown_table(
                      ["mass", *(f"mean {p}" for p in ps), "highest log density"],
                      [[f"{m['mass']:.3f}", *(_fmt(m["mean"][p]) for p in ps),
                        f"{m['log_prob']:.2f}"] for m in modes])]
    lines += ["", f"Identifiability: {s['crlb']['message']}."
              + (f" From the posterior: {ident['message']}." if ident else ""),
              f"{s['laplace']['message'][0].upper()}{s['laplace']['message'][1:]}.", "",
              f"Sampler: {s['sampler']['message']}; acceptance "
              f"{s['sampler']['acceptance']:.2f}. " + _likelihood_line(s['sampler']), "",
              "Timing: " + ", ".join(f"{k} {v:.1f} s" for k, v in s["timing"].items()) + ".",
              ""]
    files = set(s["files"])
    for name, what in (("predictive", "The fit: measured against posterior-predicted values, "
                                      "and standardized residuals along the vessel"),
                       ("stiffness", "Where the wall is stiff: G along the wall through the "
                                     "spot's centre (stiffness.vtu has it on the whole mesh "
                                     "for ParaView; points.vtp the residuals)"),
                       ("centre", "Where the spot is: the centre's posterior on the unrolled "
                                  "wall, with the measured points"),
                       ("marginals", None), ("prior_posterior", "Prior against posterior"),
                       ("pair", None), ("trace", None), ("rank", "Rank histograms")):
        if f"{name}.png" in files:
            lines += [f"{what}:" if what else "", "", f"![{name}]({name}.png)", ""]
    return "\n".join(lines)


def _likelihood_line(run: dict) -> str:
    """What the sampler's likelihood was and what it cost per theta."""
    li = run.get("likelihood", {})
    what = (f"the misfit's Chebyshev interpolant ({' x '.join(map(str, li['terms']))} terms, "
            f"error {li['error_nats']:.1g} nats at its check points, built in "
            f"{li['build_s']:.2f} s)" if li.get("method") == "interpolated"
            else "the exact projected misfit")
    cost = li.get("batched_s_per_theta")
    return (f"Likelihood: {what}" + (f"; {cost * 1e6:.2f} µs per theta in batches of 1024"
                                     if cost is not None else "") + ".")
