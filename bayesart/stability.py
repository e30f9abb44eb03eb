"""Numerical stability on stiff and extreme cases: ``bayesart run SCENE inference/stability.toml``.

A matrix of cases (the plan's ``[stability]`` table) around the scene. Each
case runs one part of the package at an extreme value and is judged:

- ``right``: its error against a reference is within the case's tolerance. The
  reference is analytic where one exists (layered Lamé tube, Poiseuille flow),
  a finer full-order model otherwise; estimates are judged against the truth
  in Cramér-Rao standard deviations;
- ``warned``: it finished and said why its result is outside the model's
  range (small strain, an under-resolved stiffening, an unidentifiable
  parameter);
- ``refused``: the package stopped it before computing, with a ``ValueError``
  (or a ``RuntimeError`` from a solver that did not converge) naming why;
- ``not judged``: the case finished, but no estimate in the prior box could be
  outside the tolerance (the Cramér-Rao sd is so large that "within the
  tolerance" holds for every value of the box): a verdict that cannot fail is
  not given, and the message says why;
- ``wrong``: none of these: an error beyond tolerance that nothing flagged;
- ``fault``: an unexpected exception or a non-finite number.

Only ``wrong`` and ``fault`` are failures. Written in ``out``:
``stability.json`` (what the run is; checked on resume), ``cases/*.json``
(each case as it finishes, atomically, so ``--resume`` skips it),
``cases.csv`` (the table), ``summary.json`` and ``report.md``.
"""

from __future__ import annotations

import json
import logging
import math
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from .cache import atomic_write_bytes
from .estimation import cramer_rao, estimate, misfit_ratio, noise_free, simulate
from .estimation.data import finer_scene
from .io import write_json
from .linalg import Factorized, condition_number, equilibrate
from .measure import observation_matrix
from .measure.points import displacement_points
from .mesh import generate_mesh, region_mesh
from .outputs import csv_text, prepare_output, run_identity
from .physics.checks import check_small_strain
from .physics.flow import FlowModel
from .physics.solid import SolidModel
from .plan import Plan
from .plan_schema import MEASUREMENT_CASES, STABILITY_GROUPS
from .reduced import ReducedOperator
from .reports.stability import stability_report
from .scene import Scene
from .verification.lame import lame_layered_displacement

__all__ = ["CASE_STATUSES", "STABILITY_GROUPS", "MEASUREMENT_CASES", "run_stability"]

log = logging.getLogger(__name__)

STABILITY_VERSION = "2"  # 2: "not judged" for verdicts that cannot fail
CASE_STATUSES = ("right", "warned", "refused", "not judged", "wrong", "fault")
COLUMNS = ["group", "case", "status", "error", "tolerance", "reference", "condition",
           "condition_scaled", "residual", "iterations", "warnings", "message", "wall_time_s"]


class _Context:
    """What the cases share: the scene, its meshes and (built on first use) its reduced operator."""

    def __init__(self, scene: Scene, plan: Plan, say):
        self.scene, self.plan, self.say = scene, plan, say
        self.st = plan.config.stability
        self._regions: dict[tuple, Any] = {}
        self._rom = None
        self._clean = None
        self._finer: dict[tuple, tuple] = {}

    def region(self, scene: Scene, volumes: tuple[str, ...]):

        key = (scene.digest(("geometry", "mesh")), volumes)
        if key not in self._regions:
            self._regions[key] = region_mesh(generate_mesh(scene), volumes)
        return self._regions[key]

    def solid_volumes(self, scene: Scene) -> tuple[str, ...]:
        return ("wall", "muscle") if scene.has_muscle else ("wall",)

    def finer(self, scene: Scene) -> Scene:

        return finer_scene(scene, self.st.refinement)

    @property
    def rom(self):
        if self._rom is None:

            self._rom = ReducedOperator.build(self.scene, parameters=self.plan.parameters,
                                              box=self.plan.priors.box(),
                                              **self.plan.reduced)
            self.say(f"reduced operator: basis {self._rom.size}, {self._rom.n_terms} terms")
        return self._rom

    @property
    def clean(self):
        if self._clean is None:

            self._clean = noise_free(self.scene, None, self.plan.config.data.source)
        return self._clean


