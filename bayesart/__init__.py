"""bayesart: Bayesian inference of arterial wall stiffness."""

from importlib import import_module

from .scene import Scene, load_scene

__version__ = "0.1.0"

# the heavy parts (scikit-fem, numba, scipy) load on first use
_LAZY = {
    "FullOrderOperator": "bayesart.operators",
    "Measurements": "bayesart.operators",
    "ReducedOperator": "bayesart.reduced",
    "Dataset": "bayesart.estimation",
    "load_data": "bayesart.measure.files",
    "simulate": "bayesart.estimation",
    "estimate": "bayesart.estimation",
    "cramer_rao": "bayesart.estimation",
    "van_trees": "bayesart.estimation",
    "performance": "bayesart.estimation",
    "Priors": "bayesart.posterior",
    "sample_posterior": "bayesart.posterior",
    "laplace": "bayesart.posterior",
    "load_run": "bayesart.runs",
    "load_plan": "bayesart.plan",
    "run_plan": "bayesart.run",
}

__all__ = ["Scene", "__version__", "load_scene", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'bayesart' has no attribute {name!r}")
