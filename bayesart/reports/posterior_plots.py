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
from ..posterior.tree import thinned_tree
from ..scene import Scene
from .figures import figure, save_png

__all__ = ["SHOWN", "centre_figure", "predictive_figure", "prior_posterior_figure", "rank_figure",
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
    tree = thinned_tree(tree)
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
    """G(x) along the wall through the spot's centre (the line parallel to the axis).

    With the centre free, the line passes through the posterior's mean centre, and the
    truth is drawn with its own centre.
    """
    field = scene.shear_modulus
    x0 = np.asarray(field.center)
    if {"z0", "phi0"} & set(post.parameters):
        a, r0 = _circular_mean(_centre_values(scene, post)[0]), scene.parameter_values["r0"]
        x0 = np.array([r0 * np.cos(a), r0 * np.sin(a), 0.0]) * scene.unit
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
        Gt = scene.stiffness(post.truth)(x) * 1e-6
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


def _circular_mean(phi: np.ndarray) -> float:
    """The mean direction of angles ``phi`` (rad), in (-pi, pi]."""
    return float(np.angle(np.mean(np.exp(1j * np.asarray(phi)))))


def _centre_values(scene: Scene, post: Posterior) -> tuple[np.ndarray, np.ndarray]:
    """Each draw's centre angle (rad) and axial position (scene units), free or fixed."""
    fixed = scene.parameter_values
    cols = {p: post.draws[:, i] for i, p in enumerate(post.parameters)}
    n = len(post.draws)
    return (cols.get("phi0", np.full(n, fixed["phi0"])), cols.get("z0", np.full(n, fixed["z0"])))


def centre_figure(scene: Scene, post: Posterior, tree: xr.DataTree | None = None) -> Figure:
    """The posterior of the spot's centre on the unrolled wall: angle against z.

    Left, the whole wall with the measured points (``tree``'s constant data), the draws
    and the truth; right, the draws close up with their mean. Angles are drawn around
    the draws' circular mean, so a posterior across +-180 degrees stays in one piece.
    """
    phi, z = _centre_values(scene, post)
    mid = _circular_mean(phi)

    def deg(a):  # degrees within +-180 of the draws' circular mean
        return np.degrees(mid + np.angle(np.exp(1j * (np.asarray(a) - mid))))

    truth = None
    if post.truth:
        fixed = scene.parameter_values
        truth = (post.truth.get("phi0", fixed["phi0"]), post.truth.get("z0", fixed["z0"]))
    u = scene.config.scene.length_unit
    fig, axes = figure(1, 2, figsize=(10.0, 4.0), squeeze=False)
    for ax, whole in zip(axes[0], (True, False), strict=True):
        if whole and tree is not None and "constant_data" in tree.children:
            for m, colour in (("displacement", "0.6"), ("velocity", "tab:cyan")):
                key = f"{m}_points"
                if key in tree["constant_data"].data_vars:
                    x = tree["constant_data"][key].values
                    ax.scatter(deg(np.arctan2(x[:, 1], x[:, 0])), x[:, 2], s=2, c=colour,
                               label=f"{m} points")
        ax.scatter(deg(phi), z, s=1, c="C0", alpha=0.2, label="posterior draws")
        if not whole:
            ax.scatter(deg(mid), z.mean(), s=60, marker="+",
                       c="k", label="posterior mean")
        if truth is not None:
            ax.scatter(deg(truth[0]), truth[1], s=140, marker="*", c="C3", label="truth")
        ax.set_xlabel("angle around the axis [deg]")
        ax.set_ylabel(f"axial position z [{u}]")
        ax.set_title("the wall, unrolled" if whole else "the centre's posterior", fontsize=9)
    axes[0, 0].set_xlim(np.degrees(mid) - 180, np.degrees(mid) + 180)
    axes[0, 0].set_ylim(0.0, scene.config.geometry.length)
    for ax in axes[0]:
        legend = ax.legend(fontsize=7, loc="best")
        for handle in legend.legend_handles:  # one size for every marker, opaque
            handle.set_sizes([24.0])
            handle.set_alpha(1.0)
    fig.tight_layout()
    return fig


def run_figures(out: str | Path, scene: Scene, post: Posterior, tree: xr.DataTree,
                threshold: float = 1.1) -> list[Path]:
    """Write the run's pictures; ``centre.png`` only when the run frees the spot's centre.

    Always ``prior_posterior.png``, ``rank.png`` and ``stiffness.png``; ``predictive.png``
    when ``tree`` holds the posterior predictive.
    """
    out = Path(out)
    u = scene.config.scene.length_unit
    figs = {"prior_posterior": prior_posterior_figure(post, tree, u),
            "rank": rank_figure(post, unit_name=u),
            "stiffness": stiffness_profile_figure(scene, post, threshold)}
    if {"z0", "phi0"} & set(post.parameters):
        figs["centre"] = centre_figure(scene, post, tree)
    if "posterior_predictive" in thinned_tree(tree).children:
        figs["predictive"] = predictive_figure(tree, u)
    return [save_png(fig, out / f"{name}.png") for name, fig in figs.items()]