# --- the solid: an analytic or finer reference, conditioning before and after scaling ---------
def _solid_solve(ctx: _Context, scene: Scene, row: dict) -> tuple[Any, np.ndarray]:

    model = SolidModel.from_scene(scene, region=ctx.region(scene, ctx.solid_volumes(scene)))
    model.resolution()
    A = model.system(model.shear_modulus())
    nf = model.sizes[0]
    peak = 2.0 * scene.config.load.pressure_amplitude
    b = np.zeros(A.shape[0])
    b[:nf] = peak * model.unit_load[model.free]
    F = Factorized(A)
    x = F.solve(b)
    row["condition"] = condition_number(A, F)
    F.free()
    d = equilibrate(A)
    D = sp.diags(d)
    As = (D @ A @ D).tocsr()
    Fs = Factorized(As)
    xs = d * Fs.solve(d * b)
    row["condition_scaled"] = condition_number(As, Fs)
    Fs.free()
    nb = np.linalg.norm(b)
    row["residual"] = float(np.linalg.norm(A @ x - b) / nb)
    row["residual_scaled"] = float(np.linalg.norm(A @ xs - b) / nb)
    row["scaling_change"] = float(np.linalg.norm(xs - x) / max(np.linalg.norm(x), 1e-300))
    row["iterations"] = 1
    u = np.zeros(model.spaces.n_displacement)
    u[model.free] = x[:nf]

    row["strain"] = model.max_strain(u)
    check_small_strain(row["strain"])
    return model, u


def _lame_error(scene: Scene, model, u: np.ndarray) -> float:

    g = scene.config.wall.shear_modulus
    G_wall = g.G_s if g.alpha == 0 else g.G_0
    moduli = [G_wall] + ([scene.config.muscle.shear_modulus] if scene.has_muscle else [])
    nus = [scene.config.wall.poisson_ratio] + (
        [scene.config.muscle.poisson_ratio] if scene.has_muscle else [])
    peak = 2.0 * scene.config.load.pressure_amplitude
    errs = []
    for r, surface in ((scene.radii[0], "lumen_surface"), (scene.radii[-1], "outer")):
        exact = float(lame_layered_displacement(r, scene.radii, moduli, nus, peak))
        errs.append(abs(model.mean_radial_displacement(u, surface) - exact) / abs(exact))
    return max(errs)


def _finer_error(ctx: _Context, scene: Scene, model, u: np.ndarray, row: dict) -> float:

    fine_scene = ctx.finer(scene)
    key = fine_scene.digest(("geometry", "mesh", "wall", "wall.shear_modulus", "muscle", "load"))
    if key not in ctx._finer:
        fine = SolidModel.from_scene(fine_scene, region=ctx.region(
            fine_scene, ctx.solid_volumes(fine_scene)))
        peak = 2.0 * scene.config.load.pressure_amplitude
        uf, _ = fine.solve(lumen_pressure=peak)
        pts = displacement_points(scene)
        ctx._finer[key] = (observation_matrix(fine.spaces.u, pts) @ uf, pts)
    ref, pts = ctx._finer[key]
    here = observation_matrix(model.spaces.u, pts) @ u
    return float(np.linalg.norm(here - ref) / np.linalg.norm(ref))


def _solid_case(ctx: _Context, overrides: dict, reference: str, row: dict) -> None:
    scene = ctx.scene.with_values(overrides)
    model, u = _solid_solve(ctx, scene, row)
    if reference == "lame":
        row["reference"] = "layered Lamé tube (analytic)"
        row["tolerance"] = ctx.st.lame_tolerance
        row["error"] = _lame_error(scene, model, u)
    else:
        row["reference"] = f"finer full-order model (element sizes x {ctx.st.refinement:g})"
        row["tolerance"] = ctx.st.reference_tolerance
        row["error"] = _finer_error(ctx, scene, model, u, row)


def _homogeneous(G: float) -> dict:
    return {"wall.shear_modulus.G_0": G, "wall.shear_modulus.G_s": G}


def _case_poisson_ratio(ctx, nu, row):
    _solid_case(ctx, {**_homogeneous(ctx.scene.config.wall.shear_modulus.G_0),
                      "wall.poisson_ratio": nu, "muscle.poisson_ratio": nu}, "lame", row)


def _case_shear_modulus(ctx, G, row):
    # the muscle scaled with the wall: a soft wall in a stiff muscle is held by the muscle
    v = ctx.scene.config
    muscle = G * v.muscle.shear_modulus / v.wall.shear_modulus.G_0
    _solid_case(ctx, {**_homogeneous(G), "muscle.shear_modulus": muscle}, "lame", row)


def _case_contrast(ctx, c, row):
    G_0 = ctx.scene.config.wall.shear_modulus.G_0
    _solid_case(ctx, {"wall.shear_modulus.G_s": c * G_0}, "finer", row)


def _case_alpha(ctx, alpha, row):
    _solid_case(ctx, {"wall.shear_modulus.alpha": alpha}, "lame" if alpha == 0 else "finer", row)


