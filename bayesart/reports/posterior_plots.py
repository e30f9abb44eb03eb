"""Pictures of a posterior run: the fit to the data, prior against posterior, ranks, G(x).

Each ``*_figure`` function returns an unsaved :class:`matplotlib.figure.Figure` (no pyplot,
the backend untouched); :func:`run_figures` writes them as PNG. Units on every axis:
G in MPa, alpha per length unit squared, displacement in µm, velocity in cm/s, positions
in the scene's length unit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from ..io.stiffness import stiffness_draws
from ..posterior.results import Posterior, axis_unit
from ..scene import Scene
from .figures import figure, save_png

__all__ = ["SHOWN", "predictive_figure", "prior_posterior_figure", "rank_figure",
           "run_figures", "stiffness_profile_figure"]

SHOWN = {"displacement": (1e6, "µm"), "velocity": (1e2, "cm/s")}
"""Scale and unit in which each modality is drawn."""


def predictive_figure(tree: xr.DataTree, unit_name: str = "mm") -> Figure:
    """Measured against predicted, per modality and time, and standardized residuals.

    Top row: each measured scalar less its posterior-predictive mean, against that mean,
    coloured by time, with the 95 % predictive band (the band stays visible at high SNR,
    where measured against predicted is a bare diagonal). Bottom row: (measured -
    mean) / sd of the predictive distribution against the axial position z, with +-1.96.
    """
    modalities = [m for m in SHOWN if m in tree["observed_data"].data_vars]
    fig, axes = figure(2, len(modalities), figsize=(5.2 * len(modalities), 7.6), squeeze=False)
    for col, m in enumerate(modalities):
        scale, unit = SHOWN[m]
        y = tree["observed_data"][m].values * scale
        pp = tree["posterior_predictive"][m].values.reshape(-1, y.size) * scale
        mean, sd = pp.mean(axis=0), pp.std(axis=0, ddof=1)
        lo, hi = np.quantile(pp, [0.025, 0.975], axis=0)
        t = tree["observed_data"][f"{m}_time"].values
        z = tree["observed_data"][f"{m}_z"].values
        ax = axes[0, col]
        order = np.argsort(mean)
        ax.fill_between(mean[order], (lo - mean)[order], (hi - mean)[order], color="0.8",
                        label="95 % predictive band")
        sc = ax.scatter(mean, y - mean, c=t, s=6, cmap="viridis", label="measured")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel(f"predicted {m} [{unit}]")
        ax.set_ylabel(f"measured - predicted [{unit}]")
        inside = np.mean((lo <= y) & (y <= hi))
        ax.set_title(f"{m}: {inside:.1%} inside the 95 % band", fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
        fig.colorbar(sc, ax=ax, label="time [s]")
        ax = axes[1, col]
        ax.scatter(z, (y - mean) / sd, c=t, s=5, cmap="viridis")
        for v in (-1.96, 1.96):
            ax.axhline(v, color="k", lw=0.8, ls="--")
        ax.set_xlabel(f"axial position z [{unit_name}]")
        ax.set_ylabel("standardized residual [1]")
    fig.tight_layout()
    return fig


def prior_posterior_figure(post: Posterior, tree: xr.DataTree, unit_name: str = "mm"
                           ) -> Figure:
    """Marginal of each free parameter: the prior's draws against the posterior's."""
    k = len(post.parameters)
    fig, axes = figure(1, k, figsize=(3.6 * k, 3.1), squeeze=False)
    for i, p in enumerate(post.parameters):
        scale, label = axis_unit(p, unit_name)
        ax = axes[0, i]
        if "prior" in tree.children:
            ax.hist(tree["prior"][p].values.ravel() * scale, bins=40, density=True,
                    color="0.8", label="prior")
        ax.hist(post.draws[:, i] * scale, bins=60, density=True, histtype="step", lw=1.4,
                color="C0", label="posterior")
        if post.truth and p in post.truth:
            ax.axvline(post.truth[p] * scale, color="C3", lw=1.2, label="truth")
        ax.set_xlabel(label)
        ax.set_ylabel("density")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def rank_figure(post: Posterior, groups: int = 4, bins: int = 20,
                unit_name: str = "mm") -> Figure:
    """Rank histograms: the walkers in ``groups`` groups; flat when they sample alike."""
    steps, walkers, k = post.chain.shape
    fig, axes = figure(1, k, figsize=(3.6 * k, 3.0), squeeze=False)
    split = np.array_split(np.arange(walkers), groups)
    for i, n in enumerate(post.names):
        x = post.chain[:, :, i]
        ranks = np.argsort(np.argsort(x, axis=None)).reshape(x.shape) / x.size
        ax = axes[0, i]
        for g, members in enumerate(split):
            h, edges = np.histogram(ranks[:, members], bins=bins, range=(0, 1))
            ax.stairs(h / h.mean(), edges, label=f"walkers {members[0]}-{members[-1]}",
                      color=f"C{g}")
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xlabel(f"rank of {axis_unit(n, unit_name)[1].split(' [')[0]} (fraction)")
        ax.set_ylabel("count / mean count [1]")
    axes[0, 0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def stiffness_profile_figure(scene: Scene, post: Posterior, threshold: float = 1.1,
                             draws: int = 1000, n: int = 300) -> Figure:
    """G(x) along the wall through the spot's centre (the line parallel to the axis)."""
    field = scene.shear_modulus
    x0 = np.asarray(field.center)
    length = scene.config.geometry.length * scene.unit
    z = np.linspace(0.0, length, n)
    x = np.vstack([np.full(n, x0[0]), np.full(n, x0[1]), z])
    G = stiffness_draws(scene, post, x, draws) * 1e-6
    lo, mid, hi = np.quantile(G, [0.025, 0.5, 0.975], axis=0)
    u = scene.config.scene.length_unit
    fig, ax = figure(figsize=(6.4, 3.6))
    zs = z / scene.unit
    ax.fill_between(zs, lo, hi, color="C0", alpha=0.25, label="95 % credible band")
    ax.plot(zs, G.mean(axis=0), "C0-", label="posterior mean")
    ax.plot(zs, mid, "C0:", lw=1, label="posterior median")
    if post.truth:
        true = {k: post.truth.get(k) for k in ("G_s", "alpha")}
        Gt = field(x, G_s=true["G_s"], alpha=None if true["alpha"] is None
                   else true["alpha"] / scene.unit**2) * 1e-6
        ax.plot(zs, Gt, "C3--", lw=1.2, label="truth")
    ax.axhline(field.G_0 * 1e-6, color="0.4", lw=0.8, label="G_0 (healthy wall)")
    ax.axhline(threshold * field.G_0 * 1e-6, color="0.4", lw=0.8, ls=":",
               label=f"{threshold:g} G_0 (P_stiff threshold)")
    ax.set_xlabel(f"axial position z [{u}] (at the spot's centre: x = {x0[0] / scene.unit:g}, "
                  f"y = {x0[1] / scene.unit:g} {u})")
    ax.set_ylabel("shear modulus G [MPa]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def run_figures(out: str | Path, scene: Scene, post: Posterior, tree: xr.DataTree,
                threshold: float = 1.1) -> list[Path]:
    """Write ``predictive.png``, ``prior_posterior.png``, ``rank.png``, ``stiffness.png``."""
    out = Path(out)
    u = scene.config.scene.length_unit
    figs = {"prior_posterior": prior_posterior_figure(post, tree, u),
            "rank": rank_figure(post, unit_name=u),
            "stiffness": stiffness_profile_figure(scene, post, threshold)}
    if "posterior_predictive" in tree.children:
        figs["predictive"] = predictive_figure(tree, u)
    return [save_png(fig, out / f"{name}.png") for name, fig in figs.items()]
