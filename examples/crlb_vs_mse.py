"""The Cramér-Rao bound against the Monte-Carlo MSE of the MLE, for a few SNRs.

Run: python examples/crlb_vs_mse.py  (coarse mesh, cached reduced operator; a minute)
"""

from pathlib import Path

import numpy as np

import bayesart
from bayesart.reduced import ReducedOperator

MODELS = Path(__file__).resolve().parents[1] / "models"
COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 60,
          "measurements.displacement_points": 60}


def main(snrs=(30.0, 40.0, 50.0), trials: int = 100) -> list[dict]:
    scene = bayesart.load_scene(MODELS / "coronary.toml", COARSE)
    rom = ReducedOperator.build(scene, tol=1e-4)
    truth = np.array([8e6, 2.0])
    clean = rom.predict(truth)                    # noise-free data, reused for every trial
    rows = []
    for snr in snrs:
        level = {"displacement": snr, "velocity": snr}
        x = [bayesart.estimate(rom, bayesart.simulate(scene, seed=k, source="same", operator=rom,
                                                      snr_db=level, clean=clean), "mle").x
             for k in range(trials)]
        noise = bayesart.simulate(scene, seed=0, source="same", operator=rom, snr_db=level,
                                  clean=clean).noise
        crb = bayesart.cramer_rao(rom, truth, noise)
        perf = bayesart.performance(np.array(x), truth, crb.crlb)
        rows.append({"snr_db": snr, "relative_mse": perf.relative_mse.tolist(),
                     "relative_crlb": crb.relative_crlb.tolist(),
                     "efficiency": perf.efficiency.tolist()})
        print(f"SNR {snr:4.0f} dB  relative MSE G_s {perf.relative_mse[0]:.2e} (CRLB "
              f"{crb.relative_crlb[0]:.2e}), alpha {perf.relative_mse[1]:.2e} (CRLB "
              f"{crb.relative_crlb[1]:.2e})")
    return rows


if __name__ == "__main__":
    main()
