import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"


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