# --- estimation on the reduced operator --------------------------------------------------------
def _estimate_case(ctx: _Context, rom: ReducedOperator, data, row: dict, bound: bool = True) -> None:

    truth = np.array([data.truth[k] for k in rom.parameters])
    est = estimate(rom, data, method="mle", grid=ctx.plan.config.estimators.grid)
    ratio = misfit_ratio(rom, data, est.x)  # warns when the model error exceeds the noise
    row["misfit_ratio"] = max(ratio.values()) if ratio else None
    row["iterations"] = est.n_evaluations
    row["estimate"] = {k: float(v) for k, v in zip(rom.parameters, est.x, strict=True)}
    if not est.success:
        row["message"] = f"MLE did not converge: {est.message}"
    if not bound:  # noise-free: judged against the truth relative to its size
        row["reference"] = "truth (noise-free data; the gap is the model's discretization)"
        row["tolerance"] = ctx.st.reference_tolerance
        row["error"] = float(np.max(np.abs(est.x - truth) / np.abs(truth)))
        return
    cr = cramer_rao(rom, data.truth, data.noise)
    if not cr.identifiable:  # no bound to judge by: the result says why (a singular matrix)
        warnings.warn(f"Cramér-Rao: {cr.message}", UserWarning, stacklevel=2)
        return
    row["condition"] = float(np.linalg.cond(cr.information))
    row["condition_scaled"] = float(cr.condition)
    sd = np.sqrt(np.diag(cr.crlb))
    box = rom.box
    width = np.array([box[k][1] - box[k][0] for k in rom.parameters])
    row["reference"] = "truth, in Cramér-Rao standard deviations"
    row["tolerance"] = ctx.st.sd_tolerance
    row["error"] = float(np.max(np.abs(est.x - truth) / sd))
    # the largest error any estimate in the box could have, in sd: at most the tolerance
    # means the verdict cannot fail for that parameter
    lo = np.array([box[k][0] for k in rom.parameters])
    hi = np.array([box[k][1] for k in rom.parameters])
    reach = np.maximum(np.abs(lo - truth), np.abs(hi - truth)) / sd
    blind = [k for k, x in zip(rom.parameters, reach, strict=True) if x <= row["tolerance"]]
    if len(blind) == len(rom.parameters):
        row["not_judged"] = True
        row["note"] = ("every estimate in the prior box lies within "
                       f"{row['tolerance']:g} Cramér-Rao sd of the truth (the box spans at most "
                       + ", ".join(f"{k} {x:.2g} sd" for k, x in zip(rom.parameters, reach,
                                                                    strict=True))
                       + "), so the verdict could not fail")
    elif blind:
        row["note"] = (f"judged by {', '.join(k for k in rom.parameters if k not in blind)}: the "
                       f"prior box of {', '.join(blind)} lies within the tolerance")
    wide = [k for k, s, w in zip(rom.parameters, sd, width, strict=True) if s > w]
    if wide:
        row["note"] = ((row.get("note", "") + "; ") if row.get("note") else "") + (
            f"the Cramér-Rao sd of {', '.join(wide)} exceeds its prior box: the data cannot "
            "locate it here")


def _case_snr_db(ctx, snr, row):

    clean, truth = ctx.clean
    data = simulate(ctx.scene, truth, seed=ctx.st.seed, clean=clean,
                    snr_db={"displacement": snr, "velocity": snr})
    _estimate_case(ctx, ctx.rom, data, row, bound=math.isfinite(snr))


def _case_identifiability(ctx, value, row):

    theta = {"G_s": ctx.scene.config.wall.shear_modulus.G_0,
             "alpha": ctx.scene.config.wall.shear_modulus.alpha}
    data = simulate(ctx.scene, theta, seed=ctx.st.seed, source="same", operator=ctx.rom)
    _estimate_case(ctx, ctx.rom, data, row)


def _case_measurements(ctx, which, row):

    if which == "none":
        ctx.scene.with_values({"measurements.velocity_points": 0,
                               "measurements.displacement_points": 0})
        return
    rom = ctx.rom
    keep = {"no-velocity": {"velocity": []}, "no-displacement": {"displacement": []},
            "one-time": {"times": [int(np.argmax(rom.times == rom.times.max()))]}}[which]
    sub = rom.observing(**keep)
    clean, truth = ctx.clean
    snr = ctx.st.measurements_snr_db
    data = simulate(ctx.scene, truth, seed=ctx.st.seed, clean=clean.subset(**keep),
                    snr_db={"displacement": snr, "velocity": snr})
    _estimate_case(ctx, sub, data, row)


