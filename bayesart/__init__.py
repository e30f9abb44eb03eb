"""bayesart: Bayesian inference of arterial wall stiffness."""

from .scene import Scene, load_scene

__version__ = "0.1.0"
__all__ = ["Scene", "__version__", "load_scene"]
