"""``bayesart serve``: the reduced operator as a UM-Bridge model server.

`UM-Bridge <https://um-bridge-benchmarks.readthedocs.io>`_ is the common interface of
uncertainty-quantification tools (MUQ, tinyDA, CUQIpy, QMCPy, ...) to a model behind
HTTP. ``bayesart serve SCENE PLAN [--data FILE] [--port N] [--host H]`` builds (or loads)
the reduced operator of the scene for the plan's free parameters and box, and serves:

- ``forward``: one input vector theta (the plan's free parameters in their order: G_s in
  Pa, alpha per length_unit^2, per mm^2 for the shipped scenes) ->
  one output vector, the predicted measurements: the displacement scalars (m), then the
  velocity scalars (m/s). Without ``--data`` these are every component at every point and
  time, in the order (point, component, time) of :class:`~bayesart.Measurements`; with
  a data file they are its rows (beam components, sample-volume means, displacement from
  the reference time), in the file's order, the unusable rows left out. Its Jacobian is
  served as ``gradient`` (J^T s) and ``apply_jacobian`` (J v). A theta outside the
  operator's box is refused (its prediction there would be an extrapolation).
- ``posterior`` (with ``--data``): theta -> [log posterior density] (up to a constant:
  the plan's priors, its noise treatment and the file's sds), the value
  :class:`~bayesart.posterior.density.LogPosterior` computes. JSON has no infinity: outside
  the prior's support the output is :data:`OUTSIDE` (-1e300).

The server speaks UM-Bridge's HTTP protocol (version 1.0: ``GET /Info``; ``POST
/InputSizes``, ``/OutputSizes``, ``/ModelInfo``, ``/Evaluate``, ``/Gradient``,
``/ApplyJacobian``, ``/ApplyHessian``) and checks every request before it reaches a
model: a body that is not JSON, a missing or mistyped key, an input that is not a list of
finite numbers of the model's size, and a value the model refuses (a negative modulus, a
theta outside the box) are answered with status 400 and UM-Bridge's error form
``{"error": {"type": ..., "message": ...}}``, the message naming the key and the value.
It listens on 127.0.0.1 (this machine only) unless ``host`` says otherwise: it is an
unauthenticated compute server. Requests are served one at a time (the operator's
kernels are not shared across threads).
"""

from __future__ import annotations

import asyncio
import json
import math
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import umbridge
from aiohttp import web

from .measure.dataset import Dataset
from .measure.files import load_for_plan
from .measure.observation import Observation
from .plan import Plan
from .posterior.density import LogPosterior
from .reduced import ReducedOperator
from .scene import Scene

__all__ = ["OUTSIDE", "ForwardModel", "PosteriorModel", "application", "models_for", "serve"]

OUTSIDE = -1e300
"""The served log posterior outside the prior's support (JSON has no -inf)."""


def _theta(parameters: list[list[float]], k: int) -> np.ndarray:
    theta = np.asarray(parameters[0], dtype=float)
    if theta.shape != (k,):
        raise ValueError(f"theta must have {k} values, but got {theta.shape}")
    return theta


class ForwardModel(umbridge.Model):
    """theta -> the predicted measurements, and their Jacobian (see the module notes).

    Parameters
    ----------
    operator : ReducedOperator
    observation : Observation
        The rows served: the data file's, or every entry of the dense prediction.
    name : str
        The model's name on the server.
    """

    def __init__(self, operator: ReducedOperator, observation: Observation,
                 name: str = "forward"):
        super().__init__(name)
        self.op, self.obs = operator, observation
        self.k = len(operator.parameters)
        self.n = observation.n_entries["displacement"] + observation.n_entries["velocity"]

    def get_input_sizes(self, config=None) -> list[int]:  # noqa: D102 (umbridge's API)
        return [self.k]

    def get_output_sizes(self, config=None) -> list[int]:  # noqa: D102
        return [self.n]

    def predict(self, theta) -> np.ndarray:
        """The served output at ``theta``: displacement rows, then velocity rows."""
        return np.concatenate(self.obs.predicted(self.op.predict(theta)))

    def jacobian(self, theta) -> np.ndarray:
        """The derivative of the served output in theta, shape (n, k)."""
        ju, jv = self.op.jacobian(theta)
        rows = [getattr(self.obs, m).matrix @ j.reshape(-1, self.k)
                for m, j in (("displacement", ju), ("velocity", jv))]
        return np.vstack(rows)

    def __call__(self, parameters, config=None) -> list[list[float]]:  # noqa: D102
        return [self.predict(_theta(parameters, self.k)).tolist()]

    def gradient(self, out_wrt, in_wrt, parameters, sens, config=None) -> list[float]:  # noqa: D102
        J = self.jacobian(_theta(parameters, self.k))
        return (J.T @ np.asarray(sens, dtype=float)).tolist()

    def apply_jacobian(self, out_wrt, in_wrt, parameters, vec, config=None) -> list[float]:  # noqa: D102
        J = self.jacobian(_theta(parameters, self.k))
        return (J @ np.asarray(vec, dtype=float)).tolist()

    def supports_evaluate(self) -> bool:  # noqa: D102
        return True

    def supports_gradient(self) -> bool:  # noqa: D102
        return True

    def supports_apply_jacobian(self) -> bool:  # noqa: D102
        return True