def _case_navier_stokes(ctx, drop, row):

    scene = ctx.scene.with_values({"blood.model": "navier-stokes",
                                   "load.axial_pressure_drop": drop})
    flow = FlowModel.from_scene(scene, region=ctx.region(scene, ("blood",)))
    try:
        sol = flow.solve_navier_stokes(drop, 0.0)
    except RuntimeError:
        row["reynolds"] = _poiseuille_reynolds(scene, drop)
        raise
    row["iterations"] = sol.iterations
    row["reynolds"] = flow.reynolds_number(sol)
    q_in, q_out = -flow.flow_rate(sol, "inlet"), flow.flow_rate(sol, "outlet")
    if scene.config.geometry.kind == "straight":
        R = scene.radii[0]
        L = scene.length("length")
        exact = math.pi * R**4 * drop / (8 * flow.viscosity * L)
        row["reference"] = "Poiseuille flow rate (analytic; exact for Navier-Stokes too)"
        row["error"] = abs(q_out - exact) / exact
    else:
        row["reference"] = "mass balance (inflow = outflow)"
        row["error"] = abs(q_out - q_in) / abs(q_in)
    row["reference"] += f"; solved by {_solved_by(sol)}"
    row["tolerance"] = ctx.st.lame_tolerance


def _solved_by(sol) -> str:
    return "SUPG/LSIC (Galerkin did not converge)" if sol.stabilized else "Galerkin"


STENOSIS_REFINEMENT = 0.6
"""Element sizes of the stenosis cases' Galerkin reference (see below)."""


def _case_navier_stokes_stenosis(ctx, drop, row):
    """The default flow in the scene's lumen narrowed, against Galerkin on the finer mesh.

    The narrowing of models/coronary_stenosis.toml: 30 %, a Gaussian of 2 mm half-width
    at mid-length. The reference's mesh is refined x0.6 (:data:`STENOSIS_REFINEMENT`):
    at 315 Pa Galerkin converges on the x1 and x0.6 meshes in 7-8 Newton iterations and
    does not on the x0.7 one (continuation stalls after 127), so it is not ``refinement``.
    """
    mm = 1e-3 / ctx.scene.unit
    scene = ctx.scene.with_values({
        "geometry.kind": "stenosis", "geometry.stenosis_severity": 0.3,
        "geometry.stenosis_center_z": 0.5 * ctx.scene.config.geometry.length,
        "geometry.stenosis_width": 2.0 * mm, "blood.model": "navier-stokes",
        "load.axial_pressure_drop": drop})
    flow = FlowModel.from_scene(scene, region=ctx.region(scene, ("blood",)))
    sol = flow.solve_navier_stokes(drop, 0.0)
    fine_scene = finer_scene(scene, STENOSIS_REFINEMENT).with_values(
        {"blood.stabilization": "none"})
    fine = FlowModel.from_scene(fine_scene, region=ctx.region(fine_scene, ("blood",)))
    with warnings.catch_warnings():  # the reference's own resolution is not the case's
        warnings.simplefilter("ignore")
        ref = fine.solve_navier_stokes(drop, 0.0)
    q, q_ref = flow.flow_rate(sol, "outlet"), fine.flow_rate(ref, "outlet")
    row.update(iterations=sol.iterations, reynolds=flow.reynolds_number(sol),
               error=abs(q - q_ref) / abs(q_ref), tolerance=ctx.st.reference_tolerance,
               reference=f"flow rate of Galerkin on the mesh refined x{STENOSIS_REFINEMENT:g}; "
                         f"solved by {_solved_by(sol)}")


def _poiseuille_reynolds(scene: Scene, drop: float) -> float:
    b = scene.config.blood
    R, L = scene.radii[0], scene.length("length")
    mean = drop * R**2 / (8 * b.viscosity * L)
    return b.density * mean * 2 * R / b.viscosity


CASES: dict[str, Callable] = {
    "poisson_ratio": _case_poisson_ratio, "shear_modulus": _case_shear_modulus,
    "contrast": _case_contrast, "alpha": _case_alpha, "identifiability": _case_identifiability,
    "snr_db": _case_snr_db, "navier_stokes": _case_navier_stokes,
    "navier_stokes_stenosis": _case_navier_stokes_stenosis,
    "measurements": _case_measurements,
}


def _cases(st: Any) -> list[tuple[str, Any, str]]:
    """(group, value, case id) of the plan's ``[stability]`` section, in order."""
    out = []
    for group in st.groups:
        if group == "identifiability":
            values: list = ["G_s = G_0"]
        elif group == "measurements":
            values = list(st.measurements)
        else:
            key = {"navier_stokes": "pressure_drop",
                   "navier_stokes_stenosis": "stenosis_pressure_drop"}.get(group, group)
            values = list(getattr(st, key))
            if group == "snr_db" and st.noise_free:
                values.append(math.inf)
        for v in values:
            label = v if isinstance(v, str) else ("noise-free" if v == math.inf else f"{v:g}")
            out.append((group, v, f"{group}={label}"))
    return out


