import subprocess
import sys
import time

import numpy as np

from bayesart.cache import build_lock, load_npz, save_npz

HOLDER = """
import sys, time
import numpy as np
from pathlib import Path
from bayesart.cache import build_lock, save_npz
path = Path(sys.argv[1])
with build_lock(path):
    Path(sys.argv[2]).touch()      # the lock is held
    time.sleep(1.0)
    save_npz(path, {"x": np.arange(3.0)})
"""


def test_a_second_builder_waits_for_the_first_and_finds_its_file(tmp_path):
    path, held = tmp_path / "op.npz", tmp_path / "held"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(path), str(held)])
    try:
        deadline = time.monotonic() + 60
        while not held.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "holder did not start"
            time.sleep(0.01)
        assert load_npz(path) is None  # not built yet while the other process holds the lock
        with build_lock(path):
            arrays = load_npz(path)  # the lock is ours only once the holder has written
        assert arrays is not None
        np.testing.assert_array_equal(arrays["x"], np.arange(3.0))
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == 0


def test_the_lock_is_released_after_use(tmp_path):
    path = tmp_path / "sub" / "m.npz"
    with build_lock(path):
        save_npz(path, {"y": np.ones(2)})
    with build_lock(path):  # would block forever if the first use had kept it
        assert load_npz(path)["y"].sum() == 2.0
