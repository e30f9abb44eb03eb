"""Quickstart: scene -> synthetic data -> maximum likelihood -> posterior -> summary.

Run: python examples/quickstart.py  (a coarse mesh; the first run builds the reduced
operator in a few minutes and caches it, later runs take seconds)
"""

from pathlib import Path

import bayesart
from bayesart.reduced import ReducedOperator

MODELS = Path(__file__).resolve().parents[1] / "models"
COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 60,
          "measurements.displacement_points": 60}


def main() -> dict:
    scene = bayesart.load_scene(MODELS / "coronary.toml", COARSE)
    rom = ReducedOperator.build(scene, tol=1e-4)           # cached on disk after the first run
    data = bayesart.simulate(scene, seed=1, source="same", operator=rom,
                             snr_db={"displacement": 30.0, "velocity": 30.0})
    mle = bayesart.estimate(rom, data, method="mle")
    crb = bayesart.cramer_rao(rom, [data.truth["G_s"], data.truth["alpha"]], data.noise)
    priors = bayesart.Priors({"G_s": {"kind": "uniform", "low": 3e6, "high": 1.5e7},
                              "alpha": {"kind": "log-uniform", "low": 0.2, "high": 10.0}})
    post = bayesart.sample_posterior(rom, data, priors, seed=0)
    hdi = post.interval(0.95, "hdi")
    for i, p in enumerate(rom.parameters):
        print(f"{p:6s} truth {data.truth[p]:.4g}  MLE {mle.x[i]:.4g}  posterior mean "
              f"{post.mean[p]:.4g}  95 % HDI [{hdi[p][0]:.4g}, {hdi[p][1]:.4g}]  "
              f"Cramér-Rao sd {crb.sd[i]:.3g}")
    print(post.run["message"])
    return {"truth": data.truth, "mle": mle.theta, "mean": post.mean, "hdi": hdi,
            "crlb_sd": dict(zip(rom.parameters, crb.sd.tolist(), strict=True)),
            "diagnostics": post.diagnostics()}


if __name__ == "__main__":
    main()
