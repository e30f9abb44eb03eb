"""The UM-Bridge server: what its client receives equals the Python API."""

import asyncio
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import requests
import umbridge
from conftest import COARSE, MODELS, ROOT

from bayesart import load_scene
from bayesart.measure.files import load_data, scene_for, write_csv
from bayesart.measure.observation import Observation
from bayesart.plan import load_plan
from bayesart.posterior.density import LogPosterior
from bayesart.reduced import ReducedOperator
from bayesart.serve import OUTSIDE, ForwardModel, application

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
        # raw HTTP as a client would send it: each bad request a 400, then still served;
        # and the command line's server listens on the loopback interface only
        good = THETAS[1]
        _check_bad_requests(url, good, np.concatenate(data.observed.predicted(op.predict(good))))
        assert _listening_addresses(port) == {"127.0.0.1"}
    finally:
        server.terminate()
        server.wait(timeout=30)


# (request body, what the 400's message must name); the body is sent as it is
BAD_REQUESTS = [
    ('{"name": "forward", "input": [[NaN, 2.0]]}', "input[0][0] must be a finite number"),
    ('{"name": "forward", "input": [[-8e6, 2.0]]}', "theta['G_s']"),
    ('{"name": "forward", "input": [["8e6", 2.0]]}', "input[0][0] must be a finite number"),
    ('{"name": "forward", "input": [[true, 2.0]]}', "input[0][0] must be a finite number"),
    ('{"name": "forward"}', "the request has no 'input'"),
    ('{"name": "forward", "input": [[8e6, 2.0]', "the request body is not JSON"),
    ('[1, 2]', "must be a JSON object"),
    ('{"input": [[8e6, 2.0]]}', "the request has no 'name'"),
    ('{"name": "forward", "input": [[8e6]]}', "input[0] must have 2 values, but has 1"),
    ('{"name": "forward", "input": [[8e6, 2.0], [1.0]]}', "must hold 1 vector(s), but holds 2"),
    ('{"name": "other", "input": [[8e6, 2.0]]}', "model 'other' not found"),
    ('{"name": "forward", "input": [[1e12, 2.0]]}', "`theta['G_s']` = 1e+12 lies outside"),
    ('{"name": "forward", "input": [[8e6, 50.0]]}', "`theta['alpha']` = 50 lies outside"),
]


def _check_bad_requests(url: str, good: list[float], expected: np.ndarray) -> None:
    """Every bad request gets a 400 in UM-Bridge's error form; a good one is still served."""
    for body, message in BAD_REQUESTS:
        r = requests.post(f"{url}/Evaluate", data=body, timeout=30)
        assert r.status_code == 400, (body, r.status_code, r.text)
        error = r.json()["error"]
        assert error["type"] in {"InvalidInput", "ModelNotFound"}
        assert message in error["message"], (body, error["message"])
    for route, extra, message in (("/Gradient", {"outWrt": 0, "inWrt": 0, "sens": [1.0]},
                                   "'sens' must have"),
                                  ("/ApplyJacobian", {"outWrt": 3, "inWrt": 0, "vec": [1, 1]},
                                   "'outWrt' must be in [0, 1), but got 3"),
                                  ("/ApplyJacobian", {"outWrt": 0, "inWrt": 0,
                                                      "vec": [1.0, "a"]},
                                   "'vec'[1] must be a finite number")):
        r = requests.post(f"{url}{route}", json={"name": "forward", "input": [good], **extra},
                          timeout=30)
        assert r.status_code == 400 and message in r.json()["error"]["message"], r.text
    r = requests.post(f"{url}/Evaluate", json={"name": "forward", "input": [good]}, timeout=30)
    assert r.status_code == 200
    np.testing.assert_allclose(r.json()["output"][0], expected, rtol=1e-12, atol=0)


@contextmanager
def _server_in_a_thread(models):
    """``application(models)`` on 127.0.0.1 at a free port, in a thread of its own."""
    from aiohttp import web

    loop = asyncio.new_event_loop()
    runner = web.AppRunner(application(models))
    port = _free_port()
    loop.run_until_complete(runner.setup())
    loop.run_until_complete(web.TCPSite(runner, "127.0.0.1", port).start())
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=10)
        loop.run_until_complete(runner.cleanup())
        loop.close()


@pytest.mark.slow  # the reduced operator's build
def test_the_server_answers_bad_requests_with_400_and_still_serves(rom):
    obs = Observation.entries(rom.predict([8.0e6, 2.0]))
    good = [8.0e6, 2.0]
    expected = np.concatenate(obs.predicted(rom.predict(good)))
    with _server_in_a_thread([ForwardModel(rom, obs)]) as url:
        _check_bad_requests(url, good, expected)
        # the reference client sees the same: an error it raises, then a served value
        forward = umbridge.HTTPModel(url, "forward")
        with pytest.raises(Exception, match="lies outside"):
            forward([[1e12, 2.0]])
        np.testing.assert_allclose(forward([good])[0], expected, rtol=1e-12, atol=0)


@pytest.mark.slow  # the reduced operator's build
def test_predict_outside_the_box_is_refused_unless_asked_for(rom):
    with pytest.raises(ValueError, match=r"`theta\['G_s'\]` = 1e\+12 lies outside \[3e\+06, "
                                         r"1\.5e\+07\]"):
        rom.predict([1e12, 2.0])
    with pytest.raises(ValueError, match=r"`theta\['alpha'\]` = 50 lies outside"):
        rom.jacobian([8e6, 50.0])
    # on the edge (and within round-off of it) the box holds; an opt-in extrapolates
    lo, hi = rom.box["G_s"]
    rom.predict([hi * (1 + 1e-14), 2.0])
    far = rom.predict([1e12, 2.0], extrapolate=True)
    assert np.isfinite(far.displacement).all()


def _listening_addresses(port: int) -> set[str]:
    """The local addresses of the TCP sockets listening on ``port`` (Linux's /proc)."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, p = local.split(":")
        if state == "0A" and int(p, 16) == port:  # 0A: LISTEN
            out.add(socket.inet_ntoa(bytes.fromhex(address)[::-1]))
    return out