def run_case(ctx: _Context, group: str, value, name: str) -> dict[str, Any]:
    """Run one case and judge it (see the module notes)."""
    row: dict[str, Any] = {"group": group, "case": name, "error": None, "tolerance": None,
                           "reference": None, "condition": None, "condition_scaled": None,
                           "residual": None, "iterations": None, "message": ""}
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            CASES[group](ctx, value, row)
            status = None
        except (ValueError, RuntimeError, FloatingPointError) as exc:
            status, row["message"] = "refused", f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # a fault of the package: recorded, not raised
            status = "fault"
            row["message"] = f"{type(exc).__name__}: {exc}"
            row["traceback"] = traceback.format_exc(limit=6)
    row["wall_time_s"] = time.perf_counter() - start
    seen = list(dict.fromkeys(f"{w.category.__name__}: {w.message}" for w in caught))
    range_warnings = [w for w in seen if not w.startswith(("DeprecationWarning",
                                                           "FutureWarning"))]
    row["warnings"] = " | ".join(range_warnings)
    numbers = [row[k] for k in ("error", "condition", "condition_scaled", "residual")
               if row[k] is not None] + list((row.get("estimate") or {}).values())
    if status is None:
        if any(not math.isfinite(x) for x in numbers):
            status, row["message"] = "fault", "a non-finite number was returned"
        elif range_warnings:
            status = "warned"
            row["message"] = row["message"] or range_warnings[0]
        elif row.pop("not_judged", False):
            status = "not judged"
        elif row["error"] is not None and row["error"] <= row["tolerance"]:
            status = "right"
        else:
            status = "wrong"
    row["status"] = status
    if row.get("note"):
        row["message"] = (row["message"] + "; " if row["message"] else "") + row["note"]
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in row.items()}


def _case_path(folder: Path, index: int) -> Path:
    return folder / f"case-{index:03d}.json"


def run_stability(scene: Scene, plan: Plan, out: str | Path, resume: bool = False,
                  say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the stability matrix of ``plan`` on ``scene``; write the table and report to ``out``.

    Returns
    -------
    dict
        The summary (also ``out/summary.json``): every case row, the count of
        each status and ``ok`` (no case wrong or at fault). Progress lines go to
        ``say`` (default: this module's logger, at INFO).
    """
    say = say or log.info
    start = time.perf_counter()
    out = Path(out)
    folder = out / "cases"
    prepare_output(out, folder, run_identity(scene, plan, "stability", STABILITY_VERSION),
                   resume, "stability")
    ctx = _Context(scene, plan, say)
    cases = _cases(plan.config.stability)
    rows = []
    say(f"stability: {len(cases)} cases on scene {scene.name}")
    for i, (group, value, name) in enumerate(cases):
        path = _case_path(folder, i)
        row = None
        if path.exists():
            try:
                row = json.loads(path.read_text())
            except ValueError:
                path.unlink()
        if row is None:
            row = run_case(ctx, group, value, name)
            write_json(path, row)
        rows.append(row)
        say(f"  [{i + 1}/{len(cases)}] {name}: {row['status']}"
            + (f" (error {row['error']:.3g} <= {row['tolerance']:g})"
               if row["status"] == "right" else f": {row['message'][:160]}"))
    counts = {s: sum(r["status"] == s for r in rows) for s in CASE_STATUSES}
    columns = COLUMNS + sorted({k for r in rows for k in r} - set(COLUMNS) - {"traceback"})
    table = [{**r, "estimate": json.dumps(r["estimate"]) if r.get("estimate") else None}
             for r in rows]
    atomic_write_bytes(out / "cases.csv", csv_text(table, columns).encode())
    summary = {"scene": scene.name, "plan": plan.name, "cases": rows, "counts": counts,
               "ok": counts["wrong"] == 0 and counts["fault"] == 0,
               "timing": {"total_s": time.perf_counter() - start},
               "files": ["stability.json", "cases.csv", "summary.json", "report.md", "cases/"]}
    write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "report.md", stability_report(scene, plan, summary).encode())
    say(f"stability: {counts['right']} right, {counts['warned']} warned, {counts['refused']} "
        f"refused, {counts['not judged']} not judged, {counts['wrong']} wrong, "
        f"{counts['fault']} faults")
    say(f"report: {out / 'report.md'}")
    return summary