class PosteriorModel(umbridge.Model):
    """theta -> [log posterior density] of one dataset (see the module notes).

    Parameters
    ----------
    log_posterior : LogPosterior
    name : str
    """

    def __init__(self, log_posterior: LogPosterior, name: str = "posterior"):
        super().__init__(name)
        self.log_posterior = log_posterior
        self.k = log_posterior.k

    def get_input_sizes(self, config=None) -> list[int]:  # noqa: D102
        return [self.log_posterior.ndim]

    def get_output_sizes(self, config=None) -> list[int]:  # noqa: D102
        return [1]

    def __call__(self, parameters, config=None) -> list[list[float]]:  # noqa: D102
        x = _theta(parameters, self.log_posterior.ndim)
        lp = float(self.log_posterior(x[None, :])[0])
        return [[lp if math.isfinite(lp) else OUTSIDE]]

    def supports_evaluate(self) -> bool:  # noqa: D102
        return True


def models_for(scene: Scene, plan: Plan, data: str | Path | None = None,
               say=lambda s: None) -> list[umbridge.Model]:
    """The served models: ``forward``, and ``posterior`` when ``data`` (a file) is given.

    The data file is read and checked before the reduced operator is built or loaded.
    """
    measured: Dataset | None = None
    if data is not None:
        measured, scene = load_for_plan(data, scene, plan.config.noise.treatment)
    rom = ReducedOperator.build(scene, parameters=plan.parameters, box=plan.priors.box(),
                                **plan.reduced, progress=say)
    if measured is None:
        mid = [0.5 * sum(rom.box[p]) for p in rom.parameters]  # any theta: only shapes count
        obs = Observation.entries(rom.predict(mid))
        return [ForwardModel(rom, obs)]
    log_post = LogPosterior(rom, measured, plan.priors, noise=plan.config.noise.treatment)
    return [ForwardModel(rom, measured.observed), PosteriorModel(log_post)]


PROTOCOL_VERSION = 1.0
"""The UM-Bridge protocol version served."""


class BadRequest(ValueError):
    """A request the server refuses: answered with status 400 and this message."""

    def __init__(self, message: str, kind: str = "InvalidInput"):
        super().__init__(message)
        self.kind = kind


def _error(kind: str, message: str, status: int = 400) -> web.Response:
    return web.json_response({"error": {"type": kind, "message": message}}, status=status)


