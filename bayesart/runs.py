"""A finished posterior run read back from its folder, without recomputing anything.

``bayesart run SCENE PLAN`` writes ``summary.json``, the dataset (``data.npz``, or a copy
of the measured file), ``chain.h5`` (the sampler's checkpoint, this package's format:
``chain`` (steps, walkers, coordinates) in the sampling coordinates, ``log_prob``,
``accepted`` and the random state) and ``posterior.nc`` (the ArviZ DataTree of
:mod:`bayesart.posterior.tree`). :func:`load_run` reads them back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import xarray as xr

from .measure.dataset import Dataset
from .measure.files import load_data
from .posterior.priors import Priors
from .posterior.results import Posterior
from .scene import Scene

__all__ = ["Run", "load_run"]


@dataclass
class Run:
    """What a posterior run wrote.

    Attributes
    ----------
    path : Path
        The run's folder.
    summary : dict
        ``summary.json``.
    tree : xarray.DataTree
        ``posterior.nc``: the whole chain in posterior and sample_stats, observed_data,
        prior, constant_data, and the child tree ``thinned`` (the thinned draws with
        their log_likelihood and posterior_predictive).
    posterior : Posterior
        The whole chain after burn-in (from ``chain.h5``), in the parameters' units, with
        the run's sampler record, truth and priors: the draws the summary was computed
        from.
    data : Dataset
        The dataset the posterior was sampled from.
    scene : Scene
        The scene as the run resolved it (overrides applied).
    """

    path: Path
    summary: dict[str, Any]
    tree: xr.DataTree
    posterior: Posterior
    data: Dataset
    scene: Scene


def load_run(path: str | Path) -> Run:
    """Read the posterior run in folder ``path`` (see the module notes).

    Raises
    ------
    FileNotFoundError
        When ``path`` holds no finished posterior run (its ``summary.json``,
        ``posterior.nc`` or ``chain.h5`` is missing).
    """
    path = Path(path)
    for name in ("summary.json", "posterior.nc", "chain.h5"):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path} holds no finished posterior run: {name} is missing "
                                    "(`bayesart run SCENE PLAN --out DIR` writes it)")
    summary = json.loads((path / "summary.json").read_text())
    with xr.open_datatree(path / "posterior.nc", engine="h5netcdf") as tree:
        tree = tree.load()
    post = _full_posterior(path / "chain.h5", summary, tuple(tree["posterior"].data_vars))
    scene = Scene.from_dict(summary["scene_values"], source=str(path / "summary.json"))
    if (path / "data.npz").is_file() and summary["data"]["source"] != "file":
        data = Dataset.load(path / "data.npz")
    else:
        copy = path / f"data{Path(summary['data']['file']).suffix.lower()}"
        data = load_data(copy, scene)
    return Run(path=path, summary=summary, tree=tree, posterior=post, data=data, scene=scene)


def _full_posterior(checkpoint: Path, summary: dict[str, Any], names: tuple[str, ...]
                    ) -> Posterior:
    """The run's Posterior from its checkpoint: burn-in dropped, sampling coordinates undone."""
    import h5py

    run = summary["sampler"]
    with h5py.File(checkpoint, "r") as f:
        U, lp = f["chain"][run["burn_in"]:run["steps"]], f["log_prob"][run["burn_in"]:run["steps"]]
    parameters = tuple(summary["parameters"])
    k = len(parameters)
    priors = Priors(summary["plan"]["parameters"]).ordered(parameters)
    transforms = tuple(run["coordinates"][p] for p in parameters)
    flat = U.reshape(-1, U.shape[-1]).copy()
    jac = priors.log_jacobian(flat[:, :k], transforms).reshape(U.shape[:-1])
    flat[:, :k] = priors.from_sampling(flat[:, :k], transforms)
    return Posterior(chain=flat.reshape(U.shape), log_prob=lp - jac, names=names,
                     parameters=parameters, run=run, truth=summary["truth"], priors=priors)
