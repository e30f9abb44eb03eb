"""Where to put the tagged-MRI points: n of many candidates, D-optimal against random.

The candidates are the scene's own kind of displacement points (uniform by volume in
the wall and muscle, section by section), many of them; the velocity points are
measured anyway. At the scene's truth and SNR it prints the Cramér-Rao sd of each
parameter for the D-optimal choice of n and for random choices (median of 20), the
bounds on the optimum, how long the choice took, and the smallest n (greedy for
G_s, and random) at which sd(G_s) <= 10 %, or the SNR that would reach it. It writes
the chosen points as a CSV in the measured-data format (values empty: to be
measured), as a .vtp, and a picture of them on the unrolled wall.

Run: python examples/design_points.py [--candidates 5000] [--n 250] [--snr 15] [--out DIR]
(the same as a plan: bayesart run models/coronary.toml inference/design.toml)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import bayesart
from bayesart.design import (
    design_points,
    optimal_design,
    sd_along,
    smallest_n,
    snr_needed,
)
from bayesart.design.workflow import design_table, unrolled_wall_figure
from bayesart.estimation.crlb import parameter_scales
from bayesart.io.vtp import write_vtp
from bayesart.measure.files import write_csv
from bayesart.reduced import ReducedOperator

ROOT = Path(__file__).resolve().parents[1]


def main(candidates: int = 5000, n: int = 250, snr: float = 15.0, out="out/design_points",
         target_sd: float = 0.10, overrides=None, tol: float = 1e-6) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = bayesart.load_scene(ROOT / "models" / "coronary.toml",
                                {**(overrides or {}),
                                 "measurements.displacement_points": candidates})
    start = time.perf_counter()
    rom = ReducedOperator.build(scene, tol=tol)
    print(f"reduced operator at {candidates} candidate points: {time.perf_counter() - start:.1f} s")
    d = design_points(rom, n, {"displacement": snr, "velocity": snr})
    names = d.parameters
    print(f"D-optimal {n} of {candidates} points at {snr:g} dB: chosen in {d.seconds:.1f} s "
          f"({d.design.exchanges} exchanges), log det {d.design.value:.4f} <= optimum <= "
          f"{d.design.upper_bound:.4f}")
    for i, p in enumerate(names):
        lo, hi = np.quantile(d.random_sd[:, i], [0.25, 0.75])
        print(f"  Cramer-Rao sd of {p:6s}: D-optimal {d.sd[i]:.1%}, random {n} median "
              f"{d.random_median_sd[i]:.1%} (quartiles {lo:.1%}-{hi:.1%}, "
              f"{len(d.random_sd)} sets)")
    # the smallest n for sd(G_s) <= target: the greedy for G_s's variance, and random orders
    B, F0, theta = d.blocks[0], d.base[0], d.theta[0]
    j = names.index("G_s")
    greedy = optimal_design(B, len(B), "c", base=F0, scale=parameter_scales(theta, names),
                            target=j, exchange=False, frank_wolfe=0)
    path_opt = sd_along(greedy.order, B, F0, theta, names)[:, j]
    rng = np.random.default_rng(1)
    paths = np.array([sd_along(rng.permutation(len(B)), B, F0, theta, names)[:, j] for _ in range(20)])
    path_rnd = np.median(paths, axis=0)
    found = {}
    for label, path in (("G_s-optimal order", path_opt), ("random (median)", path_rnd)):
        k = smallest_n(path, target_sd)
        found[label] = k
        if k is None:
            print(f"  sd(G_s) <= {target_sd:.0%}: not reached by the {label} with all "
                  f"{len(B)} candidates (sd {path[-1]:.1%}); it would at "
                  f"{snr_needed(path[-1], snr, target_sd):.1f} dB, and at {n} points at "
                  f"{snr_needed(path[n - 1], snr, target_sd):.1f} dB")
        else:
            print(f"  sd(G_s) <= {target_sd:.0%}: n = {k} with the {label}")
    csv = write_csv(out / "design.csv", design_table(d, scene))
    vtp = write_vtp(out / "design.vtp", d.points, {"rank": np.arange(len(d.points), dtype=float)})
    pick = np.random.default_rng(0).choice(len(rom.displacement_points), n, replace=False)
    png = out / "design.png"
    unrolled_wall_figure(scene, rom.displacement_points, d.points,
                         rom.displacement_points[pick]).savefig(png, dpi=130)
    print(f"wrote {csv}, {vtp}, {png}")
    return {"design": d, "path_optimal": path_opt, "path_random": path_rnd, "smallest_n": found,
            "files": (csv, vtp, png)}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", type=int, default=5000)
    ap.add_argument("--n", type=int, default=250)
    ap.add_argument("--snr", type=float, default=15.0)
    ap.add_argument("--out", default="out/design_points")
    a = ap.parse_args()
    main(a.candidates, a.n, a.snr, a.out)