def _field(body: dict, key: str, kind: type | tuple[type, ...], what: str):
    if key not in body:
        raise BadRequest(f"the request has no {key!r} ({what}); its keys are {sorted(body)}")
    value = body[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise BadRequest(f"{key!r} must be {what}, but got {value!r}")
    return value


def _vector(value, key: str, size: int) -> list[float]:
    """A list of ``size`` finite numbers (not strings, not booleans, not NaN or infinity)."""
    if not isinstance(value, list):
        raise BadRequest(f"{key} must be a list of {size} numbers, but got {value!r}")
    if len(value) != size:
        raise BadRequest(f"{key} must have {size} values, but has {len(value)}")
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise BadRequest(f"{key}[{i}] must be a finite number, but got {x!r}")
    return [float(x) for x in value]


def _inputs(body: dict, model: umbridge.Model, config: dict) -> list[list[float]]:
    parameters = _field(body, "input", list, "a list of input vectors")
    sizes = model.get_input_sizes(config)
    if len(parameters) != len(sizes):
        raise BadRequest(f"'input' must hold {len(sizes)} vector(s), but holds "
                         f"{len(parameters)}")
    return [_vector(v, f"input[{i}]", n) for i, (v, n) in enumerate(zip(parameters, sizes,
                                                                        strict=True))]


def _index(body: dict, key: str, n: int) -> int:
    i = _field(body, key, int, f"an integer in [0, {n})")
    if not 0 <= i < n:
        raise BadRequest(f"{key!r} must be in [0, {n}), but got {i}")
    return i


def application(models: list[umbridge.Model]) -> web.Application:
    """The aiohttp application serving ``models`` by UM-Bridge's protocol (module notes)."""
    by_name = {m.name: m for m in models}
    executor = ThreadPoolExecutor(max_workers=1)  # one request at a time

    async def request_of(request: web.Request) -> tuple[dict, umbridge.Model, dict]:
        text = await request.text()
        try:
            body = json.loads(text)
        except json.JSONDecodeError as exc:
            raise BadRequest(f"the request body is not JSON ({exc.msg} at character "
                             f"{exc.pos}): {text[:80]!r}") from None
        if not isinstance(body, dict):
            raise BadRequest(f"the request body must be a JSON object, but got {text[:80]!r}")
        name = _field(body, "name", str, "the model's name")
        if name not in by_name:
            raise BadRequest(f"model {name!r} not found: the server has {sorted(by_name)}",
                             "ModelNotFound")
        config = body.get("config", {})
        if not isinstance(config, dict):
            raise BadRequest(f"'config' must be a JSON object, but got {config!r}")
        return body, by_name[name], config

    async def run(func, *args):
        try:
            return await asyncio.wrap_future(executor.submit(func, *args))
        except ValueError as exc:  # the model refuses the value (domain, box)
            raise BadRequest(str(exc)) from None

    def handler(work):
        async def handle(request: web.Request) -> web.Response:
            try:
                return web.json_response(await work(*await request_of(request)))
            except BadRequest as exc:
                return _error(exc.kind, str(exc))
        return handle

    def supported(model, feature: str, flag: bool):
        if not flag:
            raise BadRequest(f"{feature} is not supported by model {model.name!r}",
                             "UnsupportedFeature")

    async def input_sizes(body, model, config):
        return {"inputSizes": list(model.get_input_sizes(config))}

    async def output_sizes(body, model, config):
        return {"outputSizes": list(model.get_output_sizes(config))}

    async def model_info(body, model, config):
        return {"support": {"Evaluate": model.supports_evaluate(),
                            "Gradient": model.supports_gradient(),
                            "ApplyJacobian": model.supports_apply_jacobian(),
                            "ApplyHessian": model.supports_apply_hessian()}}

    async def evaluate(body, model, config):
        supported(model, "Evaluate", model.supports_evaluate())
        return {"output": await run(model, _inputs(body, model, config), config)}

    async def gradient(body, model, config):
        supported(model, "Gradient", model.supports_gradient())
        x = _inputs(body, model, config)
        out = _index(body, "outWrt", len(model.get_output_sizes(config)))
        inp = _index(body, "inWrt", len(x))
        sens = _vector(body.get("sens"), "'sens'", model.get_output_sizes(config)[out])
        return {"output": await run(model.gradient, out, inp, x, sens, config)}

    async def apply_jacobian(body, model, config):
        supported(model, "ApplyJacobian", model.supports_apply_jacobian())
        x = _inputs(body, model, config)
        out = _index(body, "outWrt", len(model.get_output_sizes(config)))
        inp = _index(body, "inWrt", len(x))
        vec = _vector(body.get("vec"), "'vec'", len(x[inp]))
        return {"output": await run(model.apply_jacobian, out, inp, x, vec, config)}

    async def apply_hessian(body, model, config):
        supported(model, "ApplyHessian", model.supports_apply_hessian())
        return {}

    async def info(request: web.Request) -> web.Response:
        return web.json_response({"protocolVersion": PROTOCOL_VERSION, "models": list(by_name)})

    app = web.Application()
    app.router.add_get("/Info", info)
    for path, work in (("/InputSizes", input_sizes), ("/OutputSizes", output_sizes),
                       ("/ModelInfo", model_info), ("/Evaluate", evaluate),
                       ("/Gradient", gradient), ("/ApplyJacobian", apply_jacobian),
                       ("/ApplyHessian", apply_hessian)):
        app.router.add_post(path, handler(work))
    return app


def serve(models: list[umbridge.Model], port: int = 4242, host: str = "127.0.0.1") -> None:
    """Serve ``models`` on ``host:port`` until interrupted (one request at a time).

    ``host`` is 127.0.0.1 (this machine only) by default; "0.0.0.0" listens on every
    interface, for clients on other machines: the server has no authentication.
    """
    web.run_app(application(models), host=host, port=port, print=None)
