"""Your own data: a "measured" CSV from another model, then ``bayesart run ... --data``.

The measurements are made by a model that is not the one that inverts them:

- the finer mesh (every element size x 0.75; with ``--coarse`` the scene's own mesh) with
  the finite-strain (neo-Hookean) wall for the displacement, and the full-order Stokes
  flow for the velocity;
- Doppler: the velocity component along a beam at 60 degrees to the vessel axis,
  averaged over sample volumes of 0.5 mm radius;
- tagged MRI: the displacement relative to end-diastole (t = 0), in-plane (x, y) only;
- 5 % of the entries missing, and a lumen pressure trace that is not a cosine.

It writes ``measured.csv`` (and the same data as ``.npz``, ``.vtu`` and ``.vtp``), runs the main job
on it, and prints the estimates, the 95 % intervals and whether the truth lies inside.

Run: python examples/measured_data.py [--coarse] [--out FOLDER]
(the default scene's reduced operator comes from the cache when the main job has built
it; a new point set then costs only its output maps)
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import bayesart
from bayesart.cli import main as bayesart_main
from bayesart.estimation.data import finer_scene
from bayesart.measure.files import load_data, scene_for, write_csv, write_npz, write_vtu
from bayesart.measure.points import displacement_points, velocity_points
from bayesart.operators import FullOrderOperator
from bayesart.physics.waveform import waveform
from bayesart.verification.finite_strain import solve_finite_strain

ROOT = Path(__file__).resolve().parents[1]
COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 60,
          "measurements.displacement_points": 60}
TIMES = (0.2, 0.4, 0.6, 0.8)
REFERENCE_TIME = 0.0  # end-diastole: the lowest pressure of the trace
BEAM_ANGLE = np.deg2rad(60.0)
SAMPLE_RADIUS = 0.5  # mm
SNR_DB = 20.0  # per entry, both modalities
MISSING = 0.05


def pressure_trace(path: Path, amplitude: float) -> Path:
    """A systolic upstroke and a dicrotic notch: not a cosine, lowest at t = 0."""
    t = np.linspace(0.0, 1.0, 101)
    shape = (np.exp(-((t - 0.3) / 0.12) ** 2) + 0.35 * np.exp(-((t - 0.62) / 0.08) ** 2)
             + np.exp(-((t - 1.3) / 0.12) ** 2) + np.exp(-((t + 0.7) / 0.12) ** 2))
    p = amplitude * (1.0 + shape - shape[0])
    p[-1] = p[0]
    path.write_text("time,pressure\n" + "\n".join(f"{float(a)!r},{float(b)!r}"
                                                  for a, b in zip(t, p, strict=True)) + "\n")
    return path


def _layout(scene, n_velocity: int) -> dict[str, np.ndarray]:
    """The rows of the examination (values still to be measured)."""
    unit = scene.unit
    beam = np.array([np.sin(BEAM_ANGLE), 0.0, np.cos(BEAM_ANGLE)])
    cols = {c: [] for c in ("modality", "time", "x", "y", "z", "component", "value", "sigma",
                            "bx", "by", "bz", "sample_radius")}

    def add(m, t, x, comp, b, radius):
        for c, v in zip(cols, (m, t, *x, comp, 0.0, 1.0, *b, radius), strict=True):
            cols[c].append(v)

    for x in displacement_points(scene) / unit:
        for t in TIMES:
            for comp in ("x", "y"):  # in-plane tags
                add("displacement", t, x, comp, (np.nan,) * 3, 0.0)
    centres = velocity_points(scene) / unit
    r = np.hypot(centres[:, 0], centres[:, 1])
    keep = r < scene.config.geometry.lumen_radius - SAMPLE_RADIUS / 2
    for x in centres[keep][:n_velocity]:
        for t in TIMES:
            add("velocity", t, x, "beam", beam, SAMPLE_RADIUS)
    return {c: np.array(v, dtype=str if c in ("modality", "component") else float)
            for c, v in cols.items()}


def measure(scene, truth: dict, rng, n_velocity: int, finer: bool = True
            ) -> dict[str, np.ndarray]:
    """The long table of the examination, measured by the finite-strain model.

    ``finer``: on the finer mesh (else on the scene's own: the data still come from
    another model than the one that inverts them, the full-order finite-strain wall).
    """
    table = _layout(scene, n_velocity)
    obs = load_data(_tmp_csv(table), scene).observed  # the rows as the package reads them
    model = FullOrderOperator(scene_for(finer_scene(scene) if finer else scene, obs))
    pred = model.predict(truth)  # the finer FSI (linear wall): the velocity
    ld = scene.config.load
    solid = model.solid
    G = model.shear_modulus(truth)
    disp = np.empty_like(pred.displacement)
    for j, t in enumerate(obs.times):  # the finite-strain wall under the mean lumen pressure
        p = (ld.pressure_amplitude - ld.axial_pressure_drop / 2) * waveform(scene, t)
        u = solve_finite_strain(solid, G, float(p)).displacement
        disp[:, :, j] = (model.C_u @ u).reshape(-1, 3)
    clean = {"displacement": obs.displacement.matrix @ disp.ravel(),
             "velocity": obs.velocity.matrix @ pred.velocity.ravel()}
    value, sigma = np.empty(len(table["value"])), np.empty(len(table["value"]))
    for m, y in clean.items():
        rows = table["modality"] == m
        s = float(np.sqrt(np.mean(y**2))) / 10 ** (SNR_DB / 20)
        value[rows] = y + s * rng.standard_normal(len(y))
        sigma[rows] = s
    value[rng.random(len(value)) < MISSING] = np.nan
    return dict(table, value=value, sigma=sigma)


def _tmp_csv(table) -> Path:
    return write_csv(Path(tempfile.mkdtemp(prefix="bayesart-layout-")) / "layout.csv", table)


def main(coarse: bool = False, out: str | Path = "out/measured_data", formats=("csv",)) -> dict:
    """Write the measured files, run the main job on them, return what it found."""
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    overrides = dict(COARSE) if coarse else {}
    trace = pressure_trace(out / "pressure.csv", 8000.0)
    overrides.update({"load.pressure_file": str(trace),
                      "measurements.reference_time": REFERENCE_TIME})
    scene = bayesart.load_scene(ROOT / "models" / "coronary.toml", overrides)
    g = scene.config.wall.shear_modulus
    truth = {"G_s": g.G_s, "alpha": g.alpha}
    # each sample volume is 42 quadrature points of the flow: 200 volumes (40 coarse); the
    # coarse (test) mode measures on the scene's own mesh, which halves its cost
    table = measure(scene, truth, np.random.default_rng(2026), 40 if coarse else 200,
                    finer=not coarse)
    files = {"csv": write_csv(out / "measured.csv", table),
             "npz": write_npz(out / "measured.npz", table),
             "vtu": write_vtu(out / "measured.vtu", table),
             "vtp": write_vtu(out / "measured.vtp", table)}
    n_missing = int(np.isnan(table["value"]).sum())
    print(f"wrote {files['csv']}: {len(table['value'])} rows, {n_missing} missing "
          f"({n_missing / len(table['value']):.1%}), SNR {SNR_DB:g} dB; truth {truth}")
    sets = [f"{k}={v}" for k, v in overrides.items()]
    if coarse:  # the tests' reduced operator (its basis is cached by the test session)
        sets.append("reduced.tol=1e-4")
    runs = {}
    for kind in formats:
        run_dir = out / f"run-{kind}"
        args = ["run", str(ROOT / "models" / "coronary.toml"),
                str(ROOT / "inference" / "posterior.toml"), "--data", str(files[kind]),
                "--out", str(run_dir), *sum((["--set", s] for s in sets), [])]
        print("bayesart " + " ".join(args))
        code = bayesart_main(args)
        if code != 0:
            raise SystemExit(f"bayesart run exited with {code}")
        runs[kind] = json.loads((run_dir / "summary.json").read_text())
    s = runs[formats[0]]
    inside = {}
    for p in s["parameters"]:
        lo, hi = s["credible_intervals"][p]["hdi95"]
        inside[p] = bool(lo <= truth[p] <= hi)
        print(f"{p:6s} truth {truth[p]:.4g}  MLE {s['estimates']['mle']['value'][p]:.4g}  "
              f"posterior mean {s['posterior_mean'][p]:.4g}  95 % HDI [{lo:.4g}, {hi:.4g}]  "
              f"truth inside: {'yes' if inside[p] else 'no'}  r_hat "
              f"{s['diagnostics']['r_hat'][p]:.4f}")
    rom = s["reduced_operator"]
    if rom["new_point_set"]:
        print(f"new point set: output maps in {rom['output_maps_s']:.1f} s, "
              f"{100 * rom['output_maps_s'] / rom['offline_build_s']:.1f} % of the offline "
              f"build ({rom['offline_build_s']:.0f} s)")
    return {"truth": truth, "inside": inside, "summaries": runs, "files": files,
            "missing": n_missing / len(table["value"])}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coarse", action="store_true", help="the coarse mesh of the tests")
    ap.add_argument("--out", default="out/measured_data")
    ap.add_argument("--formats", default="csv", help="comma-separated: csv,npz,vtu,vtp")
    a = ap.parse_args()
    main(a.coarse, a.out, tuple(a.formats.split(",")))
