"""``bayesart serve``: the reduced operator as a UM-Bridge model server.

`UM-Bridge <https://um-bridge-benchmarks.readthedocs.io>`_ is the common interface of
uncertainty-quantification tools (MUQ, tinyDA, CUQIpy, QMCPy, ...) to a model behind
HTTP. ``bayesart serve SCENE PLAN [--data FILE] [--port N]`` builds (or loads) the
reduced operator of the scene for the plan's free parameters and box, and serves:

- ``forward``: one input vector theta (the plan's free parameters in their order: G_s in
  Pa, alpha per length_unit^2, per mm^2 for the shipped scenes) ->
  one output vector, the predicted measurements: the displacement scalars (m), then the
  velocity scalars (m/s). Without ``--data`` these are every component at every point and
  time, in the order (point, component, time) of :class:`~bayesart.Measurements`; with
  a data file they are its rows (beam components, sample-volume means, displacement from
  the reference time), in the file's order, the unusable rows left out. Its Jacobian is
  served as ``gradient`` (J^T s) and ``apply_jacobian`` (J v).
- ``posterior`` (with ``--data``): theta -> [log posterior density] (up to a constant:
  the plan's priors, its noise treatment and the file's sds), the value
  :class:`~bayesart.posterior.density.LogPosterior` computes. JSON has no infinity: outside
  the prior's support the output is :data:`OUTSIDE` (-1e300).

Requests are served one at a time (the operator's kernels are not shared across threads).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import umbridge

from .measure.dataset import Dataset
from .measure.files import load_for_plan
from .measure.observation import Observation
from .plan import Plan
from .posterior.density import LogPosterior
from .reduced import ReducedOperator
from .scene import Scene

__all__ = ["OUTSIDE", "ForwardModel", "PosteriorModel", "models_for", "serve"]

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


def serve(models: list[umbridge.Model], port: int = 4242) -> None:
    """Serve ``models`` on ``port`` until interrupted (one request at a time)."""
    umbridge.serve_models(models, port=port, max_workers=1)
