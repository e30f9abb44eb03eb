import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
# a coarse mesh keeps the reduced operator's offline stage short; physics and algebra as default
COARSE = {"mesh.size": 2.0, "mesh.refine_size": 0.7, "measurements.velocity_points": 60,
          "measurements.displacement_points": 60}
BOX = {"G_s": (3e6, 1.5e7), "alpha": (0.2, 10.0)}


def pytest_configure(config):
    # one cache per test session: tests never read a developer's cache
    if "BAYESART_CACHE" not in os.environ:
        os.environ["BAYESART_CACHE"] = tempfile.mkdtemp(prefix="bayesart-test-cache-")


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


@pytest.fixture(scope="session")
def models_dir():
    return MODELS


@pytest.fixture(scope="session")
def rom():
    """Reduced operator of the coarse default scene, both parameters free (one build per run)."""
    from bayesart import load_scene
    from bayesart.reduced import ReducedOperator

    return ReducedOperator.build(load_scene(MODELS / "coronary.toml", COARSE), tol=1e-4)
