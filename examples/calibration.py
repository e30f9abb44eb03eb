"""Simulation-based calibration of the posterior on the reduced operator.

Truths are drawn from the priors of ``inference/posterior.toml``, data from the reduced
operator at 15 dB (fixed variances, those of the default truth), and each truth is ranked
among its posterior's draws (sampled with the misfit's checked interpolant). Calibrated:
uniform rank deciles, 90 % intervals holding the truth in 90 % of the datasets.

Run: python examples/calibration.py [N] [--coarse]   (N datasets, 400 by default; the
default scene takes about 2.6 s per dataset with its cached reduced operator)
"""

import sys
from pathlib import Path

import numpy as np

import bayesart
from bayesart.measure import add_noise, noise_variances
from bayesart.plan import load_plan
from bayesart.posterior import simulation_based_calibration
from bayesart.reduced import ReducedOperator

ROOT = Path(__file__).resolve().parents[1]
COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 60,
          "measurements.displacement_points": 60}


def main(n_datasets: int = 400, coarse: bool = False) -> dict:
    scene = bayesart.load_scene(ROOT / "models" / "coronary.toml", COARSE if coarse else None)
    rom = ReducedOperator.build(scene, **({"tol": 1e-4} if coarse else {}))
    priors = load_plan(ROOT / "inference" / "posterior.toml").priors
    noise = noise_variances(rom.predict([8e6, 2.0]), {"displacement": 15, "velocity": 15})

    def simulate(theta, seed):
        clean = rom.predict(theta)
        return bayesart.Dataset(add_noise(clean, noise, np.random.default_rng(2000 + seed)),
                                dict(noise))

    cal = simulation_based_calibration(rom, priors, simulate, n_datasets=n_datasets,
                                       n_walkers=32, max_steps=500, check_every=500,
                                       likelihood="interpolated")
    for i, p in enumerate(cal.parameters):
        print(f"{p:6s} rank deciles {cal.counts()[:, i].tolist()}  chi2 p "
              f"{cal.rank_pvalue[i]:.2f}  90 % coverage {cal.coverage[i]:.1%}")
    return {"parameters": cal.parameters, "rank_pvalue": cal.rank_pvalue.tolist(),
            "coverage": cal.coverage.tolist(), "counts": cal.counts().tolist()}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(int(args[0]) if args else 400, coarse="--coarse" in sys.argv)
