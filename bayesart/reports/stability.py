"""The stability run's report: the cases' table and what the statuses mean."""

from __future__ import annotations

from ..plan import Plan
from ..scene import Scene
from .markdown import fmt, markdown_table

__all__ = ["cases_table", "stability_report"]


def cases_table(rows: list[dict]) -> str:
    """The cases as a Markdown table (also shown in the README)."""
    return "\n".join(markdown_table(
        ["case", "status", "error", "tolerance", "cond.", "cond. scaled", "warnings / message"],
        [[r["case"], r["status"], fmt(r["error"], ".2g", ""), fmt(r["tolerance"], "g", ""),
          fmt(r["condition"], ".2g", ""), fmt(r["condition_scaled"], ".2g", ""),
          r["message"] or r.get("warnings") or ""] for r in rows], width=220))


def stability_report(scene: Scene, plan: Plan, s: dict) -> str:
    """The stability run's ``report.md``."""
    c = s["counts"]
    st = plan.config.stability
    text = [
        f"# Stability on scene `{scene.name}`",
        "",
        f"{len(s['cases'])} cases: {c['right']} right within tolerance, {c['warned']} finished "
        f"with a warning that says why the result is out of range, {c['refused']} refused with "
        f"a message, {c['not judged']} not judged (no estimate in the prior box could fail "
        f"the tolerance), {c['wrong']} wrong, {c['fault']} faults. "
        + ("Every judged case is right or clearly stopped." if s["ok"] else
           "**Some cases are wrong or at fault.**"),
        "",
        "References: the layered Lamé tube (analytic) for homogeneous walls, Poiseuille flow for "
        f"the straight lumen, a full-order model with element sizes x {st.refinement:g} "
        "otherwise; estimates (maximum likelihood on the reduced operator) are judged in "
        "Cramér-Rao standard deviations from the truth. `cond.` is the 1-norm condition "
        "estimate of the solid's saddle-point matrix in SI units (or of the Fisher matrix), "
        "`cond. scaled` after symmetric equilibration (or of the Fisher matrix in relative "
        "units, as the estimators see it).",
        "",
        cases_table(s["cases"]),
        "",
        f"Run time: {s['timing']['total_s']:.0f} s.",
        "",
    ]
    return "\n".join(text)
