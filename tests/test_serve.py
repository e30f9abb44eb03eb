"""The UM-Bridge server: what its client receives equals the Python API."""

import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import requests
import umbridge
from conftest import COARSE, MODELS, ROOT

from bayesart import load_scene
from bayesart.measure.files import load_data, scene_for, write_csv
from bayesart.plan import load_plan
from bayesart.posterior.density import LogPosterior
from bayesart.reduced import ReducedOperator
from bayesart.serve import OUTSIDE

THETAS = [[6.0e6, 0.7], [8.0e6, 2.0], [1.3e7, 6.5]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _table(scene, rom, rng):
    """Displacement x, y at 20 points; the velocity along a 60-degree beam at 20 points."""
    pred = rom.predict([8.0e6, 2.0])
    unit, times = scene.unit, rom.times
    beam = np.array([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)])
    cols = {c: [] for c in ("modality", "time", "x", "y", "z", "component", "value", "sigma",
                            "bx", "by", "bz")}
    for m, comps in (("displacement", ("x", "y")), ("velocity", ("beam",))):
        points, values = getattr(rom, f"{m}_points"), getattr(pred, m)
        sigma = 0.05 * float(np.abs(values).max())
        for i in range(20):
            for j, t in enumerate(times):
                for c in comps:
                    v = values[i, :, j] @ beam if c == "beam" else values[i, "xyz".index(c), j]
                    b = beam if c == "beam" else (np.nan,) * 3
                    row = (m, t, *(points[i] / unit), c, v + sigma * rng.standard_normal(),
                           sigma, *b)
                    for k, x in zip(cols, row, strict=True):
                        cols[k].append(x)
    return {k: np.asarray(v) for k, v in cols.items()}


@pytest.mark.slow
def test_the_umbridge_client_gets_what_the_python_api_computes(rom, tmp_path, rng):
    scene = load_scene(MODELS / "coronary.toml", COARSE)
    data_file = write_csv(tmp_path / "measured.csv", _table(scene, rom, rng))
    plan = load_plan(ROOT / "inference" / "posterior.toml", {"reduced.tol": 1e-4})
    # the Python API: the operator of the file's points and the log posterior
    data = load_data(data_file, scene)
    op = ReducedOperator.build(scene_for(scene, data.observed), parameters=plan.parameters,
                               box=plan.priors.box(), tol=1e-4)
    log_post = LogPosterior(op, data, plan.priors, noise="known")

    port = _free_port()
    sets = [a for k, v in COARSE.items() for a in ("--set", f"{k}={v}")]
    log = tmp_path / "server.log"
    with log.open("w") as out:  # the child keeps its copy of the file
        server = subprocess.Popen(
            [sys.executable, "-m", "bayesart", "-q", "serve", str(MODELS / "coronary.toml"),
             str(ROOT / "inference" / "posterior.toml"), "--data", str(data_file), "--port",
             str(port), "--set", "reduced.tol=1e-4", *sets],
            stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 600
        while True:
            try:
                if requests.get(f"{url}/Info", timeout=5).ok:
                    break
            except requests.ConnectionError:
                pass
            assert server.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "the server did not start in 600 s"
            time.sleep(1)
        assert set(umbridge.supported_models(url)) == {"forward", "posterior"}
        forward = umbridge.HTTPModel(url, "forward")
        posterior = umbridge.HTTPModel(url, "posterior")
        n = data.observed.n_entries
        assert forward.get_input_sizes() == [2]
        assert forward.get_output_sizes() == [n["displacement"] + n["velocity"]]
        for theta in THETAS:
            served = np.array(forward([theta])[0])
            expected = np.concatenate(data.observed.predicted(op.predict(theta)))
            np.testing.assert_allclose(served, expected, rtol=1e-12, atol=0)
            lp = posterior([theta])[0][0]
            assert lp == pytest.approx(float(log_post(np.array([theta]))[0]), rel=1e-12)
            # the Jacobian: J v against central differences of the served output, and the
            # gradient as its transpose (s . J v = J^T s . v)
            v = np.array([0.01 * theta[0], 0.01 * theta[1]])
            Jv = np.array(forward.apply_jacobian(0, 0, [theta], v.tolist()))
            up = np.array(forward([list(np.add(theta, 1e-3 * v))])[0])
            down = np.array(forward([list(np.subtract(theta, 1e-3 * v))])[0])
            fd = (up - down) / 2e-3
            assert np.linalg.norm(Jv - fd) <= 1e-5 * np.linalg.norm(fd)
            s = rng.standard_normal(len(served))
            JTs = np.array(forward.gradient(0, 0, [theta], s.tolist()))
            assert s @ Jv == pytest.approx(JTs @ v, rel=1e-10)
        # outside the prior's support: the documented floor, not an invalid JSON -inf
        assert posterior([[2.0e7, 2.0]])[0][0] == OUTSIDE
    finally:
        server.terminate()
        server.wait(timeout=30)
